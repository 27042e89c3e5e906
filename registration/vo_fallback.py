"""The visual odometry's RGB-D fallback, for frames the feature path cannot track.

Open3D's ``compute_rgbd_odometry`` (hybrid Jacobian, on images resized by ``fallback_scale``)
from the prediction, then the point-to-plane Gauss-Newton of
:mod:`flockmap.registration.vo_refine` from its answer and from the prediction itself; the start
that explains more of the depth wins, and it must explain enough of it with a small residual.
"""

from __future__ import annotations

import numpy as np
import open3d as o3d

from flockmap.geometry import se3
from flockmap.geometry.camera import CameraIntrinsics
from flockmap.registration.vo_keyframe import Keyframe, open3d_rgbd
from flockmap.registration.vo_params import VoParams
from flockmap.registration.vo_refine import Terms, gauss_newton


def open3d_odometry(rgb, depth, kf: Keyframe, T_kf_init: np.ndarray, cam: CameraIntrinsics,
                    params: VoParams) -> np.ndarray | None:
    """Open3D's hybrid RGB-D odometry of the frame against the keyframe: T_keyframe_camera (None: it failed)."""
    p = params
    odo = o3d.pipelines.odometry
    option = odo.OdometryOption(iteration_number_per_pyramid_level=o3d.utility.IntVector(list(p.fallback_iterations)),
                                depth_diff_max=p.fallback_depth_diff, depth_min=p.min_depth, depth_max=p.max_depth)
    cam = cam.scaled(p.fallback_scale) if p.fallback_scale != 1.0 else cam
    ok, T, _ = odo.compute_rgbd_odometry(open3d_rgbd(rgb, depth, p), kf.rgbd(p), cam.to_open3d(),
                                         T_kf_init, odo.RGBDOdometryJacobianFromHybridTerm(), option)
    T = np.asarray(T, dtype=np.float64)
    return T.copy() if ok and se3.is_rigid(T, atol=1e-5) else None


def rgbd_fallback(rgb, depth, kf: Keyframe, T_kf_guess: np.ndarray, points_cam: np.ndarray | None,
                  cam: CameraIntrinsics, params: VoParams) -> tuple[np.ndarray, Terms] | str:
    """Open3D's RGB-D odometry from the prediction, then the point-to-plane Gauss-Newton from
    its answer and from the prediction itself; the one that explains more of the depth wins.
    Returns (T_keyframe_camera, terms) or the reason it failed.

    Open3D's answer moves by millimetres with its starting pose, it reports failure from starts
    a degree off, and on a textureless image it can land centimetres off (measured on ICL-NUIM
    and the synthetic room of the tests): hence the second start and the check on the result,
    enough of the depth agreeing with the keyframe with a small residual.
    """
    p = params
    if points_cam is None or len(points_cam) < 100:
        return "rgbd fallback: too little valid depth"
    T_o3d = open3d_odometry(rgb, depth, kf, T_kf_guess, cam, p)
    starts = [T_kf_guess] if T_o3d is None else [T_o3d, T_kf_guess]
    prior = np.r_[[np.radians(p.fallback_prior_deg) ** -2] * 3, [p.fallback_prior_m ** -2] * 3]
    best = None
    for T0 in starts:
        T, terms = gauss_newton(T0, cam, p, points_cam=points_cam, dmap=kf.dmap,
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
