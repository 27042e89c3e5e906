"""The odometry's local map: one point (with its normal) per voxel, around the sensor."""

from __future__ import annotations

import numpy as np
import open3d as o3d

from registration.voxel import to_o3d, voxel_keys


class LocalMap:
    """Points in the world frame, at most one per voxel; first come, first kept.

    Keeping the first point, not a running average, keeps the map crisp and the update a
    membership test. Points farther than ``radius`` from the sensor are dropped.
    """

    def __init__(self, voxel_size: float, radius: float):
        self.voxel_size = voxel_size
        self.radius = radius
        self.keys = np.zeros(0, dtype=np.int64)  # sorted
        self.points = np.zeros((0, 3))
        self.normals = np.zeros((0, 3))
        self._cloud: o3d.geometry.PointCloud | None = None

    def __len__(self) -> int:
        return len(self.keys)

    def new_voxel_mask(self, points_world: np.ndarray) -> np.ndarray:
        """True for the first point of each voxel that the map does not hold yet."""
        keys = voxel_keys(points_world, self.voxel_size)
        uniq, first = np.unique(keys, return_index=True)
        pos = np.searchsorted(self.keys, uniq)
        pos_c = np.minimum(pos, max(len(self.keys) - 1, 0))
        known = (len(self.keys) > 0) & (self.keys[pos_c] == uniq) if len(self.keys) else np.zeros(len(uniq), bool)
        mask = np.zeros(len(points_world), dtype=bool)
        mask[first[~known]] = True
        return mask

    def add(self, points_world: np.ndarray, normals_world: np.ndarray) -> None:
        """Add points that fall in unoccupied voxels (call ``new_voxel_mask`` first to pick them)."""
        if len(points_world) == 0:
            return
        keys = voxel_keys(points_world, self.voxel_size)
        all_keys = np.concatenate([self.keys, keys])
        order = np.argsort(all_keys, kind="stable")
        self.keys = all_keys[order]
        self.points = np.concatenate([self.points, points_world])[order]
        self.normals = np.concatenate([self.normals, normals_world])[order]
        self._cloud = None

    def remove_far(self, center_world: np.ndarray) -> None:
        d = self.points - center_world
        keep = np.einsum("ij,ij->i", d, d) <= self.radius * self.radius
        if not keep.all():
            self.keys, self.points, self.normals = self.keys[keep], self.points[keep], self.normals[keep]
            self._cloud = None

    def cloud(self) -> o3d.geometry.PointCloud:
        """The map as an Open3D cloud with normals (cached until the map changes)."""
        if self._cloud is None:
            self._cloud = to_o3d(self.points, self.normals)
        return self._cloud
