"""A* on an occupancy grid: pyastar2d's 8-connected search, then any-angle shortcutting.

pyastar2d (C++) charges a diagonal step the same as a straight one (its cost is the weight of the
cell entered), so among its shortest paths in *steps* it may return one that zig-zags: measured
on an empty 50 x 50 grid, (0, 0) to (10, 40), 54.1 cells long against the octile 44.1. Its path
is therefore pulled taut: from each vertex, the farthest later vertex in straight line of sight
(the segment sampled every half cell, never crossing a blocked cell) becomes the next one. The
result is the any-angle path in the homotopy class A* found; its length is what is reported (in
open space the Euclidean distance, around a corner the taut string's).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from flockmap.mapping.errors import MappingError
from flockmap.mapping.occupancy import OccupancyGrid


class PlanningError(MappingError):
    """No path: a start or goal outside the grid or in a blocked cell, or no way between them."""


@dataclass(frozen=True)
class PlannedPath:
    xy: np.ndarray  # (K, 2) world xy of the taut path's vertices, start to goal
    cells: np.ndarray  # (M, 2) (row, col) of the 8-connected A* path
    length_m: float  # of the taut path
    astar_length_m: float  # of the raw 8-connected path (diagonal steps sqrt(2) cells)
    time_s: float  # A* and shortcutting
    astar_time_s: float  # A* alone
    start_snap_m: float = 0.0  # how far a blocked start was moved to the nearest free cell (0: not moved)
    goal_snap_m: float = 0.0


def _line_free(blocked: np.ndarray, a: np.ndarray, b: np.ndarray) -> bool:
    """Whether the straight segment between cell centres a and b (row, col) avoids blocked cells."""
    n = int(np.ceil(2.0 * np.abs(b - a).max())) + 1
    t = np.linspace(0.0, 1.0, n)[:, None]
    rc = np.rint(a + t * (b - a)).astype(np.int64)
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
              blocked: np.ndarray | None = None, snap_m: float = 0.0) -> PlannedPath:
    """The shortest path from ``start_xy`` to ``goal_xy`` (world metres) among cells that are not
    ``blocked`` (default: ``grid.blocked(robot_radius, unknown_blocked)``; pass it to plan many
    queries on one grid). Raises :class:`PlanningError` when there is none.

    ``snap_m`` > 0: a start or goal in a blocked cell moves to the nearest free cell within that
    distance (a planner's goal tolerance); the straight step to it is part of the path and its
    length, and ``start_snap_m``/``goal_snap_m`` say how far it was."""
    import pyastar2d

    if blocked is None:
        blocked = grid.blocked(robot_radius, unknown_blocked)
    start_xy, goal_xy = np.asarray(start_xy, dtype=np.float64), np.asarray(goal_xy, dtype=np.float64)
    start = _cell(grid, blocked, start_xy, "start", snap_m)
    goal = _cell(grid, blocked, goal_xy, "goal", snap_m)
    weights = np.where(blocked, np.inf, 1.0).astype(np.float32)
    t0 = time.perf_counter()
    cells = pyastar2d.astar_path(weights, start, goal, allow_diagonal=True)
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
    return PlannedPath(xy, cells, length, raw, t2 - t0, t1 - t0, *snaps)


def sample_path(xy: np.ndarray, step: float) -> np.ndarray:
    """(N, 2) points every ``step`` metres (or closer) along a polyline (K, 2), both ends included."""
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    out = [xy[:1]]
    for a, b in zip(xy[:-1], xy[1:]):
        n = max(int(np.ceil(np.linalg.norm(b - a) / step)), 1)
        out.append(a + np.linspace(0.0, 1.0, n + 1)[1:, None] * (b - a))
    return np.concatenate(out)
