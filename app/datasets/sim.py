"""The ``flockmap-sim`` format, written by ``flockmap simulate``.

Layout::

    DATA/
      meta.yaml          format: flockmap-sim; T_imu_lidar: 4x4 nested list;
                         imu: {accel_noise_density, gyro_noise_density, accel_bias_random_walk,
                               gyro_bias_random_walk, rate_hz}
      scans/000000.bin   KITTI-style float32 x, y, z, intensity, in the LiDAR frame
      times.txt          one scan time (s) a line; line k belongs to scans/<k>.bin
      imu.csv            EuRoC layout, ns
      groundtruth.txt    TUM "t tx ty tz qx qy qz qw" of T_world_lidar, one per scan, '#' header
      point_times/000000.bin  with ``motion_distortion: true`` only: float32 seconds of each point of
                         the scan of the same name from its stamp (the sweep's end), into
                         ``Frame.point_times``
      dynamic/labels/    (``simulate --dynamic``) NNNNNN.npy per scan: int16 mover index per point,
                         -1 static; ``Frame.dynamic`` is ``labels >= 0`` (for evaluation: the
                         mappers never see it)

The sensor is the LiDAR: ``DatasetInfo.T_imu_sensor`` is ``T_imu_lidar``. Frame index = the
integer file stem (so a missing scan leaves the others' times right).
"""

from __future__ import annotations

import logging
import math
from pathlib import Path

import numpy as np
import yaml

from flockmap.config import DatasetConfig
from flockmap.datasets.base import DatasetInfo
from flockmap.errors import CloudFileError
from flockmap.datasets.generic import ScanSequence, check_rigid, gt_for_scans, indexed_bin_scans, load_imu, read_tum, require_folder
from flockmap.errors import DatasetError
from flockmap.fusion.imu import ImuNoise

log = logging.getLogger(__name__)

FORMAT = "flockmap-sim"
_NOISE_KEYS = ("accel_noise_density", "gyro_noise_density", "accel_bias_random_walk", "gyro_bias_random_walk")


def read_meta(path: Path) -> dict:
    if not path.is_file():
        raise DatasetError(f"{path}: no such file (a flockmap-sim dataset starts with meta.yaml)")
    try:
        meta = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        raise DatasetError(f"{path}: not valid YAML ({str(exc).splitlines()[0]})") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise DatasetError(f"{path}: cannot read ({exc})") from None
    if not isinstance(meta, dict):
        raise DatasetError(f"{path}: must hold a mapping")
    return meta


def meta_number(section: dict, key: str, path: Path, where: str) -> float:
    if key not in section:
        raise DatasetError(f"{path}: missing key {where}{key}")
    try:
        v = float(section[key])
    except (TypeError, ValueError):
        raise DatasetError(f"{path}: {where}{key} must be a number, got {section[key]!r}") from None
    if not math.isfinite(v) or v < 0:
        raise DatasetError(f"{path}: {where}{key} must be a finite number >= 0, got {v}")
    return v


def meta_transform(meta: dict, key: str, meta_path: Path) -> np.ndarray:
    """The rigid 4x4 ``meta[key]`` (a nested list), checked."""
    if key not in meta:
        raise DatasetError(f"{meta_path}: missing key {key}")
    try:
        T = np.array(meta[key], dtype=np.float64)
    except (TypeError, ValueError):
        raise DatasetError(f"{meta_path}: {key} must be a 4x4 nested list of numbers") from None
    return check_rigid(T, f"{meta_path}: {key}")


def meta_imu(meta: dict, meta_path: Path) -> tuple[ImuNoise, float]:
    """The ``imu`` section: (noise densities, rate in Hz)."""
    imu_meta = meta.get("imu")
    if not isinstance(imu_meta, dict):
        raise DatasetError(f"{meta_path}: missing section imu")
    noise = ImuNoise(**{k: meta_number(imu_meta, k, meta_path, "imu.") for k in _NOISE_KEYS})
    return noise, meta_number(imu_meta, "rate_hz", meta_path, "imu.")


def load_sim_imu(imu_path: Path, cfg: DatasetConfig, t: np.ndarray, rate_hz: float):
    """``imu.csv`` of a simulator folder (or (None, []) without one), its rate checked against meta.yaml."""
    if not imu_path.exists():
        return None, []
    imu, gaps = load_imu(imu_path, cfg, t)
    if len(imu) > 1 and rate_hz > 0:
        measured = 1.0 / float(np.median(np.diff(imu.t)))
        if abs(measured - rate_hz) > 0.1 * rate_hz:
            log.warning("%s: IMU runs at %.1f Hz, meta.yaml says %.1f Hz", imu_path, measured, rate_hz)
    return imu, gaps


def read_sim_meta(root: Path, fmt: str) -> tuple[Path, dict]:
    """``meta.yaml`` of a simulator folder whose ``format`` must be ``fmt``."""
    meta_path = root / "meta.yaml"
    meta = read_meta(meta_path)
    if meta.get("format") != fmt:
        raise DatasetError(f"{meta_path}: format is {meta.get('format')!r}, expected {fmt!r}")
    return meta_path, meta


class SimDataset(ScanSequence):
    def __init__(self, root: str | Path, cfg: DatasetConfig):
        root = require_folder(root)
        meta_path, meta = read_sim_meta(root, FORMAT)
        T_imu_lidar = meta_transform(meta, "T_imu_lidar", meta_path)
        noise, rate_hz = meta_imu(meta, meta_path)

        scans, stems, t = indexed_bin_scans(root / "scans", root / "times.txt")

        gt_poses = None
        gt_path = root / "groundtruth.txt"
        if gt_path.exists():
            t_gt, T_gt = read_tum(gt_path)
            gt_poses = gt_for_scans(t, t_gt, T_gt, gt_path)
        else:
            log.warning("%s: no groundtruth.txt", root)

        imu, gaps = load_sim_imu(root / "imu.csv", cfg, t, rate_hz)
        info = DatasetInfo(
            name=root.name, format=FORMAT, root=root, timestamps=t, gt_poses=gt_poses,
            imu=imu, T_imu_sensor=T_imu_lidar, imu_noise=noise, imu_gaps=gaps,
        )
        self._point_times = None
        if meta.get("motion_distortion") is True:
            self._point_times = root / "point_times"
            if not self._point_times.is_dir():
                raise DatasetError(f"{meta_path}: motion_distortion is true but {self._point_times} is missing")
        super().__init__(info, scans, stems, cfg.skip_bad_frames)
        labels = root / "dynamic" / "labels"
        self.labels_dir = labels if labels.is_dir() else None

    def read_sensor(self, k: int) -> dict:
        sensor = super().read_sensor(k)
        if self._point_times is not None:
            path = self._point_times / self.scans[k].name
            if not path.is_file():
                raise CloudFileError(f"{path}: no such file (the per-point times of {self.scans[k].name})")
            s = np.fromfile(path, dtype="<f4").astype(np.float64)
            if len(s) != len(sensor["points"]) or not np.isfinite(s).all():
                raise CloudFileError(f"{path}: holds {len(s)} times, expected {len(sensor['points'])} finite ones "
                                     f"(one per point of {self.scans[k].name})")
            sensor["point_times"] = s
        if self.labels_dir is not None:
            path = self.labels_dir / f"{self.indices[k]:06d}.npy"
            try:
                labels = np.load(path, allow_pickle=False)
            except (OSError, ValueError) as exc:
                raise DatasetError(f"{path}: cannot read the dynamic labels ({exc})") from None
            if labels.shape != (len(sensor["points"]),):
                raise DatasetError(f"{path}: {labels.shape} labels for {len(sensor['points'])} points of "
                                   f"{self.scans[k].name}")
            sensor["dynamic"] = labels >= 0
        return sensor
