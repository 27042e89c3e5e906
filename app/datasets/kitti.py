"""The ``kitti`` format: KITTI odometry (Velodyne scans, no IMU).

DATA is a sequence folder or a root holding ``sequences/<seq>/`` (with several sequences
``dataset.kitti_sequence`` picks one)::

    <root>/sequences/<seq>/velodyne/000000.bin ...   float32 x, y, z, reflectance
    <root>/sequences/<seq>/calib.txt                  P0..P3, Tr (velodyne -> cam0, 3x4)
    <root>/sequences/<seq>/times.txt                  one time (s) per scan index
    <root>/poses/<seq>.txt                            optional GT: cam0 poses, 3x4 row-major

Scans may start at any index: frame index = integer file stem, timestamp = ``times[stem]``,
GT = ``poses[stem]``. KITTI poses ``P_i`` are camera-0 poses in the first camera frame; as evo
and kiss-icp do, they become LiDAR poses ``T_world_velo_i = inv(Tr) @ P_i @ Tr`` (the world is
the LiDAR frame of scan 0).
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from flockmap.config import DatasetConfig
from flockmap.datasets.base import DatasetInfo
from flockmap.datasets.generic import ScanSequence, _data_lines, _floats, check_rigid, indexed_bin_scans, require_folder
from flockmap.io.trajectory import read_kitti
from flockmap.errors import DatasetError
from flockmap.geometry import se3

log = logging.getLogger(__name__)

FORMAT = "kitti"


def read_calib_tr(path: Path) -> np.ndarray | None:
    """``Tr`` (T_cam0_velo, 4x4) from an odometry calib.txt, or None when the file has none."""
    for lineno, line in _data_lines(path):
        key, _, rest = line.partition(":")
        if key.strip() in ("Tr", "Tr_velo_to_cam"):
            vals = _floats(path, lineno, rest, 12, "Tr: 12 numbers of a 3x4 matrix")
            T = np.eye(4)
            T[:3, :] = np.array(vals).reshape(3, 4)
            return check_rigid(T, f"{path} line {lineno}: Tr", atol=1e-3)
    return None


def resolve_sequence(data: Path, sequence: str | None) -> tuple[Path, Path | None]:
    """(sequence folder, KITTI root or None) for DATA being a sequence folder or a root."""
    if (data / "velodyne").is_dir():
        if sequence is not None and sequence != data.name:
            log.warning("%s is sequence %s; ignoring dataset.kitti_sequence=%s", data, data.name, sequence)
        return data, None
    seq_root = data / "sequences"
    if not seq_root.is_dir():
        raise DatasetError(f"{data}: not a KITTI odometry folder (no velodyne/ and no sequences/)")
    available = sorted(p.name for p in seq_root.iterdir() if (p / "velodyne").is_dir())
    if not available:
        raise DatasetError(f"{seq_root}: no sequence folder with a velodyne/ subfolder")
    if sequence is None:
        if len(available) > 1:
            raise DatasetError(
                f"{data}: holds {len(available)} sequences ({', '.join(available)}); "
                "pick one with dataset.kitti_sequence"
            )
        sequence = available[0]
    elif sequence not in available:
        raise DatasetError(f"{data}: no sequence {sequence!r} (has {', '.join(available)})")
    return seq_root / sequence, data


class KittiDataset(ScanSequence):
    def __init__(self, root: str | Path, cfg: DatasetConfig):
        data = require_folder(root)
        seq_dir, kitti_root = resolve_sequence(data, cfg.kitti_sequence)
        seq = seq_dir.name
        scans, stems, t = indexed_bin_scans(seq_dir / "velodyne", seq_dir / "times.txt")

        candidates = ([kitti_root / "poses" / f"{seq}.txt"] if kitti_root is not None else []) + [
            seq_dir.parent.parent / "poses" / f"{seq}.txt"
        ]
        pose_path = next((p for p in candidates if p.is_file()), None)
        gt_poses = None
        if pose_path is not None:
            P = read_kitti(pose_path).poses
            if stems[-1] >= len(P):
                raise DatasetError(
                    f"{pose_path}: {len(P)} poses, but scans go up to {scans[-1].name} (needs {stems[-1] + 1})"
                )
            calib = seq_dir / "calib.txt"
            if not calib.is_file():
                raise DatasetError(f"{calib}: no such file (needed to turn camera poses {pose_path.name} into LiDAR poses)")
            Tr = read_calib_tr(calib)
            if Tr is None:
                raise DatasetError(f"{calib}: no 'Tr:' line (velodyne -> cam0), needed to use the poses in {pose_path}")
            Tr_inv = se3.inv(Tr)
            gt_poses = np.stack([Tr_inv @ P[s] @ Tr for s in stems])
        else:
            log.info("%s: no ground-truth poses (looked for %s)", seq_dir, ", ".join(str(p) for p in candidates))

        info = DatasetInfo(
            name=f"kitti-{seq}", format=FORMAT, root=seq_dir, timestamps=t, gt_poses=gt_poses,
        )
        super().__init__(info, scans, stems, cfg.skip_bad_frames)
