"""Compiled open-addressing hash tables of int64 keys (numba): distinct keys and membership.

Fibonacci hashing into a power-of-two table at most half full, linear probing. Exact (integer
keys); what numpy does by sorting (``np.unique``, ``np.isin``) in one pass instead.
"""

from __future__ import annotations

import numpy as np
from numba import njit

_GOLDEN = np.uint64(0x9E3779B97F4A7C15)


@njit(cache=True, nogil=True)
def _size(n: int):
    """(table size, hash shift): the smallest power of two at least ``2 n`` (and 2)."""
    shift, size = 63, 2
    while size < 2 * n:
        size *= 2
        shift -= 1
    return size, shift


@njit(cache=True, nogil=True)
def first_occurrences(keys):
    """(index of each distinct key's first occurrence, in first-seen order; per key, the number of
    its distinct key in that order)."""
    n = keys.shape[0]
    size, shift = _size(n)
    slot_point = np.full(size, -1, dtype=np.int64)  # first index whose key took the slot
    slot_id = np.empty(size, dtype=np.int64)
    first = np.empty(n, dtype=np.int64)
    inverse = np.empty(n, dtype=np.int64)
    mask = np.uint64(size - 1)
    u = 0
    for m in range(n):
        key = keys[m]
        h = (np.uint64(key) * _GOLDEN) >> np.uint64(shift)
        while True:
            p = slot_point[h]
            if p < 0:
                slot_point[h] = m
                slot_id[h] = u
                first[u] = m
                inverse[m] = u
                u += 1
                break
            if keys[p] == key:
                inverse[m] = slot_id[h]
                break
            h = (h + np.uint64(1)) & mask
    return first[:u], inverse


class KeySet:
    """A set of distinct non-negative int64 keys (voxel keys): membership, shared counts and
    insertion. The table doubles when it would be more than half full, so a set that grows by a
    keyframe at a time is rebuilt a logarithmic number of times (a sorted array, as ``VoxelSet`` was,
    copies itself at every insertion: adding 15k random keys to 300k took 4.3 ms there and 0.46 ms
    here, asking for them 3.5 and 0.30 ms, in one process)."""

    def __init__(self, keys: np.ndarray | None = None):
        self._table, self._shift, self._n = np.full(2, -1, dtype=np.int64), 63, 0  # _size(0)
        if keys is not None:
            self.add(keys)

    def __len__(self) -> int:
        return self._n

    def sorted_keys(self) -> np.ndarray:
        """The keys held, ascending."""
        return np.sort(self._table[self._table >= 0])

    @property
    def nbytes(self) -> int:
        """Bytes of the table (at least two slots a key)."""
        return self._table.nbytes

    def shared(self, keys: np.ndarray) -> tuple[int, int]:
        """(distinct keys among ``keys``, how many of those the set holds)."""
        keys = np.ascontiguousarray(keys, dtype=np.int64)
        first, _ = first_occurrences(keys)
        return len(first), int(np.count_nonzero(self.contains(keys[first])))

    def contains(self, keys: np.ndarray) -> np.ndarray:
        """(N,) bool: each key is in the set."""
        keys = np.ascontiguousarray(keys, dtype=np.int64)
        out = np.empty(len(keys), dtype=bool)
        _member(self._table, self._shift, keys, out)
        return out

    def add(self, keys: np.ndarray) -> None:
        """Insert keys, any order; repeats and keys already held are skipped."""
        keys = _checked(keys)
        if 2 * (self._n + len(keys)) > len(self._table):
            size, shift = _size(self._n + len(keys))
            self._table, self._shift = _rehash(self._table, size, shift)
        self._n += int(_insert(self._table, self._shift, keys))


def _checked(keys) -> np.ndarray:
    keys = np.ascontiguousarray(keys, dtype=np.int64)
    if len(keys) and keys.min() < 0:
        raise ValueError("KeySet holds non-negative keys only (-1 marks an empty slot)")
    return keys


@njit(cache=True, nogil=True)
def _insert(table, shift, keys) -> int:
    """Insert ``keys`` (the table has room); returns how many were not held before."""
    mask = np.uint64(table.shape[0] - 1)
    added = 0
    for key in keys:
        h = (np.uint64(key) * _GOLDEN) >> np.uint64(shift)
        while table[h] >= 0 and table[h] != key:
            h = (h + np.uint64(1)) & mask
        if table[h] < 0:
            table[h] = key
            added += 1
    return added


@njit(cache=True, nogil=True)
def _rehash(table, size, shift):
    out = np.full(size, -1, dtype=np.int64)
    _insert(out, shift, table[table >= 0])
    return out, shift


@njit(cache=True, nogil=True)
def _member(table, shift, keys, out) -> None:
    mask = np.uint64(table.shape[0] - 1)
    for i in range(keys.shape[0]):
        key = keys[i]
        h = (np.uint64(key) * _GOLDEN) >> np.uint64(shift)
        found = False
        while table[h] >= 0:
            if table[h] == key:
                found = True
                break
            h = (h + np.uint64(1)) & mask
        out[i] = found
