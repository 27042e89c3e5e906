"""What every dataset format honours (issue 11): ``--extrinsics T_imu_sensor.txt`` (validated, one
line per problem), ``--start-frame N``, and KITTI-format ``poses.txt`` ground truth in generic folders.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pytest

from flockmap import cli
from flockmap.config import build_config
from flockmap.datasets.registry import open_dataset
from flockmap.errors import DatasetError, TrajectoryFileError
from flockmap.geometry import se3
from flockmap.io.extrinsics import ExtrinsicsError, read_extrinsics
from flockmap.io.trajectory import Trajectory, write_kitti, write_tum
from conftest import require

N = 6


def cfg_with(**dataset):
    return build_config({"dataset": dataset}).dataset


@pytest.fixture
def folder(tmp_path) -> Path:
    """A generic folder: N .npy scans, times.txt, and the true poses (returned beside it)."""
    rng = np.random.default_rng(3)
    root = tmp_path / "scans"
    root.mkdir()
    for k in range(N):
        np.save(root / f"{k:04d}.npy", rng.uniform(-10, 10, size=(200, 3)))
    (root / "times.txt").write_text("".join(f"{0.1 * k:.1f}\n" for k in range(N)))
    return root


def gt_poses(n=N) -> np.ndarray:
    return np.stack([se3.make_T(se3.so3_exp([0.0, 0.0, 0.05 * k]), [1.0 * k, 0.2 * k, 0.0]) for k in range(n)])


# ------------------------------------------------------------------------------------------
# --extrinsics


def test_extrinsics_file_is_read_with_comments_and_commas(tmp_path):
    T = se3.make_T(se3.so3_exp([0.1, -0.2, 0.3]), [0.2, 0.0, 0.3])
    p = tmp_path / "T.txt"
    p.write_text("# T_imu_lidar\n" + "\n".join(", ".join(repr(float(v)) for v in row) for row in T) + "\n\n")
    np.testing.assert_array_equal(read_extrinsics(p), T)


@pytest.mark.parametrize("text,problem", [
    ("1 0 0 0\n0 1 0 0\n0 0 1 0\n", "3 rows, expected 4"),
    ("1 0 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n", "line 1: 5 values"),
    ("1 0 0 nan\n0 1 0 0\n0 0 1 0\n0 0 0 1\n", "line 1: non-finite"),
    ("1 0 0 x\n0 1 0 0\n0 0 1 0\n0 0 0 1\n", "line 1: non-numeric"),
    ("1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 1 1\n", "last row is 0 0 1 1, expected 0 0 0 1"),
    ("1.1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n", "not a rotation"),
    ("1 0 0 0\n0 1 0 0\n0 0 -1 0\n0 0 0 1\n", "det -1"),
])
def test_bad_extrinsics_are_one_line_errors(tmp_path, text, problem):
    p = tmp_path / "T.txt"
    p.write_text(text)
    with pytest.raises(ExtrinsicsError, match=problem) as info:
        read_extrinsics(p)
    assert str(info.value).startswith(str(p)) and "\n" not in str(info.value)


def test_extrinsics_override_any_format_and_fail_at_the_door(folder, tmp_path, capsys):
    T = se3.make_T(se3.so3_exp([0.0, 0.0, np.pi / 2]), [0.1, 0.2, 0.3])
    good, bad = tmp_path / "good.txt", tmp_path / "bad.txt"
    np.savetxt(good, T)
    bad.write_text("2 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n")
    assert np.array_equal(open_dataset(folder).info.T_imu_sensor, np.eye(4))
    np.testing.assert_array_equal(open_dataset(folder, cfg_with(extrinsics=str(good))).info.T_imu_sensor, T)
    assert cli.main(["inspect", str(folder), "--extrinsics", str(bad)]) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"flockmap: error: {bad}: the rotation block") and "\n" not in err
    assert cli.main(["inspect", str(folder), "--extrinsics", str(tmp_path / "none.txt")]) == 1
    assert "none.txt: no such file" in capsys.readouterr().err


# ------------------------------------------------------------------------------------------
# --start-frame


def test_start_frame_drops_the_first_frames_with_their_ground_truth(folder):
    write_tum(folder / "groundtruth.txt", Trajectory(gt_poses(), np.arange(N) * 0.1))
    ds = open_dataset(folder, cfg_with(start_frame=2))
    frames = list(ds)
    assert len(ds) == len(frames) == N - 2
    assert [f.index for f in frames] == [2, 3, 4, 5]
    np.testing.assert_allclose([f.timestamp for f in frames], [0.2, 0.3, 0.4, 0.5])
    np.testing.assert_allclose(ds.info.gt_poses, gt_poses()[2:], atol=1e-9)
    np.testing.assert_allclose(frames[0].T_world_sensor_gt, gt_poses()[2], atol=1e-9)
    np.testing.assert_array_equal(frames[0].points, np.load(folder / "0002.npy"))
    with pytest.raises(DatasetError, match=f"start frame {N}, but the sequence has only {N} frames"):
        open_dataset(folder, cfg_with(start_frame=N))


def test_start_frame_on_rgbd_frames(shared_data):
    icl = require(shared_data / "icl_nuim_livingroom1_clean_micro")
    full = open_dataset(icl)
    ds = open_dataset(icl, cfg_with(start_frame=len(full) - 3))
    frames = list(ds)
    assert len(frames) == 3 and frames[0].index == full.indices[-3] and frames[0].rgb is not None
    assert frames[0].source == full.scans[-3]


def test_run_with_start_frame_writes_the_later_frames(folder, tmp_path, capsys):
    assert cli.main(["run", str(folder), "--start-frame", "3", "--out", str(tmp_path / "r"), "--no-progress",
                     "--no-snapshot"]) == 0
    capsys.readouterr()
    lines = (tmp_path / "r" / "trajectory_tum.txt").read_text().split("\n")
    stamps = [float(ln.split()[0]) for ln in lines if ln and not ln.startswith("#")]
    assert stamps == pytest.approx([0.3, 0.4, 0.5])


# ------------------------------------------------------------------------------------------
# KITTI-format poses.txt in generic folders


def test_generic_folder_reads_kitti_poses_as_ground_truth(folder, caplog):
    write_kitti(folder / "poses.txt", Trajectory(gt_poses()))
    ds = open_dataset(folder)
    np.testing.assert_allclose(ds.info.gt_poses, gt_poses(), atol=1e-12)
    np.testing.assert_allclose(next(iter(ds)).T_world_sensor_gt, gt_poses()[0], atol=1e-12)
    write_tum(folder / "groundtruth.txt", Trajectory(gt_poses()[::-1].copy(), np.arange(N) * 0.1))
    with caplog.at_level(logging.WARNING):
        ds = open_dataset(folder)
    assert "poses.txt: ignoring it: groundtruth.txt is the ground truth" in caplog.text
    np.testing.assert_allclose(ds.info.gt_poses, gt_poses()[::-1], atol=1e-9)


def test_kitti_poses_must_pair_one_per_scan(folder):
    write_kitti(folder / "poses.txt", Trajectory(gt_poses(N - 1)))
    with pytest.raises(DatasetError, match=f"{N - 1} poses for {N} scans"):
        open_dataset(folder)
    (folder / "poses.txt").write_text("1 0 0 0 0 1 0 0 0 0 1\n")
    with pytest.raises(TrajectoryFileError):
        open_dataset(folder)
