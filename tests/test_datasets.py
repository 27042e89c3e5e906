"""The dataset layer: cloud I/O, IMU CSV, the three loaders, the registry and ``flockmap inspect``."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pytest
import yaml

import flockmap.cli as cli
from flockmap.config import build_config
from flockmap.datasets import generic as generic_mod
from flockmap.datasets.generic import GenericDataset, associate
from flockmap.datasets.imu_csv import load_imu_csv, read_imu_csv
from flockmap.datasets.kitti import KittiDataset
from flockmap.datasets.registry import FORMATS, detect_format, open_dataset
from flockmap.datasets.sim import SimDataset
from flockmap.errors import DatasetError
from flockmap.geometry import se3
from flockmap.io.clouds import read_points, write_points_ply
from flockmap.errors import CloudFileError

from conftest import require

IMU_RATE = 200.0
T_IMU_LIDAR = se3.make_T(se3.so3_exp([0.0, 0.0, 0.1]), [0.1, -0.05, 0.2])


def dcfg(**over):
    return build_config({"dataset": over}).dataset


def write_bin(path: Path, points: np.ndarray, intensity: np.ndarray | None = None) -> None:
    inten = np.zeros(len(points)) if intensity is None else intensity
    np.column_stack([points, inten]).astype(np.float32).tofile(path)


def write_imu_csv(path: Path, t_s: np.ndarray, seed: int = 0) -> None:
    rng = np.random.default_rng(seed)
    lines = ["#timestamp [ns],w_RS_S_x [rad s^-1],w_RS_S_y [rad s^-1],w_RS_S_z [rad s^-1],"
             "a_RS_S_x [m s^-2],a_RS_S_y [m s^-2],a_RS_S_z [m s^-2]"]
    for t in t_s:
        g = rng.normal(0, 0.01, 3)
        a = rng.normal(0, 0.05, 3) + [0, 0, 9.81]
        lines.append(f"{int(round(t * 1e9))}," + ",".join(f"{v:.9f}" for v in (*g, *a)))
    path.write_text("\n".join(lines) + "\n")


def write_tum(path: Path, t: np.ndarray, poses: np.ndarray) -> None:
    lines = ["# timestamp tx ty tz qx qy qz qw"]
    for ti, T in zip(t, poses):
        q = se3.to_quat_xyzw(T[:3, :3])
        lines.append(f"{ti:.9f} " + " ".join(f"{v:.9f}" for v in (*T[:3, 3], *q)))
    path.write_text("\n".join(lines) + "\n")


def sim_poses(t: np.ndarray) -> np.ndarray:
    return np.stack([se3.from_yaw(0.2 * ti, [2.0 * ti, 0.1 * ti, 0.0]) for ti in t])


def make_sim(root: Path, n: int = 5, points: int = 300, seed: int = 0) -> Path:
    """A tiny flockmap-sim folder: n scans at 10 Hz from t=0.05 s, 200 Hz IMU from 0."""
    rng = np.random.default_rng(seed)
    (root / "scans").mkdir(parents=True)
    t = 0.05 + 0.1 * np.arange(n)
    for k in range(n):
        write_bin(root / "scans" / f"{k:06d}.bin", rng.uniform(-20, 20, (points + k, 3)), rng.uniform(0, 1, points + k))
    (root / "times.txt").write_text("".join(f"{ti:.9f}\n" for ti in t))
    write_imu_csv(root / "imu.csv", np.arange(0.0, t[-1] + 0.05, 1.0 / IMU_RATE))
    write_tum(root / "groundtruth.txt", t, sim_poses(t))
    meta = {
        "format": "flockmap-sim",
        "T_imu_lidar": T_IMU_LIDAR.tolist(),
        "imu": {"accel_noise_density": 2.5e-3, "gyro_noise_density": 3.0e-4,
                "accel_bias_random_walk": 4.0e-4, "gyro_bias_random_walk": 3.0e-5, "rate_hz": IMU_RATE},
        "seed": 0,
    }
    (root / "meta.yaml").write_text(yaml.safe_dump(meta))
    return root


@pytest.fixture
def run_cli():
    """``flockmap`` main, the full CLI."""
    return cli.main


# --------------------------------------------------------------------------- cloud_io


def test_read_bin_roundtrip(tmp_path):
    pts = np.random.default_rng(1).normal(size=(50, 3))
    write_bin(tmp_path / "a.bin", pts, np.linspace(0, 1, 50))
    p, i = read_points(tmp_path / "a.bin")
    assert p.dtype == np.float64 and p.shape == (50, 3) and i.dtype == np.float32
    np.testing.assert_allclose(p, pts, atol=1e-6)
    np.testing.assert_allclose(i, np.linspace(0, 1, 50), atol=1e-6)


@pytest.mark.parametrize("cols", [3, 4])
def test_read_npy(tmp_path, cols):
    arr = np.random.default_rng(2).normal(size=(20, cols)).astype(np.float32)
    np.save(tmp_path / "a.npy", arr)
    p, i = read_points(tmp_path / "a.npy")
    assert p.shape == (20, 3) and p.dtype == np.float64
    assert (i is None) == (cols == 3)


def test_read_xyz(tmp_path):
    (tmp_path / "a.xyz").write_text("# comment\n0 0 0\n1 2 3\n4 5 6\n")
    p, i = read_points(tmp_path / "a.xyz")
    np.testing.assert_array_equal(p[1], [1, 2, 3])
    assert i is None


def test_write_ply_atomic_and_read_back(tmp_path):
    pts = np.random.default_rng(3).normal(size=(40, 3))
    target = tmp_path / "out" / "map.ply"
    target.parent.mkdir()
    target.write_text("old")
    write_points_ply(target, pts, colors=np.full((40, 3), 0.5))
    p, i = read_points(target)
    np.testing.assert_allclose(p, pts, atol=1e-9)
    assert i is None
    assert sorted(x.name for x in target.parent.iterdir()) == ["map.ply"]  # no temp file left


def test_read_pcd(tmp_path):
    import open3d as o3d

    pts = np.random.default_rng(4).normal(size=(30, 3))
    o3d.io.write_point_cloud(str(tmp_path / "a.pcd"), o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts)))
    p, _ = read_points(tmp_path / "a.pcd")
    np.testing.assert_allclose(p, pts, atol=1e-6)


@pytest.mark.parametrize(
    "name, content, needle",
    [
        ("a.bin", b"\0" * 20, "size 20 bytes is not a multiple of 16"),
        ("a.bin", b"", "empty"),
        ("a.txt", b"1 2 3", "unknown point-cloud extension"),
        ("a.ply", b"not a ply", "not a valid .ply header"),
        ("a.xyz", b"1 2\n3 4\n", "wrong shape"),
    ],
)
def test_read_points_errors(tmp_path, name, content, needle):
    (tmp_path / name).write_bytes(content)
    with pytest.raises(CloudFileError) as exc:
        read_points(tmp_path / name)
    msg = str(exc.value)
    assert msg.startswith(f"{tmp_path / name}: ") and needle in msg and "\n" not in msg


def test_read_points_nonfinite_and_shape(tmp_path):
    arr = np.ones((10, 3))
    arr[[2, 5], 1] = np.nan
    arr[7, 0] = np.inf
    np.save(tmp_path / "a.npy", arr)
    with pytest.raises(CloudFileError, match="3 of 10 points have NaN or inf"):
        read_points(tmp_path / "a.npy")
    np.save(tmp_path / "b.npy", np.ones((10, 5)))
    with pytest.raises(CloudFileError, match=r"wrong shape \(10, 5\)"):
        read_points(tmp_path / "b.npy")
    with pytest.raises(CloudFileError, match="no such file"):
        read_points(tmp_path / "missing.bin")


# --------------------------------------------------------------------------- IMU CSV


def test_imu_csv_seconds_and_gaps(tmp_path):
    t = np.arange(0.0, 2.0, 0.005)
    t = np.concatenate([t[t < 0.5], t[t > 0.75]])  # one 0.255 s gap
    write_imu_csv(tmp_path / "imu.csv", t)
    imu = read_imu_csv(tmp_path / "imu.csv", gap_factor=10.0)
    assert len(imu.samples) == len(t)
    np.testing.assert_allclose(imu.samples.t, t, atol=1e-9)
    assert imu.period == pytest.approx(0.005)
    assert imu.samples.accel[:, 2].mean() == pytest.approx(9.81, abs=0.05)
    assert len(imu.gaps) == 1 and imu.gaps[0][0] == pytest.approx(0.495) and imu.gaps[0][1] == pytest.approx(0.26)
    with pytest.raises(DatasetError, match="IMU gap of 0.260 s at t=0.495 s .*1 gap in all"):
        load_imu_csv(tmp_path / "imu.csv")
    samples, gaps = load_imu_csv(tmp_path / "imu.csv", allow_gaps=True)
    assert len(gaps) == 1 and len(samples) == len(t)


def test_imu_csv_real_euroc(shared_data):
    path = require(shared_data / "euroc_V1_01_easy_micro" / "mav0" / "imu0" / "data.csv")
    imu = read_imu_csv(path)
    assert len(imu.samples) == 29120 and imu.rate_hz == pytest.approx(200.0, rel=1e-3)
    assert imu.gaps == []
    assert imu.samples.t[0] == pytest.approx(1403715273.262142976)
    assert np.linalg.norm(imu.samples.accel.mean(axis=0)) == pytest.approx(9.81, abs=0.3)


# --------------------------------------------------------------------------- flockmap-sim


def test_sim_loader(tmp_path):
    root = make_sim(tmp_path / "sim", n=5)
    ds = open_dataset(root, dcfg())
    assert isinstance(ds, SimDataset)
    assert all(hasattr(ds, a) for a in ("info", "__len__", "__iter__"))  # the Dataset protocol
    info = ds.info
    assert info.format == "flockmap-sim" and len(ds) == 5
    np.testing.assert_allclose(info.timestamps, 0.05 + 0.1 * np.arange(5), atol=1e-9)
    np.testing.assert_allclose(info.T_imu_sensor, T_IMU_LIDAR, atol=1e-12)
    assert info.imu_noise.gyro_noise_density == 3.0e-4 and info.has_imu and info.imu_gaps == []
    frames = list(ds)
    assert [f.index for f in frames] == [0, 1, 2, 3, 4]
    assert [len(f.points) for f in frames] == [300, 301, 302, 303, 304]
    assert frames[2].source == root / "scans" / "000002.bin"
    for f, T in zip(frames, sim_poses(info.timestamps)):
        np.testing.assert_allclose(f.T_world_sensor_gt, T, atol=1e-7)
    # IMU slices partition the stream: first frame t <= t0, then (t_prev, t]
    assert np.all(frames[0].imu.t <= frames[0].timestamp + 1e-12) and frames[0].imu.t[0] == 0.0
    for a, b in zip(frames, frames[1:]):
        assert np.all(b.imu.t > a.timestamp) and np.all(b.imu.t <= b.timestamp)
    all_t = np.concatenate([f.imu.t for f in frames])
    np.testing.assert_array_equal(all_t, info.imu.t[info.imu.t <= frames[-1].timestamp])
    assert len(frames[1].imu) == 20  # 0.1 s at 200 Hz


def test_sim_frames_are_lazy(tmp_path, monkeypatch):
    root = make_sim(tmp_path / "sim", n=4)
    calls = []
    real = generic_mod.read_points
    monkeypatch.setattr(generic_mod, "read_points", lambda p: calls.append(p) or real(p))
    ds = open_dataset(root, dcfg())
    assert calls == []
    it = iter(ds)
    next(it)
    assert len(calls) == 1


def test_skip_bad_frames_keeps_times_and_moves_imu(tmp_path, caplog):
    root = make_sim(tmp_path / "sim", n=5)
    (root / "scans" / "000002.bin").write_bytes(b"\0" * 17)
    with pytest.raises(CloudFileError, match="000002.bin"):
        open_dataset(root, dcfg())  # eager size check without skip
    ds = open_dataset(root, dcfg(skip_bad_frames=True))
    with caplog.at_level(logging.WARNING):
        frames = list(ds)
    assert [f.index for f in frames] == [0, 1, 3, 4]
    np.testing.assert_allclose([f.timestamp for f in frames], ds.info.timestamps[[0, 1, 3, 4]])
    assert len(frames[2].imu) == 40  # the dropped frame's samples go to the next kept one
    assert len(ds.skipped) == 1 and "000002.bin" in caplog.text and "skipping frame 2" in caplog.text


# --------------------------------------------------------------------------- generic


def _generic(root: Path, n: int = 4, ext: str = ".npy", names=None) -> list[Path]:
    root.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(5)
    paths = []
    for k in range(n):
        p = root / ((names[k] if names else f"scan_{k:03d}") + ext)
        pts = rng.normal(size=(100, 3))
        if ext == ".npy":
            np.save(p, pts)
        elif ext == ".ply":
            write_points_ply(p, pts)
        else:
            write_bin(p, pts)
        paths.append(p)
    return paths


def test_generic_times_txt_and_gt_association(tmp_path):
    root = tmp_path / "g"
    _generic(root, 4)
    t = np.array([1.0, 1.1, 1.2, 1.3])
    (root / "times.txt").write_text("\n".join(map(str, t)))
    t_gt = np.arange(0.9, 1.5, 0.02) + 0.003  # denser GT, offset within 0.01 s
    write_tum(root / "groundtruth.txt", t_gt, sim_poses(t_gt))
    write_imu_csv(root / "imu.csv", np.arange(0.9, 1.4, 0.005))
    (root / "T_imu_sensor.txt").write_text("\n".join(" ".join(map(str, r)) for r in T_IMU_LIDAR))
    assert detect_format(root) == "generic"
    ds = open_dataset(root, dcfg())
    assert isinstance(ds, GenericDataset)
    np.testing.assert_allclose(ds.info.timestamps, t)
    j = associate(t, t_gt)
    np.testing.assert_allclose(ds.info.gt_poses, sim_poses(t_gt)[j], atol=1e-7)
    np.testing.assert_allclose(ds.info.T_imu_sensor, T_IMU_LIDAR, atol=1e-9)
    frames = list(ds)
    assert len(frames) == 4 and frames[0].intensity is None and ds.info.has_imu


def test_generic_ns_stems_numeric_sort(tmp_path):
    root = tmp_path / "g"
    names = ["1700000000900000000", "1700000001000000000", "1700000001100000000"]
    _generic(root, 3, ".bin", names=names)
    ds = open_dataset(root, dcfg())
    np.testing.assert_allclose(ds.info.timestamps - 1.7e9, [0.9, 1.0, 1.1], atol=1e-6)
    # plain integer names sort numerically, not as strings
    root2 = tmp_path / "g2"
    _generic(root2, 3, ".ply", names=["2", "10", "1"])
    ds2 = open_dataset(root2, dcfg())
    assert [p.stem for p in ds2.scans] == ["1", "2", "10"]


def test_generic_gt_times_then_rate_fallback(tmp_path, caplog):
    root = tmp_path / "g"
    _generic(root / "scans", 3)
    t_gt = np.array([5.0, 5.2, 5.4])
    write_tum(root / "groundtruth.txt", t_gt, sim_poses(t_gt))
    ds = open_dataset(root, dcfg())
    np.testing.assert_allclose(ds.info.timestamps, t_gt)
    assert ds.info.gt_poses is not None
    (root / "groundtruth.txt").unlink()
    with caplog.at_level(logging.WARNING):
        ds = open_dataset(root, dcfg(default_rate_hz=5.0))
    np.testing.assert_allclose(ds.info.timestamps, [0.0, 0.2, 0.4])
    assert "default_rate_hz" in caplog.text and ds.info.gt_poses is None


def test_generic_mixed_extensions(tmp_path):
    root = tmp_path / "g"
    _generic(root, 2, ".npy")
    _generic(root, 1, ".bin")
    with pytest.raises(DatasetError, match=r"mixed scan extensions \(.bin, .npy\)"):
        open_dataset(root, dcfg())


# --------------------------------------------------------------------------- kitti


def _kitti(root: Path, seq: str, stems: list[int], n_times: int = 20, n_poses: int | None = 20) -> Path:
    seq_dir = root / "sequences" / seq
    (seq_dir / "velodyne").mkdir(parents=True)
    rng = np.random.default_rng(6)
    for s in stems:
        write_bin(seq_dir / "velodyne" / f"{s:06d}.bin", rng.normal(size=(64, 3)))
    (seq_dir / "times.txt").write_text("".join(f"{0.1 * i:.6e}\n" for i in range(n_times)))
    Tr = se3.make_T(np.array([[0, -1, 0], [0, 0, -1], [1, 0, 0]], float), [0.0, -0.08, -0.27])
    (seq_dir / "calib.txt").write_text("P0: " + " ".join(["0"] * 12) + "\nTr: " + " ".join(f"{v:.12e}" for v in Tr[:3].ravel()) + "\n")
    if n_poses:
        (root / "poses").mkdir(exist_ok=True)
        # the camera moves forward along its z axis, 1 m per index
        lines = [" ".join(f"{v:.6e}" for v in se3.make_T(t=[0, 0, float(i)])[:3].ravel()) for i in range(n_poses)]
        (root / "poses" / f"{seq}.txt").write_text("\n".join(lines) + "\n")
    return seq_dir


def test_kitti_synthetic_offset_stems_and_pose_conversion(tmp_path):
    root = tmp_path / "kitti"
    _kitti(root, "07", [3, 4, 5])
    assert detect_format(root) == "kitti"
    ds = open_dataset(root, dcfg())
    assert isinstance(ds, KittiDataset) and ds.info.name == "kitti-07"
    np.testing.assert_allclose(ds.info.timestamps, [0.3, 0.4, 0.5])
    frames = list(ds)
    assert [f.index for f in frames] == [3, 4, 5]
    # cam z forward -> velodyne x forward: LiDAR moves +1 m along its own x per index
    rel = se3.relative(frames[0].T_world_sensor_gt, frames[1].T_world_sensor_gt)
    np.testing.assert_allclose(rel, se3.make_T(t=[1.0, 0, 0]), atol=1e-9)
    np.testing.assert_allclose(frames[0].T_world_sensor_gt[:3, 3], [3.0, 0, 0], atol=1e-9)


def test_kitti_several_sequences_need_choice(tmp_path):
    root = tmp_path / "kitti"
    _kitti(root, "00", [0, 1])
    _kitti(root, "01", [0, 1, 2], n_poses=None)
    with pytest.raises(DatasetError, match=r"holds 2 sequences \(00, 01\); pick one with dataset.kitti_sequence"):
        open_dataset(root, dcfg())
    ds = open_dataset(root, dcfg(kitti_sequence="01"))
    assert len(ds) == 3 and ds.info.gt_poses is None


def test_kitti_short_times_and_poses(tmp_path):
    root = tmp_path / "kitti"
    seq = _kitti(root, "00", [0, 1, 25])
    with pytest.raises(DatasetError, match=r"times.txt: 20 timestamps, but scans go up to 000025.bin"):
        open_dataset(seq, dcfg())
    (seq / "times.txt").write_text("".join(f"{0.1 * i}\n" for i in range(30)))
    with pytest.raises(DatasetError, match=r"00.txt: 20 poses, but scans go up to 000025.bin"):
        open_dataset(seq, dcfg())
    (seq / "calib.txt").write_text("P0: " + " ".join(["0"] * 12) + "\n")
    (root / "poses" / "00.txt").write_text((" ".join(["1", "0", "0", "0", "0", "1", "0", "0", "0", "0", "1", "0"]) + "\n") * 30)
    with pytest.raises(DatasetError, match=r"calib.txt: no 'Tr:' line"):
        open_dataset(seq, dcfg())


def test_kitti_real(shared_data):
    root = require(shared_data / "kitti_odometry_00_scans_1-10")
    for data in (root, root / "sequences" / "00"):
        ds = open_dataset(data, dcfg())
        assert ds.info.format == "kitti" and len(ds) == 10 and not ds.info.has_imu
    frames = list(ds)
    assert [f.index for f in frames] == list(range(1, 11))
    assert frames[0].source.name == "000001.bin"
    times = np.loadtxt(root / "sequences" / "00" / "times.txt")
    np.testing.assert_allclose([f.timestamp for f in frames], times[1:11])
    n = [len(f.points) for f in frames]
    assert all(115_000 < k < 130_000 for k in n) and 120_000 < np.median(n) < 126_000
    assert frames[0].intensity is not None and frames[0].intensity.dtype == np.float32
    rel = se3.relative(frames[0].T_world_sensor_gt, frames[1].T_world_sensor_gt)
    assert rel[0, 3] == pytest.approx(0.86, abs=0.06)  # ~0.8 m forward (LiDAR +x)
    assert abs(rel[1, 3]) < 0.1 and abs(rel[2, 3]) < 0.1
    assert np.degrees(se3.rotation_angle(rel[:3, :3])) < 1.0
    assert all(se3.is_rigid(f.T_world_sensor_gt, atol=1e-5) for f in frames)


# --------------------------------------------------------------------------- registry and inspect


def test_registry_and_detection(tmp_path):
    assert set(FORMATS) == {"flockmap-sim", "flockmap-sim-rgbd", "kitti", "generic", "icl", "tum", "rosbag"}
    sim = make_sim(tmp_path / "sim", n=2)
    assert detect_format(sim) == "flockmap-sim"
    # the same folder opened as generic picks up scans/, times.txt, groundtruth.txt, imu.csv
    ds = open_dataset(sim, dcfg(format="generic"))
    assert ds.info.format == "generic" and len(ds) == 2 and ds.info.has_imu and ds.info.gt_poses is not None
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetError, match="cannot detect the dataset format of"):
        detect_format(tmp_path / "empty")


def test_inspect_sim(tmp_path, run_cli, capsys):
    root = make_sim(tmp_path / "sim", n=5)
    rc = run_cli(["inspect", str(root)])
    out = capsys.readouterr().out
    assert rc == 0
    assert "flockmap-sim" in out and "frames        5" in out
    assert "min 300, median 302, max 304" in out and "200.0 Hz" in out and "0 gaps" in out
    assert "ground truth  yes" in out


def test_inspect_registered_in_cli():
    assert "inspect" in cli.COMMANDS


def test_inspect_real_kitti(shared_data, run_cli, capsys):
    root = require(shared_data / "kitti_odometry_00_scans_1-10")
    assert run_cli(["inspect", str(root), "--format", "kitti"]) == 0
    out = capsys.readouterr().out
    assert "frames        10" in out and "imu           none" in out and "ground truth  yes" in out


@pytest.mark.parametrize("ascii_", [False, True])
@pytest.mark.parametrize("ext", [".ply", ".pcd"])
def test_a_truncated_cloud_is_refused_not_read_as_garbage(tmp_path, ext, ascii_):
    """A header promising 1000 points over a payload holding far fewer: Open3D (RPly) would fill
    the rest with uninitialised memory; the reader names the file and the shortfall."""
    import open3d as o3d

    pts = np.random.default_rng(3).uniform(-5, 5, (1000, 3))
    full = tmp_path / f"full{ext}"
    o3d.io.write_point_cloud(str(full), o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts)), write_ascii=ascii_)
    got, _ = read_points(full)
    np.testing.assert_allclose(got, pts, atol=1e-4)  # the whole file still reads
    data = full.read_bytes()
    cut = tmp_path / f"cut{ext}"
    cut.write_bytes(data[: len(data) - (len(data) * 9) // 10 // 2])  # lose about 45% of the file
    with pytest.raises(CloudFileError, match=rf"{cut}: truncated: the header promises 1000"):
        read_points(cut)
