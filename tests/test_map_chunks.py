"""Map rebuilds read the keyframes a few at a time (the peak memory stays the map's, not the
distance driven's)."""

from __future__ import annotations

import numpy as np

from flockmap.geometry import se3
from flockmap.mapping.backend import LoopClosingBackend
from flockmap.mapping.voxel_map import VoxelMap


def test_map_chunks_are_the_map_points_in_bounded_pieces():
    rng = np.random.default_rng(0)
    backend = LoopClosingBackend()
    for k in range(12):  # a straight drive: no loop candidates (fewer than loop_min_separation keyframes)
        T = se3.make_T(t=[3.0 * k, 0.0, 0.0])
        backend.add_keyframe(k, T, rng.uniform(-20, 20, (3000, 3)))
    whole = backend.map_points()
    chunks = list(backend.map_chunks(max_points=7000))
    assert len(chunks) > 3 and max(len(c) for c in chunks) < 7000 + 3000
    np.testing.assert_array_equal(np.concatenate(chunks), whole)
    # the voxel map integrated chunk by chunk keeps the same points (the first of each voxel) as
    # the map integrated at once, in another order
    a, b = VoxelMap(0.2), VoxelMap(0.2)
    a.integrate(whole)
    for c in chunks:
        b.integrate(c)

    def rows(p):
        return p[np.lexsort(p.T)]

    assert len(a) == len(b) > 10_000
    np.testing.assert_array_equal(rows(a.points), rows(b.points))


def test_voxel_map_keeps_the_first_point_of_each_voxel_in_key_order():
    """VoxelMap against np.unique over the batches so far: each batch adds the first point of
    every voxel no earlier batch holds, in ascending key order (the order the map's points, and so
    the exported PLY, have)."""
    from flockmap.registration.voxel import voxel_keys

    rng = np.random.default_rng(3)
    batches = [rng.uniform(-5, 5, (4000, 3)) + [0.7 * i, 0.0, 0.0] for i in range(6)]
    vmap, seen, expected = VoxelMap(0.2), np.zeros(0, dtype=np.int64), []
    for b in batches:
        vmap.integrate(b)
        keys, first = np.unique(voxel_keys(b, 0.2), return_index=True)
        fresh = ~np.isin(keys, seen)
        expected.append(b[first[fresh]])
        seen = np.union1d(seen, keys)
    np.testing.assert_array_equal(vmap.points, np.concatenate(expected))
    assert len(vmap) == len(seen) and len(vmap.voxels) == len(seen)
