"""IMU streams in the EuRoC (ASL) CSV layout.

``#timestamp [ns],w_x,w_y,w_z,a_x,a_y,a_z``: a header line starting with ``#``, then one sample a
line, an integer timestamp in nanoseconds, angular velocity in rad/s, specific force in m/s^2.
Times come back in seconds (float64; at epoch-scale stamps that keeps ~0.2 us resolution).

A *gap* is an interval between consecutive samples longer than ``gap_factor`` times the median
sample period. Gaps are an error unless the caller allows them (the filter then predicts through
them with its constant-velocity model).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from flockmap.datasets.textfile import read_text_file
from flockmap.errors import DatasetError
from flockmap.fusion.imu import MAX_ACCEL_M_S2, MAX_GYRO_RAD_S, ImuSamples, implausible

log = logging.getLogger(__name__)

_COLUMNS = 7
_MAX_GAP_WARNINGS = 10


@dataclass(frozen=True)
class ImuCsv:
    """What :func:`read_imu_csv` found: the samples, the median period and the gaps."""

    samples: ImuSamples
    period: float  # median sample interval, s (nan with fewer than 2 samples)
    gaps: list[tuple[float, float]] = field(default_factory=list)  # (start_s, length_s)

    @property
    def rate_hz(self) -> float:
        return 1.0 / self.period if self.period > 0 else math.nan


def read_imu_csv(path: str | Path, gap_factor: float = 10.0) -> ImuCsv:
    """Parse and validate an EuRoC-layout IMU CSV; find its gaps (does not judge them).

    Raises :class:`DatasetError` naming the file (and line) for a missing or empty file, a wrong
    column count, a non-numeric or non-finite value, or timestamps that are not strictly increasing.
    """
    path = Path(path)
    text = read_text_file(path)

    stamps: list[int] = []
    values: list[list[float]] = []
    lines: list[int] = []
    for lineno, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        cols = [c.strip() for c in line.split(",")]
        if len(cols) != _COLUMNS:
            raise DatasetError(
                f"{path} line {lineno}: {len(cols)} columns, expected {_COLUMNS} "
                "(timestamp [ns], w_x, w_y, w_z, a_x, a_y, a_z)"
            )
        try:
            ts = int(cols[0])
        except ValueError:
            raise DatasetError(
                f"{path} line {lineno}: timestamp '{cols[0]}' is not an integer number of nanoseconds"
            ) from None
        try:
            row = [float(c) for c in cols[1:]]
        except ValueError:
            bad = next(c for c in cols[1:] if not _is_float(c))
            raise DatasetError(f"{path} line {lineno}: non-numeric value '{bad}'") from None
        if not all(math.isfinite(v) for v in row):
            raise DatasetError(f"{path} line {lineno}: non-finite value (NaN or inf)")

        if stamps and ts <= stamps[-1]:
            what = "duplicate timestamp" if ts == stamps[-1] else "timestamp goes backwards"
            raise DatasetError(
                f"{path} line {lineno}: {what} ({ts} ns after {stamps[-1]} ns on line {lines[-1]}); "
                "IMU timestamps must be strictly increasing"
            )
        stamps.append(ts)
        values.append(row)
        lines.append(lineno)

    if not stamps:
        raise DatasetError(f"{path}: empty IMU file (no samples)")

    t_ns = np.asarray(stamps, dtype=np.int64)
    t = t_ns / 1e9  # correctly rounded: 150000000 ns -> the same double as "0.15"
    v = np.asarray(values, dtype=np.float64)
    bad = implausible(v[:, 0:3], v[:, 3:6])
    if bad.any():
        raise DatasetError(f"{path} line {lines[int(np.argmax(bad))]}: a rate beyond {MAX_GYRO_RAD_S:g} rad/s or a "
                           f"specific force beyond {MAX_ACCEL_M_S2:g} m/s^2 (no IMU measures that: a corrupt sample)")
    samples = ImuSamples(t=t, gyro=v[:, 0:3].copy(), accel=v[:, 3:6].copy())

    if len(t_ns) < 2:
        return ImuCsv(samples, math.nan, [])
    dt_ns = np.diff(t_ns)
    period = float(np.median(dt_ns)) * 1e-9
    idx = np.flatnonzero(dt_ns * 1e-9 > gap_factor * period)
    gaps = [(float(t[i]), float(dt_ns[i]) * 1e-9) for i in idx]
    return ImuCsv(samples, period, gaps)


def load_imu_csv(
    path: str | Path, gap_factor: float = 10.0, allow_gaps: bool = False
) -> tuple[ImuSamples, list[tuple[float, float]]]:
    """Read an IMU CSV and judge its gaps: ``(samples, gaps)``.

    Gaps raise :class:`DatasetError` unless ``allow_gaps``; then each is logged as a warning.
    """
    path = Path(path)
    imu = read_imu_csv(path, gap_factor)
    if imu.gaps and not allow_gaps:
        start, length = imu.gaps[0]
        raise DatasetError(
            f"{path}: IMU gap of {length:.3f} s at t={start:.3f} s (nominal period {imu.period:.3f} s, "
            f"{len(imu.gaps)} gap{'s' if len(imu.gaps) != 1 else ''} in all); "
            "pass --allow-imu-gaps to predict through gaps with constant velocity"
        )
    for start, length in imu.gaps[:_MAX_GAP_WARNINGS]:
        log.warning(
            "%s: IMU gap of %.3f s at t=%.3f s (nominal period %.3f s); predicting through it with constant velocity",
            path, length, start, imu.period,
        )
    if len(imu.gaps) > _MAX_GAP_WARNINGS:
        log.warning("%s: ... and %d more IMU gaps", path, len(imu.gaps) - _MAX_GAP_WARNINGS)
    return imu.samples, imu.gaps


def _is_float(s: str) -> bool:
    try:
        float(s)
    except ValueError:
        return False
    return True
