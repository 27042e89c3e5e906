"""flockmap, its LiDAR-only ablation and the comparison baselines on the same frames, in one process.

Systems (``compare_systems()``; ``flockmap.baselines`` holds the baselines):

- ``flockmap``: the full system (IMU fusion when the data has one, the loop-closing back end);
- ``flockmap-lidar-only`` (LiDAR data): the ablation with no IMU (``ekf.use_imu: false``) and no
  back end (``backend.enabled: false``), fed what kiss-icp is fed;
- the baselines chosen with ``baselines`` (``kiss-icp`` by default; ``kiss-slam``, ``gicp``).

Every system is warmed up on the first frames, then timed alike: busy time per frame, loading
excluded; its fps is frames / busy time.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from flockmap.baselines.registry import DEFAULT_BASELINES, baseline_names, parse_baselines, run_baseline
from flockmap.config import FlockmapConfig
from flockmap.datasets.registry import open_dataset
from flockmap.errors import EvaluationError
from flockmap.evaluation.metrics import evaluate
from flockmap.io.atomic import atomic_write_figure, atomic_write_json, atomic_write_text
from flockmap.export.results import evaluate_against_gt
from flockmap.pipeline import is_rgbd, run_dataset, write_run
from flockmap.io.trajectory import Trajectory, read_trajectory, write_tum

log = logging.getLogger(__name__)
FLOCKMAP = "flockmap"
LIDAR_ONLY = "flockmap-lidar-only"
#: flockmap's own rows (the baselines follow them)
FLOCKMAP_SYSTEMS = (FLOCKMAP, LIDAR_ONLY)
WARMUP_FRAMES = 10


def compare_systems() -> tuple[str, ...]:
    """Every system ``compare`` knows: flockmap, its LiDAR-only ablation, then each baseline."""
    return (*FLOCKMAP_SYSTEMS, *baseline_names())


def lidar_only_config(cfg: FlockmapConfig) -> FlockmapConfig:
    """``cfg`` with no IMU fusion and no back end: flockmap's scan-to-map odometry alone."""
    return cfg.model_copy(update={"ekf": cfg.ekf.model_copy(update={"use_imu": False}),
                                  "backend": cfg.backend.model_copy(update={"enabled": False})})


@dataclass
class SystemRun:
    """One system's run over a dataset: its poses, busy time, and (flockmap) its full result."""

    name: str
    trajectory: Trajectory
    busy_s: float
    info: dict = field(default_factory=dict)
    result: object | None = None  # flockmap's RunResult / RgbdRunResult


def baseline_max_range(dataset, cfg: FlockmapConfig) -> float | None:
    """The range every baseline's lengths scale to: the depth camera's on RGB-D data, else None
    (each LiDAR baseline's own defaults)."""
    return cfg.dataset.depth_max if is_rgbd(dataset) else None


def run_system(name: str, data: str | Path, cfg: FlockmapConfig, progress: bool = True,
               max_frames: int | None = None) -> SystemRun:
    """Run one system of :func:`compare_systems` over ``data`` (a fresh reader each time)."""
    dataset = open_dataset(data, cfg.dataset)
    if name in FLOCKMAP_SYSTEMS:
        c = lidar_only_config(cfg) if name == LIDAR_ONLY else cfg
        res = run_dataset(dataset, c, progress=progress, desc=name, max_frames=max_frames)
        return SystemRun(name, res.trajectory, res.runtime_s, result=res)
    b = run_baseline(name, dataset, progress=progress, max_frames=max_frames,
                     max_range=baseline_max_range(dataset, cfg))
    return SystemRun(name, b.trajectory, b.busy_s, dict(b.info))


def resolve_systems(data: str | Path, cfg: FlockmapConfig, baselines=DEFAULT_BASELINES,
                    ablation: bool = True) -> tuple[str, ...]:
    """The systems a comparison on ``data`` runs, checked before any work: flockmap, the
    LiDAR-only ablation (LiDAR data, ``ablation``), then ``baselines`` (names or ``"a,b"``)."""
    rgbd = is_rgbd(open_dataset(data, cfg.dataset))
    names = parse_baselines(baselines, rgbd=rgbd)
    return (FLOCKMAP, *(() if rgbd or not ablation else (LIDAR_ONLY,)), *names)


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


def _tum_name(name: str) -> str:
    return name.replace("-", "_") + "_tum.txt"


def compare(data: str | Path, cfg: FlockmapConfig, out_dir: str | Path, progress: bool = True,
            reference: str | Path | None = None, baselines=DEFAULT_BASELINES) -> dict:
    """Run every system on ``data``; write flockmap's run files, each other system's trajectory
    (``<system>_tum.txt``), compare.{json,md} and trajectories.png.

    ``baselines``: names of :func:`flockmap.baselines.baseline_names` (a list or ``"kiss-icp,gicp"``).
    ``reference``: a trajectory file (TUM, KITTI or Redwood ``.log``) to measure every system
    against when the dataset has no ground truth of its own (e.g. ICL-NUIM micro against Open3D's
    estimate)."""
    out_dir = Path(out_dir)
    dataset = open_dataset(data, cfg.dataset)
    systems_run = resolve_systems(data, cfg, baselines)  # fail before the runs
    ref_traj = read_trajectory(reference) if reference is not None else None
    if ref_traj is not None and dataset.info.gt_poses is not None:
        log.warning("%s: the data has ground truth; --reference %s is not used", data, reference)
        ref_traj = reference = None
    # Warm every system up (imports, thread pools, allocator) so none pays it in its timing.
    for name in systems_run:
        run_system(name, data, cfg, progress=False, max_frames=WARMUP_FRAMES)
    runs = {name: run_system(name, data, cfg, progress=progress) for name in systems_run}
    result = runs[FLOCKMAP].result
    report = write_run(out_dir, result, cfg, dataset.info.name)
    for name, r in runs.items():
        if name != FLOCKMAP:
            write_tum(out_dir / _tum_name(name), r.trajectory)
    gt = result.gt
    if gt is None and ref_traj is not None:
        gt = _reference_for(ref_traj, result, reference, len(dataset) + cfg.dataset.start_frame)
    systems = {}
    for name, r in runs.items():
        systems[name] = _system_entry(r.trajectory, r.busy_s, gt, cfg)
        systems[name].update({k: v for k, v in r.info.items() if k != "max_range_m"})
    if result.backend is not None:
        before = evaluate_against_gt(gt, result.odometry, cfg)
        systems[FLOCKMAP].update({
            "loops": result.backend.stats.loops_accepted,
            "loops_rejected": result.backend.stats.loops_rejected,
            "ate_before_loop_closure_m": before.ate.rmse if before else None,
            "false_loops": report["loops"]["false"],
        })
    fps_f = systems[FLOCKMAP]["fps"]
    fps_k = systems.get("kiss-icp", {}).get("fps")
    summary = {
        "dataset": dataset.info.name,
        "format": dataset.info.format,
        "has_ground_truth": gt is not None,
        "reference": None if reference is None else str(reference),
        "systems": systems,
        "baselines": [n for n in systems_run if n not in FLOCKMAP_SYSTEMS],
        "fps_ratio_flockmap_over_kiss": fps_f / fps_k if fps_f and fps_k else None,
        "rpe_delta": cfg.evaluation.rpe_delta,
        "kiss_icp_max_range_m": baseline_max_range(dataset, cfg),
        "flockmap_report": report,
    }
    atomic_write_json(out_dir / "compare.json", summary)
    atomic_write_text(out_dir / "compare.md", compare_markdown(summary))
    plot_trajectories(out_dir / "trajectories.png", {n: r.trajectory for n, r in runs.items()}, gt,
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
        f"# flockmap vs {', '.join(summary.get('baselines') or ['kiss-icp'])} on `{summary['dataset']}`",
        "",
        "| system | frames | ATE RMSE [m] | RPE trans RMSE [m] | RPE rot RMSE [deg] | fps |",
        "|---|---|---|---|---|---|",
    ]
    for name, s in summary["systems"].items():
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
        rows += ["", f"The baselines ran on the depth clouds (as kiss-icp's TUM loader does) with max_range "
                     f"{summary['kiss_icp_max_range_m']:g} m, and every other length of their configs scaled from "
                     "their 100 m defaults alike (kiss-icp: voxel, initial threshold, minimum motion; gicp: "
                     "downsampling, voxel, correspondence gate)."]
    if LIDAR_ONLY in summary["systems"]:
        rows += ["", f"`{LIDAR_ONLY}`: flockmap with no IMU (`ekf.use_imu: false`) and no back end "
                     "(`backend.enabled: false`), fed what kiss-icp is fed."]
    if "kiss-slam" in summary["systems"]:
        rows += ["", f"kiss-slam closed {summary['systems']['kiss-slam'].get('closures', 0)} loop(s) "
                     f"over {summary['systems']['kiss-slam'].get('local_maps', 0)} local map(s)."]
    ratio = summary.get("fps_ratio_flockmap_over_kiss")
    rows += ["", f"Throughput ratio flockmap / kiss-icp: {_fmt(ratio, '.2f')} (same process, loading excluded)."]
    if not summary["has_ground_truth"]:
        rows.append("No ground truth: accuracy columns are n/a.")
    else:
        rows.append(f"ATE after SE(3) Umeyama alignment; RPE at a delta of {summary['rpe_delta']} frame(s) "
                    "(evo's definitions).")
    return "\n".join(rows) + "\n"


#: one colour per system, in compare_systems() order and beyond
SYSTEM_COLORS = ("tab:red", "tab:orange", "tab:blue", "tab:purple", "tab:green", "tab:brown", "tab:pink", "tab:olive")


def plot_trajectories(path: Path, estimates: dict[str, Trajectory], gt: Trajectory | None, max_time_diff: float) -> Path:
    """Top view of each estimate (SE(3)-aligned onto the ground truth, or onto the first estimate)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 7), dpi=120)
    ref = gt if gt is not None else next(iter(estimates.values()))
    if gt is not None:
        ax.plot(gt.positions[:, 0], gt.positions[:, 1], "k-", lw=2.0, label="ground truth")
    for (name, traj), color in zip(estimates.items(), SYSTEM_COLORS):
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
    atomic_write_figure(fig, path)
    return path
