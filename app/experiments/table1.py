"""The paper's Table I and Fig. 7: A* path planning on occupancy grids of maps of 50, 100, 150 m worlds.

Per size, in one process: the seeded world is simulated once; flockmap (full), flockmap without
IMU fusion and without PSO loop verification (the stand-in for the paper's plain ORB-SLAM2 row),
kiss-icp (the stand-in for PV-LIO) and the ground-truth poses each give a trajectory; every
trajectory goes through the SAME map builder (the scans of its keyframes, at its poses, into a
voxel map and an occupancy grid on one shared set of cells), so the maps differ only by the
poses. Each trajectory is anchored at its first pose on the true first pose (a robot knows where
it started, nothing more). The same seeded start/goal pairs (street intersections far apart, in
free space of the real world) are planned on every grid; each path is checked against the real
world's obstacles (the simulator's exact footprints) with the robot's radius.

A path's length on a map measures the map as much as the planner: a map that misses an obstacle
gives a shorter path that is worse, because it crosses a real obstacle. So the collisions with
the real world are reported beside the lengths, and the length excess is taken over the path
planned on the ground-truth poses' map.
"""

from __future__ import annotations

import logging
import shutil
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from flockmap.baselines.kiss import run_kiss_icp
from flockmap.config import FlockmapConfig, build_config, config_to_dict, start_results_folder, merge
from flockmap.datasets.registry import open_dataset
from flockmap.export.occupancy import occupancy_params
from flockmap.geometry import se3
from flockmap.io.atomic import atomic_write_figure, atomic_write_json, atomic_write_text
from flockmap.io.trajectory import Trajectory, write_tum
from flockmap.mapping.keyframes import KeyframeSelector
from flockmap.mapping.occupancy import OccupancyBuilder, OccupancyGrid, OccupancyParams, spaced_positions, write_map_server, write_preview
from flockmap.mapping.planning import PlanningError, plan_path, sample_path
from flockmap.mapping.voxel_map import VoxelMap
from flockmap.pipeline import run_dataset
from flockmap.registration.voxel import crop_range, downsample
from flockmap.simulator import build_scenario, simulate

log = logging.getLogger(__name__)

SIZES = (50, 100, 150)
SYSTEMS = ("flockmap", "flockmap-no-ekf-pso", "kiss-icp", "ground-truth")
LABELS = {
    "flockmap": "flockmap (EKF + PSO loops)",
    "flockmap-no-ekf-pso": "flockmap without EKF and PSO (stand-in for ORB-SLAM2)",
    "kiss-icp": "kiss-icp (stand-in for PV-LIO)",
    "ground-truth": "ground-truth poses",
}
#: the paper's Table I, and which of our rows stands in for each of its systems
PAPER = {
    "sizes": list(SIZES),
    "systems": {
        "ORB-SLAM2": {"path_length_m": [58.41, 118.66, 169.45], "planning_time_s": [0.031, 0.069, 0.092],
                      "stand_in": "flockmap-no-ekf-pso"},
        "PV-LIO": {"path_length_m": [52.89, 105.33, 156.22], "planning_time_s": [0.023, 0.057, 0.073],
                   "stand_in": "kiss-icp"},
        "improved": {"path_length_m": [39.23, 87.67, 120.66], "planning_time_s": [0.014, 0.032, 0.042],
                     "stand_in": "flockmap"},
    },
}
PAIR_STREAM = 7001  # start/goal pairs draw from default_rng([seed, 7001, size])


def no_ekf_pso_config(cfg: FlockmapConfig) -> FlockmapConfig:
    """The same pipeline without IMU fusion and without PSO loop verification, default thresholds."""
    return build_config(merge(config_to_dict(cfg), {"ekf": {"use_imu": False}, "backend": {"loop_pso": False}}),
                        "table1: flockmap-no-ekf-pso")


def anchored(poses: np.ndarray, T_world_first: np.ndarray) -> np.ndarray:
    """Poses (N, 4, 4) moved rigidly so that the first lands on ``T_world_first``."""
    return (T_world_first @ se3.inv(poses[0])) @ poses


def start_goal_pairs(world, driven_xy: np.ndarray, count: int, seed: int, clearance_m: float
                     ) -> list[tuple[np.ndarray, np.ndarray]]:
    """``count`` seeded start/goal pairs at least 60% of the largest candidate distance apart.
    Candidates: the street intersections that the drive passed (within 3 m of ``driven_xy``, the
    true positions), at least ``clearance_m`` from every real obstacle; when the drive passed fewer
    than two (a short simulation), points of the driven path every 5 m."""
    pts = np.array([world.intersection(i, j) for i in range(len(world.grid_x)) for j in range(len(world.grid_y))])
    near = np.min(np.linalg.norm(pts[:, None] - driven_xy[None, ::5], axis=2), axis=1) <= 3.0
    pts = pts[near & (world.clearance(pts) >= clearance_m)]
    if len(pts) < 2:
        pts = driven_xy[spaced_positions(np.c_[driven_xy, np.zeros(len(driven_xy))], 5.0)]
        pts = pts[world.clearance(pts) >= clearance_m]
    if len(pts) < 2:
        return []
    d = np.linalg.norm(pts[:, None] - pts[None], axis=2)
    i, j = np.nonzero(np.triu(d >= 0.6 * d.max(), 1))
    rng = np.random.default_rng([seed, PAIR_STREAM, int(world.size_m)])
    pick = rng.choice(len(i), size=min(count, len(i)), replace=False)
    return [(pts[i[k]], pts[j[k]]) for k in pick]


def build_maps(data: Path, cfg: FlockmapConfig, poses: dict[str, np.ndarray], params: OccupancyParams,
               bounds: tuple[float, float, float, float], progress: bool = True) -> dict[str, tuple[VoxelMap, OccupancyGrid]]:
    """One map builder for every trajectory: pass 1 puts each system's keyframes (every
    ``map.keyframe_distance`` m or ``map.keyframe_angle_deg``, by its own poses; scans range-cropped
    and downsampled to the map voxel) into a voxel map at its poses; pass 2 casts the rays of its
    keyframes every ``occupancy.ray_spacing`` m into an occupancy grid on ``bounds``."""
    names = list(poses)
    keyframes: dict[str, list[int]] = {}
    for name in names:
        sel = KeyframeSelector(cfg.map.keyframe_distance, cfg.map.keyframe_angle_deg)
        keyframes[name] = [k for k, T in enumerate(poses[name]) if sel.is_keyframe(T)]
    rays = {n: set(np.array(keyframes[n])[spaced_positions(poses[n][keyframes[n], :3, 3], params.ray_spacing)].tolist())
            for n in names}
    maps = {n: VoxelMap(cfg.map.voxel_size) for n in names}
    map_frames = {n: set(keyframes[n]) for n in names}
    wanted = set().union(*map_frames.values())
    p = cfg.preprocess

    def scans(which: set[int], desc: str):
        ds = open_dataset(data, cfg.dataset)
        for k, frame in enumerate(tqdm(ds, total=len(ds), desc=desc, unit="scan", disable=not progress, leave=False)):
            if k in which:
                yield k, downsample(crop_range(frame.points, p.min_range, p.max_range), cfg.map.voxel_size)

    for k, pts in scans(wanted, "maps"):
        for n in names:
            if k in map_frames[n]:
                maps[n].integrate(se3.transform_points(poses[n][k], pts))
    builders = {n: OccupancyBuilder(maps[n].points, params, bounds) for n in names}
    for k, pts in scans(set().union(*rays.values()), "rays"):
        for n in names:
            if k in rays[n]:
                builders[n].add_rays(poses[n][k][:3, 3], se3.transform_points(poses[n][k], pts))
    return {n: (maps[n], builders[n].grid()) for n in names}


def _plan_pairs(grid: OccupancyGrid, params: OccupancyParams, pairs, world, repeats: int) -> list[dict]:
    blocked = grid.blocked(params.robot_radius, params.unknown_blocked)
    out = []
    for start, goal in pairs:
        entry = {"start_xy": start.tolist(), "goal_xy": goal.tolist()}
        try:
            runs = [plan_path(grid, start, goal, blocked=blocked, snap_m=params.goal_tolerance) for _ in range(repeats)]
        except PlanningError as exc:
            entry.update(planned=False, reason=str(exc))
            out.append(entry)
            continue
        path = runs[0]
        samples = sample_path(path.xy, grid.resolution / 2)
        clear = world.clearance(samples)
        hit = samples[clear < params.robot_radius]
        cells = np.unique(grid.cell_of(hit), axis=0) if len(hit) else np.zeros((0, 2))
        entry.update(planned=True, path_length_m=path.length_m, astar_length_m=path.astar_length_m,
                     planning_time_s=float(np.median([r.time_s for r in runs])),
                     astar_time_s=float(np.median([r.astar_time_s for r in runs])),
                     min_clearance_m=float(clear.min()), colliding_cells=int(len(cells)),
                     start_snap_m=path.start_snap_m, goal_snap_m=path.goal_snap_m, search=path.search,
                     collision_free_in_world=bool(len(cells) == 0), path_xy=path.xy.tolist())
        out.append(entry)
    return out


def _row(size: int, system: str, pairs: list[dict], gt_pairs: list[dict] | None) -> dict:
    ok = [p for p in pairs if p["planned"]]
    row = {"size_m": size, "system": system, "label": LABELS[system], "pairs_planned": len(ok), "pairs": len(pairs)}
    if len(ok) < len(pairs) or not ok:
        row.update(path_length_m=None, planning_time_s=None, collision_free_in_world=False,
                   colliding_cells=None, length_excess_pct=None,
                   failure="; ".join(p["reason"] for p in pairs if not p["planned"]) or "no start/goal pair")
        return row
    row.update(path_length_m=float(np.mean([p["path_length_m"] for p in ok])),
               planning_time_s=float(np.median([p["planning_time_s"] for p in ok])),
               astar_time_s=float(np.median([p["astar_time_s"] for p in ok])),
               collision_free_in_world=all(p["collision_free_in_world"] for p in ok),
               colliding_cells=int(sum(p["colliding_cells"] for p in ok)),
               min_clearance_m=float(min(p["min_clearance_m"] for p in ok)))
    gt_ok = gt_pairs is not None and all(p["planned"] for p in gt_pairs)
    row["length_excess_pct"] = (100.0 * (sum(p["path_length_m"] for p in ok)
                                         / sum(p["path_length_m"] for p in gt_pairs) - 1.0)) if gt_ok else None
    return row


def run_table1(out_dir: str | Path, cfg: FlockmapConfig, sizes=SIZES, seed: int = 0, pairs: int = 3,
               repeats: int = 5, max_frames: int | None = None, progress: bool = True) -> dict:
    """Table I for ``sizes``; writes table1.json, table1.md, fig7.png and the maps' grids into ``out_dir``."""
    out_dir = Path(out_dir)
    start_results_folder(out_dir, cfg)
    params = occupancy_params(cfg)
    cfg_plain = no_ekf_pso_config(cfg)
    rows, worlds = [], {}
    started = time.perf_counter()
    steps = tqdm(total=5 * len(sizes), desc="table1", unit="step", disable=not progress)
    for size in sizes:
        sim_cfg = cfg.simulator.model_copy(update={"size": int(size), "seed": int(seed)})
        sim_dir = out_dir / f".sim{size}"
        steps.set_postfix_str(f"{size} m: simulate")
        summary = simulate(sim_cfg, sim_dir, max_frames=max_frames, progress=progress)
        world = build_scenario(sim_cfg).world
        steps.update()
        trajectories: dict[str, Trajectory] = {}
        steps.set_postfix_str(f"{size} m: flockmap")
        res = run_dataset(open_dataset(sim_dir, cfg.dataset), cfg, progress=progress, desc="flockmap")
        gt = res.gt
        trajectories["flockmap"] = res.trajectory
        loops = {"flockmap": res.backend.stats.loops_accepted if res.backend is not None else 0}
        del res
        steps.update()
        steps.set_postfix_str(f"{size} m: flockmap-no-ekf-pso")
        res = run_dataset(open_dataset(sim_dir, cfg_plain.dataset), cfg_plain, progress=progress, desc="no-ekf-pso")
        trajectories["flockmap-no-ekf-pso"] = res.trajectory
        loops["flockmap-no-ekf-pso"] = res.backend.stats.loops_accepted if res.backend is not None else 0
        del res
        steps.update()
        steps.set_postfix_str(f"{size} m: kiss-icp")
        trajectories["kiss-icp"], _ = run_kiss_icp(open_dataset(sim_dir, cfg.dataset), progress=progress)
        trajectories["ground-truth"] = gt
        steps.update()
        steps.set_postfix_str(f"{size} m: maps and planning")
        poses = {n: anchored(t.poses, gt.poses[0]) for n, t in trajectories.items()}
        half = size / 2.0 + params.margin
        grids = build_maps(sim_dir, cfg, poses, params, (-half, -half, half, half), progress=progress)
        shutil.rmtree(sim_dir, ignore_errors=True)
        pair_list = start_goal_pairs(world, gt.positions[:, :2], pairs, seed, params.robot_radius + 1.0)
        size_dir = out_dir / f"{size}m"
        planned = {n: _plan_pairs(grids[n][1], params, pair_list, world, repeats) for n in SYSTEMS}
        for n in SYSTEMS:
            grid = grids[n][1]
            write_map_server(grid, size_dir, name=f"occupancy_{n}", preview=False)
            write_preview(grid, size_dir / f"occupancy_{n}.png",
                          [np.array(p["path_xy"]) for p in planned[n] if p["planned"]])
            write_tum(size_dir / f"trajectory_{n}.txt", Trajectory(poses[n], gt.timestamps))
            row = _row(size, n, planned[n], planned["ground-truth"])
            row["loops"] = loops.get(n)
            row["ate_m"] = _ate(gt, trajectories[n], cfg) if n != "ground-truth" else 0.0
            row["grid_cells"] = grid.counts()
            row["map_points"] = len(grids[n][0])
            row["pair_details"] = [{k: v for k, v in p.items() if k != "path_xy"} for p in planned[n]]
            rows.append(row)
        worlds[str(size)] = {"frames": summary.frames, "tour_length_m": summary.tour_length_m,
                             "grid_shape": list(grids["ground-truth"][1].shape)}
        del grids
        steps.update()
    steps.close()
    result = {"sizes": [int(s) for s in sizes], "rows": rows, "paper": PAPER, "seed": seed,
              "pairs_per_size": pairs, "repeats": repeats, "resolution_m": params.resolution,
              "robot_radius_m": params.robot_radius, "unknown_blocked": params.unknown_blocked,
              "worlds": worlds, "runtime_s": time.perf_counter() - started}
    atomic_write_json(out_dir / "table1.json", result)
    atomic_write_text(out_dir / "table1.md", table1_markdown(result))
    plot_fig7(result, out_dir / "fig7.png")
    return result


def _ate(gt: Trajectory, est: Trajectory, cfg: FlockmapConfig) -> float | None:
    from flockmap.export.results import evaluate_against_gt

    ev = evaluate_against_gt(gt, est, cfg)
    return None if ev is None else ev.ate.rmse


def _f(x, spec: str) -> str:
    return "n/a" if x is None else format(x, spec)


def table1_markdown(result: dict) -> str:
    paper = result["paper"]["systems"]
    by_stand_in = {v["stand_in"]: (k, v) for k, v in paper.items()}
    lines = [
        "# Table I: A* path planning on the maps (ours beside the paper's)",
        "",
        f"Occupancy grids at {result['resolution_m']:g} m, robot radius {result['robot_radius_m']:g} m, unknown cells "
        f"{'blocked' if result['unknown_blocked'] else 'free'}; {result['pairs_per_size']} seeded start/goal pairs per "
        f"size (street intersections far apart); path length = mean over the pairs; planning time = median of "
        f"{result['repeats']} repeats per pair (A* + shortcutting). A shorter path is worse when it crosses a real "
        "obstacle: collisions are checked against the simulator's true obstacles.",
        "",
        "| size | system | path [m] | planning [s] | collision-free in world | colliding cells | excess over GT map [%] | ATE [m] | paper system | paper path [m] | paper time [s] |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in result["rows"]:
        ps = by_stand_in.get(r["system"])
        pidx = result["paper"]["sizes"].index(r["size_m"]) if ps and r["size_m"] in result["paper"]["sizes"] else None
        pname, plen, ptime = ("", "", "") if ps is None or pidx is None else (
            ps[0], f"{ps[1]['path_length_m'][pidx]:.2f}", f"{ps[1]['planning_time_s'][pidx]:.3f}")
        cf = "yes" if r["collision_free_in_world"] else "**no**"
        lines.append(f"| {r['size_m']} m | {r['system']} | {_f(r['path_length_m'], '.2f')} | {_f(r['planning_time_s'], '.3f')} "
                     f"| {cf} | {_f(r['colliding_cells'], 'd')} | {_f(r['length_excess_pct'], '+.2f')} | {_f(r.get('ate_m'), '.3f')} "
                     f"| {pname} | {plen} | {ptime} |")
    lines += ["", "Stand-ins: flockmap-no-ekf-pso (no IMU fusion, no PSO loop verification) for the paper's plain "
              "ORB-SLAM2; kiss-icp (LiDAR only) for PV-LIO; flockmap for the paper's improved system. The paper's "
              "lengths come from its own worlds and start/goal pairs, so only our rows compare with each other.",
              f"Whole experiment: {result['runtime_s']:.0f} s."]
    return "\n".join(lines) + "\n"


def plot_fig7(result: dict, path: str | Path) -> Path:
    """Fig. 7: path length and planning time per size, our systems beside the paper's (hatched)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sizes = result["sizes"]
    rows = {(r["size_m"], r["system"]): r for r in result["rows"]}
    paper = result["paper"]
    ours = [s for s in SYSTEMS if any((z, s) in rows for z in sizes)]
    colors = {"flockmap": "tab:red", "flockmap-no-ekf-pso": "tab:orange", "kiss-icp": "tab:blue",
              "ground-truth": "tab:gray", "ORB-SLAM2": "navajowhite", "PV-LIO": "lightsteelblue", "improved": "mistyrose"}
    bars = [(s, "ours") for s in ours] + [(s, "paper") for s in paper["systems"]]
    width = 0.8 / len(bars)
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5), dpi=120)
    for ax, key, unit in ((axes[0], "path_length_m", "path length [m]"), (axes[1], "planning_time_s", "planning time [s]")):
        for b, (name, src) in enumerate(bars):
            xs, vals = [], []
            for k, z in enumerate(sizes):
                if src == "ours":
                    v = rows.get((z, name), {}).get(key)
                else:
                    v = paper["systems"][name][key][paper["sizes"].index(z)] if z in paper["sizes"] else None
                x = k + (b - (len(bars) - 1) / 2) * width
                if v is not None:
                    xs.append(x)
                    vals.append(v)
                elif src == "ours" and (z, name) in rows:  # the row ran but found no path
                    ax.text(x, 0, " no path", rotation=90, ha="center", va="bottom", fontsize=7, color=colors.get(name))
            label = name if src == "ours" else f"paper: {name}"
            ax.bar(xs, vals, width, color=colors.get(name), label=label, hatch="//" if src == "paper" else None,
                   edgecolor="k" if src == "paper" else None, linewidth=0.5)
            if src == "ours" and key == "path_length_m":
                for x, z in zip(xs, [z for z in sizes if rows.get((z, name), {}).get(key) is not None]):
                    if not rows[(z, name)]["collision_free_in_world"]:
                        ax.text(x, rows[(z, name)][key], "x", ha="center", va="bottom", color="k", fontsize=9)
        ax.set_xticks(range(len(sizes)))
        ax.set_xticklabels([f"{z} x {z} m" for z in sizes])
        ax.set_ylabel(unit)
        ax.grid(axis="y", alpha=0.3)
    axes[0].set_title("path length (x: collides with the real world)")
    axes[1].set_title("planning time per query")
    axes[1].legend(fontsize=7, loc="upper left")
    atomic_write_figure(fig, path)
    return Path(path)
