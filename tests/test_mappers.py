"""The per-frame library API: ``flockmap.LidarMapper`` and ``flockmap.RgbdMapper`` fed by the
caller's own loop, against simulator ground truth, the batch pipeline and bad input.

(The RGB-D mapper on the simulated room is in test_rgbd_pipeline.py, beside its fixture.)
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import scipy.linalg
import pytest

import flockmap
from flockmap.datasets.registry import open_dataset
from flockmap.errors import FlockmapError
from flockmap.evaluation.metrics import evaluate
from flockmap.geometry import se3
from flockmap.io.trajectory import Trajectory, read_tum
from flockmap.mappers.common import ALIGNMENT_WINDOW_S
from flockmap.pipeline import run_dataset
from flockmap.registration.deskew import deskew
from flockmap.simulator import build_scenario, simulate

FRAMES = 80


@pytest.fixture(scope="module")
def sim_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim") / "sim50"
    simulate(flockmap.load_config().simulator, out, max_frames=FRAMES, progress=False)
    return out


def _imu_array(samples) -> np.ndarray:
    return np.column_stack([samples.t, samples.gyro, samples.accel])


def test_lidar_mapper_tracks_the_simulator_from_bare_arrays():
    """No dataset, no IMU: scans straight from the simulator's ray caster, one call each."""
    cfg = flockmap.load_config()
    scen = build_scenario(cfg.simulator)
    times = scen.scan_times(FRAMES)
    mapper = flockmap.LidarMapper()
    live = [mapper.register_frame(scen.scan(k).points, t) for k, t in enumerate(times)]
    assert all(T.shape == (4, 4) and se3.is_rigid(T) for T in live)
    traj = mapper.finish()
    assert len(traj) == FRAMES and not mapper.use_imu
    gt = Trajectory(scen.T_world_lidar(times), times)
    ev = evaluate(gt, traj)
    assert ev.ate.rmse < 0.03 and ev.rpe_trans_rmse < 0.02, ev.to_json()  # measured: 0.011 m, 0.0096 m
    assert len(mapper.map_points()) > 10_000


def test_streaming_with_imu_arrays_equals_the_batch_run(sim_dir, tmp_path):
    """(N, 7) IMU arrays from a user's loop give what ``flockmap run`` computes; ``save`` writes its files."""
    cfg = flockmap.load_config()
    batch = run_dataset(open_dataset(sim_dir, cfg.dataset), cfg, progress=False)
    ds = open_dataset(sim_dir, cfg.dataset)
    info = ds.info
    mapper = flockmap.LidarMapper(cfg, T_imu_sensor=info.T_imu_sensor, imu_noise=info.imu_noise)
    for k, frame in enumerate(ds):
        t = frame.timestamp
        imu = info.imu.between(t - ALIGNMENT_WINDOW_S, t + ALIGNMENT_WINDOW_S) if k == 0 else frame.imu
        mapper.register_frame(frame.points, t, imu=_imu_array(imu))
    traj = mapper.finish()
    assert mapper.use_imu and mapper.gravity_aligned
    np.testing.assert_allclose(traj.poses, batch.trajectory.poses, atol=1e-6)
    report = mapper.save(tmp_path / "out", ground_truth=batch.gt, snapshot=False)
    for name in ("trajectory_tum.txt", "trajectory_kitti.txt", "map.ply", "report.json", "config.yaml"):
        assert (tmp_path / "out" / name).is_file(), name
    assert json.loads((tmp_path / "out" / "report.json").read_text())["ate"]["rmse"] == report["ate"]["rmse"] < 0.05
    np.testing.assert_allclose(read_tum(tmp_path / "out" / "trajectory_tum.txt").poses, traj.poses, atol=1e-6)


def test_deskew_undoes_a_constant_velocity_sweep():
    """Points seen over a 0.1 s sweep from a moving sensor land where a still sensor sees them."""
    rng = np.random.default_rng(0)
    world = rng.uniform(-30, 30, (2000, 3))
    dt = 0.1
    T_prev_curr = se3.from_rotvec_translation([0.0, 0.02, 0.3], [1.2, 0.1, 0.0])  # 12 m/s, 17 deg/s
    s = rng.uniform(-dt, 0.0, len(world))  # each point's time from the scan's timestamp
    # constant velocity is a constant twist: T_sensor(t)_sensor(t + s) = expm(s / dt logm(T_prev_curr))
    twist = np.real(scipy.linalg.logm(T_prev_curr))
    T_then = np.array([scipy.linalg.expm(si / dt * twist) for si in s])
    measured = np.einsum("nij,nj->ni", np.linalg.inv(T_then)[:, :3, :3], world) + np.linalg.inv(T_then)[:, :3, 3]
    assert np.abs(measured - world).max() > 0.3  # the sweep is smeared by decimetres
    np.testing.assert_allclose(deskew(measured, s, T_prev_curr, dt), world, atol=2e-4)  # 21 knots on the arc


@pytest.mark.parametrize("points, timestamp, imu, message", [
    (np.zeros((10, 2)), 0.2, None, r"shape \(N, 3\)"),
    (np.full((10, 3), np.nan), 0.2, None, "non-finite"),
    (np.ones((10, 3)), 0.05, None, "not after the previous"),
    (np.ones((10, 3)), float("nan"), None, "not finite"),
    (np.ones((10, 3)), 0.2, np.zeros((5, 6)), r"shape \(N, 7\)"),
])
def test_bad_frames_get_one_clear_error(points, timestamp, imu, message):
    mapper = flockmap.LidarMapper()
    mapper.register_frame(np.random.default_rng(0).uniform(-20, 20, (3000, 3)), 0.1)
    with pytest.raises(FlockmapError, match=message):
        mapper.register_frame(points, timestamp, imu=imu)
    assert len(mapper.trajectory) == 1  # nothing half-registered


def test_finish_closes_the_mapper():
    mapper = flockmap.LidarMapper()
    with pytest.raises(FlockmapError, match="before any frame"):
        mapper.finish()
    mapper.register_frame(np.random.default_rng(0).uniform(-20, 20, (3000, 3)), 0.0)
    assert len(mapper.finish()) == 1
    with pytest.raises(FlockmapError, match="after finish"):
        mapper.register_frame(np.ones((10, 3)), 1.0)


def test_imu_after_an_imu_less_start_is_refused_and_changes_nothing():
    mapper = flockmap.LidarMapper()
    scan = np.random.default_rng(0).uniform(-20, 20, (3000, 3))
    mapper.register_frame(scan, 0.0)  # no IMU: the mapper runs LiDAR-only
    stats = dataclasses.asdict(mapper.stats)
    with pytest.raises(FlockmapError, match="the first frame came without it"):
        mapper.register_frame(scan, 0.1, imu=np.c_[[0.03, 0.06, 0.09], np.zeros((3, 5)), np.full(3, 9.81)])
    assert len(mapper.trajectory) == 1 and dataclasses.asdict(mapper.stats) == stats


def test_scan_clock_removes_stamp_jitter_and_keeps_real_gaps():
    """10 Hz stamps with +-5 ms of jitter and 10% of the scans lost: the fitted clock is within
    about a millisecond of the true scan times, every lost scan still leaves its gap, and a change
    of rate is honoured (a new fit) instead of being bent onto the old line."""
    from flockmap.mappers.common import ScanClock

    rng = np.random.default_rng(5)
    true = np.arange(400) / 10.0
    keep = np.ones(len(true), bool)
    keep[rng.choice(np.arange(1, len(true)), 40, replace=False)] = False
    true = np.r_[true[keep], true[keep][-1] + np.arange(1, 101) / 20.0]  # then 20 Hz
    stamps = true + rng.uniform(-0.005, 0.005, len(true))
    clock = ScanClock(100)
    fitted = np.array([clock.correct(t) for t in stamps])
    assert np.all(np.diff(fitted) > 0)
    err = np.abs(fitted - true)
    steady = np.r_[np.arange(30, 360), np.arange(390, len(true))]  # once each fit has 30 scans
    assert np.sqrt(np.mean(err[steady] ** 2)) < 0.0015, np.sqrt(np.mean(err[steady] ** 2))  # measured 1.0 ms
    assert np.sqrt(np.mean((stamps - true)[steady] ** 2)) > 0.0025  # the jitter it removed
    assert err.max() < 0.02  # never worse than the jitter plus a fraction of a period
    gaps = np.diff(fitted[30:360])
    assert np.all(np.abs(np.round(gaps / 0.1) - gaps / 0.1) < 0.05)  # whole periods, the lost scans included
    assert (np.round(gaps / 0.1) == 2).sum() >= 25
    assert ScanClock(0).correct(1.2345) == 1.2345  # off: the stamps as given


def test_stamp_jitter_is_absorbed_by_the_scan_clock(sim_dir):
    """+-5 ms of jitter on every scan stamp (the faults experiment's): on the fitted clock the run
    stays within 1.25x of the clean ATE; fed the stamps as given it does not (measured on 80
    frames of the 50 m world: clean 4.6 mm, jittered 4.5-4.8 mm with the clock, 8.7-8.8 mm
    without it)."""
    from flockmap.experiments.faults import inject

    def ate(window: int, jitter: bool) -> float:
        cfg = flockmap.load_config(overrides={"dataset": {"scan_clock_window": window}})
        ds = open_dataset(sim_dir, cfg.dataset)
        if jitter:
            ds = inject(ds, "timestamp-jitter-5ms", np.random.default_rng(3))
        res = run_dataset(ds, cfg, progress=False)
        return evaluate(res.gt, res.trajectory).ate.rmse

    clean = ate(100, False)
    assert ate(100, True) < 1.25 * clean
    assert ate(0, True) > 1.4 * clean  # what the clock removes


def _fed_mapper(sim_dir, cfg, corrupt=None):
    """A LidarMapper fed the dataset frame by frame; ``corrupt(k, points) -> points`` edits scans."""
    ds = open_dataset(sim_dir, cfg.dataset)
    info = ds.info
    mapper = flockmap.LidarMapper(cfg, T_imu_sensor=info.T_imu_sensor, imu_noise=info.imu_noise)
    sizes = []
    for k, frame in enumerate(ds):
        t = frame.timestamp
        imu = info.imu.between(t - ALIGNMENT_WINDOW_S, t + ALIGNMENT_WINDOW_S) if k == 0 else frame.imu
        points = frame.points if corrupt is None else corrupt(k, frame.points)
        mapper.register_frame(points, t, imu=_imu_array(imu))
        sizes.append(mapper._odom.map.size())
    return mapper, sizes


def test_the_filter_is_as_confident_as_its_registrations(sim_dir):
    """The odometry updates' R is what the scan-to-map registration's error is (a few mm, a few
    hundredths of a degree), so the NIS approaches a consistent 6-dof filter's (chi-square median
    5.35). With R floors of 2 cm / 0.2 deg (ten times that error) the filter followed the IMU's
    prediction instead of the registration, and the local map, grown at the fused poses, drifted
    with the prediction's errors. Measured on the 50 m world (550 scans): NIS median 0.22 -> 3.7,
    front-end ATE 0.034 -> 0.012 m. On these first 80 scans (the standstill, the ramp; the filter's
    covariance still settling): NIS median 0.023 with the old floors, 0.35 with the new."""
    mapper, _ = _fed_mapper(sim_dir, flockmap.load_config())
    nis = np.array(mapper.stats.nis)
    assert len(nis) == FRAMES - 1 and mapper.stats.nis_rejections == 0
    assert 0.2 < np.median(nis) < 12.0, np.median(nis)


def test_without_loops_the_map_as_built_is_the_rebuilt_one(sim_dir):
    """No loop in 80 scans: the final optimisation leaves every keyframe where it entered the map,
    so ``finish`` keeps the map as built (no rebuild), and it is the rebuild's map point for point
    (to the last bits of the poses' floats)."""
    mapper, _ = _fed_mapper(sim_dir, flockmap.load_config())
    mapper.finish()
    backend = mapper._kmap.backend
    assert backend.stats.loops_accepted == 0 and len(backend.keyframes) > 3 and backend.map_is_current
    built = mapper.map_points().copy()
    mapper._kmap._rebuild(mapper._gate)
    rebuilt = mapper.map_points()

    def rows(p):
        return p[np.lexsort(p.T)]

    assert len(built) == len(rebuilt) > 10_000
    np.testing.assert_allclose(rows(built), rows(rebuilt), rtol=0, atol=1e-9)  # the poses agree to 1e-15 m
