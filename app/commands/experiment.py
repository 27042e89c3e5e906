"""``flockmap experiment NAME --out DIR``: the paper's experiments, reproduced by command."""

from __future__ import annotations

import argparse
from pathlib import Path

from flockmap.commands.common import int_at_least, seed


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("experiment", help="reproduce the paper's experiments (fig3, adaptive-noise, imu-fusion, dynamic) and fault experiments (faults)",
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
    dy = sub.add_parser("dynamic", help="moving cars and pedestrians: flockmap's and kiss-icp's ATE/RPE, the map's "
                                        "ghosts and precision at each fraction of moving returns")
    dy.add_argument("--fractions", type=_fractions, default=[0.0, 0.1, 0.3], metavar="F,F,...",
                    help="fractions of the LiDAR returns on moving objects (default: 0,0.1,0.3)")
    dy.add_argument("--out", type=Path, required=True, metavar="DIR")
    dy.add_argument("--size", type=int, choices=[50, 100, 150], default=50, help="world side in metres (default: 50)")
    dy.add_argument("--seed", type=seed, default=0)
    dy.add_argument("--config", type=Path, help="YAML merged over the defaults")
    dy.add_argument("--frames", type=int_at_least(3), default=None, help="simulate only this many scans")
    dy.set_defaults(func=run_dynamic_command, results_folder=True)


def _fractions(text: str) -> list[float]:
    try:
        values = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a comma-separated list of numbers: {text!r}") from None
    if not values or any(not 0.0 <= v <= 0.5 for v in values):
        raise argparse.ArgumentTypeError(f"fractions must lie within [0, 0.5], got {text!r}")
    return values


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


def run_dynamic_command(args: argparse.Namespace) -> int:
    from flockmap.config import load_config
    from flockmap.experiments.dynamic import run_dynamic

    cfg = load_config(args.config)
    s = run_dynamic(args.fractions, cfg, args.out, size=args.size, seed=args.seed, max_frames=args.frames,
                    progress=not getattr(args, "quiet", False))

    def m(v):
        return "n/a" if v is None else f"{v:.4f} m"

    def x(v):
        return "n/a" if v is None else f"{v:.2f}x"

    def pct(v):
        return "n/a" if v is None else f"{100 * v:.1f}%"

    for r in s["rows"]:
        line = (f"F={r['fraction_target']:<4g} (measured {100 * r['fraction_measured']:.1f}%) {r['system']:<9} "
                f"ATE {m(r['ate_rmse_m'])} ({x(r['ate_growth'])})  RPE {m(r['rpe_trans_rmse_m'])}")
        if r["system"] == "flockmap":
            line += (f"  ghosts {pct(r.get('ghost_fraction'))}  precision {pct(r.get('map_precision'))} "
                     f"(no removal {pct(r.get('map_precision_no_removal'))})")
        print(line)
    print(f"targets at 30%: ATE growth <= 1.5x, ghosts <= 5%; paper: {s['paper']['claim']} -> {args.out}")
    return 0
