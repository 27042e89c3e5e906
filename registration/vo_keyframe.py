"""A keyframe of the RGB-D visual odometry: its ORB features with trustworthy 3-D points, depth maps, images.

Frames are tracked against the current keyframe, not the previous frame: PnP uses its
keypoints' 3-D points (:func:`keypoint_points`: keypoints on depth edges get none), the
refinement its vertex/normal maps, the fallback its colour and depth as an Open3D RGBDImage
(:func:`open3d_rgbd`, at ``fallback_scale``, built once on demand).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import open3d as o3d

from flockmap.geometry.camera import CameraIntrinsics
from flockmap.registration.depth_maps import DepthMap, depth_map
from flockmap.registration.orb_features import Features
from flockmap.registration.vo_params import VoParams


@dataclass
class Keyframe:
    id: int
    T_world_keyframe: np.ndarray
    features: Features  # those with a 3-D point
    points: np.ndarray  # Mx3, keyframe camera frame
    dmap: DepthMap
    rgb: np.ndarray
    depth: np.ndarray
    _rgbd: object = None

    def rgbd(self, params: VoParams):
        """The keyframe as Open3D's RGBDImage for its RGB-D odometry (cached)."""
        if self._rgbd is None:
            self._rgbd = open3d_rgbd(self.rgb, self.depth, params)
        return self._rgbd


def make_keyframe(key: int, T_world: np.ndarray, feats: Features, rgb: np.ndarray, depth: np.ndarray,
                  cam: CameraIntrinsics, params: VoParams) -> Keyframe:
    """Keyframe ``key`` at ``T_world`` from a frame's features, colour and depth (m)."""
    keep, pts = keypoint_points(feats, depth, cam, params)
    return Keyframe(key, T_world.copy(), feats.subset(keep), pts,
                    depth_map(depth, cam, params.map_stride, params.min_depth, params.max_depth), rgb, depth)


def keypoint_points(feats: Features, depth: np.ndarray, cam: CameraIntrinsics,
                    params: VoParams) -> tuple[np.ndarray, np.ndarray]:
    """Keypoints with a trustworthy depth (not on an occlusion edge: their 5x5 depth spread is
    within ``depth_edge`` of their depth): (their indices, their Nx3 camera-frame points)."""
    p = params
    if len(feats) == 0:
        return np.zeros(0, dtype=int), np.zeros((0, 3))
    kernel = np.ones((5, 5), np.uint8)
    d_max = cv2.dilate(depth, kernel)
    d_min = cv2.erode(depth, kernel)
    u = np.clip(np.rint(feats.uv[:, 0]).astype(int), 0, depth.shape[1] - 1)
    v = np.clip(np.rint(feats.uv[:, 1]).astype(int), 0, depth.shape[0] - 1)
    z = depth[v, u].astype(np.float64)
    ok = (z > p.min_depth) & (z <= p.max_depth) & (d_min[v, u] > 0) & (d_max[v, u] - d_min[v, u] <= p.depth_edge * z)
    keep = np.flatnonzero(ok)
    uv, z = feats.uv[keep], z[keep]
    pts = np.column_stack(((uv[:, 0] - cam.cx) * z / cam.fx, (uv[:, 1] - cam.cy) * z / cam.fy, z))
    return keep, pts


def open3d_rgbd(rgb: np.ndarray, depth: np.ndarray, params: VoParams):
    """Colour and depth (m) as Open3D's RGBDImage, resized by ``fallback_scale``."""
    s = params.fallback_scale
    if s != 1.0:
        rgb = cv2.resize(rgb, None, fx=s, fy=s, interpolation=cv2.INTER_AREA)
        depth = cv2.resize(depth, None, fx=s, fy=s, interpolation=cv2.INTER_NEAREST)
    return o3d.geometry.RGBDImage.create_from_color_and_depth(
        o3d.geometry.Image(np.ascontiguousarray(rgb)), o3d.geometry.Image(np.ascontiguousarray(depth, np.float32)),
        depth_scale=1.0, depth_trunc=params.max_depth, convert_rgb_to_intensity=True)
