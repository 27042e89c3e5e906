"""The exported dense map for LiDAR: registered scans in the world frame, one centroid per voxel."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from registration.cloud_io import write_points_ply
from registration.voxel import downsample


class VoxelMap:
    """Accumulates world-frame points and keeps them voxel-downsampled.

    New points wait in a buffer that is folded into the map (a voxel-grid downsampling of map
    plus buffer, through Open3D) once it holds ``flush_points``; so memory stays bounded by the
    mapped volume, not by the sequence length.
    """

    def __init__(self, voxel_size: float, flush_points: int = 200_000):
        self.voxel_size = voxel_size
        self.flush_points = flush_points
        self._points = np.zeros((0, 3))
        self._pending: list[np.ndarray] = []
        self._n_pending = 0

    def integrate(self, points_world: np.ndarray) -> None:
        self._pending.append(points_world)
        self._n_pending += len(points_world)
        if self._n_pending >= self.flush_points:
            self._flush()

    def _flush(self) -> None:
        if self._pending:
            self._points = downsample(np.concatenate([self._points, *self._pending]), self.voxel_size)
            self._pending, self._n_pending = [], 0

    @property
    def points(self) -> np.ndarray:
        self._flush()
        return self._points

    def __len__(self) -> int:
        return len(self.points)

    def write_ply(self, path: str | Path) -> Path:
        pts = self.points
        z = pts[:, 2] if len(pts) else np.zeros(0)
        return write_points_ply(path, pts, colors=height_colors(z))


def height_colors(z: np.ndarray) -> np.ndarray:
    """RGB in [0, 1] from a colour map over height (2nd to 98th percentile)."""
    import matplotlib

    if len(z) == 0:
        return np.zeros((0, 3))
    lo, hi = np.percentile(z, [2, 98])
    u = np.clip((z - lo) / max(hi - lo, 1e-6), 0.0, 1.0)
    return matplotlib.colormaps["viridis"](u)[:, :3]


__all__ = ["VoxelMap", "height_colors"]
