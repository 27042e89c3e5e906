"""The ground as a measurement of a ground vehicle's height, roll and pitch.

Scan-to-map ICP holds the height and the tilt through the ground and the lower walls. Where
traffic hides them (a car in the next lane hides the ground on that side), the registration's
height and roll go soft, and each scan's error enters the local map it is later matched against.
The ground that stays visible says more than ICP's one point per metre voxel makes of it: every
return on it, out to tens of metres, fixes the height of the sensor above it, and its spread
fixes the tilt.

Per scan, at the filter's pose (world frame, z up):

1. :func:`ground_returns`: the returns below the sensor, in a horizontal ring
   (``min_range`` .. ``max_range``), that lie within ``plane_threshold`` of one plane fitted to
   them by iterated least squares from the lowest returns up (it must be tilted at most
   ``max_tilt_deg``): the scan's own ground;
2. :func:`ground_alignment`: those returns whose cells the ground height map
   (:class:`flockmap.mapping.ground_map.GroundHeightMap`) already holds, from earlier scans, and
   whose height is within ``residual_gate`` of it, give the least-squares correction
   ``[dz, phi_x, phi_y]`` (a height change and a world-frame tilt about the IMU) that puts them
   on the mapped ground, with its covariance ``floor^2 + sigma_scale * rmse^2 * inv(J^T J)``
   (the floors stand for what a map built from earlier estimates cannot know better);
3. the filter takes that as a 3-dof update (:meth:`flockmap.fusion.ekf.PoseEkf.update_subspace`);
   then the scan's ground returns within ``insert_range`` go into the map's cells that have seen
   fewer than ``max_observations`` scans.

It needs ground under and around the vehicle that earlier scans saw (a ground vehicle, not a
drone or a handheld camera) and it does not assume the world is flat: each cell keeps its own
height.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from flockmap.ranges import Count, Degrees, NonNegative, Positive


@dataclass(frozen=True)
class GroundParams:
    """Ground height and tilt as a filter measurement (LiDAR); lengths in metres."""

    enabled: bool = False  # a ground vehicle: fuse the scan's ground against the mapped ground (height, roll, pitch)
    cell_size: Positive = 1.0  # m, cells of the ground height map
    min_range: NonNegative = 3.0  # m, horizontal distance from the sensor of the ground returns used ...
    max_range: Positive = 30.0  # m ... and the farthest
    below_sensor_m: NonNegative = 0.5  # m, ground candidates lie at least this far below the sensor
    plane_threshold: Positive = 0.1  # m, a return this close to the scan's fitted ground plane is ground
    max_tilt_deg: Degrees = 10.0  # the fitted plane's normal is at most this far from the world's up
    residual_gate: Positive = 0.3  # m, ground returns this far from their cell's mapped height are left out
    insert_range: Positive = 20.0  # m, ground returns this close fill the ground height map ...
    max_observations: Count = 3  # ... a cell averages its first this many scans, then stays as it is
    map_radius: Positive = 100.0  # m, cells farther from the sensor are dropped
    min_points: Count = 200  # fewer matched ground returns: no measurement
    height_floor: Positive = 0.01  # m, smallest standard deviation of a ground height measurement
    tilt_floor_deg: Positive = 0.05  # deg, smallest standard deviation of its roll and pitch
    sigma_scale: NonNegative = 1.0  # covariance = floor^2 + scale * rmse^2 * inv(J^T J)


@dataclass(frozen=True)
class GroundFix:
    """A correction ``[dz, phi_x, phi_y]`` of the pose (metres, radians; world frame, tilt about
    the given origin) that puts the scan's ground on the mapped ground, and its covariance."""

    delta: np.ndarray  # (3,)
    covariance: np.ndarray  # (3, 3)
    points: int
    rmse: float  # m, residual after the correction


def ground_returns(points_world: np.ndarray, sensor_world: np.ndarray, p: GroundParams) -> np.ndarray:
    """Boolean mask of the returns on the scan's ground plane (see the module docstring)."""
    pts = np.asarray(points_world, dtype=np.float64)
    rel = pts - np.asarray(sensor_world, dtype=np.float64)[:3]
    r2 = rel[:, 0] ** 2 + rel[:, 1] ** 2
    cand = (r2 >= p.min_range**2) & (r2 <= p.max_range**2) & (rel[:, 2] <= -p.below_sensor_m)
    mask = np.zeros(len(pts), dtype=bool)
    if cand.sum() < 3:
        return mask
    c = rel[cand]
    A = np.column_stack([c[:, 0], c[:, 1], np.ones(len(c))])
    coef = np.array([0.0, 0.0, np.percentile(c[:, 2], 10.0)])  # from the lowest returns up
    for window in (3.0, 2.0, 1.0):
        near = np.abs(c[:, 2] - A @ coef) <= window * p.plane_threshold
        if near.sum() < 3:
            return mask
        coef = np.linalg.lstsq(A[near], c[near, 2], rcond=None)[0]
    if np.degrees(np.arctan(np.hypot(coef[0], coef[1]))) > p.max_tilt_deg:
        return mask
    mask[np.flatnonzero(cand)] = np.abs(c[:, 2] - A @ coef) <= p.plane_threshold
    return mask


def ground_alignment(ground_world: np.ndarray, origin_world: np.ndarray, ground_map,
                     p: GroundParams) -> GroundFix | None:
    """The correction that puts ``ground_world`` (Nx3, the scan's ground returns at the filter's
    pose) onto ``ground_map`` (anything with ``heights(xy) -> (height, known)``, such as
    :class:`flockmap.mapping.ground_map.GroundHeightMap`), tilting about ``origin_world``; None
    when too few returns match or they do not fix the tilt (all on a line)."""
    g = np.asarray(ground_world, dtype=np.float64)
    if len(g) < p.min_points:
        return None
    h, known = ground_map.heights(g[:, :2])
    r = np.where(known, g[:, 2] - np.nan_to_num(h), np.inf)
    use = np.abs(r) <= p.residual_gate
    if use.sum() < p.min_points:
        return None
    q, r = g[use] - np.asarray(origin_world, dtype=np.float64)[:3], r[use]
    # z after a height change dz and a small world rotation phi about the origin: z + dz + phi x q
    J = np.column_stack([np.ones(len(q)), q[:, 1], -q[:, 0]])
    JtJ = J.T @ J
    eig = np.linalg.eigvalsh(JtJ)
    if eig[0] <= 1e-6 * eig[-1]:
        return None
    delta = -np.linalg.solve(JtJ, J.T @ r)
    res = r + J @ delta
    rmse = float(np.sqrt(np.mean(res**2)))
    floor = np.diag([p.height_floor**2] + [np.radians(p.tilt_floor_deg) ** 2] * 2)
    cov = floor + p.sigma_scale * rmse**2 * np.linalg.inv(JtJ)
    return GroundFix(delta, 0.5 * (cov + cov.T), int(use.sum()), rmse)
