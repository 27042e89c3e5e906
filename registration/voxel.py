"""Voxel keys and downsampling on numpy arrays (Open3D does the averaging kind)."""

from __future__ import annotations

import numpy as np
import open3d as o3d

_OFFSET = 1 << 20  # +-1M voxels per axis


def voxel_keys(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """One int64 key per point: its voxel's integer coordinates packed 21 bits per axis."""
    ijk = np.floor(points / voxel_size).astype(np.int64) + _OFFSET
    return (ijk[:, 0] << 42) | (ijk[:, 1] << 21) | ijk[:, 2]


def first_per_voxel(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """Indices of the first point in each occupied voxel (points are kept, not averaged)."""
    _, idx = np.unique(voxel_keys(points, voxel_size), return_index=True)
    return np.sort(idx)


def to_o3d(points: np.ndarray, normals: np.ndarray | None = None) -> o3d.geometry.PointCloud:
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    if normals is not None:
        cloud.normals = o3d.utility.Vector3dVector(normals)
    return cloud


def downsample(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """Voxel-grid downsampling (centroid per voxel) through Open3D."""
    if len(points) == 0:
        return points
    return np.asarray(to_o3d(points).voxel_down_sample(voxel_size).points)


def crop_range(points: np.ndarray, min_range: float, max_range: float) -> np.ndarray:
    r2 = np.einsum("ij,ij->i", points, points)
    return points[(r2 >= min_range * min_range) & (r2 <= max_range * max_range)]
