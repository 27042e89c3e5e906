"""Headless snapshots of maps with pyvista off-screen (EGL/OSMesa; never a display)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from flockmap.errors import RenderError
from flockmap.io.atomic import atomic_path


def render_map(points: np.ndarray, out_png: str | Path, trajectory_xyz: np.ndarray | None = None,
               view: str = "top", size: tuple[int, int] = (1280, 960), point_size: float = 2.0) -> Path:
    """Render ``points`` (Nx3, world) coloured by height, with an optional trajectory polyline."""
    if len(points) == 0:
        raise RenderError(f"{out_png}: nothing to render, the map is empty")
    if view not in ("top", "oblique"):
        raise RenderError(f"unknown view {view!r}: choose top or oblique")
    pv, plotter = offscreen_plotter(size)
    plotter.set_background("white")
    cloud = pv.PolyData(np.ascontiguousarray(points, dtype=np.float32))
    z = points[:, 2]
    lo, hi = np.percentile(z, [2, 98])
    cloud["height [m]"] = z
    plotter.add_mesh(cloud, scalars="height [m]", cmap="viridis", clim=(lo, max(hi, lo + 1e-3)),
                     point_size=point_size, render_points_as_spheres=False,
                     scalar_bar_args={"title": "height [m]", "color": "black", "vertical": True,
                                      "position_x": 0.88, "position_y": 0.1, "height": 0.8})
    if trajectory_xyz is not None and len(trajectory_xyz) >= 2:
        lift = np.array([0.0, 0.0, 0.5])
        line = pv.lines_from_points(np.ascontiguousarray(trajectory_xyz + lift, dtype=np.float32))
        plotter.add_mesh(line, color="red", line_width=4)
    center = points.mean(axis=0)
    extent = float(np.max(np.ptp(points[:, :2], axis=0)))
    if view == "top":
        plotter.camera_position = [(center[0], center[1], center[2] + 2.0 * extent), tuple(center), (0, 1, 0)]
        plotter.enable_parallel_projection()
        plotter.camera.parallel_scale = 0.55 * extent
    else:
        eye = center + np.array([-0.75, -1.0, 0.95]) * 1.15 * extent
        plotter.camera_position = [tuple(eye), tuple(center), (0, 0, 1)]
    return save_screenshot(plotter, out_png)


def camera_up_vector(T_world_camera: np.ndarray, mesh=None, seed: int = 0) -> np.ndarray:
    """The world's "up" for data whose world frame is a camera's (ICL-NUIM, TUM without IMU).

    First guess: the mean of the cameras' up directions, ``-R_world_camera[:, 1]`` (OpenCV, y
    down). Cameras are held roughly upright but pitch down on average (11 degrees on ICL-NUIM
    living room 1), so with ``mesh`` the guess is levelled on the scene: the normal of the
    largest plane (Open3D's RANSAC ``segment_plane``, 1 cm, on area-weighted samples of the
    triangles within 30 degrees of level), which is the floor in a room scan, refined by a
    least-squares fit to its points. Without such a plane (under 5% of the mesh's area) the camera
    guess stands.
    """
    T = np.asarray(T_world_camera, dtype=np.float64).reshape(-1, 4, 4)
    up = -T[:, :3, 1].sum(axis=0)
    norm = float(np.linalg.norm(up))
    if not np.isfinite(norm) or norm < 1e-6 * len(T):
        raise RenderError("cannot estimate an up vector from these camera poses")
    up = up / norm
    if mesh is None:
        return up
    vertices, faces, _ = _mesh_arrays(mesh)
    if len(faces) == 0:
        return up
    a, b, c = vertices[faces[:, 0]], vertices[faces[:, 1]], vertices[faces[:, 2]]
    cross = np.cross(b - a, c - a)
    area = np.linalg.norm(cross, axis=1)
    level = np.abs(cross @ up) > np.cos(np.radians(30.0)) * area
    if area[level].sum() < 0.05 * max(area.sum(), 1e-12):
        return up
    import open3d as o3d

    # Open3D's RANSAC plane on the level triangles' centroids, drawn in proportion to their area,
    # so the plane that wins is the one with the most surface (the floor), not the most triangles.
    rng = np.random.default_rng(seed)
    level_centroids, level_area = ((a + b + c) / 3.0)[level], area[level]
    draw = rng.choice(len(level_centroids), min(20000, 4 * len(level_centroids)), p=level_area / level_area.sum())
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(level_centroids[draw]))
    o3d.utility.random.seed(seed)
    plane, inliers = cloud.segment_plane(distance_threshold=0.01, ransac_n=3, num_iterations=200)
    n = np.asarray(plane[:3]) / np.linalg.norm(plane[:3])
    # The plane's share of the whole mesh's area, and it must be level.
    if len(inliers) / len(draw) * level_area.sum() < 0.05 * area.sum() or abs(n @ up) < np.cos(np.radians(30.0)):
        return up
    up = n if n @ up > 0 else -n
    centroids = level_centroids
    best = np.abs((centroids - np.asarray(cloud.points)[inliers].mean(axis=0)) @ up) < 0.01
    for _ in range(2):  # least-squares plane through the inliers, then re-select them
        pts = centroids[best]
        if len(pts) < 3:
            break
        _, _, vt = np.linalg.svd(pts - pts.mean(axis=0), full_matrices=False)
        up = vt[2] if vt[2] @ up > 0 else -vt[2]
        best = np.abs((centroids - pts.mean(axis=0)) @ up) < 0.01
    return up


def render_mesh(mesh, out_png: str | Path, trajectory_xyz: np.ndarray | None = None, view: str = "oblique",
                size: tuple[int, int] = (1280, 960), up=(0.0, 0.0, 1.0), cull_backfaces: bool = True) -> Path:
    """Render a triangle mesh off-screen with its vertex colours, and an optional trajectory line.

    ``mesh`` is an ``open3d.geometry.TriangleMesh`` (legacy or tensor) or a tuple ``(vertices Nx3,
    triangles Mx3[, colors Nx3])`` with colours in [0, 1] or uint8; without colours the mesh is
    coloured by height along ``up``.

    ``up`` is the world's vertical: ``(0, 0, 1)`` for flockmap's gravity-aligned worlds; for a
    world that is the first camera's frame (OpenCV, y down) use :func:`camera_up_vector` of the
    camera poses, or ``(0, -1, 0)``. ``view="top"`` looks down ``-up`` (orthographic, the longer
    horizontal extent across the image); ``"oblique"`` looks down at 45 degrees across the
    diagonal, from the side where the trajectory is (the cameras' side of the scene). Both frame
    the box of the vertices' 0.5-99.5 percentiles and the trajectory, so stray fragments do not
    shrink the scene.

    ``cull_backfaces`` hides triangles seen from behind. A TSDF mesh's triangles face the cameras
    that observed them, so from outside a room its near walls and ceiling vanish and the inside
    shows, as in a doll's house.
    """
    if view not in ("top", "oblique"):
        raise RenderError(f"unknown view {view!r}: choose top or oblique")
    vertices, faces, colors = _mesh_arrays(mesh)
    if len(vertices) == 0 or len(faces) == 0:
        raise RenderError(f"{out_png}: nothing to render, the mesh is empty")
    up = np.asarray(up, dtype=np.float64).ravel()
    if up.shape != (3,) or not np.all(np.isfinite(up)) or np.linalg.norm(up) < 1e-9:
        raise RenderError(f"up must be a finite non-zero 3-vector, got {up}")
    up = up / np.linalg.norm(up)
    if len(size) != 2 or min(size) < 16:
        raise RenderError(f"size must be (width, height) in pixels, at least 16 each, got {size}")
    if trajectory_xyz is not None:
        trajectory_xyz = np.asarray(trajectory_xyz, dtype=np.float64).reshape(-1, 3)

    pv, plotter = offscreen_plotter(size)
    plotter.set_background("white")
    surf = pv.PolyData.from_regular_faces(np.ascontiguousarray(vertices, dtype=np.float32),
                                          np.ascontiguousarray(faces, dtype=np.int64))
    culling = "back" if cull_backfaces else None
    if colors is not None:
        surf["rgb"] = colors
        plotter.add_mesh(surf, scalars="rgb", rgb=True, culling=culling, show_scalar_bar=False)
    else:
        h = vertices @ up
        lo, hi = np.percentile(h, [2, 98])
        surf["height [m]"] = h
        plotter.add_mesh(surf, scalars="height [m]", cmap="viridis", clim=(lo, max(hi, lo + 1e-3)),
                         culling=culling, show_scalar_bar=False)
    if trajectory_xyz is not None and len(trajectory_xyz) >= 2:
        traj = np.ascontiguousarray(trajectory_xyz, dtype=np.float32)
        plotter.add_mesh(pv.lines_from_points(traj), color="red", line_width=3)
        plotter.add_mesh(pv.PolyData(traj[:1]), color="green", point_size=12, render_points_as_spheres=True)

    # A frame with ``up`` vertical and the horizontal axes along the scene's principal directions.
    lo_q, hi_q = np.percentile(vertices, [0.5, 99.5], axis=0)
    inner = vertices[np.all((vertices >= lo_q) & (vertices <= hi_q), axis=1)]
    inner = inner if len(inner) >= 3 else vertices
    has_traj = trajectory_xyz is not None and len(trajectory_xyz) > 0
    if has_traj:
        inner = np.vstack([inner, np.asarray(trajectory_xyz, dtype=np.float64)])
    flat = inner - np.outer(inner @ up, up)
    flat = flat - flat.mean(axis=0)
    _, _, vt = np.linalg.svd(flat[:: max(1, len(flat) // 20000)], full_matrices=False)
    a1 = vt[0] - (vt[0] @ up) * up
    if np.linalg.norm(a1) < 1e-9:  # a scene with no horizontal extent: any horizontal axis
        a1 = np.cross(up, [1.0, 0.0, 0.0]) if abs(up[0]) < 0.9 else np.cross(up, [0.0, 1.0, 0.0])
    a1 /= np.linalg.norm(a1)
    # The eye's side of the scene: the cameras' (their mean position), else a fixed choice.
    toward = (np.mean(trajectory_xyz, axis=0) - inner.mean(axis=0)) if has_traj else None
    if toward is not None and np.linalg.norm(toward - (toward @ up) * up) > 1e-6:
        if (-0.55 * a1 - 0.65 * np.cross(up, a1)) @ toward < 0:
            a1 = -a1
    elif a1[np.argmax(np.abs(a1))] < 0:
        a1 = -a1
    a2 = np.cross(up, a1)
    basis = np.stack([a1, a2, up])  # rows: scene frame axes in world coordinates
    local = inner @ basis.T
    box_lo, box_hi = local.min(axis=0), local.max(axis=0)
    center = basis.T @ (0.5 * (box_lo + box_hi))
    half = 0.5 * np.maximum(box_hi - box_lo, 1e-3)
    aspect = size[0] / size[1]
    if view == "top":
        eye = center + up * (2.0 * float(np.max(half)) + 1.0)
        plotter.camera_position = [tuple(eye), tuple(center), tuple(a2)]
        plotter.enable_parallel_projection()
        plotter.camera.parallel_scale = 1.05 * max(half[1], half[0] / aspect)
    else:
        direction = -0.55 * a1 - 0.65 * a2 + 0.85 * up  # from the centre towards the eye
        direction /= np.linalg.norm(direction)
        right = np.cross(-direction, up)
        right /= np.linalg.norm(right)
        screen_up = np.cross(right, -direction)
        corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * half
        corners = corners @ basis  # offsets from the centre, world axes
        tan_v = np.tan(np.radians(plotter.camera.view_angle) / 2.0)
        tan_h = tan_v * aspect
        # The eye at distance D sees corner p at depth D - p.d; it fits when |p.right| <= depth tan_h.
        need = np.maximum(np.abs(corners @ right) / tan_h, np.abs(corners @ screen_up) / tan_v) + corners @ direction
        distance = 1.05 * float(np.max(need))
        eye = center + direction * distance
        plotter.camera_position = [tuple(eye), tuple(center), tuple(screen_up)]
        plotter.camera.clipping_range = (max(distance * 0.01, 1e-3), distance * 4.0)
    return save_screenshot(plotter, out_png)


def _mesh_arrays(mesh) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """(vertices Nx3 float64, triangles Mx3 int, colours Nx3 uint8 or None) of a mesh or a tuple."""
    if isinstance(mesh, (tuple, list)):
        if len(mesh) not in (2, 3):
            raise RenderError("a mesh tuple is (vertices, triangles) or (vertices, triangles, colors)")
        vertices, faces = np.asarray(mesh[0], dtype=np.float64), np.asarray(mesh[1])
        colors = None if len(mesh) == 2 or mesh[2] is None else np.asarray(mesh[2])
    elif hasattr(mesh, "vertex") and hasattr(mesh, "triangle"):  # open3d.t.geometry.TriangleMesh
        return _mesh_arrays(mesh.to_legacy())
    elif hasattr(mesh, "vertices") and hasattr(mesh, "triangles"):  # open3d.geometry.TriangleMesh
        vertices, faces = np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.triangles)
        colors = np.asarray(mesh.vertex_colors) if mesh.has_vertex_colors() else None
    else:
        raise RenderError(f"cannot render a {type(mesh).__name__} as a mesh")
    if vertices.ndim != 2 or vertices.shape[1] != 3 or faces.ndim != 2 or faces.shape[1] != 3:
        raise RenderError(f"a mesh needs Nx3 vertices and Mx3 triangles, got {vertices.shape} and {faces.shape}")
    if not np.all(np.isfinite(vertices)):
        raise RenderError("mesh vertices must be finite")
    if len(faces) and (faces.min() < 0 or faces.max() >= len(vertices)):
        raise RenderError("mesh triangles index vertices that do not exist")
    if colors is not None:
        if colors.shape != vertices.shape:
            raise RenderError(f"mesh colours must be Nx3 like the vertices, got {colors.shape}")
        if colors.dtype != np.uint8:
            colors = np.clip(np.rint(np.asarray(colors, dtype=np.float64) * 255.0), 0, 255).astype(np.uint8)
    return vertices, faces, colors


def offscreen_plotter(size: tuple[int, int] = (1280, 960), shape: tuple[int, int] = (1, 1)):
    """``(pyvista, Plotter)`` for off-screen rendering (never a display), VTK's noise silenced.

    ``shape`` lays out subplots (rows, columns), as in ``pyvista.Plotter``.
    """
    os.environ.setdefault("PYVISTA_OFF_SCREEN", "true")
    import pyvista as pv

    pv.OFF_SCREEN = True
    _quiet_vtk()
    return pv, pv.Plotter(off_screen=True, window_size=list(size), shape=shape)


def save_screenshot(plotter, out_png: str | Path) -> Path:
    """Write the plotter's image to ``out_png`` atomically and close the plotter."""
    try:
        with atomic_path(out_png, suffix=".png") as tmp:
            plotter.screenshot(str(tmp))
    finally:
        plotter.close()
    return Path(out_png)


def _quiet_vtk() -> None:
    """VTK logs a harmless 'bad X server connection' before it falls back to EGL; hide it."""
    try:
        from vtkmodules.vtkCommonCore import vtkLogger, vtkObject

        vtkLogger.SetStderrVerbosity(vtkLogger.VERBOSITY_OFF)
        vtkObject.GlobalWarningDisplayOff()
    except ImportError:  # pragma: no cover - vtk always ships these
        pass
