"""The one SE(3)/SO(3) module of flockmap.

Conventions, used everywhere in the code base:

* ``T_a_b`` is a 4x4 float64 homogeneous matrix that maps points from frame ``b`` to frame
  ``a``: ``p_a = T_a_b @ p_b``. Chains read right to left: ``T_a_c = T_a_b @ T_b_c``.
* ``R_a_b`` is the 3x3 rotation block, ``t_a_b`` the translation (the origin of ``b`` in ``a``).
* Rotation vectors (axis * angle, radians) are the tangent space of SO(3); perturbations are
  applied on the right: ``R = R_nominal @ exp(dtheta)``.
* Quaternions are ``(x, y, z, w)`` (scipy's and the TUM format's order).
* Lengths in metres, angles in radians unless a name says ``_deg``.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit
from scipy.spatial.transform import Rotation

_EPS = 1e-12


def skew(v: np.ndarray) -> np.ndarray:
    """3x3 skew-symmetric matrix with ``skew(a) @ b == cross(a, b)``."""
    x, y, z = np.asarray(v, dtype=np.float64)
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def so3_exp(rotvec: np.ndarray) -> np.ndarray:
    """Rotation matrix of a rotation vector (Rodrigues; a hot path of the IMU propagation)."""
    phi = np.asarray(rotvec, dtype=np.float64)
    theta2 = float(phi @ phi)
    K = skew(phi)
    if theta2 < 1e-16:
        return np.eye(3) + K
    theta = np.sqrt(theta2)
    return np.eye(3) + (np.sin(theta) / theta) * K + ((1.0 - np.cos(theta)) / theta2) * (K @ K)


def so3_exp_batch(rotvecs: np.ndarray) -> np.ndarray:
    """(P, 3) rotation vectors -> (P, 3, 3) rotation matrices (vectorised Rodrigues, the swarm's hot path)."""
    rotvecs = np.asarray(rotvecs, dtype=np.float64)
    theta = np.linalg.norm(rotvecs, axis=1)
    small = theta < 1e-12
    axis = rotvecs / np.where(small, 1.0, theta)[:, None]
    x, y, z = axis[:, 0], axis[:, 1], axis[:, 2]
    K = np.zeros((len(rotvecs), 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -z, y, -x
    K[:, 1, 0], K[:, 2, 0], K[:, 2, 1] = z, -y, x
    s, c = np.sin(theta)[:, None, None], (1.0 - np.cos(theta))[:, None, None]
    return np.eye(3)[None] + s * K + c * (K @ K)


@njit(cache=True, nogil=True)
def compose_exp_into(R, wx, wy, wz, out):
    """``out = R @ exp([wx, wy, wz])`` (3x3, Rodrigues as :func:`so3_exp_batch`) inside compiled
    loops: the deskewing's and the IMU integration's per-step rotation."""
    theta = math.sqrt(wx * wx + wy * wy + wz * wz)
    if theta < 1e-12:
        x = y = z = 0.0
    else:
        x, y, z = wx / theta, wy / theta, wz / theta
    sn, c = math.sin(theta), 1.0 - math.cos(theta)
    # I + sin K + (1 - cos) K^2 with K the axis' skew matrix
    e00, e01, e02 = 1.0 + c * (-(y * y) - z * z), -sn * z + c * (x * y), sn * y + c * (x * z)
    e10, e11, e12 = sn * z + c * (x * y), 1.0 + c * (-(x * x) - z * z), -sn * x + c * (y * z)
    e20, e21, e22 = -sn * y + c * (x * z), sn * x + c * (y * z), 1.0 + c * (-(x * x) - y * y)
    for a in range(3):
        r0, r1, r2 = R[a, 0], R[a, 1], R[a, 2]
        out[a, 0] = r0 * e00 + r1 * e10 + r2 * e20
        out[a, 1] = r0 * e01 + r1 * e11 + r2 * e21
        out[a, 2] = r0 * e02 + r1 * e12 + r2 * e22


def random_rotvecs(rng: np.random.Generator, n: int) -> np.ndarray:
    """(n, 3) rotation vectors of rotations drawn uniformly on SO(3) (Haar measure)."""
    return Rotation.random(n, random_state=rng).as_rotvec()


def _angle_parts(R: np.ndarray) -> tuple[np.ndarray, float, float]:
    """``(w, s, c)`` of a rotation matrix: ``w = vee(R - R^T) = 2 sin(theta) axis``,
    ``s = sin(theta)``, ``c = cos(theta)``."""
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    s = 0.5 * float(np.sqrt(w @ w))
    c = min(1.0, max(-1.0, 0.5 * (R[0, 0] + R[1, 1] + R[2, 2] - 1.0)))
    return w, s, c


def so3_log(R: np.ndarray) -> np.ndarray:
    """Rotation vector of a rotation matrix (or (N, 3) of a stack); the inverse of :func:`so3_exp`
    for angles < pi.

    Closed form (a hot path: scipy's ``from_matrix`` costs ~30x more per call): the angle is
    ``atan2(sin, cos)``, well conditioned everywhere; the axis comes from the skew part, except
    within ~8 degrees of a half turn, where that part vanishes and the axis is read off the
    symmetric part ``(R + R^T)/2 - cos I = (1 - cos) a a^T`` instead."""
    R = np.asarray(R, dtype=np.float64)
    if R.ndim != 2:
        return _so3_log_stack(R)
    w, s, c = _angle_parts(R)
    theta = float(np.arctan2(s, c))
    if c > -0.99:
        return 0.5 * w if s < 1e-12 else w * (theta / (2.0 * s))
    B = 0.5 * (R + R.T)
    i = int(np.argmax(np.diag(B)))
    axis = B[:, i].copy()
    axis[i] -= c
    axis /= np.linalg.norm(axis)
    if axis @ w < 0.0:
        axis = -axis
    return theta * axis


def _so3_log_stack(R: np.ndarray) -> np.ndarray:
    """:func:`so3_log` of a stack (N, 3, 3), compiled (scipy's ``from_matrix`` took 0.2-0.4 ms a
    call for a sweep's ten knots: quaternions through an orthogonalising decomposition)."""
    shape = R.shape[:-2]
    return _so3_log_rows(np.ascontiguousarray(R.reshape(-1, 3, 3))).reshape(shape + (3,))


@njit(cache=True, nogil=True)
def _so3_log_rows(R):
    """:func:`so3_log`'s closed form, row by row."""
    n = R.shape[0]
    out = np.empty((n, 3))
    for k in range(n):
        wx, wy, wz = R[k, 2, 1] - R[k, 1, 2], R[k, 0, 2] - R[k, 2, 0], R[k, 1, 0] - R[k, 0, 1]
        s = 0.5 * math.sqrt(wx * wx + wy * wy + wz * wz)
        c = min(1.0, max(-1.0, 0.5 * (R[k, 0, 0] + R[k, 1, 1] + R[k, 2, 2] - 1.0)))
        theta = math.atan2(s, c)
        if c > -0.99:
            f = 0.5 if s < 1e-12 else theta / (2.0 * s)
            out[k, 0], out[k, 1], out[k, 2] = wx * f, wy * f, wz * f
            continue
        # near a half turn: the axis from the symmetric part (R + R^T)/2 - cos I = (1 - cos) a a^T
        i = 0
        for d in range(1, 3):
            if R[k, d, d] > R[k, i, i]:
                i = d
        a0 = 0.5 * (R[k, 0, i] + R[k, i, 0])
        a1 = 0.5 * (R[k, 1, i] + R[k, i, 1])
        a2 = 0.5 * (R[k, 2, i] + R[k, i, 2])
        if i == 0:
            a0 -= c
        elif i == 1:
            a1 -= c
        else:
            a2 -= c
        norm = math.sqrt(a0 * a0 + a1 * a1 + a2 * a2)
        a0, a1, a2 = a0 / norm, a1 / norm, a2 / norm
        if a0 * wx + a1 * wy + a2 * wz < 0.0:
            a0, a1, a2 = -a0, -a1, -a2
        out[k, 0], out[k, 1], out[k, 2] = theta * a0, theta * a1, theta * a2
    return out


def rotation_between(u_a: np.ndarray, u_b: np.ndarray) -> np.ndarray:
    """``R_b_a``: the shortest-arc rotation taking direction ``u_a`` onto ``u_b`` (scipy's
    single-pair ``align_vectors``; for opposite directions, some half turn)."""
    R, _ = Rotation.align_vectors(np.atleast_2d(np.asarray(u_b, dtype=np.float64)),
                                  np.atleast_2d(np.asarray(u_a, dtype=np.float64)))
    return R.as_matrix()


def rotation_angle(R: np.ndarray) -> float:
    """Angle of a rotation matrix in radians, in [0, pi]."""
    _, s, c = _angle_parts(np.asarray(R, dtype=np.float64))
    return float(np.arctan2(s, c))


def right_jacobian(rotvec: np.ndarray) -> np.ndarray:
    """Right Jacobian of SO(3): ``exp(phi + d) ~= exp(phi) exp(Jr(phi) d)``."""
    phi = np.asarray(rotvec, dtype=np.float64)
    theta = float(np.linalg.norm(phi))
    K = skew(phi)
    if theta < 1e-6:
        return np.eye(3) - 0.5 * K
    return (
        np.eye(3)
        - (1.0 - np.cos(theta)) / theta**2 * K
        + (theta - np.sin(theta)) / theta**3 * (K @ K)
    )


def make_T(R: np.ndarray | None = None, t: np.ndarray | None = None) -> np.ndarray:
    """4x4 transform from a rotation matrix and a translation (either may be omitted)."""
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = R
    if t is not None:
        T[:3, 3] = np.asarray(t, dtype=np.float64).reshape(3)
    return T


def inv(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform: ``inv(T_a_b) == T_b_a``."""
    R = T[:3, :3]
    Ti = np.eye(4)
    Ti[:3, :3] = R.T
    Ti[:3, 3] = -R.T @ T[:3, 3]
    return Ti


def relative(T_w_a: np.ndarray, T_w_b: np.ndarray) -> np.ndarray:
    """``T_a_b`` from two poses in a common frame: ``T_w_a @ relative(T_w_a, T_w_b) == T_w_b``."""
    return inv(T_w_a) @ T_w_b


def inv_batch(T: np.ndarray) -> np.ndarray:
    """:func:`inv` of a stack of rigid transforms (N, 4, 4)."""
    T = np.asarray(T, dtype=np.float64)
    Rt = np.swapaxes(T[:, :3, :3], 1, 2)
    out = np.zeros_like(T)
    out[:, :3, :3] = Rt
    out[:, :3, 3] = -np.einsum("nij,nj->ni", Rt, T[:, :3, 3])
    out[:, 3, 3] = 1.0
    return out


def relative_batch(T_w_a: np.ndarray, T_w_b: np.ndarray) -> np.ndarray:
    """:func:`relative` of two stacks of poses (N, 4, 4): ``T_a_b`` per row."""
    return inv_batch(T_w_a) @ np.asarray(T_w_b, dtype=np.float64)


def rotation_angle_batch(R: np.ndarray) -> np.ndarray:
    """:func:`rotation_angle` of a stack of rotation matrices (N, 3, 3): radians in [0, pi]."""
    R = np.asarray(R, dtype=np.float64)
    if len(R) == 0:
        return np.zeros(0)
    return Rotation.from_matrix(R).magnitude()


def adjoint(T: np.ndarray) -> np.ndarray:
    """6x6 adjoint in [rotation, translation] order: ``T @ exp(xi) == exp(adjoint(T) @ xi) @ T``."""
    R, t = T[:3, :3], T[:3, 3]
    A = np.zeros((6, 6))
    A[:3, :3] = R
    A[3:, 3:] = R
    A[3:, :3] = skew(t) @ R
    return A


def transform_points(T_a_b: np.ndarray, points_b: np.ndarray) -> np.ndarray:
    """Map an Nx3 array of points from frame b to frame a (float64 out)."""
    return rotate_points(T_a_b[:3, :3], points_b, T_a_b[:3, 3])


def rotate_points(R_a_b: np.ndarray, vectors_b: np.ndarray, t_a_b: np.ndarray | None = None) -> np.ndarray:
    """``vectors_b @ R_a_b.T (+ t_a_b)`` for Nx3 vectors (float32 or float64 in, float64 out), in
    one compiled pass that releases the GIL: per point ``(R[i,0] x + R[i,1] y) + R[i,2] z (+ t[i])``,
    the order of the numpy column form it replaced, so the same bits.

    Not ``@``: numpy hands an (N, 3) x (3, 3) product to OpenBLAS, whose threads make it 3-20x
    slower (measured on the 2-core machine: 63 ms against 2.8 ms for 200,000 points, and 7 ms with
    one BLAS thread). The column form held the GIL between its nine products: on the 150 m world's
    back-end thread it took 1.8 ms a call (1708 calls, 3.1 s of a run), the front end waiting."""
    v = np.asarray(vectors_b)
    R = np.ascontiguousarray(R_a_b, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 3 or len(v) < 32:
        out = v @ R.T
        return out if t_a_b is None else out + np.asarray(t_a_b, dtype=np.float64)
    if v.dtype != np.float32 and v.dtype != np.float64:
        v = v.astype(np.float64)
    t = _NO_T if t_a_b is None else np.ascontiguousarray(t_a_b, dtype=np.float64).reshape(3)
    return _rotate_rows(v, R, t, t_a_b is not None)


_NO_T = np.zeros(3)


@njit(cache=True, nogil=True)
def _rotate_rows(v, R, t, add_t):
    n = v.shape[0]
    out = np.empty((n, 3))
    for m in range(n):
        x, y, z = float(v[m, 0]), float(v[m, 1]), float(v[m, 2])
        for i in range(3):
            c = R[i, 0] * x + R[i, 1] * y
            c += R[i, 2] * z
            if add_t:
                c += t[i]
            out[m, i] = c
    return out


def from_rotvec_translation(rotvec: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Transform from a rotation vector and a translation (the PSO/EKF parameterisation)."""
    return make_T(so3_exp(rotvec), t)


def from_quat_translation(quat_xyzw: np.ndarray, t: np.ndarray) -> np.ndarray:
    return make_T(Rotation.from_quat(np.asarray(quat_xyzw, dtype=np.float64)).as_matrix(), t)


def to_quat_xyzw(R: np.ndarray) -> np.ndarray:
    return Rotation.from_matrix(np.asarray(R, dtype=np.float64)).as_quat()


def interpolate(T_w_a: np.ndarray, T_w_b: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    """Poses between ``T_w_a`` and ``T_w_b`` (each (N,4,4) or (4,4)) at fractions ``alpha`` (N,).

    Translation is linear, rotation geodesic (``R_a exp(alpha log(R_a^T R_b))``); alpha = 0 gives
    ``T_w_a`` and 1 gives ``T_w_b``. Returns (N,4,4).
    """
    alpha = np.atleast_1d(np.asarray(alpha, dtype=np.float64))
    Ta = np.broadcast_to(T_w_a, (len(alpha), 4, 4))
    Tb = np.broadcast_to(T_w_b, (len(alpha), 4, 4))
    Ra = Rotation.from_matrix(Ta[:, :3, :3])
    delta = (Ra.inv() * Rotation.from_matrix(Tb[:, :3, :3])).as_rotvec()
    out = np.tile(np.eye(4), (len(alpha), 1, 1))
    out[:, :3, :3] = (Ra * Rotation.from_rotvec(delta * alpha[:, None])).as_matrix()
    out[:, :3, 3] = (1.0 - alpha)[:, None] * Ta[:, :3, 3] + alpha[:, None] * Tb[:, :3, 3]
    return out


def _left_jacobians(rotvecs: np.ndarray) -> np.ndarray:
    """(P, 3, 3) left Jacobians of SO(3), ``V(phi) = I + (1 - cos)/theta^2 K + (theta - sin)/theta^3 K^2``."""
    theta = np.linalg.norm(rotvecs, axis=1)
    K = np.zeros((len(rotvecs), 3, 3))
    x, y, z = rotvecs[:, 0], rotvecs[:, 1], rotvecs[:, 2]
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -z, y, -x
    K[:, 1, 0], K[:, 2, 0], K[:, 2, 1] = z, -y, x
    small = theta < 1e-6
    th = np.where(small, 1.0, theta)
    a = np.where(small, 0.5 - theta**2 / 24.0, (1.0 - np.cos(th)) / th**2)
    b = np.where(small, 1.0 / 6.0 - theta**2 / 120.0, (th - np.sin(th)) / th**3)
    return np.eye(3)[None] + a[:, None, None] * K + b[:, None, None] * (K @ K)


def screw_power(T: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    """(N, 4, 4) ``exp(alpha_i log(T))``: the pose after the fraction ``alpha_i`` of the motion ``T``
    at a constant twist (a screw motion; ``alpha = -1`` gives ``inv(T)``), for rotation angles
    below pi. Unlike :func:`interpolate` it couples translation to rotation, so a turning
    vehicle's path is an arc, not a chord."""
    alpha = np.atleast_1d(np.asarray(alpha, dtype=np.float64))
    phi = so3_log(T[:3, :3])
    rho = np.linalg.solve(_left_jacobians(phi[None])[0], T[:3, 3])
    phis = alpha[:, None] * phi[None]
    out = np.tile(np.eye(4), (len(alpha), 1, 1))
    out[:, :3, :3] = so3_exp_batch(phis)
    out[:, :3, 3] = np.einsum("nij,nj->ni", _left_jacobians(phis), alpha[:, None] * rho[None])
    return out


def rotation_zyx(yaw: np.ndarray, pitch: np.ndarray, roll: np.ndarray) -> np.ndarray:
    """(N,3,3) ``Rz(yaw) @ Ry(pitch) @ Rx(roll)`` (intrinsic z-y'-x'' Euler angles, radians)."""
    cz, sz = np.cos(yaw), np.sin(yaw)
    cy, sy = np.cos(pitch), np.sin(pitch)
    cx, sx = np.cos(roll), np.sin(roll)
    R = np.empty((np.size(yaw), 3, 3))
    R[:, 0] = np.stack([cz * cy, cz * sy * sx - sz * cx, cz * sy * cx + sz * sx], axis=-1)
    R[:, 1] = np.stack([sz * cy, sz * sy * sx + cz * cx, sz * sy * cx - cz * sx], axis=-1)
    R[:, 2] = np.stack([-sy, cy * sx, cy * cx], axis=-1)
    return R


def zyx_body_rates(pitch: np.ndarray, roll: np.ndarray, yaw_rate: np.ndarray, pitch_rate: np.ndarray,
                   roll_rate: np.ndarray) -> np.ndarray:
    """(N,3) angular velocity in the rotated (body) frame of :func:`rotation_zyx` from the angle rates:
    ``R^T dR/dt = skew(omega)``."""
    cy, sy = np.cos(pitch), np.sin(pitch)
    cx, sx = np.cos(roll), np.sin(roll)
    return np.stack([roll_rate - yaw_rate * sy,
                     pitch_rate * cx + yaw_rate * cy * sx,
                     -pitch_rate * sx + yaw_rate * cy * cx], axis=-1)


def from_yaw(yaw: float, t: np.ndarray | None = None) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return make_T(np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]), t)


def is_rigid(T: np.ndarray, atol: float = 1e-6) -> bool:
    """True for a finite 4x4 matrix whose rotation block is in SO(3) and last row is [0 0 0 1]."""
    T = np.asarray(T)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        return False
    R = T[:3, :3]
    return (
        np.allclose(R.T @ R, np.eye(3), atol=atol)
        and abs(np.linalg.det(R) - 1.0) < atol * 10
        and np.allclose(T[3], [0.0, 0.0, 0.0, 1.0], atol=atol)
    )


def nearest_rigid(T: np.ndarray) -> np.ndarray:
    """The rigid transform nearest to a 4x4 ``T`` whose rotation block has drifted off SO(3) (a
    product of many poses, or one from a library that does not re-orthonormalise): the rotation
    block's orthogonal polar factor (SVD, determinant +1), the translation kept."""
    T = np.asarray(T, dtype=np.float64)
    u, _, vt = np.linalg.svd(T[:3, :3])
    R = u @ vt
    if np.linalg.det(R) < 0:
        R = u @ np.diag([1.0, 1.0, -1.0]) @ vt
    return make_T(R, T[:3, 3])


def pose_error(T_ref: np.ndarray, T_est: np.ndarray) -> tuple[float, float]:
    """(translation error in metres, rotation error in degrees) between two poses."""
    E = inv(T_ref) @ T_est
    return float(np.linalg.norm(E[:3, 3])), float(np.degrees(rotation_angle(E[:3, :3])))


def random_T(rng: np.random.Generator, max_angle: float = np.pi, max_trans: float = 1.0) -> np.ndarray:
    """A random rigid transform: uniform random axis, angle in [0, max_angle], translation in a cube."""
    axis = rng.normal(size=3)
    axis /= max(np.linalg.norm(axis), _EPS)
    angle = rng.uniform(0.0, max_angle)
    return make_T(so3_exp(axis * angle), rng.uniform(-max_trans, max_trans, size=3))
