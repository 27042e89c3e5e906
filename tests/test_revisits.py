"""A keyframe that revisits a mapped place keeps only the points that add to the map, so the back
end's storage grows with the mapped area, not with the distance driven (issue 11)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from flockmap.geometry import se3
from flockmap.mapping.backend import BackendParams, LoopClosingBackend
from flockmap.registration.voxel import voxel_keys


def _drive_twice(params: BackendParams, seed: int = 0):
    """Two laps along the same 60 m street of a seeded point world (the sensor sees 25 m around
    it, 1 cm range noise); returns the back end and its stored bytes after each lap."""
    rng = np.random.default_rng(seed)
    n = 12_000
    world = np.c_[rng.uniform(-10, 70, n), rng.uniform(-8, 8, n), rng.uniform(-1, 3, n)]
    backend, stored = LoopClosingBackend(params), []
    for _lap in range(2):
        for s in range(0, 60, 2):
            T_world_sensor = se3.from_yaw(0.0, [float(s), 0.0, 0.0])
            seen = world[np.linalg.norm(world[:, :2] - [s, 0.0], axis=1) < 25.0]
            seen = seen + rng.normal(0.0, 0.01, seen.shape)
            backend.add_keyframe(len(backend.keyframes), T_world_sensor, se3.transform_points(se3.inv(T_world_sensor), seen))
        stored.append(backend.stored_nbytes())
    return backend, stored


def test_a_second_lap_adds_little_storage_and_the_same_map():
    params = replace(BackendParams(), loop_pso=False)  # verification by ICP alone: the test stays fast
    thin, (lap1, lap2) = _drive_twice(params)
    full, (full1, full2) = _drive_twice(replace(params, revisit_radius=0.0))
    # every keyframe kept its scan: the second lap nearly doubles the storage (measured 1.77x:
    # the scan points double, the descriptors' capacity and the occupied voxels do not) ...
    assert full2 > 1.6 * full1, (full1, full2)
    # ... revisits keep only what adds to the map (measured 1.008x: the noise's few new voxels)
    assert lap1 == full1 and lap2 < 1.05 * lap1, (lap1, lap2)
    first = len(thin.keyframes) // 2
    assert [k.revisit_of is None for k in thin.keyframes] == [True] * first + [False] * first
    assert all(k.revisit_of is not None and abs(k.revisit_of - (k.key - first)) <= 1 for k in thin.keyframes[first:])
    assert len(thin.scan_db) == first  # revisits are no loop candidates: the first visit is
    # the map (its occupied voxels at the keyframes' poses) is the one of every scan kept, up to
    # points on voxel faces that the loops' sub-millimetre corrections moved across (measured: 44
    # and 4 of 19.9k voxels; 8 loops in each run)
    assert thin.stats.loops_accepted >= 1
    a = np.unique(voxel_keys(thin.map_points(), params.keyframe_voxel))
    b = np.unique(voxel_keys(full.map_points(), params.keyframe_voxel))
    assert len(np.setxor1d(a, b)) < 0.005 * len(b), (len(a), len(b), len(np.setxor1d(a, b)))
    # the occupied voxels, rebuilt at the graph's poses (as after a loop that moved keyframes), are the map's
    thin._rebuild_occupied()
    np.testing.assert_array_equal(thin._occupied.sorted_keys(), a)
