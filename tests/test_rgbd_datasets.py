"""The RGB-D loaders (icl, tum, flockmap-sim-rgbd): parsing, association, ground truth, real ICL data,
and every bad input through ``flockmap inspect`` (one line naming the file, exit code 1)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import open3d as o3d
import pytest
import yaml

import flockmap.cli as cli
from flockmap.config import build_config
from flockmap.datasets.icl import IclDataset
from flockmap.datasets.registry import detect_format, open_dataset
from flockmap.datasets.tum import MAX_PAIR_DIFF, associate_pairs
from flockmap.io.trajectory import read_log
from flockmap.geometry import se3
from flockmap.geometry.camera import CameraIntrinsics

from conftest import require
from test_bad_input import one_error_line

W, H = 32, 24
INTR = CameraIntrinsics(W, H, 30.0, 30.0, 15.5, 11.5)
ICL = "icl_nuim_livingroom1_clean_micro"


def dcfg(**over):
    return build_config({"dataset": over}).dataset


def gt_pose(t: float) -> np.ndarray:
    """Linear motion at a constant rotation rate about z: exactly what pose interpolation reproduces."""
    return se3.from_yaw(0.3 * t, [0.5 * t, -0.2 * t, 1.0])


def write_pair(root: Path, name: str, seed: int, depth_m: float = 1.5, size=(H, W)) -> None:
    rng = np.random.default_rng(seed)
    (root / "rgb").mkdir(parents=True, exist_ok=True)
    (root / "depth").mkdir(exist_ok=True)
    cv2.imwrite(str(root / "rgb" / f"{name}.png"), rng.integers(0, 256, (*size, 3), dtype=np.uint8))
    depth = np.full(size, int(depth_m * 5000), dtype=np.uint16)
    depth[0, 0] = 0  # one invalid pixel
    cv2.imwrite(str(root / "depth" / f"{name}.png"), depth)


def make_tum(root: Path, n: int = 6, intrinsics: bool = True, gt: bool = True) -> Path:
    """Colour at k/30 s, depth 7 ms later; one extra depth image with no colour partner."""
    t_rgb = np.arange(n) / 30.0
    t_depth = np.append(t_rgb + 0.007, t_rgb[-1] + 0.5)
    for k in range(len(t_depth)):
        write_pair(root, f"{k:03d}", k, depth_m=1.0 + 0.1 * k)
    (root / "rgb.txt").write_text("# color images\n# timestamp filename\n" +
                                  "".join(f"{t:.6f} rgb/{k:03d}.png\n" for k, t in enumerate(t_rgb)))
    (root / "depth.txt").write_text("# depth maps\n" + "".join(f"{t:.6f} depth/{k:03d}.png\n" for k, t in enumerate(t_depth)))
    if intrinsics:
        (root / "camera.json").write_text(json.dumps(INTR.to_json()))
    if gt:
        t_gt = np.arange(-0.05, t_rgb[-1] + 0.1, 0.01)
        lines = ["# timestamp tx ty tz qx qy qz qw"]
        for t in t_gt:
            T = gt_pose(t)
            lines.append(" ".join(f"{v:.9f}" for v in (t, *T[:3, 3], *se3.to_quat_xyzw(T[:3, :3]))))
        (root / "groundtruth.txt").write_text("\n".join(lines) + "\n")
    return root


def make_icl(root: Path, n: int = 4) -> Path:
    for k in range(n):
        write_pair(root, f"{k:05d}", k)
    (root / "rgb").rename(root / "image")
    (root / "camera_primesense.json").write_text(json.dumps(INTR.to_json()))
    return root


def make_sim_rgbd(root: Path) -> Path:
    make_tum(root, intrinsics=False)
    (root / "imu.csv").write_text("#timestamp [ns],w_x,w_y,w_z,a_x,a_y,a_z\n" + "".join(
        f"{k * 5_000_000},0.0,0.0,0.0,0.0,0.0,9.81\n" for k in range(0, 200)))
    meta = {
        "format": "flockmap-sim-rgbd",
        "camera": {"width": W, "height": H, "fx": 30.0, "fy": 30.0, "cx": 15.5, "cy": 11.5, "depth_scale": 5000.0},
        "T_imu_camera": se3.make_T(t=[0.03, 0.0, 0.0]).tolist(),
        "imu": {"accel_noise_density": 2e-3, "gyro_noise_density": 2.4e-4, "accel_bias_random_walk": 3e-4,
                "gyro_bias_random_walk": 2e-5, "rate_hz": 200.0},
    }
    (root / "meta.yaml").write_text(yaml.safe_dump(meta))
    return root


# ----------------------------------------------------------------------------------- formats


def test_tum_association_timestamps_and_ground_truth(tmp_path):
    root = make_tum(tmp_path / "tum")
    assert detect_format(root) == "tum"
    ds = open_dataset(root, dcfg())
    info = ds.info
    assert len(ds) == 6 and info.format == "tum" and info.intrinsics == INTR and not info.frame_indexed
    np.testing.assert_allclose(info.timestamps, np.arange(6) / 30.0 + 0.007, atol=1e-6)  # depth times
    expected = np.stack([gt_pose(t) for t in info.timestamps])
    np.testing.assert_allclose(info.gt_poses, expected, atol=1e-8)  # interpolated between 100 Hz samples
    frames = list(ds)
    f = frames[2]
    assert f.rgb.shape == (H, W, 3) and f.rgb.dtype == np.uint8 and f.intensity is None
    assert f.depth.dtype == np.float32 and f.depth[0, 0] == 0 and f.depth[5, 5] == pytest.approx(1.2)
    assert f.source == root / "depth" / "002.png" and f.intrinsics == INTR
    assert len(f.points) == (H // 4) * (W // 4) - 1  # stride 4, the invalid pixel dropped
    assert np.allclose(f.points[:, 2], 1.2, atol=1e-6)
    bgr = cv2.imread(str(root / "rgb" / "002.png"))
    assert np.array_equal(f.rgb, bgr[:, :, ::-1])  # RGB order


def test_associate_pairs_matches_associate_py():
    """TUM associate.py: all candidates within max_difference, closest first, each stamp once."""
    rng = np.random.default_rng(4)
    a = np.sort(rng.uniform(0, 3, 80))
    b = np.sort(rng.uniform(0, 3, 90))
    cands = sorted((abs(x - y), i, j) for i, x in enumerate(a) for j, y in enumerate(b) if abs(x - y) < MAX_PAIR_DIFF)
    ua, ub, ref = set(), set(), []
    for _, i, j in cands:
        if i not in ua and j not in ub:
            ua.add(i), ub.add(j), ref.append((i, j))
    got = associate_pairs(a, b)
    assert sorted(map(tuple, got.tolist())) == sorted(ref) and len(ref) > 20
    assert np.all(np.diff(got[:, 1]) > 0)  # frame order = depth order


def test_tum_without_json_uses_primesense_defaults(tmp_path, capsys):
    root = make_tum(tmp_path / "tum", intrinsics=False, gt=False)
    ds = open_dataset(root, dcfg())
    assert ds.info.intrinsics == CameraIntrinsics.primesense() and ds.info.gt_poses is None
    rc = cli.main(["inspect", str(root)])  # 32x24 images do not fit the 640x480 defaults
    one_error_line(capsys, rc, str(root / "depth" / "000.png"), "32x24", "PrimeSense defaults", "640x480")


def test_config_depth_scale_stride_and_max(tmp_path):
    root = make_tum(tmp_path / "tum", gt=False)
    f = next(iter(open_dataset(root, dcfg(depth_scale=2500.0, rgbd_cloud_stride=2))))
    assert f.depth[5, 5] == pytest.approx(2.0) and len(f.points) == (H // 2) * (W // 2) - 1
    f = next(iter(open_dataset(root, dcfg(depth_max=0.9))))  # every pixel (1.0 m) beyond
    assert not f.depth.any() and f.points.shape == (0, 3)


def test_icl_synthetic_layout_and_log(tmp_path):
    root = make_icl(tmp_path / "icl")
    assert detect_format(root) == "icl"
    T = [se3.from_yaw(0.1 * k, [k, 0, 0]) for k in range(6)]
    (root / "traj.log").write_text("".join(f"{k} {k} {k + 1}\n" + "".join(" ".join(map(str, r)) + "\n" for r in Tk)
                                           for k, Tk in enumerate(T)))
    ds = open_dataset(root, dcfg(rgbd_rate_hz=10.0))
    assert ds.info.format == "icl" and ds.info.frame_indexed and len(ds) == 4
    np.testing.assert_allclose(ds.info.timestamps, [0.0, 0.1, 0.2, 0.3])
    np.testing.assert_allclose(ds.info.gt_poses, np.stack(T[:4]))
    frames = list(ds)
    assert [f.index for f in frames] == [0, 1, 2, 3] and not frames[0].depth.any()  # 7500 mm > depth_max 4 m
    f = next(iter(open_dataset(root, dcfg(depth_max=10.0))))
    assert f.depth[5, 5] == pytest.approx(7.5)  # millimetres


def test_sim_rgbd_layout(tmp_path):
    root = make_sim_rgbd(tmp_path / "sim")
    assert detect_format(root) == "flockmap-sim-rgbd"
    ds = open_dataset(root, dcfg())
    info = ds.info
    assert info.format == "flockmap-sim-rgbd" and info.has_imu and info.imu_noise.accel_noise_density == 2e-3
    assert info.intrinsics == INTR and np.allclose(info.T_imu_sensor[:3, 3], [0.03, 0, 0])
    frames = list(ds)
    assert len(frames) == 6 and len(frames[0].imu) > 0
    assert frames[1].imu.t[0] > frames[0].timestamp and frames[1].imu.t[-1] <= frames[1].timestamp


# --------------------------------------------------------------------------- real ICL data


def test_icl_real_data(shared_data):
    root = require(shared_data / ICL)
    assert detect_format(root) == "icl"
    ds = open_dataset(root, dcfg())
    info = ds.info
    assert len(ds) == 211 and info.gt_poses is None and info.frame_indexed  # the logs are in subfolders
    assert info.intrinsics == CameraIntrinsics.primesense()  # camera_primesense.json
    np.testing.assert_allclose(info.timestamps[[0, 1, 210]], [0.0, 1 / 30, 7.0])
    f = next(iter(ds))
    assert f.rgb.shape == (480, 640, 3) and f.rgb.dtype == np.uint8 and f.source.name == "00000.png"
    valid = f.depth[f.depth > 0]
    assert valid.dtype == np.float32 and 0.5 < valid.min() and valid.max() < 4.0 and 1.5 < np.median(valid) < 2.2
    # the cloud is Open3D's back-projection of the same depth image with the same stride
    raw = o3d.io.read_image(str(root / "depth" / "00000.png"))
    ref = o3d.geometry.PointCloud.create_from_depth_image(raw, info.intrinsics.to_open3d(), depth_scale=1000.0,
                                                          depth_trunc=4.0, stride=4)
    assert len(f.points) == len(ref.points) > 15000
    np.testing.assert_allclose(f.points, np.asarray(ref.points), atol=1e-5)


def test_icl_real_data_with_ground_truth_log(shared_data, tmp_path):
    src = require(shared_data / ICL)
    log_path = require(src / "gt_frames_0-4" / "trajectory.log")
    root = tmp_path / "icl5"
    for sub, ext in (("image", "jpg"), ("depth", "png")):
        (root / sub).mkdir(parents=True)
        for k in range(5):
            shutil.copy(src / sub / f"{k:05d}.{ext}", root / sub)
    shutil.copy(log_path, root / "trajectory.log")
    ds = IclDataset(root, dcfg())
    np.testing.assert_allclose(ds.info.gt_poses, read_log(log_path).poses)
    assert ds.info.intrinsics == CameraIntrinsics.primesense()  # no json: the defaults


def test_inspect_all_three_formats(shared_data, tmp_path, capsys):
    for root, fmt in ((make_tum(tmp_path / "t"), "tum"), (make_sim_rgbd(tmp_path / "s"), "flockmap-sim-rgbd"),
                      (require(shared_data / ICL), "icl")):
        assert cli.main(["inspect", str(root)]) == 0
        out = capsys.readouterr().out
        assert f"format        {fmt}" in out and "camera" in out and "% of pixels valid" in out
    assert "frames        211" in out and "camera        640x480, fx 525" in out


# --------------------------------------------------------------------------------- bad input


def _garbage(path: Path) -> Path:
    path.write_bytes(b"\x89PNG not really")
    return path


@pytest.mark.parametrize("kind", ["rgb", "depth"])
def test_corrupt_image(tmp_path, capfd, kind):
    root = make_tum(tmp_path / "tum")
    bad = _garbage(root / kind / "003.png")
    what = "colour image" if kind == "rgb" else "depth image"
    one_error_line(capfd, cli.main(["inspect", str(root)]), str(bad), f"cannot decode the {what}")


def test_truncated_depth_png(tmp_path, capfd):
    root = make_icl(tmp_path / "icl")
    bad = root / "depth" / "00002.png"
    bad.write_bytes(bad.read_bytes()[:60])
    one_error_line(capfd, cli.main(["inspect", str(root)]), str(bad), "cannot decode the depth image")


@pytest.mark.parametrize("image", [np.zeros((H, W), np.uint8), np.zeros((H, W, 3), np.uint16)])
def test_depth_not_single_channel_16_bit(tmp_path, capsys, image):
    root = make_tum(tmp_path / "tum")
    bad = root / "depth" / "001.png"
    cv2.imwrite(str(bad), image)
    got = f"{1 if image.ndim == 2 else 3}-channel {image.dtype}"
    one_error_line(capsys, cli.main(["inspect", str(root)]), str(bad), "single-channel 16-bit", got)


def test_color_depth_size_mismatch(tmp_path, capsys):
    root = make_tum(tmp_path / "tum")
    cv2.imwrite(str(root / "rgb" / "004.png"), np.zeros((H * 2, W * 2, 3), np.uint8))
    rc = cli.main(["inspect", str(root)])
    one_error_line(capsys, rc, str(root / "depth" / "004.png"), str(root / "rgb" / "004.png"), f"{W}x{H}", f"{2 * W}x{2 * H}")


def test_intrinsics_size_mismatch(tmp_path, capsys):
    root = make_icl(tmp_path / "icl")
    (root / "camera_primesense.json").write_text(json.dumps(CameraIntrinsics.primesense().to_json()))
    rc = cli.main(["inspect", str(root)])
    one_error_line(capsys, rc, str(root / "camera_primesense.json"), f"{W}x{H}", "640x480")


def test_bad_intrinsics_json(tmp_path, capsys):
    root = make_icl(tmp_path / "icl")
    (root / "camera_primesense.json").write_text('{"width": 32}')
    one_error_line(capsys, cli.main(["inspect", str(root)]), str(root / "camera_primesense.json"), "intrinsic_matrix")


def test_missing_listed_file(tmp_path, capsys):
    root = make_tum(tmp_path / "tum")
    (root / "rgb" / "002.png").unlink()
    rc = cli.main(["inspect", str(root)])
    one_error_line(capsys, rc, str(root / "rgb" / "002.png"), "no such file", f"{root / 'rgb.txt'} line 5")


@pytest.mark.parametrize("stamp,needle", [(0.05, "goes backwards"), (2 / 30 + 0.007, "duplicate")])
def test_unsorted_or_duplicate_timestamps(tmp_path, capsys, stamp, needle):
    root = make_tum(tmp_path / "tum")
    lines = (root / "depth.txt").read_text().splitlines()
    lines[4] = f"{stamp:.6f} depth/003.png"  # frame 3, after frame 2 at 0.073667 s
    (root / "depth.txt").write_text("\n".join(lines) + "\n")
    one_error_line(capsys, cli.main(["inspect", str(root)]), f"{root / 'depth.txt'} line 5", needle)


def test_malformed_list_line(tmp_path, capsys):
    root = make_tum(tmp_path / "tum")
    with (root / "rgb.txt").open("a") as fh:
        fh.write("0.9 rgb/x.png extra\n")
    one_error_line(capsys, cli.main(["inspect", str(root)]), f"{root / 'rgb.txt'} line 9", "expected 2")


def test_no_association_possible(tmp_path, capsys):
    root = make_tum(tmp_path / "tum", gt=False)
    (root / "depth.txt").write_text("".join(f"{10.0 + k:.6f} depth/{k:03d}.png\n" for k in range(6)))
    one_error_line(capsys, cli.main(["inspect", str(root)]), str(root / "rgb.txt"), str(root / "depth.txt"),
                   "no colour image within 0.02 s")


@pytest.mark.parametrize("what", ["image", "depth", "list"])
def test_empty(tmp_path, capsys, what):
    if what == "list":
        root = make_tum(tmp_path / "tum")
        (root / "rgb.txt").write_text("# nothing\n")
        needles = (str(root / "rgb.txt"), "empty")
    else:
        root = make_icl(tmp_path / "icl")
        for p in (root / what).iterdir():
            p.unlink()
        needles = (str(root / what), "no colour images" if what == "image" else "no depth images")
    one_error_line(capsys, cli.main(["inspect", str(root)]), *needles)


def test_icl_unpaired_image_and_short_log(tmp_path, capsys):
    root = make_icl(tmp_path / "icl")
    (root / "depth" / "00001.png").unlink()
    one_error_line(capsys, cli.main(["inspect", str(root)]), str(root / "depth"), "00001.png",
                   str(root / "image" / "00001.png"))
    root = make_icl(tmp_path / "icl2")
    (root / "gt.log").write_text("0 0 1\n1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n")
    one_error_line(capsys, cli.main(["inspect", str(root)]), str(root / "gt.log"), "1 poses", "index 3")


def test_sim_rgbd_bad_meta(tmp_path, capsys):
    root = make_sim_rgbd(tmp_path / "sim")
    meta = yaml.safe_load((root / "meta.yaml").read_text())
    del meta["camera"]
    (root / "meta.yaml").write_text(yaml.safe_dump(meta))
    one_error_line(capsys, cli.main(["inspect", str(root)]), str(root / "meta.yaml"), "missing section camera")


def test_skip_bad_frames_skips_a_corrupt_rgbd_frame(tmp_path, capsys):
    root = make_tum(tmp_path / "tum")
    _garbage(root / "depth" / "001.png")
    (root / "rgb" / "004.png").unlink()
    assert cli.main(["inspect", str(root), "--skip-bad-frames"]) == 0
    assert "4 (2 of 6 scans skipped)" in capsys.readouterr().out
