"""Occupancy grids of LiDAR maps as results-folder files (``occupancy.pgm/.yaml/.png``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from flockmap.config import FlockmapConfig
from flockmap.mapping.occupancy import (
    OccupancyGrid, OccupancyParams, build_occupancy, trajectory_ray_sources, write_map_server,
)


def occupancy_params(cfg: FlockmapConfig) -> OccupancyParams:
    return OccupancyParams(**cfg.occupancy.model_dump())


def run_occupancy(result, params: OccupancyParams) -> tuple[OccupancyGrid, str]:
    """The grid of a LiDAR run's map: rays from every keyframe through its stored scan at its
    optimised pose (with the back end), else from the trajectory to the map points; and which."""
    map_points = result.voxel_map.points
    backend = result.backend
    if backend is not None and backend.keyframes:
        def sources():
            for kf in backend.keyframes:
                T = backend.graph.pose(kf.key)
                yield T[:3, 3], backend.keyframe_points_world(kf.key)
        return build_occupancy(map_points, sources(), params), "keyframe scans"
    positions = result.trajectory.positions
    return build_occupancy(map_points, trajectory_ray_sources(map_points, positions, params), params), \
        "trajectory to map points"


def write_occupancy(out_dir: str | Path, grid: OccupancyGrid, params: OccupancyParams, rays: str) -> dict:
    """Write the map_server files and return the report's ``occupancy`` entry."""
    paths = write_map_server(grid, out_dir)
    counts = grid.counts()
    return {"pgm": str(paths["pgm"]), "yaml": str(paths["yaml"]), "png": str(paths["png"]),
            "resolution_m": grid.resolution, "shape": list(grid.shape),
            "origin_xy": [float(v) for v in np.asarray(grid.origin_xy)], "rays_from": rays,
            "height_band_m": [params.height_min, params.height_max], **counts}


def write_run_occupancy(out_dir: str | Path, result, cfg: FlockmapConfig) -> dict:
    params = occupancy_params(cfg)
    grid, rays = run_occupancy(result, params)
    return write_occupancy(out_dir, grid, params, rays)
