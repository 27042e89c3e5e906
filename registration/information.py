"""Point-to-plane information matrix of a registration, from its correspondences.

Open3D's ``get_information_matrix_from_point_clouds`` is the point-to-point form and searches
correspondences again; the point-to-plane form below comes for free from the correspondence set
that ICP already returned, and it sees degeneracy along planes (a corridor, an open field).
"""

from __future__ import annotations

import numpy as np

from flockmap.geometry import se3


def point_to_plane_information(src_sensor: np.ndarray, tgt_points: np.ndarray, tgt_normals: np.ndarray,
                               T_target_source: np.ndarray) -> tuple[np.ndarray, float]:
    """Information ``J^T J`` over a right perturbation [rotation, translation] of ``T_target_source``.

    ``src_sensor`` (Nx3, source frame) are matched to ``tgt_points``/``tgt_normals`` (Nx3, target
    frame), row by row. Returns the 6x6 matrix and the RMS point-to-plane residual (m).
    """
    R, t = T_target_source[:3, :3], T_target_source[:3, 3]
    n_src = tgt_normals @ R  # normals rotated into the source frame: R^T n
    J = np.hstack([np.cross(src_sensor, n_src), n_src])
    residual = np.einsum("ij,ij->i", tgt_normals, src_sensor @ R.T + t - tgt_points)
    rmse = float(np.sqrt(np.mean(residual**2))) if len(residual) else float("inf")
    return J.T @ J, rmse


#: below this, a registration leaves some motion unconstrained (a line, a point)
DEGENERATE_CONDITION = 1e-6


def point_information(points: np.ndarray) -> np.ndarray:
    """Point-to-point information ``sum J^T J`` of rigidly moving ``points`` (right perturbation
    [rotation, translation] at their own origin): what the points themselves can pin down."""
    p = np.asarray(points, dtype=np.float64)
    J = np.zeros((3 * len(p), 6))
    J[:, 3:] = np.tile(np.eye(3), (len(p), 1))
    K = np.zeros((len(p), 3, 3))  # -[p]x
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = p[:, 2], -p[:, 1], p[:, 0]
    K[:, 1, 0], K[:, 2, 0], K[:, 2, 1] = -p[:, 2], p[:, 1], -p[:, 0]
    J[:, :3] = K.reshape(-1, 3)
    return J.T @ J


def conditioning(information: np.ndarray, points: np.ndarray) -> float:
    """Smallest over largest eigenvalue of ``information`` (right perturbation [rotation,
    translation] at the points' origin), made unit-free: moved to the points' centroid and with
    rotation measured as the displacement it causes at their RMS radius. 0.05-0.5 for the shared
    registration pairs; 0 to machine precision when a motion is unconstrained (a collinear source
    turning about its own line, a single point turning at all)."""
    pts = np.asarray(points, dtype=np.float64)
    if len(pts) == 0:
        return 0.0
    # the centroid and the RMS radius about it through BLAS: numpy's axis reductions over an
    # (N, 3) array are strided (0.29 against 0.035 ms for a 3.3k-point scan; the same to 1e-13)
    n = len(pts)
    c = np.ones(n) @ pts / n
    r = float(np.sqrt(max(np.einsum("ij,ij->", pts, pts) / n - c @ c, 0.0))) or 1.0
    T_c = np.eye(4)
    T_c[:3, 3] = c
    Ad = se3.adjoint(T_c)
    D = np.diag([1.0 / r] * 3 + [1.0] * 3)  # xi = D xi', with xi' = [r * omega, v] in metres
    L = D.T @ (Ad.T @ np.asarray(information, dtype=np.float64) @ Ad) @ D
    eig = np.linalg.eigvalsh(0.5 * (L + L.T))
    return float(max(eig[0], 0.0) / eig[-1]) if eig[-1] > 0 else 0.0
