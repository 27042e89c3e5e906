"""The error-state EKF against analytic motion: propagation, bias estimation, NIS gate, CV model."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from flockmap.fusion.ekf import EkfParams, PoseEkf, static_alignment
from flockmap.fusion.imu import GRAVITY_M_S2, ImuNoise, ImuSamples
from flockmap.geometry import se3

RADIUS, OMEGA, RATE = 10.0, 0.5, 200.0  # a 10 m circle at 0.5 rad/s: 5 m/s


def circle_state(t: float):
    """T_world_imu, v_world of a vehicle on a circle, heading along the tangent."""
    c, s = np.cos(OMEGA * t), np.sin(OMEGA * t)
    p = RADIUS * np.array([c, s, 0.0])
    v = RADIUS * OMEGA * np.array([-s, c, 0.0])
    return se3.from_yaw(OMEGA * t + np.pi / 2, p), v


def circle_imu(t0: float, t1: float, ba=np.zeros(3), bg=np.zeros(3)) -> ImuSamples:
    t = np.arange(np.ceil(t0 * RATE), np.floor(t1 * RATE) + 1) / RATE
    t = t[t > t0]
    gyro, accel = [], []
    for ti in t:
        T, _ = circle_state(ti)
        a_world = -RADIUS * OMEGA**2 * np.array([np.cos(OMEGA * ti), np.sin(OMEGA * ti), 0.0])
        accel.append(T[:3, :3].T @ (a_world - np.array([0, 0, -GRAVITY_M_S2])) + ba)
        gyro.append(np.array([0.0, 0.0, OMEGA]) + bg)
    return ImuSamples(t, np.array(gyro).reshape(-1, 3), np.array(accel).reshape(-1, 3))


def make_ekf(use_imu=True, outliers="downweight") -> PoseEkf:
    return PoseEkf(EkfParams(ImuNoise(), 1.0, 3.0, 0.5, 0.999, 3, outliers=outliers), use_imu=use_imu)


R_MEAS = np.diag([0.01**2] * 3 + [np.radians(0.1) ** 2] * 3)


def test_noiseless_imu_propagation_follows_the_circle():
    ekf = make_ekf()
    T0, v0 = circle_state(0.0)
    ekf.initialize(0.0, T0, v_world=v0)
    for k in range(10):
        ekf.predict(circle_imu(k * 0.1, (k + 1) * 0.1), (k + 1) * 0.1)
    trans, rot = se3.pose_error(circle_state(1.0)[0], ekf.T_world_imu)
    assert trans < 2e-3 and rot < 0.01


def test_biases_are_estimated_from_pose_updates():
    ba, bg = np.array([0.08, -0.05, 0.1]), np.array([0.004, -0.003, 0.005])
    ekf = make_ekf()
    T0, v0 = circle_state(0.0)
    ekf.initialize(0.0, T0, v_world=v0)
    rng = np.random.default_rng(1)
    for k in range(300):
        t = (k + 1) * 0.1
        ekf.predict(circle_imu(k * 0.1, t, ba, bg), t)
        T_true, _ = circle_state(t)
        noise = se3.from_rotvec_translation(rng.normal(0, np.radians(0.05), 3), rng.normal(0, 0.005, 3))
        assert ekf.update(T_true @ noise, R_MEAS).accepted
    assert np.linalg.norm(ekf.bg - bg) < 0.3 * np.linalg.norm(bg)
    assert np.linalg.norm(ekf.ba[:2] - ba[:2]) < 0.5 * np.linalg.norm(ba[:2])
    trans, _ = se3.pose_error(circle_state(30.0)[0], ekf.T_world_imu)
    assert trans < 0.01


def _shifted_updates(ekf, shift: np.ndarray, steps) -> list:
    """Predict through the circle's IMU and update with ``shift`` times the true pose, one 0.1 s
    step per ``k`` in ``steps`` (ending at (k + 1) * 0.1 s); the outcomes."""
    outcomes = []
    for k in steps:
        t = (k + 1) * 0.1
        ekf.predict(circle_imu(k * 0.1, t), t)
        outcomes.append(ekf.update(shift @ circle_state(t)[0], R_MEAS))
    return outcomes


def _settled_on_the_circle(outliers: str, updates: int = 20) -> PoseEkf:
    """The filter after ``updates`` exact pose updates on the circle (0.1 s apart)."""
    ekf = make_ekf(outliers=outliers)
    T0, v0 = circle_state(0.0)
    ekf.initialize(0.0, T0, v_world=v0)
    _shifted_updates(ekf, np.eye(4), range(updates))
    return ekf


def test_nis_gate_rejects_a_bad_registration_and_keeps_the_state():
    ekf = _settled_on_the_circle("reject")
    t = 2.1
    ekf.predict(circle_imu(2.0, t), t)
    before = ekf.T_world_imu
    bad = circle_state(t)[0] @ se3.make_T(t=[1.0, 0.0, 0.0])
    outcome = ekf.update(bad, R_MEAS)
    assert not outcome.accepted and outcome.nis > outcome.gate
    np.testing.assert_allclose(ekf.T_world_imu, before)


def test_repeated_rejections_reanchor_on_odometry():
    ekf = _settled_on_the_circle("reject", updates=10)
    shift = se3.make_T(t=[2.0, 0.0, 0.0])
    outcomes = _shifted_updates(ekf, shift, range(10, 14))
    assert [o.accepted for o in outcomes] == [False, False, False, True] and outcomes[-1].reanchored
    assert se3.pose_error(shift @ circle_state(1.4)[0], ekf.T_world_imu)[0] < 1e-6


@pytest.mark.parametrize("offset_m", [0.1, 0.3, 1.0])
def test_an_update_past_the_gate_is_fused_with_huber_weight(offset_m):
    """outliers "downweight": the update past the gate equals a Kalman update with R * sqrt(NIS /
    gate), and moves the state toward the measurement by less than half the offset (a slid
    registration only nudges)."""
    ekf, full = _settled_on_the_circle("downweight"), _settled_on_the_circle("downweight")
    t = 2.1
    for e in (ekf, full):
        e.predict(circle_imu(2.0, t), t)
    before = ekf.T_world_imu[:3, 3].copy()
    bad = circle_state(t)[0] @ se3.make_T(t=[offset_m, 0.0, 0.0])
    z_dir = bad[:3, 3] - before
    outcome = ekf.update(bad, R_MEAS)
    assert outcome.accepted and outcome.downweighted and not outcome.reanchored and outcome.nis > outcome.gate
    step = ekf.T_world_imu[:3, 3] - before
    # the closed form: one full update with the inflated R, on a twin of the filter without a gate
    full.gate = np.inf
    full_out = full.update(bad, R_MEAS * np.sqrt(outcome.nis / outcome.gate))
    assert full_out.accepted and not full_out.downweighted
    np.testing.assert_allclose(ekf.T_world_imu, full.T_world_imu, atol=1e-12)
    frac = float(step @ z_dir / (z_dir @ z_dir))
    assert 0.0 < frac < 0.5
    assert np.linalg.norm(step) < 0.6 * offset_m


def test_a_persistent_offset_is_followed_without_reanchoring():
    """outliers "downweight" never re-anchors, yet a lasting 0.5 m offset of every measurement (the
    filter, not the odometry, is off) is followed within seconds, in bounded steps (measured: 0.25 m
    left after 2 s, 0.05 m after 5 s, 0.013 m after 8 s)."""
    ekf = _settled_on_the_circle("downweight")
    shift = se3.make_T(t=[0.5, 0.0, 0.0])
    outcomes = _shifted_updates(ekf, shift, range(20, 100))
    assert outcomes[0].downweighted and not any(o.reanchored for o in outcomes)
    assert not outcomes[-1].downweighted  # inside the gate again
    assert se3.pose_error(shift @ circle_state(10.0)[0], ekf.T_world_imu)[0] < 0.03


def test_constant_velocity_model_without_imu_tracks_straight_motion():
    ekf = make_ekf(use_imu=False)
    v = np.array([4.0, 1.0, 0.0])
    ekf.initialize(0.0, np.eye(4))
    errors = []
    for k in range(1, 31):
        t = k * 0.1
        pred = ekf.predict(ImuSamples.empty(), t)
        assert pred.constant_velocity
        errors.append(np.linalg.norm(pred.T_world_imu[:3, 3] - v * t))
        ekf.update(se3.make_T(t=v * t), R_MEAS)
    assert errors[-1] < 0.02 and errors[0] > 0.3  # starts ignorant of v, learns it


def test_imu_gap_is_bridged_with_constant_velocity_and_logged(caplog):
    ekf = make_ekf()
    T0, v0 = circle_state(0.0)
    ekf.initialize(0.0, T0, v_world=v0)
    imu = circle_imu(0.0, 0.3)
    keep = (imu.t <= 0.1) | (imu.t > 0.25)  # a 150 ms hole
    gappy = ImuSamples(imu.t[keep], imu.gyro[keep], imu.accel[keep])
    with caplog.at_level(logging.WARNING):
        pred = ekf.predict(gappy, 0.3, max_imu_gap=0.05)
    assert pred.constant_velocity
    assert any("IMU gap" in r.message for r in caplog.records)
    assert se3.pose_error(circle_state(0.3)[0], pred.T_world_imu)[0] < 0.1


def test_static_alignment_recovers_roll_pitch_and_gyro_bias():
    R_true = se3.so3_exp([0.05, -0.03, 0.7])
    n = 200
    f = R_true.T @ np.array([0, 0, GRAVITY_M_S2])
    bg = np.array([0.002, -0.001, 0.003])
    rng = np.random.default_rng(0)
    imu = ImuSamples(np.arange(n) / RATE, bg + rng.normal(0, 1e-3, (n, 3)), f + rng.normal(0, 0.02, (n, 3)))
    R_est, bg_est = static_alignment(imu)
    up_est, up_true = R_est.T @ [0, 0, 1], R_true.T @ [0, 0, 1]
    assert np.degrees(np.arccos(np.clip(up_est @ up_true, -1, 1))) < 0.1
    np.testing.assert_allclose(bg_est, bg, atol=3e-4)
    moving = ImuSamples(imu.t, imu.gyro, imu.accel + [3.0, 0, 0])
    assert static_alignment(moving) is None


@pytest.mark.parametrize("bad", [np.full((4, 4), np.nan), np.eye(3)])
def test_update_rejects_malformed_measurements(bad):
    from flockmap.fusion.errors import FusionError

    ekf = make_ekf()
    ekf.initialize(0.0, np.eye(4))
    with pytest.raises(FusionError):
        ekf.update(bad, R_MEAS)


def test_static_alignment_upside_down():
    f = np.array([0.0, 0.0, -GRAVITY_M_S2])  # z axis pointing down
    imu = ImuSamples(np.arange(50) / RATE, np.zeros((50, 3)), np.tile(f, (50, 1)))
    R, _ = static_alignment(imu)
    np.testing.assert_allclose(R @ f, [0, 0, GRAVITY_M_S2], atol=1e-9)


def test_predict_ignores_samples_after_the_target_time():
    ekf_a, ekf_b = make_ekf(), make_ekf()
    T0, v0 = circle_state(0.0)
    for e in (ekf_a, ekf_b):
        e.initialize(0.0, T0, v_world=v0)
    ekf_a.predict(circle_imu(0.0, 0.1), 0.1)
    ekf_b.predict(circle_imu(0.0, 0.3), 0.1)  # extra samples beyond t must not be integrated
    np.testing.assert_allclose(ekf_a.T_world_imu, ekf_b.T_world_imu, atol=1e-12)


def test_covariance_step_matches_numerical_jacobian():
    """The one-step error-state transition against finite differences of the nominal integration."""
    ekf = make_ekf()
    T0, v0 = circle_state(0.0)
    ekf.initialize(0.0, T0, v_world=v0)
    imu = circle_imu(0.0, 0.1, ba=np.array([0.05, 0.0, 0.0]), bg=np.array([0.0, 0.0, 0.01]))
    dts = np.diff(np.r_[0.0, imu.t])

    def propagate(dx):
        e = make_ekf()
        e.initialize(0.0, se3.make_T(T0[:3, :3] @ se3.so3_exp(dx[6:9]), T0[:3, 3] + dx[0:3]), v_world=v0 + dx[3:6])
        e.ba, e.bg = dx[9:12].copy(), dx[12:15].copy()
        e._imu_interval(dts, imu.gyro, imu.accel)
        return e

    base = propagate(np.zeros(15))
    F_num = np.zeros((15, 15))
    eps = 1e-6
    for j in range(15):
        dx = np.zeros(15)
        dx[j] = eps
        e = propagate(dx)
        F_num[0:3, j] = (e.p - base.p) / eps
        F_num[3:6, j] = (e.v - base.v) / eps
        F_num[6:9, j] = se3.so3_log(base.R.T @ e.R) / eps
        F_num[9:15, j] = np.r_[e.ba - base.ba, e.bg - base.bg] / eps
    ekf.P = np.zeros((15, 15))
    # F P F^T with P = e_j e_j^T recovers column j of F: use the identity to read F back
    F_code = np.zeros((15, 15))
    for j in range(15):
        e = make_ekf()
        e.initialize(0.0, T0, v_world=v0)
        e.P = np.zeros((15, 15))
        e.P[j, j] = 1.0
        e.params = EkfParams(ImuNoise(0.0, 0.0, 0.0, 0.0), 1.0, 3.0, 0.5, 0.999, 3)
        e._imu_interval(dts, imu.gyro, imu.accel)
        col = e.P[:, j] / max(np.sqrt(e.P[j, j]), 1e-30)
        F_code[:, j] = col
    # one linearisation over 0.1 s (0.05 rad of turn) is within ~0.006 of the exact Jacobian;
    # a missing coupling block (velocity <- gyro bias is ~0.012 here) would fall outside
    np.testing.assert_allclose(F_code, F_num, atol=7e-3)
    assert np.abs(F_num[3:6, 12:15]).max() > 0.01  # the test exercises that block


def test_adaptive_r_tracks_the_true_measurement_noise():
    """Windowed covariance matching: noise 5x the nominal sigma -> R scaled up by ~25."""
    from flockmap.fusion.adaptive import WindowedNoiseAdapter

    adapter = WindowedNoiseAdapter(window=60, min_samples=20)
    ekf = PoseEkf(EkfParams(ImuNoise(), 1.0, 3.0, 0.5, 0.9999999, 3), adapter=adapter)
    T0, v0 = circle_state(0.0)
    ekf.initialize(0.0, T0, v_world=v0)
    rng = np.random.default_rng(3)
    sigma_t, sigma_r = 0.01, np.radians(0.1)  # nominal (R_MEAS) ...
    for k in range(200):
        t = (k + 1) * 0.1
        ekf.predict(circle_imu(k * 0.1, t), t)
        noise = se3.from_rotvec_translation(rng.normal(0, 5 * sigma_r, 3), rng.normal(0, 5 * sigma_t, 3))
        ekf.update(circle_state(t)[0] @ noise, R_MEAS)  # ... but the truth is 5x larger
    lam = adapter.scales()
    assert 12 < lam[0] < 40 and 12 < lam[1] < 40, lam
    # inflate-only by default: a nominal R that is too large is left alone
    quiet = WindowedNoiseAdapter(window=30, min_samples=10)
    for _ in range(30):
        quiet.observe(np.full(6, 1e-4), np.eye(6) * 1e-9, np.eye(6) * 1e-2)
    np.testing.assert_allclose(quiet.scales(), [1.0, 1.0])


def test_nominal_integration_is_the_strapdown_step_by_step():
    """The compiled loop against the definition, one sample at a time: a_world = R a + g,
    p += v dt + a_world dt^2 / 2, v += a_world dt, R = R exp(w dt); with the poses after each step."""
    from flockmap.fusion.propagation import integrate_nominal

    rng = np.random.default_rng(4)
    n = 25
    dts = rng.uniform(0.004, 0.006, n)
    w, a = rng.normal(0.0, 0.5, (n, 3)), rng.normal([0.0, 0.0, 9.81], 1.0, (n, 3))
    w[3] = 0.0  # a sample without rotation
    g = np.array([0.0, 0.0, -9.81])
    p0, v0, R0 = np.array([1.0, 2.0, 0.5]), np.array([3.0, -1.0, 0.2]), se3.so3_exp(np.array([0.1, -0.2, 0.3]))
    poses = []
    p1, v1, R1 = integrate_nominal(p0, v0, R0, dts, w, a, g, poses)
    p, v, R = p0.copy(), v0.copy(), R0.copy()
    for i in range(n):
        a_world = R @ a[i] + g
        p = p + v * dts[i] + 0.5 * dts[i] ** 2 * a_world
        v = v + a_world * dts[i]
        R = R @ se3.so3_exp(w[i] * dts[i])
        np.testing.assert_allclose(poses[i], se3.make_T(R, p), rtol=0, atol=1e-12)
    np.testing.assert_allclose(p1, p, rtol=0, atol=1e-12)
    np.testing.assert_allclose(v1, v, rtol=0, atol=1e-12)
    np.testing.assert_allclose(R1, R, rtol=0, atol=1e-12)
    assert len(poses) == n


def test_compiled_covariance_step_is_the_numpy_one():
    """propagation.covariance_step against F and Q built block by block in numpy with filterpy's
    predict (what the filter did before it was compiled)."""
    from filterpy.kalman import predict

    from flockmap.fusion.propagation import covariance_step

    rng = np.random.default_rng(11)
    A = rng.normal(size=(15, 15))
    P = A @ A.T + 15 * np.eye(15)
    R0 = se3.so3_exp(rng.normal(size=3))
    for w in (rng.normal(size=3), np.array([1e-9, 0.0, 0.0])):  # a turn, and next to no rotation
        a, T, var = rng.normal(size=3) * 3, 0.1, (4e-4, 3e-5, 2e-6, 1e-7)
        Ra, I3 = R0 @ se3.skew(a), np.eye(3)
        F = np.eye(15)
        F[0:3, 3:6], F[0:3, 6:9], F[0:3, 9:12], F[0:3, 12:15] = I3 * T, -0.5 * Ra * T * T, -0.5 * R0 * T * T, Ra * T**3 / 6
        F[3:6, 6:9], F[3:6, 9:12], F[3:6, 12:15] = -Ra * T, -R0 * T, 0.5 * Ra * T * T
        F[6:9, 6:9], F[6:9, 12:15] = se3.so3_exp(w * T).T, -se3.right_jacobian(w * T) * T
        Q = np.zeros((15, 15))
        Q[0:3, 0:3], Q[0:3, 3:6], Q[3:6, 0:3] = I3 * var[0] * T**3 / 3, I3 * var[0] * T**2 / 2, I3 * var[0] * T**2 / 2
        Q[3:6, 3:6], Q[6:9, 6:9], Q[9:12, 9:12], Q[12:15, 12:15] = I3 * var[0] * T, I3 * var[1] * T, I3 * var[2] * T, I3 * var[3] * T
        _, expected = predict(np.zeros(15), P, F, Q)
        np.testing.assert_allclose(covariance_step(P, R0, w, a, T, *var), expected, rtol=1e-12, atol=1e-12)
