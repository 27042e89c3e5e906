"""A* on an occupancy grid: a coarse-to-fine corridor search, then any-angle shortcutting.

**Search.** An A* over the whole 0.1 m grid expands most of the free cells between start and goal
(1540 x 1540 cells on the 150 m world: 60 ms a query, quiet). So the search is hierarchical:

1. The grid is coarsened by ``COARSE_CELLS`` = 4 (0.4 m cells), optimistically: a coarse cell is
   blocked only if all its fine cells are (:func:`coarsen`), so no passage closes on it.
2. libtcod's A* (``tcod.path.path2d``, C) finds the coarse route with octile costs (straight 2,
   diagonal 3) and the exact octile heuristic, so the route is short in metres, not only in
   steps: that decides which side of each obstacle the path takes.
3. pyastar2d's 8-connected A* (C++) searches the fine grid restricted to a corridor of
   ``CORRIDOR_CELLS`` = 2 coarse cells either side of the route, in the corridor's bounding window.
4. When the corridor holds no fine path (the route crossed coarse cells whose free fine cells do
   not connect) or there is no route at all, the full fine grid is searched: the planner finds a
   path whenever one exists. ``PlannedPath.search`` says which search gave the path.

Measured (``flockmap bench planning``; README.md, Table I) on the 150 m table1 grids, every map,
the corridor search takes about a third of the full search's time, with taut paths within about
0.5% of its lengths or shorter. Measured and not kept: tcod's A* on the full grid (1.1-4x
pyastar2d's time); a conservative coarse grid (a coarse cell blocked if any fine cell is), which
closes narrow passages: twice the full search's length on one of 100 random grids; pyastar2d on
the coarse grid (steps, not metres): taut paths up to 2% longer on the 150 m grids.

**Shortcutting.** pyastar2d charges a diagonal step the same as a straight one (its cost is the
weight of the cell entered), so among its shortest paths in *steps* it may return one that
zig-zags: measured on an empty 50 x 50 grid, (0, 0) to (10, 40), 54.1 cells long against the
octile 44.1. Its path is therefore pulled taut: from each vertex, the farthest later vertex in
straight line of sight becomes the next one; a segment is in sight when no cell it passes through
is blocked on the full grid (:func:`segment_cells`: every such cell, not samples along it). The
result is the any-angle path in the homotopy class the search found; its length is what is
reported (in open space the Euclidean distance, around a corner the taut string's).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from flockmap.mapping.errors import MappingError
from flockmap.mapping.occupancy import OccupancyGrid

COARSE_CELLS = 4  # fine cells per side of a coarse cell (1: no coarse search, the full grid at once)
CORRIDOR_CELLS = 2  # coarse cells either side of the coarse route that the fine search may use


class PlanningError(MappingError):
    """No path: a start or goal outside the grid or in a blocked cell, or no way between them."""


@dataclass(frozen=True)
class PlannedPath:
    xy: np.ndarray  # (K, 2) world xy of the taut path's vertices, start to goal
    cells: np.ndarray  # (M, 2) (row, col) of the 8-connected A* path
    length_m: float  # of the taut path
    astar_length_m: float  # of the raw 8-connected path (diagonal steps sqrt(2) cells)
    time_s: float  # the search and shortcutting
    astar_time_s: float  # the search alone (coarse route, corridor and fine A*; the full search if it fell back)
    start_snap_m: float = 0.0  # how far a blocked start was moved to the nearest free cell (0: not moved)
    goal_snap_m: float = 0.0
    search: str = "corridor"  # "corridor": coarse route then the fine corridor; "full": the whole fine grid


def segment_cells(a, b) -> np.ndarray:
    """(N, 2) int (row, col) of every cell the straight segment from a to b passes through, a
    and b in cell units (row, col; cell centres at integers). Along the segment's major axis each
    cell's span holds at most two cells of the minor axis: those at the span's two ends, taken a
    hair inside it. A segment through a cell corner only touches the two other cells there (as an
    8-connected diagonal step does): they are not included."""
    a0, a1, b0, b1 = float(a[0]), float(a[1]), float(b[0]), float(b[1])
    if abs(b0 - a0) >= abs(b1 - a1):
        major, minor, am, an, dm, dn = 0, 1, a0, a1, b0 - a0, b1 - a1
    else:
        major, minor, am, an, dm, dn = 1, 0, a1, a0, b1 - a1, b0 - a0
    if dm == 0.0:
        return np.array([[round(a0), round(a1)]], dtype=np.int64)
    lo, hi = min(am, am + dm), max(am, am + dm)
    c = np.arange(np.rint(lo), np.rint(hi) + 1.0)
    slope = dn / dm
    first = np.rint(an + (np.maximum(c - (0.5 - 1e-9), lo) - am) * slope)
    last = np.rint(an + (np.minimum(c + (0.5 - 1e-9), hi) - am) * slope)
    second = last != first
    n, m = len(c), int(np.count_nonzero(second))
    rc = np.empty((n + m, 2), dtype=np.int64)
    rc[:n, major], rc[:n, minor] = c, first
    rc[n:, major], rc[n:, minor] = c[second], last[second]
    return rc


def _line_free(blocked: np.ndarray, a: np.ndarray, b: np.ndarray) -> bool:
    """Whether the straight segment between cell centres a and b (row, col) passes through no
    blocked cell (:func:`segment_cells`)."""
    rc = segment_cells(a, b)
    return not blocked[rc[:, 0], rc[:, 1]].any()


def shortcut(blocked: np.ndarray, cells: np.ndarray) -> np.ndarray:
    """Indices into ``cells`` (M, 2) of a taut path: greedy farthest line of sight, found by
    doubling then bisection (line of sight along an A* path is checked, not assumed monotone:
    bisection only keeps a vertex it verified)."""
    cells = np.asarray(cells, dtype=np.float64)
    m = len(cells)
    out = [0]
    i = 0
    while i < m - 1:
        step, best = 1, i + 1
        while i + step < m and _line_free(blocked, cells[i], cells[i + step]):
            best = i + step
            step *= 2
        lo, hi = best, min(i + step, m - 1)
        while hi - lo > 1:
            mid = (lo + hi) // 2
            if _line_free(blocked, cells[i], cells[mid]):
                lo = mid
            else:
                hi = mid
        if hi != lo and _line_free(blocked, cells[i], cells[hi]):
            lo = hi
        out.append(lo)
        i = lo
    return np.array(out, dtype=np.int64)


def coarsen(blocked: np.ndarray, k: int) -> np.ndarray:
    """(ceil(H/k), ceil(W/k)) bool: a coarse cell is blocked only if all of its k x k fine cells
    are (cells beyond the grid's edge count as blocked). An optimistic coarsening: every fine
    path runs through free coarse cells, so no passage, however narrow, is closed on it."""
    h, w = blocked.shape
    hc, wc = -(-h // k), -(-w // k)
    if (h, w) != (hc * k, wc * k):
        padded = np.ones((hc * k, wc * k), dtype=bool)
        padded[:h, :w] = blocked
        blocked = padded
    rows = blocked[0::k].copy()
    for i in range(1, k):
        rows &= blocked[i::k]
    out = rows[:, 0::k].copy()
    for j in range(1, k):
        out &= rows[:, j::k]
    return out


def _astar(blocked: np.ndarray, start: tuple[int, int], goal: tuple[int, int]) -> np.ndarray | None:
    """pyastar2d's 8-connected A* over the cells that are not ``blocked``: (M, 2) (row, col) or None."""
    import pyastar2d

    weights = np.where(blocked, np.float32(np.inf), np.float32(1.0))
    return pyastar2d.astar_path(weights, start, goal, allow_diagonal=True)


def _corridor_search(blocked: np.ndarray, start: tuple[int, int], goal: tuple[int, int], k: int,
                     r: int) -> np.ndarray | None:
    """The fine A* path inside ``r`` coarse cells of the octile-shortest route on the
    ``k``-coarsened grid (:func:`coarsen`); None when there is no route or the corridor holds no
    fine path."""
    import tcod.path

    coarse = coarsen(blocked, k)
    cs, cg = (start[0] // k, start[1] // k), (goal[0] // k, goal[1] // k)
    route = tcod.path.path2d((~coarse).view(np.int8), start_points=[cs], end_points=[cg], cardinal=2, diagonal=3)
    if not len(route):
        return None
    lo = np.maximum(route.min(axis=0) - r, 0)
    hi = np.minimum(route.max(axis=0) + r + 1, coarse.shape)
    near = np.zeros(hi - lo, dtype=bool)
    near[route[:, 0] - lo[0], route[:, 1] - lo[1]] = True
    near = ndimage.maximum_filter(near, size=2 * r + 1, mode="constant")
    r0, c0 = (int(v) for v in lo * k)
    window = blocked[r0:r0 + near.shape[0] * k, c0:c0 + near.shape[1] * k]
    outside = ~np.repeat(np.repeat(near, k, axis=0), k, axis=1)[:window.shape[0], :window.shape[1]]
    cells = _astar(window | outside, (start[0] - r0, start[1] - c0), (goal[0] - r0, goal[1] - c0))
    return None if cells is None else cells.astype(np.int64) + (r0, c0)


def _cell(grid: OccupancyGrid, blocked: np.ndarray, xy, what: str, snap_m: float = 0.0) -> tuple[int, int]:
    """The (row, col) of ``xy``; a blocked one moves to the nearest free cell within ``snap_m``."""
    rc = grid.cell_of(xy)
    if not grid.inside(rc)[0]:
        raise PlanningError(f"{what} ({xy[0]:.2f}, {xy[1]:.2f}) lies outside the grid")
    r, c = int(rc[0, 0]), int(rc[0, 1])
    if not blocked[r, c]:
        return r, c
    if snap_m > 0:
        k = int(np.ceil(snap_m / grid.resolution))
        r0, c0 = max(r - k, 0), max(c - k, 0)
        free = np.argwhere(~blocked[r0:r + k + 1, c0:c + k + 1]) + (r0, c0)
        if len(free):
            d = np.hypot(free[:, 0] - r, free[:, 1] - c) * grid.resolution
            best = int(np.argmin(d))
            if d[best] <= snap_m:
                return int(free[best, 0]), int(free[best, 1])
    kind = {100: "occupied", -1: "unknown", 0: "free"}[int(grid.cells[r, c])]
    extra = "" if kind != "free" else ", within the robot's radius of an obstacle"
    near = f" and no free cell within {snap_m:g} m" if snap_m > 0 else ""
    raise PlanningError(f"{what} ({xy[0]:.2f}, {xy[1]:.2f}) lies in a blocked cell ({kind}{extra}){near}")


def plan_path(grid: OccupancyGrid, start_xy, goal_xy, robot_radius: float = 0.3, unknown_blocked: bool = True,
              blocked: np.ndarray | None = None, snap_m: float = 0.0, coarse: int = COARSE_CELLS,
              corridor: int = CORRIDOR_CELLS) -> PlannedPath:
    """The shortest path from ``start_xy`` to ``goal_xy`` (world metres) among cells that are not
    ``blocked`` (default: ``grid.blocked(robot_radius, unknown_blocked)``; pass it to plan many
    queries on one grid). Raises :class:`PlanningError` when there is none.

    The search runs on a corridor around a route on the ``coarse``-times coarser grid, ``corridor``
    coarse cells wide on either side, and on the full grid when that fails (the module's
    docstring); ``coarse`` = 1 searches the full grid at once.

    ``snap_m`` > 0: a start or goal in a blocked cell moves to the nearest free cell within that
    distance (a planner's goal tolerance); the straight step to it is part of the path and its
    length, and ``start_snap_m``/``goal_snap_m`` say how far it was."""
    if blocked is None:
        blocked = grid.blocked(robot_radius, unknown_blocked)
    start_xy, goal_xy = np.asarray(start_xy, dtype=np.float64), np.asarray(goal_xy, dtype=np.float64)
    start = _cell(grid, blocked, start_xy, "start", snap_m)
    goal = _cell(grid, blocked, goal_xy, "goal", snap_m)
    t0 = time.perf_counter()
    cells, search = None, "full"
    if coarse > 1:
        cells = _corridor_search(blocked, start, goal, int(coarse), int(corridor))
        search = "corridor"
    if cells is None:
        cells, search = _astar(blocked, start, goal), "full"
    t1 = time.perf_counter()
    if cells is None:
        raise PlanningError(f"no path from ({start_xy[0]:.2f}, {start_xy[1]:.2f}) to ({goal_xy[0]:.2f}, "
                            f"{goal_xy[1]:.2f}): they are not connected through free cells")
    keep = shortcut(blocked, cells)
    t2 = time.perf_counter()
    res = grid.resolution
    xy = grid.center_of(cells[keep])
    snaps = [0.0, 0.0]
    if start != tuple(grid.cell_of(start_xy)[0]):
        snaps[0] = float(np.linalg.norm(xy[0] - start_xy))
        xy = np.vstack([start_xy, xy])
    if goal != tuple(grid.cell_of(goal_xy)[0]):
        snaps[1] = float(np.linalg.norm(xy[-1] - goal_xy))
        xy = np.vstack([xy, goal_xy])
    length = float(np.linalg.norm(np.diff(xy, axis=0), axis=1).sum())
    raw = float(np.linalg.norm(np.diff(cells, axis=0), axis=1).sum() * res) + sum(snaps)
    return PlannedPath(xy, cells, length, raw, t2 - t0, t1 - t0, *snaps, search=search)


def sample_path(xy: np.ndarray, step: float) -> np.ndarray:
    """(N, 2) points every ``step`` metres (or closer) along a polyline (K, 2), both ends included."""
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    out = [xy[:1]]
    for a, b in zip(xy[:-1], xy[1:]):
        n = max(int(np.ceil(np.linalg.norm(b - a) / step)), 1)
        out.append(a + np.linspace(0.0, 1.0, n + 1)[1:, None] * (b - a))
    return np.concatenate(out)
