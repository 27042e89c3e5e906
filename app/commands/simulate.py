"""``flockmap simulate``: write a simulated LiDAR + IMU sequence (a ``flockmap-sim`` folder)."""

from __future__ import annotations

import argparse
from pathlib import Path

from app.config import load_config


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "simulate",
        help="simulate a LiDAR + IMU tour through a procedural city",
        description="Simulate a closed tour through a seeded procedural city and write scans, "
        "IMU, ground truth, the world mesh and meta.yaml into --out.",
    )
    p.add_argument("--size", type=int, choices=[50, 100, 150], help="world side in metres (config: simulator.size)")
    p.add_argument("--seed", type=int, help="random seed of world and noise (config: simulator.seed)")
    p.add_argument("--config", type=Path, help="YAML merged over the defaults")
    p.add_argument("--frames", type=_positive_int, help="stop after this many scans (short runs, tests)")
    p.add_argument("--out", type=Path, required=True, help="output folder (new, empty or a previous simulation)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    from app.simulator import simulate  # Open3D loads only when the command runs

    sim = {k: v for k, v in (("size", args.size), ("seed", args.seed)) if v is not None}
    cfg = load_config(args.config, overrides={"simulator": sim} if sim else None)
    progress = not (args.no_progress or getattr(args, "quiet", False))
    s = simulate(cfg.simulator, args.out, max_frames=args.frames, progress=progress)
    print(
        f"simulated {s.frames} scans ({s.duration_s:.1f} s, {s.imu_samples} IMU samples) of a "
        f"{s.tour_length_m:.0f} m tour at {s.speed_m_s:g} m/s into {s.out_dir} in {s.wall_time_s:.1f} s"
    )
    return 0
