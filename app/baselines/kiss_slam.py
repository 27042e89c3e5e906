"""``kiss-slam``: KISS-SLAM (PRBonn, MIT; ``pip install kiss-slam``, which pulls in ``map_closures``)
as a comparison baseline: kiss-icp odometry in local maps, MapClosures loop detection between them
(bird's-eye density images, ORB descriptors), ICP-validated closures and a pose graph.

Driven as its own ``SlamPipeline._run_pipeline`` drives it: ``process_scan`` per scan, then
``generate_new_node()``, ``local_map_graph.erase_last_local_map()`` and
``fine_grained_optimization()``, which gives one pose per scan. Its config is its own default
(``load_config(None)``: kiss-icp's odometry at 100 m range, 0.5 m local-map voxels, a new local
map every 100 m travelled). Its end-of-run optimisation is part of its work, so its busy time
includes it. KISS-SLAM prints its closures (Python) and g2o its iterations (C++) to stdout; both
are silenced (the file descriptor too) and the closures counted instead.

It is LiDAR-only: MapClosures looks for loops in the ground plane of a vehicle's LiDAR local maps,
which a handheld depth camera does not have, so the registry refuses depth-camera data
(``flockmap.baselines.registry``) rather than run it with a loop detector that cannot apply.
"""

from __future__ import annotations

import contextlib
import io
import os
import sys
import time
from itertools import islice

import numpy as np
from tqdm import tqdm

from flockmap.datasets.base import Dataset
from flockmap.io.trajectory import Trajectory

@contextlib.contextmanager
def _quiet():
    """Nothing printed: Python's ``sys.stdout``, and file descriptors 1 and 2 (where its C++ pose
    graph prints). Entered per call, so that a progress bar between calls still shows."""
    sys.stdout.flush()
    sys.stderr.flush()
    saved = []
    try:
        for fd in (1, 2):
            try:
                saved.append((fd, os.dup(fd)))
            except OSError:  # no such descriptor (an embedding host): nothing to silence there
                continue
            with open(os.devnull, "w") as null:
                os.dup2(null.fileno(), fd)
        with contextlib.redirect_stdout(io.StringIO()):
            yield
    finally:
        for fd, copy in saved:
            os.dup2(copy, fd)
            os.close(copy)


def kiss_slam_config():
    """KISS-SLAM's own default config (``kiss_slam.config.load_config(None)``, which also derives the
    odometry voxel, ``max_range / 100``)."""
    from kiss_slam.config import load_config

    return load_config(None)


def run_kiss_slam(dataset: Dataset, progress: bool = True, max_frames: int | None = None,
                  use_point_times: bool = True) -> tuple[Trajectory, float, dict]:
    """Poses ``T_world_sensor`` (world = first scan), the busy time (s) and what it found
    (``closures``, ``local_maps``). ``use_point_times``: hand the frames' per-point times to its
    kiss-icp deskewing when they have them (kiss-icp normalises them over the sweep)."""
    from kiss_slam.slam import KissSLAM

    no_stamps = np.zeros(0)
    stamps = []
    busy = 0.0
    n = len(dataset) if max_frames is None else min(len(dataset), max_frames)
    with _quiet():
        slam = KissSLAM(kiss_slam_config())
    for frame in tqdm(islice(dataset, n), total=n, desc="kiss-slam", unit="scan", disable=not progress,
                      leave=False):
        times = frame.point_times if use_point_times and frame.point_times is not None else no_stamps
        with _quiet():
            t0 = time.perf_counter()
            slam.process_scan(frame.points, times)
            busy += time.perf_counter() - t0
        stamps.append(frame.timestamp)
    with _quiet():
        t0 = time.perf_counter()
        slam.generate_new_node()
        slam.local_map_graph.erase_last_local_map()
        _, graph = slam.fine_grained_optimization()
        busy += time.perf_counter() - t0
    estimates = graph.estimates()
    poses = np.array([estimates[k] for k in sorted(estimates)], dtype=np.float64).reshape(-1, 4, 4)
    if len(poses) != len(stamps):  # its pose graph must hold one pose per scan (verified on its 0.0.2)
        raise RuntimeError(f"kiss-slam returned {len(poses)} poses for {len(stamps)} scans")
    info = {"closures": len(slam.closures), "local_maps": len(list(slam.local_map_graph.local_maps()))}
    return Trajectory(poses, np.array(stamps)), busy, info
