"""LiDAR throughput benchmark: flockmap's full system beside kiss-icp, in one process, warmed up.

The frames are read into memory first (loading is never timed). Each system first runs a
separate warm-up instance over the first ``warmup`` frames (thread pools, allocators, lazy
imports), then, ``repeats`` times, a fresh instance of each over every frame, the two interleaved
(the order alternating from repeat to repeat, so a drifting machine slows both alike); the busy time is the
per-frame work (flockmap: ``register_frame`` plus ``finish``, the back end's last optimisation
and map rebuild included; kiss-icp: ``register_frame``). Frames/s are medians over the repeats,
the ratio is of the medians (``fps_ratio_pairs``: each repeat's pair, and their median), and
ATE/RPE (evo's definitions, SE(3)-aligned) come from the last repeat. kiss-icp runs with its own defaults (``flockmap.baselines.kiss.kiss_config``) and
flockmap with the given config, each on all cores.
"""

from __future__ import annotations

import time
from itertools import islice

import numpy as np

from flockmap.config import FlockmapConfig
from flockmap.datasets.base import Dataset, DerivedDataset
from flockmap.evaluation.metrics import evaluate
from flockmap.io.trajectory import Trajectory


def _flockmap(frames, info, cfg: FlockmapConfig) -> tuple[Trajectory, float]:
    from flockmap.pipeline import run_dataset

    result = run_dataset(DerivedDataset.from_frames(info, frames), cfg, progress=False)  # fed as `flockmap run` feeds it
    return result.trajectory, result.runtime_s


def _kiss(frames) -> tuple[Trajectory, float]:
    from kiss_icp.kiss_icp import KissICP

    from flockmap.baselines.kiss import kiss_config

    kiss = KissICP(kiss_config())
    no_stamps = np.zeros(0)
    poses, busy = [], 0.0
    for f in frames:
        t0 = time.perf_counter()
        # the per-point times when the data has them, as `compare` gives them (kiss-icp deskews)
        kiss.register_frame(f.points, no_stamps if f.point_times is None else f.point_times)
        busy += time.perf_counter() - t0
        poses.append(np.array(kiss.last_pose, dtype=np.float64))
    return Trajectory(np.array(poses), np.array([f.timestamp for f in frames])), busy


def bench_lidar(dataset: Dataset, cfg: FlockmapConfig, frames: int | None = None, repeats: int = 3,
                warmup: int = 20, reference: Trajectory | None = None) -> dict:
    """``{"dataset", "frames", "repeats", "systems": {name: {"fps_median", "fps", "ate_rmse_m",
    "rpe_trans_rmse_m", "rpe_rot_rmse_deg"}}, "fps_ratio_flockmap_over_kiss", "fps_ratio_pairs",
    "fps_ratio_pairs_median"}``."""
    data = list(islice(dataset, frames))
    info = dataset.info
    gt = reference
    if gt is None and all(f.T_world_sensor_gt is not None for f in data):
        gt = Trajectory(np.array([f.T_world_sensor_gt for f in data]), np.array([f.timestamp for f in data]))
    runners = {"flockmap": lambda fr: _flockmap(fr, info, cfg), "kiss-icp": _kiss}
    out: dict = {"dataset": info.name, "frames": len(data),
                 "repeats": repeats, "warmup": warmup, "systems": {}}
    for run in runners.values():
        run(data[: max(2, min(warmup, len(data)))])
    # the repeats interleaved (flockmap, kiss-icp; then kiss-icp, flockmap; ...): a machine whose
    # speed drifts over minutes (a shared VM) then slows both alike, and each pair gives a ratio
    fps: dict[str, list[float]] = {name: [] for name in runners}
    trajs: dict[str, Trajectory] = {}
    for i in range(repeats):
        for name in (list(runners) if i % 2 == 0 else list(runners)[::-1]):
            trajs[name], busy = runners[name](data)
            fps[name].append(len(data) / busy)
    for name in runners:
        entry = {"fps_median": float(np.median(fps[name])), "fps": [round(x, 2) for x in fps[name]],
                 "ate_rmse_m": None, "rpe_trans_rmse_m": None, "rpe_rot_rmse_deg": None}
        traj = trajs[name]
        if gt is not None and len(gt) >= 3:
            ev = evaluate(Trajectory(gt.poses[: len(traj)], traj.timestamps), traj, align="se3")
            entry.update(ate_rmse_m=ev.ate.rmse, rpe_trans_rmse_m=ev.rpe_trans_rmse, rpe_rot_rmse_deg=ev.rpe_rot_rmse_deg)
        out["systems"][name] = entry
    pairs = [a / b for a, b in zip(fps["flockmap"], fps["kiss-icp"])]
    out["fps_ratio_pairs"] = [round(r, 3) for r in pairs]
    out["fps_ratio_pairs_median"] = float(np.median(pairs))
    s = out["systems"]
    out["fps_ratio_flockmap_over_kiss"] = s["flockmap"]["fps_median"] / s["kiss-icp"]["fps_median"]
    return out


def bench_table(result: dict) -> str:
    rows = [f"{'system':10s} {'fps (median)':>12s} {'ATE [m]':>9s} {'RPE [m]':>9s} {'RPE [deg]':>9s}"]
    for name, e in result["systems"].items():
        def f(x, spec):
            return format(x, spec) if x is not None else "-"
        rows.append(f"{name:10s} {e['fps_median']:12.1f} {f(e['ate_rmse_m'], '9.4f')} "
                    f"{f(e['rpe_trans_rmse_m'], '9.4f')} {f(e['rpe_rot_rmse_deg'], '9.3f')}")
    rows.append(f"fps ratio flockmap/kiss-icp: {result['fps_ratio_flockmap_over_kiss']:.2f} "
                f"({result['frames']} frames, median of {result['repeats']}, both warmed up, one process); "
                f"per interleaved pair: {', '.join(f'{r:.2f}' for r in result['fps_ratio_pairs'])} "
                f"(median {result['fps_ratio_pairs_median']:.2f})")
    return "\n".join(rows)
