"""Scan Context: a global LiDAR descriptor for loop candidates (Kim & Kim, IROS 2018).

A scan is cut into ``num_rings`` x ``num_sectors`` polar bins around the sensor (ring = range
band of ``max_radius / num_rings`` metres, sector = azimuth band of ``2 pi / num_sectors``).
Each bin holds the highest point in it above the ground (``z + lidar_height``, clipped at 0);
empty bins hold 0. The descriptor only depends on where the sensor *is*, not on the odometry's
estimate of where it is, so it finds a revisit however far the odometry has drifted; what it
does not survive well is a large offset between the two visits (in the 50 m simulator city it
retrieves nearly every revisit within ~1.3 m and few beyond ~1.5 m, where perimeter streets
look alike).

Conventions
-----------
* Sector ``j`` covers azimuth ``[j, j + 1) * 2 pi / num_sectors`` measured from the sensor's
  +x axis counter-clockwise (towards +y), like :mod:`flockmap.simulator.lidar`.
* A yaw of the sensor moves every column of the descriptor circularly. :func:`distance`
  ``(desc_a, desc_b)`` returns the shift ``s`` with ``desc_a ~= np.roll(desc_b, s, axis=1)``,
  and ``yaw_from_shift(s, num_sectors)`` is then the yaw of ``T_a_b`` (the rotation that maps
  frame-b points into frame a): a point of azimuth ``theta`` in b has azimuth
  ``theta + yaw`` in a. Positive yaw is counter-clockwise about +z.
* :meth:`ScanContextDatabase.query` returns for each candidate the yaw of
  ``T_candidate_query``: the initial rotation for registering the query scan (source) onto the
  candidate's scan (target).

Retrieval: ring keys (the occupancy ratio of each ring, rotation invariant) pick the
``top_k`` nearest entries, and the full column-wise cosine distance, minimised over every
circular shift at once, ranks them. Up to a few thousand entries a brute-force numpy search of
the ring keys beats a KD-tree that must be rebuilt after additions and filtered for excluded
entries (timings in the docstring of :class:`ScanContextDatabase`).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from flockmap.errors import FlockmapError

__all__ = [
    "ScanContextError",
    "ScanContextDatabase",
    "scan_context",
    "ring_key",
    "sector_key",
    "distance",
    "yaw_from_shift",
]

_EPS = 1e-12


class ScanContextError(FlockmapError):
    """A scan-context database was used with unusable input (duplicate key, non-finite points)."""


# --------------------------------------------------------------------------------------------
# descriptor
# --------------------------------------------------------------------------------------------


def scan_context(points_sensor: np.ndarray, num_rings: int = 20, num_sectors: int = 60,
                 max_radius: float = 80.0, lidar_height: float = 1.8) -> np.ndarray:
    """The ``(num_rings, num_sectors)`` float32 Scan Context of an Nx3 cloud in the sensor frame
    (columns beyond the third, e.g. intensity, are ignored).

    Bin value: the maximum of ``z + lidar_height`` (height above the ground, clipped at 0) over
    the bin's points; 0 for an empty bin. Points at a horizontal range ``>= max_radius`` are
    left out. An empty cloud gives an all-zero descriptor. Non-finite points raise
    :class:`ScanContextError`.
    """
    if num_rings < 1 or num_sectors < 1:
        raise ValueError(f"num_rings and num_sectors must be >= 1, got {num_rings}, {num_sectors}")
    if not max_radius > 0.0:
        raise ValueError(f"max_radius must be > 0, got {max_radius}")
    pts = np.asarray(points_sensor)
    if pts.ndim != 2 or pts.shape[1] < 3:
        if pts.size == 0:
            return np.zeros((num_rings, num_sectors), dtype=np.float32)
        raise ValueError(f"points_sensor must be Nx3, got shape {pts.shape}")
    if len(pts) == 0:
        return np.zeros((num_rings, num_sectors), dtype=np.float32)
    if pts.dtype != np.float32:
        pts = np.asarray(pts, dtype=np.float64)
    desc, finite = _descriptor(np.ascontiguousarray(pts[:, :3]), num_rings, num_sectors, float(max_radius),
                               float(lidar_height))
    if not finite:
        raise ScanContextError("scan_context: the cloud holds non-finite points")
    return desc.reshape(num_rings, num_sectors)


@njit(cache=True, nogil=True)
def _descriptor(pts, num_rings, num_sectors, max_radius, lidar_height):
    """(flat descriptor, all finite) in one compiled pass (it was a dozen numpy calls and a
    ``maximum.at``, each of which waited for the GIL on the back end's thread: 14-16 ms a KITTI
    keyframe there, 3.2 ms alone)."""
    desc = np.zeros(num_rings * num_sectors, dtype=np.float32)
    ring_scale = num_rings / max_radius
    sector_scale = num_sectors / (2.0 * np.pi)
    for m in range(pts.shape[0]):
        x, y, z = float(pts[m, 0]), float(pts[m, 1]), float(pts[m, 2])
        if not (np.isfinite(x) and np.isfinite(y) and np.isfinite(z)):
            return desc, False
        r = math.hypot(x, y)
        if not r < max_radius:
            continue
        ring = min(int(r * ring_scale), num_rings - 1)  # float rounding just below max_radius
        theta = math.atan2(y, x)  # (-pi, pi]
        if theta < 0.0:
            theta += 2.0 * np.pi
        sector = min(int(theta * sector_scale), num_sectors - 1)
        height = np.float32(z + lidar_height)
        b = ring * num_sectors + sector
        if height > desc[b]:  # clips at 0: desc starts at 0
            desc[b] = height
    return desc, True


def _check_desc(desc: np.ndarray, name: str = "desc") -> np.ndarray:
    d = np.asarray(desc)
    if d.ndim != 2 or d.shape[0] < 1 or d.shape[1] < 1:
        raise ValueError(f"{name} must be a (rings, sectors) array, got shape {d.shape}")
    return d


def ring_key(desc: np.ndarray) -> np.ndarray:
    """Rotation-invariant ``(rings,)`` float32 key: the fraction of occupied bins of each ring."""
    d = _check_desc(desc)
    return np.count_nonzero(d > 0.0, axis=1).astype(np.float32) / np.float32(d.shape[1])


def sector_key(desc: np.ndarray) -> np.ndarray:
    """``(sectors,)`` float32 key: the mean of each column; it shifts with yaw like the columns."""
    d = _check_desc(desc)
    return d.mean(axis=0, dtype=np.float64).astype(np.float32)


def yaw_from_shift(shift: int, num_sectors: int) -> float:
    """Yaw in radians, wrapped to ``[-pi, pi)``, of ``T_a_b`` for ``shift`` from ``distance(a, b)``.

    Positive yaw is counter-clockwise about +z: frame b's +x axis seen at azimuth ``yaw`` in a.
    """
    if num_sectors < 1:
        raise ValueError(f"num_sectors must be >= 1, got {num_sectors}")
    yaw = 2.0 * np.pi * float(shift) / num_sectors
    return float((yaw + np.pi) % (2.0 * np.pi) - np.pi)


def _normalise_columns(d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Columns scaled to unit norm (zero columns stay zero) and the mask of non-zero columns.

    Works on (..., rings, sectors); float64.
    """
    d = np.asarray(d, dtype=np.float64)
    norm = np.sqrt(np.einsum("...rs,...rs->...s", d, d))
    valid = norm > _EPS
    return d / np.where(valid, norm, 1.0)[..., None, :], valid


def _shift_index(num_sectors: int) -> np.ndarray:
    """``idx[s, j] = (j - s) % S``: the column of b that meets column j of a at shift s."""
    return (np.arange(num_sectors)[None, :] - np.arange(num_sectors)[:, None]) % num_sectors


def _batch_distance(an: np.ndarray, av: np.ndarray, bn: np.ndarray, bv: np.ndarray,
                    allowed: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Distances of one normalised descriptor ``a`` (R, S) to K normalised ones ``b`` (K, R, S).

    Returns ``(dist (K,), shift (K,))`` minimised over the shifts where the (K, S) boolean
    ``allowed`` holds (every shift when None).
    Every shift at once: ``sim[k, s] = sum_{r, j} a[r, j] b_k[r, j - s]`` is a circular
    cross-correlation along the sectors (one rFFT), and the number of engaged columns
    ``count[k, s] = sum_j valid_a[j] valid_b_k[j - s]`` one small matrix product.
    """
    S = an.shape[1]
    A = np.fft.rfft(an, axis=-1)  # (R, F)
    B = np.fft.rfft(bn, axis=-1)  # (K, R, F)
    sim = np.fft.irfft(np.einsum("rf,krf->kf", A, np.conj(B)), n=S, axis=-1)  # (K, S)
    # M[s, c] = valid_a[(c + s) % S]  ->  count[k, s] = sum_c valid_b_k[c] valid_a[c + s]
    M = av[(np.arange(S)[None, :] + np.arange(S)[:, None]) % S].astype(np.float64)
    count = bv.astype(np.float64) @ M.T  # (K, S), exact small integers
    dist = np.where(count > 0.5, 1.0 - sim / np.maximum(count, 1.0), 1.0)
    np.clip(dist, 0.0, 1.0, out=dist)
    if allowed is not None:
        dist = np.where(allowed, dist, np.inf)
    best = np.argmin(dist, axis=1)  # the first (smallest) shift among equals
    return dist[np.arange(len(dist)), best], best


def _coarse_window(key_a: np.ndarray, keys_b: np.ndarray, window: int) -> np.ndarray:
    """(K, S) mask of the shifts within ``window`` sectors of the one that best aligns the
    sector key ``key_a`` (S,) with each of ``keys_b`` (K, S) (L1; the paper's coarse step)."""
    S = len(key_a)
    err = np.abs(key_a[None, None, :] - keys_b[:, _shift_index(S)]).sum(axis=2)  # (K, S)
    s0 = np.argmin(err, axis=1)
    gap = np.abs(np.arange(S)[None, :] - s0[:, None])
    return np.minimum(gap, S - gap) <= window


def distance(desc_a: np.ndarray, desc_b: np.ndarray, search_window: int | None = None) -> tuple[float, int]:
    """Scan Context distance in [0, 1] and the best circular sector shift.

    ``dist = 1 - mean over engaged columns of cos(column j of a, column j - s of b)``, minimised
    over the shift ``s`` (a column is engaged when it is non-zero in both); 1.0 when no column is
    engaged at any shift. ``desc_a ~= np.roll(desc_b, s, axis=1)`` at the best shift, and
    ``yaw_from_shift(s, sectors)`` is the yaw of ``T_a_b``.

    All shifts are evaluated at once (one rFFT cross-correlation, ~0.07 ms for 20 x 60). With
    ``search_window`` set, only the shifts within that many sectors of the one that best
    aligns the sector keys (:func:`sector_key`) may win: the paper's coarse-to-fine search. It
    narrows the search but is no faster here, where every shift costs the same one FFT.
    """
    a = _check_desc(desc_a, "desc_a")
    b = _check_desc(desc_b, "desc_b")
    if a.shape != b.shape:
        raise ValueError(f"descriptors differ in shape: {a.shape} vs {b.shape}")
    allowed = None
    if search_window is not None:
        allowed = _coarse_window(sector_key(a), sector_key(b)[None], int(search_window))
    an, av = _normalise_columns(a)
    bn, bv = _normalise_columns(b)
    d, s = _batch_distance(an, av, bn[None], bv[None], allowed)
    return float(d[0]), int(s[0])


# --------------------------------------------------------------------------------------------
# database
# --------------------------------------------------------------------------------------------


class ScanContextDatabase:
    """Scan Contexts by integer key (scan or keyframe index), queried for loop candidates.

    ``query`` first picks the ``top_k`` entries nearest in ring key (L2, brute force numpy),
    then ranks those by the full :func:`distance`, all candidates in one batch.

    Why brute force (measured, 20 x 60 bins, one query, CPU): the ring-key search costs
    0.015 ms over 500 entries and 0.08 ms over 3,000; a scipy cKDTree answers in 0.02 ms but
    takes 0.07 / 0.6 ms to rebuild, which a SLAM loop (add one keyframe, query once) pays on
    every query, and it must over-fetch to drop the excluded recent entries. A whole query
    (top_k=10) takes about 0.15 ms with 500 entries and 0.25 ms with 3,000.
    
    """

    def __init__(self, num_rings: int = 20, num_sectors: int = 60) -> None:
        if num_rings < 1 or num_sectors < 1:
            raise ValueError(f"num_rings and num_sectors must be >= 1, got {num_rings}, {num_sectors}")
        self.num_rings = num_rings
        self.num_sectors = num_sectors
        self._n = 0
        cap = 64
        self._keys = np.empty(cap, dtype=np.int64)
        self._ring_keys = np.empty((cap, num_rings), dtype=np.float32)
        self._sector_keys = np.empty((cap, num_sectors), dtype=np.float32)
        self._norm = np.empty((cap, num_rings, num_sectors), dtype=np.float64)  # unit columns
        self._valid = np.empty((cap, num_sectors), dtype=bool)  # non-zero columns
        self._index: dict[int, int] = {}
        self._max_key = 0

    def __len__(self) -> int:
        return self._n

    @property
    def nbytes(self) -> int:
        """Bytes of the database's arrays (their capacity, not only the entries)."""
        return sum(getattr(self, n).nbytes for n in ("_keys", "_ring_keys", "_sector_keys", "_norm", "_valid"))

    def __contains__(self, key: int) -> bool:
        return int(key) in self._index

    @property
    def keys(self) -> np.ndarray:
        return self._keys[: self._n].copy()

    def _grow(self) -> None:
        cap = 2 * len(self._keys)
        for name in ("_keys", "_ring_keys", "_sector_keys", "_norm", "_valid"):
            old = getattr(self, name)
            new = np.empty((cap,) + old.shape[1:], dtype=old.dtype)
            new[: self._n] = old[: self._n]
            setattr(self, name, new)

    def _check(self, desc: np.ndarray) -> np.ndarray:
        d = _check_desc(desc)
        if d.shape != (self.num_rings, self.num_sectors):
            raise ValueError(f"descriptor shape {d.shape} != the database's "
                             f"{(self.num_rings, self.num_sectors)}")
        return d

    def add(self, key: int, desc: np.ndarray) -> None:
        """Store ``desc`` under ``key``; keys are unique integers (scan or keyframe indices)."""
        d = self._check(desc)
        key = int(key)
        if key in self._index:
            raise ScanContextError(f"scan-context database already holds key {key}")
        if not np.isfinite(d).all():
            raise ScanContextError(f"scan context of key {key} holds non-finite values")
        if self._n == len(self._keys):
            self._grow()
        i = self._n
        self._keys[i] = key
        self._ring_keys[i] = ring_key(d)
        self._sector_keys[i] = sector_key(d)
        norm, valid = _normalise_columns(d)
        self._norm[i] = norm
        self._valid[i] = valid
        self._index[key] = i
        self._max_key = key if self._n == 0 else max(self._max_key, key)
        self._n += 1

    def query(self, desc: np.ndarray, exclude_recent: int, top_k: int = 10, max_distance: float = 0.4,
              query_key: int | None = None, search_window: int | None = None) -> list[tuple[int, float, float]]:
        """Loop candidates for ``desc``: ``[(key, dist, yaw_rad), ...]`` by increasing ``dist``.

        Entries with ``key > ref - exclude_recent`` are left out, ``ref`` being ``query_key``
        when given and else the largest key added (so recent scans, and with ``query_key`` any
        later ones, never match; ``exclude_recent=0`` without ``query_key`` excludes nothing).
        The ``top_k`` entries nearest in ring key are compared in full; those with
        ``dist <= max_distance`` are returned. ``yaw_rad`` is the yaw of ``T_candidate_query``
        (wrapped to ``[-pi, pi)``). ``search_window`` as in :func:`distance`.
        """
        d = self._check(desc)
        if exclude_recent < 0 or top_k < 1:
            raise ValueError(f"need exclude_recent >= 0 and top_k >= 1, got {exclude_recent}, {top_k}")
        if self._n == 0:
            return []
        keys = self._keys[: self._n]
        ref = self._max_key if query_key is None else int(query_key)
        allowed = np.flatnonzero(keys <= ref - exclude_recent)
        if len(allowed) == 0:
            return []
        diff = self._ring_keys[allowed] - ring_key(d)[None, :]
        rk = np.einsum("ij,ij->i", diff, diff)
        if len(allowed) > top_k:
            pick = np.argpartition(rk, top_k - 1)[:top_k]
            cand = allowed[pick]
        else:
            cand = allowed
        an, av = _normalise_columns(d)
        window = None
        if search_window is not None:
            window = _coarse_window(sector_key(d), self._sector_keys[cand], int(search_window))
        dist, shift = _batch_distance(an, av, self._norm[cand], self._valid[cand], window)
        order = np.lexsort((keys[cand], dist))  # by distance, ties by key
        # the shift s is that of distance(query, candidate), so s gives the yaw of
        # T_query_candidate and -s that of T_candidate_query
        return [
            (int(keys[cand[i]]), float(dist[i]), yaw_from_shift(-int(shift[i]), self.num_sectors))
            for i in order
            if dist[i] <= max_distance
        ]
