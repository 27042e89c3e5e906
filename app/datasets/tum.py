"""The ``tum`` format: the TUM RGB-D benchmark layout.

Layout::

    DATA/
      rgb.txt            'timestamp filename' a line ('#' comments), e.g. '1305031102.175304 rgb/1305031102.175304.png'
      depth.txt          the same for the 16-bit depth PNGs (``dataset.depth_scale``; null: 5000 units per metre)
      groundtruth.txt    optional, TUM 'timestamp tx ty tz qx qy qz qw' of T_world_camera
      camera*.json | intrinsic*.json   optional intrinsics (Open3D layout), else PrimeSense defaults

Colour and depth images are associated as TUM's ``associate.py`` does: candidate pairs closer than
:data:`MAX_PAIR_DIFF` (0.02 s), taken greedily from the closest, each image used once. A frame's
timestamp is its depth image's (the geometry's time, as kiss-icp's TUM loader has it). Ground
truth is interpolated to the frame times (linear translation, geodesic rotation) between samples
at most :data:`GT_MAX_GAP` apart, or taken from a sample within ``GT_MAX_TIME_DIFF`` at the ends;
when some frame has neither, the ground truth is dropped with a warning.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from flockmap.config import DatasetConfig
from flockmap.datasets.base import DatasetInfo
from flockmap.datasets.generic import _data_lines, associate, check_increasing, read_tum, require_folder
from flockmap.datasets.rgbd import RgbdSequence, find_intrinsics
from flockmap.errors import DatasetError
from flockmap.geometry import se3

log = logging.getLogger(__name__)

FORMAT = "tum"
DEPTH_SCALE = 5000.0
MAX_PAIR_DIFF = 0.02  # s, associate.py's default --max_difference
GT_MAX_GAP = 0.1  # s, ground truth is interpolated only between samples this close
FILES = {"rgb": "rgb.txt", "depth": "depth.txt", "groundtruth": "groundtruth.txt"}


def is_tum(root: Path) -> bool:
    return (root / FILES["rgb"]).is_file() and (root / FILES["depth"]).is_file()


def read_file_list(path: Path) -> tuple[np.ndarray, list[str], list[int]]:
    """A TUM image list: (timestamps, file names, line numbers); timestamps strictly increasing."""
    rows = _data_lines(path)
    if not rows:
        raise DatasetError(f"{path}: empty (no images listed)")
    t, names, lines = [], [], []
    for lineno, line in rows:
        cols = line.split()
        if len(cols) != 2:
            raise DatasetError(f"{path} line {lineno}: {len(cols)} values, expected 2 (timestamp filename)")
        try:
            stamp = float(cols[0])
        except ValueError:
            raise DatasetError(f"{path} line {lineno}: timestamp {cols[0]!r} is not a number") from None
        if not math.isfinite(stamp):
            raise DatasetError(f"{path} line {lineno}: non-finite timestamp {cols[0]!r}")
        t.append(stamp), names.append(cols[1]), lines.append(lineno)
    t_arr = np.asarray(t)
    check_increasing(t_arr, path, lines)
    return t_arr, names, lines


def associate_pairs(t_a: np.ndarray, t_b: np.ndarray, max_diff: float = MAX_PAIR_DIFF) -> np.ndarray:
    """(M, 2) index pairs ``(i, j)`` with ``|t_a[i] - t_b[j]| < max_diff``, as TUM's associate.py:
    the closest candidates first, each index used once; sorted by ``j``. Both inputs sorted."""
    lo = np.searchsorted(t_b, t_a - max_diff, side="left")
    hi = np.searchsorted(t_b, t_a + max_diff, side="right")
    counts = hi - lo
    ia = np.repeat(np.arange(len(t_a)), counts)
    ib = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts) + np.repeat(lo, counts)
    diff = np.abs(t_a[ia] - t_b[ib])
    keep = diff < max_diff
    ia, ib, diff = ia[keep], ib[keep], diff[keep]
    used_a, used_b = np.zeros(len(t_a), bool), np.zeros(len(t_b), bool)
    pairs = []
    for k in np.lexsort((ib, ia, diff)):
        i, j = ia[k], ib[k]
        if not used_a[i] and not used_b[j]:
            used_a[i] = used_b[j] = True
            pairs.append((i, j))
    pairs.sort(key=lambda p: p[1])
    return np.array(pairs, dtype=np.int64).reshape(-1, 2)


def poses_at(t: np.ndarray, t_gt: np.ndarray, T_gt: np.ndarray, path: Path) -> np.ndarray | None:
    """Ground truth at times ``t`` (interpolated, see the module docstring), or None with a warning."""
    j = np.searchsorted(t_gt, t, side="right")  # t_gt[j - 1] <= t < t_gt[j]
    lo, hi = np.clip(j - 1, 0, len(t_gt) - 1), np.clip(j, 0, len(t_gt) - 1)
    exact = (j > 0) & (t_gt[lo] == t)
    inside = (j > 0) & (j < len(t_gt)) & (t_gt[hi] - t_gt[lo] <= GT_MAX_GAP)
    near = associate(t, t_gt)
    out = np.empty((len(t), 4, 4))
    interp = inside & ~exact
    if interp.any():
        alpha = (t[interp] - t_gt[lo[interp]]) / (t_gt[hi[interp]] - t_gt[lo[interp]])
        out[interp] = se3.interpolate(T_gt[lo[interp]], T_gt[hi[interp]], alpha)
    out[exact] = T_gt[lo[exact]]
    nearest = ~inside & ~exact & (near >= 0)  # past the ends, or beside a gap in the ground truth
    out[nearest] = T_gt[near[nearest]]
    missing = ~(inside | exact | nearest)
    if missing.any():
        log.warning(
            "%s: ignoring the ground truth: %d of %d frames have no pose to interpolate from (first at t=%.3f s)",
            path, int(missing.sum()), len(t), float(t[np.flatnonzero(missing)[0]]),
        )
        return None
    return out


@dataclass(frozen=True)
class TumLayout:
    """What the TUM text files say: associated frames and their ground truth."""

    t: np.ndarray  # (K,) frame times = depth timestamps, s
    color: list[Path]
    depth: list[Path]
    listed: list[tuple[str, str]]  # where each frame's colour and depth files are listed
    gt_poses: np.ndarray | None  # (K, 4, 4) T_world_camera


def read_tum_layout(root: Path) -> TumLayout:
    rgb_txt, depth_txt = root / FILES["rgb"], root / FILES["depth"]
    t_rgb, rgb_names, rgb_lines = read_file_list(rgb_txt)
    t_depth, depth_names, depth_lines = read_file_list(depth_txt)
    pairs = associate_pairs(t_rgb, t_depth)
    if not len(pairs):
        raise DatasetError(
            f"{rgb_txt}: no colour image within {MAX_PAIR_DIFF} s of a depth image in {depth_txt} "
            f"(colour t=[{t_rgb[0]:.3f}, {t_rgb[-1]:.3f}] s, depth t=[{t_depth[0]:.3f}, {t_depth[-1]:.3f}] s)"
        )
    if len(pairs) < max(len(t_rgb), len(t_depth)):
        log.info("%s: %d of %d colour and %d of %d depth images associated", root, len(pairs), len(t_rgb),
                 len(pairs), len(t_depth))
    i, j = pairs[:, 0], pairs[:, 1]
    t = t_depth[j]
    gt_path = root / FILES["groundtruth"]
    gt_poses = None
    if gt_path.exists():
        t_gt, T_gt = read_tum(gt_path)
        gt_poses = poses_at(t, t_gt, T_gt, gt_path)
    return TumLayout(
        t=t,
        color=[root / rgb_names[k] for k in i],
        depth=[root / depth_names[k] for k in j],
        listed=[(f"{rgb_txt} line {rgb_lines[a]}", f"{depth_txt} line {depth_lines[b]}") for a, b in pairs],
        gt_poses=gt_poses,
    )


class TumDataset(RgbdSequence):
    def __init__(self, root: str | Path, cfg: DatasetConfig):
        root = require_folder(root)
        layout = read_tum_layout(root)
        intrinsics, intrinsics_from = find_intrinsics(root)
        info = DatasetInfo(name=root.name, format=FORMAT, root=root, timestamps=layout.t,
                           gt_poses=layout.gt_poses, intrinsics=intrinsics)
        super().__init__(info, layout.color, layout.depth, list(range(len(layout.t))), cfg,
                         cfg.depth_scale or DEPTH_SCALE, intrinsics_from, layout.listed)
