"""The RGB-D pipeline end to end: VO (+IMU) against simulator ground truth, the mesh against the
world mesh, the real ICL-NUIM frames, and the CLI's outputs."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest

from flockmap.cli import main
from flockmap.config import load_config
from flockmap.datasets.registry import open_dataset
from flockmap.evaluation.metrics import evaluate
from flockmap.pipeline import run_dataset
from flockmap.simulator.rgbd import resized_camera, simulate_rgbd
from flockmap.io.trajectory import read_log
from flockmap.geometry import se3

from conftest import require
from test_simulator import mesh_distance, mesh_scene

SIZE = (320, 240)


@pytest.fixture(scope="module")
def sim_rgbd(tmp_path_factory) -> Path:
    base = load_config().simulator.rgbd
    rgbd = {**resized_camera(base, *SIZE), "duration_s": 5.0}
    cfg = load_config(overrides={"simulator": {"seed": 1, "rgbd": rgbd}}).simulator
    out = tmp_path_factory.mktemp("rgbd") / "sim"
    simulate_rgbd(cfg, out, progress=False)
    return out


@pytest.fixture(scope="module")
def runs(sim_rgbd):
    """The same frames with the IMU fused and with visual odometry alone."""
    out = {}
    for use_imu in (True, False):
        cfg = load_config(overrides={"ekf": {"use_imu": use_imu}})
        out[use_imu] = run_dataset(open_dataset(sim_rgbd, cfg.dataset), cfg, progress=False)
    return out


def test_visual_odometry_tracks_the_simulated_camera(runs):
    res = runs[False]
    assert res.stats.methods["orb-pnp"] >= 0.95 * res.frames  # the feature path carries it
    ev = evaluate(res.gt, res.trajectory)
    assert ev.ate.rmse < 0.01 and ev.rpe_trans_rmse < 0.004, (ev.ate.rmse, ev.rpe_trans_rmse)


def test_rgbd_mapper_fed_frame_by_frame(sim_rgbd, runs):
    """``flockmap.RgbdMapper`` from the caller's loop (images and stamps only) is the batch run."""
    import flockmap

    ds = open_dataset(sim_rgbd, load_config().dataset)
    mapper = flockmap.RgbdMapper(load_config(overrides={"ekf": {"use_imu": False}}), intrinsics=ds.info.intrinsics)
    for frame in ds:
        T = mapper.register_frame(frame.rgb, frame.depth, frame.timestamp)
        assert T.shape == (4, 4) and se3.is_rigid(T)
    traj = mapper.finish()
    np.testing.assert_allclose(traj.poses, runs[False].trajectory.poses, atol=1e-9)
    assert evaluate(runs[False].gt, traj).ate.rmse < 0.01
    assert len(mapper.map_points()) > 10_000


def test_imu_fusion_suppresses_jitter(runs):
    """The paper's claim, on the simulator: fused RPE at least 30% below visual odometry alone."""
    fused, vo = (evaluate(runs[k].gt, runs[k].trajectory) for k in (True, False))
    assert fused.rpe_trans_rmse < 0.7 * vo.rpe_trans_rmse, (fused.rpe_trans_rmse, vo.rpe_trans_rmse)
    assert fused.ate.rmse < 0.01
    assert runs[True].gravity_aligned and not runs[False].gravity_aligned
    # gravity-aligned means the estimate's world z is the simulator's (z up): after a yaw-and-shift
    # alignment alone, the poses agree
    res = runs[True]
    R = evaluate(res.gt, res.trajectory).T_ref_est[:3, :3]
    assert abs(R[2, 2]) > np.cos(np.radians(1.0)), R  # the alignment needs no tilt


def test_mesh_lies_on_the_world_mesh(runs, sim_rgbd):
    res = runs[True]
    mesh = res.tsdf.extract_mesh()
    assert len(mesh.triangles) > 10_000
    T_gt_est = evaluate(res.gt, res.trajectory).T_ref_est  # the estimate's world onto the simulator's
    verts = se3.transform_points(T_gt_est, np.asarray(mesh.vertices))
    d = mesh_distance(mesh_scene(sim_rgbd / "world.ply"), verts)
    assert np.mean(d) < 0.01 and np.percentile(d, 95) < 0.03, (np.mean(d), np.percentile(d, 95))


def test_cli_run_writes_mesh_map_trajectories_and_report(sim_rgbd, tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["run", str(sim_rgbd), "--out", str(out), "--no-progress"]) == 0
    report = json.loads((out / "report.json").read_text())
    assert report["fps"] > 0 and report["mesh"]["triangles"] > 10_000
    assert report["ate"]["rmse"] < 0.01
    mesh = o3d.io.read_triangle_mesh(str(out / "mesh.ply"))
    assert len(mesh.triangles) == report["mesh"]["triangles"] and mesh.has_vertex_colors()
    assert len(o3d.io.read_triangle_mesh(str(out / "mesh.obj")).triangles) == report["mesh"]["triangles"]
    assert o3d.io.read_point_cloud(str(out / "map.ply")).has_colors()
    for name in ("trajectory_tum.txt", "trajectory_kitti.txt", "snapshot.png", "config.yaml"):
        assert (out / name).stat().st_size > 0
    assert not (out / "trajectory.log").exists()  # a timed dataset, not frame-indexed
    assert "mesh" in capsys.readouterr().out


def test_icl_frames_against_ground_truth_and_redwood_log(shared_data, tmp_path):
    root = require(shared_data / "icl_nuim_livingroom1_clean_micro")
    cfg = load_config()
    res = run_dataset(open_dataset(root, cfg.dataset), cfg, progress=False, max_frames=30)
    assert res.frame_indexed and not res.gravity_aligned
    gt = read_log(root / "gt_frames_0-4" / "trajectory.log")
    from flockmap.pipeline import write_run
    from flockmap.io.trajectory import Trajectory

    write_run(tmp_path, res, cfg, "icl", snapshot=False)
    log = read_log(tmp_path / "trajectory.log")
    assert len(log) == 30
    np.testing.assert_allclose(log.poses, res.trajectory.poses, atol=1e-9)
    ate = evaluate(gt, Trajectory(log.poses[:5])).ate.rmse
    assert ate < 0.005, ate  # the issue's bound on frames 0-4
    ref = read_log(root / "estimated_open3d" / "test_scene" / "trajectory.log")
    assert evaluate(Trajectory(ref.poses[:30]), log).ate.rmse < 0.01


def _icl_frame(root: Path, i: int):
    import cv2

    rgb = cv2.cvtColor(cv2.imread(str(root / "image" / f"{i:05d}.jpg")), cv2.COLOR_BGR2RGB)
    depth = cv2.imread(str(root / "depth" / f"{i:05d}.png"), cv2.IMREAD_UNCHANGED).astype(np.float32) / 1000.0
    return rgb, depth


def test_rgbd_loops_agree_with_the_reference_and_remove_injected_drift(shared_data):
    """Keyframes every 6th ICL frame at Open3D's poses with a growing yaw error: the ORB loops found
    match the reference's relative poses, and the optimised graph undoes most of the drift."""
    from flockmap.mapping.rgbd_backend import RgbdBackendParams, RgbdLoopBackend
    from flockmap.geometry.camera import CameraIntrinsics

    root = require(shared_data / "icl_nuim_livingroom1_clean_micro")
    ref = read_log(root / "estimated_open3d" / "test_scene" / "trajectory.log").poses
    backend = RgbdLoopBackend(RgbdBackendParams(), CameraIntrinsics.primesense())
    frames = list(range(0, 211, 6))
    drifted = {i: se3.from_yaw(np.radians(0.05) * i) @ ref[i] for i in frames}  # 5 deg by frame 100
    for i in frames:
        backend.add_keyframe(i, drifted[i], *_icl_frame(root, i))
    backend.finish()
    st = backend.stats
    assert st.loops_accepted >= 1
    for (a, b), T in zip(st.accepted_pairs, st.accepted_T):
        fa, fb = backend.keyframes[a].frame_index, backend.keyframes[b].frame_index
        trans, rot = se3.pose_error(se3.relative(ref[fa], ref[fb]), T)
        assert trans < 0.03 and rot < 1.0, (fa, fb, trans, rot)  # no false loop
    opt = backend.keyframe_poses()
    a, b = st.accepted_pairs[0]
    fa, fb = backend.keyframes[a].frame_index, backend.keyframes[b].frame_index
    err_before = se3.pose_error(se3.relative(ref[fa], ref[fb]), se3.relative(drifted[fa], drifted[fb]))[1]
    err_after = se3.pose_error(se3.relative(ref[fa], ref[fb]), se3.relative(opt[a], opt[b]))[1]
    assert err_before > 2.0 and err_after < err_before / 3, (err_before, err_after)


def test_a_keyframe_without_depth_takes_no_part_in_loops(shared_data):
    from flockmap.mapping.rgbd_backend import RgbdBackendParams, RgbdLoopBackend
    from flockmap.geometry.camera import CameraIntrinsics

    root = require(shared_data / "icl_nuim_livingroom1_clean_micro")
    backend = RgbdLoopBackend(RgbdBackendParams(min_separation=1), CameraIntrinsics.primesense())
    rgb, depth = _icl_frame(root, 0)
    backend.add_keyframe(0, np.eye(4), rgb, depth)
    assert not backend.add_keyframe(1, np.eye(4), rgb, np.zeros_like(depth))  # same image, no depth
    assert backend.stats.candidates == 0 and len(backend.keyframes) == 2


def test_tune_refuses_data_with_neither_ground_truth_nor_imu(shared_data, tmp_path, capsys):
    root = require(shared_data / "icl_nuim_livingroom1_clean_micro")
    assert main(["tune", str(root), "--out", str(tmp_path), "--no-progress"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no ground truth and no IMU" in err[0]


def test_an_untimed_reference_is_paired_by_frame_index():
    from types import SimpleNamespace

    from flockmap.experiments.compare import _reference_for
    from flockmap.errors import EvaluationError
    from flockmap.io.trajectory import Trajectory

    ref = Trajectory(np.stack([se3.from_yaw(0.1 * k, [k, k * k / 10, 0.0]) for k in range(10)]))  # pose k = frame k
    ran = SimpleNamespace(frame_indexed=True, frame_indices=np.array([0, 1, 2, 5, 6]),  # frames 3, 4 skipped
                          trajectory=Trajectory(ref.poses[[0, 1, 2, 5, 6]], np.array([0.0, 1, 2, 5, 6]) / 30))
    paired = _reference_for(ref, ran, "ref.log", frames=10)  # a 10-frame dataset
    np.testing.assert_array_equal(paired.poses[:, 0, 3], [0, 1, 2, 5, 6])
    assert evaluate(paired, ran.trajectory).ate.rmse < 1e-9
    with pytest.raises(EvaluationError, match="short.log: has 4 poses for a dataset of 10 frames"):
        _reference_for(Trajectory(ref.poses[:4]), ran, "short.log", frames=10)
    with pytest.raises(EvaluationError, match="long.log: has 10 poses for a dataset of 7 frames"):
        _reference_for(ref, ran, "long.log", frames=7)  # another sequence's reference, longer than this one


def test_kiss_icp_on_depth_clouds_is_scaled_to_the_room():
    """A fair baseline: every length of kiss-icp's 100 m config scaled to the camera's 4 m."""
    from flockmap.baselines.kiss import kiss_config

    default, room = kiss_config(), kiss_config(4.0)
    assert default.data.max_range == 100.0 and default.adaptive_threshold.initial_threshold == 2.0
    assert room.data.max_range == 4.0 and room.mapping.voxel_size == pytest.approx(0.04)
    assert room.adaptive_threshold.initial_threshold == pytest.approx(0.08)
    assert room.adaptive_threshold.min_motion_th == pytest.approx(0.004)
