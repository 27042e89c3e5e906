"""The odometry's local map: one point (with its normal) per voxel, around the sensor."""

from __future__ import annotations

import numpy as np
import open3d as o3d

from registration.voxel import VoxelSet, voxel_keys


class LocalMap:
    """Points in the world frame, at most one per voxel; first come, first kept.

    Keeping the first point, not a running average, keeps the map crisp and the update a
    membership test. The Open3D cloud is the storage (ICP's target, grown in place);
    ``points``/``normals`` are zero-copy numpy views of it. Points farther than ``radius`` from
    the sensor are dropped.
    """

    def __init__(self, voxel_size: float, radius: float):
        self.radius = radius
        self.voxels = VoxelSet(voxel_size)
        self.cloud = o3d.geometry.PointCloud()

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

    def remove_far(self, center_world: np.ndarray) -> None:
        d = self.points - center_world
        keep = np.einsum("ij,ij->i", d, d) <= self.radius * self.radius
        if not keep.all():
            pts, nrm = self.points[keep], self.normals[keep]
            self.cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
            self.cloud.normals = o3d.utility.Vector3dVector(nrm)
            self.voxels.reset(voxel_keys(pts, self.voxels.voxel_size))
