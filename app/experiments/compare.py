"""flockmap and kiss-icp on the same frames, in one process, side by side."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from flockmap.baselines.kiss import run_kiss_icp
from flockmap.config import FlockmapConfig
from flockmap.datasets.registry import open_dataset
from flockmap.errors import EvaluationError
from flockmap.evaluation.metrics import evaluate
from flockmap.io.atomic import atomic_path, atomic_write_json, atomic_write_text
from flockmap.export.results import evaluate_against_gt
from flockmap.pipeline import is_rgbd, run_dataset, write_run
from flockmap.io.trajectory import Trajectory, read_trajectory, write_tum

log = logging.getLogger(__name__)
SYSTEMS = ("flockmap", "kiss-icp")
WARMUP_FRAMES = 10


def _system_entry(traj: Trajectory, busy_s: float, gt: Trajectory | None, cfg: FlockmapConfig) -> dict:
    ev = evaluate_against_gt(gt, traj, cfg)
    return {
        "ate_rmse_m": ev.ate.rmse if ev else None,
        "rpe_trans_rmse_m": ev.rpe_trans_rmse if ev else None,
        "rpe_rot_rmse_deg": ev.rpe_rot_rmse_deg if ev else None,
        "fps": len(traj) / busy_s if busy_s > 0 else None,
        "frames": len(traj),
        "runtime_s": busy_s,
    }


def compare(data: str | Path, cfg: FlockmapConfig, out_dir: str | Path, progress: bool = True,
            reference: str | Path | None = None) -> dict:
    """Run both systems on ``data``; write flockmap's run files plus compare.{json,md} and trajectories.png.

    ``reference``: a trajectory file (TUM, KITTI or Redwood ``.log``) to measure both against when
    the dataset has no ground truth of its own (e.g. ICL-NUIM micro against Open3D's estimate)."""
    out_dir = Path(out_dir)
    dataset = open_dataset(data, cfg.dataset)
    ref_traj = read_trajectory(reference) if reference is not None else None  # fail before the runs
    if ref_traj is not None and dataset.info.gt_poses is not None:
        log.warning("%s: the data has ground truth; --reference %s is not used", data, reference)
        ref_traj = reference = None
    # Warm both systems up (imports, thread pools, allocator) so neither pays it in its timing.
    kiss_range = cfg.dataset.depth_max if is_rgbd(dataset) else None  # depth clouds: kiss-icp at room scale
    run_dataset(open_dataset(data, cfg.dataset), cfg, progress=False, max_frames=WARMUP_FRAMES)
    run_kiss_icp(open_dataset(data, cfg.dataset), progress=False, max_frames=WARMUP_FRAMES, max_range=kiss_range)
    result = run_dataset(dataset, cfg, progress=progress)
    report = write_run(out_dir, result, cfg, dataset.info.name)
    kiss_traj, kiss_busy = run_kiss_icp(open_dataset(data, cfg.dataset), progress=progress, max_range=kiss_range)
    write_tum(out_dir / "kiss_icp_tum.txt", kiss_traj)
    gt = result.gt
    if gt is None and ref_traj is not None:
        gt = _reference_for(ref_traj, result, reference, len(dataset) + cfg.dataset.start_frame)
    systems = {
        "flockmap": _system_entry(result.trajectory, result.runtime_s, gt, cfg),
        "kiss-icp": _system_entry(kiss_traj, kiss_busy, gt, cfg),
    }
    if result.backend is not None:
        before = evaluate_against_gt(gt, result.odometry, cfg)
        systems["flockmap"].update({
            "loops": result.backend.stats.loops_accepted,
            "loops_rejected": result.backend.stats.loops_rejected,
            "ate_before_loop_closure_m": before.ate.rmse if before else None,
            "false_loops": report["loops"]["false"],
        })
    fps_f, fps_k = systems["flockmap"]["fps"], systems["kiss-icp"]["fps"]
    summary = {
        "dataset": dataset.info.name,
        "format": dataset.info.format,
        "has_ground_truth": gt is not None,
        "reference": None if reference is None else str(reference),
        "systems": systems,
        "fps_ratio_flockmap_over_kiss": fps_f / fps_k if fps_f and fps_k else None,
        "rpe_delta": cfg.evaluation.rpe_delta,
        "kiss_icp_max_range_m": kiss_range,
        "flockmap_report": report,
    }
    atomic_write_json(out_dir / "compare.json", summary)
    atomic_write_text(out_dir / "compare.md", compare_markdown(summary))
    plot_trajectories(out_dir / "trajectories.png", {"flockmap": result.trajectory, "kiss-icp": kiss_traj}, gt,
                      cfg.evaluation.max_time_diff)
    return summary


def _reference_for(ref: Trajectory, result, path, frames: int) -> Trajectory:
    """An untimed reference (a Redwood ``.log``: pose k is frame k) on a frame-indexed run of a
    dataset of ``frames`` frames: the reference's poses of the frames that ran, at the run's
    timestamps, so skipped frames cannot shift the pairing. It must hold one pose per frame of the
    dataset (another length is another sequence). Anything else is associated as it is."""
    ids = getattr(result, "frame_indices", None)
    if ref.timestamps is not None or ids is None or not getattr(result, "frame_indexed", False):
        return ref
    if len(ref) != frames:
        raise EvaluationError(f"{path}: has {len(ref)} poses for a dataset of {frames} frames: not this sequence's")
    return Trajectory(ref.poses[ids], result.trajectory.timestamps)


def _fmt(x, spec: str) -> str:
    return "n/a" if x is None else format(x, spec)


def compare_markdown(summary: dict) -> str:
    rows = [
        f"# flockmap vs kiss-icp on `{summary['dataset']}`",
        "",
        "| system | frames | ATE RMSE [m] | RPE trans RMSE [m] | RPE rot RMSE [deg] | fps |",
        "|---|---|---|---|---|---|",
    ]
    for name in SYSTEMS:
        s = summary["systems"][name]
        rows.append(
            f"| {name} | {s['frames']} | {_fmt(s['ate_rmse_m'], '.3f')} | {_fmt(s['rpe_trans_rmse_m'], '.4f')} "
            f"| {_fmt(s['rpe_rot_rmse_deg'], '.3f')} | {_fmt(s['fps'], '.1f')} |"
        )
    f = summary["systems"]["flockmap"]
    if "loops" in f:
        judged = "" if f.get("false_loops") is None else f" ({f['false_loops']} false by the ground truth)"
        rows += ["", f"flockmap loop closure: {f['loops']} loops accepted{judged}, {f['loops_rejected']} candidates "
                 f"rejected; ATE {_fmt(f['ate_before_loop_closure_m'], '.3f')} m before, {_fmt(f['ate_rmse_m'], '.3f')} m after."]
    if summary.get("reference"):
        rows += ["", f"Accuracy is against the reference trajectory `{summary['reference']}` (not ground truth)."]
    if summary.get("kiss_icp_max_range_m"):
        rows += ["", f"kiss-icp ran on the depth clouds (as its TUM loader does) with max_range "
                     f"{summary['kiss_icp_max_range_m']:g} m, and every other length of its config scaled from its 100 m "
                     "defaults alike (voxel, initial threshold, minimum motion)."]
    ratio = summary.get("fps_ratio_flockmap_over_kiss")
    rows += ["", f"Throughput ratio flockmap / kiss-icp: {_fmt(ratio, '.2f')} (same process, loading excluded)."]
    if not summary["has_ground_truth"]:
        rows.append("No ground truth: accuracy columns are n/a.")
    else:
        rows.append(f"ATE after SE(3) Umeyama alignment; RPE at a delta of {summary['rpe_delta']} frame(s) "
                    "(evo's definitions).")
    return "\n".join(rows) + "\n"


def plot_trajectories(path: Path, estimates: dict[str, Trajectory], gt: Trajectory | None, max_time_diff: float) -> Path:
    """Top view of each estimate (SE(3)-aligned onto the ground truth, or onto the first estimate)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 7), dpi=120)
    ref = gt if gt is not None else next(iter(estimates.values()))
    if gt is not None:
        ax.plot(gt.positions[:, 0], gt.positions[:, 1], "k-", lw=2.0, label="ground truth")
    for (name, traj), color in zip(estimates.items(), ["tab:red", "tab:blue", "tab:green"]):
        T = np.eye(4)
        if traj is not ref:
            try:
                T = evaluate(ref, traj, align="se3", max_time_diff=max_time_diff).T_ref_est
            except EvaluationError:  # nothing to align (a sequence at rest): drawn as it is
                pass
        xy = traj.positions @ T[:3, :3].T + T[:3, 3]
        ax.plot(xy[:, 0], xy[:, 1], "-", color=color, lw=1.2, label=name)
    ax.plot(*ref.positions[0, :2], "go", ms=8, label="start")
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.grid(alpha=0.3)
    ax.legend(loc="best")
    ax.set_title("Trajectories, top view" + (" (aligned to ground truth)" if gt is not None else ""))
    fig.tight_layout()
    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp)
    plt.close(fig)
    return path


def _run_kiss(dataset, cfg: FlockmapConfig, max_frames: int | None = None, progress: bool = False):
    kiss_range = cfg.dataset.depth_max if is_rgbd(dataset) else None  # depth clouds: kiss-icp at room scale
    return run_kiss_icp(dataset, progress=progress, max_frames=max_frames, max_range=kiss_range)


#: every system of SYSTEMS but flockmap: ``runner(dataset, cfg, max_frames, progress) -> (Trajectory,
#: busy seconds)``, as ``compare`` runs it; ``flockmap sweep`` runs whatever is listed here
BASELINE_RUNNERS = {"kiss-icp": _run_kiss}
