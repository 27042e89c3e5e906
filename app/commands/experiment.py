"""``flockmap experiment NAME --out DIR``: the paper's experiments, reproduced by command."""

from __future__ import annotations

import argparse
from pathlib import Path

from flockmap.commands.common import add_dataset_source_args, config_from_args, int_at_least, positive_float, seed


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("experiment", help="reproduce the paper's experiments (fig3, fig8, table1, adaptive-noise, imu-fusion, dynamic), fault experiments (faults), deskewing (deskew) and the real-IMU fusion (real-imu)",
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
        add_dataset_source_args(ad)
        ad.set_defaults(func=run_ablation_command, results_folder=True)
    fa = sub.add_parser("faults", help="sensor faults (IMU bursts, gyro bias step, lost frames, jitter, a frozen "
                                       "frame): each one's ATE against the clean run's")
    fa.add_argument("data", type=Path, metavar="DATA", help="dataset folder with ground truth (and an IMU)")
    fa.add_argument("--out", type=Path, required=True, metavar="DIR")
    fa.add_argument("--config", type=Path, help="YAML merged over the defaults")
    fa.add_argument("--format", default=None, help="dataset format (default: config, auto)")
    fa.add_argument("--frames", type=int_at_least(2), default=None, help="stop after this many frames")
    fa.add_argument("--seed", type=seed, default=0)
    add_dataset_source_args(fa)
    fa.set_defaults(func=run_faults_command, results_folder=True)
    dk = sub.add_parser("deskew", help="flockmap without, with constant-velocity and with IMU deskewing, and kiss-icp "
                                       "without and with the per-point times, on data that has them")
    dk.add_argument("data", type=Path, metavar="DATA", help="dataset with per-point times and ground truth "
                    "(flockmap simulate --motion-distortion)")
    dk.add_argument("--out", type=Path, required=True, metavar="DIR")
    dk.add_argument("--config", type=Path, help="YAML merged over the defaults")
    dk.add_argument("--format", default=None, help="dataset format (default: config, auto)")
    dk.add_argument("--frames", type=int_at_least(2), default=None, help="stop after this many frames")
    add_dataset_source_args(dk)
    dk.set_defaults(func=run_deskew_command, results_folder=True)
    ri = sub.add_parser("real-imu", help="the EKF fusing a real IMU (EuRoC csv) with noisy ground-truth poses: RPE "
                                         "of the measurements and of the fused poses, the bias estimates over time")
    ri.add_argument("--imu", type=Path, required=True, metavar="IMU.csv", help="EuRoC-layout IMU csv (a sensor.yaml "
                    "beside it gives T_body_imu and the noise densities)")
    ri.add_argument("--groundtruth", type=Path, required=True, metavar="GT",
                    help="T_world_body as TUM or EuRoC state_groundtruth csv (its biases are compared with ours)")
    ri.add_argument("--pose-rate", type=positive_float, default=10.0, metavar="HZ", help="measurements per second")
    ri.add_argument("--pose-noise", type=positive_float, default=0.03, metavar="M", help="position noise sigma per axis")
    ri.add_argument("--rot-noise-deg", type=positive_float, default=1.0, metavar="DEG",
                    help="orientation noise sigma per axis")
    ri.add_argument("--seed", type=seed, default=0)
    ri.add_argument("--start", type=float, default=0.0, metavar="S", help="skip this many seconds of the ground truth")
    ri.add_argument("--duration", type=positive_float, default=None, metavar="S", help="use only this many seconds")
    ri.add_argument("--config", type=Path, help="YAML merged over the defaults (the ekf section)")
    ri.add_argument("--out", type=Path, required=True, metavar="DIR")
    ri.set_defaults(func=run_real_imu_command, results_folder=True)
    dy = sub.add_parser("dynamic", help="moving cars and pedestrians: flockmap's and kiss-icp's ATE/RPE, the map's "
                                        "ghosts and precision at each fraction of moving returns")
    dy.add_argument("--fractions", type=_fractions, default=[0.0, 0.1, 0.3], metavar="F,F,...",
                    help="fractions of the LiDAR returns on moving objects (default: 0,0.1,0.3)")
    dy.add_argument("--out", type=Path, required=True, metavar="DIR")
    dy.add_argument("--size", type=int, choices=[50, 100, 150], default=50, help="world side in metres (default: 50)")
    dy.add_argument("--seed", type=seed, default=0)
    dy.add_argument("--config", type=Path, help="YAML merged over the defaults")
    dy.add_argument("--frames", type=int_at_least(3), default=None, help="simulate only this many scans")
    dy.add_argument("--oracle", action="store_true",
                    help="also run flockmap on the scans with every labelled moving return deleted (row "
                         "flockmap-oracle): the bound on what moving-point segmentation can give")
    dy.set_defaults(func=run_dynamic_command, results_folder=True)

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

    t1 = sub.add_parser("table1", help="Table I and Fig. 7: A* on occupancy grids of maps of the 50, 100 and 150 m worlds")
    t1.add_argument("--out", type=Path, required=True, metavar="DIR")
    t1.add_argument("--sizes", default="50,100,150", metavar="S,S,...", help="world sizes (default 50,100,150)")
    t1.add_argument("--seed", type=seed, default=0, help="world and start/goal seed")
    t1.add_argument("--pairs", type=int_at_least(1, 50), default=3, help="start/goal pairs per size")
    t1.add_argument("--repeats", type=int_at_least(1, 100), default=5, help="timed repeats per query")
    t1.add_argument("--frames", type=int_at_least(20), default=None, help="simulate only this many scans per world")
    t1.add_argument("--config", type=Path, help="YAML merged over the defaults")
    t1.add_argument("--no-progress", action="store_true", help="no progress bars")
    t1.set_defaults(func=run_table1_command, results_folder=True)


def _fractions(text: str) -> list[float]:
    try:
        values = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a comma-separated list of numbers: {text!r}") from None
    if not values or any(not 0.0 <= v <= 0.5 for v in values):
        raise argparse.ArgumentTypeError(f"fractions must lie within [0, 0.5], got {text!r}")
    return values


def _fmt(v, spec: str, unit: str = "") -> str:
    """``v`` formatted with ``spec`` and ``unit``, or ``n/a`` when it is None (not computable)."""
    return "n/a" if v is None else f"{v:{spec}}{unit}"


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
    r = run_table1(args.out, cfg, sizes=_sizes(args.sizes), seed=args.seed, pairs=args.pairs, repeats=args.repeats,
                   max_frames=args.frames, progress=not args.no_progress)
    paper = {v["stand_in"]: (k, v) for k, v in r["paper"]["systems"].items()}
    for row in r["rows"]:
        length = _fmt(row["path_length_m"], ".2f", " m")
        t = _fmt(row["planning_time_s"], ".3f", " s")
        excess = _fmt(row["length_excess_pct"], "+.2f", "%")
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
    from flockmap.experiments.ablation import run_ablation

    cfg = config_from_args(args)
    s = run_ablation(args.experiment, args.data, cfg, args.out, max_frames=args.frames,
                     progress=not getattr(args, "quiet", False))
    key = s["switch"].split(".")[1]
    for r in s["runs"]:
        ate = _fmt(r["ate_m"], ".4f", " m")
        rpe = _fmt(r["rpe_trans_m"], ".4f", " m")
        nis = _fmt(r["nis_median"], ".2f")
        print(f"{s['label']} {'on ' if r[key] else 'off'}: ATE {ate}, RPE {rpe}, NIS median {nis}, {r['fps']:.1f} fps")
    if "rpe_ratio_on_off" in s:
        print(f"RPE on / off: {s['rpe_ratio_on_off']:.3f} -> {args.out}")
    return 0


def run_faults_command(args: argparse.Namespace) -> int:
    from flockmap.experiments.faults import run_faults

    cfg = config_from_args(args)
    s = run_faults(args.data, cfg, args.out, seed=args.seed, max_frames=args.frames,
                   progress=not getattr(args, "quiet", False))
    clean = s["clean"]["ate_rmse_m"]
    print(f"clean run: ATE {_fmt(clean, '.4f', ' m')}")
    for r in s["faults"]:
        ate = _fmt(r["ate_rmse_m"], ".4f", " m")
        growth = _fmt(r["growth"], ".2f", "x")
        print(f"{r['name']:<22} ATE {ate}  growth {growth}")
    print(f"-> {args.out}")
    return 0


def run_real_imu_command(args: argparse.Namespace) -> int:
    from flockmap.config import load_config
    from flockmap.experiments.real_imu import run_real_imu

    s = run_real_imu(args.imu, args.groundtruth, load_config(args.config), args.out, pose_rate_hz=args.pose_rate,
                     pose_noise_m=args.pose_noise, rot_noise_deg=args.rot_noise_deg, seed=args.seed,
                     start_s=args.start, duration_s=args.duration)
    t, r = s["rpe_trans_rmse_m"], s["rpe_rot_rmse_deg"]
    print(f"{s['updates']} pose updates over {s['duration_s']:.1f} s: RPE {1000 * t['measurements']:.1f} mm / "
          f"{r['measurements']:.2f} deg (measurements) -> {1000 * t['fused']:.1f} mm / {r['fused']:.3f} deg (fused, "
          f"{t['fused'] / t['measurements']:.2f}x); NIS median {s['nis_median']:.2f}")
    bg = ", ".join(f"{v:+.5f}" for v in s["gyro_bias_rad_s"])
    ba = ", ".join(f"{v:+.4f}" for v in s["accel_bias_m_s2"])
    print(f"gyro bias [{bg}] rad/s ({'converged' if s['gyro_bias_converged'] else 'NOT converged'}: "
          f"{s['gyro_bias_last_half_spread_rad_s']:.4f} rad/s over the last half); accel bias [{ba}] m/s^2")
    if s["euroc_bias"] is not None:
        e = s["euroc_bias"]
        print("EuRoC's estimate: gyro [" + ", ".join(f"{v:+.5f}" for v in e["gyro_bias_rad_s"]) + "] rad/s, accel ["
              + ", ".join(f"{v:+.4f}" for v in e["accel_bias_m_s2"]) + "] m/s^2")
    else:
        print("(the ground truth has no bias columns: only EuRoC's state_groundtruth csv has them)")
    print(f"-> {args.out}")
    return 0


def run_deskew_command(args: argparse.Namespace) -> int:
    from flockmap.experiments.deskew import run_deskew

    cfg = config_from_args(args)
    s = run_deskew(args.data, cfg, args.out, max_frames=args.frames, progress=not getattr(args, "quiet", False))
    for r in s["runs"]:
        ate = _fmt(r["ate_rmse_m"], ".4f", " m")
        rpe = _fmt(r["rpe_trans_rmse_m"], ".4f", " m")
        print(f"{r['system']:<9} deskew {r['deskew']:<18} ATE {ate}, RPE {rpe}, {r['fps'] or float('nan'):.1f} fps")
    print(f"-> {args.out}")
    return 0


def run_dynamic_command(args: argparse.Namespace) -> int:
    from flockmap.config import load_config
    from flockmap.experiments.dynamic import run_dynamic

    cfg = load_config(args.config)
    s = run_dynamic(args.fractions, cfg, args.out, size=args.size, seed=args.seed, max_frames=args.frames,
                    progress=not getattr(args, "quiet", False), oracle=args.oracle)

    def m(v):
        return _fmt(v, ".4f", " m")

    def x(v):
        return _fmt(v, ".2f", "x")

    def pct(v):
        return _fmt(None if v is None else 100 * v, ".1f", "%")

    for r in s["rows"]:
        line = (f"F={r['fraction_target']:<4g} (measured {100 * r['fraction_measured']:.1f}%) {r['system']:<15} "
                f"ATE {m(r['ate_rmse_m'])} ({x(r['ate_growth'])}; vertical {m(r['ate_vertical_rmse_m'])})  "
                f"RPE {m(r['rpe_trans_rmse_m'])}")
        if r["system"] == "flockmap":
            line += (f"  ghosts {pct(r.get('ghost_fraction'))}  precision {pct(r.get('map_precision'))} "
                     f"(no removal {pct(r.get('map_precision_no_removal'))})")
        print(line)
    print(f"targets at 30%: ATE growth <= 1.5x, ghosts <= 5%; paper: {s['paper']['claim']} -> {args.out}")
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
        fmt = lambda x: _fmt(x, ".1f", "%")  # noqa: E731
        print(f"  reduction vs kiss-icp: ATE {fmt(s['ate_reduction_pct'])}, RPE {fmt(s['rpe_reduction_pct'])} "
              f"(paper 32.7% / 33.3%); vs the best baseline: ATE {fmt(s['ate_reduction_vs_best_pct'])} "
              f"({s['best_baseline']}), RPE {fmt(s['rpe_reduction_vs_best_pct'])} ({s['best_baseline_rpe']})")
    print(f"-> {args.out}")
    return 0
