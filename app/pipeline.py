"""One entry for every dataset: the LiDAR pipeline for scans, the RGB-D pipeline for camera data."""

from __future__ import annotations

from flockmap.config import FlockmapConfig
from flockmap.datasets.base import Dataset


def is_rgbd(dataset: Dataset) -> bool:
    return getattr(dataset.info, "intrinsics", None) is not None


def run_dataset(dataset: Dataset, cfg: FlockmapConfig, progress: bool = True, desc: str = "flockmap",
                max_frames: int | None = None):
    """``RunResult`` (LiDAR) or ``RgbdRunResult`` (RGB-D) of the whole dataset (or its first frames)."""
    if is_rgbd(dataset):
        from flockmap.mappers.rgbd import run_rgbd

        return run_rgbd(dataset, cfg, progress=progress, desc=desc, max_frames=max_frames)
    from flockmap.mappers.lidar import run_lidar

    return run_lidar(dataset, cfg, progress=progress, desc=desc, max_frames=max_frames)
