"""The odometry's moving-point filter: recent scans' free space, the delayed local map."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from flockmap.config import load_config
from flockmap.geometry import se3
from flockmap.mappers.lidar import LidarMapper
from flockmap.mapping.moving_points import DelayedScans, MoverGate, RecentViews
from flockmap.mapping.visibility import RangeImage, VisibilityParams


def _plane(x0: float, ys: np.ndarray, zs: np.ndarray) -> np.ndarray:
    y, z = np.meshgrid(ys, zs)
    return np.column_stack([np.full(y.size, x0), y.ravel(), z.ravel()])


def _scan(rng) -> np.ndarray:
    return rng.uniform(-10, 10, (500, 3))


def test_recent_views_pick_the_scan_nearest_each_offset_on_its_side():
    rng = np.random.default_rng(0)
    views = RecentViews((0.2, 0.5), VisibilityParams(), horizon_s=1.0)
    for k in range(21):  # scans at 0.0 .. 2.0 s, each at x = its time
        views.remember(0.1 * k, se3.make_T(t=(0.1 * k, 0.0, 0.0)), _scan(rng))
    assert len(views) == 11  # 1.0 .. 2.0 s: older ones are forgotten
    picked = [T[0, 3] for T, _ in views.views_around(1.5, [-0.2, -0.5, 0.2, 0.5, -3.0])]
    np.testing.assert_allclose(picked, [1.3, 1.0, 1.7, 2.0])  # nothing 1.5 s or more before 1.5 s is left
    # at least half the offset away on its own side: no scan at or after 2.0 + 0.1
    assert views.views_around(2.0, [0.2]) == []
    # two offsets that land on the same scan ask it once
    assert len(views.views_around(2.0, [-0.2, -0.22])) == 1
    with pytest.raises(ValueError, match="lags_s"):
        RecentViews((), VisibilityParams())


def test_recent_views_make_a_range_image_only_when_a_test_asks_for_it():
    """The views keep their scans' points until asked; the image made then is the one made at once."""
    rng = np.random.default_rng(1)
    p = VisibilityParams()
    views = RecentViews((0.5,), p, horizon_s=2.0)
    scans = [_scan(rng) for _ in range(10)]
    for k, scan in enumerate(scans):
        views.remember(0.1 * k, np.eye(4), scan)
    assert views.images_made() == 0
    (_, image), = views.views_around(0.9, [-0.5])  # the scan at 0.4 s
    assert views.images_made() == 1
    eager = RangeImage.from_points(scans[4], dataclasses.replace(p, ground_test=False)).widened()
    np.testing.assert_array_equal(image.ranges, eager.ranges)
    assert image.el0 == eager.el0
    assert views.views_around(0.9, [-0.5])[0][1] is image  # made once
    assert len(views.around(0.5, 0.25)) == 4 and views.images_made() == 4  # 0.3, 0.4 (made), 0.6, 0.7 s
    views.forget_unasked(0.65)  # the unasked 0.0, 0.1, 0.2 and 0.5 s scans go; 0.3, 0.4, 0.6 (asked) and 0.7 s on stay
    assert len(views) == 6 and views.images_made() == 4


def test_the_mover_gate_is_open_until_a_first_probe_sees_nothing_and_holds_after_one_that_does():
    gate = MoverGate(probe_s=0.5, threshold=0.005, hold_s=10.0)
    assert gate.open(0.0) and gate.open(0.2) and gate.probe_due(0.0)  # nothing known yet
    gate.observe(0.3, 0.001)  # the first probe: static, and that covers the time before it
    assert not gate.open(0.31) and not gate.open(0.3) and not gate.open(0.0)
    assert not gate.probe_due(0.7) and gate.probe_due(0.8)
    gate.observe(0.8, 0.0049)  # below the threshold: stays closed
    assert not gate.open(0.9)
    gate.observe(1.3, 0.005)  # movers: open for hold_s
    assert gate.open(1.4) and gate.open(11.3) and not gate.open(11.31)
    gate.observe(1.8, 0.0)  # a later quiet probe does not close it early
    assert gate.open(11.0)
    gate.observe(5.0, 0.02)
    assert gate.open(14.9) and not gate.open(15.1)
    assert (gate.probes, gate.positive) == (5, 2)
    # asked of an earlier time t0: open at some time since t0 (hold_s after each positive one)
    assert gate.open(0.0) and gate.open(0.3) and MoverGate(0.5, 0.005, 1.0).open(100.0)  # no probe yet: open
    assert gate.open(14.9) and not gate.open(15.1)
    quiet = MoverGate(probe_s=0.5, threshold=0.005, hold_s=2.0)
    quiet.observe(0.3, 0.0)
    quiet.observe(0.8, 0.01)  # open until 2.8
    assert not quiet.open(3.0) and quiet.open(2.5) and not quiet.open(2.9)


def test_a_lone_positive_probe_holds_the_gate_open_only_lone_hold_s():
    """map.visibility.movers_lone_hold_s: a positive probe after a quiet one (a static world's
    spike, or a mover seen once) holds the gate open lone_hold_s, the time before it included;
    the second positive in a row holds it hold_s, as every positive probe does without it."""
    gate = MoverGate(probe_s=0.5, threshold=0.005, hold_s=10.0, lone_hold_s=2.0)
    gate.observe(0.3, 0.0)
    gate.observe(0.8, 0.007)  # lone: open until 2.8, and for what waited since before it
    assert gate.open(1.0) and gate.open(0.0) and gate.open(2.8) and not gate.open(2.81)
    gate.observe(1.3, 0.0)  # a quiet probe does not close it early
    assert gate.open(2.5) and not gate.open(2.9)
    gate.observe(5.0, 0.02)
    gate.observe(5.5, 0.03)  # two in a row: held open hold_s past the second
    assert gate.open(15.5) and not gate.open(15.51) and gate.open(0.0)
    gate.observe(6.0, 0.0)
    gate.observe(14.0, 0.01)  # a lone positive late in the spell extends it by lone_hold_s only
    assert gate.open(16.0) and not gate.open(16.01)
    assert (gate.probes, gate.positive) == (7, 4)
    plain = MoverGate(probe_s=0.5, threshold=0.005, hold_s=10.0)  # lone_hold_s = hold_s
    plain.observe(0.3, 0.0)
    plain.observe(0.8, 0.007)
    assert plain.open(10.8) and not plain.open(10.81)


def test_delayed_scans_come_due_oldest_first_after_the_delay():
    q = DelayedScans(0.5)
    for k in range(6):
        q.push(0.1 * k, f"scan{k}", np.eye(4))
    assert q.due(0.45) == []
    assert [s for _, s, _ in q.due(0.5)] == ["scan0"]  # exactly the delay counts (0.1 s steps in floats)
    assert [s for _, s, _ in q.due(0.75)] == ["scan1", "scan2"]
    assert len(q) == 3


def test_a_point_where_an_earlier_scan_saw_through_is_moving_and_the_wall_is_not():
    """A wall 20 m ahead and the ground seen by a scan 0.5 s ago; now a car stands 8 m ahead
    (where that scan's rays passed): the car's points are moving, the wall's and a point behind
    the wall are not."""
    p = VisibilityParams()
    wall = _plane(20.0, np.arange(-8.0, 8.0, 0.1), np.arange(-1.8, 3.0, 0.1))
    gx, gy = np.meshgrid(np.arange(2.0, 20.0, 0.1), np.arange(-8.0, 8.0, 0.1))
    ground = np.column_stack([gx.ravel(), gy.ravel(), np.full(gx.size, -1.8)])
    car = _plane(8.0, np.arange(-1.0, 1.0, 0.1), np.arange(-1.2, 0.0, 0.1))
    views = RecentViews((0.5,), p)
    views.remember(0.0, np.eye(4), np.concatenate([wall, ground]))
    now = np.concatenate([wall[::7], car, [[25.0, 0.0, 0.0]]])
    moving = views.moving(now, 0.5)
    n_wall = len(wall[::7])
    assert not moving[:n_wall].any()
    assert moving[n_wall:n_wall + len(car)].all()
    assert not moving[-1]  # behind the wall: that scan could not see there


def _corridor_scan(rng, x_sensor: float, car_x: float | None) -> np.ndarray:
    """A street seen from (x_sensor, 0, 0): two walls, the ground, optionally a car (a box face) at car_x."""
    xs = np.arange(x_sensor - 30.0, x_sensor + 30.0, 0.25)
    walls = [np.column_stack([x, np.full_like(x, y), z]) for y in (-6.0, 6.0)
             for x, z in [np.meshgrid(xs, np.arange(-1.8, 4.0, 0.25))] for x, z in [(x.ravel(), z.ravel())]]
    gx, gy = np.meshgrid(xs, np.arange(-6.0, 6.0, 0.25))
    ground = np.column_stack([gx.ravel(), gy.ravel(), np.full(gx.size, -1.8)])
    posts = []  # pillars along both walls every 4 m (the street's structure along x)
    for x0 in np.arange(-40.0, 80.0, 4.0):
        py, pz = np.meshgrid(np.arange(0.0, 0.8, 0.1), np.arange(-1.8, 4.0, 0.1))
        for y in (-6.0, 6.0):
            posts.append(np.column_stack([np.full(py.size, x0), np.sign(y) * (abs(y) - py.ravel()), pz.ravel()]))
    parts = walls + [ground] + posts
    if car_x is not None:  # its rear face and its left side, 2.5 m right of the sensor's path
        cy, cz = np.meshgrid(np.arange(-3.4, -1.6, 0.1), np.arange(-1.8, -0.2, 0.1))
        rear = np.column_stack([np.full(cy.size, car_x), cy.ravel(), cz.ravel()])
        sx, sz = np.meshgrid(np.arange(car_x, car_x + 4.3, 0.1), np.arange(-1.8, -0.2, 0.1))
        side = np.column_stack([sx.ravel(), np.full(sx.size, -1.6), sz.ravel()])
        parts += [rear, side]
    world = np.concatenate(parts) + rng.normal(0.0, 0.01, (sum(len(q) for q in parts), 3))
    world = world[np.linalg.norm(world - (x_sensor, 0.0, 0.0), axis=1) < 40.0]
    return world - (x_sensor, 0.0, 0.0)  # sensor frame = world frame shifted


def _overtaken(delay: float, odometry_filter: bool):
    """LiDAR-only along a straight street at 1 m/s for 3 s while a car overtakes at 6 m/s from
    the second second on; returns the mapper and the local map's voxel means on the car's path
    and on the static structure."""
    rng = np.random.default_rng(4)
    cfg = load_config(overrides={"backend": {"enabled": False}, "ekf": {"use_imu": False},
                                 "odometry": {"num_threads": 1},
                                 "map": {"visibility": {"odometry_filter": odometry_filter,
                                                        "odometry_map_delay_s": delay}}})
    mapper = LidarMapper(cfg)
    for k in range(30):
        t = 0.1 * k
        mapper.register_frame(_corridor_scan(rng, t, 10.0 + 6.0 * t if k >= 10 else None), t)
    means = np.asarray(mapper._odom.map.voxel_points())[:, :3]
    on_car_path = (means[:, 1] > -3.5) & (means[:, 1] < -1.5) & (means[:, 2] > -1.2) & (means[:, 2] < 0.0) \
        & (means[:, 0] > 8.0)
    static = (np.abs(np.abs(means[:, 1]) - 6.0) < 0.6) | (means[:, 2] < -1.5)
    return mapper, int(on_car_path.sum()), int(static.sum())


def test_the_delayed_local_map_keeps_most_of_a_passing_car_out():
    """With ``odometry_map_delay_s`` the scans after each scan (and those before) show where the
    overtaking car was: most of its trail stays out of the odometry's local map (measured: 40
    voxels without the filter, 31 with the scans before only, 11 with those after too; what is
    left is its side seen at grazing incidence, which the range image's erosion hides); the
    walls and the ground all go in and the poses stay right."""
    plain, car_plain, static_plain = _overtaken(0.0, False)
    filtered, car_filtered, static_filtered = _overtaken(0.5, True)
    assert car_plain >= 30, car_plain
    assert car_filtered <= 0.4 * car_plain, (car_filtered, car_plain)
    # LiDAR-only: the registration's filter waits for an IMU prediction; the delayed insertion works
    assert filtered.stats.moving_points_unmapped > 0 and filtered.stats.moving_points_dropped == 0
    assert plain.stats.moving_points_unmapped == 0
    # the local map lags the last 0.5 s (5 scans); the static structure is all there
    assert static_filtered >= 0.95 * static_plain, (static_filtered, static_plain)
    for mapper in (plain, filtered):
        trans, _ = se3.pose_error(se3.make_T(t=(2.9, 0.0, 0.0)), mapper._poses[-1])
        assert trans < 0.05, trans


@pytest.mark.parametrize("rate_hz, min_scans, applies", [(10.0, 2, True), (2.0, 2, False), (2.0, 1, True)])
def test_the_delayed_local_map_applies_only_when_enough_scans_come_within_the_delay(rate_hz, min_scans, applies):
    """map.visibility.odometry_map_delay_min_scans: settled on the sixth scan from the scan
    period; a 2 Hz sensor's scans then go into the local map at once, the ones still waiting first."""
    rng = np.random.default_rng(5)
    cfg = load_config(overrides={"backend": {"enabled": False}, "ekf": {"use_imu": False},
                                 "odometry": {"num_threads": 1},
                                 "map": {"visibility": {"odometry_map_delay_min_scans": min_scans}}})
    mapper = LidarMapper(cfg)
    for k in range(9):
        mapper.register_frame(_corridor_scan(rng, 0.3 * k, None), k / rate_hz)
        if k < 5:
            assert mapper._delay_on is None  # not settled yet: the delay applies
    assert mapper._delay_on is applies
    assert (len(mapper._delayed) > 0) is applies  # held back, or every scan in
