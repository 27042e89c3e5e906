"""``flockmap evaluate GT EST``: ATE/RPE of an estimated trajectory against a reference.

Numbers match ``evo_ape``/``evo_rpe`` (``--align se3`` is evo's ``-a``, ``sim3`` its ``-as``).
Defaults for ``--delta`` and ``--max-time-diff`` come from the ``evaluation`` section of the
config defaults (``assets/default.yaml``).
"""

from __future__ import annotations

import argparse
import json

from flockmap.config import load_config
from flockmap.errors import EvaluationError
from flockmap.evaluation.metrics import ALIGNMENTS, DELTA_UNITS, DegenerateAlignmentError, EvalResult, evaluate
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
    p.add_argument("--delta", type=float, default=None,
                   help="RPE step: associated frames, or metres with --delta-unit m (default: evaluation.rpe_delta, 1)")
    p.add_argument("--delta-unit", choices=DELTA_UNITS, default="f",
                   help="unit of --delta, as evo's --delta_unit: f frames, m metres of the estimate's path (default: f)")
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
        f"RPE trans rmse   {result.rpe_trans_rmse:.6f} m    (delta {_delta(result)}) over {result.rpe_trans_errors.size} pairs",
        f"RPE rot rmse     {result.rpe_rot_rmse_deg:.6f} deg",
    ]
    d = result.drift
    if d is not None:
        rows.append(f"KITTI drift      {d.trans_pct:.4f} %, {d.rot_deg_per_100m:.4f} deg/100 m    "
                    f"({d.segments} segments of {', '.join(f'{x:g}' for x in d.lengths_m)} m)")
    else:
        rows.append("KITTI drift      - (the reference path is shorter than 100 m)")
    return "\n".join(rows)


def _delta(result: EvalResult) -> str:
    return f"{result.delta} frames" if result.delta_unit == "f" else f"{result.delta:g} m"


def run(args: argparse.Namespace) -> int:
    defaults = load_config().evaluation
    delta = defaults.rpe_delta if args.delta is None else args.delta
    if args.delta_unit == "f":
        if not float(delta).is_integer():
            raise EvaluationError(f"--delta {delta:g}: a delta in frames must be a whole number (or pass --delta-unit m)")
        delta = int(delta)
    max_time_diff = defaults.max_time_diff if args.max_time_diff is None else args.max_time_diff
    ref = read_trajectory(args.gt, args.format)
    est = read_trajectory(args.est, args.format)
    try:
        result = evaluate(ref, est, align=args.align, delta=delta, max_time_diff=max_time_diff, delta_unit=args.delta_unit)
    except DegenerateAlignmentError as exc:
        raise DegenerateAlignmentError(f"{exc}; use --align none") from None
    if args.json:
        out = result.to_json()
        out["rpe"].update(delta_unit=result.delta_unit, pairs=int(result.rpe_trans_errors.size))
        print(json.dumps(out, indent=2))
    else:
        print(format_table(result))
    return 0
