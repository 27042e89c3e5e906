"""The loop-closing back end (on by default): loops it accepts are true ones, wrong ones are rejected,
loops correct drift, and the map knows when it is stale."""

from __future__ import annotations

from dataclasses import replace
from types import SimpleNamespace

import numpy as np
import pytest

from flockmap.config import load_config
from flockmap.datasets.registry import open_dataset
from flockmap.evaluation.metrics import evaluate
from flockmap.pipeline import run_dataset
from flockmap.simulator import simulate
from flockmap.geometry import se3


@pytest.fixture(scope="module")
def full_tour(tmp_path_factory):
    out = tmp_path_factory.mktemp("tour") / "sim50"
    simulate(load_config().simulator, out, progress=False)  # the whole closed tour, ~550 scans
    return out


def test_accepted_loops_agree_with_ground_truth(full_tour):
    cfg = load_config(None, {"backend": {"enabled": True}})
    result = run_dataset(open_dataset(full_tour, cfg.dataset), cfg, progress=False)
    backend = result.backend
    assert backend.stats.loops_accepted >= 1  # the tour ends where it began
    gt = result.gt.poses
    for (i, j), T_i_j in zip(backend.stats.accepted_pairs, backend.stats.accepted_T):
        T_true = se3.relative(gt[backend.keyframes[i].frame_index], gt[backend.keyframes[j].frame_index])
        trans, rot = se3.pose_error(T_true, T_i_j)
        # measured: 2 loops, 7.5 and 9.4 mm, 0.12 and 0.03 deg
        assert trans < 0.03 and rot < 0.5, (i, j, trans, rot)
    assert backend.stats.loops_rejected >= 1  # the repetitive street grid offers wrong candidates
    from flockmap.evaluation.loops import chi2_gate, loop_audit

    audit = loop_audit(result, cfg.map.voxel_size)  # what report.json says: the same judgement
    assert audit["false"] == 0 and len(audit["pairs"]) == backend.stats.loops_accepted
    assert audit["bound"]["map_voxel_m"] == 0.2 and audit["bound"]["chi2_gate"] == pytest.approx(22.458, abs=1e-3)
    # each loop moves its keyframe's points by centimetres, and its edge's information was honest
    assert all(p["displacement_m"] < 0.05 and p["chi2"] < 0.25 * chi2_gate() and not p["false"]
               for p in audit["pairs"]), audit["pairs"]
    # the same loops, each moved 0.3 m sideways (within the old fixed 0.5 m bound): all false now
    moved = [T @ se3.make_T(t=[0.0, 0.3, 0.0]) for T in backend.stats.accepted_T]
    wrong = SimpleNamespace(backend=SimpleNamespace(keyframes=backend.keyframes, stats=replace(backend.stats, accepted_T=moved)),
                            gt=result.gt, stats=result.stats)
    bad = loop_audit(wrong, cfg.map.voxel_size)
    assert bad["false"] == len(moved) and all(p["displacement_m"] > 0.25 for p in bad["pairs"]), bad["pairs"]
    # loop closure does not degrade the trajectory (measured: ATE 3.03 mm before, 2.97 mm after; an
    # earlier odometry drifted more, 17.0 mm to 13.0 mm): the odometry drifts by millimetres here;
    # test_a_loop_corrects_injected_drift checks the correction of a real drift
    ate_odom = evaluate(result.gt, result.odometry).ate.rmse
    ate_loop = evaluate(result.gt, result.trajectory).ate.rmse
    assert ate_loop <= ate_odom and ate_loop < 0.005, (ate_odom, ate_loop)


def test_loop_audit_flags_a_loop_that_misplaces_the_map():
    """Keyframes at known poses seeing points 10 m away; one loop 5 mm / 0.05 deg off (invisible in a
    2 cm map), one 1 cm / 0.5 deg off (moves those points about 9 cm): only the second is false.
    Both claim 1 mm / 0.01 deg, so the chi2 calls both overconfident: a diagnostic, not the rule."""
    from flockmap.evaluation.loops import chi2_gate, loop_audit
    from flockmap.io.trajectory import Trajectory
    from flockmap.mapping.backend import BackendParams
    from flockmap.mapping.keyframe_graph import KeyframeGraph

    rng = np.random.default_rng(7)
    gt = np.array([se3.from_yaw(0.3 * k, [2.0 * np.cos(0.3 * k), 2.0 * np.sin(0.3 * k), 0.0]) for k in range(22)])
    graph = KeyframeGraph(BackendParams())
    ring = np.c_[10.0 * np.cos(np.linspace(0, 2 * np.pi, 200)), 10.0 * np.sin(np.linspace(0, 2 * np.pi, 200)),
                 rng.uniform(-1, 1, 200)].astype(np.float32)
    for k, T in enumerate(gt):
        graph._add_keyframe_node(k, T, ring)
    info = np.diag([np.radians(0.01) ** -2] * 3 + [0.001**-2] * 3)
    right = se3.relative(gt[0], gt[20]) @ se3.from_rotvec_translation(np.radians([0.0, 0.0, 0.05]), [0.005, 0.0, 0.0])
    wrong = se3.relative(gt[1], gt[21]) @ se3.from_rotvec_translation(np.radians([0.0, 0.0, 0.5]), [0.01, 0.0, 0.0])
    graph.add_loop(0, 20, right, info)
    graph.add_loop(1, 21, wrong, info)
    result = SimpleNamespace(backend=graph, gt=Trajectory(gt), stats=SimpleNamespace(map_rebuilds=0))
    audit = loop_audit(result, map_voxel_m=0.02)
    assert audit["false"] == 1 and [p["false"] for p in audit["pairs"]] == [False, True]
    ok, bad = audit["pairs"]
    assert ok["displacement_m"] < 0.02 < 0.08 < bad["displacement_m"] < 0.1, (ok, bad)  # 10 m x 0.5 deg = 8.7 cm
    assert min(ok["chi2"], bad["chi2"]) > chi2_gate()  # both overconfident, only one false
    assert loop_audit(SimpleNamespace(backend=graph, gt=None, stats=result.stats), 0.02)["false"] is None  # no truth


def test_reanchoring_without_loops_reproduces_odometry():
    from flockmap.mapping.backend import LoopClosingBackend

    rng = np.random.default_rng(0)
    backend = LoopClosingBackend()
    poses = [se3.from_yaw(0.05 * k, [0.5 * k, 0.0, 0.0]) for k in range(30)]
    for k, T in enumerate(poses):
        if backend.is_keyframe(T):
            backend.add_keyframe(k, T, rng.uniform(-20, 20, (3000, 3)))
    backend.finish()
    np.testing.assert_allclose(backend.reanchor(np.array(poses)), np.array(poses), atol=1e-6)


def test_a_loop_corrects_injected_drift(full_tour):
    """Odometry with a growing yaw error (3 degrees over the tour): the closing loop removes most of it."""
    from flockmap.mapping.backend import LoopClosingBackend

    cfg = load_config()
    dataset = open_dataset(full_tour, cfg.dataset)
    backend = LoopClosingBackend()
    odom, truth = [], []
    for k, frame in enumerate(dataset):
        T_gt = frame.T_world_sensor_gt
        T_odom = se3.from_yaw(1e-4 * k) @ T_gt  # drift: a world-frame yaw growing with time
        odom.append(T_odom)
        truth.append(T_gt)
        if backend.is_keyframe(T_odom):
            backend.add_keyframe(k, T_odom, frame.points)
    backend.finish()
    assert backend.stats.loops_accepted >= 1
    opt = backend.reanchor(np.array(odom))
    end_true = se3.relative(truth[0], truth[-1])
    err_odom = se3.pose_error(end_true, se3.relative(odom[0], odom[-1]))[0]
    err_opt = se3.pose_error(end_true, se3.relative(opt[0], opt[-1]))[0]
    assert err_odom > 1.0 and err_opt < err_odom / 5, (err_odom, err_opt)


@pytest.mark.parametrize("wrong_frame", [250, 330, 420])
def test_a_wrong_loop_candidate_is_rejected(full_tour, wrong_frame):
    """Odometry claims the robot is back at keyframe 2, but the scan is from another street:
    the proximity candidate is verified and rejected, and the graph keeps no loop edge."""
    from flockmap.mapping.backend import LoopClosingBackend

    cfg = load_config()
    frames = {f.index: f for f in open_dataset(full_tour, cfg.dataset) if f.index < 130 or f.index == wrong_frame}
    backend = LoopClosingBackend()
    kf_frames = [k for k in range(0, 130, 5)][:24]
    for k in kf_frames:
        backend.add_keyframe(k, frames[k].T_world_sensor_gt, frames[k].points)
    lie = frames[kf_frames[2]].T_world_sensor_gt
    wrong = frames[wrong_frame]
    assert np.linalg.norm(wrong.T_world_sensor_gt[:3, 3] - lie[:3, 3]) > 10.0  # really elsewhere
    accepted = backend.add_keyframe(wrong_frame, lie, wrong.points)
    assert backend.stats.candidates >= 1
    assert not accepted and backend.stats.loops_accepted == 0 and backend.stats.loops_rejected >= 1


def test_keyframes_follow_overlap_as_well_as_distance():
    from flockmap.mapping.keyframes import KeyframeSelector

    rng = np.random.default_rng(3)
    scan_a = rng.uniform(-5, 5, (20000, 3))  # every 1 m voxel of a 10 m cube occupied
    scan_b = rng.uniform(30, 40, (20000, 3))  # a different place in the same sensor pose
    sel = KeyframeSelector(distance_m=2.0, angle_deg=15.0, min_overlap=0.5)
    assert sel.is_keyframe(np.eye(4), scan_a)
    assert not sel.is_keyframe(se3.from_yaw(0.0, [0.5, 0, 0]), scan_a)  # near, same view
    assert sel.last_overlap > 0.8
    assert sel.is_keyframe(se3.from_yaw(0.0, [0.5, 0, 0]), scan_b)  # near, but nothing in common
    assert sel.last_overlap < 0.5
    assert sel.is_keyframe(se3.from_yaw(0.0, [3.0, 0, 0]), scan_b)  # and distance still counts


def test_the_map_is_stale_once_a_loop_moves_keyframes_more_than_the_threshold():
    from flockmap.mapping.backend import BackendParams
    from flockmap.mapping.keyframe_graph import KeyframeGraph

    graph = KeyframeGraph(BackendParams(map_rebuild_distance=0.2, loop_kernel=None))
    # a square of 40 keyframes whose odometry runs 1 m long on the way back: the loop pulls it in
    for k in range(40):
        side, t = divmod(k, 10)
        xy = [(t, 0), (10, t), (10 - t * 1.1, 10), (-1, 10 - t)][side]
        graph._add_keyframe_node(k, se3.from_yaw(0.0, [xy[0], xy[1], 0.0]), np.zeros((0, 3), np.float32))
    assert graph.map_staleness_m == 0.0 and not graph.map_needs_rebuild
    graph.finish()  # the odometry chain alone: the optimisation leaves it where it was
    assert graph.map_is_current
    graph.add_loop(0, 39, se3.from_yaw(0.0, [0.0, 1.0, 0.0]), np.eye(6) * 1e4)
    assert graph.map_staleness_m > 0.2 and graph.map_needs_rebuild and not graph.map_is_current
    graph.mark_map_rebuilt()
    assert graph.map_staleness_m == 0.0 and not graph.map_needs_rebuild and graph.map_is_current


def test_loop_refinement_keeps_the_start_that_fits_best():
    """``refine`` runs the fine ICP from each start and keeps the best check: along a street of
    posts every 2 m, a start one post off (where a coarse pass can settle) stays one post off,
    while the start at the estimate finds the true pose; given both, the estimate's wins."""
    from flockmap.mapping.backend import refine
    from flockmap.registration.registrars import RegistrationParams

    rng = np.random.default_rng(11)
    posts = np.concatenate([np.column_stack([np.full(40, x), np.full(40, y), np.linspace(0.0, 3.0, 40)])
                            + rng.normal(0.0, 0.01, (40, 3))
                            for x in np.arange(0.0, 40.0, 2.0) for y in (-5.0, 5.0)])
    gx, gy = np.meshgrid(np.arange(-2.0, 42.0, 0.25), np.arange(-6.0, 6.0, 0.25))
    ground = np.column_stack([gx.ravel(), gy.ravel(), rng.normal(0.0, 0.01, gx.size)])
    target = np.concatenate([posts, ground])
    T_true = se3.make_T(se3.so3_exp(np.array([0.0, 0.0, np.radians(1.0)])), np.array([0.4, 0.1, 0.0]))
    near = np.linalg.norm(target[:, :2] - (10.0, 0.0), axis=1) < 12.0  # what the keyframe saw
    source = se3.transform_points(se3.inv(T_true), target[near]) + rng.normal(0.0, 0.01, (int(near.sum()), 3))
    fine = RegistrationParams(icp_voxel=1.0 / 400, icp_max_correspondence=1.5, icp_iterations=50)
    one_post_off = T_true @ se3.make_T(t=(2.0, 0.0, 0.0))
    estimate = T_true @ se3.make_T(t=(0.05, -0.03, 0.0))
    off, _ = refine(source, target, [one_post_off], fine, 0.3)
    assert se3.pose_error(T_true, off.T_target_source)[0] > 1.5  # stuck one post off
    best, check = refine(source, target, [one_post_off, estimate], fine, 0.3)
    trans, rot = se3.pose_error(T_true, best.T_target_source)
    assert trans < 0.02 and rot < 0.1, (trans, rot)
    assert check.fitness > 0.9


def test_keyset_counts_shared_distinct_keys_as_numpy_does():
    from flockmap.registration.int_hash import KeySet

    rng = np.random.default_rng(12)
    last = rng.integers(0, 5000, 3000)
    s = KeySet(np.unique(last))
    for keys in (rng.integers(0, 8000, 4000), np.repeat(rng.integers(0, 10, 5), 7), np.zeros(0, dtype=np.int64),
                 np.array([2**62, 3, 2**62])):
        distinct = np.unique(keys)
        assert s.shared(keys) == (len(distinct), int(np.isin(distinct, last).sum()))
    assert KeySet(np.zeros(0, dtype=np.int64)).shared(np.arange(4)) == (4, 0)
    with pytest.raises(ValueError, match="non-negative"):
        KeySet(np.array([-1]))


def test_keyset_grows_by_insertion_and_answers_membership_as_numpy_does():
    """Keys added batch by batch (repeats, keys already held, the table doubling past half full)
    give the membership and the size of the union that numpy's set operations give."""
    from flockmap.registration.int_hash import KeySet

    rng = np.random.default_rng(13)
    s, held = KeySet(), np.zeros(0, dtype=np.int64)
    for n in (0, 1, 3, 50, 1000, 20000, 7):
        batch = np.concatenate([rng.integers(0, 2**40, n), held[: n // 2], rng.integers(0, 4, 3)])
        s.add(batch)
        held = np.union1d(held, batch)
        probe = np.concatenate([rng.integers(0, 2**40, 500), held[::7]])
        np.testing.assert_array_equal(s.contains(probe), np.isin(probe, held))
        assert len(s) == len(held)
    assert not KeySet().contains(np.arange(3)).any()
    with pytest.raises(ValueError, match="non-negative"):
        s.add(np.array([5, -2]))
