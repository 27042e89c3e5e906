"""``gicp``: a plain small_gicp scan-to-map odometry, LiDAR only, as a comparison baseline.

Each scan is range-cropped, downsampled with its covariances estimated
(``small_gicp.preprocess_points``), registered by GICP against an incremental Gaussian voxel map
(``small_gicp.GaussianVoxelMap``, LRU-pruned, so it stays local) from a constant-velocity guess
(the last frame-to-frame motion, as kiss-icp predicts), and inserted at its registered pose. No
IMU, no loop closure, no adaptive threshold: the ~20-line loop issue 11 measured, made a runner.

Its lengths are small_gicp's outdoor values for a LiDAR of ~100 m range (0.5 m downsampling, 1 m
voxels and correspondence gate); on a depth camera (``max_range``, e.g. 4 m) every length is
scaled by ``max_range / 100``, as :func:`flockmap.baselines.kiss.kiss_config` scales kiss-icp's.
With per-point times (``Frame.point_times``) the sweep is first deskewed at constant velocity
(:func:`flockmap.registration.deskew.deskew`, the last motion), as kiss-icp deskews.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, replace
from itertools import islice

import numpy as np
from tqdm import tqdm

from flockmap.datasets.base import Dataset
from flockmap.geometry import se3
from flockmap.io.trajectory import Trajectory
from flockmap.registration.deskew import deskew

#: the range (m) small_gicp's outdoor defaults are meant for, and the lengths below scale from
REFERENCE_RANGE_M = 100.0
#: fewer points than this after preprocessing: the scan is not registered (the prediction is kept)
MIN_POINTS = 10


@dataclass(frozen=True)
class GicpParams:
    """The baseline's settings (lengths in metres)."""

    downsampling_m: float = 0.5  # voxel-grid downsampling of each scan
    voxel_m: float = 1.0  # Gaussian voxel map resolution
    max_correspondence_m: float = 1.0  # correspondence gate
    min_range_m: float = 0.0  # range crop, kiss-icp's defaults (0-100 m)
    max_range_m: float = REFERENCE_RANGE_M
    num_neighbors: int = 10  # for each point's covariance
    max_iterations: int = 20
    num_threads: int = 0  # 0: every core (as kiss-icp's automatic max_num_threads)

    def threads(self) -> int:
        return self.num_threads if self.num_threads > 0 else (os.cpu_count() or 1)


def gicp_params(max_range: float | None = None) -> GicpParams:
    """The defaults; with ``max_range`` (a depth camera's) every length scaled by ``max_range / 100``."""
    p = GicpParams()
    if max_range is None:
        return p
    s = float(max_range) / REFERENCE_RANGE_M
    return replace(p, downsampling_m=p.downsampling_m * s, voxel_m=p.voxel_m * s,
                   max_correspondence_m=p.max_correspondence_m * s, min_range_m=0.0, max_range_m=float(max_range))


class GicpOdometry:
    """One scan at a time: ``register(points_sensor, t, point_times)`` returns ``T_world_sensor``
    (world = the first scan's sensor frame)."""

    def __init__(self, params: GicpParams):
        import small_gicp

        self._sg = small_gicp
        self.params = params
        self._map = small_gicp.GaussianVoxelMap(params.voxel_m)
        self.T_world_sensor: np.ndarray | None = None
        self._T_prev_curr = np.eye(4)  # the last frame-to-frame motion
        self._dt = None  # its duration (s)
        self._t = None
        self.failures = 0  # scans not registered (too few points) or not converged

    def register(self, points_sensor: np.ndarray, t: float, point_times: np.ndarray | None = None) -> np.ndarray:
        p = self.params
        r = np.linalg.norm(points_sensor, axis=1)
        keep = (r >= p.min_range_m) & (r <= p.max_range_m)
        pts = np.ascontiguousarray(points_sensor[keep], dtype=np.float64)
        if point_times is not None and self._dt and len(pts):
            pts = deskew(pts, np.asarray(point_times)[keep], self._T_prev_curr, self._dt)
        src, _ = self._sg.preprocess_points(pts, p.downsampling_m, num_neighbors=p.num_neighbors,
                                            num_threads=p.threads())
        first = self.T_world_sensor is None
        T_pred = np.eye(4) if first else self.T_world_sensor @ self._T_prev_curr
        T = T_pred
        if src.size() < MIN_POINTS:
            self.failures += 0 if first else 1
        elif not first:
            res = self._sg.align(self._map, src, T_pred, max_correspondence_distance=p.max_correspondence_m,
                                 num_threads=p.threads(), max_iterations=p.max_iterations)
            self.failures += int(not res.converged)
            # small_gicp does not re-orthonormalise: composed with the constant-velocity guess,
            # its rotation leaves SO(3) by a factor ~2.4 per scan (1e-16 -> 0.1 in 40 scans, then
            # divergence, measured), so the result is projected back onto SE(3)
            T = se3.nearest_rigid(res.T_target_source)
        if src.size() >= MIN_POINTS:
            self._map.insert(src, T)
        if not first:
            self._T_prev_curr = se3.relative(self.T_world_sensor, T)
            self._dt = t - self._t
        self.T_world_sensor, self._t = T, t
        return T


def run_gicp(dataset: Dataset, progress: bool = True, max_frames: int | None = None,
             max_range: float | None = None, use_point_times: bool = True) -> tuple[Trajectory, float]:
    """Poses ``T_world_sensor`` (world = first scan) and the busy time (s), as
    :func:`flockmap.baselines.kiss.run_kiss_icp` returns them. ``use_point_times``: deskew with
    the frames' per-point times when they have them."""
    odom = GicpOdometry(gicp_params(max_range))
    stamps, poses = [], []
    busy = 0.0
    n = len(dataset) if max_frames is None else min(len(dataset), max_frames)
    for frame in tqdm(islice(dataset, n), total=n, desc="gicp", unit="scan", disable=not progress, leave=False):
        times = frame.point_times if use_point_times else None
        t0 = time.perf_counter()
        T = odom.register(frame.points, frame.timestamp, times)
        busy += time.perf_counter() - t0
        stamps.append(frame.timestamp)
        poses.append(T)
    return Trajectory(np.array(poses).reshape(-1, 4, 4), np.array(stamps)), busy
