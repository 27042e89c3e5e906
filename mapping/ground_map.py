"""A 2.5D map of the ground's height: one height per horizontal cell, from the first scans that saw it.

Each cell (``cell_size`` metres square, world x-y) holds the mean world z of the ground returns
that fell in it from its first ``max_observations`` scans; after that it stays as it is, so the
reference a later scan is measured against is what the earlier scans saw, not what the current
(possibly drifted) estimate would put there. Cells farther than ``radius`` from the sensor are
dropped now and then, which bounds the memory on long runs.
"""

from __future__ import annotations

import numpy as np

_OFFSET = 1 << 30


def cell_keys(xy: np.ndarray, cell_size: float) -> np.ndarray:
    """One int64 key per row of ``xy`` (its cell's integer coordinates packed 31 bits each)."""
    ij = np.floor(np.asarray(xy, dtype=np.float64) / cell_size).astype(np.int64) + _OFFSET
    return (ij[:, 0] << 31) | ij[:, 1]


class GroundHeightMap:
    def __init__(self, cell_size: float, max_observations: int, radius: float):
        self.cell_size = float(cell_size)
        self.max_observations = int(max_observations)
        self.radius = float(radius)
        self.keys = np.zeros(0, dtype=np.int64)  # sorted
        self.height = np.zeros(0)  # mean z of each cell's points
        self.count = np.zeros(0, dtype=np.int64)  # points averaged
        self.observations = np.zeros(0, dtype=np.int64)  # scans that contributed

    def __len__(self) -> int:
        return len(self.keys)

    def _find(self, keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(slot, present) of each key."""
        if len(self.keys) == 0:
            return np.zeros(len(keys), dtype=np.int64), np.zeros(len(keys), dtype=bool)
        pos = np.minimum(np.searchsorted(self.keys, keys), len(self.keys) - 1)
        return pos, self.keys[pos] == keys

    def heights(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(height, known) at each row of ``xy``: the cell's height, and whether the map has it."""
        pos, known = self._find(cell_keys(xy, self.cell_size))
        h = np.where(known, self.height[pos] if len(self.height) else 0.0, np.nan)
        return h, known

    def insert(self, points_world: np.ndarray) -> None:
        """One scan's ground returns (Nx3 world): each cell that has seen fewer than
        ``max_observations`` scans averages them in."""
        if len(points_world) == 0:
            return
        keys = cell_keys(points_world[:, :2], self.cell_size)
        uniq, inverse = np.unique(keys, return_inverse=True)
        sums = np.bincount(inverse, weights=points_world[:, 2], minlength=len(uniq))
        counts = np.bincount(inverse, minlength=len(uniq))
        pos, present = self._find(uniq)
        open_ = present & (self.observations[pos] < self.max_observations) if len(self.keys) else present
        p = pos[open_]
        total = self.count[p] + counts[open_]
        self.height[p] = (self.height[p] * self.count[p] + sums[open_]) / total
        self.count[p] = total
        self.observations[p] += 1
        new = ~present
        if new.any():
            at = np.searchsorted(self.keys, uniq[new])
            self.keys = np.insert(self.keys, at, uniq[new])
            self.height = np.insert(self.height, at, sums[new] / counts[new])
            self.count = np.insert(self.count, at, counts[new])
            self.observations = np.insert(self.observations, at, 1)

    def remove_far(self, centre_xy: np.ndarray) -> None:
        """Drop the cells farther than ``radius`` from ``centre_xy``."""
        if len(self.keys) == 0:
            return
        ij = np.stack([(self.keys >> 31) - _OFFSET, (self.keys & ((1 << 31) - 1)) - _OFFSET], axis=1)
        c = (ij + 0.5) * self.cell_size
        keep = np.sum((c - np.asarray(centre_xy)[:2]) ** 2, axis=1) <= self.radius**2
        if not keep.all():
            self.keys, self.height = self.keys[keep], self.height[keep]
            self.count, self.observations = self.count[keep], self.observations[keep]
