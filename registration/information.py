"""Point-to-plane information matrix of a registration, from its correspondences.

Open3D's ``get_information_matrix_from_point_clouds`` is the point-to-point form and searches
correspondences again; the point-to-plane form below comes for free from the correspondence set
that ICP already returned, and it sees degeneracy along planes (a corridor, an open field).
"""

from __future__ import annotations

import numpy as np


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
