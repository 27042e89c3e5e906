"""``flockmap export-bag DATA BAG``: a LiDAR dataset (the simulator's, a folder, KITTI) as a ROS bag."""

from __future__ import annotations

import argparse
from pathlib import Path

from flockmap.commands.common import add_dataset_source_args, add_progress_arg, config_from_args
from flockmap.datasets.registry import FORMATS


def add_parser(subparsers) -> None:
    from flockmap.datasets.pointcloud2 import TIME_FIELDS

    p = subparsers.add_parser(
        "export-bag", help="write a LiDAR dataset as a ROS1 .bag or a ROS2 bag (PointCloud2 on /points, Imu on /imu)",
        description=__doc__.splitlines()[0] + " A BAG ending in .bag is ROS1; any other name a ROS2 bag folder.")
    p.add_argument("data", metavar="DATA", type=Path, help="dataset folder (or another bag: ROS1 <-> ROS2)")
    p.add_argument("bag", metavar="BAG", type=Path, help="the bag to write: NAME.bag (ROS1) or a new folder (ROS2)")
    p.add_argument("--format", choices=["auto", *FORMATS], default=None, help="dataset format (default: auto)")
    p.add_argument("--config", type=Path, default=None, metavar="C.yaml", help="config file merged over the defaults")
    p.add_argument("--storage", choices=("sqlite3", "mcap"), default="sqlite3", help="ROS2 storage (default: sqlite3)")
    p.add_argument("--time-field", choices=[*TIME_FIELDS, "none"], default="time",
                   help="per-point time convention, when the frames have per-point times (default: time, Velodyne's)")
    add_dataset_source_args(p)
    p.add_argument("--compress", action="store_true", help="lz4 chunks (ROS1) or zstd messages (ROS2)")
    add_progress_arg(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from flockmap.datasets.registry import open_dataset
    from flockmap.export.bag import check_bag_target, export_bag

    check_bag_target(args.bag, args.storage)
    cfg = config_from_args(args)
    dataset = open_dataset(args.data, cfg.dataset)
    time_field = None if args.time_field == "none" else args.time_field
    out = export_bag(dataset, args.bag, storage=args.storage, time_field=time_field, progress=not args.no_progress,
                     compress=args.compress)
    line = f"{len(dataset)} scans{' + IMU (and T_imu_sensor on /tf_static)' if dataset.info.has_imu else ''} -> {out}"
    print(line)
    return 0
