"""Online adaptive measurement noise in the EKF, off and on, measured in one run.

The same data and config run twice in one process, once with ``ekf.adaptive_r: false`` and
once with ``true`` (``fusion.adaptive.WindowedNoiseAdapter``: windowed innovation covariance
matching, inflate-only). Both runs' ATE, RPE, NIS and throughput are reported side by side.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from app.config import FlockmapConfig, dump_config
from app.datasets.registry import open_dataset
from app.io_utils import atomic_write_json, atomic_write_text
from app.outputs import evaluate_against_gt
from app.pipeline import run_lidar


def _one(data: Path, cfg: FlockmapConfig, adaptive: bool, max_frames: int | None, progress: bool) -> dict:
    c = cfg.model_copy(update={"ekf": cfg.ekf.model_copy(update={"adaptive_r": adaptive})})
    res = run_lidar(open_dataset(data, c.dataset), c, progress=progress,
                    desc=f"adaptive R {'on' if adaptive else 'off'}", max_frames=max_frames)
    ev = evaluate_against_gt(res.gt, res.trajectory, c)
    nis = np.asarray(res.stats.nis)
    return {
        "adaptive_r": adaptive,
        "frames": res.frames,
        "fps": res.fps,
        "ate_m": None if ev is None else ev.ate.rmse,
        "rpe_trans_m": None if ev is None else ev.rpe_trans_rmse,
        "rpe_rot_deg": None if ev is None else ev.rpe_rot_rmse_deg,
        "nis_median": float(np.median(nis)) if len(nis) else None,
        "nis_rejections": res.stats.nis_rejections,
    }


def run_adaptive_noise(data: Path, cfg: FlockmapConfig, out_dir: Path, max_frames: int | None = None,
                       progress: bool = True) -> dict:
    rows = [_one(data, cfg, adaptive, max_frames, progress) for adaptive in (False, True)]
    summary = {"dataset": str(data), "window": cfg.ekf.adaptive_window, "runs": rows}
    off, on = rows
    if off["rpe_trans_m"] and on["rpe_trans_m"] is not None:
        summary["rpe_ratio_on_off"] = on["rpe_trans_m"] / off["rpe_trans_m"]
    out_dir.mkdir(parents=True, exist_ok=True)
    dump_config(cfg, out_dir / "config.yaml")
    atomic_write_json(out_dir / "adaptive_noise.json", summary)
    atomic_write_text(out_dir / "adaptive_noise.md", to_markdown(summary))
    return summary


def _cell(v, fmt: str) -> str:
    return "n/a" if v is None else format(v, fmt)


def to_markdown(summary: dict) -> str:
    lines = [f"# Adaptive R off / on: {summary['dataset']}", "",
             "| adaptive R | ATE (m) | RPE trans (m) | RPE rot (deg) | NIS median | NIS rejections | fps |",
             "|---|---|---|---|---|---|---|"]
    for r in summary["runs"]:
        lines.append(f"| {'on' if r['adaptive_r'] else 'off'} | {_cell(r['ate_m'], '.4f')} | "
                     f"{_cell(r['rpe_trans_m'], '.4f')} | {_cell(r['rpe_rot_deg'], '.3f')} | "
                     f"{_cell(r['nis_median'], '.2f')} | {r['nis_rejections']} | {r['fps']:.1f} |")
    if "rpe_ratio_on_off" in summary:
        lines += ["", f"RPE on / off: {summary['rpe_ratio_on_off']:.3f}"]
    return "\n".join(lines) + "\n"
