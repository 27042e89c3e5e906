"""Surface normals of query points from their k nearest neighbours in a support cloud."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree


def knn_normals(query: np.ndarray, support: np.ndarray, k: int, max_radius: float,
                viewpoint: np.ndarray | None = None, tree: cKDTree | None = None,
                min_neighbours: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """Unit normals of ``query`` by PCA over up to ``k`` neighbours within ``max_radius``.

    Returns ``(normals, valid)``: a point with fewer than ``min_neighbours`` neighbours (itself
    included) has no well-defined plane, and ``valid`` is False for it. Neighbours beyond the
    radius are replaced by the query point itself (they add no spread). Normals face
    ``viewpoint`` when one is given.
    """
    if len(query) == 0:
        return np.zeros((0, 3)), np.zeros(0, dtype=bool)
    tree = tree or cKDTree(support)
    k = min(k, len(support))
    dist, idx = tree.query(query, k=k, distance_upper_bound=max_radius, workers=1)
    if k == 1:
        dist, idx = dist[:, None], idx[:, None]
    found = np.isfinite(dist)
    idx = np.where(found, idx, 0)
    nbrs = support[idx]  # (M, k, 3)
    nbrs = np.where(found[..., None], nbrs, query[:, None, :])
    centered = nbrs - nbrs.mean(axis=1, keepdims=True)
    cov = np.einsum("mki,mkj->mij", centered, centered)
    _, vecs = np.linalg.eigh(cov)
    normals = vecs[:, :, 0]
    if viewpoint is not None:
        flip = np.einsum("ij,ij->i", normals, viewpoint - query) < 0
        normals[flip] *= -1.0
    return normals, found.sum(axis=1) >= min(min_neighbours, k)
