"""``flockmap experiment fig8``: the paper's Fig. 8, ATE and RPE of flockmap against the baselines.

On a dataset with ground truth, flockmap and every baseline (by default kiss-icp, plus KISS-SLAM
and the small_gicp odometry when they are installed) run on the same frames in one process, warmed
up and timed alike (:func:`flockmap.experiments.compare.run_system`). ``fig8.png``:

- (a) a top view of the ground truth and every estimate (each SE(3)-aligned onto the ground
  truth, as its ATE is), with an inset of the absolute position error along the distance travelled;
- (b) ATE and RPE bars, with flockmap's reduction against kiss-icp and against the best baseline.

The paper reports a 32.7% ATE and 33.3% RPE reduction against PV-LIO, a LiDAR-inertial odometry.
kiss-icp is a LiDAR-only stand-in for it, so beating kiss-icp says little on its own: the
reduction against the best baseline (``best_baseline``, ``ate_reduction_vs_best_pct``) is the
honest figure, and ``fig8.json`` states both.

``--sizes 50,100,150`` (no DATA) simulates each seeded world into a temporary folder, makes one
figure per world in ``<size>m/`` and a summary of all of them.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np

from flockmap.baselines.registry import installed_baselines, parse_baselines
from flockmap.config import FlockmapConfig, start_results_folder
from flockmap.datasets.registry import open_dataset
from flockmap.errors import EvaluationError
from flockmap.export.results import evaluate_against_gt
from flockmap.io.atomic import atomic_write_figure, atomic_write_json, atomic_write_text
from flockmap.io.trajectory import write_tum
from flockmap.pipeline import is_rgbd
from flockmap.experiments.compare import FLOCKMAP, SYSTEM_COLORS, WARMUP_FRAMES, run_system

PAPER = {"ate_reduction_pct": 32.7, "rpe_reduction_pct": 33.3}
SIZES = (50, 100, 150)
#: tried in this order by default (kiss-icp always; the others when installed and applicable)
DEFAULT_FIG8_BASELINES = ("kiss-icp", "kiss-slam", "gicp")


def default_baselines(rgbd: bool = False) -> tuple[str, ...]:
    """kiss-icp, and KISS-SLAM and gicp when their packages are installed (KISS-SLAM not on depth data)."""
    have = set(installed_baselines())
    return tuple(n for n in DEFAULT_FIG8_BASELINES
                 if n == "kiss-icp" or (n in have and not (rgbd and n == "kiss-slam")))


def _reduction_pct(ours: float | None, theirs: float | None) -> float | None:
    if ours is None or theirs is None or theirs <= 0:
        return None
    return 100.0 * (1.0 - ours / theirs)


def _distance_travelled(positions: np.ndarray) -> np.ndarray:
    steps = np.linalg.norm(np.diff(positions, axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(steps)])


def run_fig8(data: str | Path, cfg: FlockmapConfig, out_dir: str | Path, baselines=None,
             progress: bool = True, max_frames: int | None = None, title: str | None = None) -> dict:
    """flockmap and ``baselines`` (names or ``"a,b"``; default :func:`default_baselines`) on
    ``data``; writes fig8.json, fig8.png, config.yaml and each system's ``<system>_tum.txt``."""
    out_dir = Path(out_dir)
    dataset = open_dataset(data, cfg.dataset)
    rgbd = is_rgbd(dataset)
    names = parse_baselines(baselines if baselines is not None else default_baselines(rgbd), rgbd=rgbd)
    if dataset.info.gt_poses is None:
        raise EvaluationError(f"{data}: Fig. 8 needs ground truth, and this dataset has none")
    systems_run = (FLOCKMAP, *names)
    for name in systems_run:  # warm-up: imports, thread pools, allocators
        run_system(name, data, cfg, progress=False, max_frames=WARMUP_FRAMES)
    runs = {name: run_system(name, data, cfg, progress=progress, max_frames=max_frames) for name in systems_run}
    gt = runs[FLOCKMAP].result.gt
    if gt is None:
        raise EvaluationError(f"{data}: Fig. 8 needs ground truth for every frame")
    evals, systems = {}, {}
    for name, r in runs.items():
        ev = evaluate_against_gt(gt, r.trajectory, cfg)
        if ev is None:
            raise EvaluationError(f"{data}: {name}'s trajectory cannot be evaluated against the ground truth "
                                  "(too short, or at rest)")
        evals[name] = ev
        systems[name] = {
            "ate_rmse_m": ev.ate.rmse, "ate_mean_m": ev.ate.mean, "ate_median_m": ev.ate.median,
            "ate_max_m": ev.ate.max, "rpe_trans_rmse_m": ev.rpe_trans_rmse, "rpe_rot_rmse_deg": ev.rpe_rot_rmse_deg,
            "fps": len(r.trajectory) / r.busy_s if r.busy_s > 0 else None, "frames": len(r.trajectory),
            "runtime_s": r.busy_s, **{k: v for k, v in r.info.items() if k != "max_range_m"},
        }
    f = systems[FLOCKMAP]
    kiss = systems.get("kiss-icp")
    best = min(names, key=lambda n: systems[n]["ate_rmse_m"])
    best_rpe = min(names, key=lambda n: systems[n]["rpe_trans_rmse_m"])
    summary = {
        "dataset": dataset.info.name,
        "frames": f["frames"],
        "systems": systems,
        "baselines": list(names),
        "ate_reduction_pct": _reduction_pct(f["ate_rmse_m"], kiss and kiss["ate_rmse_m"]),
        "rpe_reduction_pct": _reduction_pct(f["rpe_trans_rmse_m"], kiss and kiss["rpe_trans_rmse_m"]),
        "best_baseline": best,
        "ate_reduction_vs_best_pct": _reduction_pct(f["ate_rmse_m"], systems[best]["ate_rmse_m"]),
        "best_baseline_rpe": best_rpe,
        "rpe_reduction_vs_best_pct": _reduction_pct(f["rpe_trans_rmse_m"], systems[best_rpe]["rpe_trans_rmse_m"]),
        "paper": dict(PAPER),
        "rpe_delta": cfg.evaluation.rpe_delta,
        "note": "kiss-icp is a LiDAR-only stand-in for the paper's LiDAR-inertial PV-LIO; the reduction "
                "against the best baseline is the honest figure",
    }
    red_a, red_r = summary["ate_reduction_pct"], summary["rpe_reduction_pct"]
    summary["meets_paper_vs_kiss_icp"] = (None if red_a is None or red_r is None else
                                          bool(red_a >= PAPER["ate_reduction_pct"] and red_r >= PAPER["rpe_reduction_pct"]))
    start_results_folder(out_dir, cfg)
    for name, r in runs.items():
        write_tum(out_dir / (name.replace("-", "_") + "_tum.txt"), r.trajectory)
    atomic_write_json(out_dir / "fig8.json", summary)
    atomic_write_text(out_dir / "fig8.md", fig8_markdown(summary))
    plot_fig8(out_dir / "fig8.png", summary, gt, runs, evals, title or dataset.info.name)
    return summary


def run_fig8_sizes(sizes, cfg: FlockmapConfig, out_dir: str | Path, seed: int | None = None, baselines=None,
                   progress: bool = True, max_frames: int | None = None) -> dict:
    """Simulate each seeded world of ``sizes`` (m) and run :func:`run_fig8` on it into
    ``out_dir/<size>m``; the simulations go to a temporary folder (about 0.45 GB per 1000 scans)."""
    from flockmap.simulator import simulate

    out_dir = Path(out_dir)
    parse_baselines(baselines if baselines is not None else default_baselines(), rgbd=False)  # before any work
    worlds = {}
    for size in sizes:
        sim_cfg = cfg.simulator.model_copy(update={"size": int(size), **({} if seed is None else {"seed": int(seed)})})
        with tempfile.TemporaryDirectory(prefix=f"flockmap-fig8-{size}m-") as tmp:
            sim = Path(tmp) / f"sim{size}"
            simulate(sim_cfg, sim, max_frames=max_frames, progress=progress)
            s = run_fig8(sim, cfg, out_dir / f"{size}m", baselines=baselines, progress=progress,
                         title=f"{size} m world, seed {sim_cfg.seed}")
        s["world"] = {"size_m": int(size), "seed": int(sim_cfg.seed), "repetitive": bool(sim_cfg.repetitive)}
        worlds[str(size)] = s
    summary = {"sizes": [int(s) for s in sizes], "worlds": worlds, "paper": dict(PAPER),
               "meets_paper_vs_kiss_icp_on_every_world": all(w["meets_paper_vs_kiss_icp"] for w in worlds.values())}
    atomic_write_json(out_dir / "fig8.json", summary)
    atomic_write_text(out_dir / "fig8.md", "\n".join(fig8_markdown(w) for w in worlds.values()))
    return summary


def _pct(x) -> str:
    return "n/a" if x is None else f"{x:+.1f}%"


def fig8_markdown(s: dict) -> str:
    rows = [f"# Fig. 8 on `{s['dataset']}` ({s['frames']} frames)", "",
            "| system | ATE RMSE [m] | RPE trans RMSE [m] | RPE rot RMSE [deg] | fps |", "|---|---|---|---|---|"]
    for name, v in s["systems"].items():
        rows.append(f"| {name} | {v['ate_rmse_m']:.4f} | {v['rpe_trans_rmse_m']:.4f} | {v['rpe_rot_rmse_deg']:.3f} "
                    f"| {'n/a' if v['fps'] is None else format(v['fps'], '.1f')} |")
    rows += ["",
             f"flockmap's reduction against kiss-icp: ATE {_pct(s['ate_reduction_pct'])}, RPE "
             f"{_pct(s['rpe_reduction_pct'])} (paper, against PV-LIO: {s['paper']['ate_reduction_pct']}% / "
             f"{s['paper']['rpe_reduction_pct']}%).",
             f"Against the best baseline: ATE {_pct(s['ate_reduction_vs_best_pct'])} vs {s['best_baseline']}, "
             f"RPE {_pct(s['rpe_reduction_vs_best_pct'])} vs {s['best_baseline_rpe']} (negative: the baseline is better).",
             "kiss-icp is a LiDAR-only stand-in for the paper's LiDAR-inertial PV-LIO; the reduction against the "
             "best baseline is the honest figure.", ""]
    return "\n".join(rows)


def plot_fig8(path: Path, summary: dict, gt, runs: dict, evals: dict, title: str) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(runs)
    colors = dict(zip(names, SYSTEM_COLORS))
    fig = plt.figure(figsize=(14, 7), dpi=110)
    grid = fig.add_gridspec(2, 2, width_ratios=[1.5, 1.0])
    ax = fig.add_subplot(grid[:, 0])
    ax.plot(gt.positions[:, 0], gt.positions[:, 1], "k-", lw=2.4, label="ground truth", zorder=1)
    for z, name in enumerate(names):
        T = evals[name].T_ref_est
        xy = runs[name].trajectory.positions @ T[:3, :3].T + T[:3, 3]
        ax.plot(xy[:, 0], xy[:, 1], "-", color=colors[name], lw=1.1, label=name, zorder=2 + z)
    ax.plot(*gt.positions[0, :2], "go", ms=7, label="start", zorder=10)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.grid(alpha=0.3)
    ax.legend(loc="upper left", fontsize=8)
    ax.set_title(f"(a) trajectories, top view, aligned to ground truth: {title}")
    inset = ax.inset_axes([0.58, 0.04, 0.40, 0.28])
    dist = _distance_travelled(gt.positions)
    for name in names:
        err = evals[name].ate_errors
        inset.plot(dist[: len(err)], np.maximum(err, 1e-4), "-", color=colors[name], lw=0.9)
    inset.set_yscale("log")  # centimetres and metres on one axis: a baseline's spike hides nothing
    inset.set_xlabel("distance travelled [m]", fontsize=7)
    inset.set_ylabel("position error [m], log", fontsize=7)
    inset.tick_params(labelsize=6)
    inset.grid(alpha=0.3)
    inset.patch.set_alpha(0.9)
    # (b): the bars, with flockmap's reductions printed
    for row, (key, label, red_k, red_b, best_key) in enumerate((
            ("ate_rmse_m", "ATE RMSE [m]", "ate_reduction_pct", "ate_reduction_vs_best_pct", "best_baseline"),
            ("rpe_trans_rmse_m", "RPE trans RMSE [m]", "rpe_reduction_pct", "rpe_reduction_vs_best_pct",
             "best_baseline_rpe"))):
        bx = fig.add_subplot(grid[row, 1])
        vals = [summary["systems"][n][key] for n in names]
        bars = bx.bar(names, vals, color=[colors[n] for n in names])
        bx.bar_label(bars, labels=[f"{v:.3f}" for v in vals], fontsize=8)
        bx.set_ylabel(label)
        bx.set_ylim(0, max(vals) * 1.35)
        bx.tick_params(axis="x", labelsize=8)
        bx.grid(axis="y", alpha=0.3)
        paper = summary["paper"][red_k]
        text = (f"flockmap vs kiss-icp: {_pct(summary[red_k])} (paper {paper}% reduction)\n"
                f"flockmap vs best ({summary[best_key]}): {_pct(summary[red_b])}")
        bx.text(0.02, 0.97, text, transform=bx.transAxes, va="top", fontsize=8,
                bbox={"facecolor": "white", "alpha": 0.85, "edgecolor": "0.7"})
        if row == 0:
            bx.set_title("(b) accuracy; +x% = flockmap's error x% lower")
    atomic_write_figure(fig, path)
    return path
