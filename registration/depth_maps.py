"""Depth images as vertex and normal maps on a pixel grid, and projective association against them.

Used by the RGB-D visual odometry: a keyframe keeps its :class:`DepthMap`; the current frame's
depth points (:func:`depth_points`) are associated with it by projection (:func:`associate`,
KinectFusion-style: a point pairs with the map pixel it projects onto).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from flockmap.geometry.camera import CameraIntrinsics


@dataclass(frozen=True)
class DepthMap:
    """Vertex and normal maps (camera frame) of a depth image on a ``stride`` grid."""

    vertices: np.ndarray  # h x w x 3
    normals: np.ndarray  # h x w x 3, unit, facing the camera
    valid: np.ndarray  # h x w bool
    stride: int


def vertex_map(depth: np.ndarray, cam: CameraIntrinsics, stride: int, min_depth: float, max_depth: float):
    """(h x w x 3 camera-frame vertices, h x w validity) of every ``stride``-th pixel; invalid ones are 0."""
    d = depth[::stride, ::stride].astype(np.float64)
    v, u = np.mgrid[0:depth.shape[0]:stride, 0:depth.shape[1]:stride]
    ok = np.isfinite(d) & (d > min_depth) & (d <= max_depth)
    d = np.where(ok, d, 0.0)
    V = np.stack(((u - cam.cx) * d / cam.fx, (v - cam.cy) * d / cam.fy, d), axis=-1)
    return V, ok


def depth_map(depth: np.ndarray, cam: CameraIntrinsics, stride: int, min_depth: float, max_depth: float) -> DepthMap:
    """Vertex map and normals from central differences (a pixel whose four neighbours are not all
    valid and continuous with it, e.g. across an occlusion edge, gets no normal)."""
    V, ok = vertex_map(depth, cam, stride, min_depth, max_depth)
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
    return DepthMap(V, N, good, stride)


def depth_points(depth: np.ndarray, cam: CameraIntrinsics, stride: int, min_depth: float, max_depth: float) -> np.ndarray:
    """Nx3 camera-frame points of the valid depth of every ``stride``-th pixel (row-major order)."""
    V, ok = vertex_map(depth, cam, stride, min_depth, max_depth)
    return V[ok]


def associate(dmap: DepthMap, cam: CameraIntrinsics, X_kf: np.ndarray):
    """Projective association of points in the map's camera frame: (index of the associated points,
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
