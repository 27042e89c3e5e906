"""Motion compensation of a LiDAR sweep whose points were measured at different times.

A spinning LiDAR sweeps for about 0.1 s while it moves; each point is in the sensor frame of its
own time. Both functions move every point into the sensor frame at the scan's timestamp:

* ``deskew``: the sensor's motion at constant velocity, ``T_prev_curr`` over ``dt`` seconds (the
  last frame-to-frame motion, as kiss-icp does), as a screw (a constant twist, kiss-icp's
  ``exp(s * log(delta))``: an arc in a turn), sampled at :data:`CONSTANT_VELOCITY_KNOTS` knots;
* ``deskew_with_poses``: the sensor's poses at knot times inside the sweep (from the IMU, as LIO
  systems do: :func:`flockmap.fusion.propagation.sweep_poses`), interpolated per point.

Rotation is interpolated on the geodesic, translation linearly (as :func:`flockmap.geometry.se3.interpolate`),
once per distinct point time (a spinning sensor's points share one time per column), then
applied to the points in one compiled pass.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from flockmap.geometry import se3
from flockmap.registration.int_hash import first_occurrences

#: poses of the constant-velocity screw per interval ``dt``, interpolated between (the chord of an
#: arc 1/20 as long deviates from it 400x less: 0.1 mm on a 0.3 rad, 1.2 m turn)
CONSTANT_VELOCITY_KNOTS = 21


@dataclass(frozen=True)
class Sweep:
    """A motion-distorted sweep after deskewing: when each point fired and where the sensor was
    then, in the frame of the scan's timestamp (the rays' origins, for the visibility tests)."""

    point_times: np.ndarray  # (N,) s from the scan's timestamp, one per point
    origins: np.ndarray  # (K, 4) [t, x, y, z]: the sensor's origin at K >= 2 increasing times

    @staticmethod
    def of(point_times: np.ndarray, knot_times: np.ndarray, T_now_knot: np.ndarray) -> "Sweep":
        return Sweep(np.asarray(point_times, dtype=np.float64),
                     np.column_stack([np.asarray(knot_times, dtype=np.float64), T_now_knot[:, :3, 3]]))

    def subset(self, index: np.ndarray) -> "Sweep":
        return Sweep(self.point_times[index], self.origins)


def constant_velocity_knots(T_prev_curr: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """(knot times, ``T_now_knot``) of the constant-velocity screw over the interval ``dt`` before
    the timestamp (``T_prev_curr``: ``T_sensor(t - dt)_sensor(t)``), for :func:`deskew_with_poses`."""
    alpha = np.linspace(-1.0, 0.0, CONSTANT_VELOCITY_KNOTS)
    return alpha * dt, se3.screw_power(T_prev_curr, alpha)


def deskew(points_sensor: np.ndarray, point_times: np.ndarray, T_prev_curr: np.ndarray, dt: float) -> np.ndarray:
    """``points_sensor`` (N, 3), point ``i`` measured ``point_times[i]`` seconds after the scan's
    timestamp (negative: before), in the frame of the scan's timestamp. ``T_prev_curr`` is the
    motion of one interval of ``dt`` seconds (``T_sensor(t - dt)_sensor(t)``)."""
    return deskew_with_poses(points_sensor, point_times, *constant_velocity_knots(T_prev_curr, dt))


def deskew_with_poses(points_sensor: np.ndarray, point_times: np.ndarray, knot_times: np.ndarray,
                      T_now_knot: np.ndarray) -> np.ndarray:
    """``points_sensor`` (N, 3), point ``i`` measured ``point_times[i]`` seconds from the scan's
    timestamp, in the frame of the scan's timestamp. ``T_now_knot`` (K, 4, 4) are the sensor's
    poses at ``knot_times`` (K,) (seconds from the timestamp, increasing, K >= 2) in the sensor
    frame of the timestamp; each point takes the pose interpolated between its two knots (times
    outside the knots extrapolate the first or last interval)."""
    knot_times = np.ascontiguousarray(knot_times, dtype=np.float64)
    T_now_knot = np.asarray(T_now_knot, dtype=np.float64)
    R_k, t_k = np.ascontiguousarray(T_now_knot[:, :3, :3]), np.ascontiguousarray(T_now_knot[:, :3, 3])
    # per interval the rotation R_j exp(alpha log(R_j^T R_j+1)), as se3.interpolate, its log once
    log_k = se3.so3_log(np.einsum("kji,kjl->kil", R_k[:-1], R_k[1:])).reshape(-1, 3)  # one batched call
    # each point's pose once per distinct firing time: a sweep's points share a few thousand
    s, index = _distinct(np.asarray(point_times, dtype=np.float64).reshape(-1))
    return _deskew(np.ascontiguousarray(points_sensor, dtype=np.float64), index, s, knot_times, R_k, t_k, log_k)


@njit(cache=True, nogil=True)
def _deskew(points, index, s, knot_times, R_k, t_k, log_k):
    """Point ``m`` at the pose interpolated at its time ``s[index[m]]``, the poses made once per
    distinct time ``s``, in one compiled pass. It replaced a batched exponential and stacked
    products (0.85 ms for 28k points alone, 2.0 ms in a run, where each numpy call waited for the
    GIL)."""
    D, K = s.shape[0], knot_times.shape[0]
    R = np.empty((D, 3, 3))
    t = np.empty((D, 3))
    for d in range(D):
        j = min(max(np.searchsorted(knot_times, s[d], side="right") - 1, 0), K - 2)
        alpha = (s[d] - knot_times[j]) / (knot_times[j + 1] - knot_times[j])
        se3.compose_exp_into(R_k[j], alpha * log_k[j, 0], alpha * log_k[j, 1], alpha * log_k[j, 2], R[d])
        for a in range(3):
            t[d, a] = (1.0 - alpha) * t_k[j, a] + alpha * t_k[j + 1, a]
    out = np.empty((points.shape[0], 3))
    for m in range(points.shape[0]):
        k = index[m]
        x, y, z = points[m, 0], points[m, 1], points[m, 2]
        for i in range(3):
            out[m, i] = R[k, i, 0] * x + R[k, i, 1] * y + R[k, i, 2] * z + t[k, i]
    return out


def _distinct(times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``np.unique(times, return_inverse=True)`` (finite float64 times) by hashing instead of
    sorting the points: a sweep has a few thousand distinct firing times among tens of thousands
    of points (28k points: 0.7 ms -> 0.1 ms). Only the distinct values are sorted."""
    canonical = np.ascontiguousarray(times, dtype=np.float64) + 0.0  # -0.0 -> 0.0: equal values, one key
    first, inverse = first_occurrences(canonical.view(np.int64))
    values = canonical[first]
    order = np.argsort(values, kind="stable")
    rank = np.empty(len(order), dtype=np.int64)
    rank[order] = np.arange(len(order))
    return values[order], rank[inverse]
