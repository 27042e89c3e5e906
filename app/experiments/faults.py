"""``flockmap experiment faults DATA``: sensor faults as measured experiments, in one process.

The clean run, then one run per fault, each injected into the same frames as the data streams
(seeded): the IMU losing 30% of its samples in bursts, a gyro bias step, 10% of the LiDAR frames
lost, +-5 ms of timestamp jitter, and a frozen frame (one scan delivered twice). Every run must
finish; the report is each fault's ATE and its growth over the clean run's.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from flockmap.config import FlockmapConfig, start_results_folder
from flockmap.datasets.base import Dataset, DerivedDataset
from flockmap.datasets.registry import open_dataset
from flockmap.errors import ConfigError
from flockmap.export.results import evaluate_against_gt
from flockmap.fusion.imu import ImuSamples
from flockmap.io.atomic import atomic_write_figure, atomic_write_json, finite_or_none
from flockmap.pipeline import run_dataset

BURST_FRACTION = 0.30  # of the IMU samples dropped
BURST_S = 0.2  # each burst lasts this long
GYRO_STEP_RAD_S = 0.01  # added to the gyro's z from mid-run on (0.57 deg/s)
FRAME_DROP = 0.10  # of the LiDAR frames lost
JITTER_S = 0.005  # +- on every frame's timestamp
FAULTS = ("imu-bursts-30pct", "gyro-bias-step", "frames-dropped-10pct", "timestamp-jitter-5ms", "frozen-frame")


def _imu_where(imu: ImuSamples, keep: np.ndarray) -> ImuSamples:
    return ImuSamples(imu.t[keep], imu.gyro[keep], imu.accel[keep])


def inject(dataset: Dataset, fault: str, rng: np.random.Generator) -> DerivedDataset:
    """``dataset`` with ``fault`` applied (one of :data:`FAULTS`)."""
    info = dataset.info
    stamps = info.timestamps
    n = len(dataset)
    if fault in ("imu-bursts-30pct", "gyro-bias-step"):
        if not info.has_imu:
            raise ConfigError(f"{info.root}: the {fault} fault needs data with an IMU")
        imu = info.imu
        if fault == "imu-bursts-30pct":
            keep = np.ones(len(imu), bool)
            span = imu.t[-1] - imu.t[0]
            for start in rng.uniform(imu.t[0] + 1.0, imu.t[-1], int(round(BURST_FRACTION * span / BURST_S))):
                keep &= ~((imu.t >= start) & (imu.t < start + BURST_S))  # bursts after the static first second
            faulty = _imu_where(imu, keep)
        else:
            gyro = imu.gyro.copy()
            gyro[imu.t >= stamps[len(stamps) // 2], 2] += GYRO_STEP_RAD_S
            faulty = ImuSamples(imu.t, gyro, imu.accel)
        new_info = dataclasses.replace(info, imu=faulty)

        def frames():
            previous = -np.inf
            for f in dataset:  # each frame gets the faulty stream's samples since the previous frame
                yield dataclasses.replace(f, imu=faulty.between(previous, f.timestamp))
                previous = f.timestamp
        return DerivedDataset(new_info, frames, n)
    if fault == "frames-dropped-10pct":
        drop = set(rng.choice(np.arange(1, n), int(round(FRAME_DROP * n)), replace=False).tolist())

        def frames():
            kept = -np.inf
            for f in dataset:
                if f.index in drop:
                    continue
                if info.has_imu:  # the lost frames' IMU samples arrive with the next frame that does
                    f = dataclasses.replace(f, imu=info.imu.between(kept, f.timestamp))
                kept = f.timestamp
                yield f
        return DerivedDataset(info, frames, n - len(drop))
    if fault == "timestamp-jitter-5ms":
        jitter = rng.uniform(-JITTER_S, JITTER_S, n)
        jitter[0] = 0.0

        def frames():
            for k, f in enumerate(dataset):
                yield dataclasses.replace(f, timestamp=f.timestamp + jitter[k])
        return DerivedDataset(info, frames, n)
    if fault == "frozen-frame":
        frozen = n // 2

        def frames():
            last = None
            for k, f in enumerate(dataset):
                if k == frozen and last is not None:
                    f = dataclasses.replace(f, points=last.points, intensity=last.intensity)  # the same scan twice
                last = f
                yield f
        return DerivedDataset(info, frames, n)
    raise ConfigError(f"unknown fault {fault!r} (choose {', '.join(FAULTS)})")


def run_faults(data: str | Path, cfg: FlockmapConfig, out_dir: str | Path, seed: int = 0,
               max_frames: int | None = None, progress: bool = True) -> dict:
    """The clean run and each fault's, on ``data``: writes ``faults.json``, ``faults.png`` and
    ``config.yaml`` into ``out_dir`` and returns the summary."""
    out_dir = Path(out_dir)
    if open_dataset(data, cfg.dataset).info.gt_poses is None:
        raise ConfigError(f"{data}: the faults experiment measures ATE, so it needs data with ground truth")
    # faults open IMU gaps on purpose: the run predicts through them at constant velocity
    c = cfg.model_copy(update={"dataset": cfg.dataset.model_copy(update={"allow_imu_gaps": True})})

    def ate(dataset, label) -> float | None:
        res = run_dataset(dataset, c, progress=progress, desc=label, max_frames=max_frames)
        ev = evaluate_against_gt(res.gt, res.trajectory, c)
        return None if ev is None else ev.ate.rmse

    clean = ate(open_dataset(data, c.dataset), "clean")
    rows = []
    for k, fault in enumerate(FAULTS):
        value = ate(inject(open_dataset(data, c.dataset), fault, np.random.default_rng(seed + k)), fault)
        growth = value / clean if value is not None and clean else None
        rows.append({"name": fault, "ate_rmse_m": finite_or_none(value) if value is not None else None,
                     "growth": finite_or_none(growth) if growth is not None else None})
    summary = {"data": str(data), "seed": seed, "clean": {"ate_rmse_m": clean}, "faults": rows,
               "target_growth": 1.5}
    start_results_folder(out_dir, c)
    _plot(summary, out_dir / "faults.png")
    atomic_write_json(out_dir / "faults.json", summary)
    return summary


def _plot(summary: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [r["name"] for r in summary["faults"]]
    growth = [r["growth"] or 0.0 for r in summary["faults"]]
    fig, ax = plt.subplots(figsize=(7, 3.6), dpi=120)
    ax.barh(names, growth, color=["tab:green" if g <= summary["target_growth"] else "tab:red" for g in growth])
    ax.axvline(1.0, color="k", lw=1)
    ax.axvline(summary["target_growth"], color="tab:red", ls="--", lw=1, label="target 1.5x")
    ax.set_xlabel(f"ATE / clean ATE ({1000 * summary['clean']['ate_rmse_m']:.1f} mm)")
    ax.legend(loc="lower right")
    atomic_write_figure(fig, path)
