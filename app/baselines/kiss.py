"""kiss-icp, the comparison baseline, through its Python API: its default config on LiDAR scans; on
RGB-D depth clouds every length of it is scaled to the room (see ``kiss_config``)."""

from __future__ import annotations

import time
from itertools import islice

import numpy as np
from tqdm import tqdm

from flockmap.datasets.base import Dataset
from flockmap.io.trajectory import Trajectory


def kiss_config(max_range: float | None = None):
    """kiss-icp's own default config (``load_config(None)``: a ``KISSConfig()`` built directly leaves
    the voxel size unset). With ``max_range`` (a depth camera's, 4 m) every length of it is scaled
    by ``max_range / 100`` from its 100 m defaults, as its voxel size (``max_range / 100``) already
    is: the first correspondence gate (``initial_threshold``, 2 m) and the motion below which the
    threshold does not adapt (``min_motion_th``, 0.1 m) would otherwise span a room."""
    from kiss_icp.config import load_config

    cfg = load_config(None)
    if max_range is not None:
        scale = float(max_range) / cfg.data.max_range
        cfg.data.max_range = float(max_range)
        cfg.data.min_range = 0.0
        cfg.mapping.voxel_size = float(max_range) / 100.0
        cfg.adaptive_threshold.initial_threshold *= scale
        cfg.adaptive_threshold.min_motion_th *= scale
    return cfg


def run_kiss_icp(dataset: Dataset, progress: bool = True, max_frames: int | None = None,
                 max_range: float | None = None, use_point_times: bool = True) -> tuple[Trajectory, float]:
    """Poses ``T_world_sensor`` (world = first scan, kiss-icp's convention) and the busy time (s).

    Each frame's per-point times (``Frame.point_times``), when the data has them, are passed as
    kiss-icp's timestamps unless ``use_point_times`` is False: kiss-icp 1.3 normalises them per scan
    to [0, 1] and deskews to the newest point at its last frame-to-frame motion, the sweep's end
    that flockmap's frame stamps (and ground truth) stand for. RGB-D frames give kiss-icp their
    depth clouds (``Frame.points``), as kiss-icp's own TUM loader does.
    """
    from kiss_icp.kiss_icp import KissICP

    kiss = KissICP(kiss_config(max_range))
    no_stamps = np.zeros(0)
    stamps, poses = [], []
    busy = 0.0
    n = len(dataset) if max_frames is None else min(len(dataset), max_frames)
    for frame in tqdm(islice(dataset, n), total=n, desc="kiss-icp", unit="scan", disable=not progress, leave=False):
        t0 = time.perf_counter()
        stamps_i = frame.point_times if use_point_times and frame.point_times is not None else no_stamps
        kiss.register_frame(frame.points, stamps_i)
        busy += time.perf_counter() - t0
        stamps.append(frame.timestamp)
        poses.append(np.array(kiss.last_pose, dtype=np.float64))
    return Trajectory(np.array(poses).reshape(-1, 4, 4), np.array(stamps)), busy
