"""Procedural surface texture: a function of the 3-D world position, so every view sees the same colour.

Each octave cuts space into cubes of one size and gives every cube a pseudo-random value (an
integer hash of its lattice coordinates and a per-surface ``salt``); octaves of 0.45, 0.12 and
0.035 m are summed. On a plane that is a pattern of sharp-edged random patches at three scales,
which is what ORB/FAST need: corners at every scale from a few pixels to tens of pixels at 1-4 m.
The lattice is offset by a fraction of a cell so axis-aligned faces at round coordinates never lie
on a cell boundary (where float noise in the hit point would flicker between two cells).
"""

from __future__ import annotations

import numpy as np

OCTAVES = ((0.45, 0.35), (0.12, 0.35), (0.035, 0.30))  # (cube edge m, weight); weights sum to 1
TINT = 0.12  # per-channel colour variation of the coarsest octave's patches
_OFFSET = 0.318309886  # 1/pi of a cell
_PRIMES = (np.uint64(0x9E3779B185EBCA87), np.uint64(0xC2B2AE3D27D4EB4F), np.uint64(0x165667B19E3779F9))


def lattice_bits(cells: np.ndarray, salt: np.ndarray) -> np.ndarray:
    """(N,) uint64 pseudo-random bits of integer lattice cells (N,3) int64, per salt (N,) uint64."""
    c = cells.astype(np.int64).view(np.uint64)
    h = c[:, 0] * _PRIMES[0] ^ c[:, 1] * _PRIMES[1] ^ c[:, 2] * _PRIMES[2] ^ salt
    h ^= h >> np.uint64(30)  # splitmix64 finaliser
    h *= np.uint64(0xBF58476D1CE4E5B9)
    h ^= h >> np.uint64(27)
    h *= np.uint64(0x94D049BB133111EB)
    h ^= h >> np.uint64(31)
    return h


def _uniform(bits: np.ndarray) -> np.ndarray:
    """The top 53 bits as a float in [0, 1)."""
    return (bits >> np.uint64(11)).astype(np.float64) * 2.0**-53


def albedo(points: np.ndarray, base_rgb: np.ndarray, salt: np.ndarray) -> np.ndarray:
    """(N,3) surface colour in [0, 1] at world points (N,3) of surfaces with base colours (N,3).

    The coarsest octave's low 24 bits also tint its patches, 8 bits per channel.
    """
    salt = np.asarray(salt, dtype=np.uint64)
    value = np.zeros(len(points))
    for k, (size, weight) in enumerate(OCTAVES):
        bits = lattice_bits(np.floor(points / size + _OFFSET).astype(np.int64), salt + np.uint64(k))
        value += weight * _uniform(bits)
        if k == 0:
            tint = np.column_stack([(bits >> np.uint64(8 * c)) & np.uint64(255) for c in range(3)]) / 255.0 - 0.5
    return np.clip(base_rgb * (0.2 + 0.8 * value)[:, None] + TINT * tint, 0.0, 1.0)
