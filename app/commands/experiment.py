"""``flockmap experiment NAME --out DIR``: the paper's experiments, reproduced by command."""

from __future__ import annotations

import argparse
from pathlib import Path

from flockmap.commands.common import int_at_least, seed


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("experiment", help="reproduce the paper's experiments (fig3, fig8, adaptive-noise, imu-fusion) and fault experiments (faults)",
                              description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="experiment", required=True, metavar="NAME")
    f3 = sub.add_parser("fig3", help="Fig. 3: PSO registration of a displaced cloud and its MSE curve")
    f3.add_argument("--out", type=Path, required=True, metavar="DIR")
    f3.add_argument("--seed", type=seed, default=0)
    f3.add_argument("--data", type=Path, default=None, metavar="DIR",
                    help="shared data root (default: $FLOCKMAP_DATA or ../shared/data); a generated shape without it")
    f3.set_defaults(func=run_fig3_command, results_folder=True)
    for name, text in (("adaptive-noise", "the EKF's adaptive R off and on, on the same data in one run"),
                       ("imu-fusion", "the odometry alone and fused with the IMU, on the same data in one run")):
        ad = sub.add_parser(name, help=text)
        ad.add_argument("data", type=Path, metavar="DATA", help="dataset folder (with ground truth for ATE/RPE)")
        ad.add_argument("--out", type=Path, required=True, metavar="DIR")
        ad.add_argument("--config", type=Path, help="YAML merged over the defaults")
        ad.add_argument("--format", default=None, help="dataset format (default: config, auto)")
        ad.add_argument("--frames", type=int_at_least(1), default=None, help="stop after this many frames")
        ad.set_defaults(func=run_ablation_command, results_folder=True)
    fa = sub.add_parser("faults", help="sensor faults (IMU bursts, gyro bias step, lost frames, jitter, a frozen "
                                       "frame): each one's ATE against the clean run's")
    fa.add_argument("data", type=Path, metavar="DATA", help="dataset folder with ground truth (and an IMU)")
    fa.add_argument("--out", type=Path, required=True, metavar="DIR")
    fa.add_argument("--config", type=Path, help="YAML merged over the defaults")
    fa.add_argument("--format", default=None, help="dataset format (default: config, auto)")
    fa.add_argument("--frames", type=int_at_least(2), default=None, help="stop after this many frames")
    fa.add_argument("--seed", type=seed, default=0)
    fa.set_defaults(func=run_faults_command, results_folder=True)
    f8 = sub.add_parser("fig8", help="Fig. 8: ATE and RPE of flockmap against kiss-icp and the other baselines "
                                     "(a dataset with ground truth, or --sizes 50,100,150 simulated worlds)")
    f8.add_argument("data", type=Path, nargs="?", default=None, metavar="DATA",
                    help="dataset folder with ground truth (without it: --sizes, simulated)")
    f8.add_argument("--out", type=Path, required=True, metavar="DIR")
    f8.add_argument("--sizes", default=None, metavar="50,100,150",
                    help="without DATA: simulate these seeded worlds (default 50,100,150), one figure each")
    f8.add_argument("--seed", type=seed, default=None, help="simulated worlds' seed (default: config simulator.seed)")
    f8.add_argument("--baselines", default=None, metavar="A,B",
                    help="baselines (default: kiss-icp, plus kiss-slam and gicp when installed)")
    f8.add_argument("--config", type=Path, help="YAML merged over the defaults")
    f8.add_argument("--format", default=None, help="dataset format (default: config, auto)")
    f8.add_argument("--frames", type=int_at_least(2), default=None,
                    help="with --sizes: simulate only this many scans per world (short runs)")
    f8.add_argument("--no-progress", action="store_true", help="no progress bars")
    f8.set_defaults(func=run_fig8_command, results_folder=True)


def run_fig3_command(args: argparse.Namespace) -> int:
    from flockmap.datasets.paths import shared_data_root
    from flockmap.experiments.fig3 import plot_fig3, run_fig3
    from flockmap.io.atomic import atomic_write_json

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


def run_ablation_command(args: argparse.Namespace) -> int:
    from flockmap.config import load_config
    from flockmap.experiments.ablation import run_ablation

    overrides = {"dataset": {"format": args.format}} if args.format else None
    cfg = load_config(args.config, overrides, overrides_source="command-line options")
    s = run_ablation(args.experiment, args.data, cfg, args.out, max_frames=args.frames,
                     progress=not getattr(args, "quiet", False))
    key = s["switch"].split(".")[1]
    for r in s["runs"]:
        ate = "n/a" if r["ate_m"] is None else f"{r['ate_m']:.4f} m"
        rpe = "n/a" if r["rpe_trans_m"] is None else f"{r['rpe_trans_m']:.4f} m"
        nis = "n/a" if r["nis_median"] is None else f"{r['nis_median']:.2f}"
        print(f"{s['label']} {'on ' if r[key] else 'off'}: ATE {ate}, RPE {rpe}, NIS median {nis}, {r['fps']:.1f} fps")
    if "rpe_ratio_on_off" in s:
        print(f"RPE on / off: {s['rpe_ratio_on_off']:.3f} -> {args.out}")
    return 0


def run_faults_command(args: argparse.Namespace) -> int:
    from flockmap.config import load_config
    from flockmap.experiments.faults import run_faults

    overrides = {"dataset": {"format": args.format}} if args.format else None
    cfg = load_config(args.config, overrides, overrides_source="command-line options")
    s = run_faults(args.data, cfg, args.out, seed=args.seed, max_frames=args.frames,
                   progress=not getattr(args, "quiet", False))
    clean = s["clean"]["ate_rmse_m"]
    print(f"clean run: ATE {'n/a' if clean is None else f'{clean:.4f} m'}")
    for r in s["faults"]:
        ate = "n/a" if r["ate_rmse_m"] is None else f"{r['ate_rmse_m']:.4f} m"
        growth = "n/a" if r["growth"] is None else f"{r['growth']:.2f}x"
        print(f"{r['name']:<22} ATE {ate}  growth {growth}")
    print(f"-> {args.out}")
    return 0


def _sizes(text: str) -> list[int]:
    from flockmap.errors import ConfigError

    try:
        sizes = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        sizes = []
    if not sizes or any(x not in (50, 100, 150) for x in sizes):
        raise ConfigError(f"--sizes: comma-separated world sizes out of 50, 100, 150, got {text!r}")
    return sizes


def run_fig8_command(args: argparse.Namespace) -> int:
    from flockmap.config import load_config
    from flockmap.errors import ConfigError
    from flockmap.experiments.fig8 import SIZES, run_fig8, run_fig8_sizes

    if args.data is not None and (args.sizes is not None or args.seed is not None or args.frames is not None):
        raise ConfigError("fig8: --sizes, --seed and --frames simulate worlds; give them or DATA, not both")
    overrides = {"dataset": {"format": args.format}} if args.format else None
    cfg = load_config(args.config, overrides, overrides_source="command-line options")
    progress = not (args.no_progress or getattr(args, "quiet", False))
    if args.data is not None:
        worlds = [run_fig8(args.data, cfg, args.out, baselines=args.baselines, progress=progress)]
    else:
        sizes = _sizes(args.sizes) if args.sizes is not None else list(SIZES)
        worlds = list(run_fig8_sizes(sizes, cfg, args.out, seed=args.seed, baselines=args.baselines,
                                     progress=progress, max_frames=args.frames)["worlds"].values())
    for s in worlds:
        f = s["systems"]["flockmap"]
        print(f"{s['dataset']}: flockmap ATE {f['ate_rmse_m']:.4f} m, RPE {f['rpe_trans_rmse_m']:.4f} m")
        for name in s["baselines"]:
            b = s["systems"][name]
            print(f"  {name:<10} ATE {b['ate_rmse_m']:.4f} m, RPE {b['rpe_trans_rmse_m']:.4f} m")
        fmt = lambda x: "n/a" if x is None else f"{x:.1f}%"  # noqa: E731
        print(f"  reduction vs kiss-icp: ATE {fmt(s['ate_reduction_pct'])}, RPE {fmt(s['rpe_reduction_pct'])} "
              f"(paper 32.7% / 33.3%); vs the best baseline: ATE {fmt(s['ate_reduction_vs_best_pct'])} "
              f"({s['best_baseline']}), RPE {fmt(s['rpe_reduction_vs_best_pct'])} ({s['best_baseline_rpe']})")
    print(f"-> {args.out}")
    return 0
