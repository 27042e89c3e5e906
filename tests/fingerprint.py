"""A simulation folder's fingerprint that holds across CPUs.

Open3D's raycaster (Embree) takes a different SIMD path on different CPUs, and the hit points it
returns differ in their last float32 bits (seen: the same code on an AMD EPYC and on the machine
the golden digests were made on wrote different scan bytes, and every other file identical). So
every file is compared byte for byte by its sha256 except the scans, which are compared by their
point count (exact) and the sum of their ranges (to ``RANGE_SUM_TOL_M``): rounding moves that sum
by well under a millimetre, while any real change (one ray more or less, another noise draw, a
pose moved) moves it by metres.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np

RANGE_SUM_TOL_M = 0.05


def tree_fingerprint(root: Path) -> dict:
    out: dict = {}
    for p in sorted(root.rglob("*")):
        if not p.is_file():
            continue
        rel = p.relative_to(root).as_posix()
        if rel.startswith("scans/") and rel.endswith(".bin"):
            xyz = np.fromfile(p, dtype="<f4").reshape(-1, 4)[:, :3].astype(np.float64)
            out[rel] = [len(xyz), round(float(np.sqrt((xyz * xyz).sum(axis=1)).sum()), 4)]
        else:
            out[rel] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


def assert_fingerprint(root: Path, golden: dict) -> None:
    got = tree_fingerprint(root)
    assert sorted(got) == sorted(golden), "the set of files changed"
    for name, want in golden.items():
        if isinstance(want, str):
            assert got[name] == want, f"{name}: bytes changed"
        else:
            assert got[name][0] == want[0], f"{name}: {got[name][0]} points, expected {want[0]}"
            assert abs(got[name][1] - want[1]) <= RANGE_SUM_TOL_M, f"{name}: range sum {got[name][1]} != {want[1]}"
