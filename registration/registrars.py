"""Registration backends with one result type: ICP, RANSAC-FPFH+ICP, FGR+ICP, PSO and PSO->ICP.

``register(method, source, target, params, ...)`` is the facade. Every backend returns a
``RegistrationResult``; a failure comes back with ``converged=False`` and a reason, never as a
silent identity. Times measured by callers include each method's own preprocessing (normals,
FPFH features, the distance field).

Two scales. The global stage (the swarm's sampling, FPFH features, the first ICP) works at
``icp_voxel`` x the target's diagonal, a scale-free choice that suits object models. Sensor data
(an indoor RGB-D fragment, a LiDAR scan) has a resolution of its own, finer than that: with
``voxel`` (metres; ``auto_voxel`` picks it from the point spacing) the answer is refined
coarse-to-fine, halving the voxel down to ``voxel`` (point-to-plane ICP at each level), and the
swarm's candidates are ranked at that fine scale, not at the coarse one.

Partial overlap (``sensor_params``): the swarm's starting translations come from the data, not
from the centroids: for each screened rotation R, the densest cluster of ``q - R p`` over the
FPFH matches (p, q) (:func:`vote_translations`, a Hough vote). The swarm then optimises the whole
pose; the features only seed where its particles start.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
import open3d as o3d

from flockmap.geometry import se3
from flockmap.registration.errors import RegistrationError
from flockmap.registration.information import DEGENERATE_CONDITION, conditioning, point_information
from flockmap.registration.result import RegistrationResult
from flockmap.registration.rigid_objective import DistanceField, RigidObjective
from flockmap.registration.swarm import SwarmParams, minimize
from flockmap.registration.voxel import to_o3d

reg = o3d.pipelines.registration
METHODS = ("icp", "pso", "pso-icp", "ransac", "fgr")
SCREEN_POINTS = 64  # points scoring the oversampled starting rotations (a coarse screen)


@dataclass(frozen=True)
class RegistrationParams:
    """Scale-free settings: lengths are fractions of the target's bounding-box diagonal."""

    swarm: SwarmParams = field(default_factory=lambda: SwarmParams(tol=1e-3, patience=10, restarts=0))
    source_samples: int = 256  # source points scored per particle
    field_voxel: float = 1.0 / 40  # distance-field voxel
    truncation: float = 0.15  # truncated-MSE cut-off
    rotation_bound: float = np.pi  # |rotation-vector component| <= this (pi: every rotation)
    translation_bound: float = 0.3  # |dt| per axis, around the centroid-aligned start
    velocity_fraction: float = 0.2  # the paper's clamp, in coordinates normalised to [-1, 1]
    init_oversample: int = 40  # global search: start at the best P of this many x P rotations
    icp_candidates: int = 6  # best distinct swarm positions refined by ICP ...
    icp_accept_fitness: float = 0.9  # ... until one reaches this ICP fitness
    unsure_restarts: int = 1  # fresh swarms while no candidate reached icp_accept_fitness
    icp_voxel: float = 1.0 / 50  # downsampling for ICP and FPFH (0: none)
    icp_max_correspondence: float = 2.0  # in ICP voxels
    icp_iterations: int = 30
    icp_coarse_factor: float = 3.0  # a first ICP pass this many times wider, for swarm answers
    min_fitness: float = 0.3  # a refined result with less overlap than this is a failure
    voxel: float = 0.0  # metres: the data's resolution, the finest ICP level (0: the global stage's voxel only)
    overlap_trim: float = 1.0  # the swarm scores this fraction of its best-fitting source points (partial overlap)
    fine_candidates: int = 4  # coarse ICP answers (distinct poses) refined to ``voxel`` and ranked there
    translation_votes: bool = False  # start each screened rotation at the translation its FPFH matches vote for
    icp_narrow_too: bool = False  # refine each swarm answer without the wide first pass too (it can slide off a partial overlap)


AUTO_VOXEL_BOUNDS = (1.0 / 300, 1.0 / 50)  # the automatic voxel, as fractions of the target's diagonal


def sensor_params(source: np.ndarray, target: np.ndarray, voxel: float | None = None,
                  params: RegistrationParams = RegistrationParams()) -> RegistrationParams:
    """``params`` set for sensor data with partial overlap (what ``flockmap register`` runs).

    The fine voxel (``voxel``, else :func:`auto_voxel`), coarse-to-fine refinement down to it,
    the swarm scoring the best-fitting half of its source points (``overlap_trim`` 0.5), and
    more candidates (12 per swarm, 6 distinct coarse answers refined and ranked at the fine
    scale). On a real indoor fragment cut in two parts sharing 57% of each, turned by 120 and
    170 deg (16 seeded trials, under load), pso-icp succeeded 12/16 with this, 9/16 with the
    fine voxel alone and 8/16 with more candidates but no trimming.

    Partial overlap also moves the answer away from the centroid-aligned pose the swarm starts
    around (about 0.5 m on those pairs), so each screened starting rotation starts at the
    translation its FPFH matches vote for (``translation_votes``; the swarm still optimises all
    six coordinates), and each swarm answer is refined by ICP with and without the wide first
    pass (``icp_narrow_too``: the wide pass slid a true pose 34 deg off on a 57% overlap). On the
    two cropped Redwood pairs, 60-170 deg, 4 trials each (40 runs, under load): both 40/40, the
    vote alone 20/40, the narrow ICP alone 19/40, neither (before) about 24/40.
    """
    v = auto_voxel(source, target) if voxel is None else float(voxel)
    return replace(params, voxel=v, overlap_trim=0.5, icp_candidates=max(params.icp_candidates, 12),
                   fine_candidates=max(params.fine_candidates, 6), translation_votes=True,
                   icp_narrow_too=True)


def point_spacing(points: np.ndarray) -> float:
    """The median distance from a point to its nearest neighbour (Open3D's KD-tree)."""
    return float(np.median(np.asarray(to_o3d(points).compute_nearest_neighbor_distance())))


def auto_voxel(source: np.ndarray, target: np.ndarray) -> float:
    """A fine voxel (metres) that suits sensor data: the clouds' point spacing, within the extent's bounds.

    The coarser of the two clouds' median nearest-neighbour distances is the finest scale both
    resolve; it is kept within ``AUTO_VOXEL_BOUNDS`` of the target's diagonal (a dense patch of a
    LiDAR scan near the sensor would otherwise ask for millimetres over 70 m, and a sparse cloud
    for a voxel coarser than the global stage). Redwood fragments give their 3 cm, the bunny 4 mm.
    """
    _check(source, "source")
    _check(target, "target")
    diag = diagonal(target)
    spacing = max(point_spacing(source), point_spacing(target))
    lo, hi = AUTO_VOXEL_BOUNDS
    return float(np.clip(spacing, lo * diag, hi * diag))


def diagonal(points: np.ndarray) -> float:
    return float(np.linalg.norm(np.ptp(points, axis=0)))


def _check(points: np.ndarray, name: str) -> None:
    if points.ndim != 2 or points.shape[1] != 3 or len(points) < 10:
        raise RegistrationError(f"{name} cloud needs at least 10 points of shape Nx3, got {points.shape}")
    if not np.all(np.isfinite(points)):
        raise RegistrationError(f"{name} cloud holds NaN or inf values")
    if diagonal(points) <= 0.0:
        raise RegistrationError(f"{name} cloud has no extent: all its points coincide")


@dataclass
class _Prepared:
    """A cloud downsampled with normals (and FPFH features on demand)."""

    cloud: o3d.geometry.PointCloud
    voxel: float

    @staticmethod
    def of(points: np.ndarray, voxel: float, normals: bool = True) -> "_Prepared":
        """Point-to-plane ICP needs normals on the target only; FPFH needs them on both."""
        cloud = to_o3d(points)
        if voxel > 0:
            cloud = cloud.voxel_down_sample(voxel)
        if normals:
            cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2.5 * voxel, max_nn=30))
        return _Prepared(cloud, voxel)

    def fpfh(self):
        return reg.compute_fpfh_feature(self.cloud, o3d.geometry.KDTreeSearchParamHybrid(radius=5 * self.voxel, max_nn=100))


def _icp(src: _Prepared, tgt: _Prepared, T_init: np.ndarray, params: RegistrationParams, coarse_first: bool = False):
    """Open3D point-to-plane ICP from ``T_init``: its raw result (no information matrix yet).

    ``coarse_first`` runs a pass with a ``icp_coarse_factor`` times wider correspondence distance
    first, which widens the basin for a start that is tens of degrees off (swarm answers).
    """
    criteria = reg.ICPConvergenceCriteria(relative_fitness=1e-6, relative_rmse=1e-6, max_iteration=params.icp_iterations)
    estimation = reg.TransformationEstimationPointToPlane()
    dist = params.icp_max_correspondence * tgt.voxel
    if coarse_first and params.icp_coarse_factor > 1:
        wide = reg.ICPConvergenceCriteria(relative_fitness=1e-4, relative_rmse=1e-4, max_iteration=15)
        T_init = reg.registration_icp(src.cloud, tgt.cloud, params.icp_coarse_factor * dist, T_init, estimation,
                                      wide).transformation
    return reg.registration_icp(src.cloud, tgt.cloud, dist, T_init, estimation, criteria)


def _result(src: _Prepared, tgt: _Prepared, res, params: RegistrationParams, **extra) -> RegistrationResult:
    """The shared result type, with Open3D's information matrix at the final transform."""
    T = np.asarray(res.transformation).copy()
    max_corr = params.icp_max_correspondence * tgt.voxel
    # Open3D's matrix is over a LEFT perturbation exp(xi) @ T in the target frame; the result
    # type's convention is a RIGHT perturbation T @ exp(xi): L_right = Ad(T)^T L_left Ad(T).
    info_left = np.asarray(reg.get_information_matrix_from_point_clouds(src.cloud, tgt.cloud, max_corr, T))
    Ad = se3.adjoint(T)
    info = Ad.T @ info_left @ Ad
    ok = res.fitness >= params.min_fitness
    reason = "" if ok else f"ICP fitness {res.fitness:.2f} below {params.min_fitness:.2f}"
    src_points = np.asarray(src.cloud.points)
    cond = conditioning(point_information(src_points), src_points)
    if ok and cond < DEGENERATE_CONDITION:  # a perfect fit that pins nothing down is no registration
        ok, reason = False, (f"degenerate: the source's points leave a motion unconstrained (information "
                             f"conditioning {cond:.1e} < {DEGENERATE_CONDITION:g}: a line or a point)")
    return RegistrationResult(T, float(res.fitness), float(res.inlier_rmse), info, extra.pop("iterations", -1), ok,
                              reason=reason, **extra)


def pso_search(source: np.ndarray, target: np.ndarray, params: RegistrationParams, seed: int,
               T_init: np.ndarray | None = None, offset: np.ndarray | None = None,
               matches: tuple[np.ndarray, np.ndarray] | None = None):
    """The swarm search alone: returns (objective, SwarmResult).

    ``matches`` (source points, target points), FPFH correspondences: each screened starting
    rotation then starts at the translation they vote for (:func:`vote_translations`) instead
    of the centroid-aligned one.
    """
    diag = diagonal(target)
    rng = np.random.default_rng(seed)
    n = min(params.source_samples, len(source))
    sample = source[rng.choice(len(source), size=n, replace=False)]
    field_ = DistanceField(target, params.field_voxel * diag, params.truncation * diag)
    pivot = source.mean(axis=0)
    if offset is None:
        offset = target.mean(axis=0) - pivot
    objective = RigidObjective(sample, field_, pivot, np.asarray(offset, dtype=np.float64), params.overlap_trim)
    half = np.r_[[params.rotation_bound] * 3, [params.translation_bound * diag] * 3]
    swarm = replace(params.swarm, v_max=tuple(params.velocity_fraction * half))
    init = None
    if T_init is not None:  # the initial guess joins the swarm as one particle
        rv = se3.so3_log(T_init[:3, :3])
        dt = T_init[:3, 3] - (pivot + objective.offset - T_init[:3, :3] @ pivot)
        init = np.r_[rv, dt][None]
    sampler = (_uniform_rotations(half, objective, params.init_oversample, matches, params.icp_voxel * diag)
               if params.rotation_bound >= np.pi else None)
    result = minimize(objective, -half, half, swarm, seed=rng, init=init, sampler=sampler)
    return objective, result


def _uniform_rotations(half: np.ndarray, objective: RigidObjective, oversample: int,
                       matches: tuple[np.ndarray, np.ndarray] | None = None, bin_size: float = 0.0):
    """Start positions: the best of ``oversample`` x P rotations drawn uniformly on SO(3).

    A uniform box over rotation vectors over-samples large angles, and a swarm started at P
    random rotations falls into one of the shape's symmetric local minima more often than not;
    scoring a larger uniform draw once (one batched evaluation) and keeping the best P starts
    the swarm in the right basins. Translations start at the centroid-aligned pose, jittered, or
    (``matches``) at the translation the FPFH correspondences vote for under each rotation: with
    partial overlap the two clouds' centroids do not coincide at the true pose.
    """
    screen = replace(objective, source=objective.source[:SCREEN_POINTS])  # a random subset already

    def sample(rng: np.random.Generator, n: int) -> np.ndarray:
        m = n * max(1, oversample)
        rv = se3.random_rotvecs(rng, m)
        dt = rng.uniform(-0.25 * half[3:], 0.25 * half[3:], size=(m, 3))
        if matches is not None:
            R = se3.so3_exp_batch(rv)
            t = vote_translations(R, matches[0], matches[1], bin_size)
            base = objective.pivot + objective.offset - R @ objective.pivot  # the translation at dt = 0
            dt = np.clip(t - base + 0.1 * dt, -half[3:], half[3:])
        x = np.c_[rv, dt]
        if m == n:
            return x
        return x[np.argsort(screen(x))[:n]]

    return sample


def vote_translations(R: np.ndarray, p: np.ndarray, q: np.ndarray, bin_size: float, chunk: int = 256) -> np.ndarray:
    """(M, 3) translations: for each rotation ``R[i]``, the densest cluster of ``q - R[i] @ p``.

    ``p``, ``q`` (K, 3) are matched points (FPFH correspondences, most of them wrong). Under the
    right rotation the right matches all vote for the same translation, the wrong ones scatter: a
    Hough vote on a grid of ``bin_size`` cells (a histogram per rotation, by sorting cell keys),
    the winner refined to the mean of the votes within one cell of it.
    """
    out = np.empty((len(R), 3))
    for a in range(0, len(R), chunk):
        t = q[None] - np.einsum("mij,kj->mki", R[a:a + chunk], p)  # (m, K, 3)
        cell = np.floor(t / bin_size).astype(np.int64)
        cell -= cell.min(axis=1, keepdims=True)
        span = cell.max(axis=(0, 1)) + 1
        key = np.sort((cell[..., 0] * span[1] + cell[..., 1]) * span[2] + cell[..., 2], axis=1)
        m, K = key.shape
        # run lengths of equal keys along each sorted row: the longest run is the mode
        new = np.ones((m, K), dtype=bool)
        new[:, 1:] = key[:, 1:] != key[:, :-1]
        start = np.maximum.accumulate(np.where(new, np.arange(K)[None], 0), axis=1)
        run = np.arange(K)[None] - start + 1
        mode = key[np.arange(m), np.argmax(run, axis=1)]
        # the mean of the votes in the mode cell, then of those within one cell of that
        hit = ((cell[..., 0] * span[1] + cell[..., 1]) * span[2] + cell[..., 2]) == mode[:, None]
        ti = (t * hit[..., None]).sum(axis=1) / hit.sum(axis=1)[:, None]
        near = np.linalg.norm(t - ti[:, None], axis=2) < bin_size
        out[a:a + chunk] = (t * near[..., None]).sum(axis=1) / np.maximum(near.sum(axis=1), 1)[:, None]
    return out


def feature_matches(src: "_Prepared", tgt: "_Prepared", mutual: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """(source points, target points) matched by their FPFH features' nearest neighbours (mutual ones)."""
    from scipy.spatial import cKDTree

    f_src = np.asarray(src.fpfh().data).T
    f_tgt = np.asarray(tgt.fpfh().data).T
    _, j = cKDTree(f_tgt).query(f_src)
    i = np.arange(len(f_src))
    if mutual:
        _, back = cKDTree(f_src).query(f_tgt)
        keep = back[j] == i
        if keep.sum() >= 30:
            i, j = i[keep], j[keep]
    return np.asarray(src.cloud.points)[i], np.asarray(tgt.cloud.points)[j]


def _distinct_candidates(objective: RigidObjective, result, k: int, min_angle_deg: float = 20.0,
                         max_ratio: float = 5.0) -> list[np.ndarray]:
    """Up to ``k`` swarm answers, best first, that differ by ``min_angle_deg`` in rotation.

    Answers scoring worse than ``max_ratio`` x the best are dropped: a wrong symmetric basin
    scores tens of times worse than the right one, and each candidate costs an ICP.
    """
    order = np.argsort(result.p_best_f)
    runs = sorted(result.run_bests, key=lambda xf: xf[1])
    xfs = runs + [(result.p_best[i], result.p_best_f[i]) for i in order]
    limit = max_ratio * max(result.f, 1e-300)
    chosen: list[np.ndarray] = []
    for x, f in xfs:
        if f > limit:
            continue
        T = objective.transform(x)
        if all(se3.rotation_angle(T[:3, :3].T @ C[:3, :3]) > np.radians(min_angle_deg) for C in chosen):
            chosen.append(T)
        if len(chosen) == k:
            break
    return chosen


def register(method: str, source: np.ndarray, target: np.ndarray, params: RegistrationParams = RegistrationParams(),
             T_init: np.ndarray | None = None, seed: int = 0) -> RegistrationResult:
    """Register ``source`` onto ``target`` (Nx3 arrays, same units); see ``METHODS``."""
    if method not in METHODS:
        raise RegistrationError(f"unknown registration method {method!r} (choose {', '.join(METHODS)})")
    _check(source, "source")
    _check(target, "target")
    if not (np.isfinite(params.voxel) and params.voxel >= 0):
        raise RegistrationError(f"the fine voxel must be a finite number >= 0 metres, got {params.voxel!r}")
    if not 0 < params.overlap_trim <= 1:
        raise RegistrationError(f"overlap_trim must be a fraction in (0, 1], got {params.overlap_trim!r}")
    diag = diagonal(target)
    voxel = params.icp_voxel * diag
    levels = _levels(voxel, params.voxel)
    voxel = levels[0]
    T0 = np.eye(4) if T_init is None else np.asarray(T_init, dtype=np.float64)
    clouds = _Pyramid(source, target)
    if method == "icp":
        src, tgt = clouds.at(voxel)
        return _refine(clouds, levels, _icp(src, tgt, T0, params), params)
    if method in ("pso", "pso-icp"):
        # The swarm scores points drawn from the voxel-downsampled source: an even spread over
        # the structure, not the sensor's density (a LiDAR scan is mostly nearby ground).
        src, tgt = clouds.at(voxel, target_normals=method == "pso-icp")
        matches = feature_matches(*clouds.at(voxel, source_normals=True)) if params.translation_votes else None
        objective, result = pso_search(np.asarray(src.cloud.points), np.asarray(tgt.cloud.points), params, seed, T_init,
                                       matches=matches)
        if method == "pso":
            T = objective.transform(result.x)
            overlap = _overlap(objective, result.x)
            ok = bool(np.isfinite(result.f) and overlap >= params.min_fitness)
            return RegistrationResult(T, overlap, float(np.sqrt(result.f)), np.zeros((6, 6)), result.iterations, ok,
                                      list(result.history),
                                      reason="" if ok else f"overlap {overlap:.2f} below {params.min_fitness:.2f}")
        best, history, iterations = None, list(result.history), result.iterations
        coarse: list = []  # every candidate's coarse ICP answer
        for attempt in range(1 + params.unsure_restarts):
            if attempt:  # no candidate was clearly right: a fresh swarm, a fresh screen
                objective, result = pso_search(np.asarray(src.cloud.points), np.asarray(tgt.cloud.points), params,
                                               seed + 7919 * attempt, T_init, matches=matches)
                history += result.history
                iterations += result.iterations
            for T in _distinct_candidates(objective, result, params.icp_candidates):
                for wide in (True, False) if params.icp_narrow_too else (True,):
                    r = _icp(src, tgt, T, params, coarse_first=wide)
                    coarse.append(r)
                    if best is None or (r.fitness, -r.inlier_rmse) > (best.fitness, -best.inlier_rmse):
                        best = r
                if best.fitness >= params.icp_accept_fitness:  # clearly right: skip the other candidates
                    break
            if best.fitness >= params.icp_accept_fitness:
                break
        if len(levels) == 1:
            return _result(src, tgt, best, params, iterations=iterations, history=history)
        # Rank at the data's resolution: at the coarse voxel a wrong basin (a wall on the wrong
        # wall, a floor turned about the vertical) can match as many points as the right one.
        fine = [_refine(clouds, levels, r, params, finish=False)
                for r in _distinct_results(coarse, params.fine_candidates)]
        best = max(fine, key=lambda r: (r.fitness, -r.inlier_rmse))
        return _result(*clouds.at(levels[-1]), best, params, iterations=iterations, history=history)
    src, tgt = clouds.at(voxel, source_normals=True)
    f_src, f_tgt = src.fpfh(), tgt.fpfh()
    o3d.utility.random.seed(int(seed))  # RANSAC and FGR draw from Open3D's global generator
    if method == "ransac":
        coarse = reg.registration_ransac_based_on_feature_matching(
            src.cloud, tgt.cloud, f_src, f_tgt, True, 1.5 * voxel,
            reg.TransformationEstimationPointToPoint(False), 3,
            [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), reg.CorrespondenceCheckerBasedOnDistance(1.5 * voxel)],
            reg.RANSACConvergenceCriteria(100000, 0.999),
        )
    else:
        coarse = reg.registration_fgr_based_on_feature_matching(
            src.cloud, tgt.cloud, f_src, f_tgt, reg.FastGlobalRegistrationOption(maximum_correspondence_distance=0.5 * voxel)
        )
    return _refine(clouds, levels, _icp(src, tgt, np.asarray(coarse.transformation), params), params)


def _levels(coarse: float, fine: float) -> list[float]:
    """Voxels from the global stage's ``coarse`` down to ``fine``, halving: [coarse, coarse/2, ..., fine].

    ``fine`` 0 (or not finer than ``coarse``) keeps one level: the global stage's voxel, or
    ``fine`` itself when it is the coarser (a user's ``--voxel`` above the default).
    """
    if fine <= 0:
        return [coarse]
    if fine >= coarse:
        return [fine]
    n = int(np.ceil(np.log2(coarse / fine - 1e-9)))
    return [coarse / 2**k for k in range(n)] + [fine]


class _Pyramid:
    """The two clouds prepared once per voxel (and per normals need), on demand."""

    def __init__(self, source: np.ndarray, target: np.ndarray):
        self.source, self.target = source, target
        self._cache: dict = {}

    def at(self, voxel: float, source_normals: bool = False, target_normals: bool = True):
        key = (voxel, source_normals, target_normals)
        if key not in self._cache:
            self._cache[key] = (_Prepared.of(self.source, voxel, normals=source_normals),
                                _Prepared.of(self.target, voxel, normals=target_normals))
        return self._cache[key]


def _refine(clouds: _Pyramid, levels: list[float], res, params: RegistrationParams, finish: bool = True):
    """Point-to-plane ICP from ``res`` (the first level's answer) through the finer levels.

    Returns the finest level's raw ICP result, or (``finish``) the shared result type with the
    information matrix and checks at that level.
    """
    for v in levels[1:]:
        res = _icp(*clouds.at(v), np.asarray(res.transformation), params)
    if not finish:
        return res
    return _result(*clouds.at(levels[-1]), res, params)


def _distinct_results(results: list, k: int, min_angle_deg: float = 2.0) -> list:
    """Up to ``k`` ICP answers, best fitness first, whose rotations differ by ``min_angle_deg``."""
    chosen: list = []
    for r in sorted(results, key=lambda r: (-r.fitness, r.inlier_rmse)):
        R = np.asarray(r.transformation)[:3, :3]
        if all(se3.rotation_angle(R.T @ np.asarray(c.transformation)[:3, :3]) > np.radians(min_angle_deg)
               for c in chosen):
            chosen.append(r)
        if len(chosen) == k:
            break
    return chosen


def _overlap(objective: RigidObjective, x: np.ndarray) -> float:
    """Fraction of the scored source points that land within a field voxel of the target."""
    T = objective.transform(x)
    d = objective.field(se3.transform_points(T, objective.source))
    return float(np.mean(d <= objective.field.voxel_size * 1.5))
