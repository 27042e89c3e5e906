"""The LiDAR(-inertial) pipeline: frames -> EKF-predicted ICP odometry -> fused poses -> voxel map.

``run_lidar(dataset, cfg)`` is the facade; it streams frames and returns a :class:`RunResult`.
Timing counts the per-frame work only (registration, fusion, mapping), not file loading.
"""

from __future__ import annotations

import logging
import time
from itertools import islice
from dataclasses import dataclass, field

import numpy as np
from tqdm import tqdm

from flockmap.config import FlockmapConfig
from flockmap.datasets.base import Dataset, DatasetInfo
from flockmap.io.trajectory import Trajectory
from flockmap.fusion.adaptive import WindowedNoiseAdapter
from flockmap.fusion.ekf import EkfParams, PoseEkf, static_alignment
from flockmap.fusion.imu import ImuNoise
from flockmap.fusion.measurement import pose_measurement_covariance
from flockmap.mapping.backend import BackendParams, LoopClosingBackend
from flockmap.mapping.keyframes import KeyframeSelector
from flockmap.mapping.voxel_map import VoxelMap
from flockmap.geometry import se3
from flockmap.registration.odometry import LidarOdometry, OdometryParams

log = logging.getLogger(__name__)


@dataclass
class FrameStats:
    registered: int = 0
    registration_failures: int = 0
    nis_rejections: int = 0
    reanchors: int = 0
    constant_velocity_predictions: int = 0
    map_rebuilds: int = 0  # voxel map rebuilt from the graph during the run (the final one not counted)
    nis: list[float] = field(default_factory=list)


class Throughput:
    """``frames`` and ``fps`` of a run result with ``trajectory`` and ``runtime_s`` (per-frame work)."""

    @property
    def frames(self) -> int:
        return len(self.trajectory)

    @property
    def fps(self) -> float:
        return self.frames / self.runtime_s if self.runtime_s > 0 else float("nan")


@dataclass
class RunResult(Throughput):
    trajectory: Trajectory  # T_world_sensor per processed frame (after loop closure, with a back end)
    gt: Trajectory | None  # ground truth of the same frames, when the dataset has it
    runtime_s: float  # per-frame work only
    voxel_map: VoxelMap
    stats: FrameStats
    odometry: Trajectory | None = None  # the front end's poses, when a back end re-anchored them
    backend: "LoopClosingBackend | None" = None


def backend_params(cfg: FlockmapConfig) -> BackendParams:
    b = cfg.backend
    return BackendParams(**{k: getattr(b, k) for k in BackendParams.__dataclass_fields__})


def odometry_params(cfg: FlockmapConfig) -> OdometryParams:
    o = cfg.odometry
    return OdometryParams(
        min_range=cfg.preprocess.min_range, max_range=cfg.preprocess.max_range,
        **{k: getattr(o, k) for k in OdometryParams.__dataclass_fields__ if hasattr(o, k)},
    )


def ekf_params(cfg: FlockmapConfig, info: DatasetInfo) -> EkfParams:
    e = cfg.ekf
    base = info.imu_noise or ImuNoise()
    noise = ImuNoise(
        accel_noise_density=e.accel_noise_density or base.accel_noise_density,
        gyro_noise_density=e.gyro_noise_density or base.gyro_noise_density,
        accel_bias_random_walk=e.accel_bias_random_walk or base.accel_bias_random_walk,
        gyro_bias_random_walk=e.gyro_bias_random_walk or base.gyro_bias_random_walk,
    )
    return EkfParams(noise, e.q_scale, e.cv_accel_sigma, e.cv_gyro_sigma, e.nis_gate_probability,
                     e.max_consecutive_rejections)


def _imu_period(info: DatasetInfo) -> float:
    return float(np.median(np.diff(info.imu.t))) if info.has_imu and len(info.imu) > 1 else 0.005


def _initialize(ekf: PoseEkf, info: DatasetInfo, t0: float, use_imu: bool) -> bool:
    """World frame: gravity-aligned at the first IMU pose (with an IMU), else the first sensor pose.

    The alignment looks at the IMU samples of the first half second, as a filter waiting for a
    static start would. True when the world frame is gravity-aligned.
    """
    if not use_imu:  # the filter's body is the sensor itself
        ekf.initialize(t0, np.eye(4), sigma_v=5.0)
        return False
    window = info.imu.between(t0 - 0.5, t0 + 0.5)
    aligned = static_alignment(window)
    if aligned is None:
        log.info("first IMU samples are not static: assuming a level start, unknown velocity")
        ekf.initialize(t0, np.eye(4), sigma_v=5.0)
        return False
    R_world_imu, bg = aligned
    ekf.initialize(t0, se3.make_T(R_world_imu), v_world=np.zeros(3), bg=bg, sigma_v=0.05, sigma_bg=0.002)
    return True


def _rebuild_map(cfg: FlockmapConfig, backend: LoopClosingBackend) -> VoxelMap:
    """The voxel map from every keyframe at the graph's current poses."""
    vmap = VoxelMap(cfg.map.voxel_size)
    vmap.integrate(backend.map_points())
    backend.mark_map_rebuilt()
    return vmap


def run_lidar(dataset: Dataset, cfg: FlockmapConfig, progress: bool = True, desc: str = "flockmap",
              max_frames: int | None = None) -> RunResult:
    info = dataset.info
    use_imu = cfg.ekf.use_imu and info.has_imu
    T_imu_sensor = info.T_imu_sensor if use_imu else np.eye(4)
    T_sensor_imu = se3.inv(T_imu_sensor)
    odom = LidarOdometry(odometry_params(cfg))
    adapter = WindowedNoiseAdapter(cfg.ekf.adaptive_window) if cfg.ekf.adaptive_r else None
    ekf = PoseEkf(ekf_params(cfg, info), use_imu=use_imu, adapter=adapter)
    vmap = VoxelMap(cfg.map.voxel_size)
    backend = LoopClosingBackend(backend_params(cfg)) if cfg.backend.enabled else None
    map_keyframes = KeyframeSelector(cfg.map.keyframe_distance, cfg.map.keyframe_angle_deg)
    max_gap = cfg.dataset.imu_gap_factor * _imu_period(info)
    rot_floor = np.radians(cfg.ekf.r_rot_floor_deg)
    stats = FrameStats()
    stamps, poses, gt = [], [], []
    busy = 0.0
    n = len(dataset) if max_frames is None else min(len(dataset), max_frames)
    frames = islice(dataset, n)
    for frame in tqdm(frames, total=n, desc=desc, unit="scan", disable=not progress, leave=False):
        t_start = time.perf_counter()
        scan = odom.prepare(frame.points)
        if not poses:
            _initialize(ekf, info, frame.timestamp, use_imu)
        else:
            pred = ekf.predict(frame.imu, frame.timestamp, max_imu_gap=max_gap)
            stats.constant_velocity_predictions += int(pred.constant_velocity and use_imu)
            result = odom.register(scan, pred.T_world_imu @ T_imu_sensor)
            if result.converged:
                stats.registered += 1
                R_meas = pose_measurement_covariance(
                    result.information, result.inlier_rmse, ekf.T_world_imu, T_imu_sensor,
                    trans_floor=cfg.ekf.r_trans_floor, rot_floor_rad=rot_floor, rmse_scale=cfg.ekf.r_rmse_scale,
                )
                outcome = ekf.update(result.T_target_source @ T_sensor_imu, R_meas)
                stats.nis.append(outcome.nis)
                stats.nis_rejections += int(not outcome.accepted)
                stats.reanchors += int(outcome.reanchored)
            else:
                stats.registration_failures += 1
                log.warning("frame %d (%s): registration failed (%s); keeping the prediction",
                            frame.index, frame.source, result.reason)
        T_world_sensor = ekf.T_world_imu @ T_imu_sensor
        odom.update_map(scan, T_world_sensor)
        if backend is not None:
            if backend.is_keyframe(T_world_sensor, scan.source_points):
                closed = backend.add_keyframe(len(poses), T_world_sensor, scan.points)
                key = len(backend.keyframes) - 1
                vmap.integrate(backend.keyframe_points_world(key))
                backend.mark_keyframe_mapped(key)
                if closed and backend.map_needs_rebuild:
                    vmap = _rebuild_map(cfg, backend)
                    stats.map_rebuilds += 1
        elif map_keyframes.is_keyframe(T_world_sensor):
            vmap.integrate(se3.transform_points(T_world_sensor, scan.points))
        busy += time.perf_counter() - t_start
        stamps.append(frame.timestamp)
        poses.append(T_world_sensor)
        if frame.T_world_sensor_gt is not None:
            gt.append(frame.T_world_sensor_gt)
    traj = Trajectory(np.array(poses).reshape(-1, 4, 4), np.array(stamps))
    gt_traj = Trajectory(np.array(gt), np.array(stamps)) if gt and len(gt) == len(poses) else None
    odometry = None
    if backend is not None:  # the end of the run: optimise, re-anchor every frame, rebuild the map
        t_start = time.perf_counter()
        backend.finish()
        odometry, traj = traj, Trajectory(backend.reanchor(traj.poses), traj.timestamps)
        vmap = _rebuild_map(cfg, backend)
        busy += time.perf_counter() - t_start
    return RunResult(traj, gt_traj, busy, vmap, stats, odometry, backend)
