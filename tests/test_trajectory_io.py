"""Trajectory files: exact round trips of TUM/KITTI/.log, real files, and every malformed case."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from flockmap.errors import TrajectoryFileError
from flockmap.io.trajectory import (
    Trajectory,
    detect_format,
    read_kitti,
    read_log,
    read_trajectory,
    read_tum,
    write_kitti,
    write_log,
    write_trajectory,
    write_tum,
)
from conftest import require
from flockmap.geometry import se3


def random_trajectory(seed: int, n: int = 25, stamps: bool = True) -> Trajectory:
    rng = np.random.default_rng(seed)
    poses = np.array([se3.random_T(rng, max_trans=50.0) for _ in range(n)])
    t = 1.4e9 + np.cumsum(rng.uniform(0.01, 0.2, size=n)) if stamps else None
    return Trajectory(poses, t)


# ------------------------------------------------------------------------------------------
# round trips


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_tum_round_trip(tmp_path, seed):
    traj = random_trajectory(seed)
    path = write_tum(tmp_path / "t.txt", traj)
    back = read_tum(path)
    np.testing.assert_array_equal(back.timestamps, traj.timestamps)  # repr: bit-exact
    np.testing.assert_allclose(back.poses, traj.poses, rtol=0, atol=1e-12)  # via quaternions
    assert detect_format(path) == "tum"


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_kitti_round_trip_is_exact(tmp_path, seed):
    traj = random_trajectory(seed, stamps=False)
    path = write_kitti(tmp_path / "k.txt", traj)
    back = read_trajectory(path)
    np.testing.assert_array_equal(back.poses, traj.poses)
    assert back.timestamps is None
    assert detect_format(path) == "kitti"


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_log_round_trip_is_exact(tmp_path, seed):
    traj = random_trajectory(seed, stamps=False)
    path = write_log(tmp_path / "traj.log", traj)
    back = read_trajectory(path)
    np.testing.assert_array_equal(back.poses, traj.poses)
    assert back.timestamps is None
    assert path.read_text().splitlines()[0] == "0 0 1"  # Open3D's header convention


def test_tum_second_round_trip_is_bit_exact(tmp_path):
    once = read_tum(write_tum(tmp_path / "a.txt", random_trajectory(3)))
    twice = read_tum(write_tum(tmp_path / "b.txt", once))
    np.testing.assert_allclose(twice.poses, once.poses, rtol=0, atol=1e-15)
    np.testing.assert_array_equal(twice.timestamps, once.timestamps)


def test_write_trajectory_dispatches_and_rejects_unknown_format(tmp_path):
    traj = random_trajectory(4)
    for fmt, name in (("tum", "a.txt"), ("kitti", "b.txt"), ("log", "c.log")):
        back = read_trajectory(write_trajectory(tmp_path / name, traj, fmt), fmt)
        np.testing.assert_allclose(back.poses, traj.poses, atol=1e-12)
    for fmt in ("ply", "euroc"):  # euroc is read, never written
        with pytest.raises(TrajectoryFileError, match=f"cannot write trajectory format '{fmt}'"):
            write_trajectory(tmp_path / "d.txt", traj, fmt)


def test_write_is_atomic_and_leaves_no_temporary(tmp_path):
    target = tmp_path / "sub" / "t.txt"
    write_kitti(target, random_trajectory(5, stamps=False))
    assert sorted(p.name for p in target.parent.iterdir()) == ["t.txt"]


def test_write_tum_needs_timestamps(tmp_path):
    with pytest.raises(TrajectoryFileError, match="no timestamps"):
        write_tum(tmp_path / "t.txt", random_trajectory(6, stamps=False))
    assert not (tmp_path / "t.txt").exists()


def test_tum_comments_blank_lines_and_quaternion_normalisation(tmp_path):
    path = tmp_path / "t.txt"
    path.write_text("# header\n\n1.0 1 2 3 0 0 0 2\n  # indented comment\n2.0 0 0 0 0 0 1 1\n")
    traj = read_tum(path)
    np.testing.assert_array_equal(traj.timestamps, [1.0, 2.0])
    np.testing.assert_allclose(traj.poses[0], se3.make_T(np.eye(3), [1, 2, 3]), atol=1e-15)
    np.testing.assert_allclose(traj.poses[1][:3, :3], se3.so3_exp([0, 0, np.pi / 2]), atol=1e-15)


def test_trajectory_shape_checks():
    with pytest.raises(ValueError, match=r"\(N, 4, 4\)"):
        Trajectory(np.eye(4))
    with pytest.raises(ValueError, match="timestamps"):
        Trajectory(np.stack([np.eye(4)] * 3), np.zeros(2))


# ------------------------------------------------------------------------------------------
# real files


def test_real_log_files(shared_data):
    root = shared_data / "icl_nuim_livingroom1_clean_micro"
    gt = read_log(require(root / "gt_frames_0-4" / "trajectory.log"))
    assert len(gt) == 5 and gt.timestamps is None
    assert np.isclose(gt.poses[0][1, 3], 0.5730122438481298)
    est = read_trajectory(require(root / "estimated_open3d" / "test_scene" / "trajectory.log"))
    assert len(est) == 211


def test_real_tum_and_kitti_files(shared_data):
    gt = read_trajectory(require(shared_data / "euroc_V1_01_easy_micro" / "groundtruth_evo" / "V101_gt.txt"))
    assert len(gt) == 2895 and gt.timestamps[0] == 1403715273.26214
    kitti = read_trajectory(require(shared_data / "kitti_odometry_00_scans_1-10" / "poses" / "00.txt"))
    assert len(kitti) == 4541 and kitti.timestamps is None


# ------------------------------------------------------------------------------------------
# malformed files: one line, naming the file, the line and the problem

TUM_OK = "1.0 0 0 0 0 0 0 1\n"
KITTI_ROW = "1 0 0 0 0 1 0 0 0 0 1 0\n"
LOG_FRAME = "0 0 1\n1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n"

MALFORMED = [
    # name, file name, content, format, expected problem, expected line
    ("empty", "t.txt", "", "auto", "no poses", None),
    ("only comments", "t.txt", "# nothing\n\n", "tum", "no poses", None),
    ("tum columns", "t.txt", TUM_OK + "2.0 0 0 0 0 0 1\n", "tum", "expected 8 numbers", 2),
    ("tum non-numeric", "t.txt", TUM_OK + "2.0 0 0 x 0 0 0 1\n", "tum", "not a number: 'x'", 2),
    ("tum nan", "t.txt", TUM_OK + "2.0 0 nan 0 0 0 0 1\n", "tum", "non-finite value 'nan'", 2),
    ("tum inf", "t.txt", "# c\n" + TUM_OK + "2.0 0 0 0 0 0 0 inf\n", "auto", "non-finite value 'inf'", 3),
    ("tum zero quaternion", "t.txt", TUM_OK + "2.0 0 0 0 0 0 0 0\n", "tum", "zero norm", 2),
    ("kitti columns", "k.txt", KITTI_ROW + "1 0 0 0 0 1 0 0 0 0 1\n", "kitti", "expected 12 numbers", 2),
    ("kitti non-numeric", "k.txt", KITTI_ROW + KITTI_ROW.replace("1", "one", 1), "kitti", "not a number", 2),
    ("kitti nan", "k.txt", KITTI_ROW.replace("0", "nan", 1), "kitti", "non-finite", 1),
    ("kitti non-rigid", "k.txt", KITTI_ROW + "1.01 0 0 0 0 1 0 0 0 0 1 0\n", "kitti", "not a rotation", 2),
    ("kitti reflection", "k.txt", "-1 0 0 0 0 1 0 0 0 0 1 0\n", "auto", "not a rotation", 1),
    ("auto columns", "t.txt", "1 2 3 4 5\n", "auto", "cannot tell the format from 5 columns", 1),
    ("log header", "t.log", LOG_FRAME + "a b c\n" + LOG_FRAME[6:], "auto", "frame header", 6),
    ("log truncated", "t.log", LOG_FRAME + LOG_FRAME[:-8], "log", "truncated frame", 6),
    ("log missing row", "t.log", LOG_FRAME[:-8] + LOG_FRAME, "log", "expected 4 numbers", 5),
    ("log last row", "t.log", LOG_FRAME[:-8] + "0 0 1 1\n", "log", "last matrix row", 5),
    ("log non-rigid", "t.log", "0 0 1\n2 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n", "log", "not a rotation", 2),
    ("log inf", "t.log", LOG_FRAME.replace("1 0 0 0\n", "1 0 0 inf\n"), "log", "non-finite", 2),
]


@pytest.mark.parametrize("name,filename,content,fmt,problem,lineno", MALFORMED, ids=[m[0] for m in MALFORMED])
def test_malformed_file_is_one_clear_line(tmp_path, name, filename, content, fmt, problem, lineno):
    path = tmp_path / filename
    path.write_text(content)
    with pytest.raises(TrajectoryFileError) as info:
        read_trajectory(path, fmt)
    message = str(info.value)
    assert "\n" not in message
    assert message.startswith(f"{path}:" if lineno is None else f"{path}:{lineno}: "), message
    assert problem in message


def test_missing_file_and_directory(tmp_path):
    with pytest.raises(TrajectoryFileError, match=f"^{re.escape(str(tmp_path / 'nope.txt'))}: trajectory file not found$"):
        read_trajectory(tmp_path / "nope.txt")
    with pytest.raises(TrajectoryFileError, match="not a regular file"):
        read_trajectory(tmp_path)


def test_binary_file_is_rejected(tmp_path):
    path = tmp_path / "t.txt"
    path.write_bytes(b"\xff\xfe\x00\x81" * 10)
    with pytest.raises(TrajectoryFileError, match=f"^{re.escape(str(path))}: cannot read"):
        read_trajectory(path)


def test_unknown_read_format(tmp_path):
    path = tmp_path / "t.txt"
    path.write_text(TUM_OK)
    with pytest.raises(TrajectoryFileError, match="unknown trajectory format 'csv'"):
        read_trajectory(path, "csv")


def test_small_rounding_in_kitti_rotation_is_accepted(tmp_path):
    path = tmp_path / "k.txt"
    path.write_text("0.9999995 0 0 0 0 1.0000004 0 0 0 0 1 0\n")
    assert len(read_kitti(path)) == 1


def test_explicit_format_overrides_extension(tmp_path):
    path = tmp_path / "poses.log"
    path.write_text(KITTI_ROW)
    assert len(read_trajectory(path, "kitti")) == 1
    assert Path(write_kitti(tmp_path / "x.log", read_trajectory(path, "kitti"))).exists()


def test_what_evo_reads_is_read(tmp_path, caplog):
    """A UTF-8 byte-order mark, lines out of order, a line repeated to the letter: read, sorted and
    de-duplicated, with one warning each and the count; a stamp repeated with another pose (real
    TUM fr2/desk ground truth has one) is kept, as evo keeps it."""
    rows = [f"{t:.1f} {t} 0 0 0 0 0 1" for t in (0.0, 1.0, 2.0, 3.0)]
    text = "\ufeff# t x y z qx qy qz qw\n" + "\n".join([rows[0], rows[2], rows[1], rows[3], rows[3]]) + "\n"
    path = tmp_path / "est.txt"
    path.write_text(text, encoding="utf-8")
    with caplog.at_level("WARNING"):
        traj = read_trajectory(path)
    np.testing.assert_array_equal(traj.timestamps, [0.0, 1.0, 2.0, 3.0])
    np.testing.assert_array_equal(traj.positions[:, 0], [0.0, 1.0, 2.0, 3.0])
    assert "2 lines out of time order; sorted" in caplog.text and "1 repeated lines" in caplog.text
    path.write_text(rows[0] + "\n" + rows[1] + "\n" + "1.0 5 0 0 0 0 0 1\n" + rows[2] + "\n")
    twice = read_trajectory(path)
    assert list(twice.timestamps) == [0.0, 1.0, 1.0, 2.0] and list(twice.positions[:, 0]) == [0.0, 1.0, 5.0, 2.0]


def test_euroc_ground_truth_reads_as_evo_reads_it(tmp_path):
    """The 17-column EuRoC CSV (ns, p, q in w x y z, v, biases), auto-detected and by name, gives
    evo's own reading of the same file (its ``read_euroc_csv_trajectory``)."""
    from evo.tools import file_interface

    rng = np.random.default_rng(5)
    T = [se3.random_T(rng, max_trans=3.0) for _ in range(20)]
    t_ns = 1403715273262142976 + np.arange(20) * 5_000_000
    rows = ["#timestamp, p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], q_RS_w [], q_RS_x [], q_RS_y [], q_RS_z [], "
            "v_RS_R_x [m s^-1], v_RS_R_y [m s^-1], v_RS_R_z [m s^-1], b_w_RS_S_x [rad s^-1], b_w_RS_S_y [rad s^-1], "
            "b_w_RS_S_z [rad s^-1], b_a_RS_S_x [m s^-2], b_a_RS_S_y [m s^-2], b_a_RS_S_z [m s^-2]"]
    for t, M in zip(t_ns, T):
        qx, qy, qz, qw = se3.to_quat_xyzw(M[:3, :3])
        rows.append(",".join([str(t), *(f"{v:.9f}" for v in M[:3, 3]), *(f"{v:.9f}" for v in (qw, qx, qy, qz)),
                              *["0.1"] * 9]))
    path = tmp_path / "data.csv"
    path.write_text("\n".join(rows) + "\n")
    ours = read_trajectory(path)
    assert read_trajectory(path, "euroc").poses.shape == (20, 4, 4)
    evo = file_interface.read_euroc_csv_trajectory(str(path))
    np.testing.assert_allclose(ours.timestamps, evo.timestamps, atol=1e-6)
    np.testing.assert_allclose(ours.poses, np.array(evo.poses_se3), atol=1e-8)
