"""The scan-to-map odometry on small_gicp's incremental voxel map: known transforms, the
information's convention (the same as the point-to-plane form's), degeneracy, large motion."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from flockmap.config import load_config
from flockmap.geometry import se3
from flockmap.mappers.lidar import odometry_params
from flockmap.registration.information import conditioning, point_to_plane_information
from flockmap.registration.odometry import LidarOdometry, OdometryParams
from flockmap.simulator import build_scenario

#: the sensor's pose in the world: turned and lifted, so a world-frame information would show
T_WORLD_SENSOR = se3.from_rotvec_translation([0.05, -0.03, np.radians(35.0)], [12.0, -4.0, 1.5])


def _planes(rng: np.random.Generator, closed: bool, n: int = 6000) -> tuple[np.ndarray, np.ndarray]:
    """Points and normals (sensor frame) of a corridor along x: walls y = -3 and y = 4, floor
    z = -1.5, ceiling z = 2.5; ``closed`` adds end walls at x = -12 and x = 18 and a slanted
    wall, so every motion is constrained."""
    pts, nrm = [], []

    def plane(k, fix_axis, value, normal, lo, hi):
        p = rng.uniform(lo, hi, (k, 3))
        p[:, fix_axis] = value
        pts.append(p)
        nrm.append(np.tile(normal, (k, 1)))

    x_lo, x_hi = (-12.0, 18.0) if closed else (-40.0, 40.0)
    plane(n, 1, -3.0, [0, 1, 0], [x_lo, 0, -1.5], [x_hi, 0, 2.5])
    plane(n, 1, 4.0, [0, -1, 0], [x_lo, 0, -1.5], [x_hi, 0, 2.5])
    plane(n, 2, -1.5, [0, 0, 1], [x_lo, -3, 0], [x_hi, 4, 0])
    plane(n, 2, 2.5, [0, 0, -1], [x_lo, -3, 0], [x_hi, 4, 0])
    if closed:
        plane(n // 2, 0, -12.0, [1, 0, 0], [0, -3, -1.5], [0, 4, 2.5])
        plane(n // 2, 0, 18.0, [-1, 0, 0], [0, -3, -1.5], [0, 4, 2.5])
        s = rng.uniform(0, 1, (n // 2, 2))  # a wall across a corner, at 45 degrees
        slant = np.column_stack([10 + 4 * s[:, 0], 4 - 4 * s[:, 0], -1.5 + 4 * s[:, 1]])
        pts.append(slant)
        nrm.append(np.tile(-np.array([1.0, 1.0, 0.0]) / np.sqrt(2), (len(slant), 1)))
    return np.concatenate(pts), np.concatenate(nrm)


def _mapped(points_sensor: np.ndarray, **params) -> LidarOdometry:
    odom = LidarOdometry(OdometryParams(num_threads=1, **params))
    odom.update_map(odom.prepare(points_sensor), T_WORLD_SENSOR)
    return odom


def test_information_has_the_point_to_plane_convention_and_recovers_the_pose():
    rng = np.random.default_rng(3)
    map_pts, _ = _planes(rng, closed=True)
    scan_pts, scan_nrm = _planes(rng, closed=True)  # another sample of the same surfaces
    odom = _mapped(map_pts)
    guess = T_WORLD_SENSOR @ se3.from_rotvec_translation([0.0, 0.01, -0.03], [0.25, -0.2, 0.1])
    result = odom.register(odom.prepare(scan_pts), guess)
    assert result.converged, result.reason
    trans, rot = se3.pose_error(T_WORLD_SENSOR, result.T_target_source)
    assert trans < 0.02 and rot < 0.2, (trans, rot)
    H = result.information
    assert np.all(np.linalg.eigvalsh(H) > 0)
    # the point-to-plane information of the same scan at the true pose, with the true normals:
    # the convention every consumer (EKF R, pose graph) reads, right perturbation [rot, trans]
    # in the sensor frame
    J_tJ, _ = point_to_plane_information(scan_pts, se3.transform_points(T_WORLD_SENSOR, scan_pts),
                                         scan_nrm @ T_WORLD_SENSOR[:3, :3].T, T_WORLD_SENSOR)

    def distance(a, b):  # of the correlation structures (the two scale differently: GICP whitens)
        da, db = np.sqrt(np.diag(a)), np.sqrt(np.diag(b))
        return np.linalg.norm(a / np.outer(da, da) - b / np.outer(db, db))

    assert distance(H, J_tJ) < 0.5, distance(H, J_tJ)  # measured 0.23
    # a world-frame or [trans, rot] information would be far off (measured 3.0 and 1.5)
    Ad = se3.adjoint(T_WORLD_SENSOR)
    assert distance(Ad.T @ H @ Ad, J_tJ) > 1.0
    P = np.block([[np.zeros((3, 3)), np.eye(3)], [np.eye(3), np.zeros((3, 3))]])
    assert distance(P @ H @ P, J_tJ) > 1.0
    # and the covariance the EKF gets is the least-squares one: rmse^2 inv(H), a few mm here
    sd = np.sqrt(np.diag(result.inlier_rmse**2 * np.linalg.inv(H)))
    assert np.all(sd[3:] < 0.01) and np.all(sd[3:] > 1e-6), sd


def test_a_corridor_is_refused_as_degenerate_along_its_axis():
    rng = np.random.default_rng(4)
    map_pts, _ = _planes(rng, closed=False)
    odom = _mapped(map_pts)
    scan = odom.prepare(_planes(rng, closed=False)[0])
    guess = T_WORLD_SENSOR @ se3.make_T(t=[0.0, 0.2, -0.1])
    result = odom.register(scan, guess)
    assert not result.converged and "degenerate" in result.reason, result.reason
    np.testing.assert_array_equal(result.T_target_source, guess)  # the guess back, never a silent answer
    # the weak direction is the corridor's own axis, sensor-frame x translation
    H = _information_without_refusal(odom, scan, guess)
    w, V = np.linalg.eigh(H)
    assert abs(V[3, 0]) > 0.99, np.round(V[:, 0], 3)
    assert conditioning(H, scan.source_points) < OdometryParams().min_conditioning


def _information_without_refusal(odom: LidarOdometry, scan, guess) -> np.ndarray:
    lenient = LidarOdometry(OdometryParams(num_threads=1, min_conditioning=0.0))
    lenient.map, lenient._coarse = odom.map, odom._coarse
    res = lenient.register(scan, guess)
    assert res.converged
    return res.information


def test_simulated_street_pair_and_large_motion_through_the_coarse_pass():
    cfg = load_config()
    scen = build_scenario(cfg.simulator)
    k0, k1 = 60, 63
    T0, T1 = scen.T_world_lidar(np.array([k0, k1]) / cfg.simulator.rate_hz)
    for offset, coarse in (([0.4, -0.3, 0.05], 1), ([2.5, 1.5, 0.0], 1)):
        odom = LidarOdometry(odometry_params(cfg))
        odom.update_map(odom.prepare(scen.scan(k0).points), T0)
        guess = T1 @ se3.from_rotvec_translation([0.0, 0.0, np.radians(3.0)], offset)
        result = odom.register(odom.prepare(scen.scan(k1).points), guess)
        assert result.converged and result.fitness > 0.7, result.reason
        trans, rot = se3.pose_error(T1, result.T_target_source)
        assert trans < 0.03 and rot < 0.2, (offset, trans, rot)
        assert odom.coarse_passes == coarse  # no motion statistics yet: the initial threshold is wide
        assert conditioning(result.information, odom.prepare(scen.scan(k1).points).source_points) > 0.01


def test_without_the_coarse_pass_a_large_offset_is_lost():
    """What the coarse pass is for: the fine voxels alone cannot pull in 2.5 m."""
    cfg = load_config()
    scen = build_scenario(cfg.simulator)
    T0, T1 = scen.T_world_lidar(np.array([60, 63]) / cfg.simulator.rate_hz)
    odom = LidarOdometry(OdometryParams(num_threads=1, threshold_initial=1.0, threshold_max=1.0))
    odom.update_map(odom.prepare(scen.scan(60).points), T0)
    guess = T1 @ se3.from_rotvec_translation([0.0, 0.0, np.radians(3.0)], [2.5, 1.5, 0.0])
    result = odom.register(odom.prepare(scen.scan(63).points), guess)
    assert odom.coarse_passes == 0
    assert not result.converged or se3.pose_error(T1, result.T_target_source)[0] > 0.5


@pytest.mark.parametrize("n", [0, 5])
def test_too_few_points_are_a_failure_with_a_reason(n):
    odom = _mapped(_planes(np.random.default_rng(5), closed=True)[0])
    scan = odom.prepare(np.random.default_rng(6).uniform(2, 10, (n, 3)))
    result = odom.register(scan, T_WORLD_SENSOR)
    assert not result.converged and result.reason


def test_points_dropped_before_registration_take_no_part_in_the_covariances():
    """map.visibility.odometry_filter drops moving points from a prepared scan: the scan that is
    left computes its covariances from the points it keeps, so a dropped cluster next to a wall
    does not bend the wall's covariances."""
    rng = np.random.default_rng(7)
    wall = np.column_stack([rng.uniform(5, 15, 3000), np.full(3000, 4.0), rng.uniform(-1.5, 2.5, 3000)])
    blob = rng.normal([10.0, 3.6, 0.5], 0.25, (600, 3))  # a "mover" standing against the wall
    odom = LidarOdometry(OdometryParams(num_threads=1, voxel_size=0.2))
    scan = odom.prepare(np.vstack([wall, blob]))
    keep = np.abs(scan.source_points[:, 1] - 4.0) < 1e-6  # the wall's points only
    assert 50 < keep.sum() < len(keep)
    filtered = dataclasses.replace(scan, source_points=scan.source_points[keep])
    covs = np.asarray(filtered.cloud.covs())[:, :3, :3]
    assert covs.shape[0] == keep.sum()
    # every kept point's covariance is a plane across y (small_gicp regularizes a plane to
    # eigenvalues 1e-3, 1, 1: its normal is the smallest one's vector); with the blob's points in
    # the neighbourhoods (the unfiltered scan's covariances) those next to the blob are not
    def normal_is_y(c):
        return np.abs(np.linalg.eigh(c)[1][:, :, 0][:, 1]) > 0.99

    before = np.asarray(scan.cloud.covs())[:, :3, :3][keep]
    assert normal_is_y(covs).all()
    assert (~normal_is_y(before)).sum() >= 10, (~normal_is_y(before)).sum()  # measured 23 of 970


def test_a_coarse_pass_that_settles_off_cannot_pull_a_good_guess_away():
    """The coarse pass competes with the fine pass from the guess: here the coarse map holds the
    first scan 12 degrees and 1.6 m off, so the coarse pass settles off. A fine pass started
    from there ends 1.1 m and 6 degrees off with 27% inliers (measured), the refusal the old
    coarse-then-fine chain gave; the fine pass from the guess wins and is right."""
    cfg = load_config()
    scen = build_scenario(cfg.simulator)
    T0, T1 = scen.T_world_lidar(np.array([60, 63]) / cfg.simulator.rate_hz)
    odom = LidarOdometry(odometry_params(cfg))
    first = odom.prepare(scen.scan(60).points)
    odom.map.insert(first.cloud, T0)
    odom._coarse.insert(first.cloud, T0 @ se3.from_rotvec_translation([0, 0, np.radians(12.0)], [1.5, 0.5, 0]))
    assert odom.threshold.value > odom.params.map_voxel_size  # no motion statistics yet: the coarse pass runs
    result = odom.register(odom.prepare(scen.scan(63).points), T1 @ se3.make_T(t=[0.1, -0.05, 0.0]))
    assert result.converged, result.reason
    trans, rot = se3.pose_error(T1, result.T_target_source)
    assert trans < 0.03 and rot < 0.2, (trans, rot)
    assert (odom.coarse_passes, odom.coarse_chosen) == (1, 0)


@pytest.mark.parametrize(("n", "voxel"), [(1, 0.5), (7, 0.5), (30_000, 0.5), (30_000, 0.05), (100_000, 0.2)])
def test_compiled_voxel_centroids_equal_open3ds_voxel_down_sample(n, voxel):
    """The compiled downsampling gives Open3D's centroids to the bit (a scan, a sparse cloud where
    every point is its own voxel, a single point), in first-come voxel order, or (``downsample``,
    the keyframes') in its hash table's; far-flung points beyond its packed keys go to Open3D itself."""
    import open3d as o3d

    from flockmap.registration.voxel import downsample, voxel_centroids

    rng = np.random.default_rng(n)
    pts = rng.normal(size=(n, 3)) * (20.0, 20.0, 2.0) + (300.0, -40.0, 1.0)
    got = voxel_centroids(pts, voxel)
    ref = np.asarray(o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts)).voxel_down_sample(voxel).points)
    assert got.shape == ref.shape
    np.testing.assert_array_equal(got[np.lexsort(got.T)], ref[np.lexsort(ref.T)])
    # the keyframes' order (downsample): the same centroids in the hash table's order, scattered
    table = downsample(pts, voxel)
    np.testing.assert_array_equal(table[np.lexsort(table.T)], ref[np.lexsort(ref.T)])
    if 100 < len(got) < n // 2:  # dense enough for rows of neighbouring voxels
        # not the scan's order: on points swept row by row, the scan order's consecutive centroids
        # are neighbours, the table's as far apart as random pairs
        swept = pts[np.lexsort((pts[:, 0], np.floor(pts[:, 1] / voxel), np.floor(pts[:, 2] / voxel)))]
        def step(c):
            return np.median(np.linalg.norm(np.diff(c, axis=0), axis=1))
        table, scan = downsample(swept, voxel), voxel_centroids(swept, voxel)
        spread = np.median(np.linalg.norm(table - table[rng.permutation(len(table))], axis=1))
        assert step(scan) < 0.25 * spread and step(table) > 0.5 * spread, (step(scan), step(table), spread)
    far = np.concatenate([pts[:5], [[3e5, 0.0, 0.0]]])  # 3e5 m / 0.05 m is past 2^21 voxels
    np.testing.assert_array_equal(np.sort(voxel_centroids(far, 0.05), axis=0), np.sort(far, axis=0))


def test_range_crop_keeps_the_points_in_the_band_in_order():
    from flockmap.registration.voxel import crop_range

    rng = np.random.default_rng(2)
    pts = rng.normal(size=(5000, 3)) * 40.0
    pts[:3] = [[1.0, 0.0, 0.0], [0.0, 80.0, 0.0], [np.nan, 0.0, 0.0]]  # both bounds kept, nan dropped
    r = np.linalg.norm(pts, axis=1)
    np.testing.assert_array_equal(crop_range(pts, 1.0, 80.0), pts[(r >= 1.0) & (r <= 80.0)])
    assert crop_range(pts.astype(np.float32), 1.0, 80.0).dtype == np.float64
    assert crop_range(np.zeros((0, 3)), 1.0, 80.0).shape == (0, 3)


def test_a_coarse_result_that_agrees_skips_the_second_fine_pass_and_one_that_does_not_runs_it():
    """Once the threshold rests on measured corrections (here one of 0.5 m: 1.5 m, wider than a
    fine voxel), the coarse pass checks the fine pass from the guess: from a guess 10 cm off both
    land together, and no second fine pass runs; from 2.5 m off the fine pass from the guess is
    lost, the coarse result is far from it, and the fine pass through it is taken."""
    cfg = load_config()
    scen = build_scenario(cfg.simulator)
    T0, T1 = scen.T_world_lidar(np.array([60, 63]) / cfg.simulator.rate_hz)
    for offset, agreed, chosen in (([0.1, -0.05, 0.0], 1, 0), ([2.5, 1.5, 0.0], 0, 1)):
        odom = LidarOdometry(odometry_params(cfg))
        odom.update_map(odom.prepare(scen.scan(60).points), T0)
        odom.threshold.update(se3.make_T(t=[0.5, 0.0, 0.0]), motion=1.0)
        assert odom.threshold.measured and odom.threshold.value > odom.params.map_voxel_size
        guess = T1 @ se3.from_rotvec_translation([0.0, 0.0, np.radians(3.0) if chosen else 0.0], offset)
        result = odom.register(odom.prepare(scen.scan(63).points), guess)
        assert result.converged, result.reason
        trans, rot = se3.pose_error(T1, result.T_target_source)
        assert trans < 0.03 and rot < 0.2, (offset, trans, rot)
        assert (odom.coarse_passes, odom.coarse_agreed, odom.coarse_chosen) == (1, agreed, chosen), offset


def test_a_dense_first_scan_settles_a_coarser_voxel_that_keeps_the_point_budget():
    """odometry.max_points: the first scan with more returns than the budget settles the
    downsampling voxel, from voxel_size up to map_voxel_size, that keeps at most that many
    points, and nearly the smallest such (bisection to 2%); later scans keep it."""
    from flockmap.registration.odometry import scan_voxel_size
    from flockmap.registration.voxel import voxel_centroids

    pts, _ = _planes(np.random.default_rng(3), closed=True)
    count = {v: len(voxel_centroids(pts, v)) for v in (0.3, 1.0)}
    budget = (count[0.3] + count[1.0]) // 2
    v = scan_voxel_size(pts, 0.3, 1.0, budget)
    assert 0.3 < v < 1.0
    assert len(voxel_centroids(pts, v)) <= budget < len(voxel_centroids(pts, v / 1.03))
    assert scan_voxel_size(pts, 0.3, 1.0, count[0.3]) == 0.3  # within the budget already
    assert scan_voxel_size(pts, 0.3, 1.0, count[1.0] - 1) == 1.0  # no voxel up to the cap keeps it: the cap

    odom = LidarOdometry(OdometryParams(num_threads=1, voxel_size=0.3, max_points=budget))
    assert len(odom.prepare(pts[:budget]).source_points) == len(voxel_centroids(pts[:budget], 0.3))  # too few returns to settle
    assert odom.voxel_size == 0.3
    scan = odom.prepare(pts)
    assert odom.voxel_size == v and len(scan.source_points) <= budget
    odom.prepare(np.vstack([pts, pts + 0.05]))  # a denser scan later changes nothing
    assert odom.voxel_size == v
    fixed = LidarOdometry(OdometryParams(num_threads=1, voxel_size=0.3, max_points=0))
    assert len(fixed.prepare(pts).source_points) == count[0.3] and fixed.voxel_size == 0.3
