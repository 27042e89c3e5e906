"""Whole datasets through the per-frame mappers: the batch runs of ``flockmap run``, ``compare``,
``tune`` and the experiments are thin loops over :class:`~flockmap.mappers.lidar.LidarMapper` and
:class:`~flockmap.mappers.rgbd.RgbdMapper`, fed exactly as a user's own driver would feed them.
"""

from __future__ import annotations

from itertools import islice

import numpy as np
from tqdm import tqdm

from flockmap.config import FlockmapConfig
from flockmap.datasets.base import Dataset
from flockmap.errors import DatasetError, FlockmapError
from flockmap.export.results import write_lidar_run, write_rgbd_run
from flockmap.io.trajectory import Trajectory
from flockmap.mappers.common import ALIGNMENT_WINDOW_S, imu_rate_hz


def is_rgbd(dataset: Dataset) -> bool:
    return dataset.info.intrinsics is not None


def mapper_for(dataset: Dataset, cfg: FlockmapConfig):
    """The mapper a dataset needs (RGB-D when it has intrinsics), set up from its metadata."""
    info = dataset.info
    rate = imu_rate_hz(info.imu) if info.has_imu else None
    if is_rgbd(dataset):
        from flockmap.mappers.rgbd import RgbdMapper

        return RgbdMapper(cfg, intrinsics=info.intrinsics, T_imu_camera=info.T_imu_sensor, imu_noise=info.imu_noise,
                          imu_rate_hz=rate, frame_indexed=bool(info.frame_indexed))
    from flockmap.mappers.lidar import LidarMapper

    return LidarMapper(cfg, T_imu_sensor=info.T_imu_sensor, imu_noise=info.imu_noise, imu_rate_hz=rate)


def run_dataset(dataset: Dataset, cfg: FlockmapConfig, progress: bool = True, desc: str = "flockmap",
                max_frames: int | None = None):
    """``RunResult`` (LiDAR) or ``RgbdRunResult`` (RGB-D) of the whole dataset (or its first frames).

    The first frame gets the IMU samples around it (the static alignment's window); every later
    frame the samples since the previous one. The ground truth, when the dataset has it for every
    frame, goes into the result for evaluation.
    """
    info = dataset.info
    mapper = mapper_for(dataset, cfg)
    rgbd = is_rgbd(dataset)
    n = len(dataset) if max_frames is None else min(len(dataset), max_frames)
    gt = []
    first = True
    labelled = False
    for frame in tqdm(islice(dataset, n), total=n, desc=desc, unit="frame" if rgbd else "scan",
                      disable=not progress, leave=False):
        imu = None
        if info.has_imu:
            imu = info.imu.between(frame.timestamp - ALIGNMENT_WINDOW_S, frame.timestamp + ALIGNMENT_WINDOW_S) \
                if first else frame.imu
        first = False
        try:
            if rgbd:
                mapper.register_frame(frame.rgb, frame.depth, frame.timestamp, imu=imu, frame_index=frame.index)
            else:
                mapper.register_frame(frame.points, frame.timestamp, imu=imu, point_times=frame.point_times)
        except FlockmapError as exc:  # name the frame's file: the mapper only knows arrays
            raise type(exc)(f"{frame.source}: {exc}") from None
        if frame.T_world_sensor_gt is not None:
            gt.append(frame.T_world_sensor_gt)
        labelled = labelled or frame.dynamic is not None
    if first:
        raise DatasetError(f"{info.root}: no frame was usable (all {len(dataset)} were skipped as unreadable)")
    traj = mapper.finish()
    ground_truth = Trajectory(np.array(gt), traj.timestamps) if gt and len(gt) == len(traj) else None
    result = mapper.result(ground_truth)
    if labelled and not rgbd:
        result.ghosts = lidar_ghosts(dataset, result, cfg, n)
    return result


def lidar_ghosts(dataset: Dataset, result, cfg: FlockmapConfig, n: int) -> dict | None:
    """The moving objects' share of a LiDAR map (:mod:`flockmap.evaluation.ghosts`), from the
    dataset's dynamic labels, read again after the run (the mapper never saw them)."""
    from flockmap.evaluation.ghosts import ghost_report

    b = result.backend
    return ghost_report(islice(dataset, n), result.trajectory.poses,
                        [k.frame_index for k in b.keyframes] if b is not None else None,
                        b.map_points() if b is not None else None, result.voxel_map.points,
                        cfg.map.voxel_size, cfg.preprocess.min_range, cfg.preprocess.max_range)


def write_run(out_dir, result, cfg: FlockmapConfig, dataset_name: str, snapshot: bool = True) -> dict:
    """Every file of ``flockmap run`` for a result of :func:`run_dataset`, LiDAR or RGB-D."""
    from flockmap.mappers.rgbd import RgbdRunResult

    writer = write_rgbd_run if isinstance(result, RgbdRunResult) else write_lidar_run
    return writer(out_dir, result, cfg, dataset_name, snapshot=snapshot)
