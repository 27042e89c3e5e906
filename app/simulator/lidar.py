"""The spinning LiDAR model and its mount on the robot.

Scans are *instantaneous*: every ray of scan k is cast from the single pose ``T_world_lidar``
at the scan's timestamp, so the simulated clouds carry no motion distortion (no per-column time
offsets, nothing to de-skew). A real 10 Hz spinning sensor smears a scan over 100 ms; a later
feature can add that by giving each column its own pose.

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
    mover_id: np.ndarray | None = None  # (N,) int32, the mover each point lies on (-1: static); with movers only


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
        """One sweep from ``T_world_lidar``. ``noise=False`` (or no ``rng``) gives exact ranges.
        ``movers``: moving objects, posed at ``time_s``, that occlude the static world."""
        R, t = T_world_lidar[:3, :3], T_world_lidar[:3, 3]
        dirs_world = self.directions @ R.T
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
        return LidarScan(points=points, intensity=intensity, object_id=obj,
                         mover_id=None if mover is None else mover[keep])
