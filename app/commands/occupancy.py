"""``flockmap occupancy MAP.ply --trajectory T.txt --out DIR``: a 2-D occupancy grid of any map."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("occupancy", help="a 2-D occupancy grid (ROS map_server PGM + YAML, PNG) of a map and its trajectory",
                              description=__doc__.splitlines()[0])
    p.add_argument("map", metavar="MAP.ply", type=Path, help="point cloud in the world frame (.ply .pcd .xyz .npy .bin)")
    p.add_argument("--trajectory", type=Path, required=True, metavar="T.txt",
                   help="the sensor's poses in the same frame (TUM, KITTI or .log); free space is traced from them")
    p.add_argument("--format", choices=["auto", "tum", "kitti", "log", "euroc"], default="auto",
                   help="trajectory format (default: detected)")
    p.add_argument("--config", type=Path, default=None, metavar="C.yaml", help="config merged over the defaults (its occupancy section)")
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="results folder")
    p.set_defaults(func=run, results_folder=True)


def run(args: argparse.Namespace) -> int:
    from flockmap.config import load_config
    from flockmap.export.occupancy import write_map_occupancy

    cfg = load_config(args.config)
    entry = write_map_occupancy(args.out, args.map, args.trajectory, cfg, trajectory_format=args.format)
    print(f"{entry['shape'][1]} x {entry['shape'][0]} cells at {entry['resolution_m']:g} m: {entry['occupied']} occupied, "
          f"{entry['free']} free, {entry['unknown']} unknown ({entry['ray_sources']} ray sources) -> {args.out}")
    return 0
