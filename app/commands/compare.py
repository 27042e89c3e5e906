"""``flockmap compare DATA --out DIR``: flockmap and kiss-icp on the same frames, side by side."""

from __future__ import annotations

import argparse
from pathlib import Path

from flockmap.commands.common import add_dataset_args, add_progress_arg, config_from_args


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("compare", help="flockmap vs kiss-icp: ATE, RPE, fps, in one process",
                              description=__doc__.splitlines()[0])
    add_dataset_args(p)
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="results folder")
    p.add_argument("--reference", type=Path, default=None, metavar="FILE",
                   help="trajectory (TUM, KITTI or .log) to measure both systems against when the data has no ground truth")
    add_progress_arg(p)
    p.set_defaults(func=run, results_folder=True)


def run(args: argparse.Namespace) -> int:
    from flockmap.experiments.compare import compare, compare_markdown

    summary = compare(args.data, config_from_args(args), args.out, progress=not args.no_progress,
                      reference=args.reference)
    print(compare_markdown(summary), end="")
    return 0
