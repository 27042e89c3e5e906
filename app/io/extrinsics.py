"""A rigid 4x4 transform from a text file: the ``--extrinsics T_imu_sensor.txt`` of every dataset.

Four lines of four numbers (whitespace or commas; ``#`` comments and blank lines ignored), as
``np.savetxt`` writes a 4x4 and as Kalibr's ``T_imu_cam`` reads when pasted. It must be finite,
its rotation block orthonormal with determinant +1 (within :data:`ROTATION_TOL`) and its last
row ``0 0 0 1``; anything else is a one-line :class:`ExtrinsicsError` naming the file.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from flockmap.errors import FlockmapError
from flockmap.geometry import se3

ROTATION_TOL = 1e-4  # |R^T R - I| per entry; a 6-digit file is well inside it


class ExtrinsicsError(FlockmapError):
    """An extrinsics file is missing, malformed or not a rigid transform."""


def parse_floats(path: Path, lineno: int, line: str, ncols: int, what: str,
                 error: type[FlockmapError] = FlockmapError) -> list[float]:
    """The ``ncols`` finite numbers of one text line (whitespace or commas), or one-line ``error``
    naming the file and line."""
    cols = line.replace(",", " ").split()
    if len(cols) != ncols:
        raise error(f"{path} line {lineno}: {len(cols)} values, expected {ncols} ({what})")
    try:
        vals = [float(c) for c in cols]
    except ValueError:
        raise error(f"{path} line {lineno}: non-numeric value in '{line[:60]}'") from None
    if not all(math.isfinite(v) for v in vals):
        raise error(f"{path} line {lineno}: non-finite value (NaN or inf)")
    return vals


def read_extrinsics(path: str | Path, allow_3x4: bool = False) -> np.ndarray:
    """The rigid 4x4 float64 transform in ``path``; raises :class:`ExtrinsicsError` naming it.
    ``allow_3x4``: three lines (the top 3x4 block) are accepted too, as a folder's
    ``T_imu_sensor.txt`` may hold."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise ExtrinsicsError(f"{path}: no such file (the extrinsics, a 4x4 T_imu_sensor matrix)") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ExtrinsicsError(f"{path}: cannot read the extrinsics ({exc.__class__.__name__}: {exc})") from None
    rows = []
    for lineno, raw in enumerate(text.splitlines(), start=1):
        line = raw.split("#", 1)[0].strip()
        if line:
            rows.append(parse_floats(path, lineno, line, 4, "a row of a 4x4 matrix", ExtrinsicsError))
    if allow_3x4 and len(rows) == 3:
        rows.append([0.0, 0.0, 0.0, 1.0])
    if len(rows) != 4:
        raise ExtrinsicsError(f"{path}: {len(rows)} rows, expected 4 (a 4x4 T_imu_sensor matrix)")
    T = np.array(rows, dtype=np.float64)
    if not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0], atol=1e-9):
        raise ExtrinsicsError(f"{path}: the last row is {' '.join(f'{v:g}' for v in T[3])}, expected 0 0 0 1")
    R = T[:3, :3]
    if not se3.is_rigid(T, atol=ROTATION_TOL):
        off = float(np.abs(R.T @ R - np.eye(3)).max())
        raise ExtrinsicsError(f"{path}: the rotation block is not a rotation (|R^T R - I| up to {off:.2g}, "
                              f"det {np.linalg.det(R):.4g}; need orthonormal with det +1)")
    return T
