"""Trajectory accuracy: ATE and RPE, numerically the same as evo's ``evo_ape``/``evo_rpe``.

Pure math, no I/O. The reference trajectory ``ref`` (poses ``Q = T_world_sensor``) comes first,
the estimate ``est`` (poses ``P = T_world'_sensor`` in its own world frame) second, as in evo.

The pipeline reproduces evo 1.38 step by step (``evo_ape``/``evo_rpe`` with ``-a`` for ``se3``,
``-as`` for ``sim3``, ``--delta N --delta_unit f``):

1. association: nearest timestamps within ``max_time_diff`` (evo's ``sync.associate_trajectories``:
   the trajectory with fewer poses is searched in the longer one, ``est`` counting as the shorter
   one on a tie); by index over the common prefix when either trajectory has no timestamps;
2. alignment: Umeyama on the positions, ``est`` onto ``ref``; a Sim(3) alignment scales the
   translations of ``est`` and then applies the rigid part: ``P' = [R R_i | s R t_i + t]``;
3. ATE: ``|t(Q_i) - t(P'_i)|``;
4. RPE over consecutive index pairs ``(0, d), (d, 2d), ...`` (evo's default, not all pairs):
   ``E = inv(inv(Q_i) Q_j) (inv(P'_i) P'_j)``; translation error ``|t(E)|``, rotation error the
   angle of ``R(E)`` as scipy's rotation vector norm, in degrees.
"""

from __future__ import annotations

import logging

import math
from dataclasses import dataclass, field

import numpy as np

from flockmap.errors import EvaluationError
from flockmap.io.trajectory import Trajectory
from flockmap.geometry import se3

ALIGNMENTS = ("se3", "sim3", "none")


# --------------------------------------------------------------------------------------------
# building blocks


#: fewer associated poses than this fraction of the shorter trajectory's are warned about (evo prints
#: "Found N of max. M possible matching timestamps" for the same reason)
MIN_ASSOCIATED_FRACTION = 0.9


log = logging.getLogger(__name__)


class DegenerateAlignmentError(EvaluationError):
    """The associated positions fix no rigid alignment (all in one spot or on one line)."""


def umeyama_alignment(
    src_xyz: np.ndarray, dst_xyz: np.ndarray, with_scale: bool
) -> tuple[np.ndarray, np.ndarray, float]:
    """Least-squares ``(R, t, s)`` with ``dst ~= s R src + t`` for (N,3) point sets (Umeyama 1991).

    ``src`` lives in frame ``b`` and ``dst`` in frame ``a``; the result maps ``b`` to ``a``.
    ``s`` is 1 unless ``with_scale``. Raises :class:`EvaluationError` when the points are
    degenerate (fewer than two non-zero singular values of the covariance: coincident or
    collinear points), exactly where evo's ``geometry.umeyama_alignment`` refuses.
    """
    src = np.asarray(src_xyz, dtype=np.float64)
    dst = np.asarray(dst_xyz, dtype=np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3:
        raise EvaluationError(f"alignment needs two (N,3) point sets, got {src.shape} and {dst.shape}")
    n = len(src)
    mean_src, mean_dst = src.mean(axis=0), dst.mean(axis=0)
    src_c, dst_c = src - mean_src, dst - mean_dst
    var_src = np.sum(src_c**2) / n
    cov = dst_c.T @ src_c / n  # sum of outer(dst_i, src_i) / n
    u, d, vt = np.linalg.svd(cov)
    if np.count_nonzero(d > np.finfo(d.dtype).eps) < 2:
        raise DegenerateAlignmentError(
            "cannot align the trajectories: the associated positions are degenerate (coincident or on one line)"
        )
    S = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0.0:
        S[2, 2] = -1.0
    R = u @ S @ vt
    s = float(np.trace(np.diag(d) @ S) / var_src) if with_scale else 1.0
    t = mean_dst - s * (R @ mean_src)
    return R, t, s


def apply_alignment(poses: np.ndarray, R: np.ndarray, t: np.ndarray, s: float = 1.0) -> np.ndarray:
    """Poses ``T_b_x`` (N,4,4) re-expressed in frame ``a`` by ``x_a = s R x_b + t``.

    Rotations become ``R @ R_i``, translations ``s R t_i + t``; the result stays rigid.
    """
    out = np.array(poses, dtype=np.float64, copy=True)
    out[:, :3, :3] = R @ out[:, :3, :3]
    out[:, :3, 3] = (s * out[:, :3, 3]) @ R.T + t
    return out


def associate(
    ref: Trajectory, est: Trajectory, max_time_diff: float = 0.01
) -> tuple[np.ndarray, np.ndarray]:
    """Index arrays ``(i_ref, i_est)`` of associated poses, as evo associates them.

    With timestamps on both: every pose of the trajectory with fewer poses (``est`` on a tie)
    is matched to the nearest stamp of the other within ``max_time_diff`` seconds (the later
    neighbour wins only when strictly closer), or dropped. Otherwise by index, which needs equal
    lengths (as evo's KITTI mode does): a shorter estimate is another run, not a prefix.
    """
    if ref.timestamps is None or est.timestamps is None:
        if len(ref) != len(est):
            raise EvaluationError(
                f"the reference has {len(ref)} poses and the estimate {len(est)}, with no timestamps on "
                f"{'both' if ref.timestamps is None and est.timestamps is None else 'one'} to associate them: "
                "pairing by index needs equal lengths")
        return np.arange(len(ref)), np.arange(len(ref))
    for name, traj in (("reference", ref), ("estimate", est)):
        if np.any(np.diff(traj.timestamps) < 0.0):  # a repeated stamp is fine: evo matches it as this does
            raise EvaluationError(f"the {name} timestamps are not in increasing order")
    est_is_longer = len(est) > len(ref)
    short, long_ = (ref, est) if est_is_longer else (est, ref)
    i_short, i_long = _match_nearest(short.timestamps, long_.timestamps, max_time_diff)
    return (i_short, i_long) if est_is_longer else (i_long, i_short)


def _match_nearest(stamps_1: np.ndarray, stamps_2: np.ndarray, max_diff: float) -> tuple[np.ndarray, np.ndarray]:
    """evo's ``sync.matching_time_indices`` (sorted branch), vectorised: indices into 1 and 2."""
    idx = np.minimum(np.searchsorted(stamps_2, stamps_1, side="right"), len(stamps_2) - 1)
    diff_ub = stamps_2[idx] - stamps_1
    diff_lb = np.where(idx > 0, stamps_1 - stamps_2[np.maximum(idx - 1, 0)], np.inf)
    in_range = ~((stamps_1 < stamps_2[0] - max_diff) | (stamps_1 > stamps_2[-1] + max_diff))
    take_ub = in_range & (diff_ub <= max_diff) & (diff_ub < diff_lb)
    take_lb = in_range & ~take_ub & (diff_lb <= max_diff) & (diff_lb <= diff_ub)
    keep = take_ub | take_lb
    best = np.where(take_ub, idx, idx - 1)
    return np.flatnonzero(keep), best[keep]


def pair_ids_by_path(P: np.ndarray, delta_m: float) -> np.ndarray:
    """evo's ``filter_pairs_by_path`` (consecutive pairs): the indices where the path travelled
    since the previous kept index first reaches ``delta_m`` metres, starting at 0.

    evo measures the path on the (aligned) *estimate* unless ``--pairs_from_reference``; so does this.
    """
    steps = np.linalg.norm(np.diff(P[:, :3, 3], axis=0), axis=1)
    ids = [0]
    travelled = 0.0
    for i, step in enumerate(steps, start=1):  # sequential: the sum restarts at each kept index
        travelled += float(step)
        if travelled >= delta_m:
            ids.append(i)
            travelled = 0.0
    return np.asarray(ids)


def relative_pose_errors(Q: np.ndarray, P: np.ndarray, delta: int, ids: np.ndarray | None = None
                         ) -> tuple[np.ndarray, np.ndarray]:
    """Per-pair RPE (translation in m, rotation in deg) over index pairs ``(0,d), (d,2d), ...``.

    ``Q`` are reference and ``P`` estimated poses (N,4,4), already associated and aligned.
    ``E = relative(relative(Q_i, Q_j), relative(P_i, P_j))``: the estimated motion between
    ``i`` and ``j`` expressed in the reference motion's end frame. ``ids`` replaces the
    every-``delta`` indices (pairs by path length, :func:`pair_ids_by_path`).
    """
    ids = np.arange(0, len(Q), delta) if ids is None else ids
    trans, rot = [], []
    for i, j in zip(ids[:-1], ids[1:]):
        E = se3.relative(se3.relative(Q[i], Q[j]), se3.relative(P[i], P[j]))
        trans.append(np.linalg.norm(E[:3, 3]))
        rot.append(np.degrees(se3.rotation_angle(E[:3, :3])))
    return np.array(trans), np.array(rot)


#: the KITTI odometry devkit's segment lengths (m) and its step between first frames
KITTI_LENGTHS_M = (100.0, 200.0, 300.0, 400.0, 500.0, 600.0, 700.0, 800.0)
KITTI_STEP_FRAMES = 10


@dataclass(frozen=True)
class KittiDrift:
    """KITTI-style drift: translation error in % of the distance travelled and rotation error in
    degrees per 100 m, averaged over every segment of 100, 200, ... 800 m (the devkit's numbers)."""

    trans_pct: float
    rot_deg_per_100m: float
    segments: int
    lengths_m: tuple[float, ...]  # the segment lengths the trajectory was long enough for

    def to_json(self) -> dict:
        return {"trans_pct": self.trans_pct, "rot_deg_per_100m": self.rot_deg_per_100m, "segments": self.segments,
                "lengths_m": list(self.lengths_m)}


def kitti_drift(Q: np.ndarray, P: np.ndarray, lengths=KITTI_LENGTHS_M, step: int = KITTI_STEP_FRAMES
                ) -> KittiDrift | None:
    """The KITTI devkit's ``calcSequenceErrors`` averaged, or None when the reference path is shorter
    than the shortest segment.

    As the devkit does: path distances are accumulated on the reference ``Q``; from every
    ``step``-th first frame, each segment ends at the first frame whose distance exceeds the first
    one's by more than the length; the error pose ``inv(inv(P_f) P_l) (inv(Q_f) Q_l)`` gives
    ``|t| / length`` and ``angle(R) / length``; every segment weighs the same. Relative poses make
    it blind to the world frames, so ``P`` needs no alignment.
    """
    dist = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(Q[:, :3, 3], axis=0), axis=1))])
    first = np.arange(0, len(Q), step)
    t_err, r_err, used = [], [], []
    for length in lengths:
        last = np.searchsorted(dist, dist[first] + length, side="right")  # first i with dist[i] > dist[f] + len
        ok = last < len(Q)
        if not ok.any():
            continue
        f, l = first[ok], last[ok]
        E = relative_batch_error(Q[f], Q[l], P[f], P[l])
        t_err.append(np.linalg.norm(E[:, :3, 3], axis=1) / length)
        r_err.append(se3.rotation_angle_batch(E[:, :3, :3]) / length)
        used.append(float(length))
    if not used:
        return None
    t_all, r_all = np.concatenate(t_err), np.concatenate(r_err)
    return KittiDrift(trans_pct=100.0 * float(t_all.mean()), rot_deg_per_100m=float(np.degrees(r_all.mean())) * 100.0,
                      segments=int(t_all.size), lengths_m=tuple(used))


def relative_batch_error(Q_f: np.ndarray, Q_l: np.ndarray, P_f: np.ndarray, P_l: np.ndarray) -> np.ndarray:
    """``inv(P_f^-1 P_l) (Q_f^-1 Q_l)`` per row: the devkit's pose error of each segment."""
    return se3.relative_batch(se3.relative_batch(P_f, P_l), se3.relative_batch(Q_f, Q_l))


# --------------------------------------------------------------------------------------------
# results


def _rmse(errors: np.ndarray) -> float:
    return math.sqrt(float(np.mean(np.square(errors))))


@dataclass(frozen=True)
class ErrorStats:
    """Summary statistics of a set of non-negative errors (evo's definitions)."""

    rmse: float
    mean: float
    median: float
    max: float

    @classmethod
    def of(cls, errors: np.ndarray) -> "ErrorStats":
        return cls(_rmse(errors), float(np.mean(errors)), float(np.median(errors)), float(np.max(errors)))


@dataclass(frozen=True, eq=False)
class EvalResult:
    """ATE/RPE of ``est`` against ``ref``.

    ``T_ref_est`` (4x4, ``[[s R, t], [0, 1]]``) maps estimate-world points into the reference
    world; ``scale`` is ``s`` (1 unless ``sim3``). The per-pose / per-pair error arrays are kept
    for plots; :meth:`to_json` holds the summary only.
    """

    ate: ErrorStats
    rpe_trans_rmse: float
    rpe_rot_rmse_deg: float
    delta: int | float
    pairs: int
    align: str
    scale: float
    T_ref_est: np.ndarray = field(repr=False)
    ate_errors: np.ndarray = field(repr=False)
    rpe_trans_errors: np.ndarray = field(repr=False)
    rpe_rot_errors_deg: np.ndarray = field(repr=False)
    delta_unit: str = "f"  # "f": delta in frames; "m": in metres of path (evo's --delta_unit)
    drift: KittiDrift | None = None  # None: the reference is shorter than 100 m
    ate_error_vectors: np.ndarray | None = field(default=None, repr=False)  # (N, 3) aligned estimate - reference positions, reference frame

    def ate_axes_rmse(self) -> tuple[float, float]:
        """(horizontal, vertical) RMSE of the ATE's position errors in the reference frame, whose
        z is up: their squares sum to the ATE RMSE's square."""
        v = self.ate_error_vectors
        return _rmse(np.linalg.norm(v[:, :2], axis=1)), _rmse(np.abs(v[:, 2]))

    def to_json(self) -> dict:
        out = {
            "ate": {"rmse": self.ate.rmse, "mean": self.ate.mean, "median": self.ate.median, "max": self.ate.max},
            "rpe": {"trans_rmse": self.rpe_trans_rmse, "rot_rmse_deg": self.rpe_rot_rmse_deg, "delta": self.delta},
            "pairs": self.pairs,
        }
        out["kitti_drift"] = self.drift.to_json() if self.drift is not None else None
        return out


# --------------------------------------------------------------------------------------------
# the evaluation


DELTA_UNITS = ("f", "m")


def _check_arguments(align: str, delta, max_time_diff: float, delta_unit: str = "f") -> None:
    if align not in ALIGNMENTS:
        raise EvaluationError(f"unknown alignment {align!r} (choose {', '.join(ALIGNMENTS)})")
    if delta_unit not in DELTA_UNITS:
        raise EvaluationError(f"unknown RPE delta unit {delta_unit!r} (choose f: frames, m: metres)")
    if delta_unit == "m":
        if isinstance(delta, bool) or not isinstance(delta, (int, float, np.integer, np.floating)) \
                or not (math.isfinite(delta) and delta > 0):
            raise EvaluationError(f"the RPE delta in metres must be a finite number > 0, got {delta!r}")
    elif isinstance(delta, bool) or not isinstance(delta, (int, np.integer)) or delta < 1:
        raise EvaluationError(f"the RPE delta must be a whole number of frames >= 1, got {delta!r}")
    if not (math.isfinite(max_time_diff) and max_time_diff >= 0.0):
        raise EvaluationError(f"max_time_diff must be a finite number of seconds >= 0, got {max_time_diff!r}")


def _check_pairs(ref: Trajectory, est: Trajectory, pairs: int, align: str, delta: int, max_time_diff: float) -> None:
    if pairs == 0 and ref.timestamps is not None and est.timestamps is not None:
        raise EvaluationError(
            f"no associated poses: no timestamps match within {max_time_diff} s (reference spans "
            f"{ref.timestamps[0]:.6f}..{ref.timestamps[-1]:.6f} s, estimate "
            f"{est.timestamps[0]:.6f}..{est.timestamps[-1]:.6f} s)"
        )
    needed = 3 if align != "none" else 2
    if pairs < needed:
        why = f"a {align} alignment" if align != "none" else "a relative pose error"
        raise EvaluationError(f"only {pairs} associated pose(s); {why} needs at least {needed}")
    if isinstance(delta, (int, np.integer)) and delta >= pairs:
        raise EvaluationError(f"RPE delta {delta} needs at least {delta + 1} associated poses, got {pairs}")


def evaluate(
    ref: Trajectory,
    est: Trajectory,
    align: str = "se3",
    delta: int | float = 1,
    max_time_diff: float = 0.01,
    delta_unit: str = "f",
) -> EvalResult:
    """ATE, RPE and KITTI drift of ``est`` against ``ref`` after aligning ``est`` onto ``ref``.

    ``align``: ``"se3"`` (evo ``-a``), ``"sim3"`` (evo ``-as``) or ``"none"``. ``delta`` is the RPE
    step in associated frames (``delta_unit="f"``) or in metres of the aligned estimate's path
    (``"m"``, as ``evo_rpe --delta_unit m``); ``max_time_diff`` the association window in seconds.
    The KITTI drift (:func:`kitti_drift`) is computed when the reference path reaches 100 m.
    """
    _check_arguments(align, delta, max_time_diff, delta_unit)
    i_ref, i_est = associate(ref, est, max_time_diff)
    _check_pairs(ref, est, len(i_ref), align, delta if delta_unit == "f" else 1, max_time_diff)
    possible = min(len(ref), len(est))
    if len(i_ref) < MIN_ASSOCIATED_FRACTION * possible:
        log.warning("associated only %d of %d possible poses (max_time_diff %g s): are these trajectories "
                    "of the same run?", len(i_ref), possible, max_time_diff)
    Q, P = ref.poses[i_ref], est.poses[i_est]
    R, t, s = np.eye(3), np.zeros(3), 1.0
    if align != "none":
        R, t, s = umeyama_alignment(P[:, :3, 3], Q[:, :3, 3], with_scale=align == "sim3")
        P = apply_alignment(P, R, t, s)
    ate_vectors = P[:, :3, 3] - Q[:, :3, 3]
    ate_errors = np.linalg.norm(ate_vectors, axis=1)
    ids = None
    if delta_unit == "m":
        ids = pair_ids_by_path(P, float(delta))
        if len(ids) < 2:
            path = float(np.linalg.norm(np.diff(P[:, :3, 3], axis=0), axis=1).sum())
            raise EvaluationError(f"RPE delta {delta:g} m gives no pair: the estimate's path is only {path:.3f} m long")
    rpe_trans, rpe_rot = relative_pose_errors(Q, P, int(delta) if delta_unit == "f" else 1, ids)
    T_ref_est = se3.make_T(s * R, t)
    return EvalResult(
        ate=ErrorStats.of(ate_errors),
        rpe_trans_rmse=_rmse(rpe_trans),
        rpe_rot_rmse_deg=_rmse(rpe_rot),
        delta=int(delta) if delta_unit == "f" else float(delta),
        pairs=len(i_ref),
        align=align,
        scale=s,
        T_ref_est=T_ref_est,
        ate_errors=ate_errors,
        rpe_trans_errors=rpe_trans,
        rpe_rot_errors_deg=rpe_rot,
        delta_unit=delta_unit,
        drift=kitti_drift(Q, P),
        ate_error_vectors=ate_vectors,
    )
