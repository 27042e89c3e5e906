"""The exported dense map for LiDAR: registered scans in the world frame, one point per voxel."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from flockmap.io.clouds import write_points_ply
from flockmap.registration.voxel import VoxelSet


class VoxelMap:
    """World-frame points, the first one to land in each voxel kept (no averaging, no re-sorting).

    Each integration is a membership test of the new points against the occupied voxels, so the
    per-frame cost does not grow with the map, and memory is bounded by the mapped volume.
    """

    def __init__(self, voxel_size: float):
        self.voxels = VoxelSet(voxel_size)
        self._chunks: list[np.ndarray] = []
        self._n = 0

    def integrate(self, points_world: np.ndarray) -> None:
        idx, keys = self.voxels.new_points(points_world)
        if len(idx):
            self._chunks.append(points_world[idx])
            self._n += len(idx)
            self.voxels.insert(keys)

    @property
    def points(self) -> np.ndarray:
        if len(self._chunks) > 1:
            self._chunks = [np.concatenate(self._chunks)]
        return self._chunks[0] if self._chunks else np.zeros((0, 3))

    def __len__(self) -> int:
        return self._n

    def subset(self, keep: np.ndarray) -> "VoxelMap":
        """A new map of the points where ``keep`` (N bool, in :attr:`points` order) is true."""
        out = VoxelMap(self.voxels.voxel_size)
        out.integrate(self.points[np.asarray(keep, dtype=bool)])
        return out

    def write_ply(self, path: str | Path) -> Path:
        pts = self.points
        return write_points_ply(path, pts, colors=height_colors(pts[:, 2]))


def height_colors(z: np.ndarray) -> np.ndarray:
    """RGB in [0, 1] from a colour map over height (2nd to 98th percentile)."""
    import matplotlib

    if len(z) == 0:
        return np.zeros((0, 3))
    lo, hi = np.percentile(z, [2, 98])
    u = np.clip((z - lo) / max(hi - lo, 1e-6), 0.0, 1.0)
    return matplotlib.colormaps["viridis"](u)[:, :3]
