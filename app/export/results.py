"""Writing a run's results folder: trajectories, map, snapshot, report, resolved config."""

from __future__ import annotations

import logging
import resource
import sys
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from flockmap.config import FlockmapConfig, start_results_folder
from flockmap.errors import DatasetError, EvaluationError
from flockmap.evaluation.loops import loop_audit
from flockmap.evaluation.metrics import EvalResult, evaluate
from flockmap.io.atomic import atomic_write_json, finite_or_none
from flockmap.export.occupancy import write_run_occupancy
from flockmap.export.render import camera_up_vector, render_map, render_mesh
from flockmap.io.trajectory import Trajectory, write_kitti, write_log, write_tum
from flockmap.mapping.voxel_map import VoxelMap

if TYPE_CHECKING:  # the mappers call these writers; this module never imports them
    from flockmap.mappers.lidar import RunResult
    from flockmap.mappers.rgbd import RgbdRunResult

log = logging.getLogger(__name__)


def evaluation_against_gt(gt: Trajectory | None, est: Trajectory, cfg: FlockmapConfig
                          ) -> tuple[EvalResult | None, str | None]:
    """ATE/RPE of ``est`` against ``gt`` (SE(3)-aligned), or None and why not: no ground truth,
    too few poses, or trajectories that cannot be aligned (a sequence at rest: every position in
    one spot). A run always finishes and says so; it never fails at the end for want of an ATE."""
    if gt is None:
        return None, "no ground truth"
    if len(gt) < 3:
        return None, f"{len(gt)} poses: ATE needs at least 3"
    try:
        return evaluate(gt, est, align="se3", delta=cfg.evaluation.rpe_delta,
                        max_time_diff=cfg.evaluation.max_time_diff), None
    except EvaluationError as exc:
        log.info("no ATE/RPE: %s", exc)
        return None, str(exc)


def evaluate_against_gt(gt: Trajectory | None, est: Trajectory, cfg: FlockmapConfig) -> EvalResult | None:
    return evaluation_against_gt(gt, est, cfg)[0]


def peak_rss_mib() -> float:
    """The process's peak resident set size so far, MiB: ``getrusage(RUSAGE_SELF).ru_maxrss``
    (KiB on Linux, bytes on macOS), a high-water mark kept by the kernel, not a sampled value."""
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return round(peak / (1024.0 * 1024.0 if sys.platform == "darwin" else 1024.0), 1)


def _run_report(out_dir: Path, result, cfg: FlockmapConfig, dataset_name: str, map_voxel_m: float) -> dict:
    """What every run writes: the resolved config, the trajectories, accuracy and loop closure
    (loops judged against the map's resolution, ``map_voxel_m``)."""
    start_results_folder(out_dir, cfg)
    write_tum(out_dir / "trajectory_tum.txt", result.trajectory)
    write_kitti(out_dir / "trajectory_kitti.txt", result.trajectory)
    report: dict = {"dataset": dataset_name, "frames": result.frames, "runtime_s": result.runtime_s,
                    "fps": finite_or_none(result.fps),
                    # the whole process so far (loading and the run; before map files and snapshots)
                    "peak_rss_mib": peak_rss_mib()}
    ev, why_not = evaluation_against_gt(result.gt, result.trajectory, cfg)
    if ev is not None:
        j = ev.to_json()
        report["ate"], report["rpe"], report["pairs"] = j["ate"], j["rpe"], j["pairs"]
        if j["kitti_drift"] is not None:
            report["kitti_drift"] = j["kitti_drift"]
    elif result.gt is not None:
        report["ate_unavailable"] = why_not
    if result.backend is not None:
        report["loops"] = loop_audit(result, map_voxel_m)
        ev_odom = evaluate_against_gt(result.gt, result.odometry, cfg)
        if ev_odom is not None:
            report["ate_before_loop_closure"] = ev_odom.to_json()["ate"]
    return report


def write_lidar_run(out_dir: str | Path, result: RunResult, cfg: FlockmapConfig, dataset_name: str,
                    snapshot: bool = True) -> dict:
    """Write every file of a LiDAR ``flockmap run`` into ``out_dir`` and return the report dict:
    the trajectories, ``map.ply``, the snapshots (before and after loop closure) and the report."""
    out_dir = Path(out_dir)
    if len(result.voxel_map) == 0:
        p = cfg.preprocess
        raise DatasetError(f"{dataset_name}: no frame was usable: the map is empty ({result.stats.empty_scans} of "
                           f"{result.frames} scans held no point within {p.min_range:g}-{p.max_range:g} m of the sensor)")
    report = _run_report(out_dir, result, cfg, dataset_name, cfg.map.voxel_size)
    map_path = result.voxel_map.write_ply(out_dir / "map.ply")
    report["map"] = {"points": len(result.voxel_map), "path": str(map_path),
                     "seen_through_removed": result.stats.seen_through_removed,
                     "scan_window_removed": result.stats.scan_window_removed,
                     "movers_frames": result.stats.movers_frames}
    if result.ghosts is not None:  # the data labels its moving objects (flockmap.evaluation.ghosts)
        report["map"].update(result.ghosts)
    report["odometry"] = {
        "registered": result.stats.registered,
        "registration_failures": result.stats.registration_failures,
        "nis_rejections": result.stats.nis_rejections,
        "nis_downweighted": result.stats.nis_downweighted,
        "reanchors": result.stats.reanchors,
        "constant_velocity_predictions": result.stats.constant_velocity_predictions,
        # moving points (map.visibility): left out of registrations, kept out of the local map
        "moving_points_dropped": result.stats.moving_points_dropped,
        "moving_points_unmapped": result.stats.moving_points_unmapped,
        "scan_voxel_m": result.stats.scan_voxel_m,  # odometry.voxel_size, or coarser by odometry.max_points
    }
    if result.backend is not None:  # what the keyframes keep (revisits: only the points they added)
        b = result.backend
        report["keyframes"] = {"count": len(b.keyframes), "revisits": sum(k.revisit_of is not None for k in b.keyframes),
                               "stored_mib": round(b.stored_nbytes() / 2**20, 1)}
    report["occupancy"] = write_run_occupancy(out_dir, result, cfg)
    if snapshot:
        render_map(result.voxel_map.points, out_dir / "snapshot.png", result.trajectory.positions, view="top")
        report["snapshot"] = str(out_dir / "snapshot.png")
        if result.backend is not None and result.odometry is not None and result.backend.keyframes:
            # The same map before loop closure: every keyframe at the front end's pose.
            before = VoxelMap(cfg.map.voxel_size)
            for chunk in result.backend.map_chunks(optimized=False):
                before.integrate(chunk)
            path = out_dir / "snapshot_before_loop_closure.png"
            render_map(before.points, path, result.odometry.positions, view="top")
            report["snapshot_before_loop_closure"] = str(path)
    atomic_write_json(out_dir / "report.json", report)
    return report


def write_rgbd_run(out_dir: str | Path, result: RgbdRunResult, cfg: FlockmapConfig, dataset_name: str,
                   snapshot: bool = True) -> dict:
    """An RGB-D run: also ``trajectory.log`` (frame-indexed datasets), the TSDF's ``mesh.ply``,
    ``mesh.obj`` and ``map.ply``, and a snapshot of the mesh."""
    out_dir = Path(out_dir)
    report = _run_report(out_dir, result, cfg, dataset_name, cfg.rgbd.tsdf.voxel_length)
    if result.frame_indexed:
        write_log(out_dir / "trajectory.log", result.trajectory, result.frame_indices)
        report["trajectory_log"] = str(out_dir / "trajectory.log")
    st = result.stats
    exported = result.tsdf.export(out_dir)
    report["mesh"] = {"path": str(exported.paths["mesh.ply"]), "obj": str(exported.paths["mesh.obj"]),
                      "triangles": exported.triangles, "vertices": exported.vertices}
    report["map"] = {"points": exported.points, "path": str(exported.paths["map.ply"])}
    report["odometry"] = {
        "methods": dict(st.methods),
        "keyframes": st.keyframes,
        "nis_rejections": st.nis_rejections,
        "nis_downweighted": st.nis_downweighted,
        "reanchors": st.reanchors,
        "constant_velocity_predictions": st.constant_velocity_predictions,
        "tsdf_reintegrations": st.map_rebuilds,
        "vo_ms_median": finite_or_none(float(np.median(st.vo_ms))) if st.vo_ms else None,
        "keyframe_map_ms_median": finite_or_none(float(np.median(st.tsdf_ms))) if st.tsdf_ms else None,
    }
    if snapshot:
        mesh = result.tsdf.extract_mesh()
        up = (0.0, 0.0, 1.0) if result.gravity_aligned else camera_up_vector(result.trajectory.poses, mesh)
        render_mesh(mesh, out_dir / "snapshot.png", result.trajectory.positions, up=up)
        report["snapshot"] = str(out_dir / "snapshot.png")
    atomic_write_json(out_dir / "report.json", report)
    return report
