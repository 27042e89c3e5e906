"""Voxel keys, voxel membership and downsampling on numpy arrays."""

from __future__ import annotations

import numpy as np
import open3d as o3d

from flockmap.registration.errors import RegistrationError

_OFFSET = 1 << 20  # +-1M voxels per axis


def voxel_keys(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """One int64 key per point: its voxel's integer coordinates packed 21 bits per axis.

    Coordinates must lie within +-2^20 voxels of the origin (+-210 km at 0.2 m); beyond that
    keys would collide, so it is an error.
    """
    ijk = np.floor(points * (1.0 / voxel_size)).astype(np.int64) + _OFFSET
    if len(ijk) and (ijk.min() < 0 or ijk.max() >= 2 * _OFFSET):
        raise RegistrationError(
            f"points beyond +-{_OFFSET * voxel_size / 1000:.0f} km of the origin cannot be voxelised at {voxel_size} m"
        )
    return (ijk[:, 0] << 42) | (ijk[:, 1] << 21) | ijk[:, 2]


class VoxelSet:
    """The set of occupied voxels, as a sorted key array: membership and insertion in O(n log m)."""

    def __init__(self, voxel_size: float):
        self.voxel_size = voxel_size
        self.keys = np.zeros(0, dtype=np.int64)

    def __len__(self) -> int:
        return len(self.keys)

    def new_points(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(indices, keys) of the first point of every voxel that is not in the set yet."""
        keys = voxel_keys(points, self.voxel_size)
        uniq, first = np.unique(keys, return_index=True)
        if len(self.keys):
            pos = np.minimum(np.searchsorted(self.keys, uniq), len(self.keys) - 1)
            fresh = self.keys[pos] != uniq
            uniq, first = uniq[fresh], first[fresh]
        return first, uniq

    def contains(self, keys: np.ndarray) -> np.ndarray:
        """(N,) bool: each voxel key (from :func:`voxel_keys` at this set's size) is in the set."""
        keys = np.asarray(keys, dtype=np.int64)
        if len(self.keys) == 0:
            return np.zeros(len(keys), dtype=bool)
        pos = np.minimum(np.searchsorted(self.keys, keys), len(self.keys) - 1)
        return self.keys[pos] == keys

    def add(self, keys: np.ndarray) -> None:
        """Insert voxel keys, any order; repeated keys and keys already in the set are skipped."""
        uniq = np.unique(np.asarray(keys, dtype=np.int64))
        self.insert(uniq[~self.contains(uniq)])

    def insert(self, sorted_new_keys: np.ndarray) -> None:
        """Insert keys returned by :meth:`new_points` (sorted, unique, absent)."""
        self.keys = np.insert(self.keys, np.searchsorted(self.keys, sorted_new_keys), sorted_new_keys)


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
