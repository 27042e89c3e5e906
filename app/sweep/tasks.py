"""A sweep's tasks, their content keys, and :func:`run_task`, the function a worker runs.

A task is one system on one dataset with one resolved config. Its key is a hash of what decides
its result: the dataset's spec (a simulation's resolved options, or a folder's absolute path,
format and frame cap), the system, the resolved config, the seed and the flockmap version. A
finished task's folder is ``DIR/tasks/<key>/``, with ``result.json`` written last: a folder
without it was cut short and is run again.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import time
import uuid
from dataclasses import dataclass
from pathlib import Path

from flockmap.config import build_config, config_to_dict, merge
from flockmap.errors import FlockmapError

#: the columns of results.csv, in order
COLUMNS = ("dataset", "system", "config", "seed", "ate_rmse_m", "rpe_trans_rmse_m", "rpe_rot_rmse_deg", "fps",
           "frames", "status", "error", "runtime_s", "key", "folder")
RESULT = "result.json"
NOT_APPLICABLE = "-"  # the config column of a baseline: sweep configs apply to flockmap only


@dataclass(frozen=True)
class Task:
    key: str
    dataset: str  # the dataset's name in the sweep
    dataset_spec: dict
    system: str
    config_name: str
    config: dict  # the resolved config tree
    seed: int | None
    snapshot: bool = False

    @property
    def label(self) -> str:
        cfg = "" if self.config_name == NOT_APPLICABLE else f" {self.config_name}"
        return f"{self.dataset} {self.system}{cfg}"


def _version() -> str:
    from flockmap import __version__

    return __version__


def digest(obj) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, separators=(",", ":")).encode()).hexdigest()[:16]


def content_key(dataset_spec: dict, system: str, config: dict, seed: int | None) -> str:
    return digest({"dataset": dataset_spec, "system": system, "config": config, "seed": seed,
                   "flockmap": _version()})


def expand(sweep) -> list:
    """Every task of a :class:`~flockmap.sweep.spec.Sweep`: flockmap once per dataset x config, each
    other system once per dataset (with the defaults: the configs are flockmap's)."""
    tasks = []
    for ds in sweep.datasets:
        data_over = {"dataset": {"format": ds.format}} if ds.format not in (None, "auto") else {}
        for system in sweep.systems:
            configs = sweep.configs.items() if system == "flockmap" else [(NOT_APPLICABLE, {})]
            for name, over in configs:
                cfg = config_to_dict(build_config(merge(over, data_over), f"{sweep.source}: configs.{name}"))
                tasks.append(Task(content_key(ds.spec, system, cfg, ds.seed), ds.name, ds.spec, system, name, cfg,
                                  ds.seed, sweep.snapshot and system == "flockmap"))
    return tasks


# ------------------------------------------------------------------------------ on the worker


def dataset_folder(spec: dict, cache: Path) -> Path:
    """The dataset's folder: a recorded one as it is; a simulation generated here, once, into
    ``cache/<key>`` (staged in a hidden folder and renamed, so no one sees half a dataset, and
    two workers generating it at once keep the first)."""
    if "path" in spec:
        return Path(spec["path"])
    sim = spec["simulate"]
    final = cache / digest({"simulate": sim, "flockmap": _version()})
    if (final / "meta.yaml").is_file():
        return final
    cfg = build_config({"simulator": sim["simulator"]}, "simulate").simulator
    stage = cache / f".{final.name}.{uuid.uuid4().hex[:8]}"
    cache.mkdir(parents=True, exist_ok=True)
    try:
        if sim["sensor"] == "rgbd":
            from flockmap.simulator.rgbd import simulate_rgbd

            simulate_rgbd(cfg, stage, max_frames=sim["frames"], progress=False)
        else:
            from flockmap.simulator import simulate

            simulate(cfg, stage, max_frames=sim["frames"], progress=False)
        try:
            os.rename(stage, final)
        except OSError:  # another worker finished it first
            if not (final / "meta.yaml").is_file():
                raise
    finally:
        shutil.rmtree(stage, ignore_errors=True)
    return final


class _GroundTruthTap:
    """A dataset seen through: iterating it records each frame's ground truth (for a baseline,
    which only takes the points), so the baseline is measured as ``compare`` measures it."""

    def __init__(self, dataset):
        self.dataset, self.gt = dataset, []

    def __len__(self) -> int:
        return len(self.dataset)

    def __getattr__(self, name):  # info, ...: the dataset's own
        return getattr(self.dataset, name)

    def __iter__(self):
        for frame in self.dataset:
            if frame.T_world_sensor_gt is not None:
                self.gt.append(frame.T_world_sensor_gt)
            yield frame


def run_task(task: Task, out_dir: str) -> dict:
    """Run one task into ``out_dir/tasks/<key>/`` and return its row. A :class:`FlockmapError` (bad
    data, a failed run) is the row's ``status=error`` with its one line; anything else propagates,
    so the engine retries it (a transient error) and the sweep then records it."""
    import numpy as np

    from flockmap.datasets.registry import open_dataset
    from flockmap.baselines.registry import run_baseline
    from flockmap.experiments.compare import _system_entry, baseline_max_range
    from flockmap.io.atomic import atomic_write_json
    from flockmap.io.trajectory import Trajectory, write_tum
    from flockmap.pipeline import run_dataset, write_run

    t0, c0 = time.perf_counter(), time.process_time()
    out = Path(out_dir)
    folder = out / "tasks" / task.key
    row = {"dataset": task.dataset, "system": task.system, "config": task.config_name, "seed": task.seed,
           "key": task.key, "folder": str(Path("tasks") / task.key)}
    try:
        data = dataset_folder(task.dataset_spec, out / "datasets")
        cfg = build_config(task.config, f"task {task.key}")
        dataset = open_dataset(data, cfg.dataset)
        frames = task.dataset_spec.get("frames") if "path" in task.dataset_spec else None
        if folder.exists():  # an earlier attempt that never finished
            shutil.rmtree(folder)
        folder.mkdir(parents=True)
        if task.system == "flockmap":
            result = run_dataset(dataset, cfg, progress=False, max_frames=frames)
            report = write_run(folder, result, cfg, task.dataset, snapshot=task.snapshot)
            entry = _system_entry(result.trajectory, result.runtime_s, result.gt, cfg)
            if "ate_unavailable" in report:
                entry["ate_unavailable"] = report["ate_unavailable"]
        else:
            tap = _GroundTruthTap(dataset)
            run = run_baseline(task.system, tap, progress=False, max_frames=frames,
                               max_range=baseline_max_range(tap, cfg))
            traj, busy = run.trajectory, run.busy_s
            gt = Trajectory(np.array(tap.gt), traj.timestamps) if tap.gt and len(tap.gt) == len(traj) else None
            write_tum(folder / "trajectory_tum.txt", traj)
            from flockmap.config import dump_config

            dump_config(cfg, folder / "config.yaml")
            entry = _system_entry(traj, busy, gt, cfg)
            atomic_write_json(folder / "report.json", {"dataset": task.dataset, "system": task.system, **entry})
    except FlockmapError as exc:
        return {**row, **_empty(), "status": "error", "error": str(exc).splitlines()[0] if str(exc) else type(exc).__name__,
                "runtime_s": time.perf_counter() - t0}
    row.update({k: entry[k] for k in ("ate_rmse_m", "rpe_trans_rmse_m", "rpe_rot_rmse_deg", "fps", "frames")})
    row.update({"status": "ok", "error": "", "runtime_s": time.perf_counter() - t0,
                "cpu_s": time.process_time() - c0})  # results.json only: CPU time the task got
    atomic_write_json(folder / RESULT, {"row": row, "task": {"dataset_spec": task.dataset_spec, "system": task.system,
                                                              "config": task.config, "seed": task.seed}})
    return row


def _empty() -> dict:
    return {k: None for k in ("ate_rmse_m", "rpe_trans_rmse_m", "rpe_rot_rmse_deg", "fps", "frames")}


def error_row(task: Task, error: str, runtime_s: float | None = None) -> dict:
    return {"dataset": task.dataset, "system": task.system, "config": task.config_name, "seed": task.seed,
            **_empty(), "status": "error", "error": error, "runtime_s": runtime_s, "key": task.key,
            "folder": str(Path("tasks") / task.key)}


def stored_row(task: Task, out_dir: Path) -> dict | None:
    """The row of a task finished earlier (its ``result.json``), under this sweep's names, else None."""
    path = Path(out_dir) / "tasks" / task.key / RESULT
    if not path.is_file():
        return None
    try:
        row = json.loads(path.read_text())["row"]
    except (OSError, ValueError, KeyError, TypeError):  # damaged: run it again
        return None
    if row.get("status") != "ok":
        return None
    return {**row, "dataset": task.dataset, "config": task.config_name}
