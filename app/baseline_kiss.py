"""kiss-icp, the comparison baseline, through its Python API with its default config."""

from __future__ import annotations

import time
from itertools import islice

import numpy as np
from tqdm import tqdm

from app.datasets.base import Dataset
from app.trajectory_io import Trajectory


def run_kiss_icp(dataset: Dataset, progress: bool = True, max_frames: int | None = None) -> tuple[Trajectory, float]:
    """Poses ``T_world_sensor`` (world = first scan, kiss-icp's convention) and the busy time (s).

    ``load_config(None)`` is kiss-icp's own default (a ``KISSConfig()`` built directly leaves the
    voxel size unset). Scans carry no per-point timestamps, so none are passed.
    """
    from kiss_icp.config import load_config
    from kiss_icp.kiss_icp import KissICP

    kiss = KissICP(load_config(None))
    no_stamps = np.zeros(0)
    stamps, poses = [], []
    busy = 0.0
    n = len(dataset) if max_frames is None else min(len(dataset), max_frames)
    for frame in tqdm(islice(dataset, n), total=n, desc="kiss-icp", unit="scan", disable=not progress, leave=False):
        t0 = time.perf_counter()
        kiss.register_frame(frame.points, no_stamps)
        busy += time.perf_counter() - t0
        stamps.append(frame.timestamp)
        poses.append(np.array(kiss.last_pose, dtype=np.float64))
    return Trajectory(np.array(poses).reshape(-1, 4, 4), np.array(stamps)), busy
