"""``flockmap tune DATA [DATA ...] --out DIR``: PSO over back-end and EKF parameters; writes tuned.yaml."""

from __future__ import annotations

import argparse
from pathlib import Path

from flockmap.commands.common import add_dataset_args, add_progress_arg, config_from_args, int_at_least, seed


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("tune", help="PSO tuning of loop-closure, pose-graph and EKF parameters",
                              description=__doc__.splitlines()[0])
    p.add_argument("data", metavar="DATA", type=Path, nargs="+",
                   help="dataset folder(s); with several, the mean cost over them is minimised")
    add_dataset_args(p, data=False)
    p.add_argument("--params", default=None,
                   help="comma list from loop_threshold,loop_info_scale,robust_kernel,ekf_q_scale,ekf_r_scale,"
                        "keyframe_dist,odom_sigma_scale,orb_nfeatures,orb_fast_threshold (default: the first six for LiDAR data; "
                        "ekf_q_scale,ekf_r_scale,orb_nfeatures,orb_fast_threshold for RGB-D data)")
    p.add_argument("--particles", type=int_at_least(2, 1000), default=8, help="swarm size, 2-1000 (default 8)")
    p.add_argument("--iterations", type=int_at_least(1, 1000), default=6, help="swarm iterations, 1-1000 (default 6)")
    p.add_argument("--workers", type=int_at_least(1, 64), default=2,
                   help="parallel pipeline runs (worker processes of the local pool or local Dask cluster, 1-64)")
    p.add_argument("--executor", choices=["local", "dask", "ray"], default="local",
                   help="local: a process pool (default); dask: each iteration's runs as tasks on a Dask cluster "
                        "(--address, or a local one of --workers processes); ray is not supported")
    p.add_argument("--address", default=None, metavar="ADDR", help="a running Dask scheduler, e.g. tcp://host:8786")
    p.add_argument("--retries", type=int_at_least(0, 100), default=2,
                   help="dask: times a run is redone after its worker died (default 2)")
    p.add_argument("--seed", type=seed, default=0)
    p.add_argument("--out", type=Path, required=True, metavar="DIR")
    add_progress_arg(p)
    p.set_defaults(func=run, results_folder=True)


def run(args: argparse.Namespace) -> int:
    from flockmap.config import build_config, dump_config
    from flockmap.io.atomic import atomic_write_figure, atomic_write_json
    from flockmap.datasets.registry import open_dataset
    from flockmap.pipeline import is_rgbd
    from flockmap.experiments.tune import DEFAULT_PARAMS, RGBD_DEFAULT_PARAMS, tune

    base = config_from_args(args)
    if args.params:
        names = tuple(n.strip() for n in args.params.split(","))
    else:  # the LiDAR back end's and the EKF's; for RGB-D the EKF's and the ORB thresholds
        names = RGBD_DEFAULT_PARAMS if is_rgbd(open_dataset(args.data[0], base.dataset)) else DEFAULT_PARAMS
    out = tune(list(args.data), base, names, args.particles, args.iterations, args.seed, args.workers,
               progress=not args.no_progress, executor=args.executor, address=args.address, retries=args.retries)
    args.out.mkdir(parents=True, exist_ok=True)
    dump_config(build_config(out["config"], "tuned"), args.out / "tuned.yaml")
    atomic_write_json(args.out / "tune.json", {k: v for k, v in out.items() if k != "config"})
    _plot(out, args.out / "convergence.png", atomic_write_figure)
    params = ", ".join(f"{k}={v:.4g}" for k, v in out["params"].items())
    print(f"{out['objective']}: default {out['default_cost']:.4f} -> tuned {out['cost']:.4f} "
          f"({out['runs']} runs on {out['executor']}); {params}")
    print(f"-> {args.out / 'tuned.yaml'} (use: flockmap run DATA --config {args.out / 'tuned.yaml'})")
    return 0


def _plot(out: dict, path: Path, atomic_write_figure) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4), dpi=110)
    ax.plot(out["history"], "k.-", label="swarm global best")
    ax.axhline(out["default_cost"], color="red", ls="--", label=f"default config: {out['default_cost']:.4f}")
    ax.set_xlabel("iteration")
    ax.set_ylabel(out["objective"])
    ax.set_title("flockmap tune: PSO over back-end and EKF parameters")
    ax.grid(alpha=0.3)
    ax.legend()
    atomic_write_figure(fig, path)
