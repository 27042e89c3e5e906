"""The simulator: world, tour, sensors, output folder and CLI (short runs of the 50 m world)."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest
import yaml

from flockmap.config import load_config
from flockmap.simulator import SimulationError, build_scenario, simulate
from flockmap.simulator.imu import G_WORLD, sample_times
from flockmap.simulator.lidar import T_IMU_LIDAR
from flockmap.simulator.trajectory import serpentine_corners
from flockmap.simulator.world import BUILDING_HEIGHT_RANGE, LAYOUTS, generate_world
from flockmap.simulator.writer import GT_HEADER, IMU_HEADER, read_scan
from flockmap.geometry import se3

SEED = 3
FRAMES = 20


def sim_cfg(size: int = 50, seed: int = SEED, **over):
    return load_config(overrides={"simulator": {"size": size, "seed": seed, **over}}).simulator


@pytest.fixture(scope="module")
def scenario():
    return build_scenario(sim_cfg())


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("sim") / "out"
    summary = simulate(sim_cfg(), out, max_frames=FRAMES, progress=False)
    assert summary.frames == FRAMES
    return out


def sha256_tree(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def read_tum(path: Path) -> tuple[np.ndarray, np.ndarray]:
    rows = np.loadtxt(path, comments="#", ndmin=2)
    return rows[:, 0], np.array([se3.from_quat_translation(r[4:8], r[1:4]) for r in rows])


def mesh_scene(path: Path) -> o3d.t.geometry.RaycastingScene:
    mesh = o3d.io.read_triangle_mesh(str(path))
    assert len(mesh.triangles) > 0
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    return scene


def mesh_distance(scene, points: np.ndarray) -> np.ndarray:
    return scene.compute_distance(o3d.core.Tensor(points.astype(np.float32))).numpy()


# ------------------------------------------------------------------------------------------ world


def test_world_is_seeded_and_varied():
    a, b, c = generate_world(50, 7), generate_world(50, 7), generate_world(50, 8)
    va, vb = np.asarray(a.mesh().vertices), np.asarray(b.mesh().vertices)
    assert np.array_equal(va, vb)
    assert not np.array_equal(va, np.asarray(c.mesh().vertices))
    kinds = {o.kind for o in a.objects}
    assert kinds == {"ground", "wall", "building", "box", "pole"}
    assert len(a.triangle_object_ids) == len(a.mesh().triangles)
    assert [o.id for o in a.objects] == list(range(len(a.objects)))
    heights = [np.asarray(o.mesh.vertices)[:, 2].max() for o in a.objects if o.kind == "building"]
    assert BUILDING_HEIGHT_RANGE[0] <= min(heights) and max(heights) <= BUILDING_HEIGHT_RANGE[1]
    assert np.std(heights) > 1.0  # not one height everywhere
    widths = [o.footprint.params[2] - o.footprint.params[0] for o in a.objects if o.kind == "building"]
    assert np.ptp(widths) > 1.0
    assert np.ptp(np.diff(a.grid_x)) > 0.1  # jittered street grid: blocks differ


def test_raycast_reports_objects_and_normals():
    w = generate_world(50, 1)
    origin = [w.grid_x[0], 0.0, 1.0]  # on the west street
    hits = w.raycast(np.array([origin, origin]), np.array([[0.0, 0.0, -1.0], [0.0, 0.0, 1.0]]))
    assert hits.t[0] == pytest.approx(1.0, abs=1e-5) and hits.object_id[0] == 0  # the ground
    assert np.isinf(hits.t[1]) and hits.object_id[1] == -1  # the sky
    assert abs(hits.normal[0, 2]) == pytest.approx(1.0, abs=1e-6)


# ----------------------------------------------------------------------------------- trajectory


@pytest.mark.parametrize("size", [50, 100, 150])
def test_tour_clearance_from_all_geometry(size):
    for seed in (0, SEED, 11):
        sc = build_scenario(sim_cfg(size, seed))
        xy = sc.trajectory.path_xy(spacing=0.05)
        assert sc.world.clearance(xy).min() >= 1.5
    # independently of the footprints: distance to the obstacle meshes, at several heights
    obstacles = o3d.t.geometry.RaycastingScene()
    for obj in sc.world.obstacles:
        obstacles.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(obj.mesh))
    xy = sc.trajectory.path_xy(spacing=0.25)
    for z in (0.05, 0.5, 1.5, 2.5):
        pts = np.column_stack([xy, np.full(len(xy), z)])
        assert mesh_distance(obstacles, pts).min() >= 1.5


def test_tour_closes_covers_and_turns(scenario):
    tr, w = scenario.trajectory, scenario.world
    st = tr.state(np.array([0.0, tr.duration, tr.duration + 5.0]))
    assert np.linalg.norm(st.position[1] - st.position[0]) < 0.01  # back at the start
    assert np.allclose(st.velocity[1:], 0.0, atol=1e-9)  # and at rest
    xy = tr.path_xy()
    span = np.ptp(xy, axis=0)
    assert np.all(span > 0.75 * w.size_m)
    for i, j in serpentine_corners(w.layout.lines):  # every tour corner is passed close by
        assert np.min(np.linalg.norm(xy - w.intersection(i, j), axis=1)) < w.layout.corner_setback
    assert tr.num_corners == 2 * w.layout.lines
    t = np.arange(0.0, tr.duration, 0.01)
    total_turn = np.sum(np.abs(tr.state(t).yaw_rate)) * 0.01
    assert total_turn == pytest.approx(tr.num_corners * np.pi / 2, rel=0.02)


@pytest.mark.parametrize("size", [50, 100, 150])
def test_speed_profile(size):
    sc = build_scenario(sim_cfg(size))
    tr = sc.trajectory
    t = np.arange(0.0, tr.duration, 0.01)
    st = tr.state(t)
    speed = np.linalg.norm(st.velocity, axis=1)
    still = t < sc.cfg.stationary_s
    assert np.all(speed[still] == 0.0) and np.all(st.acceleration[still] == 0.0)
    cruise = (t > tr.law.t_ramp_end) & (t < tr.law.t_decel_start)
    assert 2.0 <= speed[cruise].min() and speed[cruise].max() <= 10.0
    assert speed.max() == pytest.approx({50: 5.0, 100: 7.0, 150: 9.0}[size], abs=1e-9)
    assert np.allclose(speed, st.speed_along, atol=1e-9)  # arc-length parameterisation
    accel = np.linalg.norm(st.acceleration, axis=1)
    assert accel.max() < 6.0  # comfortable: corner speed follows curvature


def test_analytic_derivatives_match_finite_differences(scenario):
    tr = scenario.trajectory
    h = 1e-5
    t = np.linspace(0.5, tr.duration - 0.5, 97)
    a, lo, hi = tr.state(t), tr.state(t - h), tr.state(t + h)
    np.testing.assert_allclose((hi.position - lo.position) / (2 * h), a.velocity, atol=1e-6)
    np.testing.assert_allclose((hi.velocity - lo.velocity) / (2 * h), a.acceleration, atol=1e-5)
    dyaw = np.angle(np.exp(1j * (hi.yaw - lo.yaw)))
    np.testing.assert_allclose(dyaw / (2 * h), a.yaw_rate, atol=1e-6)
    # heading is the path tangent
    moving = np.linalg.norm(a.velocity, axis=1) > 0.1
    np.testing.assert_allclose(np.arctan2(a.velocity[moving, 1], a.velocity[moving, 0]), a.yaw[moving], atol=1e-9)


# ------------------------------------------------------------------------------------------- IMU


def integrate_imu(samples, R, v, p):
    """RK4-style strapdown integration, gyro and accel linearly interpolated between samples."""
    for k in range(len(samples) - 1):
        dt = samples.t[k + 1] - samples.t[k]
        w0, w1 = samples.gyro[k], samples.gyro[k + 1]
        a0, a1 = samples.accel[k], samples.accel[k + 1]
        R_mid = R @ se3.so3_exp(w0 * dt / 2 + (w1 - w0) * dt / 8)
        R_end = R @ se3.so3_exp((w0 + w1) * dt / 2)
        f0, fm, f1 = R @ a0 + G_WORLD, R_mid @ ((a0 + a1) / 2) + G_WORLD, R_end @ a1 + G_WORLD
        p = p + dt * v + dt**2 / 6 * (f0 + 2 * fm)
        v = v + dt / 6 * (f0 + 4 * fm + f1)
        R = R_end
    return R, v, p


def test_noiseless_imu_integrates_to_ground_truth(scenario):
    sc, tr = scenario, scenario.trajectory
    rate = sc.cfg.imu.rate_hz
    t_all = sample_times(rate, tr.duration)
    t_turn = t_all[np.argmax(np.abs(tr.state(t_all).yaw_rate))]
    for t0 in (sc.cfg.stationary_s - 0.5, t_turn - 0.5, tr.law.t_decel_start):  # start, corner, stop
        k0 = int(round(t0 * rate))
        t = np.arange(k0, k0 + int(rate) + 1) / rate  # 1 s of samples
        imu = sc.imu.measure(tr, t, seed=SEED, noise=False)
        s0, s1 = tr.state(t[[0, -1]]).T_world_body
        v0 = tr.state(t[:1]).velocity[0]
        R, _, p = integrate_imu(imu, s0[:3, :3], v0, s0[:3, 3])
        dt_err, dr_err = se3.pose_error(s1, se3.make_T(R, p))
        assert dt_err < 1e-3 and dr_err < 0.005, (t0, dt_err, dr_err)
    # the turn window really turns
    assert abs(tr.state(np.array([t_turn])).yaw_rate[0]) > 0.5


def test_imu_noise_statistics(scenario):
    sc = scenario
    c = sc.cfg.imu
    t = sample_times(c.rate_hz, 60.0)
    still = t < sc.cfg.stationary_s
    clean = sc.imu.measure(sc.trajectory, t, seed=SEED, noise=False)
    noisy = sc.imu.measure(sc.trajectory, t, seed=SEED)
    assert np.allclose(clean.accel[still], [0.0, 0.0, 9.80665], atol=1e-12)
    assert np.allclose(clean.gyro[still], 0.0, atol=1e-12)
    err_a, err_g = noisy.accel - clean.accel, noisy.gyro - clean.gyro
    # white part: differences of consecutive samples remove the (slow) bias
    sig_a = np.std(np.diff(err_a, axis=0)) / np.sqrt(2)
    sig_g = np.std(np.diff(err_g, axis=0)) / np.sqrt(2)
    assert sig_a == pytest.approx(c.accel_noise_density * np.sqrt(c.rate_hz), rel=0.1)
    assert sig_g == pytest.approx(c.gyro_noise_density * np.sqrt(c.rate_hz), rel=0.1)
    assert np.all(np.abs(err_a.mean(axis=0)) < 5 * c.accel_bias_initial_sigma + 0.05)
    # a shorter stream is a prefix of a longer one
    short = sc.imu.measure(sc.trajectory, t[:500], seed=SEED)
    assert np.array_equal(short.accel, noisy.accel[:500]) and np.array_equal(short.gyro, noisy.gyro[:500])


# ----------------------------------------------------------------------------------------- LiDAR


def test_lidar_geometry_on_world_mesh(scenario, run_dir):
    scene = mesh_scene(run_dir / "world.ply")
    # noiseless, at a hand-made pose: the points lie on the mesh to float32 precision
    T = se3.from_yaw(0.3, (scenario.world.grid_x[0], 0.0, 1.8))
    clean = scenario.lidar.scan(scenario.world, T, noise=False)
    assert len(clean.points) > 5000
    assert mesh_distance(scene, se3.transform_points(T, clean.points)).max() < 2e-3
    low = np.linalg.norm(clean.points, axis=1)[clean.object_id == 0]  # ground returns
    assert low.min() == pytest.approx(1.8 / np.sin(np.deg2rad(15.0)), rel=1e-3)
    assert np.linalg.norm(clean.points, axis=1).max() <= scenario.cfg.lidar.max_range


def test_written_scan_lies_on_world_ply(run_dir):
    scene = mesh_scene(run_dir / "world.ply")
    _, poses = read_tum(run_dir / "groundtruth.txt")
    for k in (0, FRAMES - 1):
        data = read_scan(run_dir / "scans" / f"{k:06d}.bin")
        d = mesh_distance(scene, se3.transform_points(poses[k], data[:, :3].astype(np.float64)))
        assert np.median(d) < 0.025 and np.percentile(d, 99) < 0.07 and d.max() < 0.15
        assert d.mean() == pytest.approx(0.02 * np.sqrt(2 / np.pi), rel=0.3)  # E|N(0, sigma)|
        assert 0.0 <= data[:, 3].min() and data[:, 3].max() <= 1.0 and np.ptp(data[:, 3]) > 0.3


# ---------------------------------------------------------------------------------------- output


def test_output_layout_and_formats(run_dir):
    names = {p.name for p in run_dir.iterdir()}
    assert names == {"scans", "times.txt", "imu.csv", "groundtruth.txt", "world.ply", "meta.yaml"}
    scans = sorted((run_dir / "scans").iterdir())
    assert [p.name for p in scans] == [f"{k:06d}.bin" for k in range(FRAMES)]
    assert all(p.stat().st_size % 16 == 0 and p.stat().st_size > 0 for p in scans)

    lines = (run_dir / "times.txt").read_text().splitlines()
    assert lines == [f"{k / 10.0:.9f}" for k in range(FRAMES)]
    times = np.array([float(x) for x in lines])

    imu_lines = (run_dir / "imu.csv").read_text().splitlines()
    assert imu_lines[0] == IMU_HEADER
    rows = [r.split(",") for r in imu_lines[1:]]
    assert all(len(r) == 7 for r in rows)
    ns = np.array([int(r[0]) for r in rows])
    assert ns[0] == 0 and np.all(np.diff(ns) == 5_000_000)
    assert ns[-1] == round(times[-1] * 1e9)  # up to the last scan, inclusive
    vals = np.array([[float(x) for x in r[1:]] for r in rows])
    assert np.all(np.isfinite(vals))
    assert np.mean(vals[:150, 5]) == pytest.approx(9.80665, abs=0.3)  # at rest: +g on z

    gt_text = (run_dir / "groundtruth.txt").read_text().splitlines()
    assert gt_text[0] == GT_HEADER and len(gt_text) == FRAMES + 1
    t_gt, poses = read_tum(run_dir / "groundtruth.txt")
    assert np.array_equal(t_gt, times)
    assert np.allclose(poses[:, 2, 3], 1.8)  # LiDAR mount height
    assert np.allclose(poses[0], poses[5], atol=1e-9)  # standing still for 1 s

    meta = yaml.safe_load((run_dir / "meta.yaml").read_text())
    assert meta["format"] == "flockmap-sim" and meta["version"] == 1
    assert meta["seed"] == SEED and meta["size_m"] == 50 and meta["frames"] == FRAMES
    assert meta["gravity_m_s2"] == 9.80665 and meta["rate_hz"] == 10.0
    assert np.allclose(meta["T_imu_lidar"], T_IMU_LIDAR)
    assert meta["stationary_s"] == 1.0 and meta["speed_m_s"] == 5.0
    for key in ("accel_noise_density", "gyro_noise_density", "accel_bias_random_walk",
                "gyro_bias_random_walk", "rate_hz"):
        assert isinstance(meta["imu"][key], float)
    assert meta["lidar"]["beams"] == 32 and meta["lidar"]["columns"] == 1024
    assert meta["files"]["imu"] == "imu.csv" and meta["files"]["world"] == "world.ply"
    text = (run_dir / "meta.yaml").read_text()
    assert "m/s^2/sqrt(Hz)" in text and "rad/s/sqrt(Hz)" in text
    assert not any(p.name.startswith(".") for p in run_dir.rglob("*"))  # no temp files left


def test_same_seed_same_bytes(tmp_path, run_dir):
    a = simulate(sim_cfg(), tmp_path / "a", max_frames=5, progress=False).out_dir
    b = simulate(sim_cfg(), tmp_path / "b", max_frames=5, progress=False).out_dir
    ha, hb = sha256_tree(a), sha256_tree(b)
    assert ha == hb and len(ha) == 5 + 5
    full = sha256_tree(run_dir)  # a capped run is a prefix of a longer one
    assert all(ha[f"scans/{k:06d}.bin"] == full[f"scans/{k:06d}.bin"] for k in range(5))
    assert ha["world.ply"] == full["world.ply"]
    other = sha256_tree(simulate(sim_cfg(seed=SEED + 1), tmp_path / "c", max_frames=5, progress=False).out_dir)
    assert other["world.ply"] != ha["world.ply"] and other["scans/000000.bin"] != ha["scans/000000.bin"]


def test_rerun_into_same_folder_drops_stale_scans(tmp_path):
    out = tmp_path / "out"
    simulate(sim_cfg(), out, max_frames=4, progress=False)
    simulate(sim_cfg(), out, max_frames=2, progress=False)
    assert sorted(p.name for p in (out / "scans").iterdir()) == ["000000.bin", "000001.bin"]
    (out / "notes.txt").write_text("mine")
    with pytest.raises(SimulationError, match="not simulator output"):
        simulate(sim_cfg(), out, max_frames=2, progress=False)


def test_output_loads_as_a_dataset(run_dir):
    from flockmap.datasets import registry

    ds = registry.open_dataset(run_dir, load_config().dataset)
    assert ds.info.format == "flockmap-sim" and len(ds) == FRAMES
    assert np.allclose(ds.info.T_imu_sensor, T_IMU_LIDAR)
    _, poses = read_tum(run_dir / "groundtruth.txt")
    assert np.allclose(ds.info.gt_poses, poses, atol=1e-7)


# ------------------------------------------------------------------------------------------- CLI


@pytest.fixture
def cli_main():
    from flockmap import cli

    return cli.main


def test_cli_end_to_end(cli_main, tmp_path, capsys):
    out = tmp_path / "cli"
    rc = cli_main(["simulate", "--size", "50", "--seed", "3", "--frames", "20", "--out", str(out), "--no-progress"])
    assert rc == 0
    assert "simulated 20 scans" in capsys.readouterr().out
    assert len(list((out / "scans").iterdir())) == 20
    assert yaml.safe_load((out / "meta.yaml").read_text())["seed"] == 3


def test_cli_invalid_config_is_one_line_rc1(cli_main, tmp_path, capsys):
    bad = tmp_path / "bad.yaml"
    bad.write_text("simulator:\n  imu:\n    rate_hz: 5.0\n")
    rc = cli_main(["simulate", "--config", str(bad), "--frames", "2", "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 1 and len(err) == 1 and err[0].startswith("flockmap: error:") and "rate_hz" in err[0]
    assert not (tmp_path / "o").exists()


def test_command_parser_alone(tmp_path):
    """The sub-command on its own parser (independent of the other commands)."""
    import argparse

    from flockmap.commands import simulate as cmd

    parser = argparse.ArgumentParser()
    cmd.add_parser(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["simulate", "--size", "50", "--seed", "5", "--frames", "1",
                              "--out", str(tmp_path / "x"), "--no-progress"])
    assert args.func(args) == 0 and (tmp_path / "x" / "scans" / "000000.bin").is_file()
    with pytest.raises(SystemExit):
        parser.parse_args(["simulate", "--size", "60", "--out", "x"])
    with pytest.raises(SystemExit):
        parser.parse_args(["simulate", "--frames", "0", "--out", "x"])


def test_layouts_are_drivable():
    for size, layout in LAYOUTS.items():
        spacing = (size - 2 * layout.margin) / (layout.lines - 1) - 2 * layout.line_jitter
        assert spacing > 2 * layout.corner_setback + 1.0


def test_repetitive_world_has_identical_blocks_and_keeps_the_default_world():
    from flockmap.simulator.world import generate_world

    rep = generate_world(50, 3, repetitive=True)
    step = np.diff(rep.grid_x)
    assert np.allclose(step, step[0]) and np.allclose(rep.grid_x, rep.grid_y)  # a regular grid
    blocks: dict[tuple[int, int], list[tuple[float, ...]]] = {}
    for o in rep.objects:
        if o.kind != "building":
            continue
        x0, y0, x1, y1 = o.footprint.params
        i, j = int(np.searchsorted(rep.grid_x, x0)) - 1, int(np.searchsorted(rep.grid_y, y0)) - 1
        ox, oy = rep.grid_x[i], rep.grid_y[j]
        blocks.setdefault((i, j), []).append(tuple(np.round([x0 - ox, y0 - oy, x1 - ox, y1 - oy], 6)))
    layouts = {tuple(sorted(v)) for v in blocks.values()}
    assert len(blocks) == (rep.layout.lines - 1) ** 2 and len(layouts) == 1  # every block alike
    plain = generate_world(50, 3)
    assert not np.allclose(np.diff(plain.grid_x), np.diff(plain.grid_x)[0])  # the default stays jittered


def test_an_interrupted_simulation_is_refused_not_misread(tmp_path, capsys):
    """meta.yaml is written last (and removed first on a re-run): a folder the simulator did not
    finish is refused by name, not read as a one-scan generic dataset made of world.ply."""
    from flockmap import cli
    from flockmap.simulator import simulate as run_simulator

    out = tmp_path / "sim"
    run_simulator(load_config().simulator, out, max_frames=5, progress=False)
    (out / "meta.yaml").unlink()  # as a kill before the last file leaves it
    assert cli.main(["inspect", str(out)]) == 1
    err = capsys.readouterr().err
    assert "an incomplete flockmap simulation" in err and str(out) in err
    run_simulator(load_config().simulator, out, max_frames=5, progress=False)  # simulating again mends it
    assert cli.main(["inspect", str(out)]) == 0
