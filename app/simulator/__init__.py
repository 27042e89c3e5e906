"""The simulator: a procedural city, a closed tour through it, a LiDAR and an IMU.

``simulate(cfg, out_dir)`` writes one ``flockmap-sim`` folder (layout in
:mod:`flockmap.simulator.writer`). The pieces, one concept per module:

* :mod:`~flockmap.simulator.world`      seeded world objects, merged mesh, shared raycasting scene
* :mod:`~flockmap.simulator.trajectory` the tour: periodic spline by arc length, time law, analytic states
* :mod:`~flockmap.simulator.lidar`      the LiDAR model and ``T_IMU_LIDAR``
* :mod:`~flockmap.simulator.imu`        ideal and noisy IMU readings
* :mod:`~flockmap.simulator.movers`     moving cars and pedestrians (``simulator.dynamic``)
* :mod:`~flockmap.simulator.writer`     the output files

The RGB-D simulator (a furnished room, a handheld camera) is :mod:`flockmap.simulator.rgbd`.

Randomness: the world draws from ``default_rng(seed)``; LiDAR scan k from
``default_rng([seed, 101, k])``; each IMU noise channel from its own ``default_rng([seed, 202, c])``.
So the same config gives the same bytes, and a capped run (``max_frames``) is a prefix of the
full run.
"""

from __future__ import annotations

import logging
import re
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from flockmap.config import SimulatorConfig
from flockmap.simulator import writer
from flockmap.simulator.imu import ImuModel, imu_meta_entries, sample_times
from flockmap.simulator.lidar import T_IMU_LIDAR, LidarModel, column_offsets
from flockmap.simulator.movers import MoverSet
from flockmap.simulator.outdir import SimulationError, prepare_out_dir, remove_stale_frames
from flockmap.simulator.trajectory import Trajectory, default_speed
from flockmap.simulator.dynamic import DYNAMIC_DIR, DynamicWriter, add_movers, dynamic_files, dynamic_meta
from flockmap.simulator.world import World, generate_world
from flockmap.fusion.imu import GRAVITY_M_S2

log = logging.getLogger(__name__)

MIN_CLEARANCE_M = 1.5  # the driven path keeps at least this far from every obstacle
LIDAR_STREAM = 101  # scan k draws its range noise from default_rng([seed, 101, k])


@dataclass(frozen=True)
class SimulationSummary:
    out_dir: Path
    frames: int
    duration_s: float  # time of the last scan
    tour_length_m: float  # the whole closed tour (also when max_frames cut the run short)
    speed_m_s: float  # cruise speed
    imu_samples: int
    mean_points_per_scan: float
    min_clearance_m: float
    wall_time_s: float


@dataclass
class Scenario:
    """Everything a run is made of, before anything is written."""

    cfg: SimulatorConfig
    world: World
    trajectory: Trajectory
    lidar: LidarModel
    imu: ImuModel
    T_imu_lidar: np.ndarray
    min_clearance_m: float
    movers: MoverSet | None = None  # with simulator.dynamic > 0
    calibrated_fraction: float = 0.0  # the movers' share of the returns over the calibration scans

    @property
    def total_frames(self) -> int:
        """Scans of the full tour: k / rate_hz for every k with k / rate_hz <= the tour's end."""
        return int(np.floor(self.trajectory.duration * self.cfg.rate_hz + 1e-6)) + 1

    def scan_times(self, max_frames: int | None = None) -> np.ndarray:
        n = self.total_frames if max_frames is None else min(self.total_frames, int(max_frames))
        return np.arange(n) / self.cfg.rate_hz

    def T_world_lidar(self, t: np.ndarray) -> np.ndarray:
        """(N, 4, 4) ground-truth LiDAR poses at times ``t``."""
        return self.trajectory.T_world_body(t) @ self.T_imu_lidar

    def scan(self, index: int, T_world_lidar: np.ndarray | None = None, noise: bool = True):
        """Scan ``index`` (its own noise stream), at its scan-time pose unless one is given."""
        if T_world_lidar is None:
            T_world_lidar = self.T_world_lidar(np.array([index / self.cfg.rate_hz]))[0]
        rng = np.random.default_rng([self.cfg.seed, LIDAR_STREAM, index])
        return self.lidar.scan(self.world, T_world_lidar, rng, noise=noise, movers=self.movers,
                               time_s=index / self.cfg.rate_hz)

    def rolling_scan(self, index: int, noise: bool = True):
        """Scan ``index`` as a rolling sweep ending at its stamp (``flockmap.simulator.lidar``):
        ``(scan, point_times)``, each point's time in seconds from the stamp (<= 0)."""
        offsets = column_offsets(self.cfg.lidar.columns, 1.0 / self.cfg.rate_hz)
        scan = self.scan(index, self.T_world_lidar(index / self.cfg.rate_hz + offsets), noise=noise)
        return scan, offsets[scan.column]


def build_scenario(cfg: SimulatorConfig) -> Scenario:
    if cfg.seed < 0:
        raise SimulationError(f"simulator.seed must be >= 0, got {cfg.seed}")
    body_height = cfg.lidar.mount_height - T_IMU_LIDAR[2, 3]
    if body_height <= 0.0:
        raise SimulationError(
            f"simulator.lidar.mount_height must exceed {T_IMU_LIDAR[2, 3]} m (the LiDAR sits "
            f"that far above the IMU), got {cfg.lidar.mount_height}"
        )
    speed = cfg.speed_m_s if cfg.speed_m_s is not None else default_speed(cfg.size)
    world = generate_world(cfg.size, cfg.seed, repetitive=cfg.repetitive)
    trajectory = Trajectory(world, speed, cfg.stationary_s, body_height, laps=cfg.laps)
    clearance = float(world.clearance(trajectory.path_xy()).min())
    if clearance < MIN_CLEARANCE_M:  # a generator bug, not a user error
        raise RuntimeError(f"tour passes {clearance:.2f} m from an obstacle (< {MIN_CLEARANCE_M} m)")
    sc = Scenario(cfg, world, trajectory, LidarModel(cfg.lidar), ImuModel(cfg.imu), T_IMU_LIDAR.copy(), clearance)
    if cfg.dynamic > 0:
        add_movers(sc)
    return sc


_OURS = set(writer.FILES.values()) | {DYNAMIC_DIR}
_SCAN_RE = re.compile(r"^\d{6}\.bin$")


def _meta(sc: Scenario, frames: int, times: np.ndarray, imu_samples: int,
          dynamic_fraction: float | None = None) -> list[tuple]:
    cfg, li, im = sc.cfg, sc.cfg.lidar, sc.cfg.imu
    f = writer.FILES
    return [
        ("format", writer.FORMAT),
        ("version", writer.VERSION),
        ("seed", cfg.seed),
        *([("repetitive", True, "identical blocks and street furniture, no grid jitter")] if cfg.repetitive else []),
        *([("laps", cfg.laps, "the closed tour driven this many times without stopping")] if cfg.laps > 1 else []),
        ("size_m", cfg.size, "world side, metres"),
        ("rate_hz", cfg.rate_hz, "LiDAR scan rate; scan k at t = k / rate_hz, t0 = 0"),
        ("frames", frames),
        ("duration_s", float(times[-1]), "time of the last scan"),
        ("stationary_s", cfg.stationary_s, "at rest from t = 0 for this long (IMU alignment)"),
        ("speed_m_s", sc.trajectory.cruise_speed, "cruise speed; slower in corners, 0 at both ends"),
        ("tour_length_m", round(sc.trajectory.length, 6), "the whole closed tour"),
        ("tour_duration_s", round(sc.trajectory.duration, 6), "back at rest at the start"),
        ("min_clearance_m", round(sc.min_clearance_m, 6), "driven path to the nearest obstacle"),
        ("gravity_m_s2", GRAVITY_M_S2),
        *([("motion_distortion", True, "rolling sweeps: columns fired in azimuth order over 1 / rate_hz, each from "
            "its own time's pose; the stamp (and the ground truth) is the sweep's end")]
          if cfg.motion_distortion else
          [("motion_distortion", False, "instantaneous sweeps: every ray from the scan-time pose")]),
        *(dynamic_meta(sc, dynamic_fraction) if sc.movers is not None else []),
        ("groundtruth_frame", "lidar", "groundtruth.txt holds T_world_lidar"),
        ("imu_frame", "body", "x forward, y left, z up; IMU = body frame"),
        ("lidar", [
            ("beams", li.beams),
            ("columns", li.columns),
            ("fov_up_deg", li.fov_up_deg),
            ("fov_down_deg", li.fov_down_deg),
            ("max_range", li.max_range, "m; farther returns and misses are dropped"),
            ("range_noise_sigma", li.range_noise_sigma, "m, Gaussian, along the ray"),
            ("mount_height", li.mount_height, "m above the ground"),
            ("intensity", "reflectivity * |cos(incidence)|", "in [0, 1]"),
        ]),
        ("imu", imu_meta_entries(im, imu_samples, "up to the last scan time")),
        ("T_imu_lidar", sc.T_imu_lidar.tolist(), "4x4, maps LiDAR-frame points into the IMU frame"),
        ("files", [
            ("scans", f["scans"] + "/", "NNNNNN.bin, float32 x y z intensity, LiDAR frame"),
            ("times", f["times"]),
            ("imu", f["imu"], "EuRoC: timestamp [ns], gyro xyz [rad/s], accel xyz [m/s^2]"),
            ("groundtruth", f["groundtruth"], "TUM: timestamp tx ty tz qx qy qz qw"),
            ("world", f["world"]),
            *([("point_times", f["point_times"] + "/", "NNNNNN.bin, float32 seconds of each point of the scan "
                "from its stamp, <= 0")] if cfg.motion_distortion else []),
            *(dynamic_files() if sc.movers is not None else []),
        ]),
    ]


def simulate(cfg: SimulatorConfig, out_dir: str | Path, max_frames: int | None = None,
             progress: bool = True) -> SimulationSummary:
    """Simulate the tour of ``cfg`` and write it into ``out_dir``.

    ``max_frames`` caps the number of scans (the IMU then stops at the last written scan);
    the output is then a prefix of the full run's.
    """
    start = time.perf_counter()
    if max_frames is not None and max_frames < 1:
        raise SimulationError(f"max_frames must be >= 1, got {max_frames}")
    out_dir = Path(out_dir)
    prepare_out_dir(out_dir, _OURS)
    sc = build_scenario(cfg)
    times = sc.scan_times(max_frames)
    frames = len(times)
    poses = sc.T_world_lidar(times)
    log.info("world %d m, seed %d: %d objects; tour %.1f m, %d scans", cfg.size, cfg.seed,
             len(sc.world.objects), sc.trajectory.length, frames)

    writer.write_world_ply(out_dir / writer.FILES["world"], sc.world.mesh())
    scans_dir = out_dir / writer.FILES["scans"]
    scans_dir.mkdir(exist_ok=True)
    total_points = dynamic_points = 0
    times_dir = writer.prepare_point_times(out_dir, cfg.motion_distortion)
    labels = DynamicWriter(out_dir, sc) if sc.movers is not None else None
    for k in tqdm(range(frames), desc="simulate", unit="scan", disable=not progress):
        if cfg.motion_distortion:
            scan, point_times = sc.rolling_scan(k)
            writer.write_point_times(writer.point_times_path(out_dir, k), point_times)
        else:
            scan = sc.scan(k, poses[k])
        writer.write_scan(writer.scan_path(out_dir, k), scan.points, scan.intensity)
        total_points += len(scan.points)
        if labels is not None:
            dynamic_points += labels.write_labels(k, scan.mover_id)
    remove_stale_frames(scans_dir, frames, _SCAN_RE)
    if times_dir is not None:
        remove_stale_frames(times_dir, frames, _SCAN_RE)
    if labels is None and (out_dir / DYNAMIC_DIR).is_dir():  # a previous dynamic run's labels
        shutil.rmtree(out_dir / DYNAMIC_DIR)
    dynamic_fraction = None
    if labels is not None:
        labels.finish(frames, times)
        dynamic_fraction = dynamic_points / max(total_points, 1)

    imu = sc.imu.measure(sc.trajectory, sample_times(cfg.imu.rate_hz, float(times[-1])), cfg.seed)
    writer.write_imu_csv(out_dir / writer.FILES["imu"], imu)
    writer.write_times(out_dir / writer.FILES["times"], times)
    writer.write_groundtruth(out_dir / writer.FILES["groundtruth"], times, poses)
    writer.write_meta(out_dir / writer.FILES["meta"], _meta(sc, frames, times, len(imu), dynamic_fraction))
    return SimulationSummary(
        out_dir=out_dir,
        frames=frames,
        duration_s=float(times[-1]),
        tour_length_m=sc.trajectory.length,
        speed_m_s=sc.trajectory.cruise_speed,
        imu_samples=len(imu),
        mean_points_per_scan=total_points / frames,
        min_clearance_m=sc.min_clearance_m,
        wall_time_s=time.perf_counter() - start,
    )


__all__ = ["simulate", "build_scenario", "Scenario", "SimulationSummary", "SimulationError"]
