"""ORB features for the RGB-D visual odometry: grid-bucketed detection and descriptor matching.

Detection (:class:`OrbDetector`) runs OpenCV's ORB with a configurable number of features and
FAST threshold, optionally over-detecting and then keeping the strongest responses per cell of
a ``grid`` so that features spread over the image instead of piling up on the most textured
object (a spread constrains the pose better). Matching (:func:`match`) is brute-force Hamming
with Lowe's ratio test; given predicted pixel positions of the reference features (projected
with a pose prior) it only considers current features within a search radius ("guided").
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class Features:
    """Keypoints of one image: pixel positions (Nx2 float64, OpenCV convention) and descriptors (Nx32 uint8)."""

    uv: np.ndarray
    descriptors: np.ndarray
    response: np.ndarray  # N float32, the detector's corner score

    def __len__(self) -> int:
        return len(self.uv)

    def subset(self, keep: np.ndarray) -> "Features":
        return Features(self.uv[keep], self.descriptors[keep], self.response[keep])

    @staticmethod
    def empty() -> "Features":
        return Features(np.zeros((0, 2)), np.zeros((0, 32), np.uint8), np.zeros(0, np.float32))


class OrbDetector:
    """ORB on a grey image; ``grid = (rows, cols)`` buckets the keypoints, ``(1, 1)`` does not.

    With bucketing, ORB first detects ``oversample * nfeatures`` keypoints; each cell then keeps
    its ``nfeatures / cells`` strongest (cells with fewer keep all theirs, and the spare quota goes
    to the globally strongest of the rest), and descriptors are computed for the kept ones only.
    """

    def __init__(self, nfeatures: int = 1000, fast_threshold: int = 20, scale_factor: float = 1.2,
                 n_levels: int = 8, grid: tuple[int, int] = (1, 1), oversample: float = 2.0):
        self.nfeatures = int(nfeatures)
        self.grid = (max(1, int(grid[0])), max(1, int(grid[1])))
        bucketed = self.grid != (1, 1)
        n_detect = int(round(self.nfeatures * (oversample if bucketed else 1.0)))
        self._orb = cv2.ORB_create(nfeatures=max(n_detect, 1), scaleFactor=float(scale_factor), nlevels=int(n_levels),
                                   fastThreshold=int(fast_threshold))

    def detect(self, gray: np.ndarray) -> Features:
        if self.grid == (1, 1):
            kps, desc = self._orb.detectAndCompute(gray, None)
        else:
            kps = self._orb.detect(gray, None)
            kps = self._bucket(kps, gray.shape)
            kps, desc = self._orb.compute(gray, kps)
        if desc is None or not kps:
            return Features.empty()
        uv = np.array([k.pt for k in kps], dtype=np.float64)
        resp = np.array([k.response for k in kps], dtype=np.float32)
        return Features(uv, desc, resp)

    def _bucket(self, kps, shape) -> list:
        if len(kps) <= self.nfeatures:
            return list(kps)
        rows, cols = self.grid
        h, w = shape[:2]
        uv = np.array([k.pt for k in kps])
        resp = np.array([k.response for k in kps])
        cell = (np.minimum((uv[:, 1] * rows / h).astype(int), rows - 1) * cols
                + np.minimum((uv[:, 0] * cols / w).astype(int), cols - 1))
        quota = self.nfeatures // (rows * cols)
        order = np.lexsort((-resp, cell))  # by cell, strongest first within a cell
        rank = np.empty(len(kps), dtype=int)
        sorted_cells = cell[order]
        starts = np.searchsorted(sorted_cells, sorted_cells, side="left")
        rank[order] = np.arange(len(kps)) - starts
        keep = rank < quota
        spare = self.nfeatures - int(keep.sum())
        if spare > 0:  # cells with too few keypoints leave quota: give it to the strongest of the rest
            rest = np.flatnonzero(~keep)
            keep[rest[np.argsort(-resp[rest])[:spare]]] = True
        return [kps[i] for i in np.flatnonzero(keep)]


_MATCHER = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=False)


def hamming(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise Hamming distances of two Kx32 uint8 descriptor arrays."""
    x = np.bitwise_xor(np.ascontiguousarray(a), np.ascontiguousarray(b))
    if hasattr(np, "bitwise_count"):  # numpy >= 2
        return np.bitwise_count(x.view(np.uint64)).sum(axis=1, dtype=np.int32)
    return _POPCOUNT[x].sum(axis=1, dtype=np.int32)


_POPCOUNT = np.array([bin(i).count("1") for i in range(256)], dtype=np.uint8)


def match(query: np.ndarray, train: np.ndarray, ratio: float = 0.8, max_distance: int = 80,
          query_uv: np.ndarray | None = None, train_uv_predicted: np.ndarray | None = None,
          radius_px: float = 0.0) -> np.ndarray:
    """Mx2 int array of (query index, train index) pairs that pass the ratio test.

    ``query``/``train`` are Nx32 uint8 ORB descriptors. With ``query_uv`` (the query features'
    pixels), ``train_uv_predicted`` (where each train feature is predicted to appear in the query
    image; NaN where unknown) and ``radius_px > 0``, only pairs within the radius are candidates
    (a query with a single candidate passes the ratio test). Each train feature is matched at
    most once (the closest query wins).
    """
    if len(query) < 2 or len(train) < 2:
        return np.zeros((0, 2), dtype=int)
    if radius_px > 0 and query_uv is not None and train_uv_predicted is not None:
        q, t, dist, second = _guided_candidates(query, train, query_uv, train_uv_predicted, radius_px)
    else:
        knn = _MATCHER.knnMatch(query, train, k=2)
        m = [k for k in knn if len(k) == 2]
        if not m:
            return np.zeros((0, 2), dtype=int)
        q = np.array([k[0].queryIdx for k in m])
        t = np.array([k[0].trainIdx for k in m])
        dist = np.array([k[0].distance for k in m])
        second = np.array([k[1].distance for k in m])
    ok = (dist <= max_distance) & (dist < ratio * second)
    pairs, dist = np.column_stack((q[ok], t[ok])).astype(int), dist[ok]
    if len(pairs) == 0:
        return np.zeros((0, 2), dtype=int)
    order = np.lexsort((dist, pairs[:, 1]))  # per train index, the closest query first
    pairs = pairs[order]
    first = np.r_[True, pairs[1:, 1] != pairs[:-1, 1]]
    return pairs[first]


def _guided_candidates(query, train, query_uv, train_uv, radius_px):
    """Per query with a candidate: (query index, best train index, best and second distance)."""
    from scipy.spatial import cKDTree

    known = np.flatnonzero(np.all(np.isfinite(train_uv), axis=1))
    empty = (np.zeros(0, int), np.zeros(0, int), np.zeros(0), np.zeros(0))
    if len(known) == 0:
        return empty
    near = cKDTree(query_uv).sparse_distance_matrix(cKDTree(train_uv[known]), radius_px, output_type="ndarray")
    if len(near) == 0:
        return empty
    qi, ti = near["i"].astype(np.int64), known[near["j"]]
    d = hamming(query[qi], train[ti]).astype(np.float64)
    order = np.lexsort((d, qi))  # per query, the nearest first
    qi, ti, d = qi[order], ti[order], d[order]
    starts = np.flatnonzero(np.r_[True, qi[1:] != qi[:-1]])
    has_second = np.r_[starts[1:], len(qi)] - starts > 1
    second = np.where(has_second, d[np.minimum(starts + 1, len(d) - 1)], np.inf)
    return qi[starts], ti[starts], d[starts], second
