"""Planning benchmark: the corridor search beside the full-grid search on saved occupancy grids.

Every map (a ``map_server`` YAML) plans every start/goal pair with both searches of
:func:`flockmap.mapping.planning.plan_path`: ``coarse`` = 1 (pyastar2d on the whole fine grid)
and the default coarse-to-fine corridor. One untimed warm-up each, then ``repeats`` timed runs,
the two searches alternating so that load hits both alike; per pair the median. Reported per
pair: times, the taut and raw lengths, which search gave the path, and whether the taut path
passes through none of the grid's blocked cells; per map the median over its pairs (as ``experiment table1``
reports it).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from flockmap.errors import DatasetError
from flockmap.io.extrinsics import parse_floats
from flockmap.mapping.occupancy import OccupancyParams, read_map_server
from flockmap.mapping.planning import COARSE_CELLS, PlanningError, plan_path, segment_cells

SEARCHES = {"full": 1, "corridor": COARSE_CELLS}  # name: the coarse factor plan_path is given


def read_pairs(path: Path, size: int | None = None) -> list[tuple[np.ndarray, np.ndarray]]:
    """Start/goal pairs: a text file of ``start_x start_y goal_x goal_y`` lines (``#`` comments),
    or an ``experiment table1`` ``table1.json`` (the pairs of world ``size``, default the largest)."""
    if not path.is_file():
        raise DatasetError(f"{path}: pairs file not found")
    if path.suffix == ".json":
        try:
            doc = json.loads(path.read_text(encoding="utf-8"))
            rows = [r for r in doc["rows"] if r.get("pair_details")]
            sizes = sorted({int(r["size_m"]) for r in rows})
            want = sizes[-1] if size is None and sizes else size
            row = next(r for r in rows if int(r["size_m"]) == want)
            pairs = [(np.array(p["start_xy"], float), np.array(p["goal_xy"], float)) for p in row["pair_details"]]
        except StopIteration:
            raise DatasetError(f"{path}: no pairs for size {want} (sizes {sizes or 'none'})") from None
        except (UnicodeDecodeError, json.JSONDecodeError, KeyError, TypeError, ValueError) as exc:
            raise DatasetError(f"{path}: not a table1.json with pair_details ({type(exc).__name__}: {exc})") from None
    else:
        try:
            text = path.read_text(encoding="utf-8")
        except UnicodeDecodeError:
            raise DatasetError(f"{path}: not UTF-8 text") from None
        pairs = []
        for lineno, line in enumerate(text.splitlines(), 1):
            line = line.split("#", 1)[0].strip()
            if line:
                v = parse_floats(path, lineno, line, 4, "start_x start_y goal_x goal_y", DatasetError)
                pairs.append((np.array(v[:2]), np.array(v[2:])))
    if not pairs:
        raise DatasetError(f"{path}: no start/goal pairs")
    return pairs


def on_free_cells(grid, blocked: np.ndarray, path) -> bool:
    """Whether every cell the taut path passes through is free of ``blocked`` (the straight steps
    from a snapped start or goal, which begin in a blocked cell, are left out)."""
    uv = ((path.xy - grid.origin_xy) / grid.resolution - 0.5)[:, ::-1]
    segments = list(zip(uv[:-1], uv[1:]))[int(path.start_snap_m > 0):len(uv) - 1 - int(path.goal_snap_m > 0)]
    for a, b in segments:
        rc = segment_cells(a, b)
        if not (grid.inside(rc).all() and not blocked[rc[:, 0], rc[:, 1]].any()):
            return False
    return True


def _one(grid, blocked, start, goal, params: OccupancyParams, coarse: int):
    try:
        return plan_path(grid, start, goal, blocked=blocked, snap_m=params.goal_tolerance, coarse=coarse)
    except PlanningError as exc:
        return str(exc)


def bench_planning(maps: list[Path], pairs, params: OccupancyParams = OccupancyParams(), repeats: int = 5) -> dict:
    result = {"repeats": repeats, "robot_radius_m": params.robot_radius, "unknown_blocked": params.unknown_blocked,
              "goal_tolerance_m": params.goal_tolerance, "coarse_cells": COARSE_CELLS, "maps": []}
    for path in maps:
        grid = read_map_server(path)
        blocked = grid.blocked(params.robot_radius, params.unknown_blocked)
        entry = {"map": str(path), "shape": list(grid.shape), "resolution_m": grid.resolution, "pairs": []}
        for start, goal in pairs:
            runs = {name: [_one(grid, blocked, start, goal, params, k)] for name, k in SEARCHES.items()}  # warm-up
            for _ in range(repeats):
                for name, k in SEARCHES.items():
                    runs[name].append(_one(grid, blocked, start, goal, params, k))
            pair = {"start_xy": start.tolist(), "goal_xy": goal.tolist()}
            for name, got in runs.items():
                first = got[-1]
                if isinstance(first, str):
                    pair[name] = {"planned": False, "reason": first}
                    continue
                pair[name] = {"planned": True, "time_s": float(np.median([r.time_s for r in got[1:]])),
                              "astar_time_s": float(np.median([r.astar_time_s for r in got[1:]])),
                              "length_m": first.length_m, "astar_length_m": first.astar_length_m,
                              "search": first.search,
                              "grid_collision_free": on_free_cells(grid, blocked, first)}
            if pair["full"]["planned"] and pair["corridor"]["planned"]:
                pair["length_diff_pct"] = 100.0 * (pair["corridor"]["length_m"] / pair["full"]["length_m"] - 1.0)
                pair["time_ratio"] = pair["corridor"]["time_s"] / pair["full"]["time_s"]
            entry["pairs"].append(pair)
        for name in SEARCHES:
            ok = [p[name] for p in entry["pairs"] if p[name]["planned"]]
            entry[name] = {"pairs_planned": len(ok),
                           "median_time_s": float(np.median([p["time_s"] for p in ok])) if ok else None,
                           "mean_length_m": float(np.mean([p["length_m"] for p in ok])) if ok else None}
        result["maps"].append(entry)
    ratios = [p["time_ratio"] for m in result["maps"] for p in m["pairs"] if "time_ratio" in p]
    diffs = [p["length_diff_pct"] for m in result["maps"] for p in m["pairs"] if "length_diff_pct" in p]
    result["median_time_ratio"] = float(np.median(ratios)) if ratios else None
    result["length_diff_pct_range"] = [float(min(diffs)), float(max(diffs))] if diffs else None
    result["all_grid_collision_free"] = all(p[n]["grid_collision_free"] for m in result["maps"] for p in m["pairs"]
                                            for n in SEARCHES if p[n]["planned"])
    return result


def _ms(v) -> str:
    return "n/a" if v is None else f"{1e3 * v:.1f}"


def bench_table(result: dict) -> str:
    lines = [f"Planning per query (median of {result['repeats']} repeats, the searches alternating; "
             f"corridor: coarse {result['coarse_cells']} cells): full-grid pyastar2d vs the corridor search",
             "",
             "| map | pair | full [ms] (A*) | corridor [ms] (A*) | ratio | full length [m] | corridor length [m] | diff [%] | search | on grid free |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for m in result["maps"]:
        name = Path(m["map"]).stem
        for i, p in enumerate(m["pairs"]):
            f, c = p["full"], p["corridor"]
            if not (f["planned"] and c["planned"]):
                why = f.get("reason") or c.get("reason")
                lines.append(f"| {name} | {i} | not planned: {why} | | | | | | | |")
                continue
            lines.append(f"| {name} | {i} | {_ms(f['time_s'])} ({_ms(f['astar_time_s'])}) | {_ms(c['time_s'])} "
                         f"({_ms(c['astar_time_s'])}) | {p['time_ratio']:.2f} | {f['length_m']:.2f} | {c['length_m']:.2f} "
                         f"| {p['length_diff_pct']:+.2f} | {c['search']} | {f['grid_collision_free'] and c['grid_collision_free']} |")
        lines.append(f"| {name} | median | {_ms(m['full']['median_time_s'])} | {_ms(m['corridor']['median_time_s'])} "
                     f"| | | | | | |")
    rng = result["length_diff_pct_range"]
    lines += ["", f"median time ratio (corridor / full) over the pairs: "
              f"{'n/a' if result['median_time_ratio'] is None else format(result['median_time_ratio'], '.2f')}; "
              f"taut length difference {'n/a' if rng is None else f'{rng[0]:+.2f}% to {rng[1]:+.2f}%'}; "
              f"every path off the grid's blocked cells: {result['all_grid_collision_free']}"]
    return "\n".join(lines)
