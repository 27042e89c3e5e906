"""``flockmap experiment NAME --out DIR``: the paper's experiments, reproduced by command."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("experiment", help="reproduce the paper's experiments (fig3, adaptive-noise)",
                              description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="experiment", required=True, metavar="NAME")
    f3 = sub.add_parser("fig3", help="Fig. 3: PSO registration of a displaced cloud and its MSE curve")
    f3.add_argument("--out", type=Path, required=True, metavar="DIR")
    f3.add_argument("--seed", type=int, default=0)
    f3.add_argument("--data", type=Path, default=None, metavar="DIR",
                    help="shared data root (default: $FLOCKMAP_DATA or ../shared/data); a generated shape without it")
    f3.set_defaults(func=run_fig3_command)
    ad = sub.add_parser("adaptive-noise", help="the EKF's adaptive R off and on, on the same data in one run")
    ad.add_argument("data", type=Path, metavar="DATA", help="dataset folder (with ground truth for ATE/RPE)")
    ad.add_argument("--out", type=Path, required=True, metavar="DIR")
    ad.add_argument("--config", type=Path, help="YAML merged over the defaults")
    ad.add_argument("--format", default=None, help="dataset format (default: config, auto)")
    ad.add_argument("--frames", type=int, default=None, help="stop after this many frames")
    ad.set_defaults(func=run_adaptive_command)


def run_fig3_command(args: argparse.Namespace) -> int:
    from app.data_paths import shared_data_root
    from app.experiments.fig3 import plot_fig3, run_fig3
    from app.io_utils import atomic_write_json

    res = run_fig3(args.data or shared_data_root(), seed=args.seed)
    summary = res.summary()
    args.out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(args.out / "fig3.json", summary)
    plot_fig3(res, args.out / "fig3.png")
    print(f"Fig. 3 on the {summary['shape']}: MSE {100 * summary['mse_drop_at_iter5']:.1f}% below the initial "
          f"pose's by iteration 5 (paper: 98%), 99% of the way to its final value at iteration "
          f"{summary['converged_iteration']} (paper: ~10); final error {1000 * summary['final_translation_error_m']:.1f} mm, "
          f"{summary['final_rotation_error_deg']:.2f} deg; PSO {1000 * summary['runtime_s']:.0f} ms -> {args.out}")
    return 0


def run_adaptive_command(args: argparse.Namespace) -> int:
    from app.config import load_config
    from app.experiments.adaptive_noise import run_adaptive_noise

    overrides = {"dataset": {"format": args.format}} if args.format else None
    cfg = load_config(args.config, overrides)
    s = run_adaptive_noise(args.data, cfg, args.out, max_frames=args.frames,
                           progress=not getattr(args, "quiet", False))
    for r in s["runs"]:
        ate = "n/a" if r["ate_m"] is None else f"{r['ate_m']:.4f} m"
        rpe = "n/a" if r["rpe_trans_m"] is None else f"{r['rpe_trans_m']:.4f} m"
        print(f"adaptive R {'on ' if r['adaptive_r'] else 'off'}: ATE {ate}, RPE {rpe}, "
              f"NIS median {r['nis_median'] if r['nis_median'] is None else round(r['nis_median'], 2)}, {r['fps']:.1f} fps")
    print(f"-> {args.out}")
    return 0
