"""Judging a registered loop candidate: the acceptance rules every back end (LiDAR, RGB-D) shares.

A back end finds loop candidates and registers each its own way (Scan Context and PSO->ICP for
LiDAR, ORB matches and PnP + ICP for RGB-D); what it registered is a :class:`LoopMeasurement`.
Whether that becomes a loop edge is decided here, the same way for both, by :class:`LoopCriteria`
(which each back end fills from its own parameter names):

1. the geometric check: the registration converged, and at least ``min_fitness`` of the keyframe's
   points lie within ``verify_distance`` of the candidate's at an RMS distance of ``max_rmse``
   at most (:func:`geometric_check`, :func:`passes_check`);
2. the correction bounds: the loop may move the current estimate relative to the candidate by
   ``max_correction_m`` plus ``correction_per_m`` per metre travelled since the candidate, and
   rotate it by ``max_correction_deg`` plus ``correction_deg_per_m`` per metre (:func:`judge`);
3. an accepted loop's information is the registration's, times ``info_scale / rmse^2`` with the
   RMSE floored at ``rmse_floor`` (:func:`loop_information`).

The driver that applies these to each candidate, adds the edge and keeps the cooldown and retry
bookkeeping is :meth:`flockmap.mapping.keyframe_graph.KeyframeGraph._search_loops`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d

from flockmap.geometry import se3
from flockmap.registration.voxel import to_o3d


@dataclass(frozen=True)
class LoopCriteria:
    verify_distance: float  # m, correspondence distance of the geometric check ...
    min_fitness: float  # ... the fraction of keyframe points within it ...
    max_rmse: float  # m ... and their RMS distance
    max_correction_m: float  # a loop may move the estimate this far ...
    correction_per_m: float  # ... plus this per metre travelled since the candidate
    max_correction_deg: float  # and rotate it this much ...
    correction_deg_per_m: float  # ... plus this per metre travelled
    info_scale: float  # multiplies the loop edges' information ...
    rmse_floor: float  # m ... divided by max(rmse, this)^2
    cooldown: int  # keyframes without loop search after an accepted loop
    retry_after: int = 0  # keyframes before a rejected candidate's neighbourhood is tried again (0: at once)
    retry_half: int = 0  # keyframes each side of a rejected candidate that share its wait


@dataclass(frozen=True)
class LoopMeasurement:
    """What a back end's registration of candidate i against the current keyframe j gave."""

    T_i_j: np.ndarray  # the registered T_candidate_current
    information: np.ndarray  # 6x6, the registration's own (rotation first)
    converged: bool
    fitness: float  # of the geometric check (geometric_check at verify_distance)
    inlier_rmse: float  # m
    note: str = ""  # what the log adds on acceptance (e.g. the match count)


@dataclass(frozen=True)
class LoopVerdict:
    accepted: bool
    reason: str  # why not, when rejected
    correction_m: float  # how far the loop moves the estimate of T_i_j
    correction_deg: float


def geometric_check(source: np.ndarray, target: np.ndarray, T_target_source: np.ndarray, distance: float):
    """Open3D's evaluation (``fitness``, ``inlier_rmse``) at a fixed distance on the given points
    themselves, independent of any registration's internal downsampling."""
    return o3d.pipelines.registration.evaluate_registration(to_o3d(source), to_o3d(target), distance, T_target_source)


def passes_check(c: LoopCriteria, fitness: float, inlier_rmse: float) -> bool:
    return fitness >= c.min_fitness and inlier_rmse <= c.max_rmse


def judge(c: LoopCriteria, m: LoopMeasurement, T_i_j_estimate: np.ndarray, travelled_m: float) -> LoopVerdict:
    """Accept ``m`` when it passes the geometric check and corrects the graph's current estimate
    ``T_i_j_estimate`` by no more than the drift over ``travelled_m`` allows."""
    T_corr = se3.relative(T_i_j_estimate, m.T_i_j)
    correction = float(np.linalg.norm(T_corr[:3, 3]))
    rot = float(np.degrees(se3.rotation_angle(T_corr[:3, :3])))
    reason = ""
    if not (m.converged and passes_check(c, m.fitness, m.inlier_rmse)):
        reason = (f"geometric check: {'' if m.converged else 'not converged, '}fitness {m.fitness:.2f}, "
                  f"rmse {1000 * m.inlier_rmse:.1f} mm")
    elif not (correction <= c.max_correction_m + c.correction_per_m * travelled_m
              and rot <= c.max_correction_deg + c.correction_deg_per_m * travelled_m):
        reason = f"correction {correction:.3f} m / {rot:.2f} deg beyond what the drift allows"
    return LoopVerdict(not reason, reason, correction, rot)


def loop_information(c: LoopCriteria, m: LoopMeasurement) -> np.ndarray:
    """The loop edge's information: the registration's, scaled by ``info_scale / max(rmse, floor)^2``."""
    return m.information * (c.info_scale / max(m.inlier_rmse, c.rmse_floor) ** 2)
