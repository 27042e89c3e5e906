"""The RGB-D back end: ORB place recognition over keyframes, PnP + ICP verification, one pose graph.

The visual odometry decides the keyframes; each joins the shared keyframe graph
(:mod:`flockmap.mapping.keyframe_graph`) with its depth cloud (camera frame, downsampled) and its place
descriptor: the ORB keypoints and descriptors of its colour image with the 3-D point under each.

Place recognition is keyframe descriptor matching: the new keyframe's descriptors are matched
(Hamming, ratio test) against every keyframe at least ``min_separation`` older; the ``top_k``
with the most matches (at least ``min_matches``) are verified in order of that count:

1. PnP RANSAC of the candidate's 3-D points onto the new keyframe's pixels gives
   ``T_candidate_current`` (at least ``min_inliers`` inliers and ``min_inlier_ratio`` of the
   matches);
2. a point-to-plane ICP of the two depth clouds refines it (Open3D, via ``flockmap.registration.registrars``);
3. a geometric check at ``verify_distance`` (fitness and RMSE), and a bound on how far the loop
   would move the current estimate (``max_correction_m`` plus ``correction_per_m`` per metre
   travelled since the candidate, and ``max_correction_deg``).

Steps 1-2 (and finding candidates) are this module's; step 3 and what follows is the path every
back end shares (:meth:`flockmap.mapping.keyframe_graph.KeyframeGraph._search_loops`, the rules of
:mod:`flockmap.mapping.loop_acceptance`). An accepted loop becomes a robust edge (the shared
``loop_kernel``) with the ICP's information scaled by ``info_scale / rmse^2``, and the graph is
optimised at once. Rejected candidates are counted.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from flockmap.mapping.errors import MappingError
from flockmap.mapping.keyframe_graph import Keyframe, KeyframeGraph
from flockmap.mapping.loop_acceptance import LoopCriteria, LoopMeasurement, geometric_check
from flockmap.geometry.camera import CameraIntrinsics
from flockmap.errors import FlockmapError
from flockmap.registration.orb_features import Features, OrbDetector, match
from flockmap.registration.pnp import pnp_ransac
from flockmap.registration.registrars import RegistrationParams, diagonal, register
from flockmap.registration.voxel import downsample
from flockmap.ranges import Byte, Count, Fraction, NonNegative, NonNegativeInt, Positive, PositiveFraction


@dataclass(frozen=True)
class RgbdBackendParams:
    keyframe_voxel: Positive = 0.02  # m, the stored depth cloud of a keyframe
    keyframe_max_depth: Positive = 4.0  # m, depth beyond this is not stored
    odom_sigma_trans_per_m: NonNegative = 0.01  # odometry edges: sigma grows with sqrt(distance) ...
    odom_sigma_rot_deg_per_m: NonNegative = 0.3
    odom_sigma_trans_floor: Positive = 0.002  # ... from these floors (m, deg)
    odom_sigma_rot_floor_deg: Positive = 0.1
    nfeatures: Count = 1000  # ORB keypoints of a keyframe's place descriptor
    fast_threshold: Byte = 20
    ratio: PositiveFraction = 0.75  # Lowe's ratio test of place matching
    min_separation: Count = 10  # keyframes between a loop's ends
    top_k: Count = 3  # candidates verified per keyframe, most matches first
    min_matches: Count = 40  # descriptor matches for a keyframe to be a candidate
    pnp_reprojection_px: Positive = 3.0
    min_inliers: Count = 30
    min_inlier_ratio: Fraction = 0.25
    icp_distance: Positive = 0.05  # m, correspondence distance of the refining ICP
    verify_distance: Positive = 0.02  # m, the geometric check: points within this distance ...
    min_fitness: PositiveFraction = 0.5  # ... must be this fraction of the keyframe's depth cloud ...
    max_rmse: Positive = 0.012  # ... at this RMS distance (m) at most
    max_correction_m: NonNegative = 0.3  # a loop may move the estimate this far ...
    correction_per_m: NonNegative = 0.05  # ... plus this per metre travelled since the candidate
    max_correction_deg: NonNegative = 10.0
    info_scale: Positive = 0.1  # multiplies the loop edges' information
    rmse_floor: Positive = 0.003  # m, the smallest residual sigma the information is scaled by
    loop_kernel: str | None = "cauchy"
    loop_kernel_scale: Positive = 3.0
    cooldown: NonNegativeInt = 2  # keyframes without loop search after an accepted loop
    map_rebuild_distance: Positive = 0.02  # m: the TSDF is re-integrated when a keyframe moved this far
    min_cloud_points: Count = 100  # a keyframe with a smaller depth cloud takes no part in loops

    def __post_init__(self) -> None:
        positive = ("keyframe_voxel", "keyframe_max_depth", "icp_distance", "verify_distance", "max_rmse",
                    "info_scale", "rmse_floor", "loop_kernel_scale", "map_rebuild_distance",
                    "odom_sigma_trans_floor", "odom_sigma_rot_floor_deg")
        bad = [k for k in positive if not getattr(self, k) > 0]
        if bad:
            raise MappingError(f"rgbd back end: {', '.join(bad)} must be > 0")
        if self.min_separation < 1 or self.top_k < 1 or self.min_inliers < 4 or self.cooldown < 0:
            raise MappingError("rgbd back end: need min_separation >= 1, top_k >= 1, min_inliers >= 4, cooldown >= 0")
        if not (0 < self.ratio <= 1 and 0 < self.min_fitness <= 1 and 0 <= self.min_inlier_ratio <= 1):
            raise MappingError("rgbd back end: ratio, min_fitness and min_inlier_ratio are fractions in (0, 1]")
        if self.loop_kernel not in ("cauchy", "huber", None):
            raise MappingError(f"rgbd back end: loop_kernel must be cauchy, huber or null, got {self.loop_kernel!r}")


@dataclass(frozen=True)
class RgbdPlace:
    features: Features
    points_camera: np.ndarray  # Nx3, the 3-D point under each keypoint (NaN where depth is invalid)


class RgbdLoopBackend(KeyframeGraph):
    LOOP_NAME = "rgbd loop"

    def __init__(self, params: RgbdBackendParams, intrinsics: CameraIntrinsics):
        super().__init__(params)
        self.cam = intrinsics
        self._detector = OrbDetector(params.nfeatures, params.fast_threshold)
        self.loop_criteria = LoopCriteria(
            verify_distance=params.verify_distance, min_fitness=params.min_fitness, max_rmse=params.max_rmse,
            max_correction_m=params.max_correction_m, correction_per_m=params.correction_per_m,
            max_correction_deg=params.max_correction_deg, correction_deg_per_m=0.0,
            info_scale=params.info_scale, rmse_floor=params.rmse_floor, cooldown=params.cooldown)

    def place(self, rgb: np.ndarray, depth_m: np.ndarray) -> RgbdPlace:
        """The place descriptor of an RGB-D image: ORB features with the 3-D point under each."""
        feats = self._detector.detect(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY))
        pts = np.full((len(feats), 3), np.nan)
        if len(feats):
            u = np.clip(np.round(feats.uv[:, 0]).astype(int), 0, self.cam.width - 1)
            v = np.clip(np.round(feats.uv[:, 1]).astype(int), 0, self.cam.height - 1)
            z = depth_m[v, u].astype(np.float64)
            ok = np.isfinite(z) & (z > 0) & (z <= self.params.keyframe_max_depth)
            pts[ok] = np.column_stack(((feats.uv[ok, 0] - self.cam.cx) * z[ok] / self.cam.fx,
                                       (feats.uv[ok, 1] - self.cam.cy) * z[ok] / self.cam.fy, z[ok]))
        return RgbdPlace(feats, pts)

    def add_keyframe(self, frame_index: int, T_world_camera: np.ndarray, rgb: np.ndarray, depth_m: np.ndarray,
                     measured: bool = True) -> bool:
        """Add a keyframe (the odometry's pose), search and verify loops for it; True when one was accepted.

        ``measured=False``: the odometry guessed this pose (it was lost), so its edge is loose."""
        cloud, _ = self.cam.backproject(depth_m, stride=2, max_depth=self.params.keyframe_max_depth)
        pts = downsample(cloud, self.params.keyframe_voxel).astype(np.float32) if len(cloud) else cloud.astype(np.float32)
        kf = self._add_keyframe_node(frame_index, T_world_camera, pts, self.place(rgb, depth_m), measured)
        if len(kf.points) < self.params.min_cloud_points:
            return False  # no depth to verify a loop with (nor does it count towards the cooldown)
        return self._search_loops(kf)

    # -- loops: what is RGB-D's own (the acceptance path is KeyframeGraph._search_loops) --------

    def _loop_candidates(self, kf: Keyframe) -> list[tuple[int, np.ndarray]]:
        """(candidate key, its matches with ``kf``) for the ``top_k`` keyframes with the most matches."""
        p = self.params
        q = kf.place.features.descriptors
        scored = []
        for c in self.keyframes[: max(0, kf.key - p.min_separation + 1)]:
            if len(c.points) < p.min_cloud_points:
                continue
            m = match(q, c.place.features.descriptors, ratio=p.ratio)
            if len(m) >= p.min_matches:
                scored.append((len(m), c.key, m))
        scored.sort(key=lambda s: -s[0])
        return [(key, m) for _, key, m in scored[: p.top_k]]

    def _pnp(self, kf: Keyframe, cand: Keyframe, pairs: np.ndarray) -> np.ndarray | None:
        """T_candidate_current from the candidate's 3-D points and the current pixels, or None."""
        p = self.params
        obj = cand.place.points_camera[pairs[:, 1]]
        ok = np.all(np.isfinite(obj), axis=1)
        if ok.sum() < p.min_inliers:
            return None
        img = kf.place.features.uv[pairs[ok, 0]]
        pnp = pnp_ransac(obj[ok], img, self.cam.K, p.pnp_reprojection_px, iterations=200, confidence=0.999,
                         min_inliers=p.min_inliers, seed=0)
        if pnp is None or len(pnp[1]) < p.min_inlier_ratio * len(pairs):
            return None
        return pnp[0]

    def _register_loop(self, kf: Keyframe, cand_key: int, pairs: np.ndarray) -> LoopMeasurement | str:
        """PnP of the matches, refined by a point-to-plane ICP of the two depth clouds; or why not."""
        p = self.params
        cand = self.keyframes[cand_key]
        T_init = self._pnp(kf, cand, pairs)
        if T_init is None:
            return "PnP failed"
        source, target = kf.points.astype(np.float64), cand.points.astype(np.float64)
        diag = max(diagonal(target), 1e-6)  # registrars' lengths are fractions of it
        icp = RegistrationParams(icp_voxel=p.keyframe_voxel / diag, icp_iterations=30,
                                 icp_max_correspondence=p.icp_distance / p.keyframe_voxel)
        try:
            res = register("icp", source, target, icp, T_init=T_init)
        except FlockmapError as exc:  # a degenerate cloud: this candidate cannot be verified
            return str(exc)
        check = geometric_check(source, target, res.T_target_source, self.loop_criteria.verify_distance)
        return LoopMeasurement(res.T_target_source, res.information, res.converged, check.fitness,
                               check.inlier_rmse, note=f"{len(pairs)} matches")
