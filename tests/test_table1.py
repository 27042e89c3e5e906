"""Occupancy grids of simulated maps against the simulator's true obstacles, and `experiment table1`
end to end on a short drive (the machinery of the paper's Table I, at test size)."""

from __future__ import annotations

import json

import numpy as np

from flockmap.cli import main
from flockmap.config import SimulatorConfig
from flockmap.geometry import se3
from flockmap.mapping.occupancy import FREE, OCCUPIED, OccupancyParams, build_occupancy
from flockmap.simulator import build_scenario


def test_simulated_walls_land_in_occupied_cells_and_free_cells_are_free():
    sc = build_scenario(SimulatorConfig(size=50, seed=0))
    frames = [0, 15, 25, 35]
    poses = sc.T_world_lidar(np.array(frames) / sc.cfg.rate_hz)
    scans = [se3.transform_points(T, sc.scan(k, T).points) for k, T in zip(frames, poses)]
    params = OccupancyParams()
    grid = build_occupancy(np.concatenate(scans), [(T[:3, 3], s) for T, s in zip(poses, scans)], params)
    occ = grid.center_of(np.argwhere(grid.cells == OCCUPIED))
    free = grid.center_of(np.argwhere(grid.cells == FREE))
    assert len(occ) > 1000 and len(free) > 20000
    clear_occ = sc.world.clearance(occ)
    clear_free = sc.world.clearance(free[::7])
    # occupied cells sit on real obstacles (within a cell and the range noise) ...
    assert np.mean(clear_occ < 0.15) > 0.97, np.percentile(clear_occ, [50, 95, 99])
    # ... and free cells are not inside any (the cell's centre may be half a cell past a surface)
    assert np.mean(clear_free > -0.08) > 0.999, np.sort(clear_free)[:5]
    # the perimeter wall 5 m behind the start (its inner face at x = -24.7) is mapped along 16 m
    start = poses[0][:3, 3]
    ys = np.arange(start[1] - 8, start[1] + 8, 0.1)
    wall = grid.cell_of(np.c_[np.full(len(ys), -24.75), ys])
    assert (grid.cells[wall[:, 0], wall[:, 1]] == OCCUPIED).mean() > 0.9


def test_experiment_table1_end_to_end_on_a_short_drive(tmp_path, capsys):
    out = tmp_path / "t1"
    rc = main(["experiment", "table1", "--sizes", "50", "--frames", "45", "--pairs", "1", "--repeats", "2",
               "--out", str(out), "--no-progress"])
    assert rc == 0
    result = json.loads((out / "table1.json").read_text())
    assert result["sizes"] == [50]
    assert set(result["paper"]["systems"]) == {"ORB-SLAM2", "PV-LIO", "improved"}
    assert result["paper"]["systems"]["improved"]["path_length_m"] == [39.23, 87.67, 120.66]
    rows = {r["system"]: r for r in result["rows"]}
    assert set(rows) == {"flockmap", "flockmap-no-ekf-pso", "kiss-icp", "ground-truth"}
    for r in rows.values():
        assert {"size_m", "system", "path_length_m", "planning_time_s", "collision_free_in_world",
                "colliding_cells", "length_excess_pct"} <= set(r)
    gt = rows["ground-truth"]
    assert gt["pairs_planned"] == 1 and gt["collision_free_in_world"] and gt["length_excess_pct"] == 0.0
    # the start/goal pair lies on the driven street: the true map's path is about the straight line
    (pair,) = gt["pair_details"]
    straight = float(np.linalg.norm(np.subtract(pair["goal_xy"], pair["start_xy"])))
    assert straight >= 5.0 and straight <= gt["path_length_m"] < 1.1 * straight
    f = rows["flockmap"]
    assert f["collision_free_in_world"] and abs(f["length_excess_pct"]) < 3.0
    for name in rows:
        assert (out / "50m" / f"occupancy_{name}.pgm").stat().st_size > 0
        assert (out / "50m" / f"occupancy_{name}.yaml").is_file()
    assert (out / "fig7.png").stat().st_size > 10000
    assert "| 50 m | flockmap |" in (out / "table1.md").read_text()
    assert not (out / ".sim50").exists()  # the simulation is scratch
    assert "paper improved: 39.23 m, 0.014 s" in capsys.readouterr().out
