"""What both mappers share: input checks at the door, the IMU stream, the filter's set-up and start.

The mappers (:mod:`flockmap.mappers.lidar`, :mod:`flockmap.mappers.rgbd`) take frames one at a
time from the caller's own driver; everything here is per mapper, never global.
"""

from __future__ import annotations

import logging
import math
import time

import numpy as np

from flockmap.config import FlockmapConfig
from flockmap.errors import FlockmapError
from flockmap.fusion.adaptive import WindowedNoiseAdapter
from flockmap.fusion.ekf import EkfParams, PoseEkf, static_alignment
from flockmap.fusion.imu import MAX_ACCEL_M_S2, MAX_GYRO_RAD_S, ImuNoise, ImuSamples, implausible
from flockmap.geometry import se3
from flockmap.io.trajectory import Trajectory

log = logging.getLogger(__name__)

#: The static alignment looks at this much IMU data (s) around the first frame.
ALIGNMENT_WINDOW_S = 0.5


class MapperInputError(FlockmapError):
    """A frame handed to a mapper is unusable: wrong shape, non-finite values, time going back."""


class Throughput:
    """``frames`` and ``fps`` of a run result with ``trajectory`` and ``runtime_s`` (per-frame work)."""

    @property
    def frames(self) -> int:
        return len(self.trajectory)

    @property
    def fps(self) -> float:
        return self.frames / self.runtime_s if self.runtime_s > 0 else float("nan")


def check_timestamp(timestamp, previous: float | None) -> float:
    """A finite float, strictly after ``previous``."""
    try:
        t = float(timestamp)
    except (TypeError, ValueError):
        raise MapperInputError(f"timestamp must be a number of seconds, got {timestamp!r}") from None
    if not math.isfinite(t):
        raise MapperInputError(f"timestamp is not finite: {t}")
    if previous is not None and t <= previous:
        raise MapperInputError(f"timestamp {t:.6f} s is not after the previous frame's {previous:.6f} s")
    return t


def check_points(points) -> np.ndarray:
    """An (N, 3) float64 array of finite coordinates (metres, sensor frame)."""
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise MapperInputError(f"points must have shape (N, 3), got {pts.shape}")
    if not np.isfinite(pts).all():
        raise MapperInputError(f"points hold {int((~np.isfinite(pts)).any(axis=1).sum())} non-finite rows")
    return pts


def imu_samples(imu) -> ImuSamples:
    """``imu`` as :class:`ImuSamples`: an ``(N, 7)`` array ``[t, gx, gy, gz, ax, ay, az]`` (s, rad/s,
    m/s^2 specific force), or ImuSamples already. Times must be finite and increasing."""
    if isinstance(imu, ImuSamples):
        return imu
    a = np.asarray(imu, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 7:
        raise MapperInputError(f"imu must have shape (N, 7) as [t, gx, gy, gz, ax, ay, az], got {a.shape}")
    if not np.isfinite(a).all():
        raise MapperInputError("imu holds non-finite values")
    if len(a) > 1 and np.any(np.diff(a[:, 0]) <= 0):
        raise MapperInputError("imu sample times must be strictly increasing")
    bad = implausible(a[:, 1:4], a[:, 4:7])
    if bad.any():
        raise MapperInputError(f"imu row {int(np.argmax(bad))}: a rate beyond {MAX_GYRO_RAD_S:g} rad/s or a specific "
                               f"force beyond {MAX_ACCEL_M_S2:g} m/s^2 (a corrupt sample)")
    return ImuSamples(a[:, 0].copy(), a[:, 1:4].copy(), a[:, 4:7].copy())


def params_from(cls, *sections):
    """The library dataclass ``cls`` built from its fields in the config ``sections`` (the first
    that has a field wins): the config's sections are generated from these dataclasses."""
    return cls(**{k: getattr(next(s for s in sections if hasattr(s, k)), k) for k in cls.__dataclass_fields__})


def ekf_params(cfg: FlockmapConfig, noise_from_data: ImuNoise | None = None) -> EkfParams:
    e = cfg.ekf
    return EkfParams(imu_noise(cfg, noise_from_data), e.q_scale, e.cv_accel_sigma, e.cv_gyro_sigma,
                     e.nis_gate_probability, e.max_consecutive_rejections, outliers=e.outliers)


def imu_noise(cfg: FlockmapConfig, from_data: ImuNoise | None) -> ImuNoise:
    """The filter's IMU densities: a configured value wins, then the data's metadata, then the MEMS
    defaults of :class:`ImuNoise`. A configured value is used as it is (the config checks it)."""
    base = from_data or ImuNoise()
    e = cfg.ekf
    pick = lambda configured, fallback: fallback if configured is None else configured  # noqa: E731
    return ImuNoise(
        accel_noise_density=pick(e.accel_noise_density, base.accel_noise_density),
        gyro_noise_density=pick(e.gyro_noise_density, base.gyro_noise_density),
        accel_bias_random_walk=pick(e.accel_bias_random_walk, base.accel_bias_random_walk),
        gyro_bias_random_walk=pick(e.gyro_bias_random_walk, base.gyro_bias_random_walk),
    )


def make_filter(cfg: FlockmapConfig, use_imu: bool, noise: ImuNoise | None) -> PoseEkf:
    adapter = WindowedNoiseAdapter(cfg.ekf.adaptive_window) if cfg.ekf.adaptive_r else None
    return PoseEkf(ekf_params(cfg, noise), use_imu=use_imu, adapter=adapter)


def start_filter(ekf: PoseEkf, t0: float, imu_window: ImuSamples | None) -> bool:
    """World frame: gravity-aligned at the first IMU pose (with an IMU), else the first sensor pose.

    ``imu_window`` holds the samples around the first frame (a driver waiting for a static start
    passes about :data:`ALIGNMENT_WINDOW_S` of them). True when the world frame is gravity-aligned.
    """
    if imu_window is None:  # the filter's body is the sensor itself
        ekf.initialize(t0, np.eye(4), sigma_v=5.0)
        return False
    aligned = static_alignment(imu_window)
    if aligned is None:
        log.info("first IMU samples are not static: assuming a level start, unknown velocity")
        ekf.initialize(t0, np.eye(4), sigma_v=5.0)
        return False
    R_world_imu, bg = aligned
    ekf.initialize(t0, se3.make_T(R_world_imu), v_world=np.zeros(3), bg=bg, sigma_v=0.05, sigma_bg=0.002)
    return True


class ImuClock:
    """The IMU's nominal period, for telling a gap from a normal interval.

    Given at construction (``rate_hz``), or taken from the first samples the mapper sees (the
    median interval of the first 10 or more).
    """

    DEFAULT_PERIOD_S = 0.005

    def __init__(self, gap_factor: float, rate_hz: float | None = None):
        self.gap_factor = gap_factor
        self.period = 1.0 / rate_hz if rate_hz else None

    def observe(self, imu: ImuSamples) -> None:
        if self.period is None and len(imu) >= 10:
            self.period = float(np.median(np.diff(imu.t)))

    @property
    def max_gap(self) -> float:
        return self.gap_factor * (self.period or self.DEFAULT_PERIOD_S)


class ScanClock:
    """Scan stamps as the sensor's clock has them: a robust linear fit over the recent stamps.

    A spinning LiDAR sweeps at a near-constant rate, but a host that stamps its packets on
    arrival adds milliseconds of jitter to every stamp. Each scan is given a whole number of
    sensor periods since the previous one (a dropped scan counts two); a least-squares line
    through the last ``window`` (count, stamp) pairs (refitted once without the pairs more than
    three median deviations off) then gives the scan's time on the sensor's clock, which rejects
    the per-stamp jitter and keeps real gaps. A stamp more than ``tolerance``
    periods off the line (the rate changed, the driver restarted) is honoured as given and
    starts a new fit. ``window`` below 3: the stamps are used as given.
    """

    MIN_FIT = 3

    def __init__(self, window: int, tolerance: float = 0.25):
        self.window = int(window)
        self.tolerance = float(tolerance)
        self._counts: list[int] = []
        self._stamps: list[float] = []
        self._last: float | None = None  # the last corrected stamp

    def correct(self, t: float) -> float:
        """The stamp ``t`` on the fitted clock (``t`` itself until the fit has enough scans)."""
        if self.window < self.MIN_FIT:
            return t
        fitted = None
        if len(self._stamps) == 1:  # no period known yet: the next scan
            fitted, n = t, 1
        elif self._stamps:
            counts = np.asarray(self._counts, dtype=np.float64)
            if len(self._stamps) >= self.MIN_FIT:
                period, intercept = _robust_line(counts, np.asarray(self._stamps))
            else:
                period = float(np.median(np.diff(self._stamps) / np.diff(counts)))
                intercept = self._stamps[-1] - period * counts[-1]
            if period > 0:
                n = self._counts[-1] + max(1, round((t - (intercept + period * self._counts[-1])) / period))
                fitted = intercept + period * n
                if not (abs(t - fitted) <= self.tolerance * period and fitted > self._last):
                    fitted = None  # off the clock: a new segment starts here
        if fitted is None:
            self._counts, self._stamps = [0], [t]
            # never before the last corrected stamp: the filter's time only moves forward
            self._last = t if self._last is None or t > self._last else np.nextafter(self._last, np.inf)
            return self._last
        self._counts.append(n)
        self._stamps.append(t)
        del self._counts[:-self.window], self._stamps[:-self.window]
        if len(self._stamps) < self.MIN_FIT:
            fitted = t  # two stamps say little: use it as given
        self._last = fitted
        return fitted


def _robust_line(x: np.ndarray, y: np.ndarray) -> tuple[float, float]:
    """(slope, intercept) of y on x: least squares, refitted without the points more than three
    median absolute deviations off the first line."""
    slope, intercept = _line(x, y)
    r = np.abs(y - (intercept + slope * x))
    inliers = r <= 3.0 * max(float(np.median(r)), 1e-9)
    if 3 <= inliers.sum() < len(x):
        slope, intercept = _line(x[inliers], y[inliers])
    return slope, intercept


def _line(x: np.ndarray, y: np.ndarray) -> tuple[float, float]:
    """Least squares (slope, intercept) from the centred sums: ``np.polyfit(x, y, 1)``'s line
    without its SVD (0.3 ms a scan with two fits over 100 stamps)."""
    xm, ym = float(x.mean()), float(y.mean())
    dx = x - xm
    slope = float(dx @ (y - ym)) / float(dx @ dx)
    return slope, ym - slope * xm


def imu_rate_hz(imu: ImuSamples | None) -> float | None:
    """The nominal rate of a whole IMU stream (the median interval), or None without one."""
    if imu is None or len(imu) < 2:
        return None
    return 1.0 / float(np.median(np.diff(imu.t)))


class FrameLog:
    """What both mappers keep per frame and how they end: stamps, poses, the per-frame work time,
    and the result ``finish()`` closes the run into (a subclass's ``_close``)."""

    #: writes a result's files (``export.results.write_lidar_run`` / ``write_rgbd_run``)
    _writer = None

    def __init__(self):
        self._stamps: list[float] = []
        self._poses: list[np.ndarray] = []
        self._busy = 0.0  # s of per-frame work (and the end's optimisation), loading excluded
        self._result = None

    def _next_timestamp(self, timestamp) -> float:
        if self._result is not None:
            raise MapperInputError(f"register_frame after finish(): make a new {type(self).__name__}")
        return check_timestamp(timestamp, self._stamps[-1] if self._stamps else None)

    def _log(self, t: float, T_world_sensor: np.ndarray, t_start: float) -> np.ndarray:
        self._busy += time.perf_counter() - t_start
        self._stamps.append(t)
        self._poses.append(T_world_sensor)
        return np.array(T_world_sensor, dtype=np.float64)

    def _close(self, traj: Trajectory):
        raise NotImplementedError

    def finish(self) -> Trajectory:
        """Close the run (optimise, re-anchor every frame, rebuild the map); returns the trajectory,
        ``T_world_sensor`` per frame. Idempotent."""
        if self._result is None:
            if not self._poses:
                raise MapperInputError("finish() before any frame")
            self._result = self._close(Trajectory(np.array(self._poses), np.array(self._stamps)))
        return self._result.trajectory

    @property
    def trajectory(self) -> Trajectory:
        """The poses so far (the front end's until ``finish()``, the optimised ones after)."""
        if self._result is not None:
            return self._result.trajectory
        return Trajectory(np.array(self._poses).reshape(-1, 4, 4), np.array(self._stamps))

    def result(self, ground_truth: Trajectory | None = None):
        """Everything the run produced (``finish()`` first if needed), with the caller's ground truth
        of the same frames for evaluation."""
        self.finish()
        if ground_truth is not None and len(ground_truth) != self._result.frames:
            raise MapperInputError(f"ground truth has {len(ground_truth)} poses for {self._result.frames} frames")
        self._result.gt = ground_truth
        return self._result

    def save(self, out_dir, ground_truth: Trajectory | None = None, name: str = "flockmap",
             snapshot: bool = True) -> dict:
        """Write the files of ``flockmap run`` into ``out_dir``; returns the report."""
        return type(self)._writer(out_dir, self.result(ground_truth), self.config, name, snapshot=snapshot)
