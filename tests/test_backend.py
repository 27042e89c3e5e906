"""The loop-closing back end (work in progress, off by default): loops it accepts are true ones."""

from __future__ import annotations

import numpy as np
import pytest

from app.config import load_config
from app.datasets.registry import open_dataset
from app.evaluation import evaluate
from app.pipeline import run_lidar
from app.simulator import simulate
from registration import se3


@pytest.fixture(scope="module")
def full_tour(tmp_path_factory):
    out = tmp_path_factory.mktemp("tour") / "sim50"
    simulate(load_config().simulator, out, progress=False)  # the whole closed tour, ~550 scans
    return out


def test_accepted_loops_agree_with_ground_truth(full_tour):
    cfg = load_config(None, {"backend": {"enabled": True}})
    result = run_lidar(open_dataset(full_tour, cfg.dataset), cfg, progress=False)
    backend = result.backend
    assert backend.stats.loops_accepted >= 1  # the tour ends where it began
    gt = result.gt.poses
    for (i, j), T_i_j in zip(backend.stats.accepted_pairs, backend.stats.accepted_T):
        T_true = se3.relative(gt[backend.keyframes[i].frame_index], gt[backend.keyframes[j].frame_index])
        trans, rot = se3.pose_error(T_true, T_i_j)
        assert trans < 0.5 and rot < 2.0, (i, j, trans, rot)  # no false loop
    assert backend.stats.loops_rejected >= 1  # the repetitive street grid offers wrong candidates
    # the optimised trajectory stays as good as the front end's (loops here only remove centimetres)
    ate_odom = evaluate(result.gt, result.odometry).ate.rmse
    ate_loop = evaluate(result.gt, result.trajectory).ate.rmse
    assert ate_loop < 1.5 * ate_odom + 0.01


def test_reanchoring_without_loops_reproduces_odometry():
    from mapping.backend import LoopClosingBackend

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
    from mapping.backend import LoopClosingBackend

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
