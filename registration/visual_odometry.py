"""RGB-D visual odometry: ORB features, 3D-2D PnP against a keyframe, a dense depth refinement.

One call per frame::

    vo = RgbdOdometry(VoParams(), intrinsics)   # VoParams: flockmap.registration.vo_params
    res = vo.track(rgb, depth_m, timestamp, T_world_camera_prior=None)   # -> VoResult

Per frame:

1. ORB keypoints and descriptors on the grey image (``nfeatures``, ``fast_threshold``; optionally
   bucketed on a grid), see :mod:`flockmap.registration.orb_features`.
2. Matching against the current **keyframe** (not the previous frame): Hamming distance with
   Lowe's ratio test, guided by the predicted pose when ``guided_radius_px > 0`` (the keyframe's
   3-D points projected with the prediction: the caller's ``T_world_camera_prior``, e.g. an EKF
   with IMU, else the constant-velocity model).
3. RANSAC PnP (SQPnP, :func:`flockmap.registration.pnp.pnp_ransac`) on the keyframe's 3-D points
   (from its depth; keypoints on depth edges get none) and the current pixels.
4. Refinement from the PnP pose, the injected ``refinement`` strategy
   (:class:`flockmap.registration.vo_refine.Refinement`); the library's one,
   :func:`~flockmap.registration.vo_refine.joint_refinement`, is a Gauss-Newton over the PnP
   inliers' reprojection errors *and* projective point-to-plane residuals of the current depth
   against the keyframe's vertex/normal maps (KinectFusion-style association), each whitened by
   its robust scale. The alternatives measured against it (``flockmap bench rgbd
   --refinements``) live beside the benchmark, in :mod:`flockmap.bench.vo_refinements`.
5. With too few matches or PnP inliers (``min_inliers``): the RGB-D fallback
   (:mod:`flockmap.registration.vo_fallback`), Open3D's ``compute_rgbd_odometry`` (hybrid
   Jacobian, on images resized by ``fallback_scale``) from the prediction, polished by the
   point-to-plane Gauss-Newton; the polish also runs from the prediction itself and the start
   that explains more of the depth wins (``"rgbd-fallback"``). When that fails too (too little
   of the depth agrees with the keyframe) and the caller gave a map
   (:meth:`RgbdOdometry.set_relocalization_map`), PSO->ICP of the depth cloud against it, the
   last pose joining the swarm, verified by a fine ICP (``"relocalized"``,
   :mod:`flockmap.registration.vo_relocalize`). Otherwise ``"lost"``: the prior (or the last
   pose) comes back with a zero information matrix, never a guess dressed up as a measurement;
   after ``restart_after_lost`` lost frames in a row a new keyframe at that pose starts tracking
   again.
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

from flockmap.errors import FlockmapError
from flockmap.geometry import se3
from flockmap.geometry.camera import CameraIntrinsics
from flockmap.registration.depth_maps import depth_points
from flockmap.registration.orb_features import Features, OrbDetector, match
from flockmap.registration.pnp import pnp_ransac
from flockmap.registration.vo_fallback import rgbd_fallback
from flockmap.registration.vo_keyframe import Keyframe, make_keyframe
from flockmap.registration.vo_params import VisualOdometryError, VoParams
from flockmap.registration.vo_refine import Refinement, RefinementProblem, joint_refinement
from flockmap.registration.vo_relocalize import relocalize

METHODS = ("init", "orb-pnp", "rgbd-fallback", "relocalized", "lost")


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


class RgbdOdometry:
    """Keyframe-based RGB-D visual odometry; see the module docstring.

    ``refinement`` refines the RANSAC PnP pose (default: the joint reprojection + point-to-plane
    Gauss-Newton); a benchmark injects its alternatives here.
    """

    def __init__(self, params: VoParams, intrinsics: CameraIntrinsics, refinement: Refinement = joint_refinement):
        self.params = params
        self.cam = intrinsics
        self.refinement = refinement
        self._detector = OrbDetector(params.nfeatures, params.fast_threshold, params.orb_scale_factor,
                                     params.orb_levels, params.grid)
        self._keyframe: Keyframe | None = None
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
            return self._result(T.copy(), np.eye(4), kf.id, kf.id, "init", np.zeros((6, 6)), overlap=1.0, rmse=0.0,
                                timestamp=timestamp, reasons=[], timings=timings, t_start=t_start)

        kf = self._keyframe
        T_world_guess = self._predict(timestamp, T_world_camera_prior)
        T_kf_guess = se3.relative(kf.T_world_keyframe, T_world_guess)
        # the refinement, the overlap with the keyframe and the fallback use the depth points
        points_cam = depth_points(depth, self.cam, p.dense_stride, p.min_depth, p.max_depth)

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
            T_kf_cam, terms = self.refinement(RefinementProblem(
                T_kf_pnp, kf.points[pairs[inl, 1]], feats.uv[pairs[inl, 0]], points_cam, kf, rgb, depth, self.cam, p))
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
            fb = rgbd_fallback(rgb, depth, kf, T_kf_guess, points_cam, self.cam, p)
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
            new_id = None
            if self._needs_keyframe(T_kf_cam, inliers if method == "orb-pnp" else None, terms.overlap):
                new_id = self._make_keyframe(T_world, feats, rgb, depth).id
            self._remember(T_world, timestamp)
            return self._result(T_world, T_kf_cam, kf.id, new_id, method, info, inliers=inliers, matches=len(pairs),
                                overlap=terms.overlap, rmse=rmse, timestamp=timestamp, reasons=reasons,
                                timings=timings, t_start=t_start)

        # ---- relocalization, then lost
        t0 = time.perf_counter()
        reloc = relocalize(depth, T_world_guess, self._map_source() if self._map_source is not None else self._map,
                           self.cam, p)
        timings["relocalize"] = _ms(t0)
        if not isinstance(reloc, str):
            T_world, info, rmse, fitness = reloc
            self._lost = 0
            new_kf = self._make_keyframe(T_world, feats, rgb, depth)
            self._remember(T_world, timestamp)
            self._T_before = None  # the motion across a relocalization is unknown
            return self._result(T_world, np.eye(4), new_kf.id, new_kf.id, "relocalized", info, matches=len(pairs),
                                overlap=fitness, rmse=rmse, timestamp=timestamp, reasons=reasons, timings=timings,
                                t_start=t_start)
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
        return self._result(T_keep, se3.relative(kf.T_world_keyframe, T_keep), kf.id, new_id, "lost", np.zeros((6, 6)),
                            matches=len(pairs), overlap=0.0, rmse=float("inf"), timestamp=timestamp, reasons=reasons,
                            timings=timings, t_start=t_start)

    # ---------------------------------------------------------------- steps

    @staticmethod
    def _result(T_world_camera: np.ndarray, T_keyframe_camera: np.ndarray, keyframe_id: int, new_keyframe_id: int | None,
                method: str, information: np.ndarray, *, overlap: float, rmse: float, timestamp: float,
                reasons: list[str], timings: dict[str, float], t_start: float, inliers: int = 0,
                matches: int = 0) -> VoResult:
        """The frame's :class:`VoResult` (the one place it is built); stamps the total time."""
        timings["total"] = _ms(t_start)
        return VoResult(T_world_camera=T_world_camera, T_keyframe_camera=T_keyframe_camera, keyframe_id=keyframe_id,
                        new_keyframe=new_keyframe_id is not None, new_keyframe_id=new_keyframe_id, method=method,
                        information=information, inliers=inliers, matches=matches, overlap=overlap, rmse=rmse,
                        timestamp=float(timestamp), reason="; ".join(reasons), timings_ms=timings)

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

    def _make_keyframe(self, T_world: np.ndarray, feats: Features, rgb: np.ndarray, depth: np.ndarray) -> Keyframe:
        kf = make_keyframe(self._next_id, T_world, feats, rgb, depth, self.cam, self.params)
        self._next_id += 1
        self._keyframe = kf
        return kf

    def _match(self, feats: Features, kf: Keyframe, T_kf_guess: np.ndarray) -> np.ndarray:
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

    def _pnp(self, kf: Keyframe, feats: Features, pairs: np.ndarray):
        """RANSAC PnP of the keyframe's points onto the current pixels: (T_keyframe_camera, inlier
        indices into ``pairs``) or None.

        The minimal-set RANSAC needs no starting pose; the prediction serves the matching and the
        fallback instead.
        """
        p = self.params
        return pnp_ransac(kf.points[pairs[:, 1]], feats.uv[pairs[:, 0]], self.cam.K, p.pnp_reprojection_px,
                          p.pnp_iterations, p.pnp_confidence, min_inliers=p.min_inliers, seed=p.seed)

    def _needs_keyframe(self, T_kf_cam: np.ndarray, inliers: int | None, overlap: float) -> bool:
        """``inliers`` None: off the feature path, where a new keyframe would not bring features."""
        p = self.params
        few = inliers is not None and inliers < p.kf_min_inliers
        return bool(few or overlap < p.kf_min_overlap
                    or np.linalg.norm(T_kf_cam[:3, 3]) > p.kf_max_translation
                    or np.degrees(se3.rotation_angle(T_kf_cam[:3, :3])) > p.kf_max_rotation_deg)


def _ms(t0: float) -> float:
    return 1000.0 * (time.perf_counter() - t0)
