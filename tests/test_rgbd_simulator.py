"""The RGB-D simulator: room, handheld loop, camera model, IMU, output folder and CLI (tiny runs)."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

import flockmap.cli as cli
from flockmap.config import load_config
from flockmap.datasets.registry import open_dataset
from flockmap.simulator.imu import sample_times
from flockmap.simulator.rgbd import build_rgbd_scenario, resized_camera, simulate_rgbd
from flockmap.simulator.rgbd_camera import T_IMU_CAMERA
from flockmap.simulator.room import MAX_FURNITURE_DEPTH, ROOM_SIZE, generate_room
from flockmap.simulator.writer import GT_HEADER, IMU_HEADER
from flockmap.geometry import se3
from flockmap.geometry.camera import CameraIntrinsics

from test_bad_input import one_error_line
from test_simulator import integrate_imu, mesh_distance, mesh_scene, read_tum, sha256_tree

SEED = 2
SMALL = (160, 120)


def rgbd_cfg(seed: int = SEED, size=SMALL, **over):
    base = load_config().simulator.rgbd
    rgbd = {**resized_camera(base, *size), **over}
    return load_config(overrides={"simulator": {"seed": seed, "rgbd": rgbd}}).simulator


@pytest.fixture(scope="module")
def scenario():
    return build_rgbd_scenario(rgbd_cfg())


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("rgbd") / "out"
    s = simulate_rgbd(rgbd_cfg(duration_s=2.0), out, progress=False)
    assert s.frames == 61 and s.size_bytes > 0
    return out


def sigma(z: np.ndarray) -> np.ndarray:
    return 0.0012 + 0.0019 * (z - 0.4) ** 2


# ------------------------------------------------------------------------------------------ room


def test_room_is_seeded_furnished_and_free_in_the_middle():
    a, b, c = generate_room(5), generate_room(5), generate_room(6)
    assert np.array_equal(np.asarray(a.mesh().vertices), np.asarray(b.mesh().vertices))
    assert not np.array_equal(np.asarray(a.mesh().vertices), np.asarray(c.mesh().vertices))
    kinds = {o.kind for o in a.objects}
    assert {"floor", "ceiling", "wall", "pillar"} <= kinds and len(kinds & {"shelf", "box", "table"}) >= 2
    lo, hi = np.asarray(a.mesh().vertices).min(0), np.asarray(a.mesh().vertices).max(0)
    assert np.allclose(hi - lo, np.array(ROOM_SIZE) + 0.2)  # walls, floor and ceiling 0.1 m thick
    hx, hy = np.array(ROOM_SIZE[:2]) / 2 - MAX_FURNITURE_DEPTH
    assert a.clearance(np.array([[0.0, 0.0], [hx - 0.05, 0.0], [0.0, hy - 0.05]])).min() > 0


def test_texture_is_a_function_of_world_position():
    room = generate_room(0)
    rng = np.random.default_rng(0)
    p = rng.uniform(-3, 3, (2000, 3))
    ids = rng.integers(0, len(room.objects), 2000)
    a = room.albedo(p, ids)
    assert np.array_equal(a, room.albedo(p.copy(), ids.copy())) and a.min() >= 0 and a.max() <= 1
    assert np.std(a) > 0.1  # not flat
    assert not np.array_equal(a, generate_room(1).albedo(p, ids))  # seeded


# ------------------------------------------------------------------------------------ trajectory


def test_loop_rests_closes_and_keeps_clear(scenario):
    tr, cfg = scenario.trajectory, scenario.cfg
    T = tr.T_world_body(np.array([0.0, cfg.stationary_s - 0.01, tr.duration, tr.duration + 3.0]))
    assert np.allclose(T[0], T[1], atol=1e-12) and np.allclose(T[0], T[2], atol=1e-9) and np.allclose(T[2], T[3])
    t = np.arange(0.0, tr.duration, 0.01)
    st = tr.state(t)
    speed = np.linalg.norm(st.velocity, axis=1)
    cruise = (t > tr.law.t_ramp_end) & (t < tr.law.t_decel_start)
    assert 0.4 < speed[cruise].min() and speed[cruise].max() < 0.8 and 0.5 < speed[cruise].mean() < 0.7
    assert np.all(speed[t < cfg.stationary_s] == 0.0)
    yaw_total = np.sum(st.angular_velocity_body[:, 2]) * 0.01  # about once around, looking outward
    assert yaw_total == pytest.approx(2 * np.pi, rel=0.1)
    centres = scenario.T_world_camera(t[::10])[:, :3, 3]
    assert mesh_distance(scenario.room.scene(), centres).min() >= 0.5  # never inside or at an object
    assert 15.0 < tr.duration < 22.0


def test_analytic_derivatives_match_finite_differences(scenario):
    tr, h = scenario.trajectory, 1e-5
    t = np.linspace(1.5, tr.duration - 0.5, 61)
    a, lo, hi = tr.state(t), tr.state(t - h), tr.state(t + h)
    np.testing.assert_allclose((hi.position - lo.position) / (2 * h), a.velocity, atol=1e-7)
    np.testing.assert_allclose((hi.velocity - lo.velocity) / (2 * h), a.acceleration, atol=1e-6)
    w = np.array([se3.so3_log(r0.T @ r1) for r0, r1 in zip(lo.R_world_body, hi.R_world_body)]) / (2 * h)
    np.testing.assert_allclose(w, a.angular_velocity_body, atol=1e-7)


def test_camera_sees_the_room_at_1_to_4_m(scenario):
    tr = scenario.trajectory
    for t in np.linspace(0.0, tr.duration, 9)[:-1]:
        img = scenario.render(0, scenario.T_world_camera(np.array([t]))[0], noise=False)
        z = img.depth[img.depth > 0] / 5000.0
        assert (img.depth > 0).mean() > 0.95 and 1.0 < np.median(z) < 4.0, t


# ----------------------------------------------------------------------------------- camera model


def test_depth_noise_model_and_quantisation(scenario):
    T = scenario.T_world_camera(np.array([6.0]))[0]
    clean = scenario.render(5, T, noise=False).depth / 5000.0
    noisy = scenario.render(5, T).depth / 5000.0
    ok = (clean > 0) & (noisy > 0)
    err = (noisy - clean)[ok] / sigma(clean[ok])
    assert abs(err.mean()) < 0.05 and np.std(err) == pytest.approx(1.0, rel=0.1)
    assert (noisy == 0).mean() > (clean == 0).mean()  # edge dropouts
    assert np.allclose(noisy * 5000.0, np.rint(noisy * 5000.0))


def test_noise_free_depth_lies_on_the_mesh_and_colour_has_features(scenario):
    cfg = rgbd_cfg(size=(640, 480))
    sc = build_rgbd_scenario(cfg)
    T = sc.T_world_camera(np.array([9.0]))[0]
    img = sc.render(0, T)
    intr = sc.camera.intrinsics
    assert img.rgb.shape == (480, 640, 3) and img.depth.dtype == np.uint16
    keypoints = cv2.ORB_create(1000).detect(cv2.cvtColor(img.rgb, cv2.COLOR_RGB2GRAY))
    assert len(keypoints) > 500  # textured enough for ORB
    clean = sc.render(0, T, noise=False)
    pts, _ = intr.backproject(clean.depth / 5000.0, stride=4)
    d = mesh_distance(sc.room.scene(), se3.transform_points(T, pts))
    assert d.max() < 2e-4  # quantisation (0.1 mm) and float32


# ---------------------------------------------------------------------------------------- output


def test_output_layout_and_formats(run_dir):
    names = {p.name for p in run_dir.iterdir()}
    assert names == {"rgb", "depth", "rgb.txt", "depth.txt", "groundtruth.txt", "imu.csv", "camera.json",
                     "world.ply", "meta.yaml"}
    assert sorted(p.name for p in (run_dir / "depth").iterdir()) == [f"{k:06d}.png" for k in range(61)]
    rgb = cv2.imread(str(run_dir / "rgb" / "000010.png"), cv2.IMREAD_UNCHANGED)
    depth = cv2.imread(str(run_dir / "depth" / "000010.png"), cv2.IMREAD_UNCHANGED)
    assert rgb.shape == (120, 160, 3) and rgb.dtype == np.uint8 and depth.shape == (120, 160) and depth.dtype == np.uint16
    lines = [ln for ln in (run_dir / "rgb.txt").read_text().splitlines() if not ln.startswith("#")]
    assert lines[:2] == ["0.000000000 rgb/000000.png", "0.033333333 rgb/000001.png"] and len(lines) == 61
    times = np.array([float(ln.split()[0]) for ln in lines])
    assert (run_dir / "depth.txt").read_text().replace("depth", "rgb").replace("# rgb images", "# color images") == \
        (run_dir / "rgb.txt").read_text()
    assert (run_dir / "groundtruth.txt").read_text().splitlines()[0] == GT_HEADER
    t_gt, poses = read_tum(run_dir / "groundtruth.txt")
    assert np.array_equal(t_gt, times) and np.allclose(poses[0], poses[29], atol=1e-9)  # 1 s at rest
    imu_lines = (run_dir / "imu.csv").read_text().splitlines()
    assert imu_lines[0] == IMU_HEADER and len(imu_lines) == 1 + 401  # 200 Hz up to the last frame
    acc = np.array([[float(x) for x in ln.split(",")[4:]] for ln in imu_lines[1:150]])
    assert np.linalg.norm(acc.mean(0)) == pytest.approx(9.80665, abs=0.2)  # at rest: gravity
    meta = yaml.safe_load((run_dir / "meta.yaml").read_text())
    assert meta["format"] == "flockmap-sim-rgbd" and meta["seed"] == SEED and meta["frames"] == 61
    assert meta["camera"]["width"] == 160 and meta["camera"]["fx"] == 131.25 and meta["camera"]["depth_scale"] == 5000
    assert np.allclose(meta["T_imu_camera"], T_IMU_CAMERA) and meta["imu"]["rate_hz"] == 200.0
    cam = json.loads((run_dir / "camera.json").read_text())
    assert CameraIntrinsics.from_json(run_dir / "camera.json") == CameraIntrinsics(160, 120, 131.25, 131.25, 79.5, 59.5)
    assert cam["width"] == 160
    assert not any(p.name.startswith(".") for p in run_dir.rglob("*"))


def test_same_seed_same_bytes_and_prefix(tmp_path, run_dir):
    a = sha256_tree(simulate_rgbd(rgbd_cfg(duration_s=0.5), tmp_path / "a", progress=False).out_dir)
    b = sha256_tree(simulate_rgbd(rgbd_cfg(duration_s=0.5), tmp_path / "b", progress=False).out_dir)
    assert a == b and len(a) == 2 * 16 + 7
    full = sha256_tree(run_dir)
    for k in range(16):  # a shorter run is a prefix of a longer one
        for kind in ("rgb", "depth"):
            assert a[f"{kind}/{k:06d}.png"] == full[f"{kind}/{k:06d}.png"]
    assert a["world.ply"] == full["world.ply"]
    other = sha256_tree(simulate_rgbd(rgbd_cfg(seed=SEED + 1, duration_s=0.2), tmp_path / "c", progress=False).out_dir)
    assert other["world.ply"] != a["world.ply"] and other["rgb/000000.png"] != a["rgb/000000.png"]


def test_rerun_drops_stale_frames(tmp_path):
    out = tmp_path / "out"
    simulate_rgbd(rgbd_cfg(duration_s=0.2), out, progress=False)
    simulate_rgbd(rgbd_cfg(duration_s=0.2), out, max_frames=3, progress=False)
    assert sorted(p.name for p in (out / "rgb").iterdir()) == ["000000.png", "000001.png", "000002.png"]
    assert len(list((out / "depth").iterdir())) == 3
    last_ns = int((out / "imu.csv").read_text().splitlines()[-1].split(",")[0])
    assert last_ns == 70_000_000  # frame 2 at 66.7 ms: the IMU runs to its next sample


def test_ground_truth_depth_lies_on_world_ply(run_dir):
    scene = mesh_scene(run_dir / "world.ply")
    ds = open_dataset(run_dir, load_config().dataset)
    assert ds.info.format == "flockmap-sim-rgbd" and np.allclose(ds.info.T_imu_sensor, T_IMU_CAMERA)
    frames = [f for f in ds if f.index in (0, 60)]
    for f in frames:
        pts, _ = f.intrinsics.backproject(f.depth)
        d = mesh_distance(scene, se3.transform_points(f.T_world_sensor_gt, pts))
        ratio = (d - 1e-4) / sigma(pts[:, 2])  # surface distance never exceeds the axial error
        assert 0.3 < np.median(ratio) < 0.8 and np.percentile(ratio, 99.9) < 4.5 and ratio.max() < 5.5
        cloud = se3.transform_points(f.T_world_sensor_gt, f.points)  # Frame.points: the same, strided
        assert len(f.points) > 1000 and np.median(mesh_distance(scene, cloud)) < 0.01


def test_imu_is_consistent_with_ground_truth(scenario, run_dir):
    sc, tr = scenario, scenario.trajectory
    rate = sc.cfg.imu.rate_hz
    for t0 in (0.5, 6.0, tr.duration - 1.2):  # the standstill's end, mid-loop, the final stop
        k0 = int(round(t0 * rate))
        t = np.arange(k0, k0 + int(rate) + 1) / rate
        imu = sc.imu.measure(tr, t, seed=SEED, noise=False)
        s0, s1 = tr.T_world_body(t[[0, -1]])
        R, _, p = integrate_imu(imu, s0[:3, :3], tr.state(t[:1]).velocity[0], s0[:3, 3])
        dt_err, dr_err = se3.pose_error(s1, se3.make_T(R, p))
        assert dt_err < 1e-3 and dr_err < 0.01, (t0, dt_err, dr_err)
    # the written stream is the noisy version of the same readings
    ds = open_dataset(run_dir, load_config().dataset)
    clean = sc.imu.measure(tr, sample_times(rate, 2.0), seed=SEED, noise=False)
    assert np.allclose(ds.info.imu.t, clean.t)
    assert np.abs(ds.info.imu.gyro - clean.gyro).max() < 0.05 and np.abs(ds.info.imu.accel - clean.accel).max() < 0.5


# ------------------------------------------------------------------------------------------- CLI


def test_cli_rgbd(tmp_path, capsys):
    out = tmp_path / "cli"
    rc = cli.main(["simulate", "--sensor", "rgbd", "--duration", "0.3", "--width", "80", "--height", "60",
                   "--seed", "4", "--out", str(out), "--no-progress"])
    assert rc == 0
    printed = capsys.readouterr().out
    assert "simulated 10 RGB-D frames" in printed and "MB" in printed
    meta = yaml.safe_load((out / "meta.yaml").read_text())
    assert meta["seed"] == 4 and meta["camera"]["width"] == 80 and meta["camera"]["fx"] == 65.625
    assert cli.main(["inspect", str(out)]) == 0 and "flockmap-sim-rgbd" in capsys.readouterr().out


@pytest.mark.parametrize("argv,needle", [(["--sensor", "rgbd", "--size", "50"], "--size does not apply to --sensor rgbd"),
                                         (["--duration", "2"], "--duration does not apply to --sensor lidar")])
def test_cli_rejects_options_of_the_other_sensor(tmp_path, capsys, argv, needle):
    rc = cli.main(["simulate", *argv, "--out", str(tmp_path / "x"), "--no-progress"])
    one_error_line(capsys, rc, needle)
    assert not (tmp_path / "x").exists()
