"""ROS bags (issue 11): ROS1 .bag and ROS2 sqlite3/mcap bags written with rosbags from simulated
scans + IMU read back exactly; each per-point time convention decoded right; topic choice;
damaged bags refused in one line; ``flockmap inspect BAG``; ``flockmap run BAG`` end to end.
"""

from __future__ import annotations

import logging
import shutil
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from flockmap import cli
from flockmap.config import build_config, load_config
from flockmap.datasets.base import Frame
from flockmap.datasets.pointcloud2 import TIME_FIELDS, decode, encode_fields
from flockmap.datasets.registry import detect_format, open_dataset
from flockmap.datasets.rosbag import header_stamp_ns, transform_between
from flockmap.geometry import se3
from flockmap.errors import DatasetError, OutputError
from flockmap.export.bag import export_bag, write_bag
from flockmap.fusion.imu import ImuSamples
from flockmap.io.trajectory import read_tum
from flockmap.simulator import simulate

FRAMES = 12
BAGS = {"ros1": "sim.bag", "sqlite3": "sim_sqlite3", "mcap": "sim_mcap", "ros1-lz4": "sim_lz4.bag",
        "mcap-zstd": "sim_zstd_mcap"}


@pytest.fixture(scope="module")
def sim(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("bagsim") / "sim"
    simulate(load_config().simulator, out, max_frames=FRAMES, progress=False)
    return out


@pytest.fixture(scope="module")
def bags(sim, tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("bags")
    ds = open_dataset(sim)
    out = {}
    for kind, name in BAGS.items():
        out[kind] = export_bag(open_dataset(sim), root / name, storage="mcap" if "mcap" in kind else "sqlite3",
                               progress=False, compress="-" in kind)
    assert ds.info.has_imu
    return out


def cfg_with(**dataset):
    return build_config({"dataset": dataset}).dataset


# ------------------------------------------------------------------------------------------
# round trip: what the folder holds is what the bag gives back


@pytest.mark.parametrize("kind", list(BAGS))
def test_bag_reads_back_the_simulated_scans_and_imu(sim, bags, kind):
    bag = bags[kind]
    assert detect_format(bag) == "rosbag"
    folder, from_bag = open_dataset(sim), open_dataset(bag)
    assert from_bag.info.format == "rosbag" and len(from_bag) == len(folder) == FRAMES
    np.testing.assert_allclose(from_bag.info.timestamps, folder.info.timestamps, rtol=0, atol=1e-9)
    a, b = folder.info.imu, from_bag.info.imu
    np.testing.assert_allclose(b.t, a.t, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(b.gyro, a.gyro)
    np.testing.assert_array_equal(b.accel, a.accel)
    for fa, fb in zip(folder, from_bag):
        assert fb.timestamp == pytest.approx(fa.timestamp, abs=1e-9)
        np.testing.assert_array_equal(fb.points, fa.points.astype(np.float32).astype(np.float64))
        np.testing.assert_array_equal(fb.intensity, fa.intensity)
        np.testing.assert_array_equal(fb.imu.gyro, fa.imu.gyro)
        assert fb.point_times is None  # the instantaneous simulator records none


def test_header_stamp_is_read_from_the_raw_bytes():
    from rosbags.typesys import Stores, get_typestore

    for store, ros1 in ((Stores.ROS1_NOETIC, True), (Stores.ROS2_HUMBLE, False)):
        ts = get_typestore(store)
        T = ts.types
        stamp = T["builtin_interfaces/msg/Time"](sec=1_700_000_123, nanosec=456_789_012)
        hdr = T["std_msgs/msg/Header"](**({"seq": 7} if ros1 else {}), stamp=stamp, frame_id="lidar")
        msg = T["sensor_msgs/msg/PointCloud2"](header=hdr, height=1, width=0, fields=[], is_bigendian=False,
                                               point_step=16, row_step=0, data=np.zeros(0, np.uint8), is_dense=True)
        typ = "sensor_msgs/msg/PointCloud2"
        raw = ts.serialize_ros1(msg, typ) if ros1 else ts.serialize_cdr(msg, typ)
        assert header_stamp_ns(raw, ros1) == 1_700_000_123_456_789_012


# ------------------------------------------------------------------------------------------
# per-point times, NaNs, organised and big-endian clouds


def synthetic_frames(n=3, points=500, stamp0=1.7e9, nan_rows=(3, 17), seed=0):
    rng = np.random.default_rng(seed)
    frames = []
    for k in range(n):
        pts = rng.uniform(-20, 20, size=(points, 3))
        pts[list(nan_rows), k % 3] = np.nan
        times = np.sort(rng.uniform(0.0, 0.1, size=points))  # a sweep after the stamp (Ouster/Livox style)
        frames.append(Frame(index=k, timestamp=stamp0 + 0.1 * k, points=pts, intensity=rng.uniform(0, 255, points).astype(np.float32),
                            imu=ImuSamples.empty(), T_world_sensor_gt=None, source=Path("x"), point_times=times))
    return frames


@pytest.mark.parametrize("field,atol", [("t", 1e-9), ("time", 1e-8), ("timestamp", 5e-7), ("offset_time", 1e-9)])
def test_each_point_time_convention_decodes_to_seconds_from_the_stamp(tmp_path, capsys, field, atol):
    frames = synthetic_frames()
    bag = write_bag(frames, None, tmp_path / "conv.bag", time_field=field)
    ds = open_dataset(bag)
    assert ds.info.imu is None
    for src, got in zip(frames, ds):
        ok = np.isfinite(src.points).all(axis=1)
        assert len(got.points) == ok.sum() == len(src.points) - 2  # NaN rows dropped
        np.testing.assert_array_equal(got.points, src.points[ok].astype(np.float32).astype(np.float64))
        assert got.timestamp == pytest.approx(src.timestamp, abs=1e-9)
        np.testing.assert_allclose(got.point_times, src.point_times[ok], rtol=0, atol=atol)
    if field == "t":
        assert cli.main(["inspect", str(bag)]) == 0
        out = capsys.readouterr().out
        assert "point times   3 of 3 scans, sweep median" in out and "imu           none" in out


def test_unsigned_conventions_refuse_times_before_the_stamp(tmp_path):
    frame = synthetic_frames(n=1)[0]
    frame.point_times = frame.point_times - 0.05
    for field in ("t", "offset_time"):
        with pytest.raises(ValueError, match="unsigned"):
            encode_fields(frame.points, None, frame.point_times, frame.timestamp, field)


def _message(arr: np.ndarray, height: int, width: int, row_step: int, bigendian: bool, stamp_s: float = 0.0):
    kinds = {"i1": 1, "u1": 2, "i2": 3, "u2": 4, "i4": 5, "u4": 6, "f4": 7, "f8": 8}
    fields = [SimpleNamespace(name=n, offset=arr.dtype.fields[n][1], datatype=kinds[arr.dtype.fields[n][0].str[1:]], count=1)
              for n in arr.dtype.names]
    step = arr.dtype.itemsize
    rows = arr.reshape(height, width).view(np.uint8).reshape(height, width * step)
    data = np.zeros((height, row_step), np.uint8)
    data[:, : width * step] = rows
    sec = int(stamp_s)
    return SimpleNamespace(height=height, width=width, point_step=step, row_step=row_step, is_bigendian=bigendian,
                           fields=fields, data=data.reshape(-1),
                           header=SimpleNamespace(stamp=SimpleNamespace(sec=sec, nanosec=int(round((stamp_s - sec) * 1e9)))))


@pytest.mark.parametrize("bigendian", [False, True])
def test_organised_padded_cloud_in_either_byte_order(bigendian):
    """A 4x5 organised cloud, rows padded to 7 points' width, a padding byte field, NaN holes."""
    order = ">" if bigendian else "<"
    dtype = np.dtype({"names": ["x", "y", "z", "ring", "time"], "formats": [order + "f4"] * 3 + [order + "u2", order + "f4"],
                      "offsets": [0, 4, 8, 12, 16], "itemsize": 24})
    rng = np.random.default_rng(1)
    arr = np.zeros(20, dtype)
    for c in "xyz":
        arr[c] = rng.uniform(-5, 5, 20)
    arr["x"][[2, 11]] = np.nan
    arr["time"] = np.linspace(-0.1, 0.0, 20)
    msg = _message(arr, 4, 5, row_step=7 * 24, bigendian=bigendian)
    cloud = decode(msg, "test")
    keep = np.isfinite(arr["x"])
    assert cloud.time_field == "time" and cloud.intensity is None
    np.testing.assert_array_equal(cloud.points, np.stack([arr[c][keep].astype(np.float64) for c in "xyz"], axis=1))
    np.testing.assert_allclose(cloud.point_times, arr["time"][keep].astype(np.float64))


def test_a_cloud_whose_data_is_short_is_refused():
    arr = np.zeros(10, np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4")]))
    msg = _message(arr, 1, 10, row_step=120, bigendian=False)
    msg.data = msg.data[:100]
    with pytest.raises(DatasetError, match="need 120"):
        decode(msg, "bag.bag: /points message 0")


def test_time_fields_are_the_four_conventions():
    assert list(TIME_FIELDS) == ["t", "time", "timestamp", "offset_time"]


# ------------------------------------------------------------------------------------------
# topics


def two_lidar_bag(path: Path) -> Path:
    """A ROS1 bag with two PointCloud2 topics, one Imu topic and a String topic."""
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC)
    T = ts.types
    with Writer(path) as w:
        conns = {name: w.add_connection(name, "sensor_msgs/msg/PointCloud2", typestore=ts) for name in ("/front", "/rear")}
        imu = w.add_connection("/imu", "sensor_msgs/msg/Imu", typestore=ts)
        note = w.add_connection("/note", "std_msgs/msg/String", typestore=ts)
        rng = np.random.default_rng(2)
        for k in range(3):
            t_ns = 1_000_000_000 + k * 100_000_000
            stamp = T["builtin_interfaces/msg/Time"](sec=t_ns // 10**9, nanosec=t_ns % 10**9)
            for i, (name, conn) in enumerate(conns.items()):
                pts = rng.uniform(-5, 5, size=(50 + 10 * i, 3))
                fields, step, data = encode_fields(pts, None, None, t_ns * 1e-9, None)
                msg = T["sensor_msgs/msg/PointCloud2"](
                    header=T["std_msgs/msg/Header"](seq=k, stamp=stamp, frame_id=name), height=1, width=len(pts),
                    fields=[T["sensor_msgs/msg/PointField"](name=n, offset=o, datatype=d, count=c) for n, o, d, c in fields],
                    is_bigendian=False, point_step=step, row_step=step * len(pts), data=np.frombuffer(data, np.uint8),
                    is_dense=True)
                w.write(conn, t_ns, ts.serialize_ros1(msg, "sensor_msgs/msg/PointCloud2"))
            vec = T["geometry_msgs/msg/Vector3"]
            m = T["sensor_msgs/msg/Imu"](header=T["std_msgs/msg/Header"](seq=k, stamp=stamp, frame_id="imu"),
                                         orientation=T["geometry_msgs/msg/Quaternion"](x=0, y=0, z=0, w=1),
                                         orientation_covariance=np.zeros(9), angular_velocity=vec(x=0.1, y=0, z=0),
                                         angular_velocity_covariance=np.zeros(9), linear_acceleration=vec(x=0, y=0, z=9.8),
                                         linear_acceleration_covariance=np.zeros(9))
            w.write(imu, t_ns, ts.serialize_ros1(m, "sensor_msgs/msg/Imu"))
            w.write(note, t_ns, ts.serialize_ros1(T["std_msgs/msg/String"](data="hi"), "std_msgs/msg/String"))
    return path


def test_topics_ambiguous_explicit_and_wrong(tmp_path):
    bag = two_lidar_bag(tmp_path / "two.bag")
    with pytest.raises(DatasetError, match=r"2 sensor_msgs/PointCloud2 topics \(/front, /rear\); choose one with --lidar-topic"):
        open_dataset(bag)
    rear = open_dataset(bag, cfg_with(lidar_topic="/rear"))
    assert rear.lidar_topic == "/rear" and rear.imu_topic == "/imu" and len(rear) == 3
    assert [len(f.points) for f in rear] == [60, 60, 60]
    with pytest.raises(DatasetError, match=r"no topic '/top' \(--lidar-topic\); sensor_msgs/PointCloud2 topics: /front, /rear"):
        open_dataset(bag, cfg_with(lidar_topic="/top"))
    with pytest.raises(DatasetError, match=r"'/note' \(--imu-topic\) is a std_msgs/String, not a sensor_msgs/Imu"):
        open_dataset(bag, cfg_with(lidar_topic="/front", imu_topic="/note"))


def test_an_imu_in_g_is_warned_about_and_scaled(tmp_path, caplog):
    frames = synthetic_frames(n=3, stamp0=10.0)
    t = np.arange(9.9, 10.3, 0.005)
    imu = ImuSamples(t, np.zeros((len(t), 3)), np.tile([0.0, 0.0, 1.0], (len(t), 1)))  # at rest, in g
    bag = write_bag(frames, imu, tmp_path / "g.bag")
    with caplog.at_level(logging.WARNING):
        assert open_dataset(bag).info.imu.accel[0, 2] == 1.0
    assert "median specific force is 1.00: in g" in caplog.text
    caplog.clear()
    with caplog.at_level(logging.WARNING):
        scaled = open_dataset(bag, cfg_with(imu_accel_scale=9.80665)).info.imu
    assert scaled.accel[0, 2] == pytest.approx(9.80665) and "in g" not in caplog.text


def test_start_frame_skips_messages_unread(bags):
    ds = open_dataset(bags["ros1"], cfg_with(start_frame=4))
    frames = list(ds)
    assert len(ds) == len(frames) == FRAMES - 4 and frames[0].index == 4
    with pytest.raises(DatasetError, match="start frame 12"):
        open_dataset(bags["ros1"], cfg_with(start_frame=FRAMES))


# ------------------------------------------------------------------------------------------
# damaged bags: one line naming the file


def test_truncated_and_corrupt_bags_are_one_line_errors(bags, tmp_path, capsys):
    data = bags["ros1"].read_bytes()
    cut = tmp_path / "cut.bag"
    cut.write_bytes(data[: len(data) // 2])
    garbage = tmp_path / "garbage.bag"
    garbage.write_bytes(b"#ROSBAG V2.0\n" + bytes(range(256)) * 8)
    ros2 = tmp_path / "broken_ros2"
    shutil.copytree(bags["sqlite3"], ros2)
    (ros2 / "metadata.yaml").write_text("rosbag2_bagfile_information: [unclosed\n")
    db = tmp_path / "bad_db" / "x.db3"
    db.parent.mkdir()
    db.write_bytes(b"not sqlite at all" * 100)
    for bad in (cut, garbage, ros2, db):
        with pytest.raises(DatasetError) as info:
            list(open_dataset(bad))
        msg = str(info.value)
        assert msg.startswith(str(bad)) and "\n" not in msg, msg
        assert cli.main(["inspect", str(bad)]) == 1
        err = capsys.readouterr().err.strip()
        assert err.startswith(f"flockmap: error: {bad}") and "\n" not in err, err


def test_export_refuses_an_existing_bag(sim, bags, tmp_path, capsys):
    with pytest.raises(OutputError, match="exists already"):
        export_bag(open_dataset(sim), bags["ros1"], progress=False)
    assert cli.main(["inspect", str(tmp_path / "missing.bag")]) == 1
    assert "missing.bag: no such file (a ROS bag)" in capsys.readouterr().err


def test_export_bag_cli_converts_a_bag_from_a_start_frame(bags, tmp_path, capsys):
    """ROS2 mcap -> ROS1, from frame 5, with other extrinsics given: the new bag's /tf_static holds them."""
    ext = tmp_path / "T.txt"
    T = se3.make_T(se3.so3_exp([0.0, 0.1, 0.2]), [0.1, -0.05, 0.4])
    np.savetxt(ext, T)
    out = tmp_path / "from5.bag"
    assert cli.main(["export-bag", str(bags["mcap"]), str(out), "--start-frame", "5", "--extrinsics", str(ext),
                     "--no-progress"]) == 0
    assert "T_imu_sensor on /tf_static" in capsys.readouterr().out
    ds = open_dataset(out)
    np.testing.assert_allclose(ds.info.T_imu_sensor, T, atol=1e-12)
    assert ds.extrinsics_topic == "/tf_static"
    src = list(open_dataset(bags["mcap"], cfg_with(start_frame=5)))
    got = list(ds)
    assert len(got) == FRAMES - 5 and [f.timestamp for f in got] == [f.timestamp for f in src]
    np.testing.assert_array_equal(got[-1].points, src[-1].points)


# ------------------------------------------------------------------------------------------
# the CLI: inspect and run


def test_inspect_lists_topics_counts_and_rates(bags, capsys):
    assert cli.main(["inspect", str(bags["mcap"])]) == 0
    out = capsys.readouterr().out
    assert "format        rosbag" in out
    lines = {ln.split()[0]: ln.split() for ln in out.splitlines() if ln.startswith("/")}
    assert lines["/points"][1:5] == ["sensor_msgs/PointCloud2", str(FRAMES), "10.0", "Hz"] and lines["/points"][-1] == "lidar"
    assert lines["/imu"][1] == "sensor_msgs/Imu" and lines["/imu"][3:5] == ["200.0", "Hz"] and lines["/imu"][-1] == "imu"
    assert lines["/tf_static"][1:4] == ["tf2_msgs/TFMessage", "1", "-"] and lines["/tf_static"][-1] == "T_imu_sensor"
    assert "T_imu_sensor  t = (0.200, 0.000, 0.300) m" in out


def test_run_bag_matches_the_folder_run(sim, bags, tmp_path, capsys):
    """The same data as a bag (the extrinsics on its /tf_static) maps exactly as the folder."""
    assert np.array_equal(open_dataset(bags["sqlite3"]).info.T_imu_sensor, open_dataset(sim).info.T_imu_sensor)
    args = ["--no-progress", "--no-snapshot", "--start-frame", "2"]
    assert cli.main(["run", str(sim), "--out", str(tmp_path / "folder"), *args]) == 0
    assert cli.main(["run", str(bags["sqlite3"]), "--out", str(tmp_path / "bag"), *args]) == 0
    capsys.readouterr()
    a, b = read_tum(tmp_path / "folder" / "trajectory_tum.txt"), read_tum(tmp_path / "bag" / "trajectory_tum.txt")
    assert len(a) == len(b) == FRAMES - 2
    np.testing.assert_allclose(b.timestamps, a.timestamps, atol=1e-9)
    np.testing.assert_allclose(b.poses, a.poses, atol=1e-6)


def test_mangled_pointcloud2_headers_decode_or_fail_in_one_line():
    """Seeded mutations of a valid cloud's layout: every outcome is finite points or a DatasetError."""
    rng = np.random.default_rng(11)
    base = np.zeros(30, np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4"), ("t", "<u4")]))
    for c in "xyz":
        base[c] = rng.uniform(-3, 3, 30)
    outcomes = {"ok": 0, "error": 0}
    for _ in range(400):
        msg = _message(base.copy(), 5, 6, row_step=6 * 20, bigendian=False)
        what = rng.integers(6)
        if what == 0:
            msg.point_step = int(rng.integers(-4, 40))
        elif what == 1:
            msg.fields[int(rng.integers(5))].offset = int(rng.integers(-8, 40))
        elif what == 2:
            msg.fields[int(rng.integers(5))].datatype = int(rng.integers(0, 12))
        elif what == 3:
            msg.data = msg.data[: int(rng.integers(0, msg.data.size + 1))]
        elif what == 4:
            msg.height, msg.width = int(rng.integers(0, 9)), int(rng.integers(0, 9))
        else:
            msg.fields[int(rng.integers(5))].count = int(rng.integers(0, 4))
        try:
            cloud = decode(msg, "fuzz.bag: /points message 0")
        except DatasetError as exc:
            assert str(exc).startswith("fuzz.bag") and "\n" not in str(exc)
            outcomes["error"] += 1
            continue
        assert cloud.points.ndim == 2 and cloud.points.shape[1] == 3 and np.isfinite(cloud.points).all()
        assert cloud.point_times is None or len(cloud.point_times) == len(cloud.points)
        outcomes["ok"] += 1
    assert outcomes["ok"] > 50 and outcomes["error"] > 50, outcomes


def test_per_point_times_from_a_bag_reach_the_mapper(sim, tmp_path):
    """A rolling-sweep bag (Ouster t) maps through the deskew; with every return at the stamp the
    deskew is the identity, so the trajectory is the folder's."""
    from flockmap.pipeline import run_dataset

    cfg = load_config()
    folder = open_dataset(sim)
    frames = []
    for f in folder:
        f.point_times = np.zeros(len(f.points))
        frames.append(f)
    bag = write_bag(frames, folder.info.imu, tmp_path / "swept.bag", time_field="t")
    np.savetxt(tmp_path / "T.txt", folder.info.T_imu_sensor)
    ds = open_dataset(bag, cfg_with(extrinsics=str(tmp_path / "T.txt")))
    assert all(f.point_times is not None and not f.point_times.any() for f in ds)
    a = run_dataset(open_dataset(sim), cfg, progress=False).trajectory
    b = run_dataset(ds, cfg, progress=False).trajectory
    np.testing.assert_allclose(b.poses, a.poses, atol=1e-6)


def test_static_tf_chains_compose_in_either_direction():
    rng = np.random.default_rng(4)
    T_base_imu, T_base_mount, T_mount_lidar = (se3.random_T(rng, max_trans=1.0) for _ in range(3))
    tf = {("base_link", "imu"): T_base_imu, ("base_link", "mount"): T_base_mount, ("mount", "lidar"): T_mount_lidar}
    expected = se3.inv(T_base_imu) @ T_base_mount @ T_mount_lidar
    np.testing.assert_allclose(transform_between(tf, "imu", "lidar"), expected, atol=1e-12)
    np.testing.assert_allclose(transform_between(tf, "lidar", "imu"), se3.inv(expected), atol=1e-12)
    assert transform_between(tf, "imu", "camera") is None


def test_a_bag_without_tf_static_warns_and_uses_the_identity(tmp_path, caplog):
    frames = synthetic_frames(n=3, stamp0=10.0)
    t = np.arange(9.9, 10.3, 0.005)
    imu = ImuSamples(t, np.zeros((len(t), 3)), np.tile([0.0, 0.0, 9.81], (len(t), 1)))
    bag = write_bag(frames, imu, tmp_path / "notf.bag")
    with caplog.at_level(logging.WARNING):
        ds = open_dataset(bag)
    assert np.array_equal(ds.info.T_imu_sensor, np.eye(4)) and ds.extrinsics_topic is None
    assert "no /tf_static in the bag: taking the LiDAR to sit at the IMU" in caplog.text
