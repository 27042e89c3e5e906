"""``flockmap experiment dynamic --fractions 0,0.1,0.3``: SLAM in a city whose traffic moves.

For each fraction F, one seeded world (the same streets, buildings and tour for every F) is
simulated with about F of the LiDAR returns on moving cars and pedestrians
(:mod:`flockmap.simulator.movers`), into a temporary folder; flockmap and kiss-icp run on it in
this process. Per fraction and system: ATE and RPE against the ground truth and the ATE's growth
over the same system's at F = 0; for flockmap also the ghost fraction
(:mod:`flockmap.evaluation.ghosts`) and the map's precision against the static world: the share
of the final map's points (SE(3)-aligned with the trajectory's ATE alignment) within
``PRECISION_VOXELS`` map voxels of the world mesh's surface, before and after the
visibility-based removal. Every row also splits the ATE into its horizontal and vertical parts
(the world's z is up).

``oracle=True`` (``--oracle``) adds a row per moving fraction, ``flockmap-oracle``: flockmap on the
same scans with every labelled moving return deleted before it sees them. The labels are the
simulator's ground truth, so this is no mode of the mapper but the bound on what any moving-point
segmentation could give: what it leaves of the growth is the static structure the movers hide.
Its growth is against flockmap's static run. Writes ``dynamic.json``, ``dynamic.png`` and
``config.yaml``.
"""

from __future__ import annotations

import dataclasses
import tempfile
from pathlib import Path

import numpy as np

from flockmap.baselines.kiss import run_kiss_icp
from flockmap.config import FlockmapConfig, start_results_folder
from flockmap.datasets.base import DerivedDataset
from flockmap.datasets.registry import open_dataset
from flockmap.errors import ConfigError
from flockmap.export.results import evaluate_against_gt
from flockmap.geometry import se3
from flockmap.io.atomic import atomic_write_figure, atomic_write_json, finite_or_none
from flockmap.mapping.voxel_map import VoxelMap
from flockmap.pipeline import run_dataset
from flockmap.simulator import simulate

PRECISION_VOXELS = 2  # a map point within this many map voxels of the world's surface is right
PAPER = {"claim": "SLAM error grows 2-3x when more than 30% of the scene moves (cited, no numbers of its own)",
         "error_growth_at_30pct": [2.0, 3.0]}
TARGETS = {"ate_growth_at_30pct_max": 1.5, "ghost_fraction_at_30pct_max": 0.05}


def _precision(points: np.ndarray, T_ref_est: np.ndarray, world_ply: Path, tol_m: float) -> float | None:
    import open3d as o3d

    if len(points) == 0:
        return None
    mesh = o3d.io.read_triangle_mesh(str(world_ply))
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    pts = se3.transform_points(T_ref_est, points).astype(np.float32)
    d = scene.compute_distance(o3d.core.Tensor(pts)).numpy()
    return float(np.mean(d <= tol_m))


def _row(fraction: float, measured: float, system: str, ev, extra: dict | None = None) -> dict:
    horizontal, vertical = (None, None) if ev is None else (finite_or_none(v) for v in ev.ate_axes_rmse())
    row = {"fraction_target": fraction, "fraction_measured": measured, "system": system,
           "ate_rmse_m": None if ev is None else finite_or_none(ev.ate.rmse),
           "ate_horizontal_rmse_m": horizontal, "ate_vertical_rmse_m": vertical,
           "rpe_trans_rmse_m": None if ev is None else finite_or_none(ev.rpe_trans_rmse)}
    row.update(extra or {})
    return row


def _without_movers(dataset) -> DerivedDataset:
    """A labelled dataset's frames with every moving return deleted (the oracle's input)."""

    def frames():
        for f in dataset:
            if f.dynamic is None:
                yield f
                continue
            keep = ~np.asarray(f.dynamic, dtype=bool)
            yield dataclasses.replace(
                f, points=f.points[keep], dynamic=None,
                intensity=None if f.intensity is None else f.intensity[keep],
                point_times=None if f.point_times is None else f.point_times[keep])
    return DerivedDataset(dataset.info, frames, len(dataset))


def run_dynamic(fractions: list[float], cfg: FlockmapConfig, out_dir: str | Path, size: int = 50, seed: int = 0,
                max_frames: int | None = None, progress: bool = True, oracle: bool = False) -> dict:
    """Every fraction's flockmap and kiss-icp runs (and with ``oracle`` flockmap's on the scans
    without their labelled movers) on the seeded ``size`` m world; returns the summary."""
    if not fractions:
        raise ConfigError("--fractions: give at least one fraction")
    fractions = sorted(set(float(f) for f in fractions))
    out_dir = Path(out_dir)
    sim_base = cfg.simulator.model_copy(update={"size": size, "seed": seed})
    voxel = cfg.map.voxel_size
    rows: list[dict] = []
    with tempfile.TemporaryDirectory(prefix="flockmap-dynamic-") as tmp:
        for f in fractions:
            data = Path(tmp) / f"dynamic-{f:g}"
            simulate(sim_base.model_copy(update={"dynamic": f}), data, max_frames=max_frames, progress=progress)
            ds = open_dataset(data, cfg.dataset)
            measured = 0.0
            if f > 0:
                import yaml

                measured = float(yaml.safe_load((data / "meta.yaml").read_text())["dynamic_fraction"])
            res = run_dataset(ds, cfg, progress=progress, desc=f"flockmap F={f:g}")
            ev = evaluate_against_gt(res.gt, res.trajectory, cfg)
            extra = {"ghost_fraction": None, "map_points": len(res.voxel_map)}
            if res.ghosts is not None:
                extra.update({k: res.ghosts[k] for k in ("ghost_fraction", "integrated_voxels", "surviving_voxels")})
            if ev is not None:
                tol = PRECISION_VOXELS * voxel
                extra["map_precision"] = _precision(res.voxel_map.points, ev.T_ref_est, data / "world.ply", tol)
                if res.backend is not None:
                    before = VoxelMap(voxel)
                    before.integrate(res.backend.map_points())
                    extra["map_precision_no_removal"] = _precision(before.points, ev.T_ref_est, data / "world.ply", tol)
            rows.append(_row(f, measured, "flockmap", ev, extra))
            if oracle and f > 0:
                res_o = run_dataset(_without_movers(ds), cfg, progress=progress, desc=f"flockmap-oracle F={f:g}")
                rows.append(_row(f, measured, "flockmap-oracle", evaluate_against_gt(res_o.gt, res_o.trajectory, cfg)))
            traj, _ = run_kiss_icp(ds, progress=progress)
            rows.append(_row(f, measured, "kiss-icp", evaluate_against_gt(res.gt, traj, cfg)))
    for system in ("flockmap", "kiss-icp", "flockmap-oracle"):
        mine = [r for r in rows if r["system"] == system]
        static = "flockmap" if system == "flockmap-oracle" else system  # without movers the oracle is flockmap
        base = next((r["ate_rmse_m"] for r in rows if r["system"] == static and r["fraction_target"] == 0.0), None)
        for r in mine:
            r["ate_growth"] = (finite_or_none(r["ate_rmse_m"] / base)
                               if base and r["ate_rmse_m"] is not None else None)
    summary = {"size_m": size, "seed": seed, "frames": max_frames, "fractions": fractions, "oracle": oracle, "rows": rows,
               "precision_tolerance_m": PRECISION_VOXELS * voxel, "targets": TARGETS, "paper": PAPER}
    start_results_folder(out_dir, cfg)
    _plot(summary, out_dir / "dynamic.png")
    atomic_write_json(out_dir / "dynamic.json", summary)
    return summary


def _plot(summary: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 3.8), dpi=120)
    for system, colour in (("flockmap", "tab:blue"), ("kiss-icp", "tab:orange"), ("flockmap-oracle", "tab:purple")):
        mine = [r for r in summary["rows"] if r["system"] == system and r["ate_rmse_m"] is not None]
        if not mine:
            continue
        if system == "flockmap-oracle":  # from flockmap's static run, which it equals without movers
            mine = [r for r in summary["rows"] if r["system"] == "flockmap" and r["fraction_target"] == 0.0
                    and r["ate_rmse_m"] is not None] + mine
        x = [100 * r["fraction_target"] for r in mine]
        a.plot(x, [r["ate_rmse_m"] for r in mine], "o-", color=colour, label=f"{system} ATE")
        a.plot(x, [r["rpe_trans_rmse_m"] for r in mine], "s--", color=colour, alpha=0.6, label=f"{system} RPE")
    a.set_yscale("log")
    a.set_xlabel("returns on moving objects (%)")
    a.set_ylabel("m")
    a.set_title("(a) trajectory error")
    if a.get_legend_handles_labels()[0]:  # none when no run had an ATE (too few frames to align)
        a.legend(fontsize=7)
    fm = [r for r in summary["rows"] if r["system"] == "flockmap"]
    x = [100 * r["fraction_target"] for r in fm]
    b.plot(x, [100 * (r.get("ghost_fraction") or 0.0) for r in fm], "o-", color="tab:red", label="ghost fraction")
    b.plot(x, [100 * (r.get("map_precision") or 0.0) for r in fm], "s-", color="tab:green", label="map precision")
    b.plot(x, [100 * (r.get("map_precision_no_removal") or 0.0) for r in fm], "s:", color="tab:green",
           label="map precision, no removal")
    b.axhline(100 * summary["targets"]["ghost_fraction_at_30pct_max"], color="tab:red", ls="--", lw=1)
    b.set_xlabel("returns on moving objects (%)")
    b.set_ylabel("%")
    b.set_title("(b) flockmap's map")
    b.legend(fontsize=7)
    atomic_write_figure(fig, path)
