"""``flockmap inspect DATA``: read and validate every frame of a dataset, print a summary."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from app.config import load_config
from app.datasets.registry import FORMATS, open_dataset
from registration import se3

_MAX_GAPS_SHOWN = 10


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "inspect",
        help="validate a dataset and summarise it",
        description="Read every frame of DATA (validating it) and print format, frame count, time span, "
        "points per scan, IMU rate and gaps, and whether ground truth exists.",
    )
    p.add_argument("data", metavar="DATA", type=Path, help="dataset folder")
    p.add_argument("--format", choices=["auto", *FORMATS], default=None, help="dataset format (default: auto)")
    p.add_argument("--config", type=Path, default=None, metavar="C.yaml", help="config file merged over the defaults")
    p.add_argument("--skip-bad-frames", action="store_true", help="skip unreadable scans with a warning each")
    p.add_argument("--allow-imu-gaps", action="store_true", help="accept IMU gaps (predicted through with constant velocity)")
    p.set_defaults(func=run)


def _overrides(args: argparse.Namespace) -> dict:
    ds: dict = {}
    if args.format is not None:
        ds["format"] = args.format
    if args.skip_bad_frames:
        ds["skip_bad_frames"] = True
    if args.allow_imu_gaps:
        ds["allow_imu_gaps"] = True
    return {"dataset": ds} if ds else {}


def run(args: argparse.Namespace) -> int:
    cfg = load_config(args.config, _overrides(args))
    ds = open_dataset(args.data, cfg.dataset)
    info = ds.info

    n_points: list[int] = []
    times: list[float] = []
    with_intensity = 0
    for frame in ds:
        n_points.append(len(frame.points))
        times.append(frame.timestamp)
        with_intensity += frame.intensity is not None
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
    return 0
