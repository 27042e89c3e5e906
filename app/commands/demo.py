"""``flockmap demo --out results/demo``: simulate the 50 m world, compare with kiss-icp, render."""

from __future__ import annotations

import argparse
import time
from pathlib import Path


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("demo", help="the main job on the built-in default: simulate, compare, render",
                              description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=Path("results/demo"), metavar="DIR")
    p.add_argument("--config", type=Path, default=None, metavar="C.yaml", help="config file merged over the defaults")
    p.add_argument("--frames", type=int, default=None, help="simulate at most this many scans (quick look)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.set_defaults(func=run, results_folder=True)


def run(args: argparse.Namespace) -> int:
    from flockmap.experiments.compare import compare
    from flockmap.config import load_config
    from flockmap.export.render import render_map
    from flockmap.simulator import simulate

    t0 = time.perf_counter()
    cfg = load_config(args.config, {"simulator": {"size": 50}, "dataset": {"format": "flockmap-sim"}})
    sim_dir = args.out / "sim"
    print(f"[1/3] simulating the {cfg.simulator.size} m world (seed {cfg.simulator.seed}) -> {sim_dir}")
    simulate(cfg.simulator, sim_dir, max_frames=args.frames, progress=not args.no_progress)
    print("[2/3] flockmap and kiss-icp on the same scans")
    summary = compare(sim_dir, cfg, args.out, progress=not args.no_progress)
    print("[3/3] rendering the map")
    report = summary["flockmap_report"]
    from flockmap.io.clouds import read_points

    points, _ = read_points(args.out / "map.ply")
    from flockmap.io.trajectory import read_trajectory

    traj = read_trajectory(args.out / "trajectory_tum.txt")
    render_map(points, args.out / "snapshot_oblique.png", traj.positions, view="oblique")
    wall = time.perf_counter() - t0
    print()
    print(f"{'system':<10} {'frames':>6} {'ATE [m]':>9} {'RPE [m]':>9} {'RPE [deg]':>9} {'fps':>7}")
    for name, s in summary["systems"].items():
        fmt = lambda x, spec: "n/a" if x is None else format(x, spec)  # noqa: E731
        print(f"{name:<10} {s['frames']:>6} {fmt(s['ate_rmse_m'], '9.3f')} {fmt(s['rpe_trans_rmse_m'], '9.4f')} "
              f"{fmt(s['rpe_rot_rmse_deg'], '9.3f')} {fmt(s['fps'], '7.1f')}")
    ratio = summary["fps_ratio_flockmap_over_kiss"]
    print(f"throughput ratio flockmap/kiss-icp: {ratio:.2f}; map {report['map']['points']} points; "
          f"demo wall time {wall:.0f} s")
    print(f"results: {args.out}/ (map.ply, trajectory_tum.txt, snapshot.png, compare.json, compare.md, "
          f"trajectories.png, config.yaml)")
    return 0
