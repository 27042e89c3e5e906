"""``flockmap experiment deskew DATA``: deskewing off and on, for flockmap and kiss-icp, in one process.

On data whose scans carry per-point times (``flockmap simulate --motion-distortion``, or any loader
that fills ``Frame.point_times``): flockmap with ``preprocess.deskew`` ``none``,
``constant-velocity`` and ``imu`` (the rest of the config as given), then kiss-icp without and
with the times as its timestamps (its own constant-velocity deskew). Each system is warmed up on
the first frames first, as in ``compare``. Writes ``deskew.json``, ``deskew.md`` and ``config.yaml``.
"""

from __future__ import annotations

from pathlib import Path

from flockmap.baselines.kiss import run_kiss_icp
from flockmap.config import FlockmapConfig, start_results_folder
from flockmap.datasets.registry import open_dataset
from flockmap.errors import ConfigError
from flockmap.export.results import evaluate_against_gt
from flockmap.io.atomic import atomic_write_json, atomic_write_text, finite_or_none
from flockmap.pipeline import run_dataset

MODES = ("none", "constant-velocity", "imu")
WARMUP_FRAMES = 10


def _entry(name: str, traj, busy_s: float, gt, cfg: FlockmapConfig, **extra) -> dict:
    ev = evaluate_against_gt(gt, traj, cfg)
    return {"system": name, "ate_rmse_m": None if ev is None else ev.ate.rmse,
            "rpe_trans_rmse_m": None if ev is None else ev.rpe_trans_rmse,
            "rpe_rot_rmse_deg": None if ev is None else ev.rpe_rot_rmse_deg,
            "fps": finite_or_none(len(traj) / busy_s) if busy_s > 0 else None, "frames": len(traj), **extra}


def run_deskew(data: str | Path, cfg: FlockmapConfig, out_dir: str | Path, max_frames: int | None = None,
               progress: bool = True) -> dict:
    out_dir = Path(out_dir)
    dataset = open_dataset(data, cfg.dataset)
    if dataset.info.gt_poses is None:
        raise ConfigError(f"{data}: the deskew experiment measures ATE, so it needs data with ground truth")
    first = next(iter(dataset), None)
    if first is None or first.point_times is None:
        raise ConfigError(f"{data}: the scans carry no per-point times (simulate with --motion-distortion)")
    with_mode = {m: cfg.model_copy(update={"preprocess": cfg.preprocess.model_copy(update={"deskew": m})})
                 for m in MODES}
    run_dataset(open_dataset(data, cfg.dataset), with_mode["imu"], progress=False, max_frames=WARMUP_FRAMES)
    run_kiss_icp(open_dataset(data, cfg.dataset), progress=False, max_frames=WARMUP_FRAMES)
    rows = []
    for mode in MODES:
        c = with_mode[mode]
        res = run_dataset(open_dataset(data, c.dataset), c, progress=progress, desc=f"flockmap deskew {mode}",
                          max_frames=max_frames)
        gt = res.gt
        rows.append(_entry("flockmap", res.trajectory, res.runtime_s, gt, c, deskew=mode,
                           deskewed_frames=res.stats.deskewed, deskewed_with_imu=res.stats.deskewed_imu))
    for use in (False, True):
        traj, busy = run_kiss_icp(open_dataset(data, cfg.dataset), progress=progress, max_frames=max_frames,
                                  use_point_times=use)
        rows.append(_entry("kiss-icp", traj, busy, gt, cfg, deskew="constant-velocity" if use else "none"))
    summary = {"dataset": str(data), "frames": rows[0]["frames"], "runs": rows,
               "note": "fps measured in one process; per-frame work only"}
    start_results_folder(out_dir, cfg)
    atomic_write_json(out_dir / "deskew.json", summary)
    atomic_write_text(out_dir / "deskew.md", to_markdown(summary))
    return summary


def _cell(v, fmt: str) -> str:
    return "n/a" if v is None else format(v, fmt)


def to_markdown(summary: dict) -> str:
    lines = [f"# Deskewing off and on: {summary['dataset']} ({summary['frames']} frames)", "",
             "| system | deskew | ATE (m) | RPE trans (m) | RPE rot (deg) | fps |", "|---|---|---|---|---|---|"]
    for r in summary["runs"]:
        lines.append(f"| {r['system']} | {r['deskew']} | {_cell(r['ate_rmse_m'], '.4f')} | "
                     f"{_cell(r['rpe_trans_rmse_m'], '.4f')} | {_cell(r['rpe_rot_rmse_deg'], '.3f')} | "
                     f"{_cell(r['fps'], '.1f')} |")
    return "\n".join(lines) + "\n"
