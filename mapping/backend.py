"""The LiDAR back end: keyframes, loop candidates, PSO->ICP verification, a gtsam pose graph.

Loosely coupled: the front end's fused poses feed the back end; the back end never changes
the front end. Every keyframe becomes a graph node tied to the previous one by an odometry edge
whose uncertainty grows with the distance travelled. Loop candidates come from two sources:

* proximity on the current estimate: earlier keyframes within ``loop_radius`` plus
  ``loop_radius_per_m`` per metre travelled since them (drift grows with distance);
* Scan Context (``flockmap.mapping.scan_context``), which finds a revisit after drift of metres.

A candidate is verified by registering the keyframe's scan onto a submap around the candidate
(its neighbouring keyframes, in the candidate's frame) with ``register("pso-icp", ...)``, started
from the current estimate (proximity) or the descriptor's yaw (Scan Context). Finding and
registering candidates is this module's; judging them is the path every back end shares
(:meth:`flockmap.mapping.keyframe_graph.KeyframeGraph._search_loops` with the rules of
:mod:`flockmap.mapping.loop_acceptance`, filled from the ``loop_*`` parameters): a loop is accepted
when the registration's fitness and RMSE pass their thresholds and the correction it implies is
within what the drift allows; accepted loops become robust (Cauchy) edges with the
registration's information. Trigger: the graph is optimised (Levenberg-Marquardt) after each
accepted loop, and at the end. Rejected candidates are counted, and their neighbourhood waits
``loop_retry_after`` keyframes. ``map_needs_rebuild`` tells the caller when an optimisation moved
a keyframe far enough that a map built so far is stale.

Every frame's optimised pose is its keyframe's optimised pose times the front end's motion since
that keyframe (``reanchor``).

Memory grows with the mapped area, not with the distance driven: a keyframe that revisits a place
(within ``revisit_radius`` of an earlier keyframe that holds its scan, at least
``loop_min_separation`` keyframes older; judged after its own loop search, at its graph pose) keeps
only its points in world voxels (``keyframe_voxel``) that no stored point occupies yet, i.e. the
points that add to the map, and no Scan Context: it is no loop candidate itself, the keyframe whose
place it revisits is. Its scan still serves its own loop search, as the source. The occupied voxels
are rebuilt at the graph's poses when an accepted loop moved a keyframe by more than
``map_rebuild_distance`` since its points entered them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from flockmap.mapping.keyframe_graph import Keyframe, KeyframeGraph
from flockmap.mapping.keyframes import KeyframeSelector
from flockmap.mapping.loop_acceptance import LoopCriteria, LoopMeasurement, geometric_check, passes_check
from flockmap.mapping.scan_context import ScanContextDatabase, scan_context
from flockmap.geometry import se3
from flockmap.registration.registrars import RegistrationParams, register
from flockmap.registration.int_hash import KeySet
from flockmap.registration.voxel import downsample, voxel_keys
from flockmap.ranges import Count, Degrees, Fraction, NonNegative, NonNegativeInt, Positive, PositiveFraction


@dataclass(frozen=True)
class BackendParams:
    keyframe_distance: Positive = 2.0  # m
    keyframe_angle_deg: Degrees = 15.0
    keyframe_min_overlap: Fraction = 0.5  # a keyframe also when less of the scan's voxels are shared with the last
    keyframe_overlap_voxel: Positive = 1.0  # m, voxels of that overlap test
    keyframe_voxel: Positive = 0.2  # m, stored keyframe scans (verification and map rebuild)
    odom_sigma_trans_per_m: NonNegative = 0.01  # odometry edge: sigma grows with sqrt(distance)...
    odom_sigma_rot_deg_per_m: NonNegative = 0.05
    odom_sigma_trans_floor: Positive = 0.01  # ... from these floors (m, deg)
    odom_sigma_rot_floor_deg: Positive = 0.05
    loop_min_separation: Count = 20  # keyframes between a candidate and the current one
    loop_radius: NonNegative = 8.0  # m
    loop_radius_per_m: NonNegative = 0.02  # m of extra radius per m travelled since the candidate
    loop_max_rot_deg: NonNegative = 5.0  # a loop may correct the estimate's rotation by this much ...
    loop_rot_per_m_deg: NonNegative = 0.02  # ... plus this per metre travelled since the candidate
    loop_sc_max_distance: Fraction = 0.15  # Scan Context distance of a candidate ...
    loop_sc_ratio: PositiveFraction = 0.8  # ... at most this fraction of the next-best other place's (distinctive)
    loop_verify_distance: Positive = 0.3  # m, correspondence distance of the geometric check ...
    loop_min_fitness: PositiveFraction = 0.5  # ... the fraction of keyframe points within it ...
    loop_max_rmse: Positive = 0.2  # m ... and their RMS distance
    loop_submap_half: NonNegativeInt = 3  # keyframes each side of the candidate in its submap
    loop_info_scale: Positive = 0.01  # multiplies the loop edges' information
    loop_kernel: str | None = "cauchy"
    loop_kernel_scale: Positive = 3.0  # in sigmas: a true loop's whitened residual is ~sqrt(6) = 2.4
    loop_cooldown: NonNegativeInt = 3  # keyframes without new loop search after an accepted loop
    loop_retry_after: NonNegativeInt = 5  # keyframes before a rejected candidate's neighbourhood is tried again
    rmse_floor: Positive = 0.03  # m, the smallest residual sigma a loop's information is scaled by
    loop_pso: bool = True  # false: loop candidates are verified by ICP alone (no PSO->ICP)
    map_rebuild_distance: Positive = 0.2  # m, rebuild the map when optimisation moved a keyframe this far (one map voxel)
    revisit_radius: NonNegative = 2.0  # m, a keyframe this near an older one holding its scan keeps only what adds to the map (0: every keyframe keeps its scan)


def keyframe_selector(params: BackendParams) -> KeyframeSelector:
    """The back end's keyframe rule (distance, angle, overlap) as a selector of its own: the LiDAR
    mapper decides keyframes on its thread with one, and the back end's work runs elsewhere."""
    return KeyframeSelector(params.keyframe_distance, params.keyframe_angle_deg,
                            params.keyframe_min_overlap, params.keyframe_overlap_voxel)


class LoopClosingBackend(KeyframeGraph):
    def __init__(self, params: BackendParams = BackendParams(), registration: RegistrationParams | None = None):
        super().__init__(params)
        # Verification: a keyframe against a submap, from a start that is usually close (the
        # current estimate joins the swarm), so two candidates and no restart suffice.
        self.registration = registration or RegistrationParams(
            icp_voxel=1.0 / 100, icp_candidates=2, unsure_restarts=0, icp_accept_fitness=params.loop_min_fitness)
        self._fine = RegistrationParams(icp_voxel=1.0 / 400, icp_max_correspondence=1.5, icp_iterations=50)
        self.scan_db = ScanContextDatabase()
        self._selector = keyframe_selector(params)
        self.loop_criteria = LoopCriteria(
            verify_distance=params.loop_verify_distance, min_fitness=params.loop_min_fitness,
            max_rmse=params.loop_max_rmse, max_correction_m=params.loop_radius,
            correction_per_m=params.loop_radius_per_m, max_correction_deg=params.loop_max_rot_deg,
            correction_deg_per_m=params.loop_rot_per_m_deg, info_scale=params.loop_info_scale,
            rmse_floor=params.rmse_floor, cooldown=params.loop_cooldown,
            retry_after=params.loop_retry_after, retry_half=params.loop_submap_half)
        self._occupied = KeySet()  # world voxels (keyframe_voxel) of every stored point (at its pose then)
        self._occupied_at: list[np.ndarray] = []  # each keyframe's position when its points entered them

    # -- keyframes -------------------------------------------------------------------------------

    def is_keyframe(self, T_world_sensor: np.ndarray, points_sensor: np.ndarray | None = None) -> bool:
        """True for the first pose and each one far enough (or overlapping too little) from the last
        keyframe; the caller then adds it."""
        return self._selector.is_keyframe(T_world_sensor, points_sensor)

    def add_keyframe(self, frame_index: int, T_world_sensor: np.ndarray, points_sensor: np.ndarray) -> bool:
        """Add a keyframe, search and verify loops for it; True when a loop was accepted."""
        pts = downsample(points_sensor, self.params.keyframe_voxel).astype(np.float32)
        kf = self._add_keyframe_node(frame_index, T_world_sensor, pts, place=scan_context(pts.astype(np.float64)))
        accepted = self._search_loops(kf)
        if accepted and self._occupied_moved_m() > self.params.map_rebuild_distance:
            self._rebuild_occupied()
        self._store(kf)
        return accepted

    # -- what a keyframe keeps -------------------------------------------------------------------

    def _store(self, kf: Keyframe) -> None:
        """Keep the whole scan and the Scan Context of a keyframe in a new place; of a revisit only
        the points in voxels that no stored point occupies (the points that add to the map)."""
        kf.revisit_of = self._revisited(kf)
        keys = voxel_keys(kf.points, self.params.keyframe_voxel, self.graph.pose(kf.key))  # at its graph pose
        if kf.revisit_of is None:
            self.scan_db.add(kf.key, kf.place)
        else:
            new = ~self._occupied.contains(keys)
            kf.points, kf.place, keys = kf.points[new], None, keys[new]
        self._occupied.add(keys)
        self._occupied_at.append(self.graph.pose(kf.key)[:3, 3].copy())

    def _revisited(self, kf: Keyframe) -> int | None:
        """The nearest keyframe holding its scan, at least ``loop_min_separation`` older, within
        ``revisit_radius`` of ``kf`` (graph poses); None when there is none."""
        p = self.params
        holders = [c.key for c in self.keyframes[: max(0, kf.key - p.loop_min_separation + 1)] if c.revisit_of is None]
        if p.revisit_radius <= 0 or not holders:
            return None
        pos = self.graph.positions()
        d = np.linalg.norm(pos[holders] - pos[kf.key], axis=1)
        i = int(np.argmin(d))
        return holders[i] if d[i] <= p.revisit_radius else None

    def _occupied_moved_m(self) -> float:
        if not self._occupied_at:
            return 0.0
        now = self.graph.positions()[: len(self._occupied_at)]
        return float(np.linalg.norm(now - np.array(self._occupied_at), axis=1).max())

    def _rebuild_occupied(self) -> None:
        """The occupied voxels of the stored keyframes' points at the graph's current poses (one
        keyframe at a time; the newest keyframe, not stored yet, is left out)."""
        stored = self.keyframes[: len(self._occupied_at)]
        self._occupied = KeySet()
        for kf in stored:
            self._occupied.add(voxel_keys(kf.points, self.params.keyframe_voxel, self.graph.pose(kf.key)))
        self._occupied_at = list(self.graph.positions()[: len(stored)].copy())

    def stored_nbytes(self) -> int:
        """Bytes of what the keyframes keep: their points, descriptors and the occupied voxels."""
        return (sum(k.points.nbytes + (k.place.nbytes if k.place is not None else 0)
                    + (k.seen_through.nbytes if k.seen_through is not None else 0) for k in self.keyframes)
                + self.scan_db.nbytes + self._occupied.nbytes)

    # -- loops: what is LiDAR's own (the acceptance path is KeyframeGraph._search_loops) --------

    def _loop_candidates(self, kf: Keyframe) -> list[tuple[int, tuple[np.ndarray, str]]]:
        """(candidate key, (initial T_candidate_current, source)) from proximity, then Scan Context."""
        p = self.params
        last = kf.key - p.loop_min_separation
        if last < 0:
            return []
        out: dict[int, tuple[np.ndarray, str]] = {}
        T_cur = self.graph.pose(kf.key)
        cands = [c for c in self.keyframes[: last + 1] if c.revisit_of is None]  # revisits hold no scan
        if cands:
            pos = self.graph.positions()[[c.key for c in cands]]
            dist = np.linalg.norm(pos - T_cur[:3, 3], axis=1)
            radius = p.loop_radius + p.loop_radius_per_m * (kf.travelled_m - np.array([c.travelled_m for c in cands]))
            for i in np.argsort(dist)[:2]:
                if dist[i] <= radius[i]:
                    out[cands[i].key] = (se3.relative(self.graph.pose(cands[i].key), T_cur), "proximity")
        found = self.scan_db.query(kf.place, exclude_recent=p.loop_min_separation, top_k=5, max_distance=1.0)
        if found and found[0][1] <= p.loop_sc_max_distance:
            key, d, yaw = found[0]
            # a place must be distinctive: the best other place (beyond the submap) clearly worse
            others = [o for o in found[1:] if abs(o[0] - key) > p.loop_submap_half]
            if key not in out and not (others and d > p.loop_sc_ratio * others[0][1]):
                out[key] = (se3.from_yaw(yaw), "scan-context")
        return list(out.items())

    def _submap(self, center: int, dense: bool = False) -> np.ndarray:
        """Points of the keyframes around ``center``, in ``center``'s frame (current estimates).

        Neighbouring keyframes see the same surfaces, so for the search (ICP, PSO->ICP, the check)
        one point per ``keyframe_voxel`` keeps the stored resolution at a third of the size;
        ``dense=True`` keeps every stored point (the final refinement of an accepted loop)."""
        T_w_c = self.graph.pose(center)
        lo = max(0, center - self.params.loop_submap_half)
        hi = min(len(self.keyframes) - self.params.loop_min_separation, center + self.params.loop_submap_half + 1)
        parts = [se3.transform_points(se3.relative(T_w_c, self.graph.pose(k)), self.keyframes[k].points)
                 for k in range(lo, max(hi, center + 1))]
        points = np.concatenate(parts)
        return points if dense else downsample(points, self.params.keyframe_voxel)

    def _register_loop(self, kf: Keyframe, cand: int, hint: tuple[np.ndarray, str]) -> LoopMeasurement:
        """The keyframe's scan onto the candidate's submap: ICP from the estimate for a proximity
        candidate, PSO->ICP when that fails and for a descriptor candidate (whose start is only a
        yaw); a result that passes the check is refined at the stored resolution."""
        T_init, origin = hint
        target = self._submap(cand)
        source = kf.points.astype(np.float64)
        res = check = None
        if origin == "proximity":
            res = register("icp", source, target, self.registration, T_init=T_init)
            check = self._verify(source, target, res.T_target_source)
        if (check is None or not self._passes(check)) and self.params.loop_pso:
            res = register("pso-icp", source, target, self.registration, T_init=T_init, seed=kf.key)
            check = self._verify(source, target, res.T_target_source)
        if res is None:  # a descriptor candidate without PSO: ICP from its yaw
            res = register("icp", source, target, self.registration, T_init=T_init)
            check = self._verify(source, target, res.T_target_source)
        if res.converged and self._passes(check):  # refine at the stored resolution before use
            dense = self._submap(cand, dense=True)
            # a proximity candidate's fine pass also starts from the estimate: the coarse pass can
            # settle off on a scan pair and the fine one not find its way back (measured on the
            # 50 m world, seed 1: 2.6 then 0.73 degrees off even from the true relative pose, where
            # the fine pass from there stays within 0.04 degrees)
            starts = [res.T_target_source] + ([T_init] if origin == "proximity" else [])
            fine, fine_check = refine(source, dense, starts, self._fine, self.loop_criteria.verify_distance)
            if fine.converged and fine_check.fitness >= check.fitness:
                res, check = fine, fine_check
        return LoopMeasurement(res.T_target_source, res.information, res.converged, check.fitness,
                               check.inlier_rmse, note=origin)

    def _verify(self, source: np.ndarray, target: np.ndarray, T_target_source: np.ndarray):
        return geometric_check(source, target, T_target_source, self.loop_criteria.verify_distance)

    def _passes(self, check) -> bool:
        return passes_check(self.loop_criteria, check.fitness, check.inlier_rmse)


def refine(source: np.ndarray, target: np.ndarray, starts: list[np.ndarray], params: RegistrationParams,
           verify_distance: float):
    """ICP of ``source`` onto ``target`` from each start; the converged result whose geometric
    check is best (a higher fitness, or at the same fitness within 0.001 a lower inlier RMSE),
    with that check (the first start's when none converged)."""
    best = None
    for T0 in starts:
        res = register("icp", source, target, params, T_init=T0)
        check = geometric_check(source, target, res.T_target_source, verify_distance)
        if best is None or (res.converged and (not best[0].converged or _better_check(check, best[1]))):
            best = (res, check)
    return best


def _better_check(a, b, tie: float = 1e-3) -> bool:
    if a.fitness > b.fitness + tie:
        return True
    return a.fitness >= b.fitness - tie and a.inlier_rmse < b.inlier_rmse
