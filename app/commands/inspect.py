"""``flockmap inspect DATA``: read and validate every frame of a dataset, print a summary."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from flockmap.commands.common import add_dataset_args, config_from_args
from flockmap.datasets.registry import open_dataset
from flockmap.geometry import se3

_MAX_GAPS_SHOWN = 10


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "inspect",
        help="validate a dataset and summarise it",
        description="Read every frame of DATA (validating it) and print format, frame count, time span, "
        "points per scan, camera and depth range (RGB-D), IMU rate and gaps, and whether ground truth exists.",
    )
    add_dataset_args(p)
    p.set_defaults(func=run)


class _DepthStats:
    """Valid fraction and range of the depth images seen (RGB-D frames)."""

    def __init__(self) -> None:
        self.pixels = self.valid = 0
        self.lo, self.hi = np.inf, 0.0

    def add(self, depth: np.ndarray | None) -> None:
        if depth is None:
            return
        ok = depth[depth > 0]
        self.pixels += depth.size
        self.valid += ok.size
        if ok.size:
            self.lo, self.hi = min(self.lo, float(ok.min())), max(self.hi, float(ok.max()))

    def summary(self) -> str:
        span = f", {self.lo:.2f} .. {self.hi:.2f} m" if self.valid else ""
        return f"{100.0 * self.valid / self.pixels:.1f}% of pixels valid{span}"


def run(args: argparse.Namespace) -> int:
    cfg = config_from_args(args)
    ds = open_dataset(args.data, cfg.dataset)
    info = ds.info

    n_points: list[int] = []
    times: list[float] = []
    with_intensity = with_times = 0
    sweep: list[float] = []
    depth = _DepthStats()
    for frame in ds:
        n_points.append(len(frame.points))
        times.append(frame.timestamp)
        with_intensity += frame.intensity is not None
        if frame.point_times is not None and len(frame.point_times):
            with_times += 1
            sweep.append(float(frame.point_times.max() - frame.point_times.min()))
        depth.add(frame.depth)
    skipped = len(ds) - len(n_points)

    lines = [
        ("dataset", f"{info.root} ({info.name})"),
        ("format", info.format),
        ("frames", f"{len(n_points)}" + (f" ({skipped} of {len(ds)} scans skipped)" if skipped else "")),
    ]
    if times:
        span = times[-1] - times[0]
        rate = f", {(len(times) - 1) / span:.2f} Hz" if span > 0 else ""
        lines.append(("time span", f"{times[0]:.3f} .. {times[-1]:.3f} s ({span:.3f} s{rate})"))
        pts = np.asarray(n_points)
        lines.append(("points/scan", f"min {pts.min()}, median {int(np.median(pts))}, max {pts.max()}"))
        lines.append(("intensity", "yes" if with_intensity == len(n_points) else "no" if not with_intensity else "some scans"))
        if with_times:
            lines.append(("point times", f"{with_times} of {len(n_points)} scans, sweep median {np.median(sweep) * 1e3:.1f} ms"))
    if info.intrinsics is not None:
        c = info.intrinsics
        lines.append(("camera", f"{c.width}x{c.height}, fx {c.fx:g}, fy {c.fy:g}, cx {c.cx:g}, cy {c.cy:g}"))
    if depth.pixels:
        lines.append(("depth", depth.summary()))
    if info.has_imu:
        imu = info.imu
        dt = np.diff(imu.t)
        rate = f"{1.0 / float(np.median(dt)):.1f} Hz" if dt.size else "single sample"
        gaps = info.imu_gaps
        lines.append(("imu", f"{len(imu)} samples, {rate}, {imu.t[0]:.3f} .. {imu.t[-1]:.3f} s, {len(gaps)} gaps"))
        for start, length in gaps[:_MAX_GAPS_SHOWN]:
            lines.append(("  gap", f"{length:.3f} s at t={start:.3f} s"))
        if len(gaps) > _MAX_GAPS_SHOWN:
            lines.append(("  gap", f"... and {len(gaps) - _MAX_GAPS_SHOWN} more"))
        lines.append(("imu noise", "from the dataset" if info.imu_noise is not None else "not given (config/defaults)"))
        if not np.allclose(info.T_imu_sensor, np.eye(4)):
            t = info.T_imu_sensor[:3, 3]
            ang = np.degrees(se3.rotation_angle(info.T_imu_sensor[:3, :3]))
            lines.append(("T_imu_sensor", f"t = ({t[0]:.3f}, {t[1]:.3f}, {t[2]:.3f}) m, rotation {ang:.2f} deg"))
    else:
        lines.append(("imu", "none"))
    if info.gt_poses is not None:
        steps = np.linalg.norm(np.diff(info.gt_poses[:, :3, 3], axis=0), axis=1)
        lines.append(("ground truth", f"yes ({len(info.gt_poses)} poses, path length {steps.sum():.2f} m)"))
    else:
        lines.append(("ground truth", "no"))

    width = max(len(k) for k, _ in lines)
    for key, value in lines:
        print(f"{key:<{width}}  {value}")
    if info.format == "rosbag":
        _print_topics(ds)
    return 0


def _print_topics(ds) -> None:
    """The bag's topics: name, type, count, rate, and which ones the dataset reads."""
    from flockmap.datasets.rosbag import bag_topics

    used = {ds.lidar_topic: "lidar", ds.imu_topic: "imu", ds.extrinsics_topic: "T_imu_sensor"}
    rows = [(t.name, t.msgtype.replace("/msg/", "/"), str(t.count), "-" if t.rate_hz != t.rate_hz else f"{t.rate_hz:.1f} Hz",
             used.get(t.name, "")) for t in bag_topics(ds.path)]
    header = ("topic", "type", "messages", "rate", "used as")
    widths = [max(len(r[i]) for r in [header, *rows]) for i in range(5)]
    print()
    for r in [header, *rows]:
        print("  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip())
