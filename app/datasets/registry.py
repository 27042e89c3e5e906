"""Dataset formats by name (``--format`` / ``dataset.format``), detection, and the one opener.

The registry is explicit: a new loader is one import and one line in :data:`FORMATS`. A loader is a
class taking ``(path, DatasetConfig)`` whose instances satisfy :class:`flockmap.datasets.base.Dataset`.
"""

from __future__ import annotations

import logging
from pathlib import Path

from flockmap.config import DatasetConfig, build_config
from flockmap.datasets.base import Dataset
from flockmap.datasets.generic import GenericDataset, require_folder, scan_folder
from flockmap.datasets.icl import IclDataset, is_icl
from flockmap.datasets.kitti import KittiDataset
from flockmap.datasets.rosbag import BAG_FILE_SUFFIXES, RosbagDataset, is_rosbag
from flockmap.datasets.sim import SimDataset, read_meta
from flockmap.datasets.sim_rgbd import SimRgbdDataset
from flockmap.datasets.tum import TumDataset, is_tum
from flockmap.errors import DatasetError
from flockmap.io.clouds import CLOUD_EXTENSIONS
from flockmap.io.extrinsics import read_extrinsics

log = logging.getLogger(__name__)

FORMATS: dict[str, type] = {
    "flockmap-sim": SimDataset,
    "flockmap-sim-rgbd": SimRgbdDataset,
    "kitti": KittiDataset,
    "generic": GenericDataset,
    "icl": IclDataset,
    "tum": TumDataset,
    "rosbag": RosbagDataset,
}


def detect_format(path: str | Path) -> str:
    """The format of the dataset folder (or bag file) at ``path`` (for ``--format auto``)."""
    if is_rosbag(path):
        return "rosbag"
    path = require_folder(path)
    meta = path / "meta.yaml"
    if meta.is_file():
        fmt = read_meta(meta).get("format")
        if fmt == "flockmap-sim":
            return "flockmap-sim"
        if fmt in FORMATS:
            return str(fmt)
        raise DatasetError(f"{meta}: unknown dataset format {fmt!r} (known: {', '.join(FORMATS)})")
    if (path / "world.ply").is_file() and ((path / "scans").is_dir() or (path / "rgb").is_dir()):
        raise DatasetError(f"{path}: an incomplete flockmap simulation: world.ply but no meta.yaml, which the "
                           "simulator writes last (it was interrupted); simulate again (or pass --format)")
    if (path / "velodyne").is_dir() or (path / "sequences").is_dir():
        return "kitti"
    if is_tum(path):
        return "tum"
    if is_icl(path):
        return "icl"
    if scan_folder(path) is not None:
        return "generic"
    raise DatasetError(
        f"cannot detect the dataset format of {path}: no meta.yaml, no velodyne/ or sequences/ folder, "
        f"no rgb.txt + depth.txt, no image/ + depth/ folders "
        f"and no point-cloud files ({', '.join(CLOUD_EXTENSIONS)}) here or in scans/; pass --format"
    )


def open_dataset(path: str | Path, cfg: DatasetConfig | None = None) -> Dataset:
    """Open the dataset at ``path`` with ``cfg`` (defaults when None); ``cfg.format`` may be ``auto``.

    Every format honours ``cfg.extrinsics`` (a 4x4 ``T_imu_sensor`` file replacing the dataset's
    own) and ``cfg.start_frame`` (the first frames dropped before any is read).
    """
    cfg = cfg if cfg is not None else build_config().dataset
    path = Path(path)
    if not path.exists() and path.suffix.lower() in BAG_FILE_SUFFIXES:
        raise DatasetError(f"{path}: no such file (a ROS bag)")
    if cfg.format != "rosbag" and not (cfg.format == "auto" and is_rosbag(path)):
        path = require_folder(path)
    fmt = detect_format(path) if cfg.format == "auto" else cfg.format
    try:
        loader = FORMATS[fmt]
    except KeyError:
        raise DatasetError(f"unknown dataset format {fmt!r} (known: auto, {', '.join(FORMATS)})") from None
    if fmt != "rosbag" and (cfg.lidar_topic is not None or cfg.imu_topic is not None):
        log.warning("%s: a %s dataset, not a ROS bag: ignoring dataset.lidar_topic/imu_topic (--lidar-topic/--imu-topic)",
                    path, fmt)
    dataset = loader(path, cfg)
    if cfg.extrinsics is not None:
        dataset.info.T_imu_sensor = read_extrinsics(cfg.extrinsics)
    if cfg.start_frame:
        dataset.start_at(cfg.start_frame)
    return dataset
