"""``flockmap bench sweep``: what the engines cost and what parallel workers buy.

In one process, each against its own baseline:

- **speed-up:** the same 6-task sweep (3 simulated worlds x flockmap's default and no-IMU configs)
  on 1 worker and on 2 workers of the local pool, alternately, ``repeats`` times each (medians), then
  once on a 2-worker Dask LocalCluster; each into a fresh folder (so each generates its worlds);
- **determinism:** every task's ATE on all of those runs, compared bit for bit;
- **resume:** the finished sweep run again (nothing to run) against its first run;
- **overhead:** ``noops`` no-op tasks through each engine on 2 workers (the engine's per-task cost,
  and what a scheduler handles per second), and a killed worker's task on Dask (retried).
"""

from __future__ import annotations

import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

from flockmap.experiments.executors import die_once, noop, open_executor
from flockmap.io.atomic import atomic_write_json, atomic_write_text
from flockmap.sweep.runner import run_sweep
from flockmap.sweep.spec import load_sweep


def _sweep_file(folder: Path, frames: int) -> Path:
    path = folder / "bench_sweep.yaml"
    path.write_text("datasets:\n" + "".join(f"  - simulate: {{size: 50, seed: {s}, frames: {frames}}}\n"
                                            for s in (1, 2, 3))
                    + "systems: [flockmap]\nconfigs:\n  default: {}\n  no_imu: {ekf: {use_imu: false}}\n")
    return path


def _overhead(kind: str, noops: int) -> dict:
    t0 = time.perf_counter()
    with open_executor(kind, 2) as ex:
        start_s = time.perf_counter() - t0
        ex.map(noop, [-1, -2])  # the workers up and importing
        walls = []
        for _ in range(3):
            t = time.perf_counter()
            assert ex.map(noop, range(noops)) == list(range(noops))
            walls.append(time.perf_counter() - t)
        t = time.perf_counter()
        for i in range(20):
            ex.map(noop, [i])
        round_trip = (time.perf_counter() - t) / 20
        killed = None
        if kind == "dask":
            flag = Path(f"/tmp/.flockmap-bench-die-{os.getpid()}")
            flag.unlink(missing_ok=True)
            t = time.perf_counter()
            killed = {"result": ex.map(die_once, [str(flag)])[0], "s": time.perf_counter() - t}
            flag.unlink(missing_ok=True)
    wall = statistics.median(walls)
    return {"start_s": start_s, "noops": noops, "median_s": wall, "ms_per_task": 1e3 * wall / noops,
            "tasks_per_s": noops / wall, "round_trip_ms": 1e3 * round_trip, "killed_worker": killed}


def bench_sweep(out_dir: str | Path, frames: int = 150, repeats: int = 2, noops: int = 500) -> dict:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    sweep = load_sweep(_sweep_file(out, frames))
    runs: dict[str, list] = {"local-1": [], "local-2": [], "dask-2": []}
    ates: dict[str, list] = {}
    cpu: dict[str, list] = {k: [] for k in runs}  # the tasks' CPU seconds: what the machine gave them

    def one(name: str, kind: str, workers: int, k: int):
        folder = out / f"{name}-{k}"
        outcome = run_sweep(sweep, folder, kind, workers, progress=False, echo=lambda line: None)
        if outcome.failed:
            raise RuntimeError(f"bench sweep {folder}: {outcome.failed} tasks failed")
        runs[name].append(outcome.wall_s)
        cpu[name].append(sum(r.get("cpu_s") or 0.0 for r in outcome.rows))
        ates[f"{name}-{k}"] = [r["ate_rmse_m"] for r in outcome.rows]
        return folder

    for k in range(repeats):
        one("local-1", "local", 1, k)
        first = one("local-2", "local", 2, k)
    one("dask-2", "dask", 2, 0)
    t = time.perf_counter()
    again = run_sweep(sweep, first, "local", 2, progress=False, echo=lambda line: None)
    rerun_s = time.perf_counter() - t
    t = time.perf_counter()  # the same through the command line, its start-up (imports) included
    subprocess.run([sys.executable, "-m", "flockmap.cli", "-q", "sweep", sweep.source, "--out", str(first),
                    "--no-progress"], check=True, stdout=subprocess.DEVNULL)
    rerun_cli_s = time.perf_counter() - t
    med = {k: statistics.median(v) for k, v in runs.items()}
    reference = next(iter(ates.values()))
    result = {
        "tasks": len(reference), "frames_per_task": frames, "repeats": repeats, "cpus": len(os.sched_getaffinity(0)),
        "load_average": os.getloadavg(), "sweep_s": runs, "median_s": med, "task_cpu_s": cpu,
        "speedup_2_over_1_workers": med["local-1"] / med["local-2"],
        "speedup_dask2_over_local1": med["local-1"] / med["dask-2"],
        "identical_ate": all(v == reference for v in ates.values()), "ate": ates,
        "rerun_s": rerun_s, "rerun_ran": again.ran, "rerun_over_first": rerun_s / runs["local-2"][-1],
        "rerun_cli_s": rerun_cli_s, "rerun_cli_over_first": rerun_cli_s / runs["local-2"][-1],
        "overhead": {kind: _overhead(kind, noops) for kind in ("local", "dask")},
    }
    atomic_write_json(out / "bench_sweep.json", result)
    atomic_write_text(out / "bench_sweep.md", bench_markdown(result))
    return result


def bench_markdown(r: dict) -> str:
    lines = [
        f"# flockmap bench sweep ({r['tasks']} tasks of {r['frames_per_task']} scans, {r['cpus']} CPUs, "
        f"load average {r['load_average'][0]:.1f})", "",
        "| run | wall [s], median | runs | the tasks' CPU time [s] |", "|---|---|---|---|"]
    for name, vals in r["sweep_s"].items():
        cpu = ", ".join(f"{v:.1f}" for v in r.get("task_cpu_s", {}).get(name, []))
        lines.append(f"| {name} | {r['median_s'][name]:.1f} | {', '.join(f'{v:.1f}' for v in vals)} | {cpu} |")
    lines += ["", f"Speed-up, 2 workers over 1 (local pool, medians): {r['speedup_2_over_1_workers']:.2f}x "
                  f"(Dask 2 workers over local 1: {r['speedup_dask2_over_local1']:.2f}x).",
              f"ATE identical on every task across all runs: {r['identical_ate']}.",
              f"Rerun of a finished sweep: {r['rerun_s']:.1f} s ({r['rerun_ran']} tasks run), "
              f"{r['rerun_over_first']:.3f} of its first run; through the command line (start-up included) "
              f"{r['rerun_cli_s']:.1f} s, {r['rerun_cli_over_first']:.2f} of it.", "",
              "| engine | start [s] | no-op tasks | ms per task | tasks/s | round trip [ms] | killed worker |",
              "|---|---|---|---|---|---|---|"]
    for kind, o in r["overhead"].items():
        killed = "n/a (the pool breaks)" if o["killed_worker"] is None else \
            f"{o['killed_worker']['result']} after {o['killed_worker']['s']:.2f} s"
        lines.append(f"| {kind} | {o['start_s']:.2f} | {o['noops']} | {o['ms_per_task']:.2f} | {o['tasks_per_s']:.0f} "
                     f"| {o['round_trip_ms']:.1f} | {killed} |")
    return "\n".join(lines) + "\n"
