"""``RgbdMapper``: RGB-D(-inertial) mapping one frame at a time: ORB visual odometry -> EKF with
the IMU -> keyframe graph -> TSDF.

    mapper = flockmap.RgbdMapper(intrinsics=CameraIntrinsics(640, 480, 525.0, 525.0, 319.5, 239.5))
    for rgb, depth, t in my_camera():           # HxWx3 uint8 RGB, HxW float32 metres (0: invalid), s
        T_world_camera = mapper.register_frame(rgb, depth, t)
    mapper.finish(); mapper.save("results/room")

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

import numpy as np

from flockmap.config import FlockmapConfig, load_config
from flockmap.fusion.imu import ImuNoise, ImuSamples
from flockmap.fusion.measurement import pose_measurement_covariance
from flockmap.geometry import se3
from flockmap.geometry.camera import CameraIntrinsics
from flockmap.export.results import write_rgbd_run
from flockmap.io.trajectory import Trajectory
from flockmap.mappers.common import (
    ALIGNMENT_WINDOW_S, FrameLog, ImuClock, MapperInputError, Throughput, imu_samples, make_filter, params_from,
    start_filter,
)
from flockmap.mapping.rgbd_backend import RgbdBackendParams, RgbdLoopBackend
from flockmap.mapping.tsdf import TsdfMap, TsdfParams
from flockmap.registration.visual_odometry import RgbdOdometry
from flockmap.registration.vo_params import VoParams

log = logging.getLogger(__name__)

_NO_IMU = ImuSamples.empty()


@dataclass
class RgbdStats:
    methods: Counter = field(default_factory=Counter)  # frames per odometry method
    keyframes: int = 0
    nis: list[float] = field(default_factory=list)
    nis_rejections: int = 0
    nis_downweighted: int = 0  # odometry poses past the NIS gate fused with an inflated R (ekf.outliers)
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
    frame_indices: np.ndarray  # the caller's frame index of each pose (for the Redwood .log)
    frame_indexed: bool  # the data is frame-indexed (ICL): a Redwood trajectory.log is written
    gravity_aligned: bool  # the world's z is up (the EKF aligned it with gravity from a static start)
    odometry: Trajectory | None = None  # the front end's poses, when the back end re-anchored them
    backend: RgbdLoopBackend | None = None


def vo_params(cfg: FlockmapConfig) -> VoParams:
    return params_from(VoParams, cfg.rgbd.vo)


def tsdf_params(cfg: FlockmapConfig) -> TsdfParams:
    return params_from(TsdfParams, cfg.rgbd.tsdf)


def rgbd_backend_params(cfg: FlockmapConfig) -> RgbdBackendParams:
    return params_from(RgbdBackendParams, cfg.rgbd.backend)


class RgbdMapper(FrameLog):
    """RGB-D(-inertial) odometry, loop closure and a TSDF, fed one frame at a time.

    ``config``: a :class:`flockmap.config.FlockmapConfig`, or None for the packaged defaults.
    ``intrinsics``: the depth-registered camera's pinhole. ``T_imu_camera``, ``imu_noise`` and
    ``imu_rate_hz`` as for :class:`flockmap.LidarMapper`; so is the rule that the first frame
    settles whether the IMU is fused. ``frame_indexed``: the data's poses are per frame index
    (ICL-NUIM), so ``save`` also writes a Redwood ``trajectory.log``.
    """

    _writer = staticmethod(write_rgbd_run)

    def __init__(self, config: FlockmapConfig | None = None, *, intrinsics: CameraIntrinsics,
                 T_imu_camera: np.ndarray | None = None, imu_noise: ImuNoise | None = None,
                 imu_rate_hz: float | None = None, frame_indexed: bool = False):
        if not isinstance(intrinsics, CameraIntrinsics):
            raise MapperInputError(f"intrinsics must be a CameraIntrinsics, got {type(intrinsics).__name__}")
        super().__init__()
        self.config = cfg = config if config is not None else load_config()
        self.intrinsics = intrinsics
        self._T_imu_cam_given = np.eye(4) if T_imu_camera is None else np.asarray(T_imu_camera, dtype=np.float64)
        if self._T_imu_cam_given.shape != (4, 4) or not se3.is_rigid(self._T_imu_cam_given):
            raise MapperInputError("T_imu_camera must be a rigid 4x4 transform")
        self._imu_noise = imu_noise
        self._clock = ImuClock(cfg.dataset.imu_gap_factor, imu_rate_hz)
        self._frame_indexed = bool(frame_indexed)
        self._vo = RgbdOdometry(vo_params(cfg), intrinsics)
        self._backend = RgbdLoopBackend(rgbd_backend_params(cfg), intrinsics) if cfg.rgbd.backend.enabled else None
        self._tsdf = TsdfMap(tsdf_params(cfg), intrinsics)
        if self._backend is not None:
            # the front end's frame: relocalizing onto the optimised map would apply loop corrections twice
            backend = self._backend
            self._vo.set_relocalization_map(lambda: backend.map_points(optimized=False))
        self._rot_floor = np.radians(cfg.rgbd.fusion.r_rot_floor_deg)
        self.stats = RgbdStats()
        self._ekf = None
        self._started = False
        self.use_imu = False
        self.gravity_aligned = False
        self._indices: list[int] = []

    def register_frame(self, rgb: np.ndarray, depth: np.ndarray, timestamp: float, imu=None,
                       frame_index: int | None = None) -> np.ndarray:
        """Fuse one RGB-D frame; returns its ``T_world_camera`` (4x4) as estimated now.

        ``rgb``: HxWx3 uint8 (RGB order); ``depth``: HxW float32 metres, 0 = invalid, registered to
        the colour image. ``imu``: (M, 7) ``[t, gx, gy, gz, ax, ay, az]`` samples since the previous
        frame, or None. ``frame_index``: the data's index of this frame (default: the count so far).
        """
        t = self._next_timestamp(timestamp)
        samples = None if imu is None else imu_samples(imu)
        cfg, st, fc = self.config, self.stats, self.config.rgbd.fusion
        t_start = time.perf_counter()
        prior = None
        if not self._started:
            self._start(t, samples)
        elif self._ekf is not None:
            if samples is not None:
                self._clock.observe(samples)
            pred = self._ekf.predict(samples if samples is not None else _NO_IMU, t, max_imu_gap=self._clock.max_gap)
            st.constant_velocity_predictions += int(pred.constant_velocity)
            prior = pred.T_world_imu @ self._T_imu_cam
        elif samples is not None and cfg.ekf.use_imu:
            raise MapperInputError("imu given, but the first frame came without it: the mapper runs without "
                                   "the IMU (pass imu=... from the first frame on)")
        res = self._vo.track(rgb, depth, t, prior)
        st.vo_ms.append(1000 * (time.perf_counter() - t_start))
        st.methods[res.method] += 1
        T_world_cam = res.T_world_camera  # the odometry's own keyframe chain (its drift only)
        if self._ekf is not None and res.method not in ("init", "lost"):
            R = pose_measurement_covariance(res.information, 1.0, self._ekf.T_world_imu, self._T_imu_cam,
                                            trans_floor=fc.r_trans_floor, rot_floor_rad=self._rot_floor,
                                            rmse_scale=fc.r_scale)
            outcome = self._ekf.update(T_world_cam @ self._T_cam_imu, R)
            st.nis.append(outcome.nis)
            st.nis_rejections += int(not outcome.accepted)
            st.nis_downweighted += int(outcome.downweighted)
            st.reanchors += int(outcome.reanchored)
            T_world_cam = self._ekf.T_world_imu @ self._T_imu_cam
        if res.new_keyframe:
            st.keyframes += 1
            t_map = time.perf_counter()
            self._add_keyframe(rgb, depth, T_world_cam, measured=res.method not in ("lost",))
            st.tsdf_ms.append(1000 * (time.perf_counter() - t_map))
        st.frame_ms.append(1000 * (time.perf_counter() - t_start))
        self._indices.append(len(self._indices) if frame_index is None else int(frame_index))
        return self._log(t, T_world_cam, t_start)

    def _start(self, t: float, samples) -> None:
        self._started = True
        self.use_imu = self.config.ekf.use_imu and samples is not None
        self._T_imu_cam = self._T_imu_cam_given if self.use_imu else np.eye(4)
        self._T_cam_imu = se3.inv(self._T_imu_cam)
        if not self.use_imu:
            return  # the odometry's pose is the estimate
        self._ekf = make_filter(self.config, True, self._imu_noise)
        self._clock.observe(samples)
        self.gravity_aligned = start_filter(self._ekf, t, samples.between(t - ALIGNMENT_WINDOW_S, t + ALIGNMENT_WINDOW_S))
        self._vo.reset(self._ekf.T_world_imu @ self._T_imu_cam)

    def _add_keyframe(self, rgb, depth, T_world_cam: np.ndarray, measured: bool = True) -> None:
        """The back end first (it may close a loop), then the TSDF at the keyframe's graph pose.
        ``measured=False``: the odometry was lost and guessed this keyframe's pose (a loose edge)."""
        backend, tsdf = self._backend, self._tsdf
        if backend is None:
            tsdf.integrate(rgb, depth, T_world_cam, keyframe_id=len(tsdf.keyframe_ids))
            return
        closed = backend.add_keyframe(len(self._poses), T_world_cam, rgb, depth, measured=measured)
        key = len(backend.keyframes) - 1
        tsdf.integrate(rgb, depth, backend.graph.pose(key), keyframe_id=key)
        backend.mark_keyframe_mapped(key)
        if closed and backend.map_needs_rebuild:
            tsdf.reintegrate(backend.keyframe_poses())
            backend.mark_map_rebuilt()
            self.stats.map_rebuilds += 1

    def _close(self, traj: Trajectory) -> RgbdRunResult:
        odometry, backend = None, self._backend
        if backend is not None and backend.keyframes:
            t_start = time.perf_counter()
            backend.finish()
            odometry, traj = traj, Trajectory(backend.reanchor(traj.poses), traj.timestamps)
            self._tsdf.reintegrate(backend.keyframe_poses())
            backend.mark_map_rebuilt()
            self._busy += time.perf_counter() - t_start
        return RgbdRunResult(traj, None, self._busy, self.stats, self._tsdf, np.array(self._indices),
                             self._frame_indexed, self.gravity_aligned, odometry, backend)

    def map_points(self) -> np.ndarray:
        """(N, 3) world points of the TSDF's surface as it stands (optimised after ``finish()``)."""
        return np.asarray(self._tsdf.extract_point_cloud().points, dtype=np.float64)
