"""The odometry's local map: one point (with its normal) per voxel, around the sensor."""

from __future__ import annotations

import numpy as np
import open3d as o3d

from flockmap.registration.voxel import VoxelSet


class LocalMap:
    """Points in the world frame, at most one per voxel; first come, first kept.

    Keeping the first point, not a running average, keeps the map crisp and the update a
    membership test. The Open3D cloud is the storage (ICP's target, grown in place);
    ``points``/``normals`` are zero-copy numpy views of it. Points farther than ``radius`` from
    the sensor are dropped.
    """

    def __init__(self, voxel_size: float, radius: float, prune_every_m: float | None = None):
        self.radius = radius
        self.prune_every_m = 0.1 * radius if prune_every_m is None else prune_every_m
        self.voxels = VoxelSet(voxel_size)
        self.cloud = o3d.geometry.PointCloud()
        self._keys = np.zeros(0, dtype=np.int64)  # voxel key of each cloud point, in cloud order
        self._last_prune: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.cloud.points)

    @property
    def points(self) -> np.ndarray:
        return np.asarray(self.cloud.points)

    @property
    def normals(self) -> np.ndarray:
        return np.asarray(self.cloud.normals)

    def new_points(self, points_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(indices, voxel keys) of the points that would occupy new voxels."""
        return self.voxels.new_points(points_world)

    def add(self, points_world: np.ndarray, normals_world: np.ndarray, keys: np.ndarray) -> None:
        """Add the points picked by :meth:`new_points` (with their keys and normals)."""
        if len(points_world) == 0:
            return
        self.cloud.points.extend(o3d.utility.Vector3dVector(points_world))
        self.cloud.normals.extend(o3d.utility.Vector3dVector(normals_world))
        self.voxels.insert(keys)
        self._keys = np.concatenate([self._keys, keys])

    def remove(self, drop: np.ndarray) -> None:
        """Drop the points where ``drop`` ((N,) bool, in :attr:`points` order) is true."""
        keep = ~np.asarray(drop, dtype=bool)
        if keep.all():
            return
        pts, nrm = self.points[keep], self.normals[keep]
        self.cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
        self.cloud.normals = o3d.utility.Vector3dVector(nrm)
        self._keys = self._keys[keep]
        self.voxels.keys = np.sort(self._keys)

    def remove_far(self, center_world: np.ndarray) -> None:
        """Drop points beyond ``radius``; checked each time the sensor has moved ``prune_every_m``."""
        if self._last_prune is not None and np.linalg.norm(center_world - self._last_prune) < self.prune_every_m:
            return
        self._last_prune = np.array(center_world, dtype=np.float64)
        d = self.points - center_world
        keep = np.einsum("ij,ij->i", d, d) <= self.radius * self.radius
        if not keep.all():
            pts, nrm = self.points[keep], self.normals[keep]
            self.cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
            self.cloud.normals = o3d.utility.Vector3dVector(nrm)
            self._keys = self._keys[keep]
            self.voxels.keys = np.sort(self._keys)
