"""The RGB-D(-inertial) pipeline: ORB visual odometry -> EKF with the IMU -> keyframe graph -> TSDF.

Per frame (timing counts this work, not image loading):

1. With an IMU, the EKF (:mod:`flockmap.fusion.ekf`, the same filter as the LiDAR path) predicts the
   camera pose; the prediction is the visual odometry's prior (guided matching, PnP start).
2. :class:`flockmap.registration.visual_odometry.RgbdOdometry` tracks the frame against its keyframe:
   ``T_keyframe_camera`` and its information.
3. With an IMU, the odometry's pose (its own keyframe chain, so the filter adds no drift of its
   own: loosely coupled) updates the EKF with ``R = inv(information) * r_scale + floors``, gated
   by NIS; without one, the odometry's pose is the estimate. (Setting each new keyframe to the
   fused pose instead was measured to be worse: on the simulated room the loop's drift grew from
   3 mm to 7 cm, because every keyframe froze the filter's momentary lag into the chain.)
4. A new keyframe at its fused pose joins the RGB-D back end (:mod:`flockmap.mapping.rgbd_backend`: ORB place recognition, PnP + ICP verified loops,
   the gtsam graph) and is integrated into the TSDF (:mod:`flockmap.mapping.tsdf`) at its graph pose.
   When a loop moves a keyframe by more than ``rgbd.backend.map_rebuild_distance`` the TSDF is
   re-integrated from every keyframe at its optimised pose; at the end it always is.

Every frame's final pose is its keyframe's optimised pose times the odometry's motion since it.
"""

from __future__ import annotations

import logging
import time
from collections import Counter
from dataclasses import dataclass, field
from itertools import islice

import numpy as np
from tqdm import tqdm

from flockmap.config import FlockmapConfig
from flockmap.datasets.base import Dataset
from flockmap.errors import DatasetError
from flockmap.mappers.lidar import Throughput, _imu_period, _initialize, ekf_params
from flockmap.io.trajectory import Trajectory
from flockmap.fusion.adaptive import WindowedNoiseAdapter
from flockmap.fusion.ekf import PoseEkf
from flockmap.fusion.measurement import pose_measurement_covariance
from flockmap.mapping.rgbd_backend import RgbdBackendParams, RgbdLoopBackend
from flockmap.mapping.tsdf import TsdfMap, TsdfParams
from flockmap.geometry import se3
from flockmap.registration.visual_odometry import RgbdOdometry, VoParams

log = logging.getLogger(__name__)


@dataclass
class RgbdStats:
    methods: Counter = field(default_factory=Counter)  # frames per odometry method
    keyframes: int = 0
    nis: list[float] = field(default_factory=list)
    nis_rejections: int = 0
    reanchors: int = 0
    constant_velocity_predictions: int = 0
    map_rebuilds: int = 0  # TSDF re-integrations during the run (the final one not counted)
    vo_ms: list[float] = field(default_factory=list)  # per-frame odometry time
    frame_ms: list[float] = field(default_factory=list)  # per-frame work: odometry, fusion, back end, TSDF
    tsdf_ms: list[float] = field(default_factory=list)  # per-keyframe integration time


@dataclass
class RgbdRunResult(Throughput):
    trajectory: Trajectory  # T_world_camera per frame (after loop closure when the back end runs)
    gt: Trajectory | None
    runtime_s: float  # per-frame work: odometry, fusion, back end, TSDF (loading excluded)
    stats: RgbdStats
    tsdf: TsdfMap
    frame_indices: np.ndarray  # the dataset's frame index of each pose (for the Redwood .log)
    frame_indexed: bool  # the dataset is frame-indexed (ICL): a Redwood trajectory.log is written
    gravity_aligned: bool  # the world's z is up (the EKF aligned it with gravity from a static start)
    odometry: Trajectory | None = None  # the front end's poses, when the back end re-anchored them
    backend: RgbdLoopBackend | None = None


def _dataclass_from(cls, section):
    return cls(**{k: getattr(section, k) for k in cls.__dataclass_fields__})


def vo_params(cfg: FlockmapConfig) -> VoParams:
    return _dataclass_from(VoParams, cfg.rgbd.vo)


def tsdf_params(cfg: FlockmapConfig) -> TsdfParams:
    return _dataclass_from(TsdfParams, cfg.rgbd.tsdf)


def rgbd_backend_params(cfg: FlockmapConfig) -> RgbdBackendParams:
    return _dataclass_from(RgbdBackendParams, cfg.rgbd.backend)


def run_rgbd(dataset: Dataset, cfg: FlockmapConfig, progress: bool = True, desc: str = "flockmap",
             max_frames: int | None = None) -> RgbdRunResult:
    info = dataset.info
    cam = info.intrinsics
    if cam is None:
        raise DatasetError(f"{info.root}: not an RGB-D dataset (no camera intrinsics)")
    use_imu = cfg.ekf.use_imu and info.has_imu
    T_imu_cam = info.T_imu_sensor if use_imu else np.eye(4)
    T_cam_imu = se3.inv(T_imu_cam)
    fc = cfg.rgbd.fusion
    vo = RgbdOdometry(vo_params(cfg), cam)
    adapter = WindowedNoiseAdapter(cfg.ekf.adaptive_window) if cfg.ekf.adaptive_r else None
    ekf = PoseEkf(ekf_params(cfg, info), use_imu=use_imu, adapter=adapter) if use_imu else None
    backend = RgbdLoopBackend(rgbd_backend_params(cfg), cam) if cfg.rgbd.backend.enabled else None
    tsdf = TsdfMap(tsdf_params(cfg), cam)
    if backend is not None:
        # the front end's frame: relocalizing onto the optimised map would apply loop corrections twice
        vo.set_relocalization_map(lambda: backend.map_points(optimized=False))
    max_gap = cfg.dataset.imu_gap_factor * _imu_period(info) if use_imu else np.inf
    rot_floor = np.radians(fc.r_rot_floor_deg)
    stats = RgbdStats()
    stamps, poses, gt, indices = [], [], [], []
    busy = 0.0
    gravity_aligned = False
    n = len(dataset) if max_frames is None else min(len(dataset), max_frames)
    for frame in tqdm(islice(dataset, n), total=n, desc=desc, unit="frame", disable=not progress, leave=False):
        t_start = time.perf_counter()
        prior = None
        if ekf is not None:
            if not poses:
                gravity_aligned = _initialize(ekf, info, frame.timestamp, use_imu)
                vo.reset(ekf.T_world_imu @ T_imu_cam)
            else:
                pred = ekf.predict(frame.imu, frame.timestamp, max_imu_gap=max_gap)
                stats.constant_velocity_predictions += int(pred.constant_velocity)
                prior = pred.T_world_imu @ T_imu_cam
        res = vo.track(frame.rgb, frame.depth, frame.timestamp, prior)
        stats.vo_ms.append(1000 * (time.perf_counter() - t_start))
        stats.methods[res.method] += 1
        T_world_cam = res.T_world_camera  # the odometry's own keyframe chain (its drift only)
        if ekf is not None and res.method not in ("init", "lost"):
            R = pose_measurement_covariance(res.information, 1.0, ekf.T_world_imu, T_imu_cam,
                                            trans_floor=fc.r_trans_floor, rot_floor_rad=rot_floor,
                                            rmse_scale=fc.r_scale)
            outcome = ekf.update(T_world_cam @ T_cam_imu, R)
            stats.nis.append(outcome.nis)
            stats.nis_rejections += int(not outcome.accepted)
            stats.reanchors += int(outcome.reanchored)
            T_world_cam = ekf.T_world_imu @ T_imu_cam
        if res.new_keyframe:
            stats.keyframes += 1
            t_map = time.perf_counter()
            _add_keyframe(len(poses), frame, T_world_cam, backend, tsdf, stats,
                          measured=res.method not in ("lost",))
            stats.tsdf_ms.append(1000 * (time.perf_counter() - t_map))
        stats.frame_ms.append(1000 * (time.perf_counter() - t_start))
        busy += time.perf_counter() - t_start
        stamps.append(frame.timestamp)
        poses.append(T_world_cam)
        indices.append(frame.index)
        if frame.T_world_sensor_gt is not None:
            gt.append(frame.T_world_sensor_gt)
    traj = Trajectory(np.array(poses).reshape(-1, 4, 4), np.array(stamps))
    gt_traj = Trajectory(np.array(gt), np.array(stamps)) if gt and len(gt) == len(poses) else None
    odometry = None
    if backend is not None and backend.keyframes:
        t_start = time.perf_counter()
        backend.finish()
        odometry, traj = traj, Trajectory(backend.reanchor(traj.poses), traj.timestamps)
        tsdf.reintegrate(backend.keyframe_poses())
        backend.mark_map_rebuilt()
        busy += time.perf_counter() - t_start
    return RgbdRunResult(traj, gt_traj, busy, stats, tsdf, np.array(indices), bool(info.frame_indexed),
                         gravity_aligned, odometry, backend)


def _add_keyframe(frame_pos: int, frame, T_world_cam: np.ndarray, backend: RgbdLoopBackend | None,
                  tsdf: TsdfMap, stats: RgbdStats, measured: bool = True) -> None:
    """The back end first (it may close a loop), then the TSDF at the keyframe's graph pose.
    ``measured=False``: the odometry was lost and guessed this keyframe's pose (a loose edge)."""
    if backend is None:
        tsdf.integrate(frame.rgb, frame.depth, T_world_cam, keyframe_id=len(tsdf.keyframe_ids))
        return
    closed = backend.add_keyframe(frame_pos, T_world_cam, frame.rgb, frame.depth, measured=measured)
    key = len(backend.keyframes) - 1
    tsdf.integrate(frame.rgb, frame.depth, backend.graph.pose(key), keyframe_id=key)
    backend.mark_keyframe_mapped(key)
    if closed and backend.map_needs_rebuild:
        tsdf.reintegrate(backend.keyframe_poses())
        backend.mark_map_rebuilt()
        stats.map_rebuilds += 1
