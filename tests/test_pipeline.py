"""The LiDAR-inertial front end against simulator ground truth, and the CLI end to end."""

from __future__ import annotations

import json
import logging
import shutil
from pathlib import Path

import numpy as np
import pytest
import yaml

from flockmap.cli import main
from flockmap.config import load_config
from flockmap.datasets.registry import open_dataset
from flockmap.mappers.lidar import odometry_params
from flockmap.pipeline import run_dataset
from flockmap.simulator import build_scenario, simulate
from flockmap.geometry import se3
from flockmap.registration.odometry import LidarOdometry

FRAMES = 120  # 12 s: the 1 s standstill, the ramp, a straight and a first corner


@pytest.fixture(scope="module")
def sim_dir(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("sim") / "sim50"
    simulate(load_config().simulator, out, max_frames=FRAMES, progress=False)
    return out


def _run(path: Path, overrides: dict | None = None):
    cfg = load_config(None, overrides or {})
    return run_dataset(open_dataset(path, cfg.dataset), cfg, progress=False), cfg


def test_odometry_recovers_a_known_transform_from_a_perturbed_start():
    cfg = load_config()
    scen = build_scenario(cfg.simulator)
    k0, k1 = 60, 63  # 0.3 s apart, past the ramp
    T_w_l0, T_w_l1 = scen.T_world_lidar(np.array([k0, k1]) / cfg.simulator.rate_hz)
    odom = LidarOdometry(odometry_params(cfg))
    odom.update_map(odom.prepare(scen.scan(k0).points), T_w_l0)
    scan1 = odom.prepare(scen.scan(k1).points)
    guess = T_w_l1 @ se3.from_rotvec_translation([0.0, 0.0, np.radians(3.0)], [0.4, -0.3, 0.05])
    result = odom.register(scan1, guess)
    assert result.converged and result.fitness > 0.8
    trans, rot = se3.pose_error(T_w_l1, result.T_target_source)
    # one sparse scan as the map: a few cm (the pipeline's accumulated map does better, below)
    assert trans < 0.06 and rot < 0.5, (trans, rot)
    assert trans < 0.1 * se3.pose_error(T_w_l1, guess)[0]
    assert np.all(np.linalg.eigvalsh(result.information) > 0)  # well-conditioned in this street
    # the one-call facade (register, then map with the registered pose) gives the same answer
    odom2 = LidarOdometry(odometry_params(cfg))
    odom2.update_map(odom2.prepare(scen.scan(k0).points), T_w_l0)
    facade = odom2.register_frame(scen.scan(k1).points, guess)
    np.testing.assert_allclose(facade.T_target_source, result.T_target_source, atol=1e-6)
    assert len(odom2.map) > len(odom.map)  # and it grew the map


def test_empty_map_is_an_explicit_failure_not_identity():
    odom = LidarOdometry(odometry_params(load_config()))
    scan = odom.prepare(np.random.default_rng(0).uniform(-20, 20, (2000, 3)))
    result = odom.register(scan, se3.make_T(t=[1.0, 2.0, 3.0]))
    assert not result.converged and "empty" in result.reason


def test_fused_run_stays_close_to_ground_truth(sim_dir):
    result, _ = _run(sim_dir)
    assert result.frames == FRAMES
    assert result.stats.registration_failures == 0 and result.stats.nis_rejections <= 2
    from flockmap.evaluation.metrics import evaluate

    ev = evaluate(result.gt, result.trajectory)
    assert ev.ate.rmse < 0.05, ev.to_json()
    assert ev.rpe_trans_rmse < 0.01 and ev.rpe_rot_rmse_deg < 0.1
    assert len(result.voxel_map) > 10_000
    # gravity alignment: the fused world's z axis is the simulator's (both are gravity-up)
    z_est = result.trajectory.poses[-1][:3, :3] @ [0, 0, 1]
    z_gt = result.gt.poses[-1][:3, :3] @ [0, 0, 1]
    assert np.degrees(np.arccos(np.clip(z_est @ z_gt, -1, 1))) < 0.5


def test_without_imu_it_runs_on_constant_velocity(sim_dir):
    result, _ = _run(sim_dir, {"ekf": {"use_imu": False}})
    from flockmap.evaluation.metrics import evaluate

    ev = evaluate(result.gt, result.trajectory)
    assert result.stats.registration_failures == 0
    assert ev.ate.rmse < 0.15, ev.to_json()


def test_imu_gaps_are_bridged_and_logged(sim_dir, tmp_path, caplog):
    gappy = tmp_path / "gappy"
    shutil.copytree(sim_dir, gappy)
    lines = (gappy / "imu.csv").read_text().splitlines()
    t_ns = np.array([int(line.split(",")[0]) for line in lines[1:]])
    hole = (t_ns > 6.02e9) & (t_ns < 6.33e9)  # 0.3 s without IMU, mid-run
    (gappy / "imu.csv").write_text("\n".join([lines[0]] + [l for l, h in zip(lines[1:], hole) if not h]) + "\n")
    assert main(["inspect", str(gappy)]) == 1  # a gap is an error unless allowed
    with caplog.at_level(logging.WARNING):
        result, _ = _run(gappy, {"dataset": {"allow_imu_gaps": True}})
    assert result.stats.constant_velocity_predictions >= 1
    assert any("constant-velocity" in r.message for r in caplog.records)
    from flockmap.evaluation.metrics import evaluate

    assert evaluate(result.gt, result.trajectory).ate.rmse < 0.1


# ------------------------------------------------------------------------------ CLI end to end


def test_cli_run_writes_every_output(sim_dir, tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["run", str(sim_dir), "--out", str(out), "--no-progress"]) == 0
    for name in ["trajectory_tum.txt", "trajectory_kitti.txt", "map.ply", "snapshot.png", "report.json", "config.yaml"]:
        assert (out / name).is_file(), name
    report = json.loads((out / "report.json").read_text())
    assert report["frames"] == FRAMES and report["fps"] > 0
    # the process's peak RSS (getrusage, MiB): Open3D alone is > 100 MiB; never above the peak now
    from flockmap.export.results import peak_rss_mib

    assert 100 < report["peak_rss_mib"] <= peak_rss_mib()
    assert report["map"]["points"] > 10_000 and report["ate"]["rmse"] < 0.05
    kf = report["keyframes"]  # a short straight drive: no place is revisited
    assert kf["count"] == report["loops"]["keyframes"] > 0 and kf["revisits"] == 0 and kf["stored_mib"] > 0
    assert set(report["rpe"]) == {"trans_rmse", "rot_rmse_deg", "delta"}
    # the occupancy grid of the map, in map_server's convention, as the report says
    from flockmap.mapping.occupancy import read_map_server

    grid = read_map_server(out / "occupancy.yaml")
    assert report["occupancy"]["rays_from"] == "keyframe scans" and (out / "occupancy.png").is_file()
    assert grid.counts() == {k: report["occupancy"][k] for k in ("occupied", "free", "unknown")}
    assert report["occupancy"]["free"] > 10 * report["occupancy"]["occupied"] > 0
    # the resolved config loads back as it is
    assert load_config(out / "config.yaml") == load_config()
    # the written trajectory evaluates to the same ATE through the evaluate command
    capsys.readouterr()
    assert main(["evaluate", str(sim_dir / "groundtruth.txt"), str(out / "trajectory_tum.txt"), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["ate"]["rmse"] == pytest.approx(report["ate"]["rmse"], rel=1e-6)


def test_cli_render_is_not_blank(sim_dir, tmp_path):
    import matplotlib.image as mpimg

    out = tmp_path / "run"
    assert main(["run", str(sim_dir), "--out", str(out), "--no-progress", "--no-snapshot"]) == 0
    png = tmp_path / "oblique.png"
    assert main(["render", str(out / "map.ply"), "--out", str(png), "--trajectory",
                 str(out / "trajectory_tum.txt"), "--view", "oblique"]) == 0
    img = mpimg.imread(png)[..., :3]
    assert img.shape[0] > 400 and img.std() > 0.05  # a map, not a blank canvas
    assert (np.abs(img - 1.0).sum(axis=-1) > 0.3).mean() > 0.05  # >5% of the pixels are not white


def test_cli_compare_and_bad_config(sim_dir, tmp_path, capsys):
    out = tmp_path / "cmp"
    assert main(["compare", str(sim_dir), "--out", str(out), "--no-progress"]) == 0
    summary = json.loads((out / "compare.json").read_text())
    assert set(summary["systems"]) == {"flockmap", "flockmap-lidar-only", "kiss-icp"}
    for s in summary["systems"].values():
        assert s["frames"] == FRAMES and s["fps"] > 0 and s["ate_rmse_m"] is not None
    assert (out / "trajectories.png").is_file() and "kiss-icp" in (out / "compare.md").read_text()
    capsys.readouterr()
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump({"odometry": {"threshold_min": 3.0}}))
    assert main(["run", str(sim_dir), "--config", str(bad), "--out", str(tmp_path / "x")]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "threshold_min <= threshold_initial" in err[0] and str(bad) in err[0]


def test_cli_run_names_a_corrupt_scan(sim_dir, tmp_path, capsys):
    broken = tmp_path / "broken"
    shutil.copytree(sim_dir, broken)
    scan = broken / "scans" / "000050.bin"
    scan.write_bytes(scan.read_bytes()[:-6])
    assert main(["run", str(broken), "--out", str(tmp_path / "o"), "--no-progress"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "000050.bin" in err[0] and "multiple of 16" in err[0]
    assert not (tmp_path / "o" / "map.ply").exists()  # nothing half-written


def test_cli_compare_on_real_kitti(shared_data, tmp_path):
    kitti = shared_data / "kitti_odometry_00_scans_1-10"
    if not kitti.is_dir():
        pytest.skip(f"real data missing: {kitti}")
    out = tmp_path / "kitti"
    assert main(["compare", str(kitti), "--format", "kitti", "--out", str(out), "--no-progress"]) == 0
    systems = json.loads((out / "compare.json").read_text())["systems"]
    f, k = systems["flockmap"], systems["kiss-icp"]
    assert f["frames"] == k["frames"] == 10
    # both measure ~11% less motion than KITTI's poses: compare side by side, not absolutely
    assert f["ate_rmse_m"] < 1.5 * k["ate_rmse_m"]


def test_a_short_run_at_rest_finishes_and_says_why_there_is_no_ate(tmp_path, capsys):
    """30 scans while the vehicle stands still: every output is written, and report.json says the
    ATE could not be computed and why, instead of the run failing at its very end."""
    data = tmp_path / "rest"
    simulate(load_config().simulator, data, max_frames=30, progress=False)
    out = tmp_path / "run"
    assert main(["run", str(data), "--out", str(out), "--no-progress", "--no-snapshot"]) == 0
    report = json.loads((out / "report.json").read_text())
    assert "ate" not in report and "degenerate" in report["ate_unavailable"] and report["frames"] == 30
    assert "no ATE (cannot align" in capsys.readouterr().out
    for name in ("trajectory_tum.txt", "trajectory_kitti.txt", "map.ply", "config.yaml"):
        assert (out / name).is_file(), name
    assert main(["compare", str(data), "--out", str(tmp_path / "cmp"), "--no-progress"]) == 0
    systems = json.loads((tmp_path / "cmp" / "compare.json").read_text())["systems"]
    assert systems["flockmap"]["ate_rmse_m"] is None and systems["kiss-icp"]["frames"] == 30


def test_at_2_hz_with_the_imu_the_first_corner_holds(sim_dir):
    """Every fifth scan (2 Hz, the skipped scans' IMU samples merged into the next): the
    first corner turns up to 32 degrees a scan; the IMU's prediction carries it, every scan
    registers and the trajectory stays within millimetres (measured 0.0021 m, against 0.0013 m
    at 10 Hz; without the IMU the constant-velocity guess loses it: 7.4 m, see README). The
    delayed local map does not apply at that rate (map.visibility.odometry_map_delay_min_scans)."""
    import dataclasses

    from flockmap.datasets.base import DerivedDataset
    from flockmap.evaluation.metrics import evaluate
    from flockmap.fusion.imu import ImuSamples
    from flockmap.mappers.lidar import LidarMapper

    cfg = load_config()
    ds = open_dataset(sim_dir, cfg.dataset)
    frames = list(ds)
    low = []
    for k in range(0, len(frames), 5):
        chunk = frames[max(0, k - 4): k + 1] if k else frames[:1]
        imu = ImuSamples(*(np.concatenate([getattr(f.imu, a) for f in chunk]) for a in ("t", "gyro", "accel")))
        low.append(dataclasses.replace(frames[k], imu=imu))
    result = run_dataset(DerivedDataset.from_frames(ds.info, low), cfg, progress=False)
    assert result.frames == len(low) == FRAMES // 5
    assert result.stats.registration_failures == 0
    ev = evaluate(result.gt, result.trajectory)
    assert ev.ate.rmse < 0.01, ev.to_json()
    mapper = LidarMapper(cfg)
    for f in low[:8]:
        mapper.register_frame(f.points, f.timestamp, imu=f.imu)
    assert mapper._delay_on is False
