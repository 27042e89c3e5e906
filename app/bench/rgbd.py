"""RGB-D odometry benchmark: flockmap's ORB visual odometry beside Open3D's RGB-D odometry.

``flockmap bench rgbd [--data DIR] [--out DIR] [--frames N] [--refinements joint,icp,...]``

Both systems run in one process on the same frames of ICL-NUIM livingroom1 (clean), frame by
frame in turn, so a busy machine slows both alike. A frame's time includes decoding its JPEG
colour and 16-bit PNG depth (OpenCV, decoded once and charged to both):

* ``flockmap``: :class:`flockmap.registration.visual_odometry.RgbdOdometry` with its defaults (one row
  per refinement given with ``--refinements``, the default ``joint`` first; the others, injected
  into it, are in :mod:`flockmap.bench.vo_refinements`);
* ``open3d``: Open3D's ``compute_rgbd_odometry`` frame to frame (hybrid Jacobian, the default
  ``OdometryOption``), from the identity, chained; its time includes building the RGBDImage.

Accuracy: ATE (se3-aligned, evo's definition) against Open3D's reconstruction-system estimate
``estimated_open3d/test_scene/trajectory.log`` over every frame, and against the ground truth of
frames 0-4. That estimate is no ground truth: it is made of 100-frame fragments and jumps 2.5 cm /
0.9 deg at frames 100 and 200 (where no odometry moves), and it is about 1% short in scale (over
frames 0-4 it travels 97.0 mm where the ground truth travels 97.9 mm; the sim3 alignment of a
whole run finds 0.99). So the ATE of each fragment, aligned on its own, and the sim3-aligned ATE
with its scale are reported too.

Writes ``bench_rgbd.json`` and ``bench_rgbd.md`` (atomically) and each system's trajectory
(``trajectory_<system>.log``) to ``--out``.
"""

from __future__ import annotations

import os
import platform
import time
from pathlib import Path

import cv2
import numpy as np
import open3d as o3d
from tqdm import tqdm

from flockmap.errors import DatasetError
from flockmap.evaluation.metrics import evaluate
from flockmap.io.trajectory import Trajectory, read_log, write_log
from flockmap.geometry.camera import CameraIntrinsics
from flockmap.bench.vo_refinements import refinement
from flockmap.registration.visual_odometry import RgbdOdometry
from flockmap.registration.vo_params import VoParams

DATASET = "icl_nuim_livingroom1_clean_micro"
FRAME_RATE = 30.0
FRAGMENT = 100  # frames per fragment of Open3D's reconstruction system (its estimate's seams)


def load_frame(root: Path, i: int) -> tuple[np.ndarray, np.ndarray]:
    """(HxWx3 uint8 RGB, HxW float32 depth in metres) of frame ``i``."""
    color_path, depth_path = root / "image" / f"{i:05d}.jpg", root / "depth" / f"{i:05d}.png"
    bgr = cv2.imread(str(color_path), cv2.IMREAD_COLOR)
    depth = cv2.imread(str(depth_path), cv2.IMREAD_UNCHANGED)
    if bgr is None:
        raise DatasetError(f"{color_path}: not a readable colour image")
    if depth is None or depth.dtype != np.uint16 or depth.ndim != 2:
        raise DatasetError(f"{depth_path}: not a readable 16-bit depth image")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), depth.astype(np.float32) / 1000.0


def _count_frames(root: Path) -> int:
    n = 0
    while (root / "image" / f"{n:05d}.jpg").is_file() and (root / "depth" / f"{n:05d}.png").is_file():
        n += 1
    return n


class _Open3dOdometry:
    """Open3D's frame-to-frame RGB-D odometry, chained from the identity."""

    def __init__(self, cam: CameraIntrinsics, depth_trunc: float):
        self.intrinsic = cam.to_open3d()
        self.option = o3d.pipelines.odometry.OdometryOption()
        self.depth_trunc = depth_trunc
        self.prev = None
        self.T_world_camera = np.eye(4)
        self.failures = 0

    def track(self, rgb: np.ndarray, depth: np.ndarray) -> np.ndarray:
        img = o3d.geometry.RGBDImage.create_from_color_and_depth(
            o3d.geometry.Image(rgb), o3d.geometry.Image(depth), depth_scale=1.0, depth_trunc=self.depth_trunc,
            convert_rgb_to_intensity=True)
        if self.prev is not None:
            ok, T_prev_cur, _ = o3d.pipelines.odometry.compute_rgbd_odometry(
                img, self.prev, self.intrinsic, np.eye(4), o3d.pipelines.odometry.RGBDOdometryJacobianFromHybridTerm(),
                self.option)
            if ok:
                self.T_world_camera = self.T_world_camera @ np.asarray(T_prev_cur)
            else:
                self.failures += 1  # keeps the last pose (constant position)
        self.prev = img
        return self.T_world_camera.copy()


def _accuracy(poses: np.ndarray, estimate: Trajectory | None, gt: Trajectory | None) -> dict:
    out: dict = {}
    n = len(poses)
    if estimate is not None and min(n, len(estimate)) >= 3:
        e = evaluate(Trajectory(estimate.poses[:n]), Trajectory(poses))
        out["ate_vs_open3d_estimate_m"] = e.ate.rmse
        out["ate_vs_open3d_estimate_max_m"] = e.ate.max
        s = evaluate(Trajectory(estimate.poses[:n]), Trajectory(poses), align="sim3")
        out["ate_vs_open3d_estimate_sim3_m"] = s.ate.rmse
        out["sim3_scale_estimate_over_system"] = s.scale
        out["rpe_vs_open3d_estimate_m_per_frame"] = e.rpe_trans_rmse
        out["rpe_vs_open3d_estimate_deg_per_frame"] = e.rpe_rot_rmse_deg
        frags = []
        for start in range(0, min(n, len(estimate)), FRAGMENT):
            stop = min(start + FRAGMENT, n, len(estimate))
            if stop - start >= 10:
                f = evaluate(Trajectory(estimate.poses[start:stop]), Trajectory(poses[start:stop]))
                frags.append({"frames": [start, stop - 1], "ate_m": f.ate.rmse})
        out["ate_per_estimate_fragment"] = frags
    if gt is not None and min(n, len(gt)) >= 3:
        out["ate_vs_gt_frames"] = [0, min(n, len(gt)) - 1]
        out["ate_vs_gt_m"] = evaluate(gt, Trajectory(poses[:len(gt)])).ate.rmse
    return out


def _timing(times_s: list[float]) -> dict:
    t = np.asarray(times_s[1:] if len(times_s) > 1 else times_s)  # frame 0 only initialises
    return {"fps_median": float(1.0 / np.median(t)), "ms_median": float(1000 * np.median(t)),
            "ms_p90": float(1000 * np.percentile(t, 90)), "ms_max": float(1000 * t.max()),
            "fps_mean": float(len(t) / t.sum())}


def _pipeline_row(root: Path, n: int, estimate, gt, progress: bool) -> dict:
    """The whole RGB-D pipeline (odometry, back end, TSDF on keyframes) on the same frames, in this process."""
    from flockmap.config import load_config
    from flockmap.datasets.registry import open_dataset
    from flockmap.pipeline import run_dataset

    cfg = load_config(None, {"dataset": {"format": "icl"}})
    res = run_dataset(open_dataset(root, cfg.dataset), cfg, progress=progress, desc="pipeline", max_frames=n)
    row = {"system": "flockmap-pipeline", "frames": n, **_timing([ms / 1000 for ms in res.stats.frame_ms]),
           **_accuracy(res.trajectory.poses, estimate, gt)}
    row.update(methods=dict(res.stats.methods), keyframes=res.stats.keyframes,
               loops=res.backend.stats.loops_accepted if res.backend else 0,
               note="VO + back end + TSDF integration of keyframes; image decode not included")
    return row


def run_bench(root: Path, frames: int | None = None, refinements: tuple[str, ...] = ("joint",),
              progress: bool = True, out: Path | None = None) -> dict:
    if not (root / "image").is_dir() or not (root / "depth").is_dir():
        raise DatasetError(f"{root}: not an ICL-NUIM folder (needs image/ and depth/)")
    available = _count_frames(root)
    n = available if frames is None else min(frames, available)
    if n < 3:
        raise DatasetError(f"{root}: needs at least 3 consecutive frames 00000.jpg/png ..., found {available}")
    cam_file = root / "camera_primesense.json"
    cam = CameraIntrinsics.from_json(cam_file) if cam_file.is_file() else CameraIntrinsics.primesense()
    est_file = root / "estimated_open3d" / "test_scene" / "trajectory.log"
    gt_file = root / "gt_frames_0-4" / "trajectory.log"
    estimate = read_log(est_file) if est_file.is_file() else None
    gt = read_log(gt_file) if gt_file.is_file() else None

    names = ["flockmap" if r == "joint" else f"flockmap-{r}" for r in refinements]
    params = VoParams()
    vos = {name: RgbdOdometry(params, cam, refinement(r)) for name, r in zip(names, refinements)}
    open3d = _Open3dOdometry(cam, depth_trunc=params.max_depth)
    systems = names + ["open3d"]
    poses = {s: [] for s in systems}
    times = {s: [] for s in systems}
    methods = {s: {} for s in names}
    keyframes = {s: 0 for s in names}
    load_avg = [os.getloadavg()[0]]
    bar = tqdm(total=n, desc="bench rgbd", unit="frame", disable=not progress, leave=False)
    for i in range(n):
        t0 = time.perf_counter()
        rgb, depth = load_frame(root, i)
        t_decode = time.perf_counter() - t0
        for name, vo in vos.items():
            t0 = time.perf_counter()
            res = vo.track(rgb, depth, i / FRAME_RATE)
            times[name].append(t_decode + time.perf_counter() - t0)
            poses[name].append(res.T_world_camera)
            methods[name][res.method] = methods[name].get(res.method, 0) + 1
            keyframes[name] += int(res.new_keyframe)
        t0 = time.perf_counter()
        poses["open3d"].append(open3d.track(rgb, depth))
        times["open3d"].append(t_decode + time.perf_counter() - t0)
        bar.update()
    bar.close()
    load_avg.append(os.getloadavg()[0])

    rows = []
    for s in systems:
        P = np.array(poses[s])
        row = {"system": s, "frames": n, **_timing(times[s]), **_accuracy(P, estimate, gt)}
        if s in methods:
            row["methods"] = methods[s]
            row["keyframes"] = keyframes[s]
        else:
            row["failures"] = open3d.failures
        rows.append(row)
        if out is not None:
            write_log(out / f"trajectory_{s}.log", Trajectory(P))
    fl, o3 = rows[0], rows[-1]
    rows.append(_pipeline_row(root, n, estimate, gt, progress))
    return {
        "dataset": str(root),
        "frames": n,
        "systems": rows,
        "fps_ratio_flockmap_over_open3d": fl["fps_median"] / o3["fps_median"],
        "machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "python": platform.python_version(),
                    "open3d": o3d.__version__, "opencv": cv2.__version__, "numpy": np.__version__,
                    "load_average_1min": {"start": load_avg[0], "end": load_avg[1]}},
        "notes": {
            "time": "per frame, median over frames 1.., including JPEG+PNG decode (charged to both)",
            "ate": "se3-aligned ATE RMSE (evo's); frames are associated by index",
            "open3d": "compute_rgbd_odometry frame to frame, hybrid Jacobian, default OdometryOption, "
                      f"RGBDImage depth_trunc {params.max_depth} m, chained from the identity",
            "estimate": "Open3D's reconstruction-system trajectory (100-frame fragments; it jumps at 100 and 200)",
        },
    }


def _mm(row: dict, key: str) -> str:
    return f"{1000 * row[key]:.2f}" if key in row else "-"


def bench_markdown(bench: dict) -> str:
    lines = ["# RGB-D odometry: flockmap vs Open3D", "",
             f"{bench['frames']} frames of `{Path(bench['dataset']).name}`; {bench['notes']['time']}; "
             f"{bench['notes']['ate']}.", "",
             "| system | fps (median) | ms median | ms p90 | ATE vs Open3D estimate [mm] | ATE per fragment [mm] "
             "| ATE frames 0-4 vs GT [mm] | keyframes | methods |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in bench["systems"]:
        frags = " / ".join(f"{1000 * f['ate_m']:.2f}" for f in r.get("ate_per_estimate_fragment", [])) or "-"
        meth = ", ".join(f"{k} {v}" for k, v in r.get("methods", {}).items()) or f"failures {r.get('failures', 0)}"
        lines.append(f"| {r['system']} | {r['fps_median']:.1f} | {r['ms_median']:.1f} | {r['ms_p90']:.1f} "
                     f"| {_mm(r, 'ate_vs_open3d_estimate_m')} | {frags} | {_mm(r, 'ate_vs_gt_m')} "
                     f"| {r.get('keyframes', '-')} | {meth} |")
    m = bench["machine"]
    lines += ["", f"fps ratio flockmap / Open3D: **{bench['fps_ratio_flockmap_over_open3d']:.1f}**", "",
              f"Machine: {m['platform']}, {m['cpus']} CPUs, load average {m['load_average_1min']['start']:.1f} -> "
              f"{m['load_average_1min']['end']:.1f}; Open3D {m['open3d']}, OpenCV {m['opencv']}, numpy {m['numpy']}.",
              "", f"Open3D baseline: {bench['notes']['open3d']}. Reference: {bench['notes']['estimate']}.", ""]
    return "\n".join(lines)


def bench_table(bench: dict) -> str:
    head = f"{'system':<18}{'frames':>7}{'fps':>8}{'ms med':>9}{'ATE est [mm]':>14}{'ATE 0-4 GT [mm]':>17}"
    rows = [head]
    for r in bench["systems"]:
        rows.append(f"{r['system']:<18}{r['frames']:>7}{r['fps_median']:>8.1f}{r['ms_median']:>9.1f}"
                    f"{_mm(r, 'ate_vs_open3d_estimate_m'):>14}{_mm(r, 'ate_vs_gt_m'):>17}")
    rows.append(f"fps ratio flockmap/open3d: {bench['fps_ratio_flockmap_over_open3d']:.1f}")
    return "\n".join(rows)
