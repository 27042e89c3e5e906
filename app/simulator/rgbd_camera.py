"""The simulated RGB-D camera (Kinect-like) and its mount on the handheld IMU.

Each frame is raycast from one pose ``T_world_camera`` (global shutter, colour and depth
registered to the same pinhole, :class:`flockmap.geometry.camera.CameraIntrinsics`, OpenCV frame:
x right, y down, z forward). Pixel ``(u, v)`` casts the ray ``((u - cx) / fx, (v - cy) / fy, 1)``,
so Open3D's ``t_hit`` is the depth along the optical axis.

* Colour: the room's textured albedo at the hit point times Lambertian shading from a ceiling
  light (``AMBIENT + (1 - AMBIENT) |n . l|``, view-independent), plus Gaussian pixel noise of
  ``color_noise_sigma`` grey levels, rounded to uint8.
* Depth: axial Gaussian noise of ``sigma(z) = a + b (z - c)^2`` (Nguyen, Izadi, Lovell 2012),
  quantised to ``1 / depth_scale`` m (uint16 PNG units); readings outside
  ``[depth_min, depth_max]`` and misses are 0; a pixel next to a depth discontinuity (a jump of
  more than ``EDGE_JUMP`` of its depth to a 4-neighbour) reads 0 with probability ``edge_dropout``.

Randomness: one generator per frame, drawn in a fixed order (colour noise, depth noise, dropout).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from flockmap.config import SimRgbdConfig
from flockmap.simulator.room import Room
from flockmap.geometry import se3
from flockmap.geometry.camera import CameraIntrinsics

# IMU (= body: x forward, y left, z up) to camera (x right, y down, z forward): the camera looks
# along body x, sits 3 cm ahead, 2 cm right and 1 cm above the IMU, misaligned by a fraction of a degree.
R_BODY_OPTICAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
T_IMU_CAMERA = se3.make_T(R_BODY_OPTICAL @ se3.so3_exp(np.deg2rad([0.4, -0.3, 0.2])), (0.03, -0.02, 0.01))
LIGHT_WORLD = np.array([0.0, 0.0, 2.8])  # m, a ceiling light in the middle of the room
AMBIENT = 0.35
EDGE_JUMP = 0.04  # relative depth jump to a neighbour that marks a discontinuity


def intrinsics_of(cfg: SimRgbdConfig) -> CameraIntrinsics:
    """The camera of ``simulator.rgbd`` (its intrinsics fields are CameraIntrinsics')."""
    return CameraIntrinsics(**{f.name: getattr(cfg, f.name) for f in dataclasses.fields(CameraIntrinsics)})


@dataclass(frozen=True)
class RgbdImage:
    rgb: np.ndarray  # (H, W, 3) uint8, RGB
    depth: np.ndarray  # (H, W) uint16, depth_scale units per metre, 0 = invalid
    object_id: np.ndarray  # (H, W) int32, the room object each pixel sees (-1: none)


class RgbdCamera:
    """Renders :class:`RgbdImage` frames of a :class:`Room`; the pixel rays are computed once."""

    def __init__(self, cfg: SimRgbdConfig) -> None:
        self.cfg = cfg
        self.intrinsics = intrinsics_of(cfg)
        v, u = np.mgrid[0:cfg.height, 0:cfg.width]
        self.rays = np.column_stack([((u - cfg.cx) / cfg.fx).ravel(), ((v - cfg.cy) / cfg.fy).ravel(),
                                     np.ones(u.size)])  # (H*W, 3), camera frame, z = 1

    def depth_sigma(self, z: np.ndarray) -> np.ndarray:
        c = self.cfg
        return c.depth_sigma_a + c.depth_sigma_b * (z - c.depth_sigma_c) ** 2

    def render(self, room: Room, T_world_camera: np.ndarray, rng: np.random.Generator | None = None,
               noise: bool = True) -> RgbdImage:
        """One frame from ``T_world_camera``; ``noise=False`` (or no ``rng``): noise-free (depth still quantised)."""
        c, shape = self.cfg, (self.cfg.height, self.cfg.width)
        R, origin = T_world_camera[:3, :3], T_world_camera[:3, 3]
        dirs = self.rays @ R.T
        hits = room.raycast(np.broadcast_to(origin, dirs.shape), dirs)
        z = hits.t.astype(np.float64)
        hit = np.isfinite(z)
        obj = np.where(hit, hits.object_id, 0)
        points = origin + dirs * np.where(hit, z, 0.0)[:, None]
        to_light = LIGHT_WORLD - points
        distance = np.sqrt(np.einsum("ij,ij->i", to_light, to_light))
        lambert = np.abs(np.einsum("ij,ij->i", hits.normal.astype(np.float64), to_light)) / np.maximum(distance, 1e-9)
        color = room.albedo(points, obj) * (AMBIENT + (1.0 - AMBIENT) * lambert)[:, None]
        color = np.where(hit[:, None], color, 0.0) * 255.0
        noisy = noise and rng is not None
        if noisy:
            color = color + rng.normal(0.0, c.color_noise_sigma, size=color.shape)
            z = z + rng.normal(0.0, 1.0, size=z.shape) * self.depth_sigma(np.where(hit, z, 0.0))
        valid = hit & (z >= c.depth_min) & (z <= c.depth_max)
        if noisy and c.edge_dropout > 0:
            drop = _edges(np.where(hit, hits.t, np.inf).reshape(shape)).ravel()
            valid &= ~(drop & (rng.random(z.shape) < c.edge_dropout))
        depth = np.where(valid, np.clip(np.rint(np.where(valid, z, 0.0) * c.depth_scale), 1, 65535), 0)
        rgb = np.clip(np.rint(color), 0, 255).astype(np.uint8).reshape(*shape, 3)
        return RgbdImage(rgb=rgb, depth=depth.astype(np.uint16).reshape(shape),
                         object_id=np.where(hit, hits.object_id, -1).astype(np.int32).reshape(shape))


def _edges(z: np.ndarray) -> np.ndarray:
    """Pixels whose depth differs from a 4-neighbour's by more than ``EDGE_JUMP`` of their own."""
    pad = np.pad(z, 1, mode="edge")
    jump = np.zeros(z.shape)
    for dv, du in ((0, 1), (2, 1), (1, 0), (1, 2)):
        diff = np.abs(pad[dv:dv + z.shape[0], du:du + z.shape[1]] - z)
        jump = np.maximum(jump, np.where(np.isnan(diff), np.inf, diff))
    with np.errstate(invalid="ignore"):
        return jump > EDGE_JUMP * np.where(np.isfinite(z), z, 0.0)
