"""The corridor search and the exact line of sight of mapping/planning.py, against exhaustive
references (scipy.sparse.csgraph's Dijkstra, exact segment/cell intervals); `flockmap bench planning`."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.sparse import coo_matrix, csgraph

from flockmap.mapping.occupancy import OCCUPIED, UNKNOWN, OccupancyGrid, write_map_server
from flockmap.mapping.planning import PlanningError, coarsen, plan_path, segment_cells


def _grid(cells: np.ndarray) -> OccupancyGrid:
    return OccupancyGrid(cells.astype(np.int8), 0.1, np.zeros(2))


def _city(rng, h=160, w=160, n=18) -> OccupancyGrid:
    """Random rectangular buildings on a free grid."""
    cells = np.zeros((h, w), np.int8)
    for _ in range(n):
        r, c = rng.integers(0, h), rng.integers(0, w)
        cells[r:r + rng.integers(4, 30), c:c + rng.integers(4, 30)] = OCCUPIED
    return _grid(cells)


def _dijkstra(blocked: np.ndarray, source, diagonal: float) -> np.ndarray:
    """(H, W) shortest 8-connected distances from ``source`` over free cells, in cells
    (straight steps 1, diagonal steps ``diagonal``); inf where unreachable."""
    h, w = blocked.shape
    idx = np.arange(h * w).reshape(h, w)
    rows, cols, costs = [], [], []
    for dr, dc in ((0, 1), (1, 0), (1, 1), (1, -1)):
        c0, c1 = max(0, -dc), w - max(0, dc)
        a, b = idx[:h - dr, c0:c1], idx[dr:, c0 + dc:c1 + dc]
        ok = ~blocked[:h - dr, c0:c1] & ~blocked[dr:, c0 + dc:c1 + dc]
        rows.append(a[ok]), cols.append(b[ok]), costs.append(np.full(ok.sum(), diagonal if dr and dc else 1.0))
    g = coo_matrix((np.concatenate(costs), (np.concatenate(rows), np.concatenate(cols))), shape=(h * w, h * w))
    return csgraph.dijkstra(g.tocsr(), directed=False, indices=idx[tuple(source)]).reshape(h, w)


def _exact_cells(a, b) -> set:
    """The cells whose open square the segment a-b meets over a positive length (brute force)."""
    d, out = b - a, set()
    for r in range(int(np.floor(min(a[0], b[0]))) - 1, int(np.ceil(max(a[0], b[0]))) + 2):
        for c in range(int(np.floor(min(a[1], b[1]))) - 1, int(np.ceil(max(a[1], b[1]))) + 2):
            lo, hi = 0.0, 1.0
            for ax, v in ((0, r), (1, c)):
                if d[ax] == 0:
                    lo, hi = (lo, hi) if v - 0.5 < a[ax] < v + 0.5 else (1.0, 0.0)
                else:
                    t0, t1 = sorted(((v - 0.5 - a[ax]) / d[ax], (v + 0.5 - a[ax]) / d[ax]))
                    lo, hi = max(lo, t0), min(hi, t1)
            if hi - lo > 1e-12:
                out.add((r, c))
    return out


def _assert_valid(path, blocked, start, goal):
    cells = path.cells
    assert tuple(cells[0]) == tuple(start) and tuple(cells[-1]) == tuple(goal)
    assert np.abs(np.diff(cells, axis=0)).max() == 1  # 8-connected steps
    assert not blocked[cells[:, 0], cells[:, 1]].any()
    uv = (path.xy / 0.1 - 0.5)[:, ::-1]  # the taut path, in cell units
    for a, b in zip(uv[:-1], uv[1:]):
        rc = segment_cells(a, b)
        assert not blocked[rc[:, 0], rc[:, 1]].any()


def test_segment_cells_are_exactly_the_cells_a_segment_passes_through():
    rng = np.random.default_rng(0)
    for trial in range(400):
        a, b = rng.uniform(0, 15, 2), rng.uniform(0, 15, 2)
        if trial % 3 == 0:  # cell centres, as the shortcut uses them
            a, b = np.rint(a), np.rint(b)
        if trial % 5 == 0:  # through cell corners: diagonals, knight's moves, axis-aligned
            a = np.rint(a)
            b = a + rng.integers(-4, 5, 2)
        got = {tuple(x) for x in segment_cells(a, b).tolist()}
        want = _exact_cells(a, b) if not np.array_equal(a, b) else {tuple(np.rint(a).astype(int).tolist())}
        assert got == want, (a, b)
    # a diagonal through a corner touches the two other cells there only at a point
    assert {tuple(x) for x in segment_cells((0, 0), (2, 2)).tolist()} == {(0, 0), (1, 1), (2, 2)}


def test_coarsening_blocks_a_coarse_cell_only_when_all_its_fine_cells_are():
    blocked = np.zeros((9, 10), dtype=bool)
    blocked[0:4, 0:4] = True  # coarse (0, 0): all blocked
    blocked[0:4, 4:7] = True  # coarse (0, 1): one free column
    blocked[4:8, 8:10] = True  # coarse (1, 2): half of it beyond the grid's edge, the rest blocked
    coarse = coarsen(blocked, 4)
    assert coarse.shape == (3, 3)
    assert coarse[0, 0] and not coarse[0, 1] and coarse[1, 2]
    assert coarse.sum() == 2  # coarse row 2 holds one fine row of free cells and three beyond the edge


def test_the_full_search_is_step_optimal_and_the_corridor_search_stays_near_the_octile_optimum():
    rng = np.random.default_rng(1)
    corridor, ratios = 0, []
    for _ in range(25):
        grid = _city(rng)
        blocked = grid.blocked(0.3)
        free = np.argwhere(~blocked)
        start, goal = free[rng.integers(len(free))], free[rng.integers(len(free))]
        steps, octile = _dijkstra(blocked, start, 1.0)[tuple(goal)], _dijkstra(blocked, start, np.sqrt(2))[tuple(goal)]
        sxy, gxy = grid.center_of(start)[0], grid.center_of(goal)[0]
        if not np.isfinite(steps):  # completeness the other way round: no path, an error
            with pytest.raises(PlanningError, match="not connected"):
                plan_path(grid, sxy, gxy, blocked=blocked)
            continue
        full = plan_path(grid, sxy, gxy, blocked=blocked, coarse=1)
        hier = plan_path(grid, sxy, gxy, blocked=blocked)
        assert full.search == "full" and len(full.cells) - 1 == steps
        _assert_valid(full, blocked, start, goal)
        _assert_valid(hier, blocked, start, goal)
        corridor += hier.search == "corridor"
        # a taut path is no shorter than the straight line and, here, no longer than the octile optimum
        assert np.linalg.norm(gxy - sxy) - 1e-9 <= hier.length_m <= 1.02 * octile * 0.1
        ratios.append(hier.length_m / full.length_m)
    assert corridor >= 0.8 * len(ratios) and len(ratios) >= 15
    assert max(ratios) < 1.03 and np.median(ratios) == pytest.approx(1.0, abs=0.005)


def test_a_passage_narrower_than_a_coarse_cell_is_found_by_the_corridor_search():
    cells = np.zeros((120, 200), np.int8)
    cells[:, 100:104] = OCCUPIED
    cells[63:66, 100:104] = 0  # a 3-cell gap across a coarse cell boundary (rows 63 | 64-65)
    grid = _grid(cells)
    blocked = cells == OCCUPIED  # the planner's obstacles, given: no inflation
    # neither coarse cell of the gap is wholly free (a conservative coarsening would close it) ...
    assert blocked[60:64, 100:104].any() and blocked[64:68, 100:104].any()
    assert not coarsen(blocked, 4)[15:17, 25].any()  # ... nor wholly blocked
    path = plan_path(grid, (5.05, 2.05), (15.05, 2.05), blocked=blocked)
    assert path.search == "corridor"
    in_wall = path.cells[(path.cells[:, 1] >= 100) & (path.cells[:, 1] < 104)]
    assert len(in_wall) and ((in_wall[:, 0] >= 63) & (in_wall[:, 0] <= 65)).all()
    _assert_valid(path, blocked, (20, 50), (20, 150))
    full = plan_path(grid, (5.05, 2.05), (15.05, 2.05), blocked=blocked, coarse=1)
    assert path.length_m == pytest.approx(full.length_m, rel=0.01)


def test_the_full_search_takes_over_when_the_corridor_holds_no_path():
    cells = np.zeros((120, 200), np.int8)
    # a 2-cell wall straddling coarse columns 24/25 (cols 99-100): no coarse cell is wholly blocked,
    # so the coarse route goes straight through; the fine path must go round the wall's end at row 110
    cells[0:110, 99:101] = OCCUPIED
    grid = _grid(cells)
    blocked = cells == OCCUPIED
    assert not coarsen(blocked, 4).any()
    path = plan_path(grid, (5.05, 2.05), (15.05, 2.05), blocked=blocked)
    assert path.search == "full"
    assert path.cells[:, 0].max() >= 110
    _assert_valid(path, blocked, (20, 50), (20, 150))
    corner = np.array([10.0, 11.0])  # round the wall's end: the taut string's length
    taut = np.linalg.norm(corner - [5.05, 2.05]) + np.linalg.norm([15.05, 2.05] - corner)
    assert taut - 0.2 < path.length_m < taut + 0.2


def test_unknown_cells_stay_blocked_in_the_corridor_search_unless_allowed():
    cells = np.zeros((120, 200), np.int8)
    cells[20:120, 95:105] = UNKNOWN  # a band of unknown cells, open at the bottom (rows 0-19)
    grid = _grid(cells)
    start, goal = (5.05, 8.05), (15.05, 8.05)
    path = plan_path(grid, start, goal, robot_radius=0.3)
    assert path.search == "corridor"
    _assert_valid(path, grid.blocked(0.3), (80, 50), (80, 150))
    assert path.cells[:, 0].min() < 20 and path.length_m > 14.0
    crossed = plan_path(grid, start, goal, robot_radius=0.3, unknown_blocked=False)
    assert crossed.length_m == pytest.approx(10.0, abs=1e-9)


def test_bench_planning_cli_end_to_end(tmp_path, capsys):
    from flockmap.cli import main

    rng = np.random.default_rng(4)
    write_map_server(_city(rng, 100, 120, 8), tmp_path, "occupancy", preview=False)
    cells = np.zeros((100, 120), np.int8)
    write_map_server(_grid(cells), tmp_path, "open", preview=False)
    (tmp_path / "pairs.txt").write_text("# start_x start_y goal_x goal_y\n0.55 0.55 11.45 9.45\n11.45 0.55 0.55 9.45\n")
    out = tmp_path / "bench"
    assert main(["bench", "planning", str(tmp_path / "occupancy.yaml"), str(tmp_path / "open.yaml"),
                 "--pairs", str(tmp_path / "pairs.txt"), "--repeats", "2", "--out", str(out)]) == 0
    assert "corridor / full" in capsys.readouterr().out
    result = json.loads((out / "bench_planning.json").read_text())
    assert [len(m["pairs"]) for m in result["maps"]] == [2, 2]
    open_pairs = result["maps"][1]["pairs"]
    for p in open_pairs:  # on the open grid both searches give the straight line
        assert p["full"]["length_m"] == pytest.approx(np.hypot(10.9, 8.9), abs=1e-9)
        assert p["corridor"]["search"] == "corridor" and p["length_diff_pct"] == pytest.approx(0.0, abs=1e-9)
    assert result["all_grid_collision_free"] is True
    # a malformed pairs file: one line naming it and the line, exit 1
    (tmp_path / "bad.txt").write_text("1 2 3\n")
    assert main(["bench", "planning", str(tmp_path / "open.yaml"), "--pairs", str(tmp_path / "bad.txt"),
                 "--out", str(tmp_path / "b2")]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "bad.txt line 1" in err[0]
