"""RGB-D visual odometry: ORB features, 3D-2D PnP against a keyframe, a dense depth refinement.

One call per frame::

    vo = RgbdOdometry(VoParams(), intrinsics)
    res = vo.track(rgb, depth_m, timestamp, T_world_camera_prior=None)   # -> VoResult

Per frame:

1. ORB keypoints and descriptors on the grey image (``nfeatures``, ``fast_threshold``; optionally
   bucketed on a grid), see :mod:`flockmap.registration.orb_features`.
2. Matching against the current **keyframe** (not the previous frame): Hamming distance with
   Lowe's ratio test, guided by the predicted pose when ``guided_radius_px > 0`` (the keyframe's
   3-D points projected with the prediction: the caller's ``T_world_camera_prior``, e.g. an EKF
   with IMU, else the constant-velocity model).
3. ``cv2.solvePnPRansac`` (SQPnP) on the keyframe's 3-D points (from its depth; keypoints on
   depth edges get none) and the current pixels.
4. Refinement from the PnP pose (``refinement``): ``"joint"`` (default) is a Gauss-Newton over
   the PnP inliers' reprojection errors *and* projective point-to-plane residuals of the
   current depth against the keyframe's vertex/normal maps (KinectFusion-style association),
   each whitened by its robust scale. The alternatives measured against it in
   ``flockmap.bench.rgbd --refinements``: ``"icp"`` (the point-to-plane term alone), ``"pnp-lm"``
   (``cv2.solvePnPRefineLM`` on the inliers), ``"none"`` (the RANSAC pose), ``"o3d-rgbd"``
   (Open3D's hybrid RGB-D odometry from the PnP pose) and ``"o3d-icp"`` (Open3D's point-to-plane
   ICP from the PnP pose).
5. With too few matches or PnP inliers (``min_inliers``): the RGB-D fallback, Open3D's
   ``compute_rgbd_odometry`` (hybrid Jacobian, on images resized by ``fallback_scale``) from the
   prediction, polished by the point-to-plane Gauss-Newton; the polish also runs from the
   prediction itself and the start that explains more of the depth wins (``"rgbd-fallback"``).
   When that fails too (too little of the depth agrees with the keyframe) and the caller gave a
   map (:meth:`RgbdOdometry.set_relocalization_map`), PSO->ICP of the depth cloud against it,
   the last pose joining the swarm, verified by a fine ICP (``"relocalized"``). Otherwise
   ``"lost"``: the prior (or the last pose) comes back with a zero information matrix, never a
   guess dressed up as a measurement; after ``restart_after_lost`` lost frames in a row a new
   keyframe at that pose starts tracking again.
6. A new keyframe when the inliers or the depth overlap with the keyframe drop, or the camera
   moved or turned too far from it (``kf_*``).

``VoResult.information`` is the 6x6 information (inverse covariance, in m and rad) of the
measurement ``T_keyframe_camera`` over a RIGHT perturbation ``[rotation, translation]``
(``T_keyframe_camera @ exp(xi)``, gtsam's ``Pose3`` convention, as in
:mod:`flockmap.registration.result`): the Gauss-Newton Hessian of the whitened residuals at the answer,
divided by ``information_scale``. The raw Hessian treats thousands of depth residuals as
independent; against Open3D's estimate of ICL-NUIM it was ~300x too confident (part of that is
the reference's own error), hence the default scale of 100. ``inv(information)`` is the
covariance directly (``VoResult.covariance``); ``flockmap.fusion.measurement.pose_measurement_covariance``
takes it with ``rmse=1``. For ``"relocalized"`` it is the ICP's information of ``T_world_camera``
itself (an absolute measurement, Open3D's left-perturbation matrix moved to the right one with
the adjoint, whitened by the ICP RMSE); for ``"init"`` and ``"lost"`` it is zero.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable

import cv2
import numpy as np
import open3d as o3d

from flockmap.geometry import se3
from flockmap.geometry.camera import CameraIntrinsics
from flockmap.errors import FlockmapError
from flockmap.registration.orb_features import Features, OrbDetector, match
from flockmap.registration.registrars import RegistrationParams, diagonal, register

METHODS = ("init", "orb-pnp", "rgbd-fallback", "relocalized", "lost")
REFINEMENTS = ("joint", "icp", "pnp-lm", "none", "o3d-rgbd", "o3d-icp")
MOTION_MODELS = ("constant-velocity", "static")


class VisualOdometryError(FlockmapError):
    """Visual odometry input is unusable: wrong image shapes or types, bad parameters."""


@dataclass(frozen=True)
class VoParams:
    """Visual odometry settings; lengths in metres, angles in degrees where the name says so.

    ``nfeatures`` and ``fast_threshold`` are the paper's "ORB thresholds" a tuner may search.
    """

    # --- ORB detection
    nfeatures: int = 1000  # keypoints per image
    fast_threshold: int = 20  # FAST corner threshold (grey levels); lower finds more, weaker corners
    orb_scale_factor: float = 1.2  # pyramid decimation ratio
    orb_levels: int = 8  # pyramid levels
    grid: tuple[int, int] = (1, 1)  # (rows, cols) bucketing of keypoints; (1, 1) = none
    # --- matching
    ratio: float = 0.8  # Lowe's ratio test on the two nearest Hamming distances
    max_hamming: int = 80  # a match farther than this (of 256 bits) is rejected
    guided_radius_px: float = 0.0  # > 0: only match within this radius of the predicted position
    # --- depth
    min_depth: float = 0.1  # m; nearer (and 0) is invalid
    max_depth: float = 4.0  # m; farther is ignored
    depth_edge: float = 0.03  # a keypoint whose 5x5 depth spread exceeds this fraction of its depth
    #                           lies on an edge and gets no 3-D point
    # --- PnP
    pnp_reprojection_px: float = 2.0  # RANSAC inlier threshold
    pnp_iterations: int = 200
    pnp_confidence: float = 0.999
    min_inliers: int = 25  # fewer PnP inliers: the feature path failed, try the fallback
    # --- refinement
    refinement: str = "joint"  # one of REFINEMENTS
    dense_stride: int = 8  # current-frame depth pixels used by the refinement: every n-th in x and y
    map_stride: int = 2  # the keyframe's vertex/normal maps are at this stride
    dense_iterations: int = 6
    dense_max_distance: float = 0.05  # m, point-to-point gate of the projective association
    pixel_sigma_floor: float = 0.5  # px, the reprojection noise never assumed below this
    depth_sigma_floor: float = 0.001  # m, the point-to-plane noise never assumed below this
    information_scale: float = 100.0  # every information is divided by this (see the module docstring)
    # --- keyframes
    kf_min_inliers: int = 120  # fewer PnP inliers against the keyframe: this frame becomes one
    kf_min_overlap: float = 0.7  # fraction of depth points associated with the keyframe
    kf_max_translation: float = 0.3  # m from the keyframe
    kf_max_rotation_deg: float = 20.0
    # --- fallback: Open3D RGB-D odometry
    fallback_scale: float = 0.5  # images are resized by this for it (0.5: 320x240)
    fallback_iterations: tuple[int, ...] = (10, 5)  # per pyramid level, coarse to fine
    fallback_depth_diff: float = 0.03  # Open3D's depth_diff_max (m)
    fallback_min_overlap: float = 0.6  # a fallback pose explaining less of the depth fails ...
    fallback_max_rmse: float = 0.02  # ... and so does one with a larger point-to-plane RMS (m)
    fallback_icp_iterations: int = 15  # the point-to-plane polish after Open3D ...
    fallback_first_gate: float = 0.2  # ... starts with this association gate (m), halving to dense_max_distance
    fallback_prior_m: float = 0.01  # the polish after Open3D is held to its answer by a prior this wide ...
    fallback_prior_deg: float = 0.5  # ... in translation and rotation (directions the depth does not fix)
    # --- relocalization: PSO->ICP against the caller's map
    reloc_stride: int = 8  # depth pixels of the current frame used
    reloc_voxel: float = 0.02  # m, the voxel of the final ICP (correspondences within 2 voxels) ...
    reloc_min_fitness: float = 0.85  # ... whose fitness must reach this to accept the answer
    reloc_attempts: int = 3  # swarms (seeds seed, seed+1, ...) tried before giving up
    reloc_radius: float = 6.0  # m; the map is cropped to this around the last pose (0: not cropped)
    reloc_rotation_bound: float = float(np.pi)  # rad, the swarm's rotation search range
    reloc_translation_bound: float = 0.3  # fraction of the map's diagonal, per axis
    restart_after_lost: int = 5  # after this many lost frames in a row, a new keyframe at the prior
    #                              (or the last pose) starts tracking again; 0: stay lost until
    #                              relocalization or reset()
    # --- prediction
    motion_model: str = "constant-velocity"  # prediction without a prior; or "static"
    seed: int = 0  # OpenCV's RANSAC and the PSO are seeded from it

    def __post_init__(self) -> None:
        if self.refinement not in REFINEMENTS:
            raise VisualOdometryError(f"unknown refinement {self.refinement!r} (choose {', '.join(REFINEMENTS)})")
        if self.motion_model not in MOTION_MODELS:
            raise VisualOdometryError(f"unknown motion model {self.motion_model!r} (choose {', '.join(MOTION_MODELS)})")
        if self.nfeatures < 10 or not (0 <= self.fast_threshold <= 255):
            raise VisualOdometryError(f"ORB needs nfeatures >= 10 and 0 <= fast_threshold <= 255, "
                                      f"got {self.nfeatures}, {self.fast_threshold}")
        if not (0.0 < self.ratio <= 1.0):
            raise VisualOdometryError(f"the ratio test needs 0 < ratio <= 1, got {self.ratio}")
        if not (0.0 <= self.min_depth < self.max_depth):
            raise VisualOdometryError(f"need 0 <= min_depth < max_depth, got {self.min_depth}, {self.max_depth}")
        if self.min_inliers < 6 or self.dense_stride < 1 or self.map_stride < 1 or self.reloc_stride < 1:
            raise VisualOdometryError("min_inliers must be >= 6 and the strides >= 1")
        if not (0.0 < self.fallback_scale <= 1.0) or not self.fallback_iterations:
            raise VisualOdometryError("fallback_scale must be in (0, 1] with at least one pyramid level")
        if self.information_scale <= 0:
            raise VisualOdometryError(f"information_scale must be > 0, got {self.information_scale}")


@dataclass(frozen=True)
class VoResult:
    """One tracked frame.

    ``T_keyframe_camera`` is the measurement against keyframe ``keyframe_id`` (the keyframe the
    frame was tracked against) and ``information`` its 6x6 information over a right perturbation
    ``[rotation, translation]``. ``new_keyframe`` says this frame became keyframe
    ``new_keyframe_id`` (its reference stays ``keyframe_id``). ``rmse`` is the RMS point-to-plane
    residual (m) of the refinement, or the RMS reprojection error (px) when no depth was used.
    """

    T_world_camera: np.ndarray
    T_keyframe_camera: np.ndarray
    keyframe_id: int
    new_keyframe: bool
    new_keyframe_id: int | None
    method: str
    information: np.ndarray
    inliers: int  # PnP inliers (0 off the feature path)
    matches: int  # descriptor matches that went into PnP
    overlap: float  # fraction of the frame's depth points associated with the keyframe
    rmse: float
    timestamp: float
    reason: str = ""  # why the feature path (and the others) failed, when they did
    timings_ms: dict = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return self.method not in ("lost",)

    @property
    def covariance(self) -> np.ndarray:
        """inverse of ``information`` (m^2, rad^2); only meaningful where it is positive definite."""
        return np.linalg.inv(self.information)


# --------------------------------------------------------------------------------------------
# depth maps


@dataclass(frozen=True)
class _DepthMap:
    """Vertex and normal maps (camera frame) of a depth image on a ``stride`` grid."""

    vertices: np.ndarray  # h x w x 3
    normals: np.ndarray  # h x w x 3, unit, facing the camera
    valid: np.ndarray  # h x w bool
    stride: int


def _vertex_map(depth: np.ndarray, cam: CameraIntrinsics, stride: int, min_depth: float, max_depth: float):
    d = depth[::stride, ::stride].astype(np.float64)
    v, u = np.mgrid[0:depth.shape[0]:stride, 0:depth.shape[1]:stride]
    ok = np.isfinite(d) & (d > min_depth) & (d <= max_depth)
    d = np.where(ok, d, 0.0)
    V = np.stack(((u - cam.cx) * d / cam.fx, (v - cam.cy) * d / cam.fy, d), axis=-1)
    return V, ok


def _depth_map(depth: np.ndarray, cam: CameraIntrinsics, stride: int, min_depth: float, max_depth: float) -> _DepthMap:
    """Vertex map and normals from central differences (a pixel whose four neighbours are not all
    valid and continuous with it, e.g. across an occlusion edge, gets no normal)."""
    V, ok = _vertex_map(depth, cam, stride, min_depth, max_depth)
    X, Y, Z = (V[..., k].astype(np.float32) for k in range(3))
    c = (slice(1, -1), slice(1, -1))
    ax, ay, az = (A[1:-1, 2:] - A[1:-1, :-2] for A in (X, Y, Z))  # along u
    bx, by, bz = (A[2:, 1:-1] - A[:-2, 1:-1] for A in (X, Y, Z))  # along v
    nx, ny, nz = ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx
    norm = np.sqrt(nx * nx + ny * ny + nz * nz)
    z = Z[c]
    gap2 = (2.0 * (4.0 * stride * z / cam.fx + 0.05 * z)) ** 2
    inner = (ok[c] & ok[1:-1, 2:] & ok[1:-1, :-2] & ok[2:, 1:-1] & ok[:-2, 1:-1] & (norm > 0)
             & (ax * ax + ay * ay + az * az < gap2) & (bx * bx + by * by + bz * bz < gap2))
    # facing the camera: n . v < 0
    sign = np.where(nx * X[c] + ny * Y[c] + nz * z > 0, -1.0, 1.0) / np.where(norm > 0, norm, 1.0)
    N = np.zeros(V.shape, dtype=np.float64)
    N[1:-1, 1:-1, 0], N[1:-1, 1:-1, 1], N[1:-1, 1:-1, 2] = nx * sign, ny * sign, nz * sign
    good = np.zeros_like(ok)
    good[c] = inner
    return _DepthMap(V, N, good, stride)


def _points(depth: np.ndarray, cam: CameraIntrinsics, stride: int, min_depth: float, max_depth: float) -> np.ndarray:
    V, ok = _vertex_map(depth, cam, stride, min_depth, max_depth)
    return V[ok]


def _associate(dmap: _DepthMap, cam: CameraIntrinsics, X_kf: np.ndarray):
    """Projective association of points in the keyframe frame: (index of the associated points,
    their map vertices and normals)."""
    z = X_kf[:, 2]
    front = z > 1e-6
    zs = np.where(front, z, 1.0)
    s = dmap.stride
    u = np.rint((cam.fx * X_kf[:, 0] / zs + cam.cx) / s).astype(np.int64)
    v = np.rint((cam.fy * X_kf[:, 1] / zs + cam.cy) / s).astype(np.int64)
    h, w = dmap.valid.shape
    inside = front & (u >= 0) & (u < w) & (v >= 0) & (v < h)
    idx = np.flatnonzero(inside)
    uu, vv = u[idx], v[idx]
    ok = dmap.valid[vv, uu]
    idx, uu, vv = idx[ok], uu[ok], vv[ok]
    return idx, dmap.vertices[vv, uu], dmap.normals[vv, uu]


# --------------------------------------------------------------------------------------------
# Gauss-Newton over reprojection and point-to-plane residuals


def _huber(r: np.ndarray, k: float) -> np.ndarray:
    a = np.abs(r)
    return np.where(a <= k, 1.0, k / np.maximum(a, 1e-300))


def _robust_sigma(r: np.ndarray, floor: float) -> float:
    if len(r) == 0:
        return floor
    return max(1.4826 * float(np.median(np.abs(r))), floor)


@dataclass
class _Terms:
    H: np.ndarray
    b: np.ndarray
    overlap: float
    rmse_geo: float
    rmse_px: float
    n_geo: int


def _plane_residuals(T_kf_cam, p_cam, q_kf, n_kf):
    """Point-to-plane residuals ``n . (T p - q)`` and their Jacobian (Nx6) over a right
    perturbation ``[rotation, translation]`` of ``T_kf_cam`` (``T @ exp(xi)``)."""
    R, t = T_kf_cam[:3, :3], T_kf_cam[:3, 3]
    r = np.einsum("ij,ij->i", n_kf, p_cam @ R.T + t - q_kf)
    a = n_kf @ R  # R^T n per row: the normal in the camera frame
    J = np.empty((len(r), 6))
    J[:, 0] = p_cam[:, 1] * a[:, 2] - p_cam[:, 2] * a[:, 1]  # p x a
    J[:, 1] = p_cam[:, 2] * a[:, 0] - p_cam[:, 0] * a[:, 2]
    J[:, 2] = p_cam[:, 0] * a[:, 1] - p_cam[:, 1] * a[:, 0]
    J[:, 3:] = a
    return r, J


def _reprojection_residuals(T_kf_cam, X_kf, uv, cam):
    """Reprojection errors (2N, pixel minus observation, u and v interleaved) of keyframe points
    in the current image and their Jacobian (2Nx6) over a right perturbation of ``T_kf_cam``.
    Points behind the camera are dropped."""
    T_cam_kf = se3.inv(T_kf_cam)
    p = X_kf @ T_cam_kf[:3, :3].T + T_cam_kf[:3, 3]
    ok = p[:, 2] > 1e-6
    p, uv = p[ok], uv[ok]
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    iz = 1.0 / z
    e = np.column_stack((cam.fx * x * iz + cam.cx, cam.fy * y * iz + cam.cy)) - uv
    # d(pixel)/d(p_c): 2x3; d(p_c)/d(xi) = [ [p_c]x , -I ] since p_c = exp(-xi) T_cam_kf X
    Jp = np.zeros((len(p), 2, 3))
    Jp[:, 0, 0] = cam.fx * iz
    Jp[:, 0, 2] = -cam.fx * x * iz * iz
    Jp[:, 1, 1] = cam.fy * iz
    Jp[:, 1, 2] = -cam.fy * y * iz * iz
    S = np.zeros((len(p), 3, 3))  # skew(p)
    S[:, 0, 1], S[:, 0, 2], S[:, 1, 0] = -z, y, z
    S[:, 1, 2], S[:, 2, 0], S[:, 2, 1] = -x, -y, x
    J = np.concatenate((Jp @ S, -Jp), axis=2).reshape(-1, 6)
    return e.reshape(-1), J


def _geometric_terms(T_kf_cam, points_cam, dmap, cam, gate, sigma_floor):
    """Point-to-plane normal equations of the frame's points against the keyframe's maps.

    A point takes part when its projective association lies within ``gate`` (m, point to point);
    its normal residual is weighted by a Huber kernel at 1.5 sigma (sigma: the residuals' MAD
    scale, at least ``sigma_floor``) and dropped beyond 4 sigma. ``overlap`` is the fraction of
    all points that take part with a residual within max(3 sigma, 1 cm).
    """
    R, t = T_kf_cam[:3, :3], T_kf_cam[:3, 3]
    X = points_cam @ R.T + t
    idx, q, n = _associate(dmap, cam, X)
    d = X[idx] - q
    close = np.einsum("ij,ij->i", d, d) < gate * gate
    idx, q, d, n = idx[close], q[close], d[close], n[close]
    if len(idx) < 6:
        return np.zeros((6, 6)), np.zeros(6), len(idx) / max(len(points_cam), 1), float("inf"), len(idx), float("inf")
    r = np.einsum("ij,ij->i", n, d)
    sigma = _robust_sigma(r, sigma_floor)
    overlap = float(np.count_nonzero(np.abs(r) < max(3.0 * sigma, 0.01))) / len(points_cam)
    keep = np.abs(r) < 4.0 * sigma
    idx, q, n = idx[keep], q[keep], n[keep]
    r, J = _plane_residuals(T_kf_cam, points_cam[idx], q, n)
    w = _huber(r, 1.5 * sigma) / sigma**2
    Jw = J * w[:, None]
    return Jw.T @ J, Jw.T @ r, overlap, float(np.sqrt(np.mean(r**2))), len(idx), sigma


def _reprojection_terms(T_kf_cam, X_kf, uv, cam, sigma_floor):
    """Normal equations of the reprojection errors, Huber-weighted at 2 sigma (sigma: their MAD
    scale per axis, at least ``sigma_floor`` px), and their RMS (px)."""
    r, J = _reprojection_residuals(T_kf_cam, X_kf, uv, cam)
    if len(r) < 6:
        return np.zeros((6, 6)), np.zeros(6), float("inf")
    norm = np.linalg.norm(r.reshape(-1, 2), axis=1)
    sigma = _robust_sigma(norm / np.sqrt(2.0), sigma_floor)
    w = np.repeat(_huber(norm, 2.0 * sigma), 2) / sigma**2
    Jw = J * w[:, None]
    return Jw.T @ J, Jw.T @ r, float(np.sqrt(np.mean(norm**2)))


def _gauss_newton(T0, cam, params: VoParams, points_cam=None, dmap=None, X_kf=None, uv=None,
                  iterations: int = 6, prior: np.ndarray | None = None,
                  first_gate: float | None = None) -> tuple[np.ndarray, _Terms]:
    """Minimise the whitened reprojection and/or point-to-plane residuals from ``T0``.

    ``prior`` (6 information values over [rotation, translation]) pulls towards ``T0``: it keeps
    directions the data do not constrain (a wall seen alone) where they started instead of
    letting them slide on noise. The returned terms hold the data's information only.
    ``first_gate`` (m) widens the association gate at the start for a distant ``T0``; it halves
    every iteration down to ``params.dense_max_distance``.
    """
    T = T0.copy()
    moved = np.zeros(6)  # the increments so far (first order)
    terms = None
    for it in range(iterations + 1):
        gate = params.dense_max_distance
        if first_gate is not None and it < iterations:
            gate = max(gate, first_gate * 0.5 ** it)
        H, b = np.zeros((6, 6)), np.zeros(6)
        overlap, rmse_geo, rmse_px, n_geo = 0.0, float("inf"), float("inf"), 0
        if points_cam is not None and len(points_cam):
            Hg, bg, overlap, rmse_geo, n_geo, _ = _geometric_terms(T, points_cam, dmap, cam, gate,
                                                                   params.depth_sigma_floor)
            H, b = H + Hg, b + bg
        if X_kf is not None and len(X_kf):
            Hp, bp, rmse_px = _reprojection_terms(T, X_kf, uv, cam, params.pixel_sigma_floor)
            H, b = H + Hp, b + bp
        terms = _Terms(H, b, overlap, rmse_geo, rmse_px, n_geo)
        if it == iterations:
            break
        Hs, bs = H, b
        if prior is not None:
            Hs, bs = H + np.diag(prior), b + prior * moved
        try:
            dx = -np.linalg.solve(Hs + 1e-9 * np.eye(6) * max(np.trace(Hs), 1.0), bs)
        except np.linalg.LinAlgError:
            break
        if not np.all(np.isfinite(dx)):
            break
        T = T @ se3.make_T(se3.so3_exp(dx[:3]), dx[3:])
        moved += dx
        if np.linalg.norm(dx[:3]) < 1e-6 and np.linalg.norm(dx[3:]) < 1e-6:
            break
    return T, terms


# --------------------------------------------------------------------------------------------
# keyframes and the odometry


@dataclass
class _Keyframe:
    id: int
    T_world_keyframe: np.ndarray
    features: Features  # those with a 3-D point
    points: np.ndarray  # Mx3, keyframe camera frame
    dmap: _DepthMap
    rgb: np.ndarray
    depth: np.ndarray
    _rgbd: object = None
    _cloud: object = None

    def cloud(self):
        """The keyframe's depth as an Open3D cloud with normals (for the ``o3d-icp`` refinement)."""
        if self._cloud is None:
            ok = self.dmap.valid[::2, ::2]
            c = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(self.dmap.vertices[::2, ::2][ok]))
            c.normals = o3d.utility.Vector3dVector(self.dmap.normals[::2, ::2][ok])
            self._cloud = c
        return self._cloud

    def rgbd(self, params: VoParams):
        if self._rgbd is None:
            self._rgbd = _o3d_rgbd(self.rgb, self.depth, params)
        return self._rgbd


def _o3d_rgbd(rgb: np.ndarray, depth: np.ndarray, params: VoParams):
    s = params.fallback_scale
    if s != 1.0:
        rgb = cv2.resize(rgb, None, fx=s, fy=s, interpolation=cv2.INTER_AREA)
        depth = cv2.resize(depth, None, fx=s, fy=s, interpolation=cv2.INTER_NEAREST)
    return o3d.geometry.RGBDImage.create_from_color_and_depth(
        o3d.geometry.Image(np.ascontiguousarray(rgb)), o3d.geometry.Image(np.ascontiguousarray(depth, np.float32)),
        depth_scale=1.0, depth_trunc=params.max_depth, convert_rgb_to_intensity=True)


class RgbdOdometry:
    """Keyframe-based RGB-D visual odometry; see the module docstring."""

    def __init__(self, params: VoParams, intrinsics: CameraIntrinsics):
        self.params = params
        self.cam = intrinsics
        self._detector = OrbDetector(params.nfeatures, params.fast_threshold, params.orb_scale_factor,
                                     params.orb_levels, params.grid)
        self._keyframe: _Keyframe | None = None
        self._next_id = 0
        self._T_last: np.ndarray | None = None  # last tracked T_world_camera
        self._T_before: np.ndarray | None = None  # the one before it
        self._t_last: float | None = None
        self._t_before: float | None = None
        self._lost = 0  # consecutive lost frames
        self._map: np.ndarray | None = None
        self._map_source: Callable[[], np.ndarray] | None = None

    # ---------------------------------------------------------------- public

    @property
    def keyframe_id(self) -> int | None:
        return None if self._keyframe is None else self._keyframe.id

    def set_relocalization_map(self, points_world: np.ndarray | Callable[[], np.ndarray] | None) -> None:
        """The map cloud (Nx3, world frame) to relocalize against, or a callable returning it on demand."""
        if callable(points_world):
            self._map, self._map_source = None, points_world
            return
        self._map_source = None
        if points_world is None:
            self._map = None
            return
        pts = np.asarray(points_world, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3 or not np.all(np.isfinite(pts)):
            raise VisualOdometryError(f"the relocalization map must be a finite Nx3 array, got shape {pts.shape}")
        self._map = pts

    def set_keyframe_pose(self, T_world_keyframe: np.ndarray) -> None:
        """Move the current keyframe (e.g. after a pose-graph correction); the last poses move with it."""
        if self._keyframe is None:
            raise VisualOdometryError("there is no keyframe yet")
        T_new = np.asarray(T_world_keyframe, dtype=np.float64)
        if not se3.is_rigid(T_new, atol=1e-4):
            raise VisualOdometryError("T_world_keyframe must be a rigid 4x4 transform")
        C = T_new @ se3.inv(self._keyframe.T_world_keyframe)  # world correction
        self._keyframe.T_world_keyframe = T_new.copy()
        self._T_last = None if self._T_last is None else C @ self._T_last
        self._T_before = None if self._T_before is None else C @ self._T_before

    def reset(self, T_world_camera: np.ndarray | None = None) -> None:
        """Forget the keyframe and the motion; the next frame starts again (at ``T_world_camera``)."""
        self._keyframe = None
        self._T_last = None if T_world_camera is None else np.asarray(T_world_camera, dtype=np.float64).copy()
        self._T_before = None
        self._lost = 0

    def track(self, rgb: np.ndarray, depth_m: np.ndarray, timestamp: float,
              T_world_camera_prior: np.ndarray | None = None) -> VoResult:
        """Track one frame: HxWx3 uint8 RGB and HxW float32 depth in metres (0 = invalid)."""
        p = self.params
        t_start = time.perf_counter()
        timings: dict[str, float] = {}
        rgb, depth = self._check(rgb, depth_m, T_world_camera_prior)
        gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
        feats = self._detector.detect(gray)
        timings["orb"] = _ms(t_start)
        if self._keyframe is None:
            T = (T_world_camera_prior if T_world_camera_prior is not None
                 else self._T_last if self._T_last is not None else np.eye(4))
            kf = self._make_keyframe(T, feats, rgb, depth)
            self._remember(T, timestamp)
            timings["total"] = _ms(t_start)
            return VoResult(T.copy(), np.eye(4), kf.id, True, kf.id, "init", np.zeros((6, 6)), 0, 0, 1.0, 0.0,
                            float(timestamp), timings_ms=timings)

        kf = self._keyframe
        T_world_guess = self._predict(timestamp, T_world_camera_prior)
        T_kf_guess = se3.relative(kf.T_world_keyframe, T_world_guess)
        # the refinement, the overlap with the keyframe and the fallback use the depth points
        points_cam = _points(depth, self.cam, p.dense_stride, p.min_depth, p.max_depth)

        # ---- the feature path
        t0 = time.perf_counter()
        pairs = self._match(feats, kf, T_kf_guess)
        timings["match"] = _ms(t0)
        t0 = time.perf_counter()
        pnp = self._pnp(kf, feats, pairs)
        timings["pnp"] = _ms(t0)
        reasons = []
        method, T_kf_cam, terms, inliers = None, None, None, 0
        if pnp is not None:
            T_kf_pnp, inl = pnp
            t0 = time.perf_counter()
            T_kf_cam, terms = self._refine(T_kf_pnp, kf, feats, pairs[inl], points_cam, rgb, depth)
            timings["refine"] = _ms(t0)
            if np.isfinite(terms.rmse_px) and terms.rmse_px > 2.0 * p.pnp_reprojection_px:
                reasons.append(f"feature path: the refined pose reprojects the {len(inl)} PnP inliers "
                               f"{terms.rmse_px:.1f} px RMS off")
            else:
                method, inliers = "orb-pnp", len(inl)
        else:
            reasons.append(f"feature path: {len(pairs)} matches, too few PnP inliers (< {p.min_inliers})")

        # ---- the dense fallback
        if method is None:
            t0 = time.perf_counter()
            fb = self._fallback(rgb, depth, kf, T_kf_guess, points_cam)
            timings["fallback"] = _ms(t0)
            if isinstance(fb, str):
                reasons.append(fb)
            else:
                T_kf_cam, terms = fb
                method = "rgbd-fallback"

        if method is not None:
            self._lost = 0
            T_world = kf.T_world_keyframe @ T_kf_cam
            info = terms.H / p.information_scale
            info = 0.5 * (info + info.T)
            rmse = terms.rmse_geo if np.isfinite(terms.rmse_geo) else terms.rmse_px
            new = self._needs_keyframe(T_kf_cam, inliers if method == "orb-pnp" else None, terms.overlap)
            new_id = None
            if new:
                new_id = self._make_keyframe(T_world, feats, rgb, depth).id
            self._remember(T_world, timestamp)
            timings["total"] = _ms(t_start)
            return VoResult(T_world, T_kf_cam, kf.id, new, new_id, method, info, inliers, len(pairs), terms.overlap,
                            rmse, float(timestamp), "; ".join(reasons), timings)

        # ---- relocalization, then lost
        t0 = time.perf_counter()
        reloc = self._relocalize(depth, T_world_guess)
        timings["relocalize"] = _ms(t0)
        if not isinstance(reloc, str):
            T_world, info, rmse, fitness = reloc
            self._lost = 0
            new_kf = self._make_keyframe(T_world, feats, rgb, depth)
            self._remember(T_world, timestamp)
            self._T_before = None  # the motion across a relocalization is unknown
            timings["total"] = _ms(t_start)
            return VoResult(T_world, np.eye(4), new_kf.id, True, new_kf.id, "relocalized", info, 0, len(pairs),
                            fitness, rmse, float(timestamp), "; ".join(reasons), timings)
        reasons.append(reloc)
        T_keep = (T_world_camera_prior if T_world_camera_prior is not None else self._T_last).copy()
        self._lost += 1
        new_id = None
        if 0 < p.restart_after_lost <= self._lost:
            # start over from here: a keyframe at the prior (or the last pose), the motion forgotten
            new_id = self._make_keyframe(T_keep, feats, rgb, depth).id
            self._T_last, self._T_before, self._t_last, self._t_before = T_keep.copy(), None, float(timestamp), None
            self._lost = 0
            reasons.append(f"restarted: keyframe {new_id} at the {'prior' if T_world_camera_prior is not None else 'last pose'}")
        timings["total"] = _ms(t_start)
        return VoResult(T_keep, se3.relative(kf.T_world_keyframe, T_keep), kf.id, new_id is not None, new_id, "lost",
                        np.zeros((6, 6)), 0, len(pairs), 0.0, float("inf"), float(timestamp), "; ".join(reasons),
                        timings)

    # ---------------------------------------------------------------- steps

    def _check(self, rgb, depth, prior):
        rgb = np.asarray(rgb)
        depth = np.asarray(depth)
        if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
            raise VisualOdometryError(f"colour must be an HxWx3 uint8 RGB image, got {rgb.shape} {rgb.dtype}")
        if depth.ndim != 2 or not np.issubdtype(depth.dtype, np.floating):
            raise VisualOdometryError(f"depth must be an HxW float image in metres, got {depth.shape} {depth.dtype}")
        try:
            self.cam.check_image(rgb.shape, "colour")
            self.cam.check_image(depth.shape, "depth")
        except FlockmapError as exc:
            raise VisualOdometryError(str(exc)) from None
        if prior is not None and not se3.is_rigid(np.asarray(prior, dtype=np.float64), atol=1e-4):
            raise VisualOdometryError("T_world_camera_prior must be a rigid 4x4 transform")
        depth = np.where(np.isfinite(depth), depth, 0.0).astype(np.float32, copy=False)
        return np.ascontiguousarray(rgb), depth

    def _predict(self, timestamp: float, prior: np.ndarray | None) -> np.ndarray:
        if prior is not None:
            return np.asarray(prior, dtype=np.float64).copy()
        if self.params.motion_model == "static" or self._T_before is None:
            return self._T_last.copy()
        step = se3.relative(self._T_before, self._T_last)
        k = 1.0
        if self._t_last is not None and self._t_before is not None and self._t_last > self._t_before:
            k = float(np.clip((timestamp - self._t_last) / (self._t_last - self._t_before), 0.0, 3.0))
        step = se3.from_rotvec_translation(k * se3.so3_log(step[:3, :3]), k * step[:3, 3])
        return self._T_last @ step

    def _remember(self, T_world: np.ndarray, timestamp: float) -> None:
        self._T_before, self._T_last = self._T_last, T_world.copy()
        self._t_before, self._t_last = self._t_last, float(timestamp)

    def _make_keyframe(self, T_world: np.ndarray, feats: Features, rgb: np.ndarray, depth: np.ndarray) -> _Keyframe:
        p = self.params
        keep, pts = self._keypoint_points(feats, depth)
        kf = _Keyframe(self._next_id, T_world.copy(), feats.subset(keep), pts,
                       _depth_map(depth, self.cam, p.map_stride, p.min_depth, p.max_depth), rgb, depth)
        self._next_id += 1
        self._keyframe = kf
        return kf

    def _keypoint_points(self, feats: Features, depth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Keypoints with a trustworthy depth (not on an occlusion edge) and their 3-D points."""
        p = self.params
        if len(feats) == 0:
            return np.zeros(0, dtype=int), np.zeros((0, 3))
        kernel = np.ones((5, 5), np.uint8)
        d_max = cv2.dilate(depth, kernel)
        d_min = cv2.erode(depth, kernel)
        u = np.clip(np.rint(feats.uv[:, 0]).astype(int), 0, depth.shape[1] - 1)
        v = np.clip(np.rint(feats.uv[:, 1]).astype(int), 0, depth.shape[0] - 1)
        z = depth[v, u].astype(np.float64)
        ok = (z > p.min_depth) & (z <= p.max_depth) & (d_min[v, u] > 0) & (d_max[v, u] - d_min[v, u] <= p.depth_edge * z)
        keep = np.flatnonzero(ok)
        uv, z = feats.uv[keep], z[keep]
        pts = np.column_stack(((uv[:, 0] - self.cam.cx) * z / self.cam.fx, (uv[:, 1] - self.cam.cy) * z / self.cam.fy, z))
        return keep, pts

    def _match(self, feats: Features, kf: _Keyframe, T_kf_guess: np.ndarray) -> np.ndarray:
        p = self.params
        if len(feats) < 2 or len(kf.features) < 2:
            return np.zeros((0, 2), dtype=int)
        if p.guided_radius_px > 0:
            T_cam_kf = se3.inv(T_kf_guess)
            pc = se3.transform_points(T_cam_kf, kf.points)
            pred = np.full((len(pc), 2), np.nan)
            front = pc[:, 2] > 1e-3
            pred[front] = self.cam.project(pc[front])
            pairs = match(feats.descriptors, kf.features.descriptors, p.ratio, p.max_hamming,
                          feats.uv, pred, p.guided_radius_px)
            if len(pairs) >= 2 * p.min_inliers:
                return pairs
        return match(feats.descriptors, kf.features.descriptors, p.ratio, p.max_hamming)

    def _pnp(self, kf: _Keyframe, feats: Features, pairs: np.ndarray):
        """RANSAC PnP (SQPnP on the inliers): (T_keyframe_camera, inlier indices into ``pairs``) or None.

        The minimal-set RANSAC needs no starting pose; the prediction serves the matching and the
        fallback instead.
        """
        p = self.params
        if len(pairs) < max(p.min_inliers, 6):
            return None
        obj = kf.points[pairs[:, 1]]
        img = feats.uv[pairs[:, 0]]
        cv2.setRNGSeed(p.seed)
        ok, rvec, tvec, inl = cv2.solvePnPRansac(obj, img, self.cam.K, None,
                                                 iterationsCount=p.pnp_iterations,
                                                 reprojectionError=p.pnp_reprojection_px,
                                                 confidence=p.pnp_confidence, flags=cv2.SOLVEPNP_SQPNP)
        if not ok or inl is None or len(inl) < p.min_inliers:
            return None
        inl = inl.reshape(-1)
        T_cam_kf = se3.make_T(cv2.Rodrigues(rvec)[0], tvec.reshape(3))
        if not se3.is_rigid(T_cam_kf, atol=1e-5):
            return None
        return se3.inv(T_cam_kf), inl

    def _refine(self, T_kf_pnp, kf: _Keyframe, feats: Features, inlier_pairs: np.ndarray, points_cam, rgb, depth):
        p = self.params
        X = kf.points[inlier_pairs[:, 1]]
        uv = feats.uv[inlier_pairs[:, 0]]
        if p.refinement == "pnp-lm":
            T_cam_kf = se3.inv(T_kf_pnp)
            rvec = cv2.Rodrigues(T_cam_kf[:3, :3])[0]
            tvec = T_cam_kf[:3, 3].reshape(3, 1).copy()
            rvec, tvec = cv2.solvePnPRefineLM(X, uv, self.cam.K, None, rvec, tvec)
            T = se3.inv(se3.make_T(cv2.Rodrigues(rvec)[0], tvec.reshape(3)))
            # the information of the refined pose (no further update), plus the depth overlap
            _, terms = _gauss_newton(T, self.cam, p, X_kf=X, uv=uv, iterations=0)
            terms.overlap = self._overlap(T, kf, points_cam)
            return T, terms
        if p.refinement == "none":
            _, terms = _gauss_newton(T_kf_pnp, self.cam, p, X_kf=X, uv=uv, iterations=0)
            terms.overlap = self._overlap(T_kf_pnp, kf, points_cam)
            return T_kf_pnp, terms
        if p.refinement == "o3d-rgbd":
            T = self._open3d_odometry(rgb, depth, kf, T_kf_pnp)
            T = T_kf_pnp if T is None else T
            _, terms = _gauss_newton(T, self.cam, p, points_cam=points_cam, dmap=kf.dmap, iterations=0)
            return T, terms
        if p.refinement == "o3d-icp":
            reg = o3d.pipelines.registration
            src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points_cam))
            res = reg.registration_icp(src, kf.cloud(), p.dense_max_distance, T_kf_pnp,
                                       reg.TransformationEstimationPointToPlane(),
                                       reg.ICPConvergenceCriteria(1e-6, 1e-6, p.dense_iterations))
            T = np.asarray(res.transformation).copy()
            _, terms = _gauss_newton(T, self.cam, p, points_cam=points_cam, dmap=kf.dmap, iterations=0)
            return T, terms
        use_px = p.refinement == "joint"
        return _gauss_newton(T_kf_pnp, self.cam, p, points_cam=points_cam, dmap=kf.dmap,
                             X_kf=X if use_px else None, uv=uv if use_px else None, iterations=p.dense_iterations)

    def _overlap(self, T_kf_cam, kf: _Keyframe, points_cam) -> float:
        if points_cam is None or len(points_cam) == 0:
            return 0.0
        return _geometric_terms(T_kf_cam, points_cam, kf.dmap, self.cam, self.params.dense_max_distance,
                                self.params.depth_sigma_floor)[2]

    def _open3d_odometry(self, rgb, depth, kf: _Keyframe, T_kf_init) -> np.ndarray | None:
        """Open3D's hybrid RGB-D odometry of the frame against the keyframe (None: it failed)."""
        p = self.params
        odo = o3d.pipelines.odometry
        option = odo.OdometryOption(iteration_number_per_pyramid_level=o3d.utility.IntVector(list(p.fallback_iterations)),
                                    depth_diff_max=p.fallback_depth_diff, depth_min=p.min_depth, depth_max=p.max_depth)
        cam = self.cam.scaled(p.fallback_scale) if p.fallback_scale != 1.0 else self.cam
        ok, T, _ = odo.compute_rgbd_odometry(_o3d_rgbd(rgb, depth, p), kf.rgbd(p), cam.to_open3d(),
                                             T_kf_init, odo.RGBDOdometryJacobianFromHybridTerm(), option)
        T = np.asarray(T, dtype=np.float64)
        return T.copy() if ok and se3.is_rigid(T, atol=1e-5) else None

    def _fallback(self, rgb, depth, kf: _Keyframe, T_kf_guess, points_cam):
        """Open3D's RGB-D odometry from the prediction, then the point-to-plane Gauss-Newton from
        its answer and from the prediction itself; the one that explains more of the depth wins.
        Returns (T, terms) or the reason it failed.

        Open3D's answer moves by millimetres with its starting pose, it reports failure from starts
        a degree off, and on a textureless image it can land centimetres off (measured on ICL-NUIM
        and the synthetic room of the tests): hence the second start and the check on the result,
        enough of the depth agreeing with the keyframe with a small residual.
        """
        p = self.params
        if points_cam is None or len(points_cam) < 100:
            return "rgbd fallback: too little valid depth"
        T_o3d = self._open3d_odometry(rgb, depth, kf, T_kf_guess)
        starts = [T_kf_guess] if T_o3d is None else [T_o3d, T_kf_guess]
        prior = np.r_[[np.radians(p.fallback_prior_deg) ** -2] * 3, [p.fallback_prior_m ** -2] * 3]
        best = None
        for T0 in starts:
            T, terms = _gauss_newton(T0, self.cam, p, points_cam=points_cam, dmap=kf.dmap,
                                     iterations=p.fallback_icp_iterations, prior=prior, first_gate=p.fallback_first_gate)
            if best is None or (terms.overlap, -terms.rmse_geo) > (best[1].overlap, -best[1].rmse_geo):
                best = (T, terms)
        T, terms = best
        what = "rgbd fallback" + ("" if T_o3d is not None else " (Open3D's odometry failed; ICP from the prediction)")
        if terms.overlap < p.fallback_min_overlap:
            return f"{what}: only {terms.overlap:.2f} of the depth agrees with the keyframe"
        if not terms.rmse_geo <= p.fallback_max_rmse:
            return f"{what}: point-to-plane RMS {terms.rmse_geo:.4f} m above {p.fallback_max_rmse} m"
        return T, terms

    def _relocalize(self, depth, T_world_guess):
        """PSO->ICP of the depth cloud against the caller's map from the last pose (or the prior).

        The map is first cropped to ``reloc_radius`` around the guessed camera position (a big map
        holds many look-alike walls, and the swarm's translation box is centred on the clouds'
        centroids). ``reloc_attempts`` swarms with different seeds each end in a fine ICP
        (``reloc_voxel``); the best fine fitness must reach ``reloc_min_fitness``: in a room of
        planes, a pose 90 degrees off still fits floor and ceiling, so the bar is high (measured:
        right answers 0.90-1.00, wrong ones up to 0.71 on the synthetic room of the tests).
        Returns (T_world_camera, information, rmse, fitness) or the reason it failed.
        """
        p = self.params
        target = self._map_source() if self._map_source is not None else self._map
        if target is None or len(target) < 10:
            return "relocalization: no map"
        target = np.asarray(target, dtype=np.float64)
        if p.reloc_radius > 0:
            near = np.einsum("ij,ij->i", target - T_world_guess[:3, 3], target - T_world_guess[:3, 3]) <= p.reloc_radius**2
            target = target[near]
            if len(target) < 100:
                return f"relocalization: fewer than 100 map points within {p.reloc_radius} m of the last pose"
        source = _points(depth, self.cam, p.reloc_stride, p.min_depth, p.max_depth)
        if len(source) < 50:
            return "relocalization: too little valid depth"
        params = RegistrationParams(rotation_bound=p.reloc_rotation_bound, translation_bound=p.reloc_translation_bound)
        fine = RegistrationParams(icp_voxel=p.reloc_voxel / diagonal(target), icp_iterations=30,
                                  icp_max_correspondence=2.0)
        best = None
        for attempt in range(p.reloc_attempts):
            try:
                res = register("pso-icp", source, target, params, T_init=T_world_guess, seed=p.seed + attempt)
                if not res.converged:
                    continue
                # the verdict comes from a fine ICP from the swarm's answer: the swarm's own ICP
                # runs at 1/50 of the map's diagonal, where a wall fits many walls
                res = register("icp", source, target, fine, T_init=res.T_target_source)
            except FlockmapError:
                continue
            if best is None or res.fitness > best.fitness:
                best = res
            if best.fitness >= 0.97:
                break
        if best is None:
            return "relocalization: PSO->ICP failed"
        if best.fitness < p.reloc_min_fitness:
            return (f"relocalization: fine ICP fitness {best.fitness:.2f} below {p.reloc_min_fitness:.2f} "
                    f"(within {2 * p.reloc_voxel:.3f} m)")
        res = best
        info = res.information / p.information_scale
        rmse = max(res.inlier_rmse, 1e-4)
        return res.T_target_source, 0.5 * (info + info.T) / rmse**2, res.inlier_rmse, res.fitness

    def _needs_keyframe(self, T_kf_cam: np.ndarray, inliers: int | None, overlap: float) -> bool:
        """``inliers`` None: off the feature path, where a new keyframe would not bring features."""
        p = self.params
        few = inliers is not None and inliers < p.kf_min_inliers
        return bool(few or overlap < p.kf_min_overlap
                    or np.linalg.norm(T_kf_cam[:3, 3]) > p.kf_max_translation
                    or np.degrees(se3.rotation_angle(T_kf_cam[:3, :3])) > p.kf_max_rotation_deg)


def _ms(t0: float) -> float:
    return 1000.0 * (time.perf_counter() - t0)
