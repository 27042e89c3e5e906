"""``flockmap bench registration|pose-graph``: registration methods side by side; pose-graph speed."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("bench", help="benchmarks (registration, pose-graph)", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="bench", required=True, metavar="NAME")
    r = sub.add_parser("registration", help="ICP, RANSAC, FGR and PSO->ICP on the bunny, Redwood and LiDAR pairs")
    r.add_argument("--trials", type=int, default=30, help="trials per dataset and rotation bin (default 30)")
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--data", type=Path, default=None, metavar="DIR",
                   help="shared data root (default: $FLOCKMAP_DATA or ../shared/data)")
    r.add_argument("--out", type=Path, required=True, metavar="DIR")
    r.add_argument("--no-progress", action="store_true")
    r.set_defaults(func=run_registration_bench)
    g = sub.add_parser("pose-graph", help="optimise a 2,000-keyframe, 100-loop gtsam graph (LM), median of 3")
    g.add_argument("--keyframes", type=int, default=2000)
    g.add_argument("--loops", type=int, default=100)
    g.add_argument("--seed", type=int, default=0)
    g.add_argument("--out", type=Path, default=None, metavar="DIR", help="also write pose_graph.json here")
    g.set_defaults(func=run_pose_graph_bench)


def run_pose_graph_bench(args: argparse.Namespace) -> int:
    import json

    from app.bench_pose_graph import bench_pose_graph
    from app.errors import DatasetError
    from app.io_utils import atomic_write_json

    if args.keyframes < 2 or args.loops < 0:
        raise DatasetError(f"need --keyframes >= 2 and --loops >= 0, got {args.keyframes} and {args.loops}")
    result = bench_pose_graph(args.keyframes, args.loops, args.seed)
    if args.out is not None:
        atomic_write_json(args.out / "pose_graph.json", result)
    print(json.dumps(result, indent=2))
    return 0


def run_registration_bench(args: argparse.Namespace) -> int:
    from app.bench_registration import bench_markdown, run_bench
    from app.data_paths import shared_data_root
    from app.errors import DatasetError
    from app.io_utils import atomic_write_json, atomic_write_text

    if args.trials < 1:
        raise DatasetError(f"--trials must be >= 1, got {args.trials}")
    root = args.data or shared_data_root()
    if root is None or not (root / "registration_pairs").is_dir():
        raise DatasetError(f"{root or '../shared/data'}: no registration_pairs folder (set --data or FLOCKMAP_DATA)")
    bench = run_bench(root, trials=args.trials, seed=args.seed, progress=not args.no_progress)
    args.out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(args.out / "bench.json", bench)
    md = bench_markdown(bench)
    atomic_write_text(args.out / "bench.md", md)
    print(md, end="")
    return 0
