"""Write a LiDAR dataset (e.g. the simulator's) as a ROS bag: ``flockmap export-bag DATA BAG``.

The bag holds one ``sensor_msgs/PointCloud2`` per frame on :data:`LIDAR_TOPIC` (float32 ``x y z
intensity``, plus the per-point times when the frames carry them, in the convention of
``time_field``: see :mod:`flockmap.datasets.pointcloud2`) and one ``sensor_msgs/Imu`` per IMU
sample on :data:`IMU_TOPIC` (orientation unknown: covariance[0] = -1), and the dataset's
``T_imu_sensor`` on ``/tf_static`` (parent frame ``imu``, child ``lidar``, the frame ids of the
Imu and PointCloud2 headers), where the reader finds it. Every message is recorded at
its header stamp, in time order. ``BAG`` ending in ``.bag`` is a ROS1 bag (Noetic types); any
other name is a ROS2 bag folder (Humble types) in ``sqlite3`` or ``mcap`` storage. The bag is
written beside its final name and renamed into place when complete; an existing one is refused.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path
from typing import Iterable

import numpy as np
from tqdm import tqdm

from flockmap.datasets.base import Dataset, Frame
from flockmap.datasets.pointcloud2 import encode_fields
from flockmap.errors import OutputError
from flockmap.fusion.imu import ImuSamples

LIDAR_TOPIC = "/points"
IMU_TOPIC = "/imu"
STORAGES = ("sqlite3", "mcap")
_CLOUD = "sensor_msgs/msg/PointCloud2"
_IMU = "sensor_msgs/msg/Imu"
_TF = "tf2_msgs/msg/TFMessage"
TF_STATIC_TOPIC = "/tf_static"


def _ns(t: float) -> int:
    return int(round(t * 1e9))


class _BagSink:
    """One rosbags writer (ROS1 or ROS2) and the message types of its typestore."""

    def __init__(self, path: Path, ros1: bool, storage: str, compress: bool = False):
        from rosbags.typesys import Stores, get_typestore

        self.ros1 = ros1
        self.ts = get_typestore(Stores.ROS1_NOETIC if self.ros1 else Stores.ROS2_HUMBLE)
        if self.ros1:
            from rosbags.rosbag1 import Writer

            self.writer = Writer(path)
            if compress:
                self.writer.set_compression(Writer.CompressionFormat.LZ4)
        else:
            from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer

            plugin = {"sqlite3": StoragePlugin.SQLITE3, "mcap": StoragePlugin.MCAP}[storage]
            self.writer = Writer(path, version=9, storage_plugin=plugin)
            if compress:
                self.writer.set_compression(CompressionMode.MESSAGE, CompressionFormat.ZSTD)
        if _TF not in self.ts.types:  # rosbags' ROS1 store lacks tf2_msgs: its one-line definition
            from rosbags.typesys import get_types_from_msg

            self.ts.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms", _TF))
        self.writer.open()
        self.cloud = self.writer.add_connection(LIDAR_TOPIC, _CLOUD, typestore=self.ts)
        self.imu = self.writer.add_connection(IMU_TOPIC, _IMU, typestore=self.ts)
        self.tf = None
        self.seq = {"cloud": 0, "imu": 0, "tf": 0}

    def header(self, t: float, frame_id: str, kind: str):
        T = self.ts.types
        ns = _ns(t)
        stamp = T["builtin_interfaces/msg/Time"](sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)
        if self.ros1:
            self.seq[kind] += 1
            return T["std_msgs/msg/Header"](seq=self.seq[kind] - 1, stamp=stamp, frame_id=frame_id)
        return T["std_msgs/msg/Header"](stamp=stamp, frame_id=frame_id)

    def _write(self, conn, t: float, msg, msgtype: str) -> None:
        data = self.ts.serialize_ros1(msg, msgtype) if self.ros1 else self.ts.serialize_cdr(msg, msgtype)
        self.writer.write(conn, _ns(t), data)

    def write_cloud(self, frame: Frame, time_field: str | None) -> None:
        T = self.ts.types
        times = frame.point_times if time_field is not None else None
        fields, step, data = encode_fields(frame.points, frame.intensity, times, frame.timestamp,
                                           time_field if times is not None else None)
        msg = T[_CLOUD](
            header=self.header(frame.timestamp, "lidar", "cloud"), height=1, width=len(frame.points),
            fields=[T["sensor_msgs/msg/PointField"](name=n, offset=o, datatype=d, count=c) for n, o, d, c in fields],
            is_bigendian=False, point_step=step, row_step=step * len(frame.points),
            data=np.frombuffer(data, dtype=np.uint8), is_dense=True,
        )
        self._write(self.cloud, frame.timestamp, msg, _CLOUD)

    def write_tf_static(self, t: float, T_imu_lidar: np.ndarray) -> None:
        """``T_imu_lidar`` on ``/tf_static``: parent ``imu``, child ``lidar`` (the headers' frame ids)."""
        from flockmap.geometry import se3

        T = self.ts.types
        if self.tf is None:
            self.tf = self.writer.add_connection(TF_STATIC_TOPIC, _TF, typestore=self.ts)
        q = se3.to_quat_xyzw(T_imu_lidar[:3, :3])
        p = T_imu_lidar[:3, 3]
        tf = T["geometry_msgs/msg/TransformStamped"](
            header=self.header(t, "imu", "tf"), child_frame_id="lidar",
            transform=T["geometry_msgs/msg/Transform"](
                translation=T["geometry_msgs/msg/Vector3"](x=float(p[0]), y=float(p[1]), z=float(p[2])),
                rotation=T["geometry_msgs/msg/Quaternion"](x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3]))))
        self._write(self.tf, t, T[_TF](transforms=[tf]), _TF)

    def write_imu(self, samples: ImuSamples) -> None:
        T = self.ts.types
        vec, cov_unknown, cov_zero = T["geometry_msgs/msg/Vector3"], np.zeros(9), np.zeros(9)
        cov_unknown[0] = -1.0
        for t, w, a in zip(samples.t, samples.gyro, samples.accel):
            msg = T[_IMU](
                header=self.header(float(t), "imu", "imu"),
                orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
                orientation_covariance=cov_unknown,
                angular_velocity=vec(x=float(w[0]), y=float(w[1]), z=float(w[2])), angular_velocity_covariance=cov_zero,
                linear_acceleration=vec(x=float(a[0]), y=float(a[1]), z=float(a[2])),
                linear_acceleration_covariance=cov_zero,
            )
            self._write(self.imu, float(t), msg, _IMU)

    def close(self) -> None:
        self.writer.close()


def check_bag_target(out: str | Path, storage: str = "sqlite3") -> Path:
    """Refuse, before any work, a bag path that exists or whose folder does not."""
    out = Path(out)
    if storage not in STORAGES:
        raise OutputError(f"{out}: unknown ROS2 storage {storage!r} (choose {', '.join(STORAGES)})")
    if out.exists() or out.is_symlink():
        raise OutputError(f"{out}: exists already; a bag is never overwritten (remove it or pick another name)")
    if not out.parent.is_dir():
        raise OutputError(f"{out.parent}: no such folder")
    if not os.access(out.parent, os.W_OK):
        raise OutputError(f"{out.parent}: not writable")
    return out


def write_bag(frames: Iterable[Frame], imu: ImuSamples | None, out: str | Path, storage: str = "sqlite3",
              time_field: str | None = "time", compress: bool = False, T_imu_lidar: np.ndarray | None = None) -> Path:
    """Write ``frames`` (LiDAR) and the IMU stream ``imu`` into the bag ``out``; returns ``out``.

    IMU samples are interleaved in time order: every sample up to a frame's stamp is written
    before its cloud, the rest after the last one. ``time_field`` names the per-point time
    convention used when a frame has ``point_times`` (None: never write them). ``compress``: lz4
    chunks (ROS1, as ``rosbag record --lz4``) or zstd messages (ROS2). ``T_imu_lidar`` (with an
    IMU) goes on ``/tf_static`` before the first message, where the reader finds it.
    """
    out = check_bag_target(out, storage)
    tmp = out.with_name(f".{out.name}.partial-{os.getpid()}")
    sink = _BagSink(tmp, out.suffix.lower() == ".bag", storage, compress)
    try:
        done = 0
        for frame in frames:
            if done == 0 and T_imu_lidar is not None and imu is not None and len(imu):
                sink.write_tf_static(min(frame.timestamp, float(imu.t[0])), T_imu_lidar)
            if imu is not None and len(imu):
                sink.write_imu(imu.between(-np.inf if done == 0 else prev_t, frame.timestamp))
            sink.write_cloud(frame, time_field)
            prev_t, done = frame.timestamp, done + 1
        if imu is not None and len(imu):
            sink.write_imu(imu.between(prev_t if done else -np.inf, np.inf))
        sink.close()
        os.replace(tmp, out)
    except BaseException:
        try:
            sink.writer.close()
        except Exception:  # noqa: BLE001 - already failing; the partial bag is removed below
            pass
        if tmp.is_dir():
            shutil.rmtree(tmp, ignore_errors=True)
        elif tmp.exists():
            tmp.unlink()
        raise
    return out


def export_bag(dataset: Dataset, out: str | Path, storage: str = "sqlite3", time_field: str | None = "time",
               progress: bool = True, compress: bool = False) -> Path:
    """``flockmap export-bag``: every frame of a LiDAR dataset, and its IMU stream, as a ROS bag."""
    if dataset.info.intrinsics is not None:
        raise OutputError(f"{dataset.info.root}: an RGB-D dataset; export-bag writes LiDAR clouds (PointCloud2) only")
    frames = tqdm(dataset, total=len(dataset), desc="export-bag", unit="scan", disable=not progress, leave=False)
    return write_bag(frames, dataset.info.imu if dataset.info.has_imu else None, out, storage, time_field, compress,
                     T_imu_lidar=dataset.info.T_imu_sensor)
