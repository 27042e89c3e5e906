"""``flockmap compare DATA --out DIR [--baselines kiss-icp,kiss-slam,gicp]``: flockmap, its LiDAR-only
ablation and the baselines on the same frames, side by side."""

from __future__ import annotations

import argparse
from pathlib import Path

from flockmap.commands.common import add_dataset_args, add_progress_arg, config_from_args


def add_parser(subparsers) -> None:
    from flockmap.baselines.registry import BASELINES, DEFAULT_BASELINES

    p = subparsers.add_parser("compare", help="flockmap vs kiss-icp (and other baselines): ATE, RPE, fps, in one process",
                              description=__doc__.splitlines()[0])
    add_dataset_args(p)
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="results folder")
    p.add_argument("--reference", type=Path, default=None, metavar="FILE",
                   help="trajectory (TUM, KITTI or .log) to measure both systems against when the data has no ground truth")
    p.add_argument("--baselines", default=",".join(DEFAULT_BASELINES), metavar="A,B",
                   help=f"comma-separated baselines to run (known: {', '.join(BASELINES)}; default: "
                        f"{','.join(DEFAULT_BASELINES)})")
    add_progress_arg(p)
    p.set_defaults(func=run, results_folder=True)


def run(args: argparse.Namespace) -> int:
    from flockmap.experiments.compare import compare, compare_markdown

    summary = compare(args.data, config_from_args(args), args.out, progress=not args.no_progress,
                      reference=args.reference, baselines=args.baselines)
    print(compare_markdown(summary), end="")
    return 0
