"""Accepted loop closures judged against the ground truth: which ones are false.

The rule: a loop is false when it misplaces the map by more than one map voxel
-------------------------------------------------------------------------------
A loop ``T_i_j`` (keyframe j registered onto keyframe i) puts keyframe j's own stored points into
frame i (a revisiting j keeps only what it added to the map: then keyframe i's scan, put into j's
frame by the truth); the ground truth's relative pose puts them elsewhere. The loop's **displacement** is the
median distance between the two placements of those points, so it weighs a rotation error by the
range at which the keyframe actually sees its scene. The loop is **false** when the displacement
exceeds one voxel of the map it builds (``map.voxel_size``, 0.2 m, for LiDAR;
``rgbd.tsdf.voxel_length``, 1 cm, for RGB-D): below that the map cannot show the error, above it
walls double. It replaces a fixed 0.5 m / 5 cm that knew nothing of the map.

Each pair also reports ``chi2``, the ground-truth error's chi-square under the information the
edge entered the graph with (gtsam's ``localCoordinates``, [rotation, translation]), beside the
6-dof 99.9 % gate (22.46): that says whether the edge's *confidence* was honest, which is a
different question. Measured on the simulator: the 50 m LiDAR tour's two loops, 7.5 and 9.4 mm /
0.12 and 0.03 deg off, chi2 1.02 and 0.86; the 640x480 RGB-D room's one loop (seed 0), 5.0 mm /
0.06 deg off with chi2 387, far above the gate (its edge claims about a millimetre): confident
beyond its accuracy, but not false, and it cuts the room's ATE from 4.1 to 2.4 mm. Judging
falsity by the chi2 alone flagged that good loop, so the chi2 stays a diagnostic.
"""

from __future__ import annotations

import gtsam
import numpy as np
from scipy.stats import chi2 as _chi2

from flockmap.geometry import se3

#: The chi-square (6 dof) quantile reported beside each loop's chi2.
CHI2_PROBABILITY = 0.999


def chi2_gate(probability: float = CHI2_PROBABILITY) -> float:
    """The chi-square (6 dof) value at ``probability``: 22.46 at 0.999."""
    return float(_chi2.ppf(probability, df=6))


def loop_chi2(T_i_j: np.ndarray, T_i_j_true: np.ndarray, information: np.ndarray) -> float:
    """``xi^T L xi`` with ``xi = Log(inv(T_i_j) @ T_i_j_true)`` ([rot, trans], as the edge's own error)."""
    xi = gtsam.Pose3(np.asarray(T_i_j, dtype=np.float64)).localCoordinates(
        gtsam.Pose3(np.asarray(T_i_j_true, dtype=np.float64)))
    return float(xi @ np.asarray(information, dtype=np.float64) @ xi)


def displacement_m(T_i_j: np.ndarray, T_i_j_true: np.ndarray, points_j: np.ndarray) -> float:
    """Median distance between keyframe j's points placed by the loop and by the truth (the
    translation error when the keyframe stored no points)."""
    if len(points_j) == 0:
        return float(np.linalg.norm(T_i_j[:3, 3] - T_i_j_true[:3, 3]))
    p = np.asarray(points_j, dtype=np.float64)
    return float(np.median(np.linalg.norm(se3.transform_points(T_i_j, p) - se3.transform_points(T_i_j_true, p), axis=1)))


def _scene_points_j(backend, i: int, j: int, T_i_j_true: np.ndarray) -> np.ndarray:
    """Keyframe j's stored points, or, when j revisits a place and kept only what added to the map
    (``revisit_of``), keyframe i's scan put into j's frame by the truth: the scene both saw."""
    kj = backend.keyframes[j]
    if kj.revisit_of is None:
        return kj.points
    return se3.transform_points(se3.inv(T_i_j_true), np.asarray(backend.keyframes[i].points, dtype=np.float64))


def loop_audit(result, map_voxel_m: float) -> dict:
    """Accepted loops, judged by the ground truth when the run has it.

    ``result`` needs ``backend`` (``keyframes``, ``stats``: ``accepted_pairs``, ``accepted_T``,
    ``accepted_info``, ``loops_accepted``, ``loops_rejected``), ``gt`` (a trajectory indexed like
    the run's frames, or None) and ``stats.map_rebuilds``; ``map_voxel_m`` is the map's resolution.
    Returns ``{"accepted", "rejected", "keyframes", "map_rebuilds", "pairs": [{"keyframes",
    "frames", "gt_error_m", "gt_error_deg", "displacement_m", "chi2", "false"}], "false", "bound"}``;
    ``false`` and the per-pair errors are null without ground truth.
    """
    backend, st = result.backend, result.backend.stats
    gt = result.gt.poses if result.gt is not None else None
    pairs, false = [], 0 if gt is not None else None
    for (i, j), T_i_j, L in zip(st.accepted_pairs, st.accepted_T, st.accepted_info, strict=True):
        fi, fj = backend.keyframes[i].frame_index, backend.keyframes[j].frame_index
        entry = {"keyframes": [i, j], "frames": [fi, fj], "gt_error_m": None, "gt_error_deg": None,
                 "displacement_m": None, "chi2": None, "false": None}
        if gt is not None:
            T_true = se3.relative(gt[fi], gt[fj])
            trans, rot = se3.pose_error(T_true, T_i_j)
            moved = displacement_m(T_i_j, T_true, _scene_points_j(backend, i, j, T_true))
            entry.update(gt_error_m=trans, gt_error_deg=rot, displacement_m=moved, chi2=loop_chi2(T_i_j, T_true, L),
                         false=bool(moved > map_voxel_m))
            false += int(moved > map_voxel_m)
        pairs.append(entry)
    return {"accepted": st.loops_accepted, "rejected": st.loops_rejected, "keyframes": len(backend.keyframes),
            "map_rebuilds": result.stats.map_rebuilds, "pairs": pairs, "false": false,
            "bound": {"rule": "false when the loop moves its keyframe's points (median) by more than one map voxel",
                      "map_voxel_m": map_voxel_m, "chi2_gate": chi2_gate(), "chi2_probability": CHI2_PROBABILITY}}
