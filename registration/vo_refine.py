"""Refinement of the visual odometry's PnP pose: a Gauss-Newton over reprojection and point-to-plane residuals.

:func:`gauss_newton` minimises, from a starting ``T_keyframe_camera``, the PnP inliers'
reprojection errors and/or the projective point-to-plane residuals of the current depth against
the keyframe's vertex/normal maps, each whitened by its robust (MAD) scale with a Huber kernel;
both Jacobians are over a RIGHT perturbation ``[rotation, translation]`` (``T @ exp(xi)``), so the
returned normal equations are the information of the measurement in gtsam's convention.

A :class:`Refinement` is the strategy :class:`~flockmap.registration.visual_odometry.RgbdOdometry`
applies to the RANSAC PnP pose: a callable of a :class:`RefinementProblem` returning the refined
pose and its :class:`Terms`. The library's one is :func:`joint_refinement` (both residual kinds);
the alternatives a benchmark measures against it live in :mod:`flockmap.bench.vo_refinements`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from flockmap.geometry import se3
from flockmap.geometry.camera import CameraIntrinsics
from flockmap.registration.depth_maps import DepthMap, associate
from flockmap.registration.vo_keyframe import Keyframe
from flockmap.registration.vo_params import VoParams


def huber(r: np.ndarray, k: float) -> np.ndarray:
    """Huber weights of residuals ``r`` at threshold ``k``."""
    a = np.abs(r)
    return np.where(a <= k, 1.0, k / np.maximum(a, 1e-300))


def robust_sigma(r: np.ndarray, floor: float) -> float:
    """The residuals' MAD scale (1.4826 * median |r|), at least ``floor``."""
    if len(r) == 0:
        return floor
    return max(1.4826 * float(np.median(np.abs(r))), floor)


@dataclass
class Terms:
    """Normal equations of the whitened residuals at a pose and what they say about the fit."""

    H: np.ndarray  # 6x6, J^T W J over a right perturbation [rotation, translation]
    b: np.ndarray  # 6, J^T W r
    overlap: float  # fraction of the depth points associated within max(3 sigma, 1 cm)
    rmse_geo: float  # m, RMS point-to-plane residual (inf without depth terms)
    rmse_px: float  # px, RMS reprojection error (inf without reprojection terms)
    n_geo: int  # point-to-plane residuals used


def plane_residuals(T_kf_cam, p_cam, q_kf, n_kf):
    """Point-to-plane residuals ``n . (T p - q)`` and their Jacobian (Nx6) over a right
    perturbation ``[rotation, translation]`` of ``T_kf_cam`` (``T @ exp(xi)``)."""
    R, t = T_kf_cam[:3, :3], T_kf_cam[:3, 3]
    r = np.einsum("ij,ij->i", n_kf, p_cam @ R.T + t - q_kf)
    a = n_kf @ R  # R^T n per row: the normal in the camera frame
    J = np.empty((len(r), 6))
    J[:, :3] = np.cross(p_cam, a)  # n . R (w x p) = a . (w x p) = w . (p x a)
    J[:, 3:] = a
    return r, J


def reprojection_residuals(T_kf_cam, X_kf, uv, cam: CameraIntrinsics):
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
    # d(pixel)/d(p_c): 2x3; d(p_c)/d(xi) = [ skew(p_c), -I ] since p_c = exp(-xi) T_cam_kf X,
    # and a row j of d(pixel)/d(p_c) times skew(p_c) is the cross product j x p_c
    Jp = np.zeros((len(p), 2, 3))
    Jp[:, 0, 0] = cam.fx * iz
    Jp[:, 0, 2] = -cam.fx * x * iz * iz
    Jp[:, 1, 1] = cam.fy * iz
    Jp[:, 1, 2] = -cam.fy * y * iz * iz
    J = np.concatenate((np.cross(Jp, p[:, None, :]), -Jp), axis=2).reshape(-1, 6)
    return e.reshape(-1), J


def geometric_terms(T_kf_cam, points_cam, dmap: DepthMap, cam: CameraIntrinsics, gate: float, sigma_floor: float):
    """Point-to-plane normal equations of the frame's points against the keyframe's maps:
    (H, b, overlap, RMS residual, residuals used, sigma).

    A point takes part when its projective association lies within ``gate`` (m, point to point);
    its normal residual is weighted by a Huber kernel at 1.5 sigma (sigma: the residuals' MAD
    scale, at least ``sigma_floor``) and dropped beyond 4 sigma. ``overlap`` is the fraction of
    all points that take part with a residual within max(3 sigma, 1 cm).
    """
    R, t = T_kf_cam[:3, :3], T_kf_cam[:3, 3]
    X = points_cam @ R.T + t
    idx, q, n = associate(dmap, cam, X)
    d = X[idx] - q
    close = np.einsum("ij,ij->i", d, d) < gate * gate
    idx, q, d, n = idx[close], q[close], d[close], n[close]
    if len(idx) < 6:
        return np.zeros((6, 6)), np.zeros(6), len(idx) / max(len(points_cam), 1), float("inf"), len(idx), float("inf")
    r = np.einsum("ij,ij->i", n, d)
    sigma = robust_sigma(r, sigma_floor)
    overlap = float(np.count_nonzero(np.abs(r) < max(3.0 * sigma, 0.01))) / len(points_cam)
    keep = np.abs(r) < 4.0 * sigma
    idx, q, n = idx[keep], q[keep], n[keep]
    r, J = plane_residuals(T_kf_cam, points_cam[idx], q, n)
    w = huber(r, 1.5 * sigma) / sigma**2
    Jw = J * w[:, None]
    return Jw.T @ J, Jw.T @ r, overlap, float(np.sqrt(np.mean(r**2))), len(idx), sigma


def reprojection_terms(T_kf_cam, X_kf, uv, cam: CameraIntrinsics, sigma_floor: float):
    """Normal equations of the reprojection errors, Huber-weighted at 2 sigma (sigma: their MAD
    scale per axis, at least ``sigma_floor`` px), and their RMS (px)."""
    r, J = reprojection_residuals(T_kf_cam, X_kf, uv, cam)
    if len(r) < 6:
        return np.zeros((6, 6)), np.zeros(6), float("inf")
    norm = np.linalg.norm(r.reshape(-1, 2), axis=1)
    sigma = robust_sigma(norm / np.sqrt(2.0), sigma_floor)
    w = np.repeat(huber(norm, 2.0 * sigma), 2) / sigma**2
    Jw = J * w[:, None]
    return Jw.T @ J, Jw.T @ r, float(np.sqrt(np.mean(norm**2)))


def gauss_newton(T0, cam: CameraIntrinsics, params: VoParams, points_cam=None, dmap: DepthMap | None = None,
                 X_kf=None, uv=None, iterations: int = 6, prior: np.ndarray | None = None,
                 first_gate: float | None = None) -> tuple[np.ndarray, Terms]:
    """Minimise the whitened reprojection and/or point-to-plane residuals from ``T0``.

    ``prior`` (6 information values over [rotation, translation]) pulls towards ``T0``: it keeps
    directions the data do not constrain (a wall seen alone) where they started instead of
    letting them slide on noise. The returned terms hold the data's information only.
    ``first_gate`` (m) widens the association gate at the start for a distant ``T0``; it halves
    every iteration down to ``params.dense_max_distance``. ``iterations=0`` only evaluates the
    terms at ``T0``.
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
            Hg, bg, overlap, rmse_geo, n_geo, _ = geometric_terms(T, points_cam, dmap, cam, gate,
                                                                  params.depth_sigma_floor)
            H, b = H + Hg, b + bg
        if X_kf is not None and len(X_kf):
            Hp, bp, rmse_px = reprojection_terms(T, X_kf, uv, cam, params.pixel_sigma_floor)
            H, b = H + Hp, b + bp
        terms = Terms(H, b, overlap, rmse_geo, rmse_px, n_geo)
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
# the refinement strategy


@dataclass(frozen=True)
class RefinementProblem:
    """What a refinement of the RANSAC PnP pose gets: the pose, the inliers and both images."""

    T_kf_pnp: np.ndarray  # the RANSAC PnP pose, T_keyframe_camera
    X_kf: np.ndarray  # Nx3, the PnP inliers' 3-D points (keyframe frame)
    uv: np.ndarray  # Nx2, their pixels in the current image
    points_cam: np.ndarray  # Mx3, the current depth points (camera frame, every dense_stride-th pixel)
    keyframe: Keyframe  # its depth maps (``dmap``), images and Open3D RGBDImage
    rgb: np.ndarray  # the current HxWx3 uint8 colour
    depth: np.ndarray  # the current HxW float32 depth (m, 0 = invalid)
    cam: CameraIntrinsics
    params: VoParams


class Refinement(Protocol):
    """Refines the PnP pose: (T_keyframe_camera, its :class:`Terms`, whose ``H`` becomes the information)."""

    def __call__(self, problem: RefinementProblem) -> tuple[np.ndarray, Terms]: ...


def joint_refinement(problem: RefinementProblem) -> tuple[np.ndarray, Terms]:
    """The production refinement: Gauss-Newton over the inliers' reprojection errors and the
    point-to-plane residuals together (``dense_iterations`` steps from the PnP pose)."""
    pr = problem
    return gauss_newton(pr.T_kf_pnp, pr.cam, pr.params, points_cam=pr.points_cam, dmap=pr.keyframe.dmap,
                        X_kf=pr.X_kf, uv=pr.uv, iterations=pr.params.dense_iterations)
