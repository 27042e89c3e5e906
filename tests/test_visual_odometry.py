"""RGB-D visual odometry: a synthetic textured room with known poses, and ICL-NUIM frames with GT.

The synthetic room is ray cast with Open3D's RaycastingScene (3.2 x 2.4 x 4.5 m, four boxes
that break its symmetry); its texture is a hash of 5 cm cells of the hit point, so colour and
depth are exact and the answer is known to float precision.
"""

from __future__ import annotations

import cv2
import numpy as np
import open3d as o3d
import pytest

from conftest import require
from flockmap.geometry import se3
from flockmap.bench.vo_refinements import REFINEMENTS, refinement
from flockmap.geometry.camera import CameraIntrinsics
from flockmap.registration.depth_maps import depth_points
from flockmap.registration.orb_features import OrbDetector, hamming, match
from flockmap.registration.visual_odometry import RgbdOdometry, VoResult
from flockmap.registration.vo_params import VisualOdometryError, VoParams
from flockmap.registration.vo_refine import plane_residuals, reprojection_residuals

CAM = CameraIntrinsics.primesense()
T_B = se3.from_rotvec_translation(np.radians([1.0, -2.5, 1.5]), [0.05, -0.02, 0.04])  # 6.7 cm, 3.1 deg


def _box(scene, lo, hi) -> None:
    mesh = o3d.geometry.TriangleMesh.create_box(*np.subtract(hi, lo))
    mesh.translate(lo)
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))


@pytest.fixture(scope="module")
def room():
    scene = o3d.t.geometry.RaycastingScene()
    _box(scene, (-1.613, -1.207, -1.011), (1.617, 1.203, 3.519))  # the room, seen from inside
    _box(scene, (0.213, 0.407, 2.209), (0.893, 1.203, 2.811))  # a crate on the floor
    _box(scene, (-1.107, -0.391, 2.707), (-0.493, 0.297, 3.31))  # a floating cube
    _box(scene, (1.203, -1.207, 0.409), (1.617, 1.203, 0.913))  # a pillar on the right wall
    _box(scene, (-1.613, 0.003, -0.607), (-1.201, 1.203, 0.791))  # a cupboard on the left wall
    return scene


def render(scene, T_world_camera: np.ndarray, textured: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """(RGB uint8, depth float32 m) seen from ``T_world_camera`` (OpenCV camera, integer pixel centres)."""
    v, u = np.mgrid[0:CAM.height, 0:CAM.width]
    d_cam = np.stack(((u - CAM.cx) / CAM.fx, (v - CAM.cy) / CAM.fy, np.ones(u.shape)), -1).reshape(-1, 3)
    d_world = d_cam @ T_world_camera[:3, :3].T
    origin = np.broadcast_to(T_world_camera[:3, 3], d_world.shape)
    t_hit = scene.cast_rays(o3d.core.Tensor(np.hstack([origin, d_world]).astype(np.float32)))["t_hit"].numpy()
    hit = np.isfinite(t_hit)
    t_hit = np.where(hit, t_hit, 0.0).astype(np.float64)
    depth = t_hit.reshape(CAM.height, CAM.width).astype(np.float32)  # the ray's z is 1: t is the depth
    if not textured:
        return np.full((CAM.height, CAM.width, 3), 128, np.uint8), depth
    p = origin + d_world * t_hit[:, None]
    cells = np.floor(p / 0.05).astype(np.int64).view(np.uint64)
    with np.errstate(over="ignore"):
        h = (cells[:, 0] * np.uint64(0x9E3779B97F4A7C15)) ^ (cells[:, 1] * np.uint64(0xC2B2AE3D27D4EB4F)) \
            ^ (cells[:, 2] * np.uint64(0x165667B19E3779F9))
        h ^= h >> np.uint64(29)
        h *= np.uint64(0xBF58476D1CE4E5B9)
        h ^= h >> np.uint64(32)
    grey = np.where(hit, (h % np.uint64(256)).astype(np.float32), 0.0).reshape(CAM.height, CAM.width)
    grey = cv2.GaussianBlur(grey.astype(np.float32), (3, 3), 0.7)
    return np.repeat(np.clip(grey, 0, 255).astype(np.uint8)[..., None], 3, axis=2), depth


def _assert_pose(T_true, T_est, trans_m, rot_deg):
    te, re = se3.pose_error(T_true, T_est)
    assert te < trans_m and re < rot_deg, f"pose off by {1000 * te:.2f} mm, {re:.3f} deg"


def _assert_spd(info):
    assert info.shape == (6, 6)
    np.testing.assert_allclose(info, info.T, rtol=0, atol=1e-9 * np.abs(info).max())
    assert np.linalg.eigvalsh(info).min() > 0.0


@pytest.fixture(scope="module")
def frames(room):
    return {"A": render(room, np.eye(4)), "B": render(room, T_B),
            "A_flat": render(room, np.eye(4), textured=False), "B_flat": render(room, T_B, textured=False)}


# --------------------------------------------------------------------------------------------
# synthetic


def test_relative_pose_on_textured_room(frames):
    vo = RgbdOdometry(VoParams(), CAM)
    first = vo.track(*frames["A"], 0.0)
    assert first.method == "init" and first.new_keyframe and first.keyframe_id == 0
    res = vo.track(*frames["B"], 0.1)
    assert isinstance(res, VoResult) and res.method == "orb-pnp", res.reason
    assert res.inliers >= 100 and res.keyframe_id == 0
    _assert_pose(T_B, res.T_world_camera, 5e-4, 0.02)  # measured: 0.02 mm, 0.001 deg
    _assert_pose(T_B, res.T_keyframe_camera, 5e-4, 0.02)
    _assert_spd(res.information)
    np.testing.assert_allclose(res.covariance @ res.information, np.eye(6), atol=1e-6)


@pytest.mark.parametrize("params, refine", [(VoParams(guided_radius_px=20.0), "joint"), (VoParams(grid=(4, 4)), "joint"),
                                            (VoParams(), "pnp-lm"), (VoParams(), "icp")],
                         ids=["guided", "grid", "pnp-lm", "icp"])
def test_variants_and_prior(frames, params, refine):
    """Guided matching (with a prior off by 1 cm / 0.5 deg), bucketing and two of the benchmark's
    other refinements, injected."""
    vo = RgbdOdometry(params, CAM, refinement(refine))
    vo.track(*frames["A"], 0.0)
    prior = T_B @ se3.from_rotvec_translation(np.radians([0.5, 0.0, 0.0]), [0.01, 0.0, 0.0])
    res = vo.track(*frames["B"], 0.1, T_world_camera_prior=prior)
    assert res.method == "orb-pnp", res.reason
    tol = (0.01, 0.3) if refine == "pnp-lm" else (1e-3, 0.05)  # PnP alone is ~mm from features
    _assert_pose(T_B, res.T_world_camera, *tol)
    _assert_spd(res.information)


@pytest.mark.parametrize("name", REFINEMENTS)
def test_benchmark_refinements_run_injected(frames, name):
    """Every refinement ``flockmap bench rgbd --refinements`` offers runs inside the library's
    odometry as an injected strategy, and ``joint`` is what the odometry does by default."""
    vo = RgbdOdometry(VoParams(), CAM, refinement(name))
    vo.track(*frames["A"], 0.0)
    res = vo.track(*frames["B"], 0.1)
    assert res.method == "orb-pnp", res.reason
    # measured: joint and icp 0.02 mm; o3d-icp 0.44 mm, o3d-rgbd 0.56 mm (0.01 deg); none 2.4 mm,
    # pnp-lm 2.6 mm (0.05 deg): the features alone are ~mm
    tol = (5e-3, 0.1) if name in ("none", "pnp-lm") else (1e-3, 0.03)
    _assert_pose(T_B, res.T_world_camera, *tol)
    _assert_spd(res.information)
    if name == "joint":
        default = RgbdOdometry(VoParams(), CAM)
        default.track(*frames["A"], 0.0)
        same = default.track(*frames["B"], 0.1)
        np.testing.assert_array_equal(same.T_world_camera, res.T_world_camera)
        np.testing.assert_array_equal(same.information, res.information)


def test_joint_refinement_fixes_a_single_wall():
    """Depth alone cannot see motion along a wall and PnP alone confuses tilt with shift; the joint
    refinement has both (measured: joint 0.7 mm, point-to-plane alone or PnP alone 7.7 mm)."""
    scene = o3d.t.geometry.RaycastingScene()
    _box(scene, (-3.0, -2.0, 2.507), (3.0, 2.0, 2.9))
    T_wall = se3.from_rotvec_translation(np.radians([0.3, -0.5, 0.2]), [0.04, -0.02, 0.01])
    vo = RgbdOdometry(VoParams(), CAM)
    vo.track(*render(scene, np.eye(4)), 0.0)
    res = vo.track(*render(scene, T_wall), 0.1)
    assert res.method == "orb-pnp", res.reason
    _assert_pose(T_wall, res.T_world_camera, 2e-3, 0.05)
    _assert_spd(res.information)


def test_textureless_frames_use_the_rgbd_fallback(frames):
    vo = RgbdOdometry(VoParams(), CAM)
    vo.track(*frames["A_flat"], 0.0)
    res = vo.track(*frames["B_flat"], 0.1)
    assert res.method == "rgbd-fallback", res.reason
    assert res.matches == 0 and res.inliers == 0 and "feature path" in res.reason
    _assert_pose(T_B, res.T_world_camera, 1e-3, 0.05)  # measured: 0.02 mm, 0.0005 deg
    _assert_spd(res.information)


def test_lost_keeps_the_prior_and_reports_no_information(room, frames):
    rng = np.random.default_rng(0)
    vo = RgbdOdometry(VoParams(restart_after_lost=2), CAM)
    vo.track(*frames["A"], 0.0)
    noise = rng.integers(0, 256, size=(CAM.height, CAM.width, 3), dtype=np.uint8)
    no_depth = np.zeros((CAM.height, CAM.width), np.float32)
    prior = se3.from_rotvec_translation(np.radians([0.0, 3.0, 0.0]), [0.02, 0.0, 0.0])
    res = vo.track(noise, no_depth, 0.1, T_world_camera_prior=prior)
    assert res.method == "lost" and not res.ok
    np.testing.assert_array_equal(res.T_world_camera, prior)
    np.testing.assert_array_equal(res.information, np.zeros((6, 6)))
    assert not res.new_keyframe and res.keyframe_id == 0
    assert "relocalization: no map" in res.reason
    # without a prior: the last tracked pose; the second lost frame in a row restarts there. The
    # camera has turned round (nothing in common with keyframe 0), so that frame is lost too, but
    # it has features and depth to track against
    T_back = se3.from_rotvec_translation(np.radians([0.0, 180.0, 0.0]), [0.0, 0.0, 0.5])
    res = vo.track(*render(room, T_back), 0.2)
    assert res.method == "lost", res.reason
    np.testing.assert_array_equal(res.T_world_camera, np.eye(4))
    assert res.new_keyframe and res.new_keyframe_id == 1 and vo.keyframe_id == 1
    assert "restarted: keyframe 1 at the last pose" in res.reason
    # and tracking goes on against the new keyframe: it sits at the last pose (the identity) while
    # the camera was at T_back, so the pose from there on is the true motion since, T_B
    res = vo.track(*render(room, T_back @ T_B), 0.3)
    assert res.method == "orb-pnp" and res.keyframe_id == 1, res.reason
    _assert_pose(T_B, res.T_keyframe_camera, 1e-3, 0.05)  # measured: 0.24 mm, 0.016 deg
    _assert_pose(T_B, res.T_world_camera, 1e-3, 0.05)
    _assert_spd(res.information)


def test_relocalization_against_a_map(room, frames):
    from flockmap.registration.voxel import downsample

    views = [se3.from_rotvec_translation(np.radians([0.0, yaw, 0.0]), [0.0, 0.0, z])
             for z in (0.0, 2.0) for yaw in range(0, 360, 45)]
    cloud = [se3.transform_points(T, depth_points(render(room, T, textured=False)[1], CAM, 8, 0.1, 4.0))
             for T in views]
    vo = RgbdOdometry(VoParams(), CAM)
    vo.set_relocalization_map(downsample(np.vstack(cloud), 0.03))
    vo.track(*frames["A_flat"], 0.0)
    T_C = se3.from_rotvec_translation(np.radians([5.0, 20.0, 0.0]), [0.2, 0.1, -0.1])  # too far for the fallback
    res = vo.track(*render(room, T_C, textured=False), 0.1)
    assert res.method == "relocalized", res.reason
    assert "rgbd fallback" in res.reason
    _assert_pose(T_C, res.T_world_camera, 0.01, 0.5)
    assert res.new_keyframe and res.new_keyframe_id == res.keyframe_id == 1
    _assert_spd(res.information)


def test_jacobians_are_over_a_right_perturbation():
    """r(T @ exp(xi)) ~= r(T) + J xi for both residuals (and not for exp(xi) @ T), at a pose far from
    the identity so the two conventions differ; the information is J^T W J of these Jacobians."""
    rng = np.random.default_rng(3)
    T = se3.from_rotvec_translation([0.4, -0.9, 0.3], [1.5, -0.7, 2.0])
    p_cam = rng.uniform([-1, -1, 1], [1, 1, 3], size=(50, 3))
    n = rng.normal(size=(50, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    q = se3.transform_points(T, p_cam) + rng.normal(0, 0.01, size=(50, 3))
    X_kf = se3.transform_points(T, p_cam)
    uv = CAM.project(p_cam) + rng.normal(0, 0.5, size=(50, 2))
    xi = np.r_[1e-4 * rng.normal(size=3), 1e-4 * rng.normal(size=3)]
    step = se3.make_T(se3.so3_exp(xi[:3]), xi[3:])
    for residuals in (lambda T_: plane_residuals(T_, p_cam, q, n),
                      lambda T_: reprojection_residuals(T_, X_kf, uv, CAM)):
        r0, J = residuals(T)
        predicted = J @ xi
        right = residuals(T @ step)[0] - r0
        left = residuals(step @ T)[0] - r0
        assert np.linalg.norm(right - predicted) < 1e-3 * np.linalg.norm(predicted)
        assert np.linalg.norm(left - predicted) > 0.1 * np.linalg.norm(predicted)


def test_bad_input_is_a_flockmap_error(frames):
    vo = RgbdOdometry(VoParams(), CAM)
    rgb, depth = frames["A"]
    with pytest.raises(VisualOdometryError, match="uint8"):
        vo.track(rgb.astype(np.float32), depth, 0.0)
    with pytest.raises(VisualOdometryError, match="metres"):
        vo.track(rgb, (depth * 1000).astype(np.uint16), 0.0)
    with pytest.raises(VisualOdometryError, match="intrinsics"):
        vo.track(rgb[:240], depth[:240], 0.0)
    with pytest.raises(VisualOdometryError, match="rigid"):
        vo.track(rgb, depth, 0.0, T_world_camera_prior=np.ones((4, 4)))
    with pytest.raises(VisualOdometryError, match="refinement"):
        refinement("magic")
    with pytest.raises(TypeError, match="refinement"):  # a benchmark choice, not a library setting
        VoParams(refinement="joint")
    with pytest.raises(VisualOdometryError, match="fast_threshold"):
        VoParams(fast_threshold=300)
    with pytest.raises(VisualOdometryError, match="Nx3"):
        vo.set_relocalization_map(np.zeros((5, 2)))
    with pytest.raises(VisualOdometryError, match="no keyframe"):
        vo.set_keyframe_pose(np.eye(4))


def test_orb_matching_helpers(frames):
    gray = cv2.cvtColor(frames["A"][0], cv2.COLOR_RGB2GRAY)
    feats = OrbDetector(500, 20).detect(gray)
    assert 400 <= len(feats) <= 500
    bucketed = OrbDetector(500, 20, grid=(4, 4)).detect(gray)
    assert 400 <= len(bucketed) <= 500
    ref = cv2.BFMatcher(cv2.NORM_HAMMING).match(feats.descriptors[:50], feats.descriptors[50:100])
    d = hamming(feats.descriptors[[m.queryIdx for m in ref]], feats.descriptors[[50 + m.trainIdx for m in ref]])
    np.testing.assert_array_equal(d, [m.distance for m in ref])
    pairs = match(feats.descriptors, feats.descriptors)  # a self-match is exact and unique
    np.testing.assert_array_equal(pairs[:, 0], pairs[:, 1])
    guided = match(feats.descriptors, feats.descriptors, query_uv=feats.uv, train_uv_predicted=feats.uv + 3.0,
                   radius_px=10.0)
    np.testing.assert_array_equal(guided[:, 0], guided[:, 1])


# --------------------------------------------------------------------------------------------
# ICL-NUIM livingroom1 (clean), the first frames, against the ground truth of frames 0-4


def _icl(shared_data):
    root = require(shared_data / "icl_nuim_livingroom1_clean_micro")
    for i in range(21):
        require(root / "image" / f"{i:05d}.jpg")
        require(root / "depth" / f"{i:05d}.png")
    return root


def _load(root, i):
    rgb = cv2.cvtColor(cv2.imread(str(root / "image" / f"{i:05d}.jpg")), cv2.COLOR_BGR2RGB)
    depth = cv2.imread(str(root / "depth" / f"{i:05d}.png"), cv2.IMREAD_UNCHANGED).astype(np.float32) / 1000.0
    return rgb, depth


def test_icl_first_frames_against_ground_truth(shared_data):
    from flockmap.evaluation.metrics import evaluate
    from flockmap.io.trajectory import Trajectory, read_log

    root = _icl(shared_data)
    gt = read_log(require(root / "gt_frames_0-4" / "trajectory.log"))
    est = read_log(require(root / "estimated_open3d" / "test_scene" / "trajectory.log"))
    cam = CameraIntrinsics.from_json(root / "camera_primesense.json")
    vo = RgbdOdometry(VoParams(), cam)
    poses = []
    for i in range(21):
        res = vo.track(*_load(root, i), i / 30.0, T_world_camera_prior=gt.poses[0] if i == 0 else None)
        assert res.method in ("init", "orb-pnp"), res.reason
        if i:
            _assert_spd(res.information)
        poses.append(res.T_world_camera)
    poses = np.array(poses)
    ate_gt = evaluate(gt, Trajectory(poses[:5])).ate.rmse
    assert ate_gt < 1e-3, ate_gt  # measured: 0.09 mm (target 5 mm)
    # started at the GT pose of frame 0, even without alignment
    assert evaluate(gt, Trajectory(poses[:5]), align="none").ate.rmse < 1e-3
    ate_est = evaluate(Trajectory(est.poses[:21]), Trajectory(poses)).ate.rmse
    assert ate_est < 5e-3, ate_est  # measured: 1.7 mm against Open3D's own estimate


def test_icl_bench_smoke(shared_data, tmp_path):
    from flockmap import cli

    root = _icl(shared_data)
    assert cli.main(["bench", "rgbd", "--data", str(root), "--out", str(tmp_path), "--frames", "6", "--no-progress"]) == 0
    import json

    bench = json.loads((tmp_path / "bench_rgbd.json").read_text())
    assert {r["system"] for r in bench["systems"]} == {"flockmap", "open3d", "flockmap-pipeline"}
    assert (tmp_path / "bench_rgbd.md").read_text().startswith("# RGB-D odometry")
