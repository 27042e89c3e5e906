"""Property tests of registration/se3.py on seeded random transforms."""

from __future__ import annotations

import numpy as np
import pytest

from flockmap.geometry import se3

SEEDS = range(5)
N = 200  # transforms per seed


def random_transforms(seed: int, n: int = N, max_angle: float = np.pi) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [se3.random_T(rng, max_angle=max_angle, max_trans=10.0) for _ in range(n)]


@pytest.mark.parametrize("seed", SEEDS)
def test_random_T_is_rigid(seed):
    assert all(se3.is_rigid(T) for T in random_transforms(seed))


@pytest.mark.parametrize("seed", SEEDS)
def test_compose_with_relative_gives_target(seed):
    Ts = random_transforms(seed, 2 * N)
    for a, b in zip(Ts[::2], Ts[1::2]):
        np.testing.assert_allclose(a @ se3.relative(a, b), b, atol=1e-12)


@pytest.mark.parametrize("seed", SEEDS)
def test_inverse(seed):
    for T in random_transforms(seed):
        np.testing.assert_allclose(se3.inv(T) @ T, np.eye(4), atol=1e-12)
        np.testing.assert_allclose(T @ se3.inv(T), np.eye(4), atol=1e-12)
        np.testing.assert_allclose(se3.inv(se3.inv(T)), T, atol=1e-12)


@pytest.mark.parametrize("seed", SEEDS)
def test_so3_exp_log_round_trip(seed):
    rng = np.random.default_rng(seed)
    axes = rng.normal(size=(N, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = rng.uniform(0.0, np.pi - 1e-6, size=N)
    for rotvec in axes * angles[:, None]:
        np.testing.assert_allclose(se3.so3_log(se3.so3_exp(rotvec)), rotvec, atol=1e-9)
        assert np.isclose(se3.rotation_angle(se3.so3_exp(rotvec)), np.linalg.norm(rotvec), atol=1e-9)


@pytest.mark.parametrize("seed", SEEDS)
def test_so3_log_exp_round_trip(seed):
    for T in random_transforms(seed):
        R = T[:3, :3]
        np.testing.assert_allclose(se3.so3_exp(se3.so3_log(R)), R, atol=1e-12)


def test_so3_log_matches_scipy_near_a_half_turn():
    """The closed form switches to the symmetric part within ~8 degrees of pi: both branches and
    the switch agree with scipy's (orthonormalising) from_matrix."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(11)
    axes = rng.normal(size=(400, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = np.concatenate([np.pi - rng.uniform(0.0, 0.3, 300), rng.uniform(0.0, np.pi, 100)])
    for rotvec in axes * angles[:, None]:
        R = Rotation.from_rotvec(rotvec).as_matrix()
        np.testing.assert_allclose(se3.so3_exp(se3.so3_log(R)), R, atol=1e-12)
        assert se3.rotation_angle(R) == pytest.approx(Rotation.from_matrix(R).magnitude(), abs=1e-12)


def test_so3_log_of_a_stack_is_the_single_matrix_form_row_by_row():
    """The compiled stack path (the deskewing's knots) against the scalar closed form and scipy:
    general angles, within the half-turn branch, tiny angles and the identity, in any leading shape."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(12)
    axes = rng.normal(size=(600, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = np.concatenate([rng.uniform(0.0, np.pi, 300), np.pi - rng.uniform(0.0, 0.3, 200),
                             10.0 ** rng.uniform(-13, -3, 99), [0.0]])
    R = Rotation.from_rotvec(axes * angles[:, None]).as_matrix()
    stack = se3.so3_log(R)
    np.testing.assert_array_equal(stack, np.array([se3.so3_log(r) for r in R]))
    np.testing.assert_allclose(Rotation.from_rotvec(stack).as_matrix(), R, atol=1e-12)
    general = angles < 3.0
    np.testing.assert_allclose(stack[general], Rotation.from_matrix(R[general]).as_rotvec(), atol=1e-12)
    assert se3.so3_log(R[:12].reshape(2, 2, 3, 3, 3)).shape == (2, 2, 3, 3)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_transform_points_is_the_column_form_bit_for_bit(dtype):
    """The compiled pass adds in the numpy column form's order ((R0 x + R1 y) + R2 z + t), so the
    same bits, float32 and float64 in, contiguous and strided; and the matrix product to rounding."""
    rng = np.random.default_rng(13)
    T = se3.from_rotvec_translation(rng.normal(size=3), rng.normal(size=3) * 50.0)
    v = (rng.normal(size=(5000, 3)) * 40.0).astype(dtype)
    for pts in (v, v[::3]):
        x, y, z = (pts[:, i] for i in range(3))
        cols = [(T[i, 0] * x + T[i, 1] * y) + T[i, 2] * z + T[i, 3] for i in range(3)]
        out = se3.transform_points(T, pts)
        assert out.dtype == np.float64
        np.testing.assert_array_equal(out, np.stack(cols, axis=1))
        np.testing.assert_allclose(out, pts.astype(np.float64) @ T[:3, :3].T + T[:3, 3], rtol=0, atol=1e-11)
        rotated = [(T[i, 0] * x + T[i, 1] * y) + T[i, 2] * z for i in range(3)]
        np.testing.assert_array_equal(se3.rotate_points(T[:3, :3], pts), np.stack(rotated, axis=1))


def test_small_angles_are_accurate():
    for angle in (1e-12, 1e-9, 1e-6, 1e-3):
        rotvec = np.array([0.3, -0.4, 0.5]) / np.linalg.norm([0.3, -0.4, 0.5]) * angle
        assert se3.rotation_angle(se3.so3_exp(rotvec)) == pytest.approx(angle, rel=1e-6)


@pytest.mark.parametrize("seed", SEEDS)
def test_quaternion_round_trip(seed):
    for T in random_transforms(seed):
        back = se3.from_quat_translation(se3.to_quat_xyzw(T[:3, :3]), T[:3, 3])
        np.testing.assert_allclose(back, T, atol=1e-12)


@pytest.mark.parametrize("seed", SEEDS)
def test_transform_points_matches_matrix_product(seed):
    rng = np.random.default_rng(seed)
    T = random_transforms(seed, 1)[0]
    pts = rng.normal(size=(50, 3))
    homog = np.c_[pts, np.ones(50)] @ T.T
    np.testing.assert_allclose(se3.transform_points(T, pts), homog[:, :3], atol=1e-12)


@pytest.mark.parametrize("seed", SEEDS)
def test_right_jacobian_first_order(seed):
    rng = np.random.default_rng(seed)
    phi = rng.normal(size=3)
    d = 1e-6 * rng.normal(size=3)
    lhs = se3.so3_exp(phi + d)
    rhs = se3.so3_exp(phi) @ se3.so3_exp(se3.right_jacobian(phi) @ d)
    np.testing.assert_allclose(lhs, rhs, atol=1e-10)


def test_pose_error_of_known_offset():
    T = se3.from_yaw(0.3, [1.0, 2.0, 3.0])
    E = se3.make_T(se3.so3_exp([0.0, np.radians(2.0), 0.0]), [0.0, 0.0, 0.5])
    trans, rot_deg = se3.pose_error(T, T @ E)
    assert trans == pytest.approx(0.5) and rot_deg == pytest.approx(2.0)


def test_interpolate_endpoints_and_geodesic_midpoint():
    rng = np.random.default_rng(11)
    A, B = se3.random_T(rng, np.pi / 2, 2.0), se3.random_T(rng, np.pi / 2, 2.0)
    out = se3.interpolate(A, B, np.array([0.0, 0.5, 1.0]))
    assert np.allclose(out[0], A, atol=1e-12) and np.allclose(out[2], B, atol=1e-12)
    half = se3.relative(A, out[1])[:3, :3]
    assert np.allclose(half @ half, se3.relative(A, B)[:3, :3], atol=1e-9)  # half the rotation, twice
    assert np.allclose(out[1][:3, 3], (A[:3, 3] + B[:3, 3]) / 2)


def test_rotation_zyx_and_body_rates():
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(12)
    ang, rate = rng.uniform(-1, 1, (6, 3)), rng.uniform(-1, 1, (6, 3))  # (yaw, pitch, roll) and their rates
    R = se3.rotation_zyx(*ang.T)
    assert np.allclose(R, Rotation.from_euler("ZYX", ang).as_matrix(), atol=1e-12)
    h = 1e-6
    lo, hi = se3.rotation_zyx(*(ang - h * rate).T), se3.rotation_zyx(*(ang + h * rate).T)
    w = np.array([se3.so3_log(a.T @ b) for a, b in zip(lo, hi)]) / (2 * h)
    assert np.allclose(w, se3.zyx_body_rates(ang[:, 1], ang[:, 2], *rate.T), atol=1e-8)


def test_rotation_between_is_the_shortest_arc():
    rng = np.random.default_rng(3)
    for _ in range(20):
        u, v = (x / np.linalg.norm(x) for x in rng.normal(size=(2, 3)))
        R = se3.rotation_between(u, v)
        np.testing.assert_allclose(R @ u, v, atol=1e-12)
        angle = np.arccos(np.clip(u @ v, -1, 1))
        assert se3.rotation_angle(R) == pytest.approx(angle, abs=1e-9)  # no more turn than needed
    np.testing.assert_allclose(se3.rotation_between([0, 0, -1.0], [0, 0, 1.0]) @ [0, 0, -1.0], [0, 0, 1.0], atol=1e-12)


def test_compiled_compose_exp_is_the_product_with_rodrigues():
    rng = np.random.default_rng(12)
    R = se3.so3_exp(rng.normal(size=3))
    out = np.empty((3, 3))
    for w in (rng.normal(size=3), np.array([1e-14, 0.0, 0.0]), np.array([0.0, 0.0, np.pi - 1e-9])):
        se3.compose_exp_into(R, w[0], w[1], w[2], out)
        np.testing.assert_allclose(out, R @ se3.so3_exp(w), rtol=0, atol=1e-14)
