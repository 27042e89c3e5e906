"""One switch, off and on, on the same data in one process: ATE, RPE, NIS and throughput side by side.

``flockmap experiment adaptive-noise DATA``: the EKF's adaptive R (``ekf.adaptive_r``;
``flockmap.fusion.adaptive.WindowedNoiseAdapter``, windowed innovation covariance matching, inflate-only).

``flockmap experiment imu-fusion DATA``: the IMU fused by the EKF (``ekf.use_imu``) against the
odometry alone (visual odometry for RGB-D, constant-velocity-predicted ICP for LiDAR): the
paper's jitter-suppression claim, measured as RPE.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from flockmap.config import FlockmapConfig, start_results_folder
from flockmap.datasets.registry import open_dataset
from flockmap.errors import ConfigError
from flockmap.io.atomic import atomic_write_json, atomic_write_text, finite_or_none
from flockmap.export.results import evaluate_against_gt
from flockmap.pipeline import run_dataset

#: experiment name -> (config section, key, what it switches)
SWITCHES = {
    "adaptive-noise": ("ekf", "adaptive_r", "adaptive R"),
    "imu-fusion": ("ekf", "use_imu", "IMU fusion"),
}


def _one(data: Path, cfg: FlockmapConfig, section: str, key: str, value: bool, label: str,
         max_frames: int | None, progress: bool) -> dict:
    sec = getattr(cfg, section).model_copy(update={key: value})
    c = cfg.model_copy(update={section: sec})
    res = run_dataset(open_dataset(data, c.dataset), c, progress=progress,
                      desc=f"{label} {'on' if value else 'off'}", max_frames=max_frames)
    ev = evaluate_against_gt(res.gt, res.trajectory, c)
    nis = np.asarray(res.stats.nis)
    return {
        key: value,
        "frames": res.frames,
        "fps": finite_or_none(res.fps),
        "ate_m": None if ev is None else ev.ate.rmse,
        "rpe_trans_m": None if ev is None else ev.rpe_trans_rmse,
        "rpe_rot_deg": None if ev is None else ev.rpe_rot_rmse_deg,
        "nis_median": float(np.median(nis)) if len(nis) else None,
        "nis_rejections": res.stats.nis_rejections,
        "nis_downweighted": res.stats.nis_downweighted,  # past the gate too, fused down-weighted (ekf.outliers)
    }


def run_ablation(name: str, data: Path, cfg: FlockmapConfig, out_dir: Path, max_frames: int | None = None,
                 progress: bool = True) -> dict:
    section, key, label = SWITCHES[name]
    info = open_dataset(data, cfg.dataset).info
    if not info.has_imu and (name == "imu-fusion" or info.intrinsics is not None):
        raise ConfigError(f"{data}: the data has no IMU, so {label} off and on would be the same run")
    if max_frames is not None and max_frames < 1:
        raise ConfigError(f"--frames must be >= 1, got {max_frames}")
    rows = [_one(data, cfg, section, key, v, label, max_frames, progress) for v in (False, True)]
    off, on = rows
    summary = {"experiment": name, "switch": f"{section}.{key}", "label": label, "dataset": str(data), "runs": rows}
    if off["rpe_trans_m"] and on["rpe_trans_m"] is not None:
        summary["rpe_ratio_on_off"] = on["rpe_trans_m"] / off["rpe_trans_m"]
    start_results_folder(out_dir, cfg)
    stem = name.replace("-", "_")
    atomic_write_json(out_dir / f"{stem}.json", summary)
    atomic_write_text(out_dir / f"{stem}.md", to_markdown(summary))
    return summary


def _cell(v, fmt: str) -> str:
    return "n/a" if v is None else format(v, fmt)


def to_markdown(summary: dict) -> str:
    key = summary["switch"].split(".")[1]
    lines = [f"# {summary['label']} off / on (`{summary['switch']}`): {summary['dataset']}", "",
             f"| {summary['label']} | ATE (m) | RPE trans (m) | RPE rot (deg) | NIS median | past the NIS gate (dropped + down-weighted) | fps |",
             "|---|---|---|---|---|---|---|"]
    for r in summary["runs"]:
        lines.append(f"| {'on' if r[key] else 'off'} | {_cell(r['ate_m'], '.4f')} | "
                     f"{_cell(r['rpe_trans_m'], '.4f')} | {_cell(r['rpe_rot_deg'], '.3f')} | "
                     f"{_cell(r['nis_median'], '.2f')} | {r['nis_rejections']} + {r['nis_downweighted']} | {_cell(r['fps'], '.1f')} |")
    if "rpe_ratio_on_off" in summary:
        lines += ["", f"RPE on / off: {summary['rpe_ratio_on_off']:.3f}"]
    return "\n".join(lines) + "\n"
