"""Voxel keys, voxel membership and downsampling on numpy arrays."""

from __future__ import annotations

import math

import numpy as np
import open3d as o3d
from numba import njit

from flockmap.registration.errors import RegistrationError
from flockmap.registration.int_hash import KeySet, first_occurrences

_OFFSET = 1 << 20  # +-1M voxels per axis


def voxel_keys(points: np.ndarray, voxel_size: float, T_world_points: np.ndarray | None = None) -> np.ndarray:
    """One int64 key per point (moved by ``T_world_points`` first, when given): its voxel's
    integer coordinates packed 21 bits per axis, in one compiled pass (numpy's transform, floor,
    cast, bounds and shifts were ten calls, each of which waited for the GIL on a busy thread).

    Coordinates must lie within +-2^20 voxels of the origin (+-210 km at 0.2 m); beyond that
    keys would collide, so it is an error (as is a non-finite point).
    """
    pts = np.asarray(points)
    if pts.dtype != np.float32:
        pts = np.asarray(pts, dtype=np.float64)
    T = _IDENTITY if T_world_points is None else np.asarray(T_world_points, dtype=np.float64)
    keys, ok = _voxel_keys(np.ascontiguousarray(pts), 1.0 / float(voxel_size), np.ascontiguousarray(T[:3, :3]),
                           np.ascontiguousarray(T[:3, 3]))
    if not ok:
        raise RegistrationError(
            f"points beyond +-{_OFFSET * voxel_size / 1000:.0f} km of the origin cannot be voxelised at {voxel_size} m"
        )
    return keys


_IDENTITY = np.eye(4)


@njit(cache=True, nogil=True)
def _voxel_keys(points, inv_voxel, R, t):
    n = points.shape[0]
    keys = np.empty(n, dtype=np.int64)
    top = float(2 * _OFFSET)
    for m in range(n):
        x, y, z = float(points[m, 0]), float(points[m, 1]), float(points[m, 2])
        key = 0
        for d in range(3):
            c = R[d, 0] * x + R[d, 1] * y + R[d, 2] * z + t[d]
            v = math.floor(c * inv_voxel) + _OFFSET
            if not (0.0 <= v < top):  # also false for nan
                return keys, False
            key = (key << 21) | int(v)
        keys[m] = key
    return keys, True


class VoxelSet:
    """The set of occupied voxels, in a compiled hash set (:class:`~flockmap.registration.int_hash.KeySet`):
    membership and insertion in O(n), whatever the map's size. It was a sorted key array, which
    every insertion copied whole: on the motion-distorted 150 m world (back end inline) a
    keyframe's integration into the exported map took 6.2 ms on average (28k points, a map that
    grows to a million voxels), 3.4 s of a run; 2.4 ms now."""

    def __init__(self, voxel_size: float):
        self.voxel_size = voxel_size
        self._keys = KeySet()

    def __len__(self) -> int:
        return len(self._keys)

    def new_points(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(indices, keys) of the first point of every voxel that is not in the set yet, in
        ascending key order (``np.unique``'s)."""
        keys = voxel_keys(points, self.voxel_size)
        first, _ = first_occurrences(keys)
        first = first[~self._keys.contains(keys[first])]
        order = np.argsort(keys[first], kind="stable")
        return first[order], keys[first[order]]

    def insert(self, new_keys: np.ndarray) -> None:
        """Insert keys returned by :meth:`new_points`."""
        self._keys.add(new_keys)


def to_o3d(points: np.ndarray, normals: np.ndarray | None = None) -> o3d.geometry.PointCloud:
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    if normals is not None:
        cloud.normals = o3d.utility.Vector3dVector(normals)
    return cloud


def downsample(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """Voxel-grid downsampling: Open3D's centroids (:func:`voxel_centroids`), in the order of the
    compiled pass's hash table, scattered over the cloud as Open3D's own hash map order is. The
    keyframes use it: the voxel map keeps the first point of each of its voxels, so the order
    picks which point stays, and the scan's order moved the ghost fraction at 30% moving returns
    up by 0.09-0.17 points on the five seeds of the 50 m world. Open3D's ``voxel_down_sample``
    holds the GIL (measured with py-spy: 61% of the background thread's GIL time on KITTI, its
    keyframes' 125k points), which stalled the front end's Python between its native calls."""
    return voxel_centroids(points, voxel_size, order="table")


def _open3d_downsample(points: np.ndarray, voxel_size: float) -> np.ndarray:
    return np.asarray(to_o3d(points).voxel_down_sample(voxel_size).points)


def voxel_centroids(points: np.ndarray, voxel_size: float, order: str = "scan") -> np.ndarray:
    """:func:`downsample`'s centroids to the bit (Open3D's grid, from the bounding box's minimum
    less half a voxel, and its sums in point order) from one compiled pass over a hash table, but
    with the voxels in the order their first points come: the per-scan path's (0.37 ms against
    Open3D's 1.03 ms with its conversions, a 28k-point scan at 0.5 m; most of the old cost was
    numpy's ``(N, 3).min(axis=0)``, 0.96 ms, against 0.06 ms column by column). ``order="table"``:
    the voxels in the hash table's slot order instead (:func:`downsample`)."""
    if len(points) == 0:
        return points
    pts = np.ascontiguousarray(points, dtype=np.float64)
    out, fits = _voxel_centroids(pts, float(voxel_size), order == "table")
    return out if fits else _open3d_downsample(pts, voxel_size)  # farther apart than the packed keys reach


@njit(cache=True, nogil=True)
def _voxel_centroids(points, voxel, table_order):
    """(centroids, True), or (empty, False) when the voxel indices would not fit 21 bits per axis."""
    n = points.shape[0]
    lo = np.full(3, np.inf)
    hi = np.full(3, -np.inf)
    for i in range(n):
        for d in range(3):
            lo[d] = min(lo[d], points[i, d])
            hi[d] = max(hi[d], points[i, d])
    for d in range(3):
        if not (hi[d] - lo[d]) / voxel < (1 << 21) - 2:  # also false for inf and nan
            return np.empty((0, 3)), False
        lo[d] -= 0.5 * voxel
    # The table holds a quarter as many voxels as points at first (half full), and all of them
    # only when that overflows: sized by the points (a KITTI scan: 125k points, 11k voxels, a 4 MB
    # table) it missed the cache at nearly every point: 8.0-8.7 against 2.8-3.5 ms (a simulated scan:
    # 28k points, 3.2k voxels, 0.48 against 0.42-0.48 ms). The voxels keep
    # their first-seen order either way, and the sums their point order.
    out, done = _centroids(points, lo, voxel, n // 4, table_order)
    if not done:
        out, _ = _centroids(points, lo, voxel, n, table_order)  # room for every point: always done
    return out, True


@njit(cache=True, nogil=True)
def _centroids(points, lo, voxel, capacity, table_order):
    """(centroids, True) of the voxels (corner ``lo``) in first-seen order (``table_order``: in
    the table's slot order), or (empty, False) when more than ``capacity`` of them turn up."""
    n = points.shape[0]
    size, bits = 1, 0
    while size < max(1024, 2 * capacity):
        size *= 2
        bits += 1
    keys = np.full(size, -1, dtype=np.int64)
    slot_of = np.empty(size, dtype=np.int64)
    sums = np.zeros((n, 3))
    counts = np.zeros(n, dtype=np.int64)
    m = 0
    for i in range(n):
        a = int(math.floor((points[i, 0] - lo[0]) / voxel))
        b = int(math.floor((points[i, 1] - lo[1]) / voxel))
        c = int(math.floor((points[i, 2] - lo[2]) / voxel))
        key = (a << 42) | (b << 21) | c
        h = np.int64((np.uint64(key) * np.uint64(0x9E3779B97F4A7C15)) >> np.uint64(64 - bits))  # Fibonacci hashing
        while keys[h] != -1 and keys[h] != key:
            h = (h + 1) & (size - 1)
        if keys[h] == -1:
            if 2 * m >= size:
                return np.empty((0, 3)), False
            keys[h] = key
            slot_of[h] = m
            m += 1
        s = slot_of[h]
        for d in range(3):
            sums[s, d] += points[i, d]
        counts[s] += 1
    out = np.empty((m, 3))
    j = 0
    for h in range(size if table_order else m):
        if table_order:
            if keys[h] == -1:
                continue
            s = slot_of[h]
        else:
            s = h
        for d in range(3):
            out[j, d] = sums[s, d] / counts[s]
        j += 1
    return out, True


def crop_range(points: np.ndarray, min_range: float, max_range: float, return_index: bool = False):
    """The points (float64, order kept) whose distance from the origin is in [min_range, max_range]
    (and, with ``return_index``, their indices)."""
    kept, index = _crop_range(np.ascontiguousarray(points, dtype=np.float64), float(min_range) ** 2,
                              float(max_range) ** 2)
    return (kept, index) if return_index else kept


@njit(cache=True, nogil=True)
def _crop_range(points, min_r2, max_r2):  # one pass: numpy's mask and gather took 0.6 ms a 28k-point scan
    n = points.shape[0]
    keep = np.empty(n, dtype=np.bool_)
    m = 0
    for i in range(n):
        r2 = points[i, 0] * points[i, 0] + points[i, 1] * points[i, 1] + points[i, 2] * points[i, 2]
        keep[i] = min_r2 <= r2 <= max_r2
        m += keep[i]
    out = np.empty((m, 3))
    index = np.empty(m, dtype=np.int64)
    j = 0
    for i in range(n):
        if keep[i]:
            out[j, 0], out[j, 1], out[j, 2] = points[i, 0], points[i, 1], points[i, 2]  # a row slice: 3x slower
            index[j] = i
            j += 1
    return out, index
