"""Trajectory files: TUM, KITTI and Redwood/Open3D ``.log``, read strictly and written exactly.

Every pose is ``T_world_sensor`` (4x4 float64, maps points from the sensor frame to the world
frame; for KITTI that is camera 0, for ``.log`` the camera). Timestamps are seconds.

* TUM: one pose a line, ``timestamp tx ty tz qx qy qz qw``; lines starting with ``#`` are comments.
* KITTI: one pose a line, the first three rows of the 4x4 matrix, row-major (12 numbers).
* Redwood ``.log``: per frame a header line ``i j n`` and then the four rows of the 4x4
  camera-to-world matrix; frame-indexed, no timestamps.

Readers reject malformed input with :class:`~flockmap.errors.TrajectoryFileError` whose message is
one line ``<file>:<line>: <problem>``. Writers are atomic and print every value with ``repr``
(the shortest string that parses back to the same double), so write -> read round-trips.
"""

from __future__ import annotations

import logging

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from flockmap.errors import TrajectoryFileError
from flockmap.io.atomic import atomic_write_text
from flockmap.geometry import se3

log = logging.getLogger(__name__)

FORMATS = ("tum", "kitti", "log", "euroc")

#: Largest deviation of a file's rotation block from SO(3) that is accepted (R^T R vs I).
ROTATION_TOL = 1e-3
#: A TUM quaternion with a norm below this cannot be normalised.
_MIN_QUAT_NORM = 1e-8

_TUM_COLUMNS = "timestamp tx ty tz qx qy qz qw"


@dataclass(eq=False)
class Trajectory:
    """A sequence of poses ``T_world_sensor`` (N,4,4) with optional timestamps (N,) in seconds."""

    poses: np.ndarray
    timestamps: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.poses = np.asarray(self.poses, dtype=np.float64)
        if self.poses.ndim != 3 or self.poses.shape[1:] != (4, 4):
            raise ValueError(f"poses must have shape (N, 4, 4), got {self.poses.shape}")
        if self.timestamps is not None:
            self.timestamps = np.asarray(self.timestamps, dtype=np.float64)
            if self.timestamps.shape != (len(self.poses),):
                raise ValueError(
                    f"timestamps must have shape ({len(self.poses)},), got {self.timestamps.shape}"
                )

    def __len__(self) -> int:
        return len(self.poses)

    @property
    def positions(self) -> np.ndarray:
        """(N,3) sensor origins in the world frame."""
        return self.poses[:, :3, 3]


# --------------------------------------------------------------------------------------------
# reading

_Line = tuple[int, list[str]]  # (1-based line number, whitespace-separated tokens)


def _error(path: Path, problem: str, lineno: int | None = None) -> TrajectoryFileError:
    where = f"{path}:{lineno}" if lineno is not None else f"{path}"
    return TrajectoryFileError(f"{where}: {problem}")


def _data_lines(path: Path) -> list[_Line]:
    """Non-blank, non-comment lines of a text file, tokenised, with their line numbers."""
    if not path.exists():
        raise _error(path, "trajectory file not found")
    if not path.is_file():
        raise _error(path, "not a regular file")
    try:
        text = path.read_text(encoding="utf-8-sig")  # a UTF-8 byte-order mark is no data
    except (OSError, UnicodeDecodeError) as exc:
        raise _error(path, f"cannot read trajectory file ({type(exc).__name__}: {exc})") from None
    lines = []
    for lineno, raw in enumerate(text.splitlines(), start=1):
        stripped = raw.strip()
        if stripped and not stripped.startswith("#"):
            lines.append((lineno, stripped.replace(",", " ").split()))  # EuRoC's CSV: commas
    if not lines:
        raise _error(path, "no poses (the file is empty or holds only comments)")
    return lines


def _numbers(path: Path, line: _Line, count: int, layout: str) -> np.ndarray:
    """The ``count`` finite numbers of one line; ``layout`` names the expected columns."""
    lineno, tokens = line
    if len(tokens) != count:
        raise _error(path, f"expected {count} numbers ({layout}), found {len(tokens)}", lineno)
    values = np.empty(count)
    for k, token in enumerate(tokens):
        try:
            values[k] = float(token)
        except ValueError:
            raise _error(path, f"not a number: {token!r}", lineno) from None
        if not math.isfinite(values[k]):
            raise _error(path, f"non-finite value {token!r}", lineno)
    return values


def _check_rigid(path: Path, lineno: int, T: np.ndarray) -> None:
    """Reject a matrix whose rotation block is not in SO(3) within :data:`ROTATION_TOL`."""
    if not se3.is_rigid(T, atol=ROTATION_TOL):
        R = T[:3, :3]
        dev = float(np.max(np.abs(R.T @ R - np.eye(3))))
        raise _error(
            path,
            f"rotation block is not a rotation (max |R^T R - I| = {dev:.3g}, det R = "
            f"{np.linalg.det(R):.6g}; tolerance {ROTATION_TOL:g})",
            lineno,
        )


def _parse_tum(path: Path, lines: list[_Line]) -> Trajectory:
    rows = [_numbers(path, line, 8, _TUM_COLUMNS) for line in lines]
    poses = np.empty((len(rows), 4, 4))
    for k, (row, (lineno, _)) in enumerate(zip(rows, lines)):
        if np.linalg.norm(row[4:8]) < _MIN_QUAT_NORM:
            raise _error(path, "quaternion (qx qy qz qw) has zero norm", lineno)
        poses[k] = se3.from_quat_translation(row[4:8], row[1:4])
    stamps = np.array([row[0] for row in rows])
    return _in_time_order(path, poses, stamps, rows)


def _in_time_order(path: Path, poses: np.ndarray, stamps: np.ndarray, rows: list[np.ndarray]) -> Trajectory:
    """What evo reads, and what a hand-edited file holds: lines out of order are sorted (stably),
    lines repeated to the letter are dropped, each with one warning and its count; a timestamp
    repeated with another pose is kept, as evo keeps it (real TUM ground truth has one)."""
    table = np.asarray(rows, dtype=np.float64)
    if np.any(np.diff(stamps) < 0.0):
        order = np.argsort(stamps, kind="stable")
        moved = int(np.count_nonzero(order != np.arange(len(order))))
        log.warning("%s: %d lines out of time order; sorted by timestamp", path, moved)
        poses, stamps, table = poses[order], stamps[order], table[order]
    same = np.flatnonzero(np.all(table[1:] == table[:-1], axis=1)) + 1
    if same.size:
        log.warning("%s: %d repeated lines (same timestamp and pose) dropped", path, same.size)
        keep = np.setdiff1d(np.arange(len(stamps)), same)
        poses, stamps = poses[keep], stamps[keep]
    return Trajectory(poses, stamps)


def _parse_euroc(path: Path, lines: list[_Line]) -> Trajectory:
    """EuRoC's ``state_groundtruth_estimate0/data.csv``: 17 comma-separated columns, time in ns,
    ``p_RS_R`` (x, y, z), ``q_RS`` (w, x, y, z), then velocity and biases (ignored), as
    ``evo_ape euroc`` reads it."""
    rows = [_numbers(path, line, 17, "EuRoC: t[ns], p x y z, q w x y z, v x y z, bw x y z, ba x y z") for line in lines]
    poses = np.empty((len(rows), 4, 4))
    for k, (row, (lineno, _)) in enumerate(zip(rows, lines)):
        if np.linalg.norm(row[4:8]) < _MIN_QUAT_NORM:
            raise _error(path, "quaternion (qw qx qy qz) has zero norm", lineno)
        poses[k] = se3.from_quat_translation(row[[5, 6, 7, 4]], row[1:4])
    stamps = np.array([int(tokens[0]) if tokens[0].lstrip("-").isdigit() else float(tokens[0])
                       for _, tokens in lines], dtype=np.float64) / 1e9
    return _in_time_order(path, poses, stamps, [np.r_[stamps[k], r[1:8]] for k, r in enumerate(rows)])


def _parse_kitti(path: Path, lines: list[_Line]) -> Trajectory:
    poses = np.empty((len(lines), 4, 4))
    for k, line in enumerate(lines):
        poses[k] = np.vstack([_numbers(path, line, 12, "3x4 matrix, row-major").reshape(3, 4),
                              [0.0, 0.0, 0.0, 1.0]])
        _check_rigid(path, line[0], poses[k])
    return Trajectory(poses)


def _parse_log(path: Path, lines: list[_Line]) -> Trajectory:
    poses = []
    for k in range(0, len(lines), 5):
        lineno, header = lines[k]
        if len(header) != 3 or not all(tok.lstrip("-").isdigit() for tok in header):
            raise _error(path, f"expected a frame header of 3 integers 'i j n', found {' '.join(header)!r}",
                         lineno)
        rows = lines[k + 1: k + 5]
        if len(rows) < 4:
            raise _error(path, f"truncated frame: the header needs 4 matrix rows after it, found {len(rows)}",
                         lineno)
        T = np.array([_numbers(path, row, 4, "one row of the 4x4 matrix") for row in rows])
        if not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0], atol=ROTATION_TOL):
            raise _error(path, "last matrix row must be '0 0 0 1'", rows[3][0])
        _check_rigid(path, rows[0][0], T)
        poses.append(T)
    return Trajectory(np.array(poses))


_PARSERS: dict[str, Callable[[Path, list[_Line]], Trajectory]] = {
    "tum": _parse_tum,
    "kitti": _parse_kitti,
    "log": _parse_log,
    "euroc": _parse_euroc,
}


def _resolve_format(path: Path, lines: list[_Line], fmt: str) -> str:
    if fmt != "auto":
        if fmt not in FORMATS:
            raise _error(path, f"unknown trajectory format {fmt!r} (choose auto, {', '.join(FORMATS)})")
        return fmt
    if path.suffix.lower() == ".log":
        return "log"
    lineno, tokens = lines[0]
    by_columns = {8: "tum", 12: "kitti", 17: "euroc"}
    if len(tokens) not in by_columns:
        raise _error(
            path,
            f"cannot tell the format from {len(tokens)} columns (TUM has 8, KITTI 12, EuRoC's ground truth 17, "
            f"a .log file needs the .log extension); name the format explicitly",
            lineno,
        )
    return by_columns[len(tokens)]


def detect_format(path: str | Path) -> str:
    """``'log'`` for a ``.log`` extension, else ``'tum'``/``'kitti'`` by the first line's column count."""
    path = Path(path)
    return _resolve_format(path, _data_lines(path), "auto")


def read_trajectory(path: str | Path, fmt: str = "auto") -> Trajectory:
    """Read a TUM, KITTI or ``.log`` trajectory; ``fmt='auto'`` picks the format as :func:`detect_format`."""
    path = Path(path)
    lines = _data_lines(path)
    return _PARSERS[_resolve_format(path, lines, fmt)](path, lines)


def read_tum(path: str | Path) -> Trajectory:
    return read_trajectory(path, "tum")


def read_euroc_biases(path: str | Path) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """The bias columns of EuRoC's ``state_groundtruth_estimate0/data.csv`` (17 columns):
    ``(t (N,) s, gyro bias (N, 3) rad/s, accel bias (N, 3) m/s^2)``, in the IMU frame; None for a
    file of any other layout (a TUM file has no biases)."""
    path = Path(path)
    lines = _data_lines(path)
    if _resolve_format(path, lines, "auto") != "euroc":
        return None
    rows = np.array([_numbers(path, line, 17, "EuRoC: t[ns], p, q, v, bw, ba") for line in lines])
    order = np.argsort(rows[:, 0], kind="stable")
    return rows[order, 0] / 1e9, rows[order, 11:14], rows[order, 14:17]


def read_kitti(path: str | Path) -> Trajectory:
    return read_trajectory(path, "kitti")


def read_log(path: str | Path) -> Trajectory:
    return read_trajectory(path, "log")


# --------------------------------------------------------------------------------------------
# writing


def _fmt(values) -> str:
    """Space-separated shortest round-trip representations of floats."""
    return " ".join(repr(float(v)) for v in values)


def write_tum(path: str | Path, traj: Trajectory) -> Path:
    """Write ``timestamp tx ty tz qx qy qz qw`` lines (with a ``#`` header), atomically."""
    if traj.timestamps is None:
        raise TrajectoryFileError(f"{path}: cannot write a TUM file: the trajectory has no timestamps")
    lines = [f"# {_TUM_COLUMNS}"]
    for t, T in zip(traj.timestamps, traj.poses):
        lines.append(_fmt([t, *T[:3, 3], *se3.to_quat_xyzw(T[:3, :3])]))
    return atomic_write_text(path, "\n".join(lines) + "\n")


def write_kitti(path: str | Path, traj: Trajectory) -> Path:
    """Write the first three rows of each pose, row-major, one pose a line, atomically."""
    text = "".join(_fmt(T[:3, :].ravel()) + "\n" for T in traj.poses)
    return atomic_write_text(path, text)


def write_log(path: str | Path, traj: Trajectory, frame_ids=None) -> Path:
    """Write a Redwood/Open3D ``.log`` file (header ``i i i+1``, as Open3D does), atomically.

    ``frame_ids`` are the dataset's frame indices of the poses (default 0, 1, 2, ...)."""
    ids = range(len(traj)) if frame_ids is None else [int(i) for i in frame_ids]
    chunks = []
    for i, T in zip(ids, traj.poses):
        chunks.append(f"{i} {i} {i + 1}\n" + "".join(_fmt(row) + "\n" for row in T))
    return atomic_write_text(path, "".join(chunks))


_WRITERS: dict[str, Callable[[str | Path, Trajectory], Path]] = {
    "tum": write_tum,
    "kitti": write_kitti,
    "log": write_log,
}


def write_trajectory(path: str | Path, traj: Trajectory, fmt: str) -> Path:
    """Write ``traj`` as TUM, KITTI or ``.log`` (EuRoC's CSV is read, never written)."""
    if fmt not in _WRITERS:
        raise TrajectoryFileError(f"{path}: cannot write trajectory format {fmt!r} (choose {', '.join(_WRITERS)})")
    return _WRITERS[fmt](path, traj)
