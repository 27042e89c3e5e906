"""The ``icl`` format: the Redwood / augmented ICL-NUIM layout that Open3D's reconstruction system reads.

Layout::

    DATA/
      image/NNNNN.jpg|png   colour (``color/`` is accepted too), any 8-bit PNG or JPEG
      depth/NNNNN.png       16-bit depth, ``dataset.depth_scale`` units per metre (null: 1000, mm)
      *.log                 optional ground truth: one Redwood .log (camera-to-world, frame-indexed)
      camera*.json | intrinsic*.json   optional intrinsics (Open3D layout), else PrimeSense defaults

Colour and depth images pair by file stem. Frame index = the integer stem (else the position in
name order); the layout has no timestamps, so frame k is at ``k / dataset.rgbd_rate_hz``.
Ground-truth pose k of the .log belongs to frame index k (``DatasetInfo.frame_indexed``); the
poses are ``T_world_camera``. There is no IMU: ``T_imu_sensor`` is the identity.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from flockmap.config import DatasetConfig
from flockmap.datasets.base import DatasetInfo
from flockmap.datasets.generic import require_folder
from flockmap.datasets.rgbd import COLOR_EXTENSIONS, RgbdSequence, find_intrinsics
from flockmap.errors import DatasetError
from flockmap.io.trajectory import read_log

log = logging.getLogger(__name__)

FORMAT = "icl"
COLOR_DIRS = ("image", "color")
DEPTH_DIR = "depth"
DEPTH_SCALE = 1000.0  # mm


def is_icl(root: Path) -> bool:
    return (root / DEPTH_DIR).is_dir() and any((root / d).is_dir() for d in COLOR_DIRS)


def _images(folder: Path, extensions: tuple[str, ...], what: str) -> dict[str, Path]:
    """The images in ``folder`` by stem; one image per stem."""
    out: dict[str, Path] = {}
    for p in sorted(folder.iterdir()):
        if p.is_file() and p.suffix.lower() in extensions and not p.name.startswith("."):
            if p.stem in out:
                raise DatasetError(f"{folder}: two {what} images for frame {p.stem} ({out[p.stem].name}, {p.name})")
            out[p.stem] = p
    if not out:
        raise DatasetError(f"{folder}: no {what} images ({', '.join(extensions)})")
    return out


def _pair(colors: dict[str, Path], depths: dict[str, Path], color_dir: Path, depth_dir: Path) -> list[str]:
    for stem, path in colors.items():
        if stem not in depths:
            raise DatasetError(f"{depth_dir}: no depth image {stem}.png for the colour image {path}")
    for stem, path in depths.items():
        if stem not in colors:
            raise DatasetError(f"{color_dir}: no colour image {stem}.* for the depth image {path}")
    stems = list(colors)
    if all(s.isascii() and s.isdigit() for s in stems):
        stems.sort(key=int)
    return stems


def _ground_truth(root: Path, indices: list[int]) -> np.ndarray | None:
    logs = sorted(p for p in root.glob("*.log") if p.is_file())
    if len(logs) > 1:
        raise DatasetError(f"{root}: several trajectory logs ({', '.join(p.name for p in logs)}); keep one")
    if not logs:
        log.info("%s: no *.log trajectory at the root; no ground truth", root)
        return None
    poses = read_log(logs[0]).poses
    if indices[-1] >= len(poses):
        raise DatasetError(
            f"{logs[0]}: {len(poses)} poses, but the frames go up to index {indices[-1]} (needs {indices[-1] + 1})"
        )
    return poses[indices].copy()


class IclDataset(RgbdSequence):
    def __init__(self, root: str | Path, cfg: DatasetConfig):
        root = require_folder(root)
        color_dir = next((root / d for d in COLOR_DIRS if (root / d).is_dir()), None)
        if color_dir is None:
            raise DatasetError(f"{root}: no colour folder ({' or '.join(d + '/' for d in COLOR_DIRS)})")
        depth_dir = root / DEPTH_DIR
        if not depth_dir.is_dir():
            raise DatasetError(f"{depth_dir}: no such folder")
        colors = _images(color_dir, COLOR_EXTENSIONS, "colour")
        depths = _images(depth_dir, (".png",), "depth")
        stems = _pair(colors, depths, color_dir, depth_dir)
        numeric = all(s.isascii() and s.isdigit() for s in stems)
        indices = [int(s) for s in stems] if numeric else list(range(len(stems)))
        if len(set(indices)) != len(indices):
            dup = next(s for s in stems if indices.count(int(s)) > 1)
            raise DatasetError(f"{color_dir}: two frames share the index {int(dup)} (file names differ only in leading zeros)")
        intrinsics, intrinsics_from = find_intrinsics(root)
        info = DatasetInfo(
            name=root.name, format=FORMAT, root=root,
            timestamps=np.asarray(indices, dtype=np.float64) / cfg.rgbd_rate_hz,
            gt_poses=_ground_truth(root, indices), intrinsics=intrinsics, frame_indexed=True,
        )
        super().__init__(info, [colors[s] for s in stems], [depths[s] for s in stems], indices, cfg,
                         cfg.depth_scale or DEPTH_SCALE, intrinsics_from)
