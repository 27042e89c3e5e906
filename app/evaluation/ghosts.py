"""Ghosts: the moving objects' returns that a LiDAR map kept, from per-point dynamic labels.

Definition (``report.json`` ``map.ghost_fraction``), at the map's voxel size ``v``:

* every map keyframe's scan (all frames when the run had no back end) is range-cropped as the
  mapper crops it and placed in the world at the run's final pose of that frame;
* **dynamic voxels** are the voxels that the keyframes' *dynamic* returns (labelled as lying on a
  moving object) fall in, and none of their static returns does: space that only moving objects
  ever filled;
* **integrated** are the dynamic voxels that the map built from every keyframe holds before any
  removal (what the mapper put into its map from moving objects);
* **surviving** are the integrated voxels that the final map still holds;
* ``ghost_fraction = surviving / integrated`` (null when nothing dynamic was integrated).

The labels are read only here, after the run: the mapper never sees them.
"""

from __future__ import annotations

from typing import Iterable

import numpy as np

from flockmap.geometry import se3
from flockmap.registration.voxel import voxel_keys


def ghost_report(frames: Iterable, poses: np.ndarray, keyframe_positions: Iterable[int] | None,
                 map_all_points: np.ndarray | None, map_final_points: np.ndarray, voxel_size: float,
                 min_range: float, max_range: float) -> dict | None:
    """``{"ghost_fraction", "dynamic_voxels", "integrated_voxels", "surviving_voxels"}``, or None
    when the frames carry no labels. ``frames``: the run's frames in order (objects with
    ``points`` and ``dynamic``); ``poses``: (K, 4, 4) the final ``T_world_sensor`` per frame;
    ``keyframe_positions``: the positions of the frames that entered the map (None: all);
    ``map_all_points``: the map of every keyframe before removal (None: not known, then every
    dynamic voxel counts as integrated); ``map_final_points``: the final map."""
    chosen = None if keyframe_positions is None else set(int(k) for k in keyframe_positions)
    dyn, stat = [], []
    labelled = False
    for pos, frame in enumerate(frames):
        if pos >= len(poses):
            break
        if frame.dynamic is None or (chosen is not None and pos not in chosen):
            continue
        labelled = True
        r = np.linalg.norm(frame.points, axis=1)
        ok = (r >= min_range) & (r <= max_range)
        world = se3.transform_points(poses[pos], frame.points[ok])
        d = np.asarray(frame.dynamic, dtype=bool)[ok]
        dyn.append(np.unique(voxel_keys(world[d], voxel_size)))
        stat.append(np.unique(voxel_keys(world[~d], voxel_size)))
    if not labelled:
        return None
    dynamic = np.setdiff1d(np.unique(np.concatenate(dyn)), np.unique(np.concatenate(stat)), assume_unique=True)
    if map_all_points is not None:
        integrated = np.intersect1d(dynamic, voxel_keys(map_all_points, voxel_size))
    else:
        integrated = dynamic
    surviving = np.intersect1d(integrated, voxel_keys(map_final_points, voxel_size))
    return {
        "ghost_fraction": float(len(surviving) / len(integrated)) if len(integrated) else None,
        "dynamic_voxels": int(len(dynamic)),
        "integrated_voxels": int(len(integrated)),
        "surviving_voxels": int(len(surviving)),
    }
