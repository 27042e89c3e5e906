"""Rigid-registration fitness for a swarm: truncated MSE of a transformed source on a target.

The target becomes a truncated Euclidean distance field on a voxel grid (scipy's exact EDT),
so scoring a whole swarm is a batched rigid transform plus one gather: no nearest-neighbour
search in the loop. Measured here on 2 cores (50 particles x 100 iterations, 2,000 source
points): a scipy KD-tree took ~3.8 s, this field ~1.0 s; with the 128-point source subsample
the registrar uses, a whole 100-iteration run costs a few tens of milliseconds.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import distance_transform_edt

from flockmap.geometry import se3


class DistanceField:
    """Distance from any point to the nearest target point, truncated at ``truncation``.

    Cells hold the distance from their centre to the nearest occupied cell's centre (so values
    are exact to about one voxel). Points outside the grid read the truncation value.
    """

    def __init__(self, target_points: np.ndarray, voxel_size: float, truncation: float):
        self.voxel_size = float(voxel_size)
        self.truncation = float(truncation)
        margin = self.truncation + 2 * self.voxel_size
        self.origin = target_points.min(axis=0) - margin
        extent = target_points.max(axis=0) + margin - self.origin
        self.shape = tuple(int(n) for n in np.ceil(extent / self.voxel_size).astype(int) + 1)
        ijk = np.floor((target_points - self.origin) / self.voxel_size).astype(np.int64)
        free = np.ones(self.shape, dtype=bool)
        free[ijk[:, 0], ijk[:, 1], ijk[:, 2]] = False
        dist = distance_transform_edt(free, sampling=self.voxel_size).astype(np.float32)
        np.minimum(dist, self.truncation, out=dist)
        dist[[0, -1], :, :] = self.truncation  # the border catches every point outside the grid
        dist[:, [0, -1], :] = self.truncation
        dist[:, :, [0, -1]] = self.truncation
        self.values = dist.ravel()
        self._strides = np.array([self.shape[1] * self.shape[2], self.shape[2], 1], dtype=np.int64)
        self._max = np.array(self.shape, dtype=np.int64) - 1

    def __call__(self, points: np.ndarray) -> np.ndarray:
        """Distances for points of shape (..., 3)."""
        g = (points - self.origin) * (1.0 / self.voxel_size)
        return self.at_grid(g[..., 0], g[..., 1], g[..., 2])

    def at_grid(self, gx: np.ndarray, gy: np.ndarray, gz: np.ndarray) -> np.ndarray:
        """Distances at grid coordinates (cell units from ``origin``), any equal shapes."""
        flat = None
        for g, n_max, stride in zip((gx, gy, gz), self._max, self._strides):
            c = g.astype(np.int64)
            np.maximum(c, 0, out=c)
            np.minimum(c, n_max, out=c)
            if stride != 1:
                c *= stride
            flat = c if flat is None else flat + c
        return self.values[flat]


@dataclass
class RigidObjective:
    """Truncated MSE of ``T(x) @ source`` against the target's distance field.

    Swarm positions are ``x = (rotvec[3], dt[3])`` with
    ``T(x) = [R | pivot + offset + dt - R @ pivot]``: the rotation turns the source about
    ``pivot`` (its centroid), then ``offset + dt`` moves it. Truncation makes it robust to
    partial overlap: a source point with no target nearby costs ``truncation**2``, no more.

    ``trim`` < 1 keeps only that fraction of the source's best-fitting points (a trimmed mean,
    as trimmed ICP does): with half of the source outside the overlap, a plain truncated mean
    prefers a wrong pose that packs every point near some surface to the right pose that leaves
    half of them out; the trimmed mean scores the overlap only.
    """

    source: np.ndarray  # (N, 3) source points (a subsample)
    field: DistanceField
    pivot: np.ndarray
    offset: np.ndarray
    trim: float = 1.0  # fraction of the points scored: the best-fitting ones (1: all)

    def __post_init__(self) -> None:
        self._source_t = np.ascontiguousarray(self.source.T)

    def transforms(self, x: np.ndarray) -> np.ndarray:
        """(P, 4, 4) ``T_target_source`` of swarm positions (P, 6)."""
        R = se3.so3_exp_batch(x[:, :3])
        T = np.tile(np.eye(4), (len(x), 1, 1))
        T[:, :3, :3] = R
        T[:, :3, 3] = self.pivot + self.offset + x[:, 3:6] - R @ self.pivot
        return T

    def transform(self, x: np.ndarray) -> np.ndarray:
        return self.transforms(np.asarray(x, dtype=np.float64).reshape(1, 6))[0]

    def __call__(self, x: np.ndarray) -> np.ndarray:
        R = se3.so3_exp_batch(x[:, :3])
        t = self.pivot + self.offset + x[:, 3:6] - R @ self.pivot  # (P, 3)
        # Straight into grid coordinates: one batched BLAS product, then a gather.
        inv = 1.0 / self.field.voxel_size
        g = (R * inv) @ self._source_t + ((t - self.field.origin) * inv)[:, :, None]  # (P, 3, N)
        d = self.field.at_grid(g[:, 0], g[:, 1], g[:, 2])
        d2 = d * d
        k = int(np.ceil(self.trim * d2.shape[1]))
        if k < d2.shape[1]:
            d2 = np.partition(d2, max(k, 1) - 1, axis=1)[:, :max(k, 1)]
        return np.mean(d2, axis=1)
