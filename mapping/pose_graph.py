"""Keyframe pose graph on gtsam: a prior, odometry and loop-closure edges, LM or ISAM2, marginals.

Nodes are keyframe poses ``T_world_kf`` (gtsam key = keyframe id). Edges measure the relative
pose ``T_i_j = inv(T_world_i) @ T_world_j`` (``gtsam.BetweenFactorPose3(i, j, T_i_j)``).

Information-matrix convention (every 6x6 matrix this module takes or returns)
---------------------------------------------------------------------------
gtsam's ``Pose3`` tangent: ordering ``[rotation (rad), translation (m)]``, RIGHT (body-frame)
perturbation. For an edge with measurement ``T_i_j`` and information ``L``::

    T_i_j_true = T_i_j @ Exp(xi),   xi = [dtheta, drho] ~ N(0, inv(L))

with ``Exp = gtsam.Pose3.Expmap``; this is exactly the error of ``BetweenFactorPose3``,
``Logmap(inv(T_i_j) @ inv(T_world_i) @ T_world_j)``, and ``marginal_covariance(k)`` is over
``T_world_k @ Exp(xi)`` (the keyframe's own axes). It is also the convention that
``RegistrationResult.information`` documents and that ``flockmap.registration.information
.point_to_plane_information`` computes, so those matrices go to :meth:`PoseGraph.add_loop`
as they are (divided by the point noise variance, see below). ``flockmap.registration.registrars``
already applies the conversion below to Open3D's matrix before it builds a result: do not
convert a ``RegistrationResult.information`` a second time.

Open3D's ``get_information_matrix_from_point_clouds(source, target, d, T_target_source)`` is
NOT in this convention: it sums ``[-skew(q), I]^T [-skew(q), I]`` over the matched target points
``q`` (target frame), i.e. it is over a LEFT perturbation ``Exp(xi_L) @ T_target_source`` in the
target frame (also ordered [rotation, translation]). Convert it with
:func:`open3d_information_to_gtsam` (``Ad^T L_open3d Ad``, see there). Both Open3D's matrix and the
point-to-plane one are ``J^T J`` for unit residual variance: divide by ``sigma**2`` (e.g. the
registration's ``inlier_rmse**2``, or a floor of it) to get an information in 1/rad^2, 1/m^2.
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np

from flockmap.mapping.errors import PoseGraphError
from flockmap.geometry import se3

KERNELS = ("cauchy", "huber", None)
METHODS = ("lm", "isam2")


def open3d_information_to_gtsam(info: np.ndarray, T_target_source: np.ndarray) -> np.ndarray:
    """Open3D's 6x6 registration information -> this module's (gtsam) convention.

    Open3D (``get_information_matrix_from_point_clouds``): left perturbation in the target
    frame, ``T' = Exp(xi_L) @ T``, ``xi_L = [w, v]``. gtsam: right perturbation,
    ``T' = T @ Exp(xi_R)``. Since ``Exp(xi_L) @ T = T @ Exp(Ad(T^-1) xi_L)``, ``xi_L = Ad(T) xi_R``
    with, in [rotation, translation] order (``se3.adjoint(T) == gtsam.Pose3(T).AdjointMap()``)::

        Ad(T) = [[R,          0],
                 [skew(t) R,  R]]

    so the residuals ``J_L xi_L = (J_L Ad(T)) xi_R`` give::

        L_gtsam = Ad(T)^T @ L_open3d @ Ad(T)

    (equivalently, Open3D's sum with the source points ``p`` in the source frame in place of the
    target points ``q = T p``). The scale is unchanged: still unit residual variance.
    """
    L = np.asarray(info, dtype=np.float64)
    T = np.asarray(T_target_source, dtype=np.float64)
    if L.shape != (6, 6) or not np.all(np.isfinite(L)):
        raise PoseGraphError(f"information must be a finite 6x6 matrix, got shape {L.shape}")
    if not se3.is_rigid(T):
        raise PoseGraphError("T_target_source is not a rigid 4x4 transform")
    Ad = se3.adjoint(T)
    out = Ad.T @ L @ Ad
    return 0.5 * (out + out.T)


@dataclass(frozen=True)
class PoseGraphParams:
    prior_sigma_rot_rad: float = 1e-6  # the first node's prior (it pins the gauge)
    prior_sigma_trans_m: float = 1e-6
    lm_max_iterations: int = 100
    lm_relative_tol: float = 1e-5  # relative decrease of the error that stops LM (gtsam default)
    lm_absolute_tol: float = 1e-5
    isam2_relinearize_threshold: float = 1e-3  # rad | m of a delta; 1e-5 for ~1e-7 m agreement with LM
    isam2_wildfire_threshold: float = 0.0  # smaller delta changes are not propagated (gtsam: 1e-3)
    isam2_max_updates: int = 20  # update() calls per optimize() while ISAM2 still relinearizes


@dataclass(frozen=True)
class PoseGraphSolution:
    poses: dict[int, np.ndarray]  # key -> T_world_kf
    method: str
    iterations: int  # LM iterations, or ISAM2 update() calls
    converged: bool  # False: stopped by lm_max_iterations / isam2_max_updates
    error_before: float  # gtsam's total (robust) error, 0.5 * sum of squared whitened residuals
    error_after: float


@dataclass(frozen=True)
class _Loop:
    i: int
    j: int
    T_i_j: np.ndarray
    information: np.ndarray


def _check_pose(T: np.ndarray, what: str) -> np.ndarray:
    T = np.asarray(T, dtype=np.float64)
    if not se3.is_rigid(T):
        raise PoseGraphError(f"{what} is not a rigid 4x4 transform")
    return T


def _check_information(information: np.ndarray, what: str) -> np.ndarray:
    """A symmetric positive-definite 6x6 matrix (symmetrised), else PoseGraphError."""
    L = np.asarray(information, dtype=np.float64)
    if L.shape != (6, 6) or not np.all(np.isfinite(L)):
        raise PoseGraphError(f"{what} information must be a finite 6x6 matrix, got shape {L.shape}")
    scale = float(np.abs(L).max())
    if scale == 0.0 or not np.allclose(L, L.T, rtol=0.0, atol=1e-9 * scale):
        raise PoseGraphError(f"{what} information is not symmetric")
    L = 0.5 * (L + L.T)
    eig = np.linalg.eigvalsh(L)
    if eig[0] <= 1e-14 * eig[-1]:
        raise PoseGraphError(f"{what} information is not positive-definite (smallest eigenvalue {eig[0]:.3g})")
    return L


class PoseGraph:
    """Keyframe poses ``T_world_kf`` tied by odometry and loop-closure edges.

    The first node gets a tight prior at its initial pose. :meth:`optimize` always runs:
    ``"lm"`` re-solves the whole graph (batch Levenberg-Marquardt, warm-started from the current
    estimates); ``"isam2"`` keeps one ``gtsam.ISAM2`` and feeds it only the factors and nodes
    added since its last call. Initial guesses of new nodes are used as given: after a
    correction, pass them in the corrected frame (e.g. ``graph.poses()[i] @ T_i_j``).
    """

    def __init__(self, params: PoseGraphParams | None = None):
        self.params = params or PoseGraphParams()
        p = self.params
        if min(p.prior_sigma_rot_rad, p.prior_sigma_trans_m) <= 0:
            raise PoseGraphError("prior sigmas must be positive")
        self._graph = gtsam.NonlinearFactorGraph()
        self._values = gtsam.Values()  # the current estimate of every node
        self._keys: list[int] = []
        self._edges: list[tuple[int, int]] = []  # every factor's keys, for the connectivity check
        self._odometry: list[tuple[int, int]] = []
        self._loops: list[_Loop] = []
        self._isam: gtsam.ISAM2 | None = None
        self._isam_fed = 0  # factors of self._graph already given to ISAM2
        self._isam_keys: set[int] = set()
        self._marginals: gtsam.Marginals | None = None
        self._positions: np.ndarray | None = None  # cache of positions(), dropped when the estimate changes

    # -- building -------------------------------------------------------------------------------

    def add_node(self, key: int, T_world_kf_initial: np.ndarray) -> None:
        if isinstance(key, bool) or not isinstance(key, (int, np.integer)) or key < 0:
            raise PoseGraphError(f"node key must be a non-negative int, got {key!r}")
        key = int(key)
        if self._values.exists(key):
            raise PoseGraphError(f"node {key} already exists")
        T = _check_pose(T_world_kf_initial, f"initial pose of node {key}")
        self._values.insert(key, gtsam.Pose3(T))
        self._keys.append(key)
        self._positions = None
        if len(self._keys) == 1:
            p = self.params
            sig = np.r_[[p.prior_sigma_rot_rad] * 3, [p.prior_sigma_trans_m] * 3]
            self._push(gtsam.PriorFactorPose3(key, gtsam.Pose3(T), gtsam.noiseModel.Diagonal.Sigmas(sig)), (key, key))
        self._marginals = None

    def add_odometry(self, i: int, j: int, T_i_j: np.ndarray, information: np.ndarray) -> None:
        """Relative pose ``T_i_j`` with its 6x6 information ([rot, trans], right perturbation)."""
        noise, _ = self._gaussian(i, j, T_i_j, information, "odometry")
        self._push(gtsam.BetweenFactorPose3(int(i), int(j), gtsam.Pose3(np.asarray(T_i_j, float)), noise), (i, j))
        self._odometry.append((int(i), int(j)))

    def add_loop(self, i: int, j: int, T_i_j: np.ndarray, information: np.ndarray,
                 kernel: str | None = "cauchy", kernel_scale: float = 1.0) -> int:
        """A loop closure ``T_i_j`` (e.g. ``T_target_source`` of keyframe j registered onto i).

        ``kernel`` is a robust M-estimator on the norm of the whitened 6-vector residual
        (Mahalanobis units, ``kernel_scale=1`` is one sigma; a correct loop's norm is about
        sqrt(6) = 2.4, so 1 already down-weights inliers and 2.5-3.5 keeps them whole); ``None``
        is a plain Gaussian. Robust kernels trust the initial guess: a loop whose residual is
        many sigma at the start (long drift, batch start) pulls weakly, so LM needs more
        iterations. Returns the loop's edge id, its index in :attr:`loops`,
        :meth:`loop_errors` and :meth:`loop_chi2`.
        """
        if kernel not in KERNELS:
            raise PoseGraphError(f"unknown kernel {kernel!r}; expected one of {KERNELS}")
        if not np.isfinite(kernel_scale) or kernel_scale <= 0:
            raise PoseGraphError(f"kernel_scale must be positive, got {kernel_scale}")
        noise, L = self._gaussian(i, j, T_i_j, information, "loop")
        if kernel == "cauchy":
            noise = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Cauchy.Create(float(kernel_scale)), noise)
        elif kernel == "huber":
            noise = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(float(kernel_scale)), noise)
        T = np.asarray(T_i_j, dtype=np.float64).copy()
        self._push(gtsam.BetweenFactorPose3(int(i), int(j), gtsam.Pose3(T), noise), (i, j))
        self._loops.append(_Loop(int(i), int(j), T, L))
        return len(self._loops) - 1

    def _gaussian(self, i: int, j: int, T_i_j: np.ndarray, information: np.ndarray, what: str):
        for k in (i, j):
            self._check_key(k)
        if int(i) == int(j):
            raise PoseGraphError(f"{what} edge from node {i} to itself")
        _check_pose(T_i_j, f"{what} T_{i}_{j}")
        L = _check_information(information, f"{what} {i}->{j}")
        return gtsam.noiseModel.Gaussian.Information(L), L

    def _push(self, factor, keys: tuple[int, int]) -> None:
        self._graph.push_back(factor)
        self._edges.append((int(keys[0]), int(keys[1])))
        self._marginals = None

    def _check_key(self, key) -> None:
        if isinstance(key, bool) or not isinstance(key, (int, np.integer)) or not self._values.exists(int(key)):
            raise PoseGraphError(f"unknown node {key!r}")

    # -- solving --------------------------------------------------------------------------------

    def optimize(self, method: str = "lm") -> dict[int, np.ndarray]:
        """Optimise and return every node's ``T_world_kf`` (see :meth:`solve` for the statistics)."""
        return self.solve(method).poses

    def solve(self, method: str = "lm") -> PoseGraphSolution:
        if method not in METHODS:
            raise PoseGraphError(f"unknown method {method!r}; expected one of {METHODS}")
        if not self._keys:
            raise PoseGraphError("the pose graph has no nodes")
        self._check_connected()
        before = self._graph.error(self._values)
        try:
            if method == "lm":
                values, iterations, converged = self._solve_lm()
            else:
                values, iterations, converged = self._solve_isam2()
        except RuntimeError as exc:  # gtsam's IndeterminantLinearSystemException and kin
            raise PoseGraphError(f"pose graph optimisation failed: {exc}") from exc
        self._values = values
        self._marginals = None
        self._positions = None
        return PoseGraphSolution(self.poses(), method, iterations, converged, float(before),
                                 float(self._graph.error(values)))

    def _solve_lm(self) -> tuple[gtsam.Values, int, bool]:
        p = self.params
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(p.lm_max_iterations)
        params.setRelativeErrorTol(p.lm_relative_tol)
        params.setAbsoluteErrorTol(p.lm_absolute_tol)
        optimizer = gtsam.LevenbergMarquardtOptimizer(self._graph, self._values, params)
        values = optimizer.optimize()
        iterations = int(optimizer.iterations())
        return values, iterations, iterations < p.lm_max_iterations

    def _solve_isam2(self) -> tuple[gtsam.Values, int, bool]:
        p = self.params
        if self._isam is None:
            params = gtsam.ISAM2Params()
            params.setRelinearizeThreshold(p.isam2_relinearize_threshold)
            params.relinearizeSkip = 1
            params.setOptimizationParams(gtsam.ISAM2GaussNewtonParams(p.isam2_wildfire_threshold))
            self._isam = gtsam.ISAM2(params)
        new_factors = gtsam.NonlinearFactorGraph()
        new_values = gtsam.Values()
        new_keys: set[int] = set()
        for idx in range(self._isam_fed, self._graph.size()):
            new_factors.push_back(self._graph.at(idx))
            for k in self._edges[idx]:
                if k not in self._isam_keys and k not in new_keys:
                    new_keys.add(k)
                    new_values.insert(k, self._values.atPose3(k))
        result = self._isam.update(new_factors, new_values)
        self._isam_fed = self._graph.size()
        self._isam_keys |= new_keys
        updates = 1
        while result.getVariablesRelinearized() > 0 and updates < p.isam2_max_updates:
            result = self._isam.update()
            updates += 1
        return self._isam.calculateEstimate(), updates, result.getVariablesRelinearized() == 0

    def _check_connected(self) -> None:
        """Every node must be tied to the first (prior) node, else the problem has a free gauge."""
        parent = {k: k for k in self._keys}

        def find(k: int) -> int:
            while parent[k] != k:
                parent[k] = parent[parent[k]]
                k = parent[k]
            return k

        for a, b in self._edges:
            ra, rb = find(a), find(b)
            if ra != rb:
                parent[ra] = rb
        root = find(self._keys[0])
        loose = [k for k in self._keys if find(k) != root]
        if loose:
            raise PoseGraphError(f"{len(loose)} node(s) not connected to the first node, e.g. {loose[:5]}")

    # -- reading --------------------------------------------------------------------------------

    @property
    def keys(self) -> list[int]:
        return list(self._keys)

    @property
    def odometry_edges(self) -> list[tuple[int, int]]:
        return list(self._odometry)

    @property
    def loops(self) -> list[tuple[int, int]]:
        """(i, j) of every loop edge, indexed by the edge id :meth:`add_loop` returned."""
        return [(lp.i, lp.j) for lp in self._loops]

    def pose(self, key: int) -> np.ndarray:
        self._check_key(key)
        return self._values.atPose3(int(key)).matrix().copy()

    def positions(self) -> np.ndarray:
        """(N, 3) current position of every node, in the order of :attr:`keys`, read off in one
        native call (the back end asks for all of them per keyframe: one :meth:`pose` each made
        that quadratic in Python calls). Read-only."""
        if self._positions is None:
            xyz = gtsam.utilities.extractPose3(self._values)[:, 9:12] if self._keys else np.zeros((0, 3))
            keys = np.asarray(self._keys)
            xyz = xyz[np.searchsorted(np.sort(keys), keys)]  # Values iterate in key order
            xyz.flags.writeable = False
            self._positions = xyz
        return self._positions

    def poses(self) -> dict[int, np.ndarray]:
        """Current estimate (initial guesses before the first optimize) of every node."""
        return {k: self._values.atPose3(k).matrix().copy() for k in self._keys}

    def loop_errors(self) -> list[tuple[int, int, float, float]]:
        """(i, j, translation error m, rotation error deg) of each loop: estimate vs measurement."""
        out = []
        for lp in self._loops:
            T_est = se3.relative(self._values.atPose3(lp.i).matrix(), self._values.atPose3(lp.j).matrix())
            t_err, r_err = se3.pose_error(lp.T_i_j, T_est)
            out.append((lp.i, lp.j, t_err, r_err))
        return out

    def loop_chi2(self) -> list[tuple[int, int, float]]:
        """(i, j, xi^T L xi) of each loop with its Gaussian (un-robustified) information ``L``:
        compare with chi-square quantiles of 6 degrees of freedom (12.6 at 95 %) to reject loops."""
        out = []
        for lp in self._loops:
            T_est = gtsam.Pose3(self._values.atPose3(lp.i)).between(self._values.atPose3(lp.j))
            xi = gtsam.Pose3(lp.T_i_j).localCoordinates(T_est)
            out.append((lp.i, lp.j, float(xi @ lp.information @ xi)))
        return out

    def marginal_covariance(self, key: int) -> np.ndarray:
        """6x6 covariance of node ``key`` at the current estimate: [rot, trans], right
        perturbation ``T_world_kf @ Exp(xi)`` (the keyframe's axes; rad^2, m^2)."""
        self._check_key(key)
        self._check_connected()
        try:
            if self._marginals is None:
                self._marginals = gtsam.Marginals(self._graph, self._values)
            return np.array(self._marginals.marginalCovariance(int(key)))
        except RuntimeError as exc:
            raise PoseGraphError(f"marginal covariance of node {key} failed: {exc}") from exc

