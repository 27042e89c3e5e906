"""``LidarMapper``: LiDAR(-inertial) mapping one frame at a time, from any driver.

    mapper = flockmap.LidarMapper()                       # the packaged defaults
    for points, t, imu in my_driver():                     # (N, 3) sensor frame, s, (M, 7) or None
        T_world_sensor = mapper.register_frame(points, t, imu=imu)
    trajectory = mapper.finish()                           # after loop closure
    mapper.save("results/run")                            # the files of ``flockmap run``

Per frame (timing counts this work only, not the caller's loading):

1. The scan is range-cropped and downsampled (:class:`flockmap.registration.odometry.LidarOdometry`),
   after deskewing when ``point_times`` are given (constant velocity, :mod:`flockmap.registration.deskew`).
2. The EKF (:mod:`flockmap.fusion.ekf`) predicts, to the scan's time on the fitted sensor clock
   (``ScanClock``: stamp jitter removed), through the IMU samples since the last frame,
   or at constant velocity without an IMU.
3. Point-to-plane ICP against the local map from the prediction; its pose updates the filter
   with the registration's information as R, gated by NIS.
4. The fused pose grows the local map; keyframes join the back end
   (:mod:`flockmap.mapping.backend`: loop candidates, PSO->ICP verification, the gtsam graph)
   and the voxel map at their graph pose, which is rebuilt when a loop moves keyframes.

``finish()`` optimises the graph once more, re-anchors every frame on its keyframe and rebuilds
the map from the optimised poses.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from dataclasses import dataclass, field

import numpy as np

from flockmap.config import FlockmapConfig, load_config
from flockmap.fusion.imu import ImuNoise, ImuSamples
from flockmap.fusion.measurement import pose_measurement_covariance
from flockmap.geometry import se3
from flockmap.export.results import write_lidar_run
from flockmap.io.trajectory import Trajectory
from flockmap.mappers.common import (
    ALIGNMENT_WINDOW_S, FrameLog, ImuClock, MapperInputError, ScanClock, Throughput, check_points, imu_samples,
    make_filter, params_from, start_filter,
)
from flockmap.mapping.backend import BackendParams, LoopClosingBackend, keyframe_selector
from flockmap.mapping.background import Worker
from flockmap.mapping.ground_map import GroundHeightMap
from flockmap.mapping.keyframe_map import KeyframeMap
from flockmap.mapping.keyframes import KeyframeSelector
from flockmap.mapping.moving_points import DelayedScans, MoverGate, RecentViews
from flockmap.mapping.visibility import VisibilityParams, seen_through_mask
from flockmap.mapping.voxel_map import VoxelMap
from flockmap.registration.deskew import Sweep, constant_velocity_knots, deskew_with_poses
from flockmap.registration.ground import GroundParams, ground_alignment, ground_returns
from flockmap.registration.odometry import LidarOdometry, OdometryParams

log = logging.getLogger(__name__)

_NO_IMU = ImuSamples.empty()


@dataclass
class FrameStats:
    registered: int = 0
    registration_failures: int = 0
    nis_rejections: int = 0
    nis_downweighted: int = 0  # registrations past the NIS gate fused with an inflated R (ekf.outliers)
    reanchors: int = 0
    constant_velocity_predictions: int = 0
    map_rebuilds: int = 0  # loops during the run that made the voxel map stale (rebuilt when read; final not counted)
    deskewed: int = 0  # frames whose points were motion-compensated
    deskewed_imu: int = 0  # of which with the IMU's motion inside the sweep (the rest: constant velocity)
    empty_scans: int = 0  # frames with no point left after the range crop
    moving_points_dropped: int = 0  # ICP points left out as moving (map.visibility.odometry_filter)
    moving_points_unmapped: int = 0  # points kept out of the odometry's local map as moving (odometry_map_delay_s)
    ground_updates: int = 0  # frames whose ground fixed height, roll and pitch (config ground)
    ground_rejections: int = 0  # ground measurements the NIS gate refused
    seen_through_removed: int = 0  # map points the last map build removed as seen through (moving objects)
    scan_window_removed: int = 0  # keyframe points kept out of the map: a scan near them in time saw through them (map.visibility.scan_window_s)
    movers_frames: int = 0  # frames the moving-point tests ran for (map.visibility.movers_gate open, or no gate)
    scan_voxel_m: float | None = None  # m, the scans' downsampling voxel (odometry.voxel_size, or coarser: odometry.max_points)
    nis: list[float] = field(default_factory=list)


@dataclass
class RunResult(Throughput):
    trajectory: Trajectory  # T_world_sensor per processed frame (after loop closure, with a back end)
    gt: Trajectory | None  # ground truth of the same frames, when the caller gave it
    runtime_s: float  # per-frame work only
    voxel_map: VoxelMap
    stats: FrameStats
    odometry: Trajectory | None = None  # the front end's poses, when a back end re-anchored them
    backend: "LoopClosingBackend | None" = None
    ghosts: dict | None = None  # with dynamic labels in the data: flockmap.evaluation.ghosts.ghost_report


def backend_params(cfg: FlockmapConfig) -> BackendParams:
    return params_from(BackendParams, cfg.backend)


def odometry_params(cfg: FlockmapConfig) -> OdometryParams:
    return params_from(OdometryParams, cfg.odometry, cfg.preprocess)


class LidarMapper(FrameLog):
    """LiDAR(-inertial) odometry, loop closure and a voxel map, fed one frame at a time.

    ``config``: a :class:`flockmap.config.FlockmapConfig` (``flockmap.load_config(...)``), or None
    for the packaged defaults. ``T_imu_sensor``: the LiDAR's extrinsic in the IMU frame (identity
    when None). ``imu_noise``: the IMU's densities when known (the config's win, then these, then
    MEMS defaults). ``imu_rate_hz``: the IMU's nominal rate, for telling gaps (estimated from the
    first samples when None).

    Whether the IMU is fused is settled by the first frame: ``imu`` given (even empty) and
    ``config.ekf.use_imu`` true. The first frame's samples serve only the static gravity
    alignment, so a driver may pass the samples around it (about half a second at rest); later
    frames pass the samples since the previous frame (older ones are ignored).
    """

    _writer = staticmethod(write_lidar_run)

    def __init__(self, config: FlockmapConfig | None = None, *, T_imu_sensor: np.ndarray | None = None,
                 imu_noise: ImuNoise | None = None, imu_rate_hz: float | None = None):
        super().__init__()
        self.config = cfg = config if config is not None else load_config()
        self._T_imu_sensor_given = np.eye(4) if T_imu_sensor is None else np.asarray(T_imu_sensor, dtype=np.float64)
        if self._T_imu_sensor_given.shape != (4, 4) or not se3.is_rigid(self._T_imu_sensor_given):
            raise MapperInputError("T_imu_sensor must be a rigid 4x4 transform")
        self._imu_noise = imu_noise
        self._clock = ImuClock(cfg.dataset.imu_gap_factor, imu_rate_hz)
        self._scan_clock = ScanClock(cfg.dataset.scan_clock_window)
        self._sensor_stamps: list[float] = []  # the scans' times on the fitted clock (the filter's times)
        self._odom = LidarOdometry(odometry_params(cfg))
        self._rot_floor = np.radians(cfg.ekf.r_rot_floor_deg)
        self._visibility = params_from(VisibilityParams, cfg.map.visibility)
        self._ground = params_from(GroundParams, cfg.ground)
        self._ground_map = GroundHeightMap(self._ground.cell_size, self._ground.max_observations,
                                           self._ground.map_radius)
        v = self._visibility
        self._odometry_horizon_s = 1.5 * max(v.lags_s) + v.odometry_map_delay_s  # what the odometry's tests ask
        self._recent = RecentViews(v.lags_s, v, max(self._odometry_horizon_s, 2.0 * v.scan_window_s))  # recent scans' views
        self._delayed = DelayedScans(v.odometry_map_delay_s)  # scans waiting to join the odometry's local map
        self._delay_on: bool | None = None  # whether the scan rate lets the delay apply (_delay_applies)
        self._awaiting = DelayedScans(v.scan_window_s)  # map keyframes waiting for the scans after them
        self._gate = MoverGate(v.movers_probe_s, v.movers_threshold, v.movers_hold_s, v.movers_lone_hold_s)  # are movers about?
        # which scans are map keyframes is settled here; what they build (the back end, the voxel map,
        # the views: KeyframeMap) runs on a worker, in order (config map.background)
        bp = backend_params(cfg) if cfg.backend.enabled else None
        self._keyframes = (keyframe_selector(bp) if bp is not None
                           else KeyframeSelector(cfg.map.keyframe_distance, cfg.map.keyframe_angle_deg))
        self._has_backend = bp is not None
        self._keyframes_submitted = 0
        self._worker = Worker(KeyframeMap(cfg.map.voxel_size, v, bp, self._odom.threads), cfg.map.background)
        self._kmap: KeyframeMap | None = None  # the worker's object, once finish() took it back
        self.stats = FrameStats()
        self._ekf = None
        self.use_imu = False
        self.gravity_aligned = False

    # ---------------------------------------------------------------------------------- per frame
    def register_frame(self, points: np.ndarray, timestamp: float, imu=None, point_times=None) -> np.ndarray:
        """Fuse one scan; returns its ``T_world_sensor`` (4x4) as estimated now (before later loops).

        ``points``: (N, 3) metres in the sensor frame. ``imu``: (M, 7) ``[t, gx, gy, gz, ax, ay, az]``
        samples since the previous frame, or None. ``point_times``: (N,) seconds of each point
        from ``timestamp`` (negative: before it), for deskewing.
        """
        t = self._next_timestamp(timestamp)
        pts = check_points(points)
        samples = None if imu is None else imu_samples(imu)
        if samples is not None and self._ekf is not None and not self.use_imu and self.config.ekf.use_imu:
            raise MapperInputError("imu given, but the first frame came without it: the mapper runs LiDAR-only "
                                   "(pass imu=... from the first frame on)")
        t_start = time.perf_counter()
        # The filter runs on the sensor's clock (stamp jitter removed); the trajectory keeps the
        # caller's stamps, which name the frames.
        t_sensor = self._scan_clock.correct(t)
        sweep = None
        if point_times is not None:
            pts, sweep = self._deskew(pts, point_times, t_sensor, samples)
        scan = prepared = self._odom.prepare(pts, sweep)
        self.stats.empty_scans += int(scan.empty)
        T_registered = None
        if self._ekf is None:
            self._start(t_sensor, samples)
        else:
            scan, T_registered = self._predict_and_update(scan, t_sensor, samples)
        self._sensor_stamps.append(t_sensor)
        self._fuse_ground(scan)
        T_world_sensor = self._ekf.T_world_imu @ self._T_imu_sensor
        # The odometry's local map takes the scan where the registration put it, not at the fused
        # pose: a map built at the fused poses inherits the IMU's errors (a gyro bias the filter has
        # not learnt yet turns it), and later registrations, aligned to that map, then measure only
        # the newest increment of the error, never the whole. That holds when the filter's NIS gate
        # refused the registration too: a frozen sensor repeating its last sweep registers where
        # that sweep was taken, and putting it at the prediction would smear a stale copy ahead.
        T_local = T_world_sensor if T_registered is None else T_registered
        self._probe_movers(prepared, T_local, t_sensor)
        self._grow_local_map(scan, T_local, t_sensor)
        self._map(scan, T_world_sensor, T_local, t_sensor)
        return self._log(t, T_world_sensor, t_start)

    def _start(self, t: float, samples) -> None:
        self.use_imu = self.config.ekf.use_imu and samples is not None
        self._T_imu_sensor = self._T_imu_sensor_given if self.use_imu else np.eye(4)
        self._T_sensor_imu = se3.inv(self._T_imu_sensor)
        self._ekf = make_filter(self.config, self.use_imu, self._imu_noise)
        window = None
        if self.use_imu:
            self._clock.observe(samples)
            window = samples.between(t - ALIGNMENT_WINDOW_S, t + ALIGNMENT_WINDOW_S)
        self.gravity_aligned = start_filter(self._ekf, t, window)

    def _predict_and_update(self, scan, t: float, samples):
        """Predict, register, update; returns the scan as registered (without moving points when
        ``map.visibility.odometry_filter``) and the registered ``T_world_sensor`` when the
        registration converged (else None), whether or not the filter accepted it."""
        cfg, ekf, st = self.config, self._ekf, self.stats
        if self.use_imu and samples is not None:
            self._clock.observe(samples)
        pred = ekf.predict(samples if self.use_imu and samples is not None else _NO_IMU, t,
                           max_imu_gap=self._clock.max_gap)
        st.constant_velocity_predictions += int(pred.constant_velocity and self.use_imu)
        scan = self._without_moving(scan, pred, t)
        result = self._odom.register(scan, pred.T_world_imu @ self._T_imu_sensor)
        if not result.converged:
            st.registration_failures += 1
            log.warning("frame %d (t=%.3f s): registration failed (%s); keeping the prediction",
                        len(self._poses), t, result.reason)
            return scan, None
        st.registered += 1
        R_meas = pose_measurement_covariance(
            result.information, result.inlier_rmse, ekf.T_world_imu, self._T_imu_sensor,
            trans_floor=cfg.ekf.r_trans_floor, rot_floor_rad=self._rot_floor, rmse_scale=cfg.ekf.r_rmse_scale,
        )
        outcome = ekf.update(result.T_target_source @ self._T_sensor_imu, R_meas)
        st.nis.append(outcome.nis)
        st.nis_rejections += int(not outcome.accepted)
        st.nis_downweighted += int(outcome.downweighted)
        st.reanchors += int(outcome.reanchored)
        return scan, result.T_target_source

    def _fuse_ground(self, scan) -> None:
        """``config.ground``: the scan's ground against the mapped ground as a height, roll and
        pitch update (:mod:`flockmap.registration.ground`), then the scan's ground into the map."""
        g = self._ground
        if not g.enabled:
            return  # before touching scan.points: the full-resolution crop is made only when asked for
        points_sensor = scan.points
        if len(points_sensor) == 0:
            return
        ekf = self._ekf
        T_world_sensor = ekf.T_world_imu @ self._T_imu_sensor
        pts = se3.transform_points(T_world_sensor, points_sensor)
        on_ground = ground_returns(pts, T_world_sensor[:3, 3], g)
        fix = ground_alignment(pts[on_ground], ekf.p, self._ground_map, g)
        if fix is not None:
            H = np.zeros((3, 6))
            H[0, 2] = 1.0  # dz (world)
            H[1:3, 3:6] = ekf.R[0:2, :]  # world tilt phi = R dtheta
            outcome = ekf.update_subspace(fix.delta, H, fix.covariance)
            self.stats.ground_updates += int(outcome.accepted)
            self.stats.ground_rejections += int(not outcome.accepted)
            T_world_sensor = ekf.T_world_imu @ self._T_imu_sensor
        sensor = T_world_sensor[:3, 3]
        ground = se3.transform_points(T_world_sensor, points_sensor[on_ground])
        near = np.sum((ground[:, :2] - sensor[:2]) ** 2, axis=1) <= g.insert_range**2
        self._ground_map.insert(ground[near])
        if len(self._poses) % 50 == 0:
            self._ground_map.remove_far(sensor[:2])

    def _without_moving(self, scan, pred, t: float):
        """``scan`` without the registered (and mapped) points that lie where a recent scan saw
        through (something arrived there since: a moving object; :mod:`flockmap.mapping.moving_points`);
        their covariances are computed from the points kept. The full-resolution points stay for
        the keyframes. Only after an IMU prediction: the points are placed at the predicted pose,
        and a constant-velocity guess is off by decimetres in a turn, which flags static points by
        the hundred (LiDAR-only, motion-distorted 100 m world: the ATE went from 0.13 to 8.3 m
        after a degenerate registration); the delayed insertion, at the registered pose, still
        runs."""
        if not self._filters_registration() or pred.constant_velocity or scan.empty or not self._movers(t):
            return scan
        T_world_sensor_guess = pred.T_world_imu @ self._T_imu_sensor
        moving = self._recent.moving(se3.transform_points(T_world_sensor_guess, scan.source_points), t)
        self.stats.moving_points_dropped += int(moving.sum())
        return dataclasses.replace(scan, source_points=scan.source_points[~moving])

    def _movers(self, t: float) -> bool:
        """The moving-point tests run for what has waited since ``t`` (now: for the scan at hand):
        movers were seen lately (``map.visibility.movers_gate``; :meth:`MoverGate.open`)."""
        return not self._visibility.movers_gate or self._gate.open(t)

    def _probe_movers(self, scan, T_world_sensor: np.ndarray, t: float) -> None:
        """``map.visibility.movers_gate``: every ``movers_probe_s`` the scan's registered points (all
        of them, before the moving-point filter, at the registered pose) against the scan that much
        older (:class:`~flockmap.mapping.moving_points.MoverGate`)."""
        v = self._visibility
        if not v.enabled:
            return
        if v.movers_gate and not scan.empty and self._gate.probe_due(t):
            earlier = self._recent.views_around(t, [-v.movers_probe_s])
            if earlier:
                points = se3.transform_points(T_world_sensor, scan.source_points)
                self._gate.observe(t, float(seen_through_mask(points, earlier, self._recent.params).mean()))
        self.stats.movers_frames += int(self._movers(t))

    def _filters_registration(self) -> bool:
        """``map.visibility.odometry_filter`` applies: with an IMU (see :meth:`_without_moving`)."""
        v = self._visibility
        return v.enabled and v.odometry_filter and self.use_imu

    def _grow_local_map(self, scan, T_world_sensor: np.ndarray, t: float) -> None:
        """The scan into the odometry's local map, at once or (``map.visibility.odometry_map_delay_s``)
        when the scans after it have shown which of its points were moving: those that a scan
        ``lags_s`` before it or up to the delay after it saw through stay out
        (:mod:`flockmap.mapping.moving_points`; with ``map.visibility.enabled`` only, the delay
        alone otherwise). The first scan goes in at once (nothing to register against otherwise)."""
        v = self._visibility
        # the recent views serve the registration's filter and the delayed insertion's tests
        if v.enabled and (self._filters_registration() or v.odometry_map_delay_s > 0 or self._judging()
                          or v.movers_gate) and not scan.empty:
            self._recent.remember(t, T_world_sensor, scan.points, scan.sweep)
            if v.movers_gate and not self._gate.open(t):
                # shut: keep only the scans the odometry's tests ask (and the probe), not the scan
                # window's 2 x 5 s; the keyframes waiting when it opens are judged by those there are
                self._recent.forget_unasked(t - self._odometry_horizon_s)
        delayed = v.odometry_map_delay_s > 0 and self._odom.map.size() > 0 and self._delay_applies()
        if not delayed and len(self._delayed):
            self._insert_delayed(np.inf)  # the delay stopped applying: what waits goes in first
        self._odom.update_map(scan, T_world_sensor, insert=not delayed)
        if not delayed:
            return
        self._delayed.push(t, scan, T_world_sensor)
        self._insert_delayed(t)

    def _delay_applies(self) -> bool:
        """``map.visibility.odometry_map_delay_s`` holds each scan for the scans after it; it applies
        when at least ``odometry_map_delay_min_scans`` of them come within it, settled on the sixth
        scan by the median of the first five intervals (until then it applies). At 2 Hz one scan
        judges a scan held 0.5 s while the local map lags a scan: the 50 m worlds taken at every
        fifth scan (IMU fused), at 30% movers, gave ATE 0.0259 / 0.0294 m with the delay against
        0.0259 / 0.0217 m without (seeds 0 / 3), RPE 0.0141 / 0.0142 against 0.0100 / 0.0126 m, ghosts
        5.55 / 6.40% against 5.67 / 6.48%, and nuScenes RPE 0.0542 against 0.0454 m; at 5 Hz (every
        second scan) it was a draw (ATE 0.0126 / 0.0222 against 0.0184 / 0.0188 m)."""
        if self._delay_on is None and len(self._sensor_stamps) >= 6:
            v = self._visibility
            period = float(np.median(np.diff(self._sensor_stamps[:6])))
            self._delay_on = v.odometry_map_delay_s >= v.odometry_map_delay_min_scans * period - 1e-9
        return self._delay_on is not False

    def _insert_delayed(self, t_now: float) -> None:
        """The delayed scans due at ``t_now`` into the odometry's local map, without the points that
        the scans ``lags_s`` before them or up to the delay after them saw through."""
        v = self._visibility
        delay = v.odometry_map_delay_s
        # the scans before it again, now at its registered pose: with odometry_filter they were
        # asked at the prediction, and leaving them out here raised the ATE at 30% moving returns
        # from 0.022 to 0.142 m (seed 0)
        offsets = [-s for s in v.lags_s] + sorted({s for s in v.lags_s if s < delay} | {delay})
        for t_j, scan_j, T_j in self._delayed.due(t_now):
            if v.enabled and not scan_j.empty and self._movers(t_j - max(v.lags_s)):
                moving = self._recent.moving(se3.transform_points(T_j, scan_j.source_points), t_j, offsets)
                if moving.any():  # the points kept get their covariances anew, from the kept ones
                    self.stats.moving_points_unmapped += int(moving.sum())
                    scan_j = dataclasses.replace(scan_j, source_points=scan_j.source_points[~moving])
            self._odom.insert(scan_j, T_j)

    def _map(self, scan, T_world_sensor: np.ndarray, T_local: np.ndarray, t: float) -> None:
        """Whether the scan is a keyframe is settled here; what a keyframe does (the back end's
        loop search, the voxel map, its view: :class:`~flockmap.mapping.keyframe_map.KeyframeMap`)
        runs on the worker, in order (:mod:`flockmap.mapping.background`): nothing in it feeds the
        front end back. With ``map.visibility.scan_window_s``, a keyframe's points join the voxel map
        once the scans that long after it are in (:class:`~flockmap.mapping.moving_points.KeyframeJudge`),
        judged in the frame of the recent views (``T_local``, the pose its scan entered the local map at)."""
        T = np.array(T_world_sensor, dtype=np.float64)
        # a keyframe's view only while movers are about (map.visibility.movers_gate); before the first
        # probe's verdict (decided here, on the front end's thread) its image waits until asked
        view = (t, self._visibility.movers_gate and self._gate.probes == 0) if self._movers(t) else None
        if not self._has_backend:
            if self._keyframes.is_keyframe(T):
                self._worker.call("add_scan", scan.points, T, scan.sweep, view)
                if self._judging():
                    self._awaiting.push(t, (scan.points, T), T_local)
        elif self._keyframes.is_keyframe(T, scan.source_points):
            self._worker.call("add_keyframe", len(self._poses), scan.points, T, scan.sweep, view)
            if self._judging():
                self._awaiting.push(t, self._keyframes_submitted, T_local)
            self._keyframes_submitted += 1
        self._admit_due(t)

    def _judging(self) -> bool:
        """``map.visibility.scan_window_s`` applies: map keyframes wait for the scans around them."""
        v = self._visibility
        return v.enabled and v.scan_window_s > 0

    def _admit_due(self, t_now: float) -> None:
        """The waiting keyframes whose window has passed at ``t_now`` (all: ``inf``), to the
        background thread with the views of the scans around them."""
        window = self._visibility.scan_window_s
        for t_k, payload, T_local in self._awaiting.due(t_now):
            # no movers seen since the window began: nothing to judge
            views = self._recent.around(t_k, window) if self._movers(t_k - window) else []
            self._worker.call("admit", payload, T_local, views)

    def _deskew(self, pts: np.ndarray, point_times, t: float, samples) -> tuple[np.ndarray, Sweep | None]:
        """``config.preprocess.deskew``: with the IMU, the filter's nominal state propagated through
        the frame's samples (its velocity and bias estimates) gives the sensor's poses inside the
        sweep; without one (or through an IMU gap), the last frame-to-frame motion. Returns the
        points in the frame of ``t`` and the sweep (where each ray started, for the visibility
        tests), or the points as given and None."""
        s = np.asarray(point_times, dtype=np.float64).reshape(-1)
        if len(s) != len(pts) or not np.isfinite(s).all():
            raise MapperInputError(f"point_times must be {len(pts)} finite seconds (one per point), got shape "
                                   f"{np.shape(point_times)}")
        mode = self.config.preprocess.deskew
        if mode == "none":
            return pts, None
        if mode == "imu" and self.use_imu and samples is not None and self._ekf is not None:
            knots = self._ekf.sweep_poses(samples, t, max_imu_gap=self._clock.max_gap)
            if knots is not None:
                times, T_world_imu = knots
                T_now_knot = self._T_sensor_imu @ se3.inv(T_world_imu[-1]) @ T_world_imu @ self._T_imu_sensor
                self.stats.deskewed += 1
                self.stats.deskewed_imu += 1
                return deskew_with_poses(pts, s, times - t, T_now_knot), Sweep.of(s, times - t, T_now_knot)
        if len(self._poses) < 2:
            return pts, None  # no motion estimate yet
        dt = self._sensor_stamps[-1] - self._sensor_stamps[-2]
        self.stats.deskewed += 1
        knot_times, T_now_knot = constant_velocity_knots(se3.relative(self._poses[-2], self._poses[-1]), dt)
        return deskew_with_poses(pts, s, knot_times, T_now_knot), Sweep.of(s, knot_times, T_now_knot)

    # --------------------------------------------------------------------------------- the end
    def _close(self, traj: Trajectory) -> RunResult:
        t_start = time.perf_counter()
        self._admit_due(np.inf)  # the last keyframes, judged by the scans there are after them
        # the keyframes still queued, the final optimisation and the map (their time counts as the run's)
        poses = self._worker.ask("finish", traj.poses, self._gate)
        kmap = self._kmap = self._worker.close()
        self._busy += time.perf_counter() - t_start
        for name, value in dataclasses.asdict(kmap.counts).items():
            setattr(self.stats, name, value)
        self.stats.scan_voxel_m = self._odom.voxel_size
        odometry = None
        if poses is not None:
            odometry, traj = traj, Trajectory(poses, traj.timestamps)
        return RunResult(traj, None, self._busy, kmap.vmap, self.stats, odometry, kmap.backend)

    def map_points(self) -> np.ndarray:
        """(N, 3) world points of the voxel map as it stands (optimised after ``finish()``; rebuilt
        at the graph's current poses first when a loop closure made it stale)."""
        if self._kmap is not None:
            return self._kmap.points(self._gate)
        return self._worker.ask("points", self._gate)
