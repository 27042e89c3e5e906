"""Run a sweep: the tasks not finished yet go to the engine; every task's row is collected and the
sweep's files written. Resumable: a rerun only runs what is missing or failed."""

from __future__ import annotations

import logging
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

from tqdm import tqdm

from flockmap.errors import OutputError
from flockmap.experiments.executors import open_executor
from flockmap.io.atomic import atomic_write_text
from flockmap.io.results_folder import MARKER, check_output_folder
from flockmap.sweep.report import write_outputs
from flockmap.sweep.spec import Sweep
from flockmap.sweep.tasks import error_row, expand, run_task, stored_row

log = logging.getLogger(__name__)
SWEEP_MARK = "flockmap sweep"


@dataclass
class SweepOutcome:
    rows: list[dict]
    ran: int  # tasks run now
    reused: int  # tasks finished by an earlier run
    failed: int
    wall_s: float
    executor: str
    out_dir: Path


def prepare_sweep_folder(out_dir: str | Path, sweep: Sweep | None = None) -> Path:
    """A new folder, or one an earlier sweep wrote (to resume); anything else is refused, and so is
    a folder inside one of the sweep's datasets. The marker goes in first: a sweep folder is filled
    task by task and must be recognised when interrupted."""
    inputs = [d.spec["path"] for d in sweep.datasets if "path" in d.spec] if sweep is not None else []
    out = check_output_folder(out_dir, inputs)
    mark = out / MARKER
    if mark.is_file() and mark.read_text().strip() != SWEEP_MARK:
        raise OutputError(f"{out}: holds the results of `{mark.read_text().strip()}`, not of a sweep; "
                          "pick another folder")
    if out.is_dir() and any(out.iterdir()) and not mark.is_file():
        raise OutputError(f"{out}: holds files but no sweep; pick an empty or new folder")
    (out / "tasks").mkdir(parents=True, exist_ok=True)
    atomic_write_text(mark, SWEEP_MARK + "\n")
    cache = out / "datasets"
    for stale in cache.glob(".*") if cache.is_dir() else []:  # simulations a killed worker left half-written
        shutil.rmtree(stale, ignore_errors=True)
    return out


def run_sweep(sweep: Sweep, out_dir: str | Path, executor: str = "local", workers: int = 2,
              address: str | None = None, retries: int = 2, progress: bool = True, echo=None) -> SweepOutcome:
    """Run every task of ``sweep`` not finished in ``out_dir`` yet; write results.csv/json, summary.md
    and sweep.png over all tasks. ``echo(line)`` gets one line per finished task."""
    t0 = time.perf_counter()
    out = prepare_sweep_folder(out_dir, sweep)
    atomic_write_text(out / "sweep.yaml", sweep.text)
    tasks = expand(sweep)
    rows: dict[str, dict] = {}
    for t in tasks:
        row = stored_row(t, out)
        if row is not None:
            rows[t.key] = row
    reused = len(rows)
    todo = _interleaved(list({t.key: t for t in tasks if t.key not in rows}.values()))  # one run per key
    bar = tqdm(total=len(tasks), initial=len(tasks) - sum(t.key not in rows for t in tasks), desc="sweep",
               unit="task", disable=not progress)
    say = echo or bar.write
    described = "nothing to run"
    if todo:
        with open_executor(executor, workers, address, retries) as ex:
            described = ex.describe()
            log.info("sweep: %d of %d tasks to run on %s", len(todo), len(tasks), described)
            futures = {ex.submit(run_task, t, str(out.resolve())): t for t in todo}
            for done, fut in enumerate(ex.as_completed(futures), 1):
                task = futures[fut]
                try:
                    row = ex.result(fut)
                except Exception as exc:  # noqa: BLE001 - not a FlockmapError: a bug or a lost worker
                    row = error_row(task, _one_line(exc))
                rows[task.key] = row
                say(f"[{done}/{len(todo)}] {task.label}: {_summary(row)}")
                bar.update(sum(t.key == task.key for t in tasks))
    bar.close()
    ordered = [{**rows[t.key], "dataset": t.dataset, "config": t.config_name} for t in tasks]
    failed = sum(r["status"] != "ok" for r in ordered)
    outcome = SweepOutcome(ordered, len(todo), reused, failed, time.perf_counter() - t0, described, out)
    write_outputs(out, outcome, sweep)
    return outcome


def _interleaved(todo: list) -> list:
    """Submission order: one task of each dataset before a second of any, so that parallel workers
    start on different datasets (a simulation is generated once, by the first task that needs it)."""
    seen: dict[str, int] = {}
    rank = []
    for t in todo:
        seen[t.dataset] = seen.get(t.dataset, -1) + 1
        rank.append(seen[t.dataset])
    return [t for _, _, t in sorted(zip(rank, range(len(todo)), todo), key=lambda x: (x[0], x[1]))]


def _one_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    name = type(exc).__name__
    if name == "KilledWorker":
        return f"worker lost: {text[0] if text else name}"
    if name == "BrokenProcessPool":
        return "worker process died (the local pool does not retry; rerun the sweep to run it again)"
    return f"internal error: {name}: {text[0] if text else ''}".rstrip(": ")


def _summary(row: dict) -> str:
    if row["status"] != "ok":
        return f"error: {row['error']}"
    ate = "no ATE" if row["ate_rmse_m"] is None else f"ATE {row['ate_rmse_m']:.4f} m"
    fps = "" if row["fps"] is None else f", {row['fps']:.1f} fps"
    return f"{ate}{fps}, {row['frames']} frames in {row['runtime_s']:.1f} s"
