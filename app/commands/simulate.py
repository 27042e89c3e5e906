"""``flockmap simulate``: write a simulated sequence with ground truth.

``--sensor lidar`` (the default): a LiDAR + IMU tour through a procedural city (a ``flockmap-sim``
folder). ``--sensor rgbd``: a handheld RGB-D camera + IMU loop through a furnished room (a
``flockmap-sim-rgbd`` folder, the TUM RGB-D layout plus imu.csv and meta.yaml).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from flockmap.commands.common import int_at_least, positive_float, seed
from flockmap.config import load_config
from flockmap.simulator.outdir import SimulationError

_RGBD_ONLY = ("duration", "width", "height")


def fraction(text: str) -> float:
    """An argparse ``type``: a number in [0, 1]."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not 0.0 <= value <= 1.0:
        raise argparse.ArgumentTypeError(f"must be within [0, 1], got {value}")
    return value






def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "simulate",
        help="simulate a LiDAR + IMU city tour, or a handheld RGB-D + IMU loop through a room",
        description="Simulate a seeded sequence and write its sensor data, IMU, ground truth, the world mesh "
        "and meta.yaml into --out. --sensor lidar: a closed tour through a procedural city; --sensor rgbd: "
        "a closed handheld loop through a furnished room (TUM RGB-D layout).",
    )
    p.add_argument("--sensor", choices=["lidar", "rgbd"], default="lidar", help="what to simulate (default: lidar)")
    p.add_argument("--size", type=int, choices=[50, 100, 150], help="lidar: world side in metres (config: simulator.size)")
    p.add_argument("--seed", type=seed, help="random seed of world and noise (config: simulator.seed)")
    p.add_argument("--repetitive", action="store_true", default=None,
                   help="lidar: identical blocks and street furniture on a regular grid (config: simulator.repetitive)")
    p.add_argument("--motion-distortion", action="store_true", default=None,
                   help="lidar: rolling sweeps (each column cast from its own time's pose, stamped at the sweep's "
                        "end) and per-point times in point_times/ (config: simulator.motion_distortion)")
    p.add_argument("--dynamic", type=fraction, metavar="F",
                   help="lidar: moving cars and pedestrians on the streets, so that about F of the returns hit "
                   "them; writes dynamic/labels and dynamic/tracks.csv (config: simulator.dynamic)")
    p.add_argument("--laps", type=int_at_least(1),
                   help="lidar: drive the closed tour this many times without stopping (config: simulator.laps)")
    p.add_argument("--config", type=Path, help="YAML merged over the defaults")
    p.add_argument("--frames", type=int_at_least(1), help="stop after this many frames (short runs, tests)")
    p.add_argument("--duration", type=positive_float, metavar="S",
                   help="rgbd: seconds to simulate (config: simulator.rgbd.duration_s; default: the whole loop)")
    p.add_argument("--width", type=int_at_least(1), help="rgbd: image width; the intrinsics scale with it")
    p.add_argument("--height", type=int_at_least(1), help="rgbd: image height; the intrinsics scale with it")
    p.add_argument("--out", type=Path, required=True, help="output folder (new, empty or a previous simulation)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)
    return p


def _rgbd_overrides(args: argparse.Namespace, base) -> dict:
    from flockmap.simulator.rgbd import resized_camera

    rgbd: dict = {}
    if args.duration is not None:
        rgbd["duration_s"] = args.duration
    if args.width is not None or args.height is not None:
        c = base.simulator.rgbd
        rgbd.update(resized_camera(c, args.width or c.width, args.height or c.height))
    return rgbd


def run(args: argparse.Namespace) -> int:
    rgbd = args.sensor == "rgbd"
    wrong = [f"--{k.replace('_', '-')}" for k in (("size", "repetitive", "motion_distortion", "dynamic", "laps") if rgbd
                                                  else _RGBD_ONLY)
             if getattr(args, k) is not None]
    if wrong:
        raise SimulationError(f"{' and '.join(wrong)} do{'es' if len(wrong) == 1 else ''} not apply to --sensor {args.sensor}")
    sim: dict = {k: v for k, v in (("size", args.size), ("seed", args.seed), ("repetitive", args.repetitive),
                                   ("motion_distortion", args.motion_distortion), ("dynamic", args.dynamic),
                                   ("laps", args.laps))
                 if v is not None}
    cfg = load_config(args.config, overrides={"simulator": sim} if sim else None, overrides_source="command-line options")
    if rgbd:
        extra = _rgbd_overrides(args, cfg)
        if extra:
            cfg = load_config(args.config, overrides={"simulator": {**sim, "rgbd": extra}},
                              overrides_source="command-line options")
    progress = not (args.no_progress or getattr(args, "quiet", False))
    if rgbd:
        from flockmap.simulator.rgbd import simulate_rgbd  # Open3D loads only when the command runs

        r = simulate_rgbd(cfg.simulator, args.out, max_frames=args.frames, progress=progress)
        print(
            f"simulated {r.frames} RGB-D frames ({r.duration_s:.1f} s of a {r.loop_duration_s:.1f} s, "
            f"{r.loop_length_m:.1f} m loop at {r.speed_m_s:g} m/s; {r.imu_samples} IMU samples) into {r.out_dir} "
            f"({r.size_bytes / 1e6:.1f} MB) in {r.wall_time_s:.1f} s"
        )
        return 0
    from flockmap.simulator import simulate

    s = simulate(cfg.simulator, args.out, max_frames=args.frames, progress=progress)
    print(
        f"simulated {s.frames} scans ({s.duration_s:.1f} s, {s.imu_samples} IMU samples) of a "
        f"{s.tour_length_m:.0f} m tour at {s.speed_m_s:g} m/s into {s.out_dir} in {s.wall_time_s:.1f} s"
    )
    return 0
