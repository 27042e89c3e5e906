"""``flockmap experiment NAME --out DIR``: the paper's experiments, reproduced by command."""

from __future__ import annotations

import argparse
from pathlib import Path

from flockmap.commands.common import int_at_least, seed


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("experiment", help="reproduce the paper's experiments (fig3, table1, adaptive-noise, imu-fusion) and fault experiments (faults)",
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
    t1 = sub.add_parser("table1", help="Table I and Fig. 7: A* on occupancy grids of maps of the 50, 100 and 150 m worlds")
    t1.add_argument("--out", type=Path, required=True, metavar="DIR")
    t1.add_argument("--sizes", type=_sizes, default=(50, 100, 150), metavar="S,S,...", help="world sizes (default 50,100,150)")
    t1.add_argument("--seed", type=seed, default=0, help="world and start/goal seed")
    t1.add_argument("--pairs", type=int_at_least(1, 50), default=3, help="start/goal pairs per size")
    t1.add_argument("--repeats", type=int_at_least(1, 100), default=5, help="timed repeats per query")
    t1.add_argument("--frames", type=int_at_least(20), default=None, help="simulate only this many scans per world")
    t1.add_argument("--config", type=Path, help="YAML merged over the defaults")
    t1.add_argument("--no-progress", action="store_true", help="no progress bars")
    t1.set_defaults(func=run_table1_command, results_folder=True)


def _sizes(text: str) -> tuple[int, ...]:
    try:
        sizes = tuple(int(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a comma-separated list of sizes: {text!r}") from None
    if not sizes or any(s not in (50, 100, 150) for s in sizes):
        raise argparse.ArgumentTypeError(f"sizes must be among 50, 100, 150, got {text!r}")
    return sizes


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


def run_table1_command(args: argparse.Namespace) -> int:
    from flockmap.config import load_config
    from flockmap.experiments.table1 import run_table1

    cfg = load_config(args.config)
    r = run_table1(args.out, cfg, sizes=args.sizes, seed=args.seed, pairs=args.pairs, repeats=args.repeats,
                   max_frames=args.frames, progress=not args.no_progress)
    paper = {v["stand_in"]: (k, v) for k, v in r["paper"]["systems"].items()}
    for row in r["rows"]:
        length = "n/a" if row["path_length_m"] is None else f"{row['path_length_m']:.2f} m"
        t = "n/a" if row["planning_time_s"] is None else f"{row['planning_time_s']:.3f} s"
        excess = "n/a" if row["length_excess_pct"] is None else f"{row['length_excess_pct']:+.2f}%"
        line = (f"{row['size_m']:>3} m {row['system']:<20} path {length:>9}  planning {t:>7}  "
                f"{'collision-free' if row['collision_free_in_world'] else 'COLLIDES/FAILS'} "
                f"({row['colliding_cells'] if row['colliding_cells'] is not None else 'n/a'} cells)  excess {excess}")
        if row["system"] in paper and row["size_m"] in r["paper"]["sizes"]:
            name, v = paper[row["system"]]
            k = r["paper"]["sizes"].index(row["size_m"])
            line += f"  [paper {name}: {v['path_length_m'][k]:.2f} m, {v['planning_time_s'][k]:.3f} s]"
        print(line)
    print(f"table1 in {r['runtime_s']:.0f} s -> {args.out}")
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
