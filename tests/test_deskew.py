"""Motion distortion (issue 11): the simulator's rolling sweep, its per-point times, and deskewing
with the IMU's motion inside the sweep against the simulator's undistorted truth."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from conftest import simulate_motion_distorted
from fingerprint import assert_fingerprint
from flockmap.cli import main
from flockmap.config import load_config
from flockmap.datasets.registry import open_dataset
from flockmap.fusion.propagation import sweep_poses
from flockmap.geometry import se3
from flockmap.pipeline import run_dataset
from flockmap.registration.deskew import deskew, deskew_with_poses
from flockmap.simulator import build_scenario, simulate
from flockmap.simulator.imu import G_WORLD, ImuModel, sample_times

TINY = {"size": 50, "seed": 3, "lidar": {"beams": 8, "columns": 128}, "stationary_s": 0.1}

# a tiny simulation (TINY, 4 scans) as the code before motion distortion existed (commit 096ffc8)
# wrote it: without the flag the output must stay the same (tests/fingerprint.py: every file's
# sha256, the scans' point counts and range sums, which the raycaster's rounding differs in by CPU)
FINGERPRINT_BEFORE = {
    "groundtruth.txt": "7654e3bb99542fdb4f99e8c742ed0df66cd3b3542c3352e1d15e02540c6a4f4e",
    "imu.csv": "1dab4a389711e2544c0de75add3bd73c7e5b56b98b6ca1fcaa51cd861ad7d28f",
    "meta.yaml": "944b7975dfb5dc046c0acc30e2b933ed0c29950e6903b8b6809509ab3c0429b0",
    "scans/000000.bin": [847, 6973.1721],
    "scans/000001.bin": [847, 6972.7842],
    "scans/000002.bin": [847, 6973.2765],
    "scans/000003.bin": [848, 6961.2297],
    "times.txt": "7b8e1dfde2b299d40028739f9dee55faf2d7a6bdd92bce7b91de0322eff04f7d",
    "world.ply": "7f59a96b68cbbfea1a4fe00b7bf34e207c69a6534467d9b8a64b909d21c2d807",
}


def tiny_cfg(**over):
    return load_config(overrides={"simulator": {**TINY, **over}}).simulator


def test_without_motion_distortion_the_output_is_unchanged(tmp_path):
    simulate(tiny_cfg(), tmp_path / "a", max_frames=4, progress=False)
    assert_fingerprint(tmp_path / "a", FINGERPRINT_BEFORE)
    # a distorted run into the same folder, then a plain one again: back to the same bytes
    simulate(tiny_cfg(motion_distortion=True), tmp_path / "a", max_frames=4, progress=False)
    assert (tmp_path / "a" / "point_times").is_dir()
    simulate(tiny_cfg(), tmp_path / "a", max_frames=4, progress=False)
    assert_fingerprint(tmp_path / "a", FINGERPRINT_BEFORE)


@pytest.fixture(scope="module")
def distorted(tmp_path_factory) -> Path:
    return simulate_motion_distorted(tmp_path_factory, 12)


def test_rolling_sweep_times_run_in_azimuth_order_over_one_period(distorted, tmp_path):
    out = distorted
    period, columns = 0.1, 1024
    frames = list(open_dataset(out, load_config().dataset))
    assert len(frames) == 12
    for f in frames:
        s = f.point_times
        assert s.shape == (len(f.points),) and s.max() <= 0.0
        az = np.mod(np.arctan2(f.points[:, 1], f.points[:, 0]), 2 * np.pi)
        assert np.all(np.diff(s[np.argsort(az, kind="stable")]) >= -1e-7)  # fired in azimuth order
        # one period: the first column (n - 1) / n periods before the stamp, the last at it
        assert s.max() - s.min() == pytest.approx(period * (columns - 1) / columns, abs=2 * period / columns)
    # the robot stands still for the first second: a rolling scan then equals the instantaneous one
    sc = build_scenario(load_config(overrides={"simulator": {"size": 50, "seed": 3}}).simulator)
    np.testing.assert_allclose(frames[0].points, sc.scan(0).points, atol=1e-5)
    assert main(["simulate", "--sensor", "rgbd", "--motion-distortion", "--out", str(tmp_path / "r")]) == 1
    # the mapper deskews every frame after the first with the IMU, or not at all when told so
    for mode, expected in (("imu", len(frames) - 1), ("none", 0)):
        cfg = load_config(overrides={"preprocess": {"deskew": mode}})
        stats = run_dataset(open_dataset(out, cfg.dataset), cfg, progress=False).stats
        assert stats.deskewed == stats.deskewed_imu == expected


def _sweep(scenario, k: int):
    """A noise-free rolling scan ``k``, its point times, and the truth: every point in the LiDAR
    frame of the stamp (what an instantaneous sensor at the stamp would have measured)."""
    t = k / scenario.cfg.rate_hz
    scan, s = scenario.rolling_scan(k, noise=False)
    T_world_then = scenario.T_world_lidar(t + s)
    world = np.einsum("nij,nj->ni", T_world_then[:, :3, :3], scan.points) + T_world_then[:, :3, 3]
    truth = se3.transform_points(se3.inv(scenario.T_world_lidar(np.array([t]))[0]), world)
    return t, scan.points, s, truth


@pytest.mark.parametrize("where", ["speeding up", "turning into a corner"])
def test_imu_deskew_lands_within_a_millimetre_and_beats_constant_velocity(where):
    sc = build_scenario(load_config(overrides={"simulator": {"size": 50, "seed": 3}}).simulator)
    rate = sc.cfg.rate_hz
    t_grid = np.arange(1.0, 30.0, 1.0 / rate)
    st = sc.trajectory.state(t_grid)
    if where == "speeding up":  # the largest acceleration on a straight
        score = np.linalg.norm(st.acceleration, axis=1) * (np.abs(st.yaw_rate) < 0.05)
    else:  # the largest change of the turn rate
        score = np.abs(np.gradient(st.yaw_rate, t_grid))
    k = int(round(t_grid[np.argmax(score)] * rate))
    t, points, s, truth = _sweep(sc, k)
    dt = 1.0 / rate

    # constant velocity, as the mapper has it: the last frame-to-frame motion (k-2 -> k-1)
    T_prev2, T_prev = sc.T_world_lidar(np.array([t - 2 * dt, t - dt]))
    cv = deskew(points, s, se3.relative(T_prev2, T_prev), dt)

    # the IMU: ideal 200 Hz samples of the frame interval, the state at the previous frame
    imu = ImuModel.ideal(sc.trajectory, sample_times(200.0, t + 0.5))
    prev = sc.trajectory.state(np.array([t - dt]))
    times, T_world_imu = sweep_poses(t - dt, prev.T_world_body[0], prev.velocity[0], np.zeros(3), np.zeros(3),
                                     G_WORLD, imu.between(t - dt - 0.01, t), t, max_gap=0.05)
    T_lidar_imu = se3.inv(sc.T_imu_lidar)
    T_now_knot = T_lidar_imu @ se3.inv(T_world_imu[-1]) @ T_world_imu @ sc.T_imu_lidar
    fused = deskew_with_poses(points, s, times - t, T_now_knot)

    err = {name: np.linalg.norm(p - truth, axis=1) for name, p in (("raw", points), ("cv", cv), ("imu", fused))}
    assert err["raw"].max() > 0.1  # the sweep is smeared by decimetres
    assert err["imu"].max() < 0.002  # within a few mm of the undistorted truth
    assert err["imu"].max() < 0.2 * err["cv"].max()  # and far better than constant velocity


def test_deskew_experiment_runs_every_variant(distorted, tmp_path, capsys):
    out = tmp_path / "dk"
    assert main(["experiment", "deskew", str(distorted), "--frames", "8", "--out", str(out)]) == 0
    s = json.loads((out / "deskew.json").read_text())
    runs = {(r["system"], r["deskew"]): r for r in s["runs"]}
    assert set(runs) == {("flockmap", "none"), ("flockmap", "constant-velocity"), ("flockmap", "imu"),
                         ("kiss-icp", "none"), ("kiss-icp", "constant-velocity")}
    assert runs["flockmap", "imu"]["deskewed_with_imu"] == 7 and runs["flockmap", "none"]["deskewed_frames"] == 0
    assert all(r["frames"] == 8 and r["fps"] > 0 for r in s["runs"])  # (a robot at rest: no ATE to align)
    assert (out / "deskew.md").is_file() and "kiss-icp" in capsys.readouterr().out
    # data without per-point times: one line, exit 1
    plain = tmp_path / "plain"
    simulate(tiny_cfg(), plain, max_frames=4, progress=False)
    assert main(["experiment", "deskew", str(plain), "--out", str(tmp_path / "x")]) == 1
    assert "no per-point times" in capsys.readouterr().err


def test_sweep_poses_refuse_an_imu_gap_and_match_the_filter_prediction():
    from flockmap.fusion.ekf import EkfParams, PoseEkf
    from flockmap.fusion.imu import ImuSamples

    t = np.arange(1, 21) * 0.005  # 200 Hz over (0, 0.1]
    imu = ImuSamples(t, np.tile([0.0, 0.0, 0.5], (20, 1)), np.tile([1.0, 0.0, 9.80665], (20, 1)))
    ekf = PoseEkf(EkfParams())
    ekf.initialize(0.0, np.eye(4), v_world=np.array([2.0, 0.0, 0.0]))
    times, T_world_imu = ekf.sweep_poses(imu, 0.1)
    assert len(times) == 21 and times[0] == 0.0 and times[-1] == pytest.approx(0.1)
    assert ekf.t == 0.0  # the filter itself is untouched
    pred = ekf.predict(imu, 0.1)
    np.testing.assert_allclose(T_world_imu[-1], pred.T_world_imu, atol=1e-12)  # constant rates: the same
    gap = ImuSamples(t[[0, 1, 18, 19]], imu.gyro[:4], imu.accel[:4])
    ekf.initialize(0.0, np.eye(4))
    assert ekf.sweep_poses(gap, 0.1, max_imu_gap=0.02) is None  # the mapper then deskews at constant velocity


def test_screw_power_matches_the_matrix_exponential():
    import scipy.linalg

    rng = np.random.default_rng(5)
    for _ in range(10):
        T = se3.random_T(rng, max_angle=2.5, max_trans=3.0)
        alpha = rng.uniform(-2.0, 2.0, 6)
        ref = np.array([scipy.linalg.expm(a * np.real(scipy.linalg.logm(T))) for a in alpha])
        np.testing.assert_allclose(se3.screw_power(T, alpha), ref, atol=1e-9)
    np.testing.assert_allclose(se3.screw_power(T, [-1.0, 0.0, 1.0]), [se3.inv(T), np.eye(4), T], atol=1e-12)


def test_deskew_with_poses_matches_per_point_interpolation():
    """The compiled pass against the definition: each point at the pose interpolated at its own
    time (se3.interpolate), for two time patterns."""
    rng = np.random.default_rng(11)
    points = rng.uniform(-30.0, 30.0, (500, 3))
    knot_times = np.linspace(-0.1, 0.0, 6)
    T_now_knot = np.array([se3.from_rotvec_translation(np.array([0.0, 0.02, 0.3]) * s, np.array([8.0, 0.5, 0.1]) * s)
                           for s in knot_times])
    times = np.round(rng.uniform(-0.1, 0.0, len(points)), 3)  # a few hundred distinct firing times

    def reference(t_points):
        out = np.empty_like(points)
        for m, (p, s) in enumerate(zip(points, t_points)):
            j = int(np.clip(np.searchsorted(knot_times, s, side="right") - 1, 0, len(knot_times) - 2))
            alpha = (s - knot_times[j]) / (knot_times[j + 1] - knot_times[j])
            T = se3.interpolate(T_now_knot[j], T_now_knot[j + 1], np.array([alpha]))[0]
            out[m] = se3.transform_points(T, p[None])[0]
        return out

    np.testing.assert_allclose(deskew_with_poses(points, times, knot_times, T_now_knot), reference(times),
                               rtol=0, atol=1e-12)
    times[:250] = -0.05
    np.testing.assert_allclose(deskew_with_poses(points, times, knot_times, T_now_knot), reference(times),
                               rtol=0, atol=1e-12)


@pytest.mark.parametrize("times", [
    np.round(np.random.default_rng(2).uniform(-0.1, 0.0, 5000), 4),  # repeated firing times, any order
    np.random.default_rng(3).uniform(-1.0, 1.0, 1000),  # all distinct
    np.random.default_rng(4).permutation(np.repeat(np.arange(7.0), 100)),
    np.array([0.0, -0.0, 1e-300, -0.0, 0.0]),  # -0.0 equals 0.0, as in np.unique
    np.array([3.0]),
    np.zeros(0),
], ids=["repeated", "distinct", "seven", "signed-zero", "one", "empty"])
def test_distinct_times_are_numpys_unique(times):
    from flockmap.registration.deskew import _distinct

    values, inverse = _distinct(times)
    expected, expected_inverse = np.unique(times, return_inverse=True)
    np.testing.assert_array_equal(values, expected)
    np.testing.assert_array_equal(inverse, expected_inverse.reshape(-1))
