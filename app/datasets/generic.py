"""The ``generic`` format: a folder of scans, plus the machinery every loader shares.

Layout (only the scans are required)::

    DATA/                       scans here, or in DATA/scans/
      *.ply | *.pcd | *.bin | *.npy | *.xyz   one extension per folder, sorted by name
      times.txt                 one timestamp (s) a line, one per scan
      groundtruth.txt           TUM "t tx ty tz qx qy qz qw" of T_world_sensor, '#' comments
      poses.txt                 or KITTI format: one 3x4 row-major T_world_sensor a line, one per scan
      imu.csv                   EuRoC layout (see flockmap.datasets.imu_csv)
      T_imu_sensor.txt          4x4 extrinsic, identity when absent

Timestamps: ``times.txt`` if present; else the file stems when all are integers of >= 13 digits
(nanoseconds, e.g. ROS bag dumps); else the ground-truth timestamps when there is one pose per
scan; else ``index / dataset.default_rate_hz`` with a warning. Ground truth is associated to scans
by nearest timestamp within :data:`GT_MAX_TIME_DIFF`.

The shared pieces used by the other loaders (``sim``, ``kitti``) live here too:
:class:`ScanSequence` (lazy frame iteration, bad-frame skipping, IMU slicing) and the small text
readers (:func:`read_times`, :func:`read_tum`, :func:`read_matrix4`).
"""

from __future__ import annotations

import logging
import math
from pathlib import Path
from typing import Iterator

import numpy as np

from flockmap.config import DatasetConfig
from flockmap.datasets.base import DatasetInfo, Frame
from flockmap.datasets.imu_csv import load_imu_csv
from flockmap.datasets.textfile import read_text_file
from flockmap.io import trajectory as trajectory_io
from flockmap.errors import DatasetError
from flockmap.fusion.imu import ImuSamples
from flockmap.geometry import se3
from flockmap.io.clouds import CLOUD_EXTENSIONS, check_cloud_file, read_points
from flockmap.io.extrinsics import parse_floats, read_extrinsics
from flockmap.errors import CloudFileError

log = logging.getLogger(__name__)

FORMAT = "generic"
GT_MAX_TIME_DIFF = 0.01  # s, TUM association tolerance (evo's default)
NS_STEM_MIN_DIGITS = 13


# --------------------------------------------------------------------------- text readers


def _data_lines(path: Path) -> list[tuple[int, str]]:
    """(line number, stripped text) of the non-empty, non-'#' lines of a text file."""
    text = read_text_file(path)
    out = []
    for lineno, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if line and not line.startswith("#"):
            out.append((lineno, line))
    return out


def _floats(path: Path, lineno: int, line: str, ncols: int, what: str) -> list[float]:
    return parse_floats(path, lineno, line, ncols, what, DatasetError)


def check_increasing(t: np.ndarray, path: Path, lines: list[int] | None = None, what: str = "timestamp") -> None:
    """Raise naming ``path`` and the line of the first timestamp not after its predecessor."""
    bad = np.flatnonzero(np.diff(t) <= 0)
    if bad.size:
        i = int(bad[0]) + 1
        where = f"line {lines[i]}" if lines is not None else f"entry {i + 1}"
        kind = "duplicate" if t[i] == t[i - 1] else "goes backwards"
        raise DatasetError(
            f"{path} {where}: {what} {t[i]:.9g} {kind} (previous {t[i - 1]:.9g}); "
            "timestamps must be strictly increasing"
        )


def read_times(path: str | Path) -> np.ndarray:
    """One timestamp (s) a line; must be finite and strictly increasing."""
    path = Path(path)
    rows = _data_lines(path)
    if not rows:
        raise DatasetError(f"{path}: empty (no timestamps)")
    t = np.array([_floats(path, n, line, 1, "one timestamp in seconds")[0] for n, line in rows])
    check_increasing(t, path, [n for n, _ in rows])
    return t


def read_tum(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """TUM trajectory -> (t (K,), T_world_sensor (K,4,4)); strictly increasing t (flockmap.io.trajectory)."""
    traj = trajectory_io.read_tum(path)
    return traj.timestamps, traj.poses


def read_matrix4(path: str | Path) -> np.ndarray:
    """A rigid 4x4 transform as 4 lines of 4 numbers (or 3 lines: the top 3x4 block): the reader
    of ``--extrinsics`` (:func:`flockmap.io.extrinsics.read_extrinsics`), with 3x4 allowed."""
    return read_extrinsics(path, allow_3x4=True)


def read_kitti_poses(path: Path, n_scans: int, folder: Path) -> np.ndarray:
    """KITTI-format ground truth: one 3x4 row-major ``T_world_sensor`` a line, line k for scan k."""
    poses = trajectory_io.read_kitti(path).poses
    if len(poses) != n_scans:
        raise DatasetError(f"{path}: {len(poses)} poses for {n_scans} scans in {folder} "
                           "(KITTI-format poses pair with the scans by line: one 3x4 row per scan)")
    return poses


def check_rigid(T, where: str | Path, atol: float = 1e-4) -> np.ndarray:
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4):
        raise DatasetError(f"{where}: transform has shape {T.shape}, expected 4x4")
    if not se3.is_rigid(T, atol=atol):
        raise DatasetError(f"{where}: not a rigid transform (rotation block not orthonormal or last row not 0 0 0 1)")
    return T


def associate(t_query: np.ndarray, t_ref: np.ndarray, max_diff: float = GT_MAX_TIME_DIFF) -> np.ndarray:
    """For each query time the index of the nearest reference time within ``max_diff``, else -1."""
    j = np.clip(np.searchsorted(t_ref, t_query), 1, len(t_ref) - 1) if len(t_ref) > 1 else np.zeros(len(t_query), int)
    if len(t_ref) > 1:
        left_closer = np.abs(t_query - t_ref[j - 1]) <= np.abs(t_query - t_ref[j])
        j = np.where(left_closer, j - 1, j)
    ok = np.abs(t_query - t_ref[j]) <= max_diff
    return np.where(ok, j, -1)


def gt_for_scans(
    t_scans: np.ndarray, t_gt: np.ndarray, T_gt: np.ndarray, path: Path
) -> np.ndarray | None:
    """GT poses (K,4,4) associated to scan times, or None (with a warning) when some scan has none."""
    j = associate(t_scans, t_gt)
    missing = int((j < 0).sum())
    if missing:
        first = float(t_scans[np.flatnonzero(j < 0)[0]])
        log.warning(
            "%s: ignoring the ground truth: %d of %d scans have no pose within %.3f s (first at t=%.3f s)",
            path, missing, len(t_scans), GT_MAX_TIME_DIFF, first,
        )
        return None
    return T_gt[j].copy()


def load_imu(path: Path, cfg: DatasetConfig, t_scans: np.ndarray) -> tuple[ImuSamples, list[tuple[float, float]]]:
    """Load an IMU CSV and check that its clock overlaps the scans' (a unit/offset mistake otherwise)."""
    samples, gaps = load_imu_csv(path, cfg.imu_gap_factor, cfg.allow_imu_gaps)
    t0, t1 = float(t_scans[0]), float(t_scans[-1])
    i0, i1 = float(samples.t[0]), float(samples.t[-1])
    if i1 < t0 or i0 > t1:
        raise DatasetError(
            f"{path}: the IMU covers t=[{i0:.3f}, {i1:.3f}] s but the scans span [{t0:.3f}, {t1:.3f}] s; "
            "their clocks do not match (check units: IMU in ns, scan times in s)"
        )
    if i0 > t0 or i1 < t1:
        log.warning(
            "%s: the IMU covers t=[%.3f, %.3f] s, only part of the scans' [%.3f, %.3f] s",
            path, i0, i1, t0, t1,
        )
    return samples, gaps


# --------------------------------------------------------------------------- frame stream


class ScanSequence:
    """A list of scan files with their timestamps, streamed as :class:`Frame` objects.

    Scans are read one per frame in ``__iter__``. With ``skip_bad_frames`` a scan that cannot be
    read (CloudFileError) is logged and dropped; its IMU samples go to the next kept frame, so
    each frame's ``imu`` always spans ``(previous kept frame, this frame]``. ``len()`` counts the
    listed scans; ``skipped`` lists ``(path, reason)`` of the scans dropped by the last pass.
    Other sensors (the RGB-D loaders) override :meth:`check_files` and :meth:`read_sensor`;
    ``scans`` then holds each frame's main file (its ``Frame.source``).
    """

    info: DatasetInfo

    def __init__(self, info: DatasetInfo, scans: list[Path], indices: list[int], skip_bad_frames: bool):
        if len(scans) != len(info.timestamps) or len(scans) != len(indices):
            raise AssertionError("scans, indices and timestamps must have the same length")
        self.info = info
        self.scans = list(scans)
        self.indices = list(indices)
        self.skip_bad_frames = skip_bad_frames
        self.skipped: list[tuple[Path, str]] = []
        self.first = 0  # frames dropped by start_at: frame k of the lists is info.timestamps[k - first]
        if not skip_bad_frames:
            self.check_files()

    def start_at(self, first: int) -> None:
        """Drop the first ``first`` frames (``dataset.start_frame``): they are never read."""
        if first >= len(self):
            raise DatasetError(f"{self.info.root}: start frame {first}, but the sequence has only {len(self)} frames")
        self.first += first
        self.info.timestamps = self.info.timestamps[first:]
        if self.info.gt_poses is not None:
            self.info.gt_poses = self.info.gt_poses[first:]

    def check_files(self) -> None:
        """Cheap checks (stat only) of every frame's files: fail before the first frame, not at frame 4000."""
        for p in self.scans:
            check_cloud_file(p)

    def read_sensor(self, k: int) -> dict:
        """The sensor fields of frame ``k`` as :class:`Frame` keywords; raises CloudFileError/DatasetError."""
        points, intensity = read_points(self.scans[k])
        return {"points": points, "intensity": intensity}

    def __len__(self) -> int:
        return len(self.scans) - self.first

    def __iter__(self) -> Iterator[Frame]:
        info = self.info
        imu = info.imu if info.has_imu else None
        prev_t = -math.inf
        self.skipped = []
        for k, (path, index) in enumerate(zip(self.scans, self.indices)):
            if k < self.first:
                continue
            t = float(info.timestamps[k - self.first])
            try:
                sensor = self.read_sensor(k)
            except (CloudFileError, DatasetError) as exc:
                if not self.skip_bad_frames:
                    raise
                log.warning("skipping frame %d (t=%.3f s): %s", index, t, exc)
                self.skipped.append((path, str(exc)))
                continue
            frame_imu = imu.between(prev_t, t) if imu is not None else ImuSamples.empty()
            prev_t = t
            gt = info.gt_poses[k - self.first].copy() if info.gt_poses is not None else None
            yield Frame(index=index, timestamp=t, imu=frame_imu, T_world_sensor_gt=gt, source=path, **sensor)


def require_folder(path: str | Path) -> Path:
    path = Path(path)
    if not path.exists():
        raise DatasetError(f"{path}: no such folder")
    if not path.is_dir():
        raise DatasetError(f"{path}: not a folder (a dataset is a folder of scans and metadata)")
    return path


def indexed_bin_scans(scan_dir: Path, times_path: Path) -> tuple[list[Path], list[int], np.ndarray]:
    """``NNNNNN.bin`` scans sorted by index, their indices, and their times from ``times_path``.

    The file name is the line of ``times_path`` (KITTI's and the simulator's layout), so a
    folder may start at any index.
    """
    if not scan_dir.is_dir():
        raise DatasetError(f"{scan_dir}: no such folder")
    scans = [p for p in scan_dir.iterdir() if p.suffix.lower() == ".bin" and not p.name.startswith(".")]
    if not scans:
        raise DatasetError(f"{scan_dir}: no .bin scans")
    bad = [p.name for p in scans if not (p.stem.isascii() and p.stem.isdigit())]
    if bad:
        raise DatasetError(f"{scan_dir}: scan file {bad[0]} is not named by its index (000000.bin, ...)")
    scans.sort(key=lambda p: int(p.stem))
    stems = [int(p.stem) for p in scans]
    all_t = read_times(times_path)
    if stems[-1] >= len(all_t):
        raise DatasetError(
            f"{times_path}: {len(all_t)} timestamps, but scans go up to {scans[-1].name} (needs {stems[-1] + 1})"
        )
    return scans, stems, all_t[stems]


def list_clouds(folder: Path) -> list[Path]:
    """The point-cloud files directly in ``folder`` (any known extension)."""
    return [p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in CLOUD_EXTENSIONS and not p.name.startswith(".")]


def scan_folder(root: Path) -> Path | None:
    """Where a generic dataset keeps its scans: ``root`` itself, or ``root/scans``."""
    if list_clouds(root):
        return root
    sub = root / "scans"
    if sub.is_dir() and list_clouds(sub):
        return sub
    return None


# --------------------------------------------------------------------------- the generic loader


class GenericDataset(ScanSequence):
    def __init__(self, root: str | Path, cfg: DatasetConfig):
        root = require_folder(root)
        folder = scan_folder(root)
        if folder is None:
            raise DatasetError(f"{root}: no point-cloud files ({', '.join(CLOUD_EXTENSIONS)}) here or in scans/")
        scans = list_clouds(folder)
        exts = sorted({p.suffix.lower() for p in scans})
        if len(exts) > 1:
            raise DatasetError(f"{folder}: mixed scan extensions ({', '.join(exts)}); keep one format per folder")
        stems = [p.stem for p in scans]
        int_stems = all(s.isascii() and s.isdigit() for s in stems)
        scans.sort(key=(lambda p: (int(p.stem), p.name)) if int_stems else (lambda p: p.name))
        stems = [p.stem for p in scans]
        n = len(scans)

        times_path, gt_path = root / "times.txt", root / "groundtruth.txt"
        gt = read_tum(gt_path) if gt_path.exists() else None
        gt_poses = None
        real_times = True
        if times_path.exists():
            t = read_times(times_path)
            if len(t) != n:
                raise DatasetError(f"{times_path}: {len(t)} timestamps for {n} scans in {folder}")
        elif int_stems and all(len(s) >= NS_STEM_MIN_DIGITS for s in stems):
            t = np.array([int(s) for s in stems], dtype=np.int64) / 1e9
            check_increasing(t, folder, what="file-name timestamp")
        elif gt is not None and len(gt[0]) == n:
            t = gt[0].copy()
            gt_poses = gt[1].copy()
        else:
            rate = cfg.default_rate_hz
            log.warning(
                "%s: no times.txt, no nanosecond file names, no one-pose-per-scan ground truth: "
                "assuming %.1f Hz (dataset.default_rate_hz)", root, rate,
            )
            t = np.arange(n, dtype=np.float64) / rate
            real_times = False

        if gt is not None and gt_poses is None:
            if real_times:
                gt_poses = gt_for_scans(t, gt[0], gt[1], gt_path)
            else:
                log.warning("%s: ignoring it: %d poses for %d scans and the scans have no timestamps", gt_path, len(gt[0]), n)
        kitti_path = root / "poses.txt"
        if kitti_path.exists():
            if gt is not None:
                log.warning("%s: ignoring it: %s is the ground truth", kitti_path, gt_path.name)
            else:
                gt_poses = read_kitti_poses(kitti_path, n, folder)

        imu, gaps = None, []
        imu_path = root / "imu.csv"
        if imu_path.exists():
            if real_times:
                imu, gaps = load_imu(imu_path, cfg, t)
            else:
                log.warning("%s: ignoring it: the scans have no timestamps to align it with", imu_path)
        T_imu_sensor = read_matrix4(root / "T_imu_sensor.txt") if (root / "T_imu_sensor.txt").exists() else np.eye(4)

        info = DatasetInfo(
            name=root.name, format=FORMAT, root=root, timestamps=t, gt_poses=gt_poses,
            imu=imu, T_imu_sensor=T_imu_sensor, imu_noise=None, imu_gaps=gaps,
        )
        super().__init__(info, scans, list(range(n)), cfg.skip_bad_frames)
