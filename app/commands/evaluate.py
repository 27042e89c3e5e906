"""``flockmap evaluate GT EST``: ATE/RPE of an estimated trajectory against a reference.

Numbers match ``evo_ape``/``evo_rpe`` (``--align se3`` is evo's ``-a``, ``sim3`` its ``-as``).
Defaults for ``--delta`` and ``--max-time-diff`` come from the ``evaluation`` section of the
config defaults (``assets/default.yaml``).
"""

from __future__ import annotations

import argparse
import json

from flockmap.config import load_config
from flockmap.evaluation.metrics import ALIGNMENTS, DegenerateAlignmentError, EvalResult, evaluate
from flockmap.io.trajectory import FORMATS, read_trajectory


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "evaluate",
        help="ATE/RPE of an estimated trajectory against ground truth (evo-compatible)",
        description=__doc__.splitlines()[0],
    )
    p.add_argument("gt", metavar="GT", help="reference trajectory file (TUM, KITTI or .log)")
    p.add_argument("est", metavar="EST", help="estimated trajectory file (TUM, KITTI or .log)")
    p.add_argument("--format", choices=("auto", *FORMATS), default="auto",
                   help="file format (default: auto: .log by extension, else by column count)")
    p.add_argument("--align", choices=ALIGNMENTS, default="se3",
                   help="alignment of EST onto GT before computing errors (default: se3)")
    p.add_argument("--delta", type=int, default=None,
                   help="RPE step in associated frames (default: evaluation.rpe_delta, 1)")
    p.add_argument("--max-time-diff", type=float, default=None,
                   help="TUM association window in seconds (default: evaluation.max_time_diff, 0.01)")
    p.add_argument("--json", action="store_true", help="print only the result as JSON on stdout")
    p.set_defaults(func=run)
    return p


def format_table(result: EvalResult) -> str:
    """A short human-readable summary of ``result``."""
    ate = result.ate
    scale = f", scale {result.scale:.6f}" if result.align == "sim3" else ""
    rows = [
        f"pairs            {result.pairs}  (align {result.align}{scale})",
        f"ATE rmse         {ate.rmse:.6f} m",
        f"ATE mean         {ate.mean:.6f} m",
        f"ATE median       {ate.median:.6f} m",
        f"ATE max          {ate.max:.6f} m",
        f"RPE trans rmse   {result.rpe_trans_rmse:.6f} m    (delta {result.delta} frames)",
        f"RPE rot rmse     {result.rpe_rot_rmse_deg:.6f} deg",
    ]
    return "\n".join(rows)


def run(args: argparse.Namespace) -> int:
    defaults = load_config().evaluation
    delta = defaults.rpe_delta if args.delta is None else args.delta
    max_time_diff = defaults.max_time_diff if args.max_time_diff is None else args.max_time_diff
    ref = read_trajectory(args.gt, args.format)
    est = read_trajectory(args.est, args.format)
    try:
        result = evaluate(ref, est, align=args.align, delta=delta, max_time_diff=max_time_diff)
    except DegenerateAlignmentError as exc:
        raise DegenerateAlignmentError(f"{exc}; use --align none") from None
    print(json.dumps(result.to_json(), indent=2) if args.json else format_table(result))
    return 0
