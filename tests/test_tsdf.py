"""The dense RGB-D map (mapping/tsdf.py) and mesh snapshots (app/render.py render_mesh).

A synthetic room (z up) with two boxes is raycast at known camera poses into depth (z along the
optical axis, not the ray length) and colour; the fused mesh is compared with the true one.

Run the real-data measurement (ICL-NUIM living room 1, every 5th frame) with
``.venv/bin/python tests/test_tsdf.py --demo-icl OUT``; the suite only runs a light version.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest

from flockmap.export.render import camera_up_vector, render_mesh
from flockmap.mapping.tsdf import TsdfError, TsdfMap, TsdfParams
from flockmap.geometry import se3
from flockmap.geometry.camera import CameraIntrinsics

INTR = CameraIntrinsics(320, 240, 260.0, 260.0, 159.5, 119.5)
#: The accuracy test's map: 1 cm voxels (blocks reserved up front: growing the hash map costs a rehash).
PARAMS_FINE = TsdfParams(voxel_length=0.01, sdf_trunc=0.04, depth_max=4.0, keyframe_codec="raw", initial_blocks=16384)
#: Everything else runs on 2 cm voxels, four times fewer triangles, to keep the file fast.
PARAMS = TsdfParams(voxel_length=0.02, sdf_trunc=0.06, depth_max=4.0, keyframe_codec="raw")
# Offsets keep the walls off the voxel grid's planes (a plane through voxel centres is a degenerate
# case for Open3D's point extraction: zero values, no sign change).
ROOM_LO = np.array([-1.8037, -1.4061, 0.0023])
ROOM_SIZE = np.array([3.6, 2.8, 2.4])


# --------------------------------------------------------------------------------------------
# the synthetic scene


def _box(size, centre_xy, yaw_deg, z0, colour) -> o3d.geometry.TriangleMesh:
    m = o3d.geometry.TriangleMesh.create_box(*size)
    m.translate(-np.array([size[0], size[1], 0.0]) / 2)
    m.rotate(se3.from_yaw(np.radians(yaw_deg))[:3, :3], center=np.zeros(3))
    m.translate([centre_xy[0], centre_xy[1], z0])
    m.paint_uniform_color(colour)
    return m


@pytest.fixture(scope="module")
def scene():
    room = o3d.geometry.TriangleMesh.create_box(*ROOM_SIZE)
    room.translate(ROOM_LO)
    room.paint_uniform_color([0.85, 0.8, 0.7])
    parts = [room,
             _box((0.6, 0.5, 0.8), (0.55, 0.35), 20.0, ROOM_LO[2], [0.8, 0.3, 0.2]),
             _box((0.5, 0.9, 0.45), (-0.95, -0.55), -10.0, ROOM_LO[2], [0.2, 0.4, 0.8])]
    rc = o3d.t.geometry.RaycastingScene()
    for p in parts:
        rc.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(p))
    mesh = o3d.geometry.TriangleMesh()
    for p in parts:
        mesh += p
    return {"raycaster": rc, "mesh": mesh, "colours": np.array([np.asarray(p.vertex_colors)[0] for p in parts])}


def look_at(eye, target, roll_deg=0.0) -> np.ndarray:
    """T_world_camera of an OpenCV camera (x right, y down, z forward) at ``eye`` looking at ``target``."""
    f = np.asarray(target, float) - eye
    f /= np.linalg.norm(f)
    r = np.cross(f, [0.0, 0.0, 1.0])
    r /= np.linalg.norm(r)
    d = np.cross(f, r)
    R = np.column_stack([r, d, f]) @ se3.so3_exp(np.array([0.0, 0.0, np.radians(roll_deg)]))
    return se3.make_T(R, eye)


POSES = [
    look_at(np.array([-1.2, -0.9, 1.5]), [0.8, 0.6, 0.5], 5.0),
    look_at(np.array([1.3, -1.0, 1.4]), [-0.6, 0.5, 0.4], -8.0),
    look_at(np.array([1.2, 1.0, 1.6]), [-0.8, -0.7, 0.3], 3.0),
    look_at(np.array([-1.3, 1.0, 1.3]), [0.6, -0.4, 0.6], -4.0),
    look_at(np.array([0.0, -1.1, 1.8]), [0.2, 1.2, 1.0], 0.0),
    look_at(np.array([0.1, 1.1, 1.7]), [-0.3, -1.3, 0.9], 6.0),
    look_at(np.array([-0.2, 0.1, 2.0]), [0.5, 0.3, 0.0], 10.0),
    look_at(np.array([0.9, 0.2, 1.2]), [-1.8, 0.1, 1.4], -2.0),
]


def camera_rays(T_world_camera: np.ndarray):
    """(rays (H*W, 6) float32 with unit directions, z component of each direction in the camera)."""
    v, u = np.mgrid[0:INTR.height, 0:INTR.width]
    d_cam = np.stack([(u - INTR.cx) / INTR.fx, (v - INTR.cy) / INTR.fy, np.ones_like(u, float)], -1).reshape(-1, 3)
    d_cam /= np.linalg.norm(d_cam, axis=1, keepdims=True)
    d_world = d_cam @ T_world_camera[:3, :3].T
    origin = np.broadcast_to(T_world_camera[:3, 3], d_world.shape)
    return np.hstack([origin, d_world]).astype(np.float32), d_cam[:, 2]


def render_rgbd(scene, T_world_camera: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(rgb HxWx3 uint8, depth HxW float32 metres, 0 = no hit) seen from ``T_world_camera``."""
    rays, dz = camera_rays(T_world_camera)
    hit = scene["raycaster"].cast_rays(o3d.core.Tensor(rays))
    t = hit["t_hit"].numpy().astype(np.float64)
    ok = np.isfinite(t)
    depth = np.where(ok, t * dz, 0.0).reshape(INTR.height, INTR.width).astype(np.float32)
    gid = np.where(ok, hit["geometry_ids"].numpy(), 0).astype(int)
    p = rays[:, :3] + np.where(ok, t, 0.0)[:, None] * rays[:, 3:]
    checker = (np.floor(p / 0.3).astype(int).sum(axis=1) % 2).astype(float)  # texture for the colours
    rgb = scene["colours"][gid] * (0.65 + 0.35 * checker)[:, None]
    rgb = np.where(ok[:, None], rgb, 0.0)
    return (rgb * 255).round().astype(np.uint8).reshape(INTR.height, INTR.width, 3), depth


@pytest.fixture(scope="module")
def frames(scene):
    return [render_rgbd(scene, T) for T in POSES]


def fuse(frames, poses, params=PARAMS, ids=True) -> TsdfMap:
    tsdf = TsdfMap(params, INTR)
    for k, ((rgb, depth), T) in enumerate(zip(frames, poses)):
        tsdf.integrate(rgb, depth, T, keyframe_id=k if ids else None)
    return tsdf


@pytest.fixture(scope="module")
def fused(frames):
    return fuse(frames, POSES)


@pytest.fixture(scope="module")
def fused_fine(frames):
    return fuse(frames, POSES, PARAMS_FINE)


# --------------------------------------------------------------------------------------------
# accuracy and coverage


def mesh_accuracy(scene, mesh, rng) -> dict:
    """Distances from the fused mesh's vertices to the true surface, and the share of the true
    surface visible from POSES that lies within 2 cm of the fused mesh."""
    V = np.asarray(mesh.vertices)
    if len(V) == 0:
        return {"mean": np.inf, "p95": np.inf, "coverage": 0.0}
    if len(V) > 100_000:
        V = V[rng.choice(len(V), 100_000, replace=False)]
    d = scene["raycaster"].compute_distance(o3d.core.Tensor(V.astype(np.float32))).numpy()
    samples = sample_surface(scene["mesh"], 20000, rng)
    seen = visible_from(scene, samples, POSES)
    fused_rc = o3d.t.geometry.RaycastingScene()
    fused_rc.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    dist = fused_rc.compute_distance(o3d.core.Tensor(samples[seen].astype(np.float32))).numpy()
    return {"mean": float(d.mean()), "p95": float(np.percentile(d, 95)), "coverage": float((dist < 0.02).mean()),
            "visible_samples": int(seen.sum())}


def sample_surface(mesh, n, rng) -> np.ndarray:
    V, F = np.asarray(mesh.vertices), np.asarray(mesh.triangles)
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    tri = rng.choice(len(F), size=n, p=area / area.sum())
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)
    return (1 - s)[:, None] * a[tri] + (s * (1 - r2))[:, None] * b[tri] + (s * r2)[:, None] * c[tri]


def visible_from(scene, points, poses, depth_max=PARAMS.depth_max) -> np.ndarray:
    seen = np.zeros(len(points), bool)
    for T in poses:
        pc = se3.transform_points(se3.inv(T), points)
        z = pc[:, 2]
        front = (z > 0.05) & (z <= depth_max)
        uv = INTR.project(np.where(front[:, None], pc, 1.0))
        inside = front & np.all((uv >= 0) & (uv <= [INTR.width - 1, INTR.height - 1]), axis=1)
        ray = points - T[:3, 3]
        dist = np.linalg.norm(ray, axis=1)
        rays = np.hstack([np.broadcast_to(T[:3, 3], ray.shape), ray / dist[:, None]]).astype(np.float32)
        t = scene["raycaster"].cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
        seen |= inside & (t >= dist - 0.005)
    return seen


def test_fused_mesh_matches_the_true_surface(scene, fused_fine):
    """1 cm voxels, 320x240 images: measured mean 3.3 mm, p95 6.8 mm, coverage 99.8%. Most of the
    error is Open3D's nearest-pixel projective TSDF on surfaces seen at grazing angles (a pixel
    spans 8 mm at 2 m here), not the depth quantisation (0.5 mm)."""
    mesh = fused_fine.extract_mesh()
    acc = mesh_accuracy(scene, mesh, np.random.default_rng(0))
    assert acc["visible_samples"] > 10000  # the poses see most of the room
    assert acc["mean"] < 0.005 and acc["p95"] < 0.01, acc
    assert acc["coverage"] > 0.97, acc
    assert mesh.has_vertex_colors() and mesh.has_vertex_normals()
    # colours come through: the red box's vertices are red
    V, C = np.asarray(mesh.vertices), np.asarray(mesh.vertex_colors)
    on_red = np.linalg.norm(V[:, :2] - [0.55, 0.35], axis=1) < 0.15
    on_red &= np.abs(V[:, 2] - (ROOM_LO[2] + 0.8)) < 0.01  # its top face
    assert on_red.sum() > 20 and np.all(C[on_red].mean(axis=0) > [0.45, 0.15, 0.1])
    assert C[on_red, 0].mean() > 2 * C[on_red, 2].mean()


def test_wrong_extrinsic_convention_is_caught(scene, frames, fused):
    """Passing T_camera_world where T_world_camera is expected (the inv() mistake) must wreck the
    accuracy measure above, so the test would catch it inside the facade too."""
    right = mesh_accuracy(scene, fused.extract_mesh(), np.random.default_rng(0))
    assert right["mean"] < 0.006 and right["coverage"] > 0.97, right  # 2 cm voxels, right poses
    wrong = fuse(frames, [se3.inv(T) for T in POSES])
    acc = mesh_accuracy(scene, wrong.extract_mesh(), np.random.default_rng(0))
    assert acc["mean"] > 0.05 or acc["coverage"] < 0.5, acc


def test_rendered_depth_is_z_not_ray_length(scene):
    """The helper's depth is z along the optical axis: a camera square to a wall sees it flat."""
    wall_x = ROOM_LO[0] + ROOM_SIZE[0]
    T = look_at(np.array([wall_x - 1.5, 0.2, 1.6]), [wall_x, 0.2, 1.6])
    _, depth = render_rgbd(scene, T)
    assert np.all(depth > 0) and np.ptp(depth) < 1e-4 and abs(float(depth.mean()) - 1.5) < 1e-4


def test_single_frame_lands_where_the_camera_saw_it(frames):
    """One frame: fused points mapped back with inv(T_world_camera) reproject onto their own depth."""
    rgb, depth = frames[1]
    tsdf = TsdfMap(PARAMS, INTR)
    tsdf.integrate(rgb, depth, POSES[1])
    pts = np.asarray(tsdf.extract_point_cloud().points)
    assert len(pts) > 2000
    pc = se3.transform_points(se3.inv(POSES[1]), pts)
    uv = np.rint(INTR.project(pc)).astype(int)
    ok = (uv[:, 0] >= 0) & (uv[:, 0] < INTR.width) & (uv[:, 1] >= 0) & (uv[:, 1] < INTR.height)
    assert ok.mean() > 0.99
    z_img = depth[uv[ok, 1], uv[ok, 0]]
    valid = z_img > 0
    assert np.median(np.abs(pc[ok, 2][valid] - z_img[valid])) < 0.01


# --------------------------------------------------------------------------------------------
# keyframes and reintegration


def _sorted_mesh(mesh) -> tuple[np.ndarray, np.ndarray]:
    V, C = np.asarray(mesh.vertices), np.asarray(mesh.vertex_colors)
    order = np.lexsort(V.T[::-1])
    return V[order], C[order]


def perturbed_poses(rng) -> list[np.ndarray]:
    return [T @ se3.from_rotvec_translation(rng.normal(0, np.radians(2.0), 3), rng.normal(0, 0.03, 3)) for T in POSES]


def test_reintegrate_at_corrected_poses_equals_direct_integration(frames, fused):
    drifted = fuse(frames, perturbed_poses(np.random.default_rng(1)))
    V_direct, C_direct = _sorted_mesh(fused.extract_mesh())
    V_drift, _ = _sorted_mesh(drifted.extract_mesh())
    assert V_drift.shape != V_direct.shape or not np.array_equal(V_drift, V_direct)
    assert drifted.reintegrate({k: T for k, T in enumerate(POSES)}) == len(POSES)
    V, C = _sorted_mesh(drifted.extract_mesh())
    np.testing.assert_array_equal(V, V_direct)
    np.testing.assert_array_equal(C, C_direct)
    np.testing.assert_array_equal(drifted.keyframe_pose(3), POSES[3])


def test_compressed_keyframes_reintegrate_the_same_geometry(frames, fused):
    params = TsdfParams(voxel_length=PARAMS.voxel_length, sdf_trunc=PARAMS.sdf_trunc, depth_max=4.0,
                        keyframe_codec="compressed")
    drifted = fuse(frames, perturbed_poses(np.random.default_rng(2)), params)
    raw_bytes = INTR.width * INTR.height * 5
    assert fused.keyframe_bytes == raw_bytes * len(POSES)  # uint16 depth + uint8 RGB
    assert drifted.keyframe_bytes < fused.keyframe_bytes / 3
    drifted.reintegrate(dict(enumerate(POSES)))
    V, C = _sorted_mesh(drifted.extract_mesh())
    V_direct, C_direct = _sorted_mesh(fused.extract_mesh())
    np.testing.assert_array_equal(V, V_direct)  # depth is stored losslessly
    assert np.abs(C - C_direct).mean() < 0.02  # colour within the JPEG error


def test_reintegrate_checks_everything_before_resetting(frames):
    tsdf = fuse(frames[:3], POSES[:3])
    before = len(tsdf.extract_mesh().triangles)
    with pytest.raises(TsdfError, match="unknown keyframe"):
        tsdf.reintegrate({0: POSES[0], 7: POSES[1]})
    bad = POSES[1].copy()
    bad[0, 3] = np.nan
    with pytest.raises(TsdfError, match="keyframe 1.*non-finite"):
        tsdf.reintegrate({0: POSES[0], 1: bad})
    assert len(tsdf.extract_mesh().triangles) == before
    # poses it does not name stay where they were
    assert tsdf.reintegrate({2: POSES[2]}) == 3
    assert len(tsdf.extract_mesh().triangles) == before
    np.testing.assert_array_equal(tsdf.keyframe_pose(0), POSES[0])


def test_frames_without_an_id_are_not_kept(frames):
    tsdf = fuse(frames[:2], POSES[:2], ids=False)
    assert tsdf.keyframe_ids == [] and tsdf.keyframe_bytes == 0
    assert len(tsdf.extract_mesh().triangles) > 0
    assert tsdf.reintegrate({}) == 0
    assert len(tsdf.extract_mesh().triangles) == 0


# --------------------------------------------------------------------------------------------
# export and errors


def test_export_writes_three_files_that_reload(frames, tmp_path):
    out = tmp_path / "tsdf"
    exp = fuse(frames[:2], POSES[:2]).export(out)
    assert sorted(p.name for p in out.iterdir()) == ["map.ply", "mesh.obj", "mesh.ply"]  # no temp files left
    assert set(exp.paths) == {"mesh.ply", "mesh.obj", "map.ply"} and exp.triangles > 30_000
    ply = o3d.io.read_triangle_mesh(str(exp.paths["mesh.ply"]))
    assert len(ply.triangles) == exp.triangles and len(ply.vertices) == exp.vertices and ply.has_vertex_colors()
    obj = o3d.io.read_triangle_mesh(str(exp.paths["mesh.obj"]))
    assert len(obj.triangles) == exp.triangles and obj.has_vertex_colors()
    cloud = o3d.io.read_point_cloud(str(exp.paths["map.ply"]))
    assert len(cloud.points) == exp.points > 15_000 and cloud.has_colors()


def test_empty_volume_is_a_clear_error_on_export(tmp_path):
    tsdf = TsdfMap(PARAMS, INTR)
    assert len(tsdf.extract_mesh().triangles) == 0 and len(tsdf.extract_point_cloud().points) == 0
    with pytest.raises(TsdfError, match="nothing to export"):
        tsdf.export(tmp_path / "empty")
    tsdf.integrate(None, np.zeros((INTR.height, INTR.width), np.float32), np.eye(4), keyframe_id="blank")
    tsdf.integrate(None, np.full((INTR.height, INTR.width), 9.0, np.float32), np.eye(4))  # beyond depth_max
    assert tsdf.stats.frames_without_depth == 2
    with pytest.raises(TsdfError, match="2 without valid depth"):
        tsdf.export(tmp_path / "empty")
    assert not (tmp_path / "empty").exists() or not any((tmp_path / "empty").iterdir())


def _pose_with(fn):
    T = POSES[0].copy()
    fn(T)
    return T


@pytest.mark.parametrize("pose, message", [
    (_pose_with(lambda T: T.__setitem__((1, 3), np.inf)), "non-finite"),
    (_pose_with(lambda T: T.__setitem__((slice(0, 3), slice(0, 3)), 1.1 * T[:3, :3])), "not a rigid"),
    (_pose_with(lambda T: T.__setitem__((0, 1), T[0, 1] + 0.01)), "not a rigid"),
    (_pose_with(lambda T: T.__setitem__((3, 0), 0.5)), "not a rigid"),
    (_pose_with(lambda T: T.__setitem__((slice(0, 3), 0), -T[:3, 0])), "not a rigid"),  # a reflection
    (POSES[0][:3], "must be 4x4"),
])
def test_bad_poses_are_rejected(frames, pose, message):
    rgb, depth = frames[0]
    tsdf = TsdfMap(PARAMS, INTR)
    with pytest.raises(TsdfError, match=message):
        tsdf.integrate(rgb, depth, pose, keyframe_id=0)
    assert tsdf.keyframe_ids == [] and tsdf.stats.frames_integrated == 0


def test_bad_images_are_rejected(frames):
    rgb, depth = frames[0]
    tsdf = TsdfMap(PARAMS, INTR)
    with pytest.raises(TsdfError, match="depth image is 160x120 but the intrinsics are 320x240"):
        tsdf.integrate(rgb, depth[::2, ::2], POSES[0])
    with pytest.raises(TsdfError, match="float metres"):
        tsdf.integrate(rgb, (depth * 1000).astype(np.uint16), POSES[0])
    with pytest.raises(TsdfError, match="colour image has shape"):
        tsdf.integrate(rgb[:, :-1], depth, POSES[0])
    with pytest.raises(TsdfError, match="uint8"):
        tsdf.integrate(rgb.astype(np.float32) / 255, depth, POSES[0])
    tsdf.integrate(rgb, depth, POSES[0], keyframe_id="a")
    with pytest.raises(TsdfError, match="already stored"):
        tsdf.integrate(rgb, depth, POSES[1], keyframe_id="a")
    noisy = depth.copy()
    noisy[:10] = np.nan
    noisy[10:20] = -1.0
    tsdf.integrate(rgb, noisy, POSES[0])  # NaN and negative depth are "no measurement"
    with pytest.raises(TsdfError, match="sdf_trunc"):
        TsdfParams(voxel_length=0.05, sdf_trunc=0.02)
    with pytest.raises(TsdfError, match="keyframe_codec"):
        TsdfParams(keyframe_codec="zip")


# --------------------------------------------------------------------------------------------
# rendering


def test_render_mesh_draws_the_room(fused, scene, tmp_path):
    import matplotlib.image as mpimg

    mesh = fused.extract_mesh()
    traj = np.array([T[:3, 3] for T in POSES])
    for view in ("oblique", "top"):
        png = render_mesh(mesh, tmp_path / f"{view}.png", trajectory_xyz=traj, view=view, size=(400, 300))
        img = mpimg.imread(png)[..., :3]
        assert img.shape == (300, 400, 3)
        assert img.std() > 0.05 and (np.abs(img - 1.0).sum(axis=-1) > 0.3).mean() > 0.2, view
    # bare arrays, no colours (coloured by height)
    V, F = np.asarray(scene["mesh"].vertices), np.asarray(scene["mesh"].triangles)
    img = mpimg.imread(render_mesh((V, F), tmp_path / "arrays.png", view="oblique", size=(320, 240),
                                   cull_backfaces=False))[..., :3]
    assert img.shape == (240, 320, 3) and img.std() > 0.05


def test_up_vector_from_cameras_is_levelled_by_the_mesh(fused):
    rough = camera_up_vector(np.array(POSES))
    levelled = camera_up_vector(np.array(POSES), fused.extract_mesh())
    angle = lambda u: np.degrees(np.arccos(np.clip(u @ [0, 0, 1], -1, 1)))  # noqa: E731
    assert 3.0 < angle(rough) < 40.0  # the cameras look down, so their mean "up" leans
    assert angle(levelled) < 0.5


# --------------------------------------------------------------------------------------------
# real data: ICL-NUIM living room 1 at the Open3D reconstruction system's poses


def icl_demo(data_dir: Path, out_dir: Path | None = None, step: int = 5, params: TsdfParams | None = None,
             views: tuple[str, ...] = ("oblique", "top"), reintegrate: bool = True, export: bool = True) -> dict:
    """Integrate every ``step``-th frame at the estimated poses; return timings and counts.

    With ``out_dir``, writes ``mesh.ply``, ``mesh.obj``, ``map.ply``, ``snapshot_oblique.png``,
    ``snapshot_top.png`` and ``icl_tsdf.json`` there.
    """
    import cv2

    from flockmap.io.trajectory import read_log

    traj = read_log(data_dir / "estimated_open3d" / "test_scene" / "trajectory.log")
    intr = CameraIntrinsics.from_json(data_dir / "camera_primesense.json")
    tsdf = TsdfMap(params or TsdfParams(), intr)
    ids = list(range(0, len(traj), step))
    for i in ids:
        bgr = cv2.imread(str(data_dir / "image" / f"{i:05d}.jpg"), cv2.IMREAD_COLOR)
        depth_mm = cv2.imread(str(data_dir / "depth" / f"{i:05d}.png"), cv2.IMREAD_UNCHANGED)
        tsdf.integrate(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), depth_mm.astype(np.float32) / 1000.0,
                       traj.poses[i], keyframe_id=i)
    stats = tsdf.stats
    t0 = time.perf_counter()
    mesh = tsdf.extract_mesh()
    extract_s = time.perf_counter() - t0
    V = np.asarray(mesh.vertices)
    result = {
        "frames": len(ids), "step": step, "params": dict(tsdf.params.__dict__),
        "integrate_ms_median": 1000 * float(np.median(stats.integrate_s)),
        "integrate_ms_p90": 1000 * float(np.percentile(stats.integrate_s, 90)),
        "encode_ms_median": 1000 * float(np.median(stats.encode_s)) if stats.encode_s else 0.0,
        "extract_mesh_s": extract_s, "triangles": len(mesh.triangles), "vertices": len(V),
        "extent_m": (V.max(axis=0) - V.min(axis=0)).round(3).tolist(),
        "keyframe_bytes_mean": tsdf.keyframe_bytes / len(ids),
        "active_blocks": tsdf.active_blocks, "volume_bytes": tsdf.volume_bytes,
    }
    if reintegrate:
        t0 = time.perf_counter()
        tsdf.reintegrate({i: traj.poses[i] for i in ids})
        result["reintegrate_s"] = time.perf_counter() - t0
    up = camera_up_vector(traj.poses, mesh)
    result["up"] = up.round(4).tolist()
    if out_dir is not None:
        out_dir = Path(out_dir)
        if export:
            t0 = time.perf_counter()
            exp = tsdf.export(out_dir)
            result["export_s"] = time.perf_counter() - t0
            result["files"] = {k: str(v) for k, v in exp.paths.items()}
        for view in views:
            t0 = time.perf_counter()
            render_mesh(mesh, out_dir / f"snapshot_{view}.png", traj.positions, view=view, up=up)
            result[f"render_{view}_s"] = time.perf_counter() - t0
        from flockmap.io.atomic import atomic_write_json

        atomic_write_json(out_dir / "icl_tsdf.json", result)
    return result


def test_icl_livingroom_light(shared_data, tmp_path):
    """Every 30th frame (8 frames): a living room a few metres across, rendered non-blank."""
    import matplotlib.image as mpimg

    res = icl_demo(_icl_dir(shared_data), tmp_path, step=30, views=("oblique",), reintegrate=False,
                   export=False)
    assert res["frames"] == 8 and res["triangles"] > 100_000
    assert all(1.0 < e < 8.0 for e in res["extent_m"]), res["extent_m"]
    assert abs(res["up"][1]) > 0.99  # the world is camera 0's frame: y down, so up is about -y
    img = mpimg.imread(tmp_path / "snapshot_oblique.png")[..., :3]
    assert img.std() > 0.05 and (np.abs(img - 1.0).sum(axis=-1) > 0.3).mean() > 0.1


def _icl_dir(shared_data: Path) -> Path:
    d = shared_data / "icl_nuim_livingroom1_clean_micro"
    if not (d / "estimated_open3d" / "test_scene" / "trajectory.log").exists():
        pytest.skip(f"ICL-NUIM micro data missing: {d}")
    return d


if __name__ == "__main__":
    from flockmap.datasets.paths import shared_data_root

    ap = argparse.ArgumentParser(description="TSDF measurement on ICL-NUIM living room 1 (clean, micro)")
    ap.add_argument("--demo-icl", type=Path, required=True, metavar="OUT", help="output folder")
    ap.add_argument("--step", type=int, default=5)
    ap.add_argument("--codec", choices=("compressed", "raw"), default="compressed")
    ap.add_argument("--block-resolution", type=int, default=TsdfParams().block_resolution)
    args = ap.parse_args()
    root = shared_data_root()
    if root is None or not (root / "icl_nuim_livingroom1_clean_micro").is_dir():
        sys.exit("ICL-NUIM data not found: set FLOCKMAP_DATA or place it at ../shared/data")
    out = icl_demo(root / "icl_nuim_livingroom1_clean_micro", args.demo_icl, step=args.step,
                   params=TsdfParams(keyframe_codec=args.codec, block_resolution=args.block_resolution))
    print(json.dumps(out, indent=2))
