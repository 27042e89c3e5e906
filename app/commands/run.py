"""``flockmap run DATA --out DIR``: odometry + fusion + map on one dataset."""

from __future__ import annotations

import argparse
from pathlib import Path

from flockmap.commands.common import add_dataset_args, add_progress_arg, config_from_args


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("run", help="map a dataset: EKF-fused odometry (LiDAR scan-to-map or RGB-D ORB), loop closure, map, report",
                              description=__doc__.splitlines()[0])
    add_dataset_args(p)
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="results folder")
    p.add_argument("--no-snapshot", action="store_true", help="skip rendering snapshot.png")
    add_progress_arg(p)
    p.set_defaults(func=run, results_folder=True)


def run(args: argparse.Namespace) -> int:
    from flockmap.datasets.registry import open_dataset
    from flockmap.pipeline import run_dataset, write_run

    cfg = config_from_args(args)
    dataset = open_dataset(args.data, cfg.dataset)
    result = run_dataset(dataset, cfg, progress=not args.no_progress)
    report = write_run(args.out, result, cfg, dataset.info.name, snapshot=not args.no_snapshot)
    line = f"{report['frames']} frames at {report['fps']:.1f} fps, map {report['map']['points']} points"
    if "mesh" in report:
        line += f", mesh {report['mesh']['triangles']} triangles"
    if "ate" in report:
        line += f", ATE {report['ate']['rmse']:.3f} m, RPE {report['rpe']['trans_rmse']:.4f} m"
    elif "ate_unavailable" in report:
        line += f", no ATE ({report['ate_unavailable']})"
    print(f"{line} -> {args.out}")
    return 0
