"""The spinning LiDAR model and its mount on the robot.

By default scans are *instantaneous*: every ray of scan k is cast from the single pose
``T_world_lidar`` at the scan's timestamp, so the clouds carry no motion distortion. With
``simulator.motion_distortion`` (``flockmap simulate --motion-distortion``) the sweep rolls as a
real spinning sensor's does: the columns are fired in azimuth order over one scan period
(``1 / rate_hz``), column ``c`` at :func:`column_offsets` ``[c]`` seconds from the scan's stamp, and
each column's rays are cast from the ground-truth pose of its own time. The stamp is the *end* of
the sweep (the last column fires at the stamp, the first one ``(C - 1) / C`` periods before it),
as kiss-icp (it deskews to the newest point) and FAST-LIO (it deskews to the scan end) expect;
the ground truth of a scan is the pose at its stamp. Each point is expressed in the LiDAR frame
of its own time, as a real sensor reports it.

Rays that miss the world or hit beyond ``max_range`` are dropped; the rest get Gaussian range
noise along the ray. Points are ordered beam-major (beam 0 = lowest elevation, then azimuth from
+x counter-clockwise) and expressed in the LiDAR frame (x forward, y left, z up).
Intensity is the hit object's reflectivity times ``|cos(incidence angle)|``, in [0, 1].
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from flockmap.config import SimLidarConfig
from flockmap.simulator.movers import MoverSet
from flockmap.simulator.world import World
from flockmap.geometry import se3

# IMU (= body) frame to LiDAR: no rotation, the LiDAR 0.2 m ahead of and 0.3 m above the IMU.
T_IMU_LIDAR = se3.make_T(t=(0.2, 0.0, 0.3))


@dataclass(frozen=True)
class LidarScan:
    points: np.ndarray  # (N, 3) float64, LiDAR frame, metres
    intensity: np.ndarray  # (N,) float32 in [0, 1]
    object_id: np.ndarray  # (N,) int32, the world object each point lies on
    column: np.ndarray | None = None  # (N,) int, the azimuth column of each point's ray
    mover_id: np.ndarray | None = None  # (N,) int32, the mover each point lies on (-1: static); with movers only


def column_offsets(columns: int, period_s: float) -> np.ndarray:
    """(columns,) firing times of a rolling sweep's columns, seconds from the stamp (its end): the
    last column fires at 0, column ``c`` at ``-(columns - 1 - c) * period_s / columns``."""
    return -(columns - 1 - np.arange(columns)) * (period_s / columns)


class LidarModel:
    """A multi-beam spinning LiDAR; ray directions are computed once."""

    name = "lidar"

    def __init__(self, cfg: SimLidarConfig) -> None:
        self.cfg = cfg
        elevation = np.deg2rad(np.linspace(cfg.fov_down_deg, cfg.fov_up_deg, cfg.beams))
        azimuth = 2.0 * np.pi * np.arange(cfg.columns) / cfg.columns
        el, az = np.meshgrid(elevation, azimuth, indexing="ij")
        self.directions = np.stack(
            [np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=-1
        ).reshape(-1, 3)  # (beams * columns, 3), unit, LiDAR frame

    @property
    def num_rays(self) -> int:
        return len(self.directions)

    def scan(self, world: World, T_world_lidar: np.ndarray, rng: np.random.Generator | None = None,
             noise: bool = True, movers: MoverSet | None = None, time_s: float = 0.0) -> LidarScan:
        """One sweep from ``T_world_lidar``: one (4, 4) pose, or (columns, 4, 4) poses, one per
        column (a rolling sweep). ``noise=False`` (or no ``rng``) gives exact ranges. ``movers``:
        moving objects, posed at ``time_s`` (the whole sweep's, also for a rolling one), that
        occlude the static world."""
        t, dirs_world = self._rays_world(np.asarray(T_world_lidar))
        hits = world.raycast(np.broadcast_to(t, dirs_world.shape), dirs_world)
        reflectivity, mover = world.reflectivity, None
        if movers is not None:
            hits, mover = movers.occlude(hits, np.broadcast_to(t, dirs_world.shape), dirs_world, time_s,
                                         self.cfg.max_range)
            reflectivity = np.concatenate([reflectivity, movers.reflectivity])
        keep = hits.t <= self.cfg.max_range  # inf (a miss) compares False
        rng_m = hits.t[keep].astype(np.float64)
        if noise and rng is not None and self.cfg.range_noise_sigma > 0:
            rng_m = rng_m + rng.normal(0.0, self.cfg.range_noise_sigma, size=rng_m.shape)
            ok = (rng_m > 0.0) & (rng_m <= self.cfg.max_range)
            keep[np.flatnonzero(keep)[~ok]] = False
            rng_m = rng_m[ok]
        cos_inc = np.abs(np.einsum("ij,ij->i", hits.normal[keep].astype(np.float64), dirs_world[keep]))
        obj = hits.object_id[keep]
        intensity = (reflectivity[obj] * np.clip(cos_inc, 0.0, 1.0)).astype(np.float32)
        points = self.directions[keep] * rng_m[:, None]
        column = np.flatnonzero(keep) % self.cfg.columns
        return LidarScan(points=points, intensity=intensity, object_id=obj, column=column,
                         mover_id=None if mover is None else mover[keep])

    def _rays_world(self, T_world_lidar: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Ray origins ((3,) or (rays, 3)) and unit directions (rays, 3) in the world frame."""
        if T_world_lidar.ndim == 2:
            return T_world_lidar[:3, 3], self.directions @ T_world_lidar[:3, :3].T
        C = self.cfg.columns
        if T_world_lidar.shape != (C, 4, 4):
            raise ValueError(f"a rolling sweep needs ({C}, 4, 4) poses, got {T_world_lidar.shape}")
        dirs = self.directions.reshape(-1, C, 3)  # beam-major: (beams, columns, 3)
        dirs_world = np.einsum("cij,bcj->bci", T_world_lidar[:, :3, :3], dirs).reshape(-1, 3)
        origins = np.broadcast_to(T_world_lidar[None, :, :3, 3], dirs.shape).reshape(-1, 3)
        return origins, dirs_world
