"""Error-state EKF fusing IMU propagation with odometry pose updates.

Nominal state: position ``p`` and velocity ``v`` of the IMU in the world frame, orientation
``R_world_imu``, accelerometer bias ``ba`` and gyroscope bias ``bg``. The filter estimates the
15-dim error state ``[dp, dv, dtheta, dba, dbg]`` with orientation errors on the right,
``R = R_nominal @ exp(dtheta)``, so orientation is handled on the manifold.

The Kalman update is filterpy's ``update`` (Joseph form), and so is the constant-velocity
model's covariance step (``predict``); the IMU intervals' covariance step is compiled
(:func:`flockmap.fusion.propagation.covariance_step`, the same ``F P F^T + Q``), as is the
nominal-state integration; the error injection and the NIS gate are ours.

An update past the NIS gate (``outliers``): "downweight" (the default) fuses it with R scaled by
``sqrt(NIS / gate)``, Huber's weight, so its correction stays about the gate's size; "reject"
drops it, and after ``max_consecutive_rejections`` in a row re-anchors the pose on the measurement.

Prediction uses, per frame interval:
* the IMU samples, one propagation step per sample, when they cover the interval;
* otherwise a constant-velocity model (angular rate held at its last estimate, zero acceleration)
  with the larger ``cv_*`` process noise: this is the whole model without an IMU, and the
  fallback through IMU gaps (each gap is logged).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Literal

import numpy as np
from filterpy.kalman import predict as kf_predict
from filterpy.kalman import update as kf_update
from scipy.stats import chi2

from flockmap.fusion.adaptive import WindowedNoiseAdapter
from flockmap.fusion.errors import FusionError
from flockmap.fusion.imu import GRAVITY_M_S2, ImuNoise, ImuSamples
from flockmap.fusion.propagation import covariance_step, integrate_nominal, sweep_poses
from flockmap.geometry import se3
from flockmap.ranges import NonNegativeInt, Positive, Probability

log = logging.getLogger(__name__)

# Error-state slices.
P_, V_, TH_, BA_, BG_ = slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12), slice(12, 15)
ADAPT_OUTLIER_FACTOR = 10.0  # innovations beyond this many gates are outliers, even for R adaptation
_H = np.zeros((6, 15))
_H[0:3, P_] = np.eye(3)
_H[3:6, TH_] = np.eye(3)


@dataclass(frozen=True)
class EkfParams:
    """The filter's noise model and gate (``imu_noise``: the IMU's densities, fusion/imu.py)."""

    imu_noise: ImuNoise = ImuNoise()
    q_scale: Positive = 5.0  # multiplies the IMU noise densities in the filter (unmodelled effects)
    cv_accel_sigma: Positive = 3.0  # m/s^2/sqrt(Hz), process noise of the constant-velocity model
    cv_gyro_sigma: Positive = 0.5  # rad/s/sqrt(Hz)
    nis_gate_probability: Probability = 0.999  # chi-square gate on the 6-dof innovation
    max_consecutive_rejections: NonNegativeInt = 3  # outliers "reject": then the filter re-anchors on the odometry pose
    gravity_m_s2: Positive = GRAVITY_M_S2
    outliers: Literal["downweight", "reject"] = "downweight"  # an update past the NIS gate: downweight (Huber: R * sqrt(NIS / gate)) | reject (then re-anchor after max_consecutive_rejections)


@dataclass(frozen=True)
class Prediction:
    T_world_imu: np.ndarray
    covariance: np.ndarray  # 6x6 over [dp (world), dtheta (imu)]
    constant_velocity: bool  # True when (part of) the interval had no IMU samples


@dataclass(frozen=True)
class UpdateOutcome:
    accepted: bool  # the measurement was fused (in full, down-weighted, or by re-anchoring)
    nis: float
    gate: float
    reanchored: bool
    T_world_imu: np.ndarray
    downweighted: bool = False  # past the gate, fused with R inflated (outliers "downweight")


class PoseEkf:
    """Error-state EKF on ``T_world_imu``; see the module docstring."""

    def __init__(self, params: EkfParams, use_imu: bool = True, adapter: "WindowedNoiseAdapter | None" = None):
        self.params = params
        self.use_imu = use_imu
        self.adapter = adapter  # innovation-based R adaptation, or None (fixed R)
        self.gate = float(chi2.ppf(params.nis_gate_probability, df=6))
        self.g_world = np.array([0.0, 0.0, -params.gravity_m_s2])
        self.t: float | None = None
        self.p = np.zeros(3)
        self.v = np.zeros(3)
        self.R = np.eye(3)
        self.ba = np.zeros(3)
        self.bg = np.zeros(3)
        self.P = np.eye(15)
        self.omega = np.zeros(3)  # last angular-rate estimate (imu frame), for constant velocity
        self._last_imu_t: float | None = None
        self._rejections = 0
        self._R_prev_update: np.ndarray | None = None
        self._t_prev_update: float | None = None

    # ------------------------------------------------------------------ state
    @property
    def T_world_imu(self) -> np.ndarray:
        return se3.make_T(self.R, self.p)

    def pose_covariance(self) -> np.ndarray:
        idx = np.r_[0:3, 6:9]
        return self.P[np.ix_(idx, idx)].copy()

    def initialize(
        self,
        t: float,
        T_world_imu: np.ndarray,
        *,
        v_world: np.ndarray | None = None,
        bg: np.ndarray | None = None,
        sigma_p: float = 1e-3,
        sigma_v: float = 5.0,
        sigma_rollpitch_rad: float = np.radians(2.0),
        sigma_yaw_rad: float = 1e-4,
        sigma_ba: float = 0.1,
        sigma_bg: float = 0.01,
    ) -> None:
        self.t = float(t)
        self.R = T_world_imu[:3, :3].copy()
        self.p = T_world_imu[:3, 3].copy()
        self.v = np.zeros(3) if v_world is None else np.asarray(v_world, float).copy()
        self.ba = np.zeros(3)
        self.bg = np.zeros(3) if bg is None else np.asarray(bg, float).copy()
        self.omega = np.zeros(3)
        sig = np.r_[
            [sigma_p] * 3,
            [sigma_v] * 3,
            [sigma_rollpitch_rad] * 2 + [sigma_yaw_rad],
            [sigma_ba] * 3,
            [sigma_bg] * 3,
        ]
        self.P = np.diag(sig**2)
        self._last_imu_t = float(t)
        self._R_prev_update, self._t_prev_update = self.R.copy(), self.t

    # ------------------------------------------------------------ prediction
    def _imu_interval(self, dts: np.ndarray, gyro: np.ndarray, accel: np.ndarray) -> None:
        """Propagate through consecutive IMU samples (``dts[i]`` ends at sample ``i``).

        The nominal state integrates every sample; the covariance takes one step over the whole
        interval, linearised at its start with the mean bias-corrected rates. Over a LiDAR frame
        (0.1 s) the difference is far below the noise, and it keeps the filter off the hot path.
        """
        R0 = self.R
        w_all = gyro - self.bg
        a_all = accel - self.ba
        self.p, self.v, self.R = integrate_nominal(self.p, self.v, self.R, dts, w_all, a_all, self.g_world)
        self.omega = w_all[-1]
        n, q = self.params.imu_noise, self.params.q_scale
        self.P = covariance_step(self.P, R0, w_all.mean(axis=0), a_all.mean(axis=0), float(np.sum(dts)),
                                 (q * n.accel_noise_density) ** 2, (q * n.gyro_noise_density) ** 2,
                                 (q * n.accel_bias_random_walk) ** 2, (q * n.gyro_bias_random_walk) ** 2)

    def _cv_step(self, dt: float) -> None:
        """Constant velocity: zero world acceleration, angular rate held."""
        self.p = self.p + self.v * dt
        dR = se3.so3_exp(self.omega * dt)
        self.R = self.R @ dR
        F = np.eye(15)
        F[P_, V_] = np.eye(3) * dt
        F[TH_, TH_] = dR.T
        sa2 = self.params.cv_accel_sigma**2
        n, q = self.params.imu_noise, self.params.q_scale
        Q = np.zeros((15, 15))
        Q[P_, P_] = np.eye(3) * sa2 * dt**3 / 3.0
        Q[P_, V_] = Q[V_, P_] = np.eye(3) * sa2 * dt**2 / 2.0
        Q[V_, V_] = np.eye(3) * sa2 * dt
        Q[TH_, TH_] = np.eye(3) * self.params.cv_gyro_sigma**2 * dt
        Q[BA_, BA_] = np.eye(3) * (q * n.accel_bias_random_walk) ** 2 * dt  # biases keep drifting
        Q[BG_, BG_] = np.eye(3) * (q * n.gyro_bias_random_walk) ** 2 * dt
        _, self.P = kf_predict(np.zeros(15), self.P, F, Q)

    def predict(self, imu: ImuSamples, t: float, max_imu_gap: float = 0.05) -> Prediction:
        """Propagate to time ``t`` with the IMU samples of the interval (``self.t < t_i <= t``)."""
        if self.t is None:
            raise RuntimeError("PoseEkf.predict called before initialize")  # a programming error
        if t <= self.t:
            raise FusionError(f"predict to t={t:.6f} s is not after the filter time {self.t:.6f} s")
        cv = False
        if self.use_imu and len(imu):
            inside = (imu.t > self.t) & (imu.t <= t)  # samples of this interval only
            t_s, g_s, a_s = imu.t[inside], imu.gyro[inside], imu.accel[inside]
            # Segments between gaps are integrated sample by sample; gaps at constant velocity.
            edges = np.concatenate([[self.t], t_s])
            dts = np.diff(edges)
            t_prev, start = self.t, 0
            for gap in np.flatnonzero(dts > max_imu_gap):
                if gap > start:
                    self._imu_interval(dts[start:gap], g_s[start:gap], a_s[start:gap])
                log.warning("IMU gap of %.3f s before t=%.3f s: constant-velocity prediction", dts[gap], t_s[gap])
                self._cv_step(dts[gap])
                cv = True
                # the sample that ends the gap starts the next segment with a zero-length step
                dts[gap] = 0.0
                start = gap
            if len(t_s) > start:
                self._imu_interval(dts[start:], g_s[start:], a_s[start:])
            t_prev = t_s[-1] if len(t_s) else self.t
            tail = t - t_prev
            if tail > max_imu_gap:
                log.warning("IMU gap of %.3f s before t=%.3f s: constant-velocity prediction", tail, t)
                self._cv_step(tail)
                cv = True
            elif tail > 0 and len(t_s):  # hold the last sample over the short tail
                self._imu_interval(np.array([tail]), g_s[-1:], a_s[-1:])
            elif tail > 0:
                self._cv_step(tail)
                cv = True
        else:
            if self.use_imu:
                log.warning("no IMU samples in (%.3f, %.3f] s: constant-velocity prediction", self.t, t)
            self._cv_step(t - self.t)
            cv = True
        self.t = float(t)
        return Prediction(self.T_world_imu, self.pose_covariance(), cv)

    def sweep_poses(self, imu: ImuSamples, t: float, max_imu_gap: float = 0.05):
        """The nominal state's poses from the filter's time to ``t`` through ``imu`` (the samples
        of the interval), with the current velocity and bias estimates, without changing the
        filter: ``(times, T_world_imu)`` for deskewing the sweep that ends at ``t``, or None when
        the samples do not cover the interval (:func:`flockmap.fusion.propagation.sweep_poses`)."""
        if self.t is None or not self.use_imu or t <= self.t:
            return None
        return sweep_poses(self.t, self.T_world_imu, self.v, self.ba, self.bg, self.g_world, imu, t, max_imu_gap)

    # ---------------------------------------------------------------- update
    def update(self, T_world_imu_meas: np.ndarray, R_meas: np.ndarray) -> UpdateOutcome:
        """Fuse a pose measurement with covariance ``R_meas`` (6x6 over [dp world, dtheta imu])."""
        if self.t is None:
            raise RuntimeError("PoseEkf.update called before initialize")  # a programming error
        if T_world_imu_meas.shape != (4, 4) or not np.all(np.isfinite(T_world_imu_meas)):
            raise FusionError("pose measurement must be a finite 4x4 matrix")
        z = np.r_[T_world_imu_meas[:3, 3] - self.p, se3.so3_log(self.R.T @ T_world_imu_meas[:3, :3])]
        R_nominal = R_meas
        if self.adapter is not None:
            R_meas = self.adapter.adapt(R_meas)
        HPHt = _H @ self.P @ _H.T
        S = HPHt + R_meas
        nis = float(z @ np.linalg.solve(S, z))
        if self.adapter is not None and nis < ADAPT_OUTLIER_FACTOR * self.gate:
            # gated-out but plausible innovations count too, or a noisier sensor could never raise R
            self.adapter.observe(z, HPHt, R_nominal)
        if nis > self.gate and self.params.outliers == "downweight":
            # Huber's weight sqrt(gate / NIS) on the measurement: the correction's Mahalanobis size is
            # capped near the gate's, so a registration that slid a few centimetres (moving objects,
            # a corrupted local map) nudges the state instead of being trusted or dropped, and a
            # persistent offset (the filter itself drifted) is still followed, a bounded step per
            # update. 50 m world, 30% moving returns, five seeds: median ATE 0.018 against 0.040 m
            # with "reject", whose re-anchoring adopted registrations 10-20 cm off.
            R_meas = R_meas * np.sqrt(nis / self.gate)
            self._fuse(z, R_meas)
            return UpdateOutcome(True, nis, self.gate, False, self.T_world_imu, downweighted=True)
        if nis > self.gate:
            self._rejections += 1
            if self._rejections <= self.params.max_consecutive_rejections:
                return UpdateOutcome(False, nis, self.gate, False, self.T_world_imu)
            log.warning(
                "%d consecutive odometry updates failed the NIS gate (last %.1f > %.1f): re-anchoring on odometry",
                self._rejections, nis, self.gate,
            )
            self._reanchor(T_world_imu_meas, R_meas)
            return UpdateOutcome(True, nis, self.gate, True, self.T_world_imu)
        self._fuse(z, R_meas)
        return UpdateOutcome(True, nis, self.gate, False, self.T_world_imu)

    def _fuse(self, z: np.ndarray, R_meas: np.ndarray) -> None:
        self._rejections = 0
        dx, self.P = kf_update(np.zeros(15), self.P, z, R_meas, _H)
        self._inject(dx)
        self._track_rate()

    def update_subspace(self, y: np.ndarray, H_pose: np.ndarray, R_meas: np.ndarray) -> UpdateOutcome:
        """Fuse a measurement of part of the pose: ``y = H_pose @ [dp (world), dtheta (imu)] + noise``
        (``y``: k values, ``H_pose``: k x 6, ``R_meas``: k x k), the correction a sensor says the
        nominal pose needs in those k directions (a ground plane's height and tilt). Gated by NIS
        at the filter's gate probability with k degrees of freedom; a rejected one is dropped
        (it never re-anchors the filter)."""
        if self.t is None:
            raise RuntimeError("PoseEkf.update_subspace called before initialize")  # a programming error
        y = np.asarray(y, dtype=np.float64).reshape(-1)
        H = np.asarray(H_pose, dtype=np.float64) @ _H
        if H.shape != (len(y), 15) or np.shape(R_meas) != (len(y), len(y)) or not np.all(np.isfinite(y)):
            raise FusionError("a subspace measurement needs finite y (k,), H_pose (k, 6) and R (k, k)")
        S = H @ self.P @ H.T + R_meas
        nis = float(y @ np.linalg.solve(S, y))
        gate = float(chi2.ppf(self.params.nis_gate_probability, df=len(y)))
        if nis > gate:
            return UpdateOutcome(False, nis, gate, False, self.T_world_imu)
        dx, self.P = kf_update(np.zeros(15), self.P, y, R_meas, H)
        self._inject(dx)
        return UpdateOutcome(True, nis, gate, False, self.T_world_imu)

    def _inject(self, dx: np.ndarray) -> None:
        self.p = self.p + dx[P_]
        self.v = self.v + dx[V_]
        self.R = self.R @ se3.so3_exp(dx[TH_])
        self.ba = self.ba + dx[BA_]
        self.bg = self.bg + dx[BG_]
        # Reset Jacobian of the right-perturbation error is I - 0.5*skew(dtheta); negligible.

    def _reanchor(self, T_world_imu: np.ndarray, R_meas: np.ndarray) -> None:
        self.p = T_world_imu[:3, 3].copy()
        self.R = T_world_imu[:3, :3].copy()
        idx = np.r_[0:3, 6:9]
        self.P[idx, :] = 0.0
        self.P[:, idx] = 0.0
        self.P[np.ix_(idx, idx)] = R_meas
        self.P[V_, V_] += np.eye(3) * 1.0
        self._rejections = 0
        self._track_rate()

    def _track_rate(self) -> None:
        """Without IMU, the angular rate of the constant-velocity model comes from the poses."""
        if not self.use_imu and self._t_prev_update is not None and self.t > self._t_prev_update:
            dt = self.t - self._t_prev_update
            self.omega = se3.so3_log(self._R_prev_update.T @ self.R) / dt
        self._R_prev_update, self._t_prev_update = self.R.copy(), self.t


def static_alignment(imu: ImuSamples, gravity_m_s2: float = GRAVITY_M_S2) -> tuple[np.ndarray, np.ndarray] | None:
    """Roll/pitch (``R_world_imu`` with yaw 0) and gyro bias from a static IMU window.

    Returns None when the window does not look static (mean specific force far from g, or the
    gyro is turning), in which case the caller assumes a level start.
    """
    if len(imu) < 10:
        return None
    f = imu.accel.mean(axis=0)
    if abs(np.linalg.norm(f) - gravity_m_s2) > 0.3 or np.linalg.norm(imu.gyro.mean(axis=0)) > 0.05:
        return None
    if np.max(np.std(imu.accel, axis=0)) > 0.5:
        return None
    up_imu = f / np.linalg.norm(f)  # at rest the specific force points up
    return se3.rotation_between(up_imu, [0.0, 0.0, 1.0]), imu.gyro.mean(axis=0)  # yaw stays 0
