"""Strapdown integration of IMU samples: the nominal-state step of the EKF, and the poses inside
a LiDAR sweep that IMU deskewing interpolates (FAST-LIO's propagation over a scan).

The IMU frame is the body frame; ``R`` is ``R_world_imu``, ``p`` and ``v`` the IMU's position and
velocity in the world frame, ``g_world`` gravity (``(0, 0, -9.81)`` in a z-up world). Sample ``i``
holds over the interval that ends at it (``dts[i]``), as in :class:`flockmap.fusion.ekf.PoseEkf`.
"""

from __future__ import annotations

import numpy as np

from flockmap.fusion.imu import ImuSamples
from flockmap.geometry import se3


def integrate_nominal(p: np.ndarray, v: np.ndarray, R: np.ndarray, dts: np.ndarray, w_imu: np.ndarray,
                      a_imu: np.ndarray, g_world: np.ndarray, poses: list | None = None):
    """Integrate bias-corrected rates ``w_imu`` (rad/s) and specific forces ``a_imu`` (m/s^2), one
    step of ``dts[i]`` seconds each; returns ``(p, v, R)`` at the end. With a ``poses`` list, the
    pose ``T_world_imu`` after every step is appended to it.

    Step ``i``: ``a_world = R_i a_i + g``, ``p += v dt + a_world dt^2 / 2``, ``v += a_world dt``,
    ``R_{i+1} = R_i exp(w_i dt)``. Only the rotation chain is a loop (one 3x3 product per
    sample); the exponentials and the position/velocity sums are vectorised."""
    dts = np.asarray(dts, dtype=np.float64)
    n = len(dts)
    if n == 0:
        return p, v, R
    dR = se3.so3_exp_batch(np.asarray(w_imu, dtype=np.float64) * dts[:, None])
    Rs = np.empty((n + 1, 3, 3))
    Rs[0] = R
    for i in range(n):
        Rs[i + 1] = Rs[i] @ dR[i]
    a_world = np.einsum("nij,nj->ni", Rs[:-1], np.asarray(a_imu, dtype=np.float64)) + g_world
    dt = dts[:, None]
    vs = v + np.cumsum(a_world * dt, axis=0)  # the velocity after each step
    v_before = np.vstack([np.asarray(v, dtype=np.float64)[None], vs[:-1]])
    ps = p + np.cumsum(v_before * dt + (0.5 * dt * dt) * a_world, axis=0)
    if poses is not None:
        poses.extend(se3.make_T(Rs[i + 1], ps[i]) for i in range(n))
    return ps[-1], vs[-1], Rs[-1]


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
