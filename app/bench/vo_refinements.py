"""The refinements of the visual odometry's PnP pose that ``flockmap bench rgbd --refinements`` compares.

The library (:class:`flockmap.registration.visual_odometry.RgbdOdometry`) has one built in, the
joint Gauss-Newton over reprojection and point-to-plane residuals
(:func:`flockmap.registration.vo_refine.joint_refinement`, ``"joint"``); the benchmark injects
the others to measure what each term buys:

* ``"icp"``: the point-to-plane Gauss-Newton alone (the same solver without the pixels);
* ``"pnp-lm"``: ``cv2.solvePnPRefineLM`` on the PnP inliers;
* ``"none"``: the RANSAC PnP pose as it is;
* ``"o3d-rgbd"``: Open3D's hybrid RGB-D odometry (the fallback's) from the PnP pose;
* ``"o3d-icp"``: Open3D's point-to-plane ICP of the depth points against the keyframe's
  vertex/normal maps, from the PnP pose.

Each returns the pose and the Gauss-Newton terms at it (no further update), so the information
and the overlap that decide keyframes are measured the same way for all.
"""

from __future__ import annotations

import cv2
import numpy as np
import open3d as o3d

from flockmap.geometry import se3
from flockmap.registration.vo_fallback import open3d_odometry
from flockmap.registration.vo_keyframe import Keyframe
from flockmap.registration.vo_params import VisualOdometryError
from flockmap.registration.vo_refine import (Refinement, RefinementProblem, Terms, gauss_newton, geometric_terms,
                                             joint_refinement)

REFINEMENTS = ("joint", "icp", "pnp-lm", "none", "o3d-rgbd", "o3d-icp")


def refinement(name: str) -> Refinement:
    """The refinement strategy of a benchmark name; a fresh one per call (``o3d-icp`` caches per keyframe)."""
    if name == "o3d-icp":
        return Open3dIcpRefinement()
    if name not in _STATELESS:
        raise VisualOdometryError(f"unknown refinement {name!r} (choose {', '.join(REFINEMENTS)})")
    return _STATELESS[name]


def icp_refinement(pr: RefinementProblem) -> tuple[np.ndarray, Terms]:
    """The point-to-plane Gauss-Newton alone, ``dense_iterations`` steps from the PnP pose."""
    return gauss_newton(pr.T_kf_pnp, pr.cam, pr.params, points_cam=pr.points_cam, dmap=pr.keyframe.dmap,
                        iterations=pr.params.dense_iterations)


def pnp_lm_refinement(pr: RefinementProblem) -> tuple[np.ndarray, Terms]:
    """OpenCV's Levenberg-Marquardt on the PnP inliers' reprojection errors."""
    T_cam_kf = se3.inv(pr.T_kf_pnp)
    rvec = se3.so3_log(T_cam_kf[:3, :3]).reshape(3, 1)
    tvec = T_cam_kf[:3, 3].reshape(3, 1).copy()
    rvec, tvec = cv2.solvePnPRefineLM(pr.X_kf, pr.uv, pr.cam.K, None, rvec, tvec)
    T = se3.inv(se3.make_T(se3.so3_exp(rvec.reshape(3)), tvec.reshape(3)))
    return T, _pixel_terms(pr, T)


def no_refinement(pr: RefinementProblem) -> tuple[np.ndarray, Terms]:
    """The RANSAC PnP pose as it is."""
    return pr.T_kf_pnp, _pixel_terms(pr, pr.T_kf_pnp)


def open3d_rgbd_refinement(pr: RefinementProblem) -> tuple[np.ndarray, Terms]:
    """Open3D's hybrid RGB-D odometry from the PnP pose (the PnP pose where it fails)."""
    T = open3d_odometry(pr.rgb, pr.depth, pr.keyframe, pr.T_kf_pnp, pr.cam, pr.params)
    T = pr.T_kf_pnp if T is None else T
    return T, _depth_terms(pr, T)


class Open3dIcpRefinement:
    """Open3D's point-to-plane ICP from the PnP pose, against the keyframe's cloud (its vertex and
    normal maps at twice their stride), built once per keyframe."""

    def __init__(self) -> None:
        self._keyframe: Keyframe | None = None
        self._cloud = None

    def __call__(self, pr: RefinementProblem) -> tuple[np.ndarray, Terms]:
        p = pr.params
        reg = o3d.pipelines.registration
        src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pr.points_cam))
        res = reg.registration_icp(src, self._keyframe_cloud(pr.keyframe), p.dense_max_distance, pr.T_kf_pnp,
                                   reg.TransformationEstimationPointToPlane(),
                                   reg.ICPConvergenceCriteria(1e-6, 1e-6, p.dense_iterations))
        T = np.asarray(res.transformation).copy()
        return T, _depth_terms(pr, T)

    def _keyframe_cloud(self, kf: Keyframe):
        if kf is not self._keyframe:
            ok = kf.dmap.valid[::2, ::2]
            cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(kf.dmap.vertices[::2, ::2][ok]))
            cloud.normals = o3d.utility.Vector3dVector(kf.dmap.normals[::2, ::2][ok])
            self._keyframe, self._cloud = kf, cloud
        return self._cloud


_STATELESS: dict[str, Refinement] = {"joint": joint_refinement, "icp": icp_refinement, "pnp-lm": pnp_lm_refinement,
                                     "none": no_refinement, "o3d-rgbd": open3d_rgbd_refinement}


def _pixel_terms(pr: RefinementProblem, T: np.ndarray) -> Terms:
    """The reprojection terms at ``T``, with the overlap of the depth with the keyframe."""
    _, terms = gauss_newton(T, pr.cam, pr.params, X_kf=pr.X_kf, uv=pr.uv, iterations=0)
    terms.overlap = _overlap(pr, T)
    return terms


def _depth_terms(pr: RefinementProblem, T: np.ndarray) -> Terms:
    """The point-to-plane terms at ``T``."""
    _, terms = gauss_newton(T, pr.cam, pr.params, points_cam=pr.points_cam, dmap=pr.keyframe.dmap, iterations=0)
    return terms


def _overlap(pr: RefinementProblem, T_kf_cam: np.ndarray) -> float:
    if pr.points_cam is None or len(pr.points_cam) == 0:
        return 0.0
    return geometric_terms(T_kf_cam, pr.points_cam, pr.keyframe.dmap, pr.cam, pr.params.dense_max_distance,
                           pr.params.depth_sigma_floor)[2]
