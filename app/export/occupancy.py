"""Occupancy grids of LiDAR maps as results-folder files (``occupancy.pgm/.yaml/.png``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from flockmap.config import FlockmapConfig, dump_config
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


def write_map_occupancy(out_dir: str | Path, map_path: str | Path, trajectory_path: str | Path, cfg: FlockmapConfig,
                        trajectory_format: str = "auto") -> dict:
    """``flockmap occupancy``: the grid of any map file and its trajectory, without scans: the rays
    go from the trajectory's poses (every ``occupancy.ray_spacing`` m) to the map's own points
    within ``occupancy.free_range``. Writes the map_server files and ``occupancy.json``."""
    from flockmap.errors import DatasetError
    from flockmap.io.atomic import atomic_write_json
    from flockmap.io.clouds import read_points
    from flockmap.io.trajectory import read_trajectory

    points, _ = read_points(map_path)
    traj = read_trajectory(trajectory_path, trajectory_format)
    if len(points) == 0:
        raise DatasetError(f"{map_path}: the map holds no point")
    params = occupancy_params(cfg)
    sources = list(trajectory_ray_sources(points, traj.positions, params))
    grid = build_occupancy(points, sources, params)
    out_dir = Path(out_dir)
    dump_config(cfg, out_dir / "config.yaml")
    entry = write_occupancy(out_dir, grid, params, "trajectory to map points")
    entry.update(map=str(map_path), trajectory=str(trajectory_path), ray_sources=len(sources))
    atomic_write_json(out_dir / "occupancy.json", entry)
    return entry
