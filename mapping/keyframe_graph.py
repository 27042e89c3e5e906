"""Keyframes in a gtsam pose graph: the part every back end (LiDAR, RGB-D) shares.

Each keyframe is a ``Pose3`` node tied to the previous one by an odometry edge: the front end's
relative motion ``T_prev_cur``, with a sigma that grows with the square root of the distance
travelled from a floor. The first keyframe is the prior.

Loops take one path for every back end (:meth:`_search_loops`): after an accepted loop the next
``cooldown`` keyframes search none; otherwise the subclass's candidates (:meth:`_loop_candidates`:
Scan Context and proximity in :mod:`flockmap.mapping.backend`, ORB places in
:mod:`flockmap.mapping.rgbd_backend`) are registered the subclass's way (:meth:`_register_loop`)
and judged by the shared rules of :mod:`flockmap.mapping.loop_acceptance`. The first that passes
becomes a loop edge (:meth:`add_loop`: its robust kernel, then Levenberg-Marquardt right away);
each one that fails is counted, and its neighbourhood waits ``retry_after`` keyframes.

Every frame's optimised pose is its keyframe's optimised pose times the front end's motion since
that keyframe (:meth:`reanchor`). A map built from keyframes is stale once an optimisation moved
some keyframe by more than ``map_rebuild_distance`` since it entered the map
(:attr:`map_needs_rebuild`; the caller rebuilds and calls :meth:`mark_map_rebuilt`).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from flockmap.mapping.loop_acceptance import LoopCriteria, LoopMeasurement, judge, loop_information
from flockmap.mapping.pose_graph import PoseGraph
from flockmap.geometry import se3


@dataclass
class Keyframe:
    key: int
    frame_index: int  # position in the run's frame sequence
    T_world_kf_odom: np.ndarray  # the front end's pose when the keyframe was made
    points: np.ndarray  # Nx3 float32, sensor frame, downsampled
    travelled_m: float  # path length from the first keyframe
    place: Any = None  # the subclass's place descriptor (Scan Context, ORB features)
    revisit_of: int | None = None  # LiDAR: the earlier keyframe whose place this one revisits (it keeps only
    #                                the points that add to the map and is no loop target); None: it keeps its scan
    admitted: bool = False  # LiDAR: its points joined the map (after the scans around it judged them)
    seen_through: np.ndarray | None = None  # LiDAR: indices of its points kept out of the map (a scan near it saw through them)


@dataclass
class BackendStats:
    loops_accepted: int = 0
    loops_rejected: int = 0
    candidates: int = 0
    accepted_pairs: list[tuple[int, int]] = field(default_factory=list)
    accepted_T: list[np.ndarray] = field(default_factory=list)  # T_i_j of each accepted loop
    accepted_info: list[np.ndarray] = field(default_factory=list)  # its edge's 6x6 information ([rot, trans])


class KeyframeGraph:
    """``params`` needs ``odom_sigma_trans_per_m``, ``odom_sigma_rot_deg_per_m``,
    ``odom_sigma_trans_floor``, ``odom_sigma_rot_floor_deg``, ``loop_kernel``, ``loop_kernel_scale``
    and ``map_rebuild_distance`` (see ``flockmap.mapping.backend.BackendParams``)."""

    def __init__(self, params):
        self.params = params
        self.graph = PoseGraph()
        self.keyframes: list[Keyframe] = []
        self.stats = BackendStats()
        self._mapped_at: list[np.ndarray] = []  # each keyframe's graph pose when it last entered the map
        self._cooldown = 0  # keyframes left without loop search
        self._rejected_until: dict[int, int] = {}  # candidate key -> keyframe key before which it is skipped

    #: The acceptance rules of this back end's loops (subclasses set it from their parameters).
    loop_criteria: LoopCriteria | None = None
    #: How the log names this back end's loops (the logger is the subclass's module's).
    LOOP_NAME = "loop"

    @property
    def _log(self) -> logging.Logger:
        return logging.getLogger(type(self).__module__)

    #: An odometry edge the front end could not measure (it was lost and guessed): this loose.
    WEAK_EDGE_SIGMAS = (np.radians(30.0), 0.5)  # rad, m

    def _add_keyframe_node(self, frame_index: int, T_world_sensor: np.ndarray, points: np.ndarray,
                           place: Any = None, measured: bool = True) -> Keyframe:
        key = len(self.keyframes)
        travelled = 0.0
        if self.keyframes:
            prev = self.keyframes[-1]
            T_prev_cur = se3.relative(prev.T_world_kf_odom, T_world_sensor)
            step = float(np.linalg.norm(T_prev_cur[:3, 3]))
            travelled = prev.travelled_m + step
            self.graph.add_node(key, self.graph.pose(prev.key) @ T_prev_cur)
            info = self._odometry_information(step) if measured else np.diag(
                np.r_[[self.WEAK_EDGE_SIGMAS[0] ** -2] * 3, [self.WEAK_EDGE_SIGMAS[1] ** -2] * 3])
            self.graph.add_odometry(prev.key, key, T_prev_cur, info)
        else:
            self.graph.add_node(key, T_world_sensor)
        kf = Keyframe(key, frame_index, T_world_sensor.copy(), points, travelled, place)
        self.keyframes.append(kf)
        self._mapped_at.append(self.graph.pose(key).copy())
        return kf

    def _odometry_information(self, step_m: float) -> np.ndarray:
        p = self.params
        s_t = np.hypot(p.odom_sigma_trans_floor, p.odom_sigma_trans_per_m * np.sqrt(step_m))
        s_r = np.radians(np.hypot(p.odom_sigma_rot_floor_deg, p.odom_sigma_rot_deg_per_m * np.sqrt(step_m)))
        return np.diag(np.r_[[1.0 / s_r**2] * 3, [1.0 / s_t**2] * 3])

    def add_loop(self, i: int, j: int, T_i_j: np.ndarray, information: np.ndarray) -> None:
        """A verified loop ``T_i_j`` between keyframes i and j: a robust edge, then optimise."""
        self.graph.add_loop(i, j, T_i_j, information, kernel=self.params.loop_kernel,
                            kernel_scale=self.params.loop_kernel_scale)
        self.stats.loops_accepted += 1
        self.stats.accepted_pairs.append((i, j))
        self.stats.accepted_T.append(T_i_j.copy())
        self.stats.accepted_info.append(np.array(information, dtype=np.float64))
        self.graph.optimize("lm")

    # -- the loop-acceptance path ----------------------------------------------------------------

    def _loop_candidates(self, kf: Keyframe) -> list[tuple[int, Any]]:
        """(candidate key, whatever the registration needs of it), best first. Subclasses say how."""
        return []

    def _register_loop(self, kf: Keyframe, cand: int, hint: Any) -> LoopMeasurement | str:
        """Register keyframe ``kf`` onto candidate ``cand``: a measurement, or why there is none."""
        raise NotImplementedError

    def _search_loops(self, kf: Keyframe) -> bool:
        """Search, verify and add a loop for the new keyframe ``kf``; True when one was accepted."""
        if self._cooldown > 0:
            self._cooldown -= 1
            return False
        c = self.loop_criteria
        for cand, hint in self._loop_candidates(kf):
            if self._rejected_until.get(cand, -1) > kf.key:
                continue  # just failed: the next keyframes would see the same thing
            self.stats.candidates += 1
            m = self._register_loop(kf, cand, hint)
            if isinstance(m, str):
                self._reject(kf, cand, m)
                continue
            estimate = se3.relative(self.graph.pose(cand), self.graph.pose(kf.key))
            verdict = judge(c, m, estimate, kf.travelled_m - self.keyframes[cand].travelled_m)
            if not verdict.accepted:
                self._reject(kf, cand, verdict.reason)
                continue
            self.add_loop(cand, kf.key, m.T_i_j, loop_information(c, m))
            self._log.info("%s %d-%d accepted: %sfitness %.2f, rmse %.1f mm, correction %.3f m / %.2f deg", self.LOOP_NAME,
                     cand, kf.key, m.note + ", " if m.note else "", m.fitness, 1000 * m.inlier_rmse,
                     verdict.correction_m, verdict.correction_deg)
            self._cooldown = c.cooldown
            return True
        return False

    def _reject(self, kf: Keyframe, cand: int, reason: str) -> None:
        c = self.loop_criteria
        self.stats.loops_rejected += 1
        if c.retry_after > 0:
            for k in range(cand - c.retry_half, cand + c.retry_half + 1):
                self._rejected_until[k] = kf.key + c.retry_after
        self._log.debug("%s %d-%d rejected: %s", self.LOOP_NAME, cand, kf.key, reason)

    # -- the map ---------------------------------------------------------------------------------

    @property
    def map_staleness_m(self) -> float:
        """How far optimisation has moved some keyframe since it entered the map (or its last rebuild)."""
        if not self._mapped_at:
            return 0.0
        now = self.graph.positions()[[k.key for k in self.keyframes]]
        return float(np.linalg.norm(now - np.array(self._mapped_at)[:, :3, 3], axis=1).max())

    @property
    def map_is_current(self) -> bool:
        """No keyframe has moved since it entered the map (or its last rebuild), to a micrometre and a
        microradian: the map built so far is the one a rebuild would make (an odometry chain
        without loops, whose final optimisation leaves it where it was)."""
        for kf, T_mapped in zip(self.keyframes, self._mapped_at):
            trans_m, rot_deg = se3.pose_error(T_mapped, self.graph.pose(kf.key))
            if trans_m > 1e-6 or np.radians(rot_deg) > 1e-6:
                return False
        return True

    @property
    def map_needs_rebuild(self) -> bool:
        """The graph changed substantially: a keyframe moved more than ``map_rebuild_distance``."""
        return self.map_staleness_m > self.params.map_rebuild_distance

    def mark_keyframe_mapped(self, key: int) -> None:
        """Keyframe ``key`` entered the map at its current graph pose (after its own loop search)."""
        self._mapped_at[key] = self.graph.pose(key).copy()

    def mark_map_rebuilt(self) -> None:
        self._mapped_at = [self.graph.pose(k.key).copy() for k in self.keyframes]

    def keyframe_points_world(self, key: int, optimized: bool = True) -> np.ndarray:
        kf = self.keyframes[key]
        T = self.graph.pose(key) if optimized else kf.T_world_kf_odom
        return se3.transform_points(T, kf.points)  # float32 in, float64 out (exact)

    def map_chunks(self, optimized: bool = True, max_points: int = 500_000, admitted: bool = False):
        """The points of :meth:`map_points` a few keyframes at a time (each chunk at most about
        ``max_points``), so a map rebuild never holds every keyframe's points at once.
        ``admitted``: only the keyframes admitted to the map, without their points kept out of it."""
        parts, n = [], 0
        for kf in self.keyframes:
            if admitted and not kf.admitted:
                continue
            parts.append(self.keyframe_points_world(kf.key, optimized))
            if admitted and kf.seen_through is not None:
                parts[-1] = np.delete(parts[-1], kf.seen_through, axis=0)
            n += len(parts[-1])
            if n >= max_points:
                yield np.concatenate(parts)
                parts, n = [], 0
        if parts:
            yield np.concatenate(parts)

    def map_points(self, optimized: bool = True) -> np.ndarray:
        """Every keyframe's points in the world, at the graph's current poses or (``optimized=False``)
        at the front end's poses, i.e. the map before loop closure."""
        if not self.keyframes:
            return np.zeros((0, 3))
        return np.concatenate([self.keyframe_points_world(k.key, optimized) for k in self.keyframes])

    # -- results ---------------------------------------------------------------------------------

    def finish(self) -> dict[int, np.ndarray]:
        if len(self.keyframes) > 1:
            self.graph.optimize("lm")
        return self.graph.poses()

    def keyframe_poses(self) -> dict[int, np.ndarray]:
        """Optimised ``T_world_sensor`` of every keyframe, by key."""
        return self.graph.poses()

    def reanchor(self, poses_odom: np.ndarray) -> np.ndarray:
        """(N,4,4) optimised ``T_world_sensor`` of every frame from the front end's poses."""
        out = poses_odom.copy()
        if not self.keyframes:
            return out
        idx = np.array([k.frame_index for k in self.keyframes])
        opt = self.graph.poses()
        for f in range(len(poses_odom)):
            k = int(np.searchsorted(idx, f, side="right")) - 1
            if k < 0:
                continue
            kf = self.keyframes[k]
            out[f] = opt[kf.key] @ se3.relative(kf.T_world_kf_odom, poses_odom[f])
        return out
