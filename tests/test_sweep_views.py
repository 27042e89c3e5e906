"""Visibility views of motion-distorted sweeps: every ray starts where the sensor was when it fired.

A deskewed sweep's points are in the frame of its timestamp, but the sensor moved during the
sweep (up to a metre at 10 m/s); the free space in front of each return lies on the ray from the
sensor's position at that return's time, not from the frame's origin. Rays from the frame's origin
pass beside the real ones and read static points at occluding edges as seen through.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from conftest import simulate_motion_distorted
from flockmap.datasets.registry import open_dataset
from flockmap.geometry import se3
from flockmap.mapping.visibility import RangeImage, VisibilityParams, seen_through_mask
from flockmap.registration.deskew import Sweep, constant_velocity_knots, deskew_with_poses
from flockmap.registration.voxel import voxel_centroids


def _moving_sweep(pole: bool = False):
    """A wall at x = 10 m (and with ``pole``, a pole of radius 0.2 m at (5, 0) in front of it),
    swept in 0.1 s by a sensor that drives 1 m along y meanwhile (its origin at time t from the
    timestamp is (0, 10 t, 0)): rays every 0.5 deg of azimuth (one column, one firing time) and
    1 deg of elevation, as (deskewed points in the timestamp's frame, their rays' origins, sweep)."""
    az = np.radians(np.arange(-40.0, 40.0, 0.5) + 0.25)  # one ray per pixel, at its centre
    el = np.radians(np.arange(-8.0, 8.0, 1.0) + 0.5)
    col_times = -0.1 + 0.1 * (az - az[0]) / (az[-1] - az[0])  # the sweep turns with time
    a, e = np.meshgrid(az, el)
    times = np.broadcast_to(col_times, a.shape).ravel()
    d = np.column_stack([np.cos(e.ravel()) * np.cos(a.ravel()), np.cos(e.ravel()) * np.sin(a.ravel()), np.sin(e.ravel())])
    origin = np.column_stack([np.zeros(len(times)), 10.0 * times, np.zeros(len(times))])
    s = 10.0 / d[:, 0]  # where each ray meets the wall
    if pole:  # or the pole first: |o + s d - c|^2 = R^2 in the horizontal plane
        c, R = np.array([5.0, 0.0]), 0.2
        dx, ox = d[:, :2], origin[:, :2] - c
        qa, qb, qc = (dx**2).sum(1), 2 * (dx * ox).sum(1), (ox**2).sum(1) - R**2
        disc = qb**2 - 4 * qa * qc
        hit = disc > 0
        s[hit] = np.minimum(s[hit], (-qb[hit] - np.sqrt(disc[hit])) / (2 * qa[hit]))
    points = origin + d * s[:, None]
    # one return behind the sensor, 8 deg down: the image's rows start there, so the wall's rays
    # lie at the centres of theirs
    points = np.vstack([points, [-10.0, 0.0, -10.0 * np.tan(np.radians(8.0))]])
    origin, times = np.vstack([origin, [0.0, 0.0, 0.0]]), np.append(times, 0.0)
    T_now_knot = np.array([se3.make_T(t=(0.0, -1.0, 0.0)), np.eye(4)])
    return points, origin, Sweep.of(times, np.array([-0.1, 0.0]), T_now_knot)


def test_a_sweep_image_holds_the_ranges_from_where_the_sensor_was():
    points, origin, sweep = _moving_sweep()
    p = dataclasses.replace(VisibilityParams(), window=1, ground_test=False)
    image = RangeImage.from_points(points, p, sweep)
    rays = points - origin  # the ray of each return, from the sensor at its time
    r = np.linalg.norm(rays, axis=1)
    row = np.floor((np.arcsin(rays[:, 2] / r) - image.el0) / image.el_res).astype(int)
    col = np.floor(np.mod(np.arctan2(rays[:, 1], rays[:, 0]), 2 * np.pi) / image.az_res).astype(int)
    stored = image.ranges.astype(np.float64)[row, col]
    np.testing.assert_allclose(stored[:-1], r[:-1], rtol=0, atol=0.01)  # (float16: 8 mm steps at 13 m)
    from_frame_origin = np.linalg.norm(points, axis=1)
    assert np.abs(from_frame_origin - r).max() > 0.3  # what the rays from the frame's origin would have held
    # the sensor's origin per column: at the columns' times, along the 1 m of the sweep
    swept = np.isfinite(image.origins[:, 0])
    assert np.all(np.abs(image.origins[swept, 0]) < 1e-6)
    assert -1.0 <= image.origins[swept, 1].min() < image.origins[swept, 1].max() <= 0.0
    # without the sweep: one origin, no column origins
    assert RangeImage.from_points(points, p).origins is None


def test_along_the_sweep_the_pole_and_wall_stay_and_free_space_is_free():
    """Another scan's points all around the pole (static, mostly sides this sweep did not see) and
    just behind the wall: none is seen through along the sweep's own rays (the rays from the
    frame's origin pass the pole up to 11 degrees off them; judged from the previous point's
    origin without updating it, the pole's flanks are). Points in the free space before the wall are."""
    points, _, sweep = _moving_sweep(pole=True)
    p = dataclasses.replace(VisibilityParams(), ground_test=False)
    rolled = RangeImage.from_points(points, p, sweep)
    ang = np.radians(np.arange(0.0, 360.0, 5.0))
    z = np.arange(-0.5, 0.6, 0.25)
    a, zz = np.meshgrid(ang, z)
    pole = np.column_stack([5.0 + 0.2 * np.cos(a.ravel()), 0.2 * np.sin(a.ravel()), zz.ravel()])
    wall = np.column_stack([np.full(40, 10.02), np.linspace(-3.0, 3.0, 40), np.zeros(40)])
    static = np.vstack([pole, wall])
    assert not seen_through_mask(static, [(np.eye(4), rolled)], p).any()
    # free space stays free: points between the sensor's path and the wall, off the pole's shadow
    free = np.column_stack([np.full(40, 8.0), np.linspace(-5.0, -2.0, 40), np.zeros(40)])
    assert seen_through_mask(free, [(np.eye(4), rolled)], p).all()


@pytest.fixture(scope="module")
def distorted(tmp_path_factory) -> Path:
    return simulate_motion_distorted(tmp_path_factory, 60)


def test_static_points_of_a_motion_distorted_world_are_not_seen_through(distorted):
    """The simulator's rolling sweeps at cruise speed (5 m/s), deskewed with the ground truth: the
    later scans' (static) points that one scan's view calls seen through. Measured: 0.57% with
    rays from the frame's origin, 0.05% along the sweep (the 100 m world at 10 m/s: 0.64% and 0.01%)."""
    frames = list(open_dataset(distorted))
    p = VisibilityParams()
    counts = np.zeros(3)
    for k in range(30, len(frames) - 5, 4):
        f, before = frames[k], frames[k - 1]
        knots = constant_velocity_knots(se3.relative(before.T_world_sensor_gt, f.T_world_sensor_gt),
                                        f.timestamp - before.timestamp)
        points = deskew_with_poses(f.points, f.point_times, *knots)
        sweep = Sweep.of(f.point_times, *knots)
        views = [RangeImage.from_points(points, p), RangeImage.from_points(points, p, sweep)]
        for lag in (2, 5):
            g, g_before = frames[k + lag], frames[k + lag - 1]
            knots_g = constant_velocity_knots(se3.relative(g_before.T_world_sensor_gt, g.T_world_sensor_gt),
                                              g.timestamp - g_before.timestamp)
            q = voxel_centroids(deskew_with_poses(g.points, g.point_times, *knots_g), 0.5)
            q_world = se3.transform_points(g.T_world_sensor_gt, q)
            flagged = [seen_through_mask(q_world, [(f.T_world_sensor_gt, v)], p).sum() for v in views]
            counts += [len(q), *flagged]
    from_origin, along_sweep = counts[1] / counts[0], counts[2] / counts[0]
    assert from_origin > 0.003  # the scene does show the effect
    assert along_sweep < 0.001 and along_sweep < from_origin / 5

