"""Occupancy grids, map_server files and A* planning (mapping/occupancy.py, mapping/planning.py)."""

from __future__ import annotations

import numpy as np
import pytest
import yaml

from flockmap.mapping.occupancy import (
    FREE, OCCUPIED, UNKNOWN, OccupancyGrid, OccupancyParams, build_occupancy, read_map_server,
    trajectory_ray_sources, write_map_server,
)
from flockmap.mapping.planning import PlanningError, plan_path, sample_path


def _wall_scene(rng):
    """Ground z = 0.5 (not 0: the ground is estimated, not assumed) on [-10, 10]^2, a wall at
    x = 5 (y in [-4, 4], 3 m high) and a box 0.1 m tall (below the band) at x = -3."""
    g = rng.uniform(-10, 10, size=(40000, 2))
    ground = np.c_[g, 0.5 + rng.normal(0, 0.01, len(g))]
    wy = rng.uniform(-4, 4, 6000)
    wall = np.c_[np.full(len(wy), 5.0) + rng.normal(0, 0.01, len(wy)), wy, 0.5 + rng.uniform(0, 3, len(wy))]
    low = np.c_[rng.uniform(-3.5, -2.5, 500), rng.uniform(-0.5, 0.5, 500), np.full(500, 0.55)]
    return ground, wall, low


def test_a_known_wall_is_occupied_in_front_free_and_behind_unknown():
    rng = np.random.default_rng(0)
    ground, wall, low = _wall_scene(rng)
    # the scan from the origin sees the wall and the ground in front of it, not behind it
    seen = np.concatenate([ground[(ground[:, 0] < 5.0) | (np.abs(ground[:, 1]) > 6)], wall, low])
    params = OccupancyParams(free_range=12.0)
    grid = build_occupancy(seen, [(np.array([0.0, 0.0, 2.3]), seen)], params)
    c = grid.cells
    wall_cells = grid.cell_of(np.c_[np.full(81, 5.0), np.linspace(-4, 4, 81)])
    assert (c[wall_cells[:, 0], wall_cells[:, 1]] == OCCUPIED).mean() > 0.95
    front = grid.cell_of(np.c_[np.linspace(0.5, 4.6, 30), np.zeros(30)])
    assert (c[front[:, 0], front[:, 1]] == FREE).all()
    behind = grid.cell_of(np.c_[np.linspace(5.5, 9.0, 30), np.linspace(-3, 3, 30)])
    assert (c[behind[:, 0], behind[:, 1]] == UNKNOWN).all()
    box = grid.cell_of(np.array([[-3.0, 0.0]]))[0]
    assert c[box[0], box[1]] == FREE  # 5 cm above the ground: below the robot's height band
    # only the wall is occupied: every occupied cell lies within a cell of x = 5
    occ_xy = grid.center_of(np.argwhere(c == OCCUPIED))
    assert np.abs(occ_xy[:, 0] - 5.0).max() < 0.15


def test_map_server_files_round_trip_in_trinary_mode(tmp_path):
    rng = np.random.default_rng(1)
    cells = rng.choice(np.array([UNKNOWN, FREE, OCCUPIED], dtype=np.int8), size=(37, 53))
    grid = OccupancyGrid(cells, 0.1, np.array([-2.5, 4.0]))
    paths = write_map_server(grid, tmp_path, preview=True)
    meta = yaml.safe_load(paths["yaml"].read_text())
    assert meta == {"image": "occupancy.pgm", "resolution": 0.1, "origin": [-2.5, 4.0, 0.0], "negate": 0,
                    "occupied_thresh": 0.65, "free_thresh": 0.196, "mode": "trinary"}
    raw = paths["pgm"].read_bytes()
    image = np.frombuffer(raw[-37 * 53:], dtype=np.uint8).reshape(37, 53)
    # map_server's convention: occupied black (0), free white (254), unknown 205; first row = highest y
    expect = np.where(cells == OCCUPIED, 0, np.where(cells == FREE, 254, 205))[::-1]
    np.testing.assert_array_equal(image, expect)
    back = read_map_server(paths["yaml"])
    np.testing.assert_array_equal(back.cells, cells)
    assert back.resolution == 0.1 and np.allclose(back.origin_xy, [-2.5, 4.0])
    assert paths["png"].stat().st_size > 1000


def test_trajectory_rays_do_not_leak_through_a_walls_point_gaps():
    rng = np.random.default_rng(2)
    ground, wall, _ = _wall_scene(rng)
    world = np.concatenate([ground, wall[::20]])  # a sparse wall: points ~0.1-0.3 m apart
    positions = np.c_[np.linspace(-8, 3, 12), np.zeros(12), np.full(12, 2.3)]
    params = OccupancyParams(free_range=15.0, ray_spacing=1.0)
    grid = build_occupancy(world, trajectory_ray_sources(world, positions, params), params)
    behind = grid.cell_of(np.c_[np.full(40, 6.0), np.linspace(-3, 3, 40)])
    assert (grid.cells[behind[:, 0], behind[:, 1]] != FREE).mean() > 0.95


def _open_grid(h=200, w=300, res=0.1):
    return OccupancyGrid(np.zeros((h, w), dtype=np.int8), res, np.zeros(2))


def test_planner_length_on_an_open_grid_is_the_straight_distance():
    grid = _open_grid()
    start, goal = np.array([1.05, 2.05]), np.array([26.05, 12.05])
    path = plan_path(grid, start, goal, robot_radius=0.0)
    assert path.length_m == pytest.approx(np.hypot(25.0, 10.0), abs=1e-9)
    # the 8-connected search is step-optimal: max(|drow|, |dcol|) + 1 cells
    assert len(path.cells) == 250 + 1
    # its raw length lies between the octile distance and pyastar2d's worst zig-zag
    octile = (250 - 100 + 100 * np.sqrt(2)) * 0.1
    assert octile - 1e-9 <= path.astar_length_m <= 250 * np.sqrt(2) * 0.1


def test_planner_goes_around_a_wall_along_the_taut_string():
    grid = _open_grid()
    grid.cells[0:150, 150] = OCCUPIED  # a wall at x = 15.05 m from y = 0 to 15 m (rows 0-149)
    start, goal = np.array([5.05, 5.05]), np.array([25.05, 5.05])
    path = plan_path(grid, start, goal, robot_radius=0.3)
    # the blocked corner: the wall's end cell centre (15.05, 14.95) inflated by radius + one cell
    corner = np.array([15.05, 14.95 + 0.4])
    taut = np.linalg.norm(corner - start) + np.linalg.norm(goal - corner)
    assert taut - 0.05 < path.length_m < taut + 0.15
    blocked = grid.blocked(0.3)
    samples = grid.cell_of(sample_path(path.xy, 0.02))
    assert not blocked[samples[:, 0], samples[:, 1]].any()


def test_planner_refuses_blocked_and_unreachable_ends():
    grid = _open_grid()
    grid.cells[:, 100] = OCCUPIED  # splits the grid in two
    grid.cells[50:60, 200:210] = UNKNOWN
    with pytest.raises(PlanningError, match=r"start \(10.05, 5.05\) lies in a blocked cell \(occupied\)"):
        plan_path(grid, (10.05, 5.05), (25.0, 5.0))
    with pytest.raises(PlanningError, match=r"goal .* blocked cell \(unknown\)"):
        plan_path(grid, (15.0, 15.0), (20.55, 5.55))
    with pytest.raises(PlanningError, match="within the robot's radius"):
        plan_path(grid, (10.3, 5.0), (25.0, 5.0), robot_radius=0.3)
    with pytest.raises(PlanningError, match="outside the grid"):
        plan_path(grid, (-1.0, 5.0), (25.0, 5.0))
    with pytest.raises(PlanningError, match="not connected"):
        plan_path(grid, (2.0, 5.0), (25.0, 5.0))
    # unknown cells are free to cross when the caller says so
    assert plan_path(grid, (15.0, 15.0), (20.55, 5.55), unknown_blocked=False).length_m > 0


def test_occupancy_cli_builds_a_grid_from_a_map_and_a_trajectory(tmp_path, capsys):
    from flockmap.cli import main
    from flockmap.io.clouds import write_points_ply
    from flockmap.io.trajectory import Trajectory, write_tum

    rng = np.random.default_rng(3)
    ground, wall, _ = _wall_scene(rng)
    write_points_ply(tmp_path / "map.ply", np.concatenate([ground, wall]))
    positions = np.c_[np.linspace(-8, 3, 12), np.zeros(12), np.full(12, 2.3)]
    poses = np.tile(np.eye(4), (12, 1, 1))
    poses[:, :3, 3] = positions
    write_tum(tmp_path / "traj.txt", Trajectory(poses, np.arange(12) * 0.5))
    out = tmp_path / "occ"
    assert main(["occupancy", str(tmp_path / "map.ply"), "--trajectory", str(tmp_path / "traj.txt"), "--out", str(out)]) == 0
    assert "ray sources" in capsys.readouterr().out
    grid = read_map_server(out / "occupancy.yaml")
    wall_cells = grid.cell_of(np.c_[np.full(41, 5.0), np.linspace(-4, 4, 41)])
    assert (grid.cells[wall_cells[:, 0], wall_cells[:, 1]] == OCCUPIED).mean() > 0.95
    assert (out / "occupancy.png").is_file() and (out / "occupancy.json").is_file() and (out / "config.yaml").is_file()
    # a missing trajectory is one line and exit 1, and nothing is left behind
    assert main(["occupancy", str(tmp_path / "map.ply"), "--trajectory", str(tmp_path / "nope.txt"),
                 "--out", str(tmp_path / "occ2")]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "nope.txt" in err[0]
    assert not (tmp_path / "occ2").exists()


def test_a_blocked_start_snaps_to_the_nearest_free_cell_within_the_tolerance():
    grid = _open_grid()
    grid.cells[:, 100] = OCCUPIED  # the wall's cell centres at x = 10.05
    # 0.25 m from the wall: inside the inflation (0.3 m + one cell); free cells begin at x = 10.45
    path = plan_path(grid, (10.3, 5.05), (25.05, 5.05), robot_radius=0.3, snap_m=0.5)
    assert path.start_snap_m == pytest.approx(0.15, abs=0.06) and path.goal_snap_m == 0.0
    np.testing.assert_allclose(path.xy[0], [10.3, 5.05])  # the step to the free cell is part of the path
    assert path.length_m == pytest.approx(25.05 - 10.3, abs=0.06)
    with pytest.raises(PlanningError, match="no free cell within 0.05 m"):
        plan_path(grid, (10.3, 5.05), (25.05, 5.05), robot_radius=0.3, snap_m=0.05)
