"""The ``rosbag`` format: ROS1 ``.bag`` files and ROS2 bags (sqlite3 or mcap), read with ``rosbags``.

DATA is a ROS1 ``.bag`` file, a ROS2 bag folder (``metadata.yaml`` beside its ``.db3``/``.mcap``
files) or a single ``.db3``/``.mcap`` file. No ROS install is needed: the ``rosbags`` library
reads the bag and the message definitions it embeds (the ROS1 Noetic / ROS2 Humble standard
types when it embeds none).

- **LiDAR:** one ``sensor_msgs/PointCloud2`` topic; a frame per message at its ``header.stamp``,
  decoded by :mod:`flockmap.datasets.pointcloud2` (NaN points dropped, per-point times from the
  Ouster/Velodyne/Hesai/Livox fields into ``Frame.point_times``).
- **IMU:** one ``sensor_msgs/Imu`` topic, optional; its ``header.stamp``, ``angular_velocity`` and
  ``linear_acceleration`` (times ``dataset.imu_accel_scale``: 9.80665 for IMUs that report g, as
  Livox's do; a median near 1 is warned about) become the IMU stream, gaps judged as for ``imu.csv``.
- **Topics** are found by type when each type has one topic; ``dataset.lidar_topic`` /
  ``dataset.imu_topic`` (``--lidar-topic``/``--imu-topic``) choose otherwise.
- ``T_imu_sensor`` (``T_imu_lidar``): ``--extrinsics`` when given; else composed through the
  bag's ``/tf_static`` tree from the Imu messages' ``header.frame_id`` to the clouds'; else the
  identity, with a warning. There is no ground truth in a bag (evaluate the run's trajectory
  with ``flockmap evaluate``).

The clouds are streamed: opening the bag makes one pass that reads only each cloud's header stamp
from its first 12 bytes (and deserialises the small IMU messages); each cloud is deserialised when
its frame is reached. A truncated or corrupt bag is a one-line :class:`DatasetError` naming it,
at open or at the frame where the damage starts.
"""

from __future__ import annotations

import logging
import math
import struct
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

from flockmap.config import DatasetConfig
from flockmap.datasets.base import DatasetInfo, Frame
from flockmap.datasets.pointcloud2 import decode
from flockmap.errors import DatasetError
from flockmap.fusion.imu import MAX_ACCEL_M_S2, MAX_GYRO_RAD_S, ImuSamples, implausible
from flockmap.geometry import se3

log = logging.getLogger(__name__)

FORMAT = "rosbag"
POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
IMU = "sensor_msgs/msg/Imu"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"
TF_STATIC_TOPIC = "/tf_static"
BAG_FILE_SUFFIXES = (".bag", ".db3", ".mcap")
_MAX_GAP_WARNINGS = 10


def is_rosbag(path: str | Path) -> bool:
    """A ROS1 ``.bag`` / ROS2 ``.db3``/``.mcap`` file, or a ROS2 bag folder (``metadata.yaml``)."""
    path = Path(path)
    if path.is_file():
        return path.suffix.lower() in BAG_FILE_SUFFIXES
    return path.is_dir() and (path / "metadata.yaml").is_file()


def _reader_errors() -> tuple[type[BaseException], ...]:
    from rosbags.highlevel import AnyReaderError
    from rosbags.rosbag1 import ReaderError as ReaderError1
    from rosbags.rosbag2 import ReaderError as ReaderError2
    from rosbags.serde import SerdeError

    # what a damaged file makes the readers raise, besides their own errors
    return (AnyReaderError, ReaderError1, ReaderError2, SerdeError, struct.error, EOFError, ValueError,
            KeyError, IndexError, AssertionError, UnicodeDecodeError, OSError)


@contextmanager
def open_bag(path: Path):
    """An open ``rosbags.highlevel.AnyReader``; every reader failure becomes one DatasetError line."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    if not path.exists():
        raise DatasetError(f"{path}: no such file or folder (a ROS bag)")
    ros1 = path.is_file() and path.suffix.lower() == ".bag"
    store = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    errors = _reader_errors()
    try:
        reader = AnyReader([path], default_typestore=store)
        reader.open()
    except errors as exc:
        raise DatasetError(f"{path}: not a readable ROS bag ({_why(exc)})") from None
    try:
        yield reader
    except DatasetError:
        raise
    except errors as exc:
        raise DatasetError(f"{path}: corrupt or truncated ROS bag ({_why(exc)})") from None
    finally:
        try:
            reader.close()
        except errors:
            pass


def _why(exc: BaseException) -> str:
    text = " ".join(str(exc).split()) or exc.__class__.__name__
    return text[:200]


@dataclass(frozen=True)
class TopicSummary:
    """One topic of a bag as ``flockmap inspect`` lists it."""

    name: str
    msgtype: str
    count: int
    rate_hz: float  # from the bag's receive times; nan with fewer than two messages


def bag_topics(path: str | Path) -> list[TopicSummary]:
    """Every topic of the bag with its type, message count and rate (one pass, nothing deserialised)."""
    path = Path(path)
    with open_bag(path) as reader:
        first: dict[str, int] = {}
        last: dict[str, int] = {}
        counts: dict[str, int] = {}
        for conn, t_ns, _ in reader.messages():
            first.setdefault(conn.topic, t_ns)
            last[conn.topic] = t_ns
            counts[conn.topic] = counts.get(conn.topic, 0) + 1
        out = []
        for name, info in reader.topics.items():
            n = counts.get(name, 0)
            span = (last.get(name, 0) - first.get(name, 0)) * 1e-9
            rate = (n - 1) / span if n > 1 and span > 0 else math.nan
            out.append(TopicSummary(name, str(info.msgtype), n, rate))
    return out


def choose_topic(path: Path, topics: dict[str, str], msgtype: str, wanted: str | None, flag: str,
                 required: bool) -> str | None:
    """The topic of type ``msgtype``: ``wanted`` if given (checked), else the only one; else one error line."""
    candidates = sorted(name for name, typ in topics.items() if typ == msgtype)
    short = msgtype.replace("/msg/", "/")
    listed = ", ".join(candidates) if candidates else "none"
    if wanted is not None:
        if wanted not in topics:
            raise DatasetError(f"{path}: no topic {wanted!r} ({flag}); {short} topics: {listed}")
        if topics[wanted] != msgtype:
            raise DatasetError(f"{path}: topic {wanted!r} ({flag}) is a {topics[wanted].replace('/msg/', '/')}, not a {short}; "
                               f"{short} topics: {listed}")
        return wanted
    if len(candidates) == 1:
        return candidates[0]
    if not candidates:
        if required:
            others = ", ".join(f"{n} ({t})" for n, t in sorted(topics.items())) or "none"
            raise DatasetError(f"{path}: no {short} topic (topics: {others})")
        return None
    raise DatasetError(f"{path}: {len(candidates)} {short} topics ({listed}); choose one with {flag}")


def header_stamp_ns(raw: bytes | memoryview, ros1: bool) -> int:
    """``header.stamp`` of a serialised message that starts with a std_msgs/Header, in ns.

    ROS1: ``uint32 seq, uint32 sec, uint32 nsec``; CDR: a 4-byte encapsulation header (byte 1 says
    the byte order), then ``int32 sec, uint32 nanosec``. Both put the stamp in bytes 4..12.
    """
    if ros1:
        sec, nsec = struct.unpack_from("<II", raw, 4)
    else:
        order = "<" if raw[1] == 1 else ">"
        sec, nsec = struct.unpack_from(order + "iI", raw, 4)
    return sec * 1_000_000_000 + nsec


def _increasing(path: Path, topic: str, stamps_ns, what: str, rule: str) -> np.ndarray:
    """``stamps_ns`` as int64, or one line naming the first message whose stamp does not increase."""
    t_ns = np.asarray(stamps_ns, dtype=np.int64)
    bad = np.flatnonzero(np.diff(t_ns) <= 0)
    if bad.size:
        i = int(bad[0]) + 1
        raise DatasetError(f"{path}: {topic} message {i}: {what} {t_ns[i] * 1e-9:.9f} s is not after the "
                           f"previous {t_ns[i - 1] * 1e-9:.9f} s; {rule}")
    return t_ns


def _imu_samples(path: Path, topic: str, stamps_ns: list[int], rows: list[list[float]], cfg: DatasetConfig
                 ) -> tuple[ImuSamples, list[tuple[float, float]]]:
    t_ns = _increasing(path, topic, stamps_ns, "IMU stamp", "IMU stamps must be strictly increasing")
    v = np.asarray(rows, dtype=np.float64).reshape(-1, 6)
    v[:, 3:] *= cfg.imu_accel_scale
    g = float(np.median(np.linalg.norm(v[:, 3:], axis=1))) if len(v) else math.nan
    if 0.5 < g < 2.0:
        log.warning("%s: %s: the median specific force is %.2f: in g, not m/s^2 (Livox IMUs report g)? "
                    "Set dataset.imu_accel_scale: 9.80665", path, topic, g)
    if not np.isfinite(v).all():
        i = int(np.flatnonzero(~np.isfinite(v).all(axis=1))[0])
        raise DatasetError(f"{path}: {topic} message {i}: non-finite angular velocity or acceleration")
    bad_rows = implausible(v[:, :3], v[:, 3:])
    if bad_rows.any():
        raise DatasetError(f"{path}: {topic} message {int(np.argmax(bad_rows))}: a rate beyond {MAX_GYRO_RAD_S:g} rad/s "
                           f"or a specific force beyond {MAX_ACCEL_M_S2:g} m/s^2 (a corrupt sample)")
    t = t_ns / 1e9
    samples = ImuSamples(t=t, gyro=v[:, :3].copy(), accel=v[:, 3:].copy())
    gaps: list[tuple[float, float]] = []
    if len(t_ns) > 2:
        dt = np.diff(t_ns)
        period = float(np.median(dt)) * 1e-9
        idx = np.flatnonzero(dt * 1e-9 > cfg.imu_gap_factor * period)
        gaps = [(float(t[i]), float(dt[i]) * 1e-9) for i in idx]
        if gaps and not cfg.allow_imu_gaps:
            start, length = gaps[0]
            raise DatasetError(f"{path}: {topic}: IMU gap of {length:.3f} s at t={start:.3f} s (nominal period "
                               f"{period:.4f} s, {len(gaps)} in all); pass --allow-imu-gaps to predict through gaps")
        for start, length in gaps[:_MAX_GAP_WARNINGS]:
            log.warning("%s: %s: IMU gap of %.3f s at t=%.3f s; predicting through it with constant velocity",
                        path, topic, length, start)
    return samples, gaps


def _frame_name(frame_id: str) -> str:
    return str(frame_id).strip().lstrip("/")


def static_transforms(messages) -> dict[tuple[str, str], np.ndarray]:
    """``{(parent, child): T_parent_child}`` of deserialised ``tf2_msgs/TFMessage`` messages."""
    out: dict[tuple[str, str], np.ndarray] = {}
    for msg in messages:
        for tf in msg.transforms:
            r, t = tf.transform.rotation, tf.transform.translation
            q = np.array([r.x, r.y, r.z, r.w], dtype=np.float64)
            if not (np.isfinite(q).all() and np.linalg.norm(q) > 1e-9 and np.isfinite([t.x, t.y, t.z]).all()):
                continue
            out[(_frame_name(tf.header.frame_id), _frame_name(tf.child_frame_id))] = \
                se3.from_quat_translation(q / np.linalg.norm(q), [t.x, t.y, t.z])
    return out


def transform_between(transforms: dict[tuple[str, str], np.ndarray], target: str, source: str) -> np.ndarray | None:
    """``T_target_source`` composed through the static tf tree (either direction per edge), or None."""
    edges: dict[str, list[tuple[str, np.ndarray]]] = {}
    for (parent, child), T in transforms.items():
        edges.setdefault(parent, []).append((child, T))  # T_parent_child: child -> parent
        edges.setdefault(child, []).append((parent, se3.inv(T)))
    seen, frontier = {target}, [(target, np.eye(4))]  # (frame f, T_target_f)
    while frontier:
        frame, T_target_frame = frontier.pop(0)
        if frame == source:
            return T_target_frame
        for nxt, T_frame_nxt in edges.get(frame, []):
            if nxt not in seen:
                seen.add(nxt)
                frontier.append((nxt, T_target_frame @ T_frame_nxt))
    return None


class RosbagDataset:
    """A LiDAR (+IMU) sequence from a ROS bag, streamed message by message (see the module doc)."""

    info: DatasetInfo

    def __init__(self, path: str | Path, cfg: DatasetConfig):
        path = Path(path)
        if not is_rosbag(path):
            raise DatasetError(f"{path}: not a ROS bag (a .bag, .db3 or .mcap file, or a folder with metadata.yaml)")
        self.path = path
        self.skip_bad_frames = cfg.skip_bad_frames
        self.skipped: list[tuple[Path, str]] = []
        self.first = 0
        self.extrinsics_topic: str | None = None  # /tf_static when T_imu_sensor came from it
        self.ros1 = path.is_file() and path.suffix.lower() == ".bag"
        with open_bag(path) as reader:
            topics = {name: str(info.msgtype) for name, info in reader.topics.items()}
            self.lidar_topic = choose_topic(path, topics, POINTCLOUD2, cfg.lidar_topic, "--lidar-topic", True)
            self.imu_topic = choose_topic(path, topics, IMU, cfg.imu_topic, "--imu-topic", False)
            wanted = [c for c in reader.connections if c.topic in (self.lidar_topic, self.imu_topic)
                      or (c.topic == TF_STATIC_TOPIC and c.msgtype == TF_MESSAGE)]
            cloud_ns: list[int] = []
            imu_ns: list[int] = []
            imu_rows: list[list[float]] = []
            tf_msgs: list = []
            frames = {"lidar": None, "imu": None}  # header.frame_id of the first message of each
            for conn, _, raw in reader.messages(connections=wanted):
                if conn.topic == self.lidar_topic:
                    cloud_ns.append(header_stamp_ns(raw, self.ros1))
                    if frames["lidar"] is None:
                        frames["lidar"] = _frame_name(reader.deserialize(raw, conn.msgtype).header.frame_id)
                elif conn.topic == TF_STATIC_TOPIC:
                    tf_msgs.append(reader.deserialize(raw, conn.msgtype))
                else:
                    msg = reader.deserialize(raw, conn.msgtype)
                    if frames["imu"] is None:
                        frames["imu"] = _frame_name(msg.header.frame_id)
                    imu_ns.append(int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec))
                    w, a = msg.angular_velocity, msg.linear_acceleration
                    imu_rows.append([w.x, w.y, w.z, a.x, a.y, a.z])
        if not cloud_ns:
            raise DatasetError(f"{path}: topic {self.lidar_topic} holds no message")
        stamps = _increasing(path, self.lidar_topic, cloud_ns, "header stamp", "frames must be in time order")
        t = stamps / 1e9
        imu, gaps = None, []
        if self.imu_topic is not None and imu_ns:
            imu, gaps = _imu_samples(path, self.imu_topic, imu_ns, imu_rows, cfg)
            if imu.t[-1] < t[0] or imu.t[0] > t[-1]:
                raise DatasetError(f"{path}: the IMU ({self.imu_topic}) covers t=[{imu.t[0]:.3f}, {imu.t[-1]:.3f}] s "
                                   f"but the clouds span [{t[0]:.3f}, {t[-1]:.3f}] s; their clocks do not match")
        T_imu_sensor = np.eye(4)
        if imu is not None:
            T_imu_sensor = self._extrinsics_from_tf(static_transforms(tf_msgs), frames, cfg)
        self.indices = list(range(len(t)))
        self.info = DatasetInfo(name=path.stem if path.is_file() else path.name, format=FORMAT, root=path,
                                timestamps=t, gt_poses=None, imu=imu, imu_gaps=gaps, T_imu_sensor=T_imu_sensor)

    def _extrinsics_from_tf(self, transforms, frames: dict, cfg: DatasetConfig) -> np.ndarray:
        """``T_imu_lidar`` from ``/tf_static`` (the Imu and PointCloud2 header frames), else the identity."""
        imu_frame, lidar_frame = frames["imu"], frames["lidar"]
        if imu_frame == lidar_frame:
            return np.eye(4)
        T = transform_between(transforms, imu_frame, lidar_frame) if transforms else None
        if T is not None:
            self.extrinsics_topic = TF_STATIC_TOPIC
            log.info("%s: T_imu_sensor from %s (%s <- %s)", self.path, TF_STATIC_TOPIC, imu_frame, lidar_frame)
            return T
        if cfg.extrinsics is None:
            why = f"no {TF_STATIC_TOPIC} in the bag" if not transforms else \
                f"{TF_STATIC_TOPIC} does not link frame {imu_frame!r} (Imu) to {lidar_frame!r} (PointCloud2)"
            log.warning("%s: %s: taking the LiDAR to sit at the IMU (T_imu_sensor = identity); pass --extrinsics",
                        self.path, why)
        return np.eye(4)

    def start_at(self, first: int) -> None:
        """Drop the first ``first`` frames (``dataset.start_frame``); their clouds are never decoded."""
        if first >= len(self):
            raise DatasetError(f"{self.path}: start frame {first}, but {self.lidar_topic} holds only {len(self)} frames")
        self.first += first
        self.indices = self.indices[first:]
        self.info.timestamps = self.info.timestamps[first:]

    def __len__(self) -> int:
        return len(self.info.timestamps)

    def __iter__(self) -> Iterator[Frame]:
        info = self.info
        imu = info.imu if info.has_imu else None
        self.skipped = []
        prev_t = -math.inf
        with open_bag(self.path) as reader:
            conns = [c for c in reader.connections if c.topic == self.lidar_topic]
            k = -1
            for conn, _, raw in reader.messages(connections=conns):
                k += 1
                if k < self.first:
                    continue
                t = float(info.timestamps[k - self.first])
                where = f"{self.path}: {self.lidar_topic} message {k}"
                try:
                    cloud = decode(reader.deserialize(raw, conn.msgtype), where)
                    if len(cloud.points) == 0:
                        raise DatasetError(f"{where}: no finite point")
                except DatasetError as exc:
                    if not self.skip_bad_frames:
                        raise
                    log.warning("skipping frame %d (t=%.3f s): %s", k, t, exc)
                    self.skipped.append((self.path, str(exc)))
                    continue
                frame_imu = imu.between(prev_t, t) if imu is not None else ImuSamples.empty()
                prev_t = t
                yield Frame(index=k, timestamp=t, points=cloud.points, intensity=cloud.intensity, imu=frame_imu,
                            T_world_sensor_gt=None, source=self.path, point_times=cloud.point_times)


__all__ = ["RosbagDataset", "is_rosbag", "bag_topics", "choose_topic", "header_stamp_ns", "open_bag"]
