"""Motion compensation of a LiDAR sweep whose points were measured at different times.

A spinning LiDAR sweeps for about 0.1 s while it moves; each point is in the sensor frame of its
own time. ``deskew`` moves every point into the sensor frame at the scan's timestamp, given the
sensor's motion at constant velocity: ``T_prev_curr`` over ``dt`` seconds (the last frame-to-frame
motion, as kiss-icp does). Rotation is interpolated on the geodesic, translation linearly
(:func:`flockmap.geometry.se3.interpolate`).
"""

from __future__ import annotations

import numpy as np

from flockmap.geometry import se3


def deskew(points_sensor: np.ndarray, point_times: np.ndarray, T_prev_curr: np.ndarray, dt: float) -> np.ndarray:
    """``points_sensor`` (N, 3), point ``i`` measured ``point_times[i]`` seconds after the scan's
    timestamp (negative: before), in the frame of the scan's timestamp. ``T_prev_curr`` is the
    motion of one interval of ``dt`` seconds (``T_sensor(t - dt)_sensor(t)``)."""
    alpha = np.asarray(point_times, dtype=np.float64) / dt
    T_now_then = se3.interpolate(np.eye(4), T_prev_curr, alpha)  # (N, 4, 4): T_sensor(t)_sensor(t + s_i)
    return np.einsum("nij,nj->ni", T_now_then[:, :3, :3], points_sensor) + T_now_then[:, :3, 3]
