"""``flockmap bench registration|pose-graph|rgbd|sweep|lidar|planning``: registration methods side by side;
pose-graph speed; RGB-D odometry against Open3D's; the sweep engines; LiDAR throughput against kiss-icp;
path planning on saved occupancy grids."""

from __future__ import annotations

import argparse
from pathlib import Path

from flockmap.commands.common import int_at_least, seed


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("bench", help="benchmarks (registration, pose-graph, rgbd, sweep, lidar, planning)", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="bench", required=True, metavar="NAME")
    r = sub.add_parser("registration", help="ICP, RANSAC, FGR and PSO->ICP on the bunny, Redwood and LiDAR pairs")
    r.add_argument("--trials", type=int, default=30, help="trials per dataset and rotation bin (default 30)")
    r.add_argument("--indoor", action="store_true",
                   help="instead: the real indoor Redwood fragments (cropped pairs with exact ground truth and the "
                        "real pair against a reference) turned by 60-170 deg, before and after coarse-to-fine")
    r.add_argument("--seed", type=seed, default=0)
    r.add_argument("--data", type=Path, default=None, metavar="DIR",
                   help="shared data root (default: $FLOCKMAP_DATA or ../shared/data)")
    r.add_argument("--out", type=Path, required=True, metavar="DIR")
    r.add_argument("--no-progress", action="store_true")
    r.set_defaults(func=run_registration_bench, results_folder=True)
    g = sub.add_parser("pose-graph", help="optimise a 2,000-keyframe, 100-loop gtsam graph (LM), median of 3")
    g.add_argument("--keyframes", type=int, default=2000)
    g.add_argument("--loops", type=int, default=100)
    g.add_argument("--seed", type=seed, default=0)
    g.add_argument("--out", type=Path, default=None, metavar="DIR", help="also write pose_graph.json here")
    g.set_defaults(func=run_pose_graph_bench, results_folder=True)
    d = sub.add_parser("rgbd", help="flockmap's ORB RGB-D odometry beside Open3D's on ICL-NUIM frames")
    d.add_argument("--data", type=Path, default=None, metavar="DIR",
                   help="the ICL-NUIM folder (default: <shared data>/icl_nuim_livingroom1_clean_micro)")
    d.add_argument("--out", type=Path, required=True, metavar="DIR")
    d.add_argument("--frames", type=int_at_least(1), default=None, help="only the first N frames")
    d.add_argument("--refinements", default="joint",
                   help="comma-separated flockmap refinements to run (joint, icp, pnp-lm, none, o3d-rgbd, o3d-icp); "
                        "the first is the one compared with Open3D")
    d.add_argument("--no-progress", action="store_true")
    d.set_defaults(func=run_rgbd_bench, results_folder=True)
    w = sub.add_parser("sweep", help="a 6-task sweep on 1 and 2 workers (local, Dask), resume, per-task overhead")
    w.add_argument("--frames", type=int_at_least(40), default=150, help="scans per simulated world (default 150)")
    w.add_argument("--repeats", type=int_at_least(1, 20), default=2, help="sweeps per worker count (default 2)")
    w.add_argument("--noops", type=int_at_least(1), default=500, help="no-op tasks for the overhead (default 500)")
    w.add_argument("--out", type=Path, required=True, metavar="DIR")
    w.set_defaults(func=run_sweep_bench, results_folder=True)
    li = sub.add_parser("lidar", help="flockmap's LiDAR system beside kiss-icp: frames/s (warmed up, median of repeats), ATE, RPE")
    li.add_argument("data", type=Path, help="a LiDAR dataset (any format `flockmap run` reads)")
    li.add_argument("--format", default="auto", help="dataset format (default: auto)")
    li.add_argument("--config", type=Path, default=None, help="YAML merged over the defaults")
    li.add_argument("--reference", type=Path, default=None, help="a reference trajectory when the data has no ground truth")
    li.add_argument("--frames", type=int_at_least(3), default=None, help="only the first N frames")
    li.add_argument("--repeats", type=int_at_least(1), default=3)
    li.add_argument("--warmup", type=int_at_least(2), default=20, help="frames of each system's warm-up run")
    li.add_argument("--out", type=Path, required=True, metavar="DIR")
    li.set_defaults(func=run_lidar_bench, results_folder=True)
    pl = sub.add_parser("planning", help="the corridor A* beside the full-grid A* on saved occupancy grids: time per query, path lengths")
    pl.add_argument("maps", type=Path, nargs="+", metavar="MAP.yaml", help="occupancy grids in ROS map_server format")
    pl.add_argument("--pairs", type=Path, required=True, metavar="FILE",
                    help="start/goal pairs: 'start_x start_y goal_x goal_y' lines, or an experiment table1 table1.json")
    pl.add_argument("--size", type=int, default=None, help="with a table1.json: the world size whose pairs to use (default: the largest)")
    pl.add_argument("--repeats", type=int_at_least(1), default=5, help="timed runs per search and pair (default 5)")
    pl.add_argument("--config", type=Path, default=None, metavar="C.yaml",
                    help="config merged over the defaults (its occupancy section: robot radius, unknown cells, goal tolerance)")
    pl.add_argument("--out", type=Path, required=True, metavar="DIR")
    pl.set_defaults(func=run_planning_bench, results_folder=True)


def run_planning_bench(args: argparse.Namespace) -> int:
    from flockmap.bench.planning import bench_planning, bench_table, read_pairs
    from flockmap.config import load_config
    from flockmap.export.occupancy import occupancy_params
    from flockmap.io.atomic import atomic_write_json, atomic_write_text

    cfg = load_config(args.config)
    pairs = read_pairs(args.pairs, args.size)
    result = bench_planning(args.maps, pairs, occupancy_params(cfg), args.repeats)
    args.out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(args.out / "bench_planning.json", result)
    table = bench_table(result)
    atomic_write_text(args.out / "bench_planning.md", table + "\n")
    print(table)
    return 0


def run_sweep_bench(args: argparse.Namespace) -> int:
    from flockmap.sweep.bench import bench_markdown, bench_sweep

    print(bench_markdown(bench_sweep(args.out, args.frames, args.repeats, args.noops)), end="")
    return 0


def run_lidar_bench(args: argparse.Namespace) -> int:
    from flockmap.bench.lidar import bench_lidar, bench_table
    from flockmap.config import load_config
    from flockmap.datasets.registry import open_dataset
    from flockmap.io.atomic import atomic_write_json, atomic_write_text
    from flockmap.io.trajectory import read_trajectory

    cfg = load_config(args.config, overrides={"dataset": {"format": args.format}}, overrides_source="--format")
    reference = read_trajectory(args.reference) if args.reference is not None else None
    result = bench_lidar(open_dataset(args.data, cfg.dataset), cfg, args.frames, args.repeats, args.warmup, reference)
    args.out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(args.out / "bench_lidar.json", result)
    atomic_write_text(args.out / "bench_lidar.md", bench_table(result) + "\n")
    print(bench_table(result))
    return 0


def run_pose_graph_bench(args: argparse.Namespace) -> int:
    import json

    from flockmap.bench.pose_graph import bench_pose_graph
    from flockmap.errors import DatasetError
    from flockmap.io.atomic import atomic_write_json

    if args.keyframes < 2 or args.loops < 0:
        raise DatasetError(f"need --keyframes >= 2 and --loops >= 0, got {args.keyframes} and {args.loops}")
    result = bench_pose_graph(args.keyframes, args.loops, args.seed)
    if args.out is not None:
        atomic_write_json(args.out / "pose_graph.json", result)
    print(json.dumps(result, indent=2))
    return 0


def run_registration_bench(args: argparse.Namespace) -> int:
    from flockmap.bench.registration import bench_markdown, run_bench
    from flockmap.datasets.paths import shared_data_root
    from flockmap.errors import DatasetError
    from flockmap.io.atomic import atomic_write_json, atomic_write_text

    if args.trials < 1:
        raise DatasetError(f"--trials must be >= 1, got {args.trials}")
    root = args.data or shared_data_root()
    if root is None or not (root / "registration_pairs").is_dir():
        raise DatasetError(f"{root or '../shared/data'}: no registration_pairs folder (set --data or FLOCKMAP_DATA)")
    markdown = bench_markdown
    if args.indoor:
        from flockmap.bench.indoor_registration import bench_markdown as markdown, run_indoor_bench

        bench = run_indoor_bench(root, trials=args.trials, seed=args.seed, progress=not args.no_progress)
    else:
        bench = run_bench(root, trials=args.trials, seed=args.seed, progress=not args.no_progress)
    args.out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(args.out / "bench.json", bench)
    md = markdown(bench)
    atomic_write_text(args.out / "bench.md", md)
    print(md, end="")
    return 0


def run_rgbd_bench(args: argparse.Namespace) -> int:
    from flockmap.bench.rgbd import DATASET, bench_markdown, bench_table, run_bench
    from flockmap.bench.vo_refinements import REFINEMENTS
    from flockmap.datasets.paths import shared_data_root
    from flockmap.errors import DatasetError
    from flockmap.io.atomic import atomic_write_json, atomic_write_text

    refinements = tuple(r.strip() for r in args.refinements.split(",") if r.strip())
    bad = [r for r in refinements if r not in REFINEMENTS]
    if bad or not refinements:
        raise DatasetError(f"unknown refinement(s) {', '.join(bad) or '(none given)'} (choose {', '.join(REFINEMENTS)})")
    root = args.data
    if root is None:
        shared = shared_data_root()
        if shared is None:
            raise DatasetError(f"no shared data found: pass --data DIR or set FLOCKMAP_DATA (looked for {DATASET})")
        root = shared / DATASET
    if not root.is_dir():
        raise DatasetError(f"{root}: no such folder")
    args.out.mkdir(parents=True, exist_ok=True)
    bench = run_bench(root, args.frames, refinements, progress=not args.no_progress, out=args.out)
    atomic_write_json(args.out / "bench_rgbd.json", bench)
    atomic_write_text(args.out / "bench_rgbd.md", bench_markdown(bench))
    print(bench_table(bench))
    print(f"wrote {args.out / 'bench_rgbd.json'} and {args.out / 'bench_rgbd.md'}")
    return 0
