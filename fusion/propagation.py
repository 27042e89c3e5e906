"""Strapdown integration of IMU samples: the nominal-state step of the EKF, and the poses inside
a LiDAR sweep that IMU deskewing interpolates (FAST-LIO's propagation over a scan).

The IMU frame is the body frame; ``R`` is ``R_world_imu``, ``p`` and ``v`` the IMU's position and
velocity in the world frame, ``g_world`` gravity (``(0, 0, -9.81)`` in a z-up world). Sample ``i``
holds over the interval that ends at it (``dts[i]``), as in :class:`flockmap.fusion.ekf.PoseEkf`.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from flockmap.fusion.imu import ImuSamples
from flockmap.geometry import se3


def integrate_nominal(p: np.ndarray, v: np.ndarray, R: np.ndarray, dts: np.ndarray, w_imu: np.ndarray,
                      a_imu: np.ndarray, g_world: np.ndarray, poses: list | None = None):
    """Integrate bias-corrected rates ``w_imu`` (rad/s) and specific forces ``a_imu`` (m/s^2), one
    step of ``dts[i]`` seconds each; returns ``(p, v, R)`` at the end. With a ``poses`` list, the
    pose ``T_world_imu`` after every step is appended to it.

    Step ``i``: ``a_world = R_i a_i + g``, ``p += v dt + a_world dt^2 / 2``, ``v += a_world dt``,
    ``R_{i+1} = R_i exp(w_i dt)``, in one compiled loop (a frame's 20 samples: numpy's batched
    exponential, the product chain and the sums were 30-odd calls, each waiting for the GIL while
    the back end's thread held it)."""
    dts = np.ascontiguousarray(dts, dtype=np.float64)
    n = len(dts)
    if n == 0:
        return p, v, R
    T = _integrate(np.asarray(p, dtype=np.float64), np.asarray(v, dtype=np.float64), np.ascontiguousarray(R, dtype=np.float64),
                   dts, np.ascontiguousarray(w_imu, dtype=np.float64).reshape(n, 3),
                   np.ascontiguousarray(a_imu, dtype=np.float64).reshape(n, 3), np.asarray(g_world, dtype=np.float64))
    if poses is not None:
        poses.extend(T[:n])
    return T[n - 1, :3, 3].copy(), T[n, 0, :3].copy(), T[n - 1, :3, :3].copy()


@njit(cache=True, nogil=True)
def _integrate(p, v, R, dts, w, a, g):
    """(n + 1, 4, 4): the pose after each step, then the final velocity in row ``[n, 0, :3]``."""
    n = dts.shape[0]
    out = np.zeros((n + 1, 4, 4))
    Rc = R.copy()
    pc, vc = p.copy(), v.copy()
    Rn = np.empty((3, 3))
    aw = np.empty(3)
    for i in range(n):
        dt = dts[i]
        for r in range(3):
            aw[r] = Rc[r, 0] * a[i, 0] + Rc[r, 1] * a[i, 1] + Rc[r, 2] * a[i, 2] + g[r]
        for r in range(3):
            pc[r] += vc[r] * dt + 0.5 * dt * dt * aw[r]
            vc[r] += aw[r] * dt
        se3.compose_exp_into(Rc, w[i, 0] * dt, w[i, 1] * dt, w[i, 2] * dt, Rn)
        Rc[:, :] = Rn
        out[i, :3, :3] = Rc
        out[i, :3, 3] = pc
        out[i, 3, 3] = 1.0
    out[n, 0, :3] = vc
    return out


def sweep_poses(t0: float, T_world_imu0: np.ndarray, v_world0: np.ndarray, ba: np.ndarray, bg: np.ndarray,
                g_world: np.ndarray, imu: ImuSamples, t1: float, max_gap: float):
    """The IMU's poses from ``t0`` (pose ``T_world_imu0``, velocity ``v_world0``) to ``t1``, at
    ``t0``, at every sample of ``(t0, t1]`` and at ``t1`` (the last sample held over the tail),
    each interval integrated at the mean of its two samples:
    ``(times (K,), T_world_imu (K, 4, 4))``. None when the samples do not cover the interval
    (a step longer than ``max_gap`` seconds, or no sample at all)."""
    inside = (imu.t > t0) & (imu.t <= t1)
    t_s = imu.t[inside]
    if len(t_s) == 0:
        return None
    gyro, accel = imu.gyro[inside] - bg, imu.accel[inside] - ba
    times = np.concatenate([[t0], t_s])
    if t1 > t_s[-1]:
        times = np.append(times, t1)
        gyro, accel = np.vstack([gyro, gyro[-1:]]), np.vstack([accel, accel[-1:]])
    dts = np.diff(times)
    if np.any(dts > max_gap):
        return None
    # each interval at the mean of the samples that bound it (FAST-LIO's midpoint rule; the first
    # interval, whose opening sample belongs to the previous frame, at its closing one): holding
    # the closing sample alone errs by half a sample of the turn rate's change
    gyro[1:], accel[1:] = 0.5 * (gyro[1:] + gyro[:-1]), 0.5 * (accel[1:] + accel[:-1])
    poses = [np.asarray(T_world_imu0, dtype=np.float64)]
    integrate_nominal(T_world_imu0[:3, 3], np.asarray(v_world0, dtype=np.float64), T_world_imu0[:3, :3], dts,
                      gyro, accel, g_world, poses)
    return times, np.array(poses)


def covariance_step(P: np.ndarray, R0: np.ndarray, w_mean: np.ndarray, a_mean: np.ndarray, T: float,
                    accel_var: float, gyro_var: float, accel_bias_var: float, gyro_bias_var: float) -> np.ndarray:
    """The error state's covariance ``F P F^T + Q`` over an interval of ``T`` seconds, linearised
    at its start (orientation ``R0``) with the mean bias-corrected rates ``w_mean`` and specific
    force ``a_mean``; the ``*_var`` are the noise densities squared (per second). Error state
    ``[dp, dv, dtheta, dba, dbg]``, orientation errors on the right (:mod:`flockmap.fusion.ekf`).

    One compiled pass: built in numpy, F and Q were some forty small calls an interval, each
    waiting for the GIL while the back end's thread held it (an interval took 254 us in a run of
    the motion-distorted 100 m world, median, and takes 91 us now, integration included)."""
    return _covariance_step(np.ascontiguousarray(P, dtype=np.float64), np.ascontiguousarray(R0, dtype=np.float64),
                            np.asarray(w_mean, dtype=np.float64), np.asarray(a_mean, dtype=np.float64), float(T),
                            float(accel_var), float(gyro_var), float(accel_bias_var), float(gyro_bias_var))


@njit(cache=True, nogil=True)
def _covariance_step(P, R0, w, a, T, sa2, sg2, sba2, sbg2):
    I3 = np.eye(3)
    # dR = exp(w T) and the right Jacobian Jr(w T), as se3.so3_exp / se3.right_jacobian
    phi = w * T
    K = np.array([[0.0, -phi[2], phi[1]], [phi[2], 0.0, -phi[0]], [-phi[1], phi[0], 0.0]])
    KK = K @ K
    theta2 = phi[0] * phi[0] + phi[1] * phi[1] + phi[2] * phi[2]
    theta = np.sqrt(theta2)
    if theta2 < 1e-16:
        dR = I3 + K
    else:
        dR = I3 + (np.sin(theta) / theta) * K + ((1.0 - np.cos(theta)) / theta2) * KK
    if theta < 1e-6:
        Jr = I3 - 0.5 * K
    else:
        Jr = I3 - (1.0 - np.cos(theta)) / theta**2 * K + (theta - np.sin(theta)) / theta**3 * KK
    Sa = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    Ra = R0 @ Sa
    F = np.eye(15)
    F[0:3, 3:6] = I3 * T
    F[0:3, 6:9] = -0.5 * Ra * T * T
    F[0:3, 9:12] = -0.5 * R0 * T * T
    F[0:3, 12:15] = Ra * T**3 / 6.0
    F[3:6, 6:9] = -Ra * T
    F[3:6, 9:12] = -R0 * T
    F[3:6, 12:15] = 0.5 * Ra * T * T
    F[6:9, 6:9] = dR.T
    F[6:9, 12:15] = -Jr * T
    Q = np.zeros((15, 15))
    for i in range(3):
        Q[i, i] = sa2 * T**3 / 3.0
        Q[i, 3 + i] = Q[3 + i, i] = sa2 * T**2 / 2.0
        Q[3 + i, 3 + i] = sa2 * T
        Q[6 + i, 6 + i] = sg2 * T
        Q[9 + i, 9 + i] = sba2 * T
        Q[12 + i, 12 + i] = sbg2 * T
    return (F @ P) @ F.T + Q
