"""The RGB-D simulator: a furnished room, a handheld loop through it, an RGB-D camera and an IMU.

``simulate_rgbd(cfg, out_dir)`` writes one ``flockmap-sim-rgbd`` folder (layout in
:mod:`flockmap.simulator.rgbd_writer`). The pieces:

* :mod:`~flockmap.simulator.room`        the seeded room and its procedural texture
* :mod:`~flockmap.simulator.handheld`    the closed handheld loop (analytic derivatives)
* :mod:`~flockmap.simulator.rgbd_camera` the Kinect-like camera model and ``T_IMU_CAMERA``
* :mod:`~flockmap.simulator.imu`         the IMU, shared with the LiDAR simulator

Frame k is at ``t = k / simulator.rgbd.rate_hz``, up to ``simulator.rgbd.duration_s`` (null:
the whole loop, back at rest at the start). Randomness: the room draws from
``default_rng([seed, 404])``; frame k's image noise from ``default_rng([seed, 303, k])``; the IMU
as in the LiDAR simulator. So the same config gives the same bytes, and a shorter run is a
prefix of a longer one.
"""

from __future__ import annotations

import dataclasses
import logging
import re
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import open3d as o3d
from tqdm import tqdm

from flockmap.config import SimRgbdConfig, SimulatorConfig
from flockmap.simulator import rgbd_writer as rw
from flockmap.simulator import writer
from flockmap.simulator.handheld import HandheldLoop
from flockmap.simulator.imu import ImuModel, imu_meta_entries, sample_times
from flockmap.simulator.outdir import SimulationError, prepare_out_dir, remove_stale_frames
from flockmap.simulator.rgbd_camera import T_IMU_CAMERA, RgbdCamera, RgbdImage, intrinsics_of
from flockmap.simulator.room import Room, generate_room
from flockmap.fusion.imu import GRAVITY_M_S2

log = logging.getLogger(__name__)

MIN_CLEARANCE_M = 0.5  # the camera keeps at least this far from every surface
FRAME_STREAM = 303  # frame k draws its image noise from default_rng([seed, 303, k])
_OURS = set(rw.FILES.values())
_IMAGE_RE = re.compile(r"^\d{6}\.png$")


def resized_camera(cfg: SimRgbdConfig, width: int, height: int) -> dict:
    """Config overrides for ``simulator.rgbd`` that render ``width`` x ``height`` with the same field of view."""
    return dataclasses.asdict(intrinsics_of(cfg).resized(width, height))


@dataclass(frozen=True)
class RgbdSimulationSummary:
    out_dir: Path
    frames: int
    duration_s: float  # time of the last frame
    loop_length_m: float
    loop_duration_s: float  # back at rest at the start
    speed_m_s: float  # nominal
    imu_samples: int
    size_bytes: int  # of everything written
    min_clearance_m: float
    wall_time_s: float


@dataclass
class RgbdScenario:
    """Everything a run is made of, before anything is written."""

    cfg: SimulatorConfig
    room: Room
    trajectory: HandheldLoop
    camera: RgbdCamera
    imu: ImuModel
    T_imu_camera: np.ndarray
    min_clearance_m: float

    @property
    def end_time(self) -> float:
        d = self.cfg.rgbd.duration_s
        return self.trajectory.duration if d is None else float(d)

    def frame_times(self, max_frames: int | None = None) -> np.ndarray:
        rate = self.cfg.rgbd.rate_hz
        n = int(np.floor(self.end_time * rate + 1e-6)) + 1
        n = n if max_frames is None else min(n, int(max_frames))
        return np.arange(n) / rate

    def T_world_camera(self, t: np.ndarray) -> np.ndarray:
        """(N, 4, 4) ground-truth camera poses at times ``t``."""
        return self.trajectory.T_world_body(t) @ self.T_imu_camera

    def render(self, index: int, T_world_camera: np.ndarray | None = None, noise: bool = True) -> RgbdImage:
        """Frame ``index`` (its own noise stream), at its frame-time pose unless one is given."""
        if T_world_camera is None:
            T_world_camera = self.T_world_camera(np.array([index / self.cfg.rgbd.rate_hz]))[0]
        rng = np.random.default_rng([self.cfg.seed, FRAME_STREAM, index])
        return self.camera.render(self.room, T_world_camera, rng, noise=noise)


def _clearance(room: Room, trajectory: HandheldLoop, T_imu_camera: np.ndarray) -> float:
    t = np.linspace(0.0, trajectory.duration, 2000)
    centres = (trajectory.T_world_body(t) @ T_imu_camera)[:, :3, 3]
    return float(room.scene().compute_distance(o3d.core.Tensor(centres.astype(np.float32))).numpy().min())


def build_rgbd_scenario(cfg: SimulatorConfig) -> RgbdScenario:
    if cfg.seed < 0:
        raise SimulationError(f"simulator.seed must be >= 0, got {cfg.seed}")
    room = generate_room(cfg.seed)
    trajectory = HandheldLoop(cfg.rgbd.speed_m_s, cfg.stationary_s)
    clearance = _clearance(room, trajectory, T_IMU_CAMERA)
    if clearance < MIN_CLEARANCE_M:  # a generator bug, not a user error
        raise RuntimeError(f"the camera passes {clearance:.2f} m from a surface (< {MIN_CLEARANCE_M} m)")
    return RgbdScenario(cfg, room, trajectory, RgbdCamera(cfg.rgbd), ImuModel(cfg.imu), T_IMU_CAMERA.copy(),
                        clearance)


def _meta(sc: RgbdScenario, times: np.ndarray, imu_samples: int) -> list[tuple]:
    cfg, c = sc.cfg, sc.cfg.rgbd
    f = rw.FILES
    return [
        ("format", rw.FORMAT),
        ("version", rw.VERSION),
        ("seed", cfg.seed),
        ("room_size_m", list(sc.room.size), "x, y, z; centred on the origin in x and y, floor at z = 0"),
        ("rate_hz", c.rate_hz, "frame k at t = k / rate_hz, t0 = 0"),
        ("frames", len(times)),
        ("duration_s", float(times[-1]), "time of the last frame"),
        ("stationary_s", cfg.stationary_s, "at rest from t = 0 for this long (IMU alignment)"),
        ("speed_m_s", sc.trajectory.cruise_speed, "nominal speed along the loop"),
        ("loop_length_m", round(sc.trajectory.length, 6), "the whole closed loop"),
        ("loop_duration_s", round(sc.trajectory.duration, 6), "back at rest at the start"),
        ("min_clearance_m", round(sc.min_clearance_m, 6), "camera centre to the nearest surface"),
        ("gravity_m_s2", GRAVITY_M_S2),
        ("groundtruth_frame", "camera", "groundtruth.txt holds T_world_camera; world z up"),
        ("camera_frame", "OpenCV", "x right, y down, z forward"),
        ("imu_frame", "body", "x forward, y left, z up; IMU = body frame"),
        ("camera", [
            ("width", c.width),
            ("height", c.height),
            ("fx", c.fx),
            ("fy", c.fy),
            ("cx", c.cx),
            ("cy", c.cy),
            ("depth_scale", c.depth_scale, "depth PNG units per metre"),
            ("depth_min", c.depth_min, "m; nearer reads 0"),
            ("depth_max", c.depth_max, "m; farther reads 0"),
            ("depth_sigma_a", c.depth_sigma_a, "m: axial noise sigma(z) = a + b (z - c)^2, Gaussian"),
            ("depth_sigma_b", c.depth_sigma_b, "1/m"),
            ("depth_sigma_c", c.depth_sigma_c, "m"),
            ("edge_dropout", c.edge_dropout, "probability that a pixel at a depth discontinuity reads 0"),
            ("color_noise_sigma", c.color_noise_sigma, "grey levels, Gaussian"),
        ]),
        ("imu", imu_meta_entries(cfg.imu, imu_samples, "up to the first at or after the last frame")),
        ("T_imu_camera", sc.T_imu_camera.tolist(), "4x4, maps camera-frame points into the IMU frame"),
        ("files", [
            ("rgb", f["rgb"] + "/", "NNNNNN.png, 8-bit RGB"),
            ("depth", f["depth"] + "/", "NNNNNN.png, 16-bit, depth_scale units per metre, 0 = invalid"),
            ("rgb_list", f["rgb_list"], "TUM: timestamp filename"),
            ("depth_list", f["depth_list"], "TUM: timestamp filename"),
            ("imu", f["imu"], "EuRoC: timestamp [ns], gyro xyz [rad/s], accel xyz [m/s^2]"),
            ("groundtruth", f["groundtruth"], "TUM: timestamp tx ty tz qx qy qz qw"),
            ("camera", f["camera"], "Open3D intrinsics JSON"),
            ("world", f["world"], "the room mesh"),
        ]),
    ]


def _tree_size(root: Path) -> int:
    return sum(p.stat().st_size for p in root.rglob("*") if p.is_file())


def simulate_rgbd(cfg: SimulatorConfig, out_dir: str | Path, max_frames: int | None = None,
                  progress: bool = True) -> RgbdSimulationSummary:
    """Simulate the handheld loop of ``cfg`` and write it into ``out_dir``.

    ``max_frames`` caps the number of frames. The IMU runs from t = 0 to its first sample at or after
    the last frame.
    """
    start = time.perf_counter()
    if max_frames is not None and max_frames < 1:
        raise SimulationError(f"max_frames must be >= 1, got {max_frames}")
    out_dir = Path(out_dir)
    prepare_out_dir(out_dir, _OURS)
    sc = build_rgbd_scenario(cfg)
    times = sc.frame_times(max_frames)
    poses = sc.T_world_camera(times)
    log.info("room seed %d: %d objects; loop %.1f m in %.1f s; %d frames", cfg.seed, len(sc.room.objects),
             sc.trajectory.length, sc.trajectory.duration, len(times))

    writer.write_world_ply(out_dir / rw.FILES["world"], sc.room.mesh())
    for kind in ("rgb", "depth"):
        (out_dir / rw.FILES[kind]).mkdir(exist_ok=True)
    for k in tqdm(range(len(times)), desc="simulate", unit="frame", disable=not progress):
        image = sc.render(k, poses[k])
        rw.write_png(out_dir / rw.image_name("rgb", k), image.rgb)
        rw.write_png(out_dir / rw.image_name("depth", k), image.depth)
    for kind in ("rgb", "depth"):
        remove_stale_frames(out_dir / rw.FILES[kind], len(times), _IMAGE_RE)

    rate = cfg.imu.rate_hz  # up to the first sample at or after the last frame (30 Hz is off the 200 Hz grid)
    imu = sc.imu.measure(sc.trajectory, sample_times(rate, np.ceil(times[-1] * rate - 1e-6) / rate), cfg.seed)
    writer.write_imu_csv(out_dir / rw.FILES["imu"], imu)
    rw.write_image_list(out_dir / rw.FILES["rgb_list"], times, "rgb", "color")
    rw.write_image_list(out_dir / rw.FILES["depth_list"], times, "depth", "depth")
    writer.write_groundtruth(out_dir / rw.FILES["groundtruth"], times, poses)
    rw.write_camera_json(out_dir / rw.FILES["camera"], sc.camera.intrinsics)
    writer.write_meta(out_dir / rw.FILES["meta"], _meta(sc, times, len(imu)), layout="app/simulator/rgbd_writer.py")
    return RgbdSimulationSummary(
        out_dir=out_dir, frames=len(times), duration_s=float(times[-1]),
        loop_length_m=sc.trajectory.length, loop_duration_s=sc.trajectory.duration,
        speed_m_s=sc.trajectory.cruise_speed, imu_samples=len(imu), size_bytes=_tree_size(out_dir),
        min_clearance_m=sc.min_clearance_m, wall_time_s=time.perf_counter() - start,
    )
