"""Pose graph: loop closure against drift, robust kernels, ISAM2 = LM, the [rot, trans] right-
perturbation information convention, Open3D's information converted to it, bad inputs."""

from __future__ import annotations

import gtsam
import numpy as np
import open3d as o3d
import pytest

from flockmap.bench.pose_graph import ate_m, bench_pose_graph, information, noisy
from flockmap.mapping.errors import PoseGraphError
from flockmap.mapping.pose_graph import PoseGraph, PoseGraphParams, open3d_information_to_gtsam
from flockmap.geometry import se3
from flockmap.errors import FlockmapError

SIDE_M, STEP_M = 10.0, 1.0
ODOM_SIGMA_ROT, ODOM_SIGMA_TRANS, YAW_BIAS = 0.002, 0.02, 0.01  # rad, m, rad per step
LOOP_INFO = information(np.radians(0.1), 0.01)


def square_truth() -> list[np.ndarray]:
    """41 poses around a 10 m square at 1 m steps; the last one is back on the first."""
    n = int(4 * SIDE_M / STEP_M)
    poses = []
    for k in range(n + 1):
        side, u = divmod((k * STEP_M) % (4 * SIDE_M), SIDE_M)
        side = int(side)
        start = np.array([(0, 0), (SIDE_M, 0), (SIDE_M, SIDE_M), (0, SIDE_M)][side], dtype=float)
        yaw = side * np.pi / 2
        poses.append(se3.from_yaw(yaw, np.r_[start + u * np.array([np.cos(yaw), np.sin(yaw)]), 0.0]))
    return poses


def square_graph(seed: int = 0, params: PoseGraphParams | None = None, until: int | None = None,
                 graph: PoseGraph | None = None, start: int = 1):
    """Dead-reckoned square: nodes ``start..until`` with drifted odometry (seeded, yaw-biased)."""
    truth = square_truth()
    rng = np.random.default_rng(seed)
    odometry = [noisy(se3.relative(truth[k - 1], truth[k]), rng, ODOM_SIGMA_ROT, ODOM_SIGMA_TRANS, YAW_BIAS)
                for k in range(1, len(truth))]
    if graph is None:
        graph = PoseGraph(params)
        graph.add_node(0, truth[0])
    until = len(truth) - 1 if until is None else until
    for k in range(start, until + 1):
        graph.add_node(k, graph.pose(k - 1) @ odometry[k - 1])
        graph.add_odometry(k - 1, k, odometry[k - 1], information(ODOM_SIGMA_ROT, ODOM_SIGMA_TRANS))
    return graph, truth


def max_position_change(a: dict[int, np.ndarray], b: dict[int, np.ndarray]) -> float:
    return max(float(np.linalg.norm(a[k][:3, 3] - b[k][:3, 3])) for k in a)


# -- (1) loop closure against drift -------------------------------------------------------------

@pytest.mark.parametrize("seed", [0, 1, 2])
def test_square_loop_removes_drift(seed):
    graph, truth = square_graph(seed)
    last = len(truth) - 1
    odometry_only = graph.poses()
    ate_odom = ate_m(odometry_only, truth)
    assert ate_odom > 1.0  # the yaw bias bends the square by ~23 deg
    graph.add_loop(0, last, np.eye(4), LOOP_INFO, kernel=None)  # back at the start: exact
    solution = graph.solve("lm")
    assert solution.converged and solution.error_after < solution.error_before
    ate_loop = ate_m(solution.poses, truth)
    assert ate_loop < ate_odom / 5, (ate_odom, ate_loop)
    # End point: within 3 sigma (root of the trace of its translational marginal covariance).
    cov = graph.marginal_covariance(last)
    bound = 3.0 * np.sqrt(np.trace(cov[3:, 3:]))
    end_err, _ = se3.pose_error(truth[last], solution.poses[last])
    assert end_err < bound, (end_err, bound)
    assert bound < 0.1  # the loop's 1 cm makes it tight (odometry alone: metres)
    assert se3.pose_error(truth[last], odometry_only[last])[0] > 20 * bound
    (i, j, t_err, r_err), = graph.loop_errors()
    assert (i, j) == (0, last) and t_err < 0.05 and r_err < 1.0


# -- (2) a wrong loop, with and without a robust kernel -----------------------------------------

def test_wrong_loop_cauchy_barely_perturbs_plain_gaussian_damages():
    truth = square_truth()
    last = len(truth) - 1
    T_5_25 = se3.relative(truth[5], truth[25])
    T_wrong = T_5_25 @ se3.make_T(t=[10.0, 0.0, 0.0])  # 10 m off
    results = {}
    for case in ("reference", "cauchy", "gaussian"):
        graph, _ = square_graph(0)
        graph.add_loop(0, last, np.eye(4), LOOP_INFO, kernel=None)
        if case != "reference":
            graph.add_loop(5, 25, T_wrong, LOOP_INFO, kernel=None if case == "gaussian" else "cauchy")
        results[case] = (graph.optimize("lm"), graph)
    ref = results["reference"][0]
    change_cauchy = max_position_change(results["cauchy"][0], ref)
    change_gauss = max_position_change(results["gaussian"][0], ref)
    assert change_cauchy < 0.01, change_cauchy
    assert change_gauss > 1.0, change_gauss
    assert ate_m(results["cauchy"][0], truth) < 1.05 * ate_m(ref, truth)
    assert ate_m(results["gaussian"][0], truth) > 3.0 * ate_m(ref, truth)
    # The optimised graph exposes the outlier: the good loop is met, the wrong one is ~10 m off.
    good, wrong = results["cauchy"][1].loop_errors()
    assert good[2] < 0.05 and 9.0 < wrong[2] < 11.0
    chi2_good, chi2_wrong = (c for _, _, c in results["cauchy"][1].loop_chi2())
    assert chi2_wrong > 1e4 * chi2_good


# -- (3) ISAM2 (incremental) == LM (batch) ------------------------------------------------------

def test_isam2_incremental_agrees_with_lm():
    # Both solvers run to full precision: LM past gtsam's default 1e-5 relative decrease, ISAM2
    # relinearising every delta above 1e-5 (the 1e-3 default agrees to ~5e-5 m here).
    tight = PoseGraphParams(lm_relative_tol=1e-12, lm_absolute_tol=1e-12, isam2_relinearize_threshold=1e-5)
    last = len(square_truth()) - 1
    # ISAM2 side by side, optimising after each side, the loop last (only new factors fed).
    inc, truth = square_graph(0, tight, until=10)
    inc.optimize("isam2")
    for until in (20, 30, last):
        square_graph(0, graph=inc, start=inc.keys[-1] + 1, until=until)
        inc.optimize("isam2")
    inc.add_loop(0, last, np.eye(4), LOOP_INFO, kernel=None)
    inc.add_loop(10, 30, se3.relative(truth[10], truth[30]), LOOP_INFO, kernel="huber", kernel_scale=3.0)
    sol_isam = inc.solve("isam2")
    assert sol_isam.converged
    batch, _ = square_graph(0, tight)
    batch.add_loop(0, last, np.eye(4), LOOP_INFO, kernel=None)
    batch.add_loop(10, 30, se3.relative(truth[10], truth[30]), LOOP_INFO, kernel="huber", kernel_scale=3.0)
    sol_lm = batch.solve("lm")
    assert sol_lm.converged
    for k in sol_lm.poses:
        t_err, r_err_deg = se3.pose_error(sol_lm.poses[k], sol_isam.poses[k])
        assert t_err < 1e-6 and np.radians(r_err_deg) < 1e-6, (k, t_err, r_err_deg)
    assert ate_m(sol_isam.poses, truth) < ate_m(batch.poses(), truth) + 1e-6


# -- (4) the information convention: [rotation, translation], right perturbation --------------

ANISO = np.diag([1e4, 1e4, 1e4, 1e6, 1e2, 1e4])  # strong along x, weak along y (translation)


@pytest.mark.parametrize("yaw", [0.0, np.pi / 2])
def test_information_is_rotation_then_translation_in_the_body_frame(yaw):
    graph = PoseGraph()
    T_w1 = se3.from_yaw(yaw, [3.0, -2.0, 1.0])
    T_12 = se3.make_T(t=[1.0, 0.0, 0.0])
    graph.add_node(1, T_w1)
    graph.add_node(2, T_w1 @ T_12)
    graph.add_odometry(1, 2, T_12, ANISO)
    graph.optimize()
    cov = graph.marginal_covariance(2)
    # Node 2's covariance is the odometry's (the prior pins node 1), in node 2's own axes: the
    # same for a yawed world. Wrong order ([trans, rot]) would make the translation isotropic.
    assert cov[4, 4] > 100 * cov[3, 3]
    np.testing.assert_allclose(np.diag(cov), 1.0 / np.diag(ANISO), rtol=1e-3)
    # Factor level: perturbing node 2 on the right by Exp(xi) costs 0.5 xi^T L xi.
    base = gtsam.Pose3(T_w1 @ T_12)
    values = gtsam.Values()
    values.insert(1, gtsam.Pose3(T_w1))
    rng = np.random.default_rng(3)
    for _ in range(5):
        xi = rng.normal(0.0, 1e-3, 6)
        values.insert_or_assign(2, base.retract(xi))
        factor = gtsam.BetweenFactorPose3(1, 2, gtsam.Pose3(T_12), gtsam.noiseModel.Gaussian.Information(ANISO))
        assert factor.error(values) == pytest.approx(0.5 * xi @ ANISO @ xi, rel=1e-4)


# -- Open3D's information -> the gtsam convention ------------------------------------------------

def _jacobian(residual, n: int, eps: float = 1e-6) -> np.ndarray:
    cols = []
    for a in range(6):
        d = np.zeros(6)
        d[a] = eps
        cols.append((residual(d) - residual(-d)) / (2 * eps))
    return np.stack(cols, axis=1)


def test_open3d_information_to_gtsam_matches_right_perturbation_jacobian():
    rng = np.random.default_rng(7)
    T = se3.from_rotvec_translation(np.array([0.3, -0.5, 0.8]), np.array([4.0, -2.5, 1.5]))
    src = rng.uniform(-5.0, 5.0, size=(300, 3))
    tgt = se3.transform_points(T, src)
    cloud = lambda p: o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p))  # noqa: E731
    L_o3d = np.asarray(o3d.pipelines.registration.get_information_matrix_from_point_clouds(
        cloud(src), cloud(tgt), 0.05, T))
    P = gtsam.Pose3(T)

    def right(xi):  # points of the source under T @ Exp(xi), minus their match
        return (se3.transform_points(P.retract(xi).matrix(), src) - tgt).ravel()

    def left(xi):  # ... under Exp(xi) @ T
        return (se3.transform_points(gtsam.Pose3.Expmap(xi).compose(P).matrix(), src) - tgt).ravel()

    J_r, J_l = _jacobian(right, len(src)), _jacobian(left, len(src))
    scale = np.abs(L_o3d).max()
    np.testing.assert_allclose(L_o3d, J_l.T @ J_l, atol=1e-6 * scale)  # Open3D: left, target frame
    L = open3d_information_to_gtsam(L_o3d, T)
    np.testing.assert_allclose(L, J_r.T @ J_r, atol=1e-6 * scale)  # converted: right, body frame
    assert np.abs(L - L_o3d).max() > 0.1 * scale  # the conversion is not a no-op here
    Ad = P.AdjointMap()
    np.testing.assert_allclose(L, Ad.T @ L_o3d @ Ad, atol=1e-9 * scale)
    # Same as Open3D's sum taken with the source points in their own frame (T = identity).
    L_src = np.asarray(o3d.pipelines.registration.get_information_matrix_from_point_clouds(
        cloud(src), cloud(src), 0.05, np.eye(4)))
    np.testing.assert_allclose(L, L_src, atol=1e-9 * scale)
    with pytest.raises(PoseGraphError):
        open3d_information_to_gtsam(np.eye(5), T)


# -- (5) bad inputs ------------------------------------------------------------------------------

def test_bad_inputs_raise_pose_graph_error():
    assert issubclass(PoseGraphError, FlockmapError)
    graph = PoseGraph()
    graph.add_node(0, np.eye(4))
    graph.add_node(1, se3.make_T(t=[1.0, 0, 0]))
    T = se3.make_T(t=[1.0, 0, 0])
    bad_infos = {
        "negative eigenvalue": np.diag([1.0, 1, 1, 1, 1, -1]),
        "singular": np.diag([1.0, 1, 1, 1, 1, 0]),
        "asymmetric": np.eye(6) + np.triu(np.ones((6, 6)), 1),
        "not 6x6": np.eye(3),
        "nan": np.full((6, 6), np.nan),
        "zero": np.zeros((6, 6)),
    }
    for name, info in bad_infos.items():
        with pytest.raises(PoseGraphError):
            graph.add_odometry(0, 1, T, info)
        with pytest.raises(PoseGraphError):
            graph.add_loop(0, 1, T, info)
    with pytest.raises(PoseGraphError, match="already exists"):
        graph.add_node(1, np.eye(4))
    for call in (lambda: graph.add_odometry(0, 7, T, np.eye(6)), lambda: graph.add_loop(9, 1, T, np.eye(6)),
                 lambda: graph.marginal_covariance(7), lambda: graph.pose(7)):
        with pytest.raises(PoseGraphError, match="unknown node"):
            call()
    with pytest.raises(PoseGraphError):
        graph.add_node(-1, np.eye(4))
    with pytest.raises(PoseGraphError):
        graph.add_node(2, np.diag([2.0, 1, 1, 1]))  # not rigid
    with pytest.raises(PoseGraphError):
        graph.add_odometry(0, 1, np.full((4, 4), np.nan), np.eye(6))
    with pytest.raises(PoseGraphError):
        graph.add_odometry(1, 1, T, np.eye(6))
    with pytest.raises(PoseGraphError, match="kernel"):
        graph.add_loop(0, 1, T, np.eye(6), kernel="tukey")
    with pytest.raises(PoseGraphError):
        graph.add_loop(0, 1, T, np.eye(6), kernel_scale=0.0)
    with pytest.raises(PoseGraphError, match="method"):
        graph.optimize("gauss-newton")
    with pytest.raises(PoseGraphError, match="not connected"):  # node 1 has no edge yet
        graph.optimize()
    with pytest.raises(PoseGraphError):
        PoseGraph().optimize()
    # Nothing invalid was added on the way: the graph still solves.
    graph.add_odometry(0, 1, T, np.eye(6))
    assert graph.loops == [] and graph.odometry_edges == [(0, 1)]
    np.testing.assert_allclose(graph.optimize("isam2")[1], T, atol=1e-9)


# -- the benchmark, small -----------------------------------------------------------------------

def test_bench_pose_graph_small():
    out = bench_pose_graph(n_keyframes=450, n_loops=10, seed=1, repeats=1)
    assert out["keyframes"] == 450 and out["loops"] == 10
    assert out["ate_after_m"] < out["ate_before_m"] / 2
    assert out["optimize_s"] > 0
