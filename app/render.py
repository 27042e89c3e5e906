"""Headless snapshots of maps with pyvista off-screen (EGL/OSMesa; never a display)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from app.errors import RenderError
from app.io_utils import atomic_path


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
