"""``flockmap sweep SWEEP.yaml --out DIR``: datasets x systems x configs as tasks on an engine; resumable."""

from __future__ import annotations

import argparse
from pathlib import Path

from flockmap.commands.common import add_progress_arg, int_at_least


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("sweep", help="many runs (datasets x systems x configs) on a process pool or a Dask "
                                            "cluster; resumable; results.csv, summary.md, sweep.png",
                              description=__doc__.splitlines()[0])
    p.add_argument("sweep", metavar="SWEEP.yaml", type=Path, help="the sweep file (docs/SWEEP.md)")
    p.add_argument("--out", type=Path, required=True, metavar="DIR",
                   help="sweep folder; a rerun into it runs only the missing or failed tasks")
    p.add_argument("--executor", choices=["local", "dask", "ray"], default="local",
                   help="local: a process pool (default); dask: a Dask distributed cluster (--address, or a local "
                        "one of --workers processes); ray is not supported (see docs/SWEEP.md)")
    p.add_argument("--workers", type=int_at_least(1, 256), default=2,
                   help="worker processes of the local pool or local cluster (default 2)")
    p.add_argument("--address", default=None, metavar="ADDR", help="a running Dask scheduler, e.g. tcp://host:8786")
    p.add_argument("--retries", type=int_at_least(0, 100), default=2,
                   help="dask: times a task is rerun after its worker died or it raised unexpectedly (default 2)")
    add_progress_arg(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from flockmap.sweep.runner import prepare_sweep_folder, run_sweep
    from flockmap.sweep.spec import SweepError, load_sweep
    from flockmap.experiments.executors import open_executor

    sweep = load_sweep(args.sweep)  # the whole file, before any work
    if args.executor == "ray" or (args.address and args.executor == "local"):
        open_executor(args.executor, args.workers, args.address, args.retries)  # the one-line refusal
    prepare_sweep_folder(args.out, sweep)  # --out checked before any task
    outcome = run_sweep(sweep, args.out, args.executor, args.workers, args.address, args.retries,
                        progress=not args.no_progress)
    print(f"{len(outcome.rows)} tasks ({outcome.ran} run, {outcome.reused} finished earlier, {outcome.failed} failed) "
          f"in {outcome.wall_s:.1f} s on {outcome.executor} -> {args.out / 'results.csv'}, summary.md, sweep.png")
    if outcome.failed:
        first = next(r for r in outcome.rows if r["status"] != "ok")
        raise SweepError(f"{args.out / 'results.csv'}: {outcome.failed} of {len(outcome.rows)} tasks failed; "
                         f"first: {first['dataset']} {first['system']}: {first['error']}")
    return 0
