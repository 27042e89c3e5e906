"""``flockmap render MAP.ply --out PNG``: a headless snapshot, coloured by height."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("render", help="render a map to PNG off-screen (no display needed)",
                              description=__doc__.splitlines()[0])
    p.add_argument("map", metavar="MAP.ply", type=Path, help="point cloud or mesh (.ply/.pcd)")
    p.add_argument("--out", type=Path, required=True, metavar="PNG")
    p.add_argument("--trajectory", type=Path, default=None, metavar="TRAJ", help="TUM, KITTI or .log trajectory to overlay")
    p.add_argument("--view", choices=["top", "oblique"], default="top")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from flockmap.export.render import render_map
    from flockmap.io.trajectory import read_trajectory
    from flockmap.io.clouds import read_points

    from flockmap.errors import RenderError

    if args.out.is_dir():
        raise RenderError(f"{args.out}: is a folder; --out names the PNG file to write")
    points, _ = read_points(args.map)
    traj = read_trajectory(args.trajectory).positions if args.trajectory else None
    render_map(points, args.out, traj, view=args.view)
    print(f"{len(points)} points -> {args.out}")
    return 0
