"""Perspective-n-point: the pose of a camera from 3-D points and their pixels, RANSAC over SQPnP."""

from __future__ import annotations

import cv2
import numpy as np

from flockmap.geometry import se3


def pnp_ransac(points_a: np.ndarray, uv_b: np.ndarray, K: np.ndarray, reprojection_px: float,
               iterations: int = 200, confidence: float = 0.999, min_inliers: int = 6,
               seed: int | None = 0) -> tuple[np.ndarray, np.ndarray] | None:
    """``T_a_b`` of camera ``b`` (intrinsics ``K``, no distortion) that sees the Nx3 points
    ``points_a`` (frame ``a``) at the Nx2 pixels ``uv_b``, and the indices of the RANSAC inliers.

    ``cv2.solvePnPRansac`` with SQPnP on the minimal sets and the inliers, at most
    ``iterations`` samples, an inlier within ``reprojection_px``. None when there are fewer than
    ``min_inliers`` points or inliers, or RANSAC fails. ``seed`` seeds OpenCV's (global) RNG
    first, so the answer does not depend on what used it before; None leaves it as it is.
    """
    if len(points_a) < min_inliers:
        return None
    if seed is not None:
        cv2.setRNGSeed(int(seed))
    ok, rvec, tvec, inliers = cv2.solvePnPRansac(np.asarray(points_a, dtype=np.float64),
                                                 np.asarray(uv_b, dtype=np.float64), K, None,
                                                 iterationsCount=int(iterations), reprojectionError=float(reprojection_px),
                                                 confidence=float(confidence), flags=cv2.SOLVEPNP_SQPNP)
    if not ok or inliers is None or len(inliers) < min_inliers:
        return None
    T_b_a = se3.make_T(se3.so3_exp(rvec.reshape(3)), tvec.reshape(3))
    if not se3.is_rigid(T_b_a, atol=1e-5):  # a non-finite answer
        return None
    return se3.inv(T_b_a), inliers.reshape(-1)
