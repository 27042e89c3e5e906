"""Flags shared by every command that reads a dataset, and their mapping onto the config tree."""

from __future__ import annotations

import argparse
from pathlib import Path

from flockmap.config import FlockmapConfig, load_config
from flockmap.datasets.registry import FORMATS


def int_at_least(minimum: int, maximum: int | None = None):
    """An argparse ``type``: an integer >= ``minimum`` (and <= ``maximum``), else a one-line usage error."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
        if value < minimum or (maximum is not None and value > maximum):
            bound = f"within [{minimum}, {maximum}]" if maximum is not None else f">= {minimum}"
            raise argparse.ArgumentTypeError(f"must be {bound}, got {value}")
        return value

    return parse


#: every random process is seeded from one int that OpenCV, Open3D and numpy all accept
seed = int_at_least(0, 2**31 - 1)


def positive_float(text: str) -> float:
    """An argparse ``type``: a number > 0."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {value}")
    return value


def add_dataset_args(p: argparse.ArgumentParser, data: bool = True) -> None:
    if data:
        p.add_argument("data", metavar="DATA", type=Path, help="dataset folder (or ROS bag)")
    p.add_argument("--format", choices=["auto", *FORMATS], default=None, help="dataset format (default: auto)")
    p.add_argument("--config", type=Path, default=None, metavar="C.yaml", help="config file merged over the defaults")
    p.add_argument("--skip-bad-frames", action="store_true", help="skip unreadable scans with a warning each")
    p.add_argument("--allow-imu-gaps", action="store_true",
                   help="accept IMU gaps (predicted through with constant velocity)")
    add_dataset_source_args(p)


def add_dataset_source_args(p: argparse.ArgumentParser) -> None:
    """Which part of the data to read: bag topics, the extrinsics, the first frame (every dataset command)."""
    p.add_argument("--lidar-topic", default=None, metavar="TOPIC",
                   help="ROS bags: the sensor_msgs/PointCloud2 topic (default: the only one)")
    p.add_argument("--imu-topic", default=None, metavar="TOPIC",
                   help="ROS bags: the sensor_msgs/Imu topic (default: the only one, if any)")
    p.add_argument("--extrinsics", type=Path, default=None, metavar="T_imu_sensor.txt",
                   help="4x4 LiDAR/camera-to-IMU transform, overriding the dataset's own (any format)")
    p.add_argument("--start-frame", type=int_at_least(0), default=None, metavar="N",
                   help="skip the first N frames of the sequence")


def add_progress_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--no-progress", action="store_true", help="no progress bars")


def dataset_overrides(args: argparse.Namespace) -> dict:
    ds: dict = {}
    if getattr(args, "format", None) is not None:
        ds["format"] = args.format
    if getattr(args, "skip_bad_frames", False):
        ds["skip_bad_frames"] = True
    if getattr(args, "allow_imu_gaps", False):
        ds["allow_imu_gaps"] = True
    for key in ("lidar_topic", "imu_topic", "start_frame"):
        if getattr(args, key, None) is not None:
            ds[key] = getattr(args, key)
    if getattr(args, "extrinsics", None) is not None:
        ds["extrinsics"] = str(args.extrinsics)
    return {"dataset": ds} if ds else {}


def config_from_args(args: argparse.Namespace, extra: dict | None = None) -> FlockmapConfig:
    overrides = dataset_overrides(args)
    for key, value in (extra or {}).items():
        overrides.setdefault(key, {}).update(value)
    return load_config(getattr(args, "config", None), overrides, overrides_source="command-line options")
