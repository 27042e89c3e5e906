"""Bad input through the CLI: exit code 1, exactly one ``flockmap: error:`` line naming the file and
the problem, no traceback. ``--skip-bad-frames`` / ``--allow-imu-gaps`` turn some into warnings."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pytest
import yaml

import flockmap.cli as cli


@pytest.fixture
def run_cli():
    """``flockmap`` main, the full CLI."""
    return cli.main


def _bin(path: Path, n: int = 100, seed: int = 0) -> np.ndarray:
    arr = np.random.default_rng(seed).uniform(-10, 10, (n, 4)).astype(np.float32)
    arr.tofile(path)
    return arr


def _imu_lines(t_ns) -> list[str]:
    return ["#timestamp [ns],w_x,w_y,w_z,a_x,a_y,a_z"] + [f"{int(t)},0.0,0.0,0.01,0.0,0.0,9.81" for t in t_ns]


def make_sim(root: Path, n: int = 4) -> Path:
    """A minimal valid flockmap-sim folder: n scans at 10 Hz from t=0.05 s, 200 Hz IMU."""
    (root / "scans").mkdir(parents=True)
    t = 0.05 + 0.1 * np.arange(n)
    for k in range(n):
        _bin(root / "scans" / f"{k:06d}.bin", seed=k)
    (root / "times.txt").write_text("".join(f"{x:.6f}\n" for x in t))
    (root / "imu.csv").write_text("\n".join(_imu_lines(np.arange(0, int((t[-1] + 0.05) * 1e9), 5_000_000))) + "\n")
    gt = ["# timestamp tx ty tz qx qy qz qw"] + [f"{x:.6f} {x:.3f} 0 0 0 0 0 1" for x in t]
    (root / "groundtruth.txt").write_text("\n".join(gt) + "\n")
    meta = {
        "format": "flockmap-sim",
        "T_imu_lidar": np.eye(4).tolist(),
        "imu": {"accel_noise_density": 2e-3, "gyro_noise_density": 2.4e-4,
                "accel_bias_random_walk": 3e-4, "gyro_bias_random_walk": 2e-5, "rate_hz": 200.0},
    }
    (root / "meta.yaml").write_text(yaml.safe_dump(meta))
    return root


def one_error_line(capsys, rc: int, *needles: str) -> str:
    err = capsys.readouterr().err
    assert rc == 1, err
    assert "Traceback" not in err
    lines = err.splitlines()
    assert len(lines) == 1, err
    line = lines[0]
    assert line.startswith("flockmap: error: "), line
    for needle in needles:
        assert needle in line, f"{needle!r} not in {line!r}"
    return line


# --------------------------------------------------------------------------- scans


def test_bin_not_multiple_of_16(tmp_path, run_cli, capsys):
    root = make_sim(tmp_path / "sim")
    bad = root / "scans" / "000002.bin"
    bad.write_bytes(bad.read_bytes()[:-5])
    rc = run_cli(["inspect", str(root)])
    one_error_line(capsys, rc, str(bad), f"size {100 * 16 - 5} bytes is not a multiple of 16")


def test_empty_bin(tmp_path, run_cli, capsys):
    root = make_sim(tmp_path / "sim")
    bad = root / "scans" / "000001.bin"
    bad.write_bytes(b"")
    one_error_line(capsys, run_cli(["inspect", str(root)]), str(bad), "empty")


def test_empty_cloud_npy(tmp_path, run_cli, capsys):
    root = tmp_path / "g"
    root.mkdir()
    np.save(root / "a.npy", np.ones((10, 3)))
    np.save(root / "b.npy", np.zeros((0, 3)))
    one_error_line(capsys, run_cli(["inspect", str(root)]), str(root / "b.npy"), "empty point cloud (0 points)")


def test_nan_points(tmp_path, run_cli, capsys):
    root = tmp_path / "g"
    root.mkdir()
    arr = np.ones((50, 3))
    arr[[3, 7], 2] = np.nan
    np.save(root / "a.npy", np.ones((10, 3)))
    np.save(root / "b.npy", arr)
    one_error_line(capsys, run_cli(["inspect", str(root)]), str(root / "b.npy"), "2 of 50 points have NaN or inf")


def test_inf_points_in_bin(tmp_path, run_cli, capsys):
    root = make_sim(tmp_path / "sim")
    bad = root / "scans" / "000003.bin"
    arr = _bin(bad)
    arr[[1, 2, 3], 0] = np.inf
    arr.tofile(bad)
    one_error_line(capsys, run_cli(["inspect", str(root)]), str(bad), "3 of 100 points have NaN or inf")


def test_bad_ply(tmp_path, run_cli, capfd):
    root = tmp_path / "g"
    root.mkdir()
    (root / "a.ply").write_text("ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\n"
                                "property float y\nproperty float z\nend_header\n")
    rc = run_cli(["inspect", str(root)])
    err = capfd.readouterr().err  # capfd: Open3D's own C++ warnings must be silenced too
    assert rc == 1 and len(err.splitlines()) == 1 and str(root / "a.ply") in err and "no points" in err


def test_skip_bad_frames_turns_bad_scans_into_warnings(tmp_path, run_cli, capsys, caplog):
    root = make_sim(tmp_path / "sim", n=5)
    (root / "scans" / "000001.bin").write_bytes(b"\0" * 33)
    arr = _bin(root / "scans" / "000003.bin")
    arr[0, 1] = np.nan
    arr.tofile(root / "scans" / "000003.bin")
    with caplog.at_level(logging.WARNING):
        rc = run_cli(["inspect", str(root), "--skip-bad-frames"])
    out = capsys.readouterr().out
    assert rc == 0
    assert "frames        3 (2 of 5 scans skipped)" in out
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 2
    assert "000001.bin" in warnings[0] and "not a multiple of 16" in warnings[0]
    assert "000003.bin" in warnings[1] and "NaN or inf" in warnings[1]


def test_skip_bad_frames_from_config_file(tmp_path, run_cli, capsys):
    root = make_sim(tmp_path / "sim")
    (root / "scans" / "000000.bin").write_bytes(b"")
    cfg = tmp_path / "c.yaml"
    cfg.write_text("dataset:\n  skip_bad_frames: true\n")
    assert run_cli(["inspect", str(root), "--config", str(cfg)]) == 0
    assert "1 of 4 scans skipped" in capsys.readouterr().out


# --------------------------------------------------------------------------- folders and formats


def test_missing_folder(tmp_path, run_cli, capsys):
    missing = tmp_path / "nope"
    one_error_line(capsys, run_cli(["inspect", str(missing)]), f"{missing}: no such folder")


def test_undetectable_format(tmp_path, run_cli, capsys):
    root = tmp_path / "d"
    root.mkdir()
    (root / "notes.txt").write_text("hello")
    one_error_line(capsys, run_cli(["inspect", str(root)]), f"cannot detect the dataset format of {root}")


def test_unknown_meta_format(tmp_path, run_cli, capsys):
    root = make_sim(tmp_path / "sim")
    (root / "meta.yaml").write_text("format: pcap\n")
    one_error_line(capsys, run_cli(["inspect", str(root)]), "meta.yaml", "unknown dataset format 'pcap'")


def test_meta_missing_key(tmp_path, run_cli, capsys):
    root = make_sim(tmp_path / "sim")
    meta = yaml.safe_load((root / "meta.yaml").read_text())
    del meta["imu"]["gyro_noise_density"]
    (root / "meta.yaml").write_text(yaml.safe_dump(meta))
    one_error_line(capsys, run_cli(["inspect", str(root)]), "meta.yaml", "missing key imu.gyro_noise_density")


def test_kitti_several_sequences(tmp_path, run_cli, capsys):
    for seq in ("00", "05"):
        (tmp_path / "k" / "sequences" / seq / "velodyne").mkdir(parents=True)
    one_error_line(capsys, run_cli(["inspect", str(tmp_path / "k")]), "00, 05", "dataset.kitti_sequence")


# --------------------------------------------------------------------------- timestamps


def test_unsorted_times_txt(tmp_path, run_cli, capsys):
    root = make_sim(tmp_path / "sim")
    (root / "times.txt").write_text("0.05\n0.15\n0.10\n0.35\n")
    one_error_line(capsys, run_cli(["inspect", str(root)]), str(root / "times.txt"), "line 3", "strictly increasing")


def test_duplicate_times_txt(tmp_path, run_cli, capsys):
    root = make_sim(tmp_path / "sim")
    (root / "times.txt").write_text("0.05\n0.15\n0.25\n0.25\n")
    one_error_line(capsys, run_cli(["inspect", str(root)]), str(root / "times.txt"), "line 4", "duplicate")


def test_times_txt_too_short(tmp_path, run_cli, capsys):
    root = make_sim(tmp_path / "sim")
    (root / "times.txt").write_text("0.05\n0.15\n")
    one_error_line(capsys, run_cli(["inspect", str(root)]), str(root / "times.txt"), "2 timestamps", "000003.bin")


def test_unsorted_groundtruth_is_sorted_with_a_warning(tmp_path, run_cli, capsys, caplog):
    """As evo reads it: two swapped lines are put back in time order, and the reader says so once."""
    root = tmp_path / "g"
    root.mkdir()
    for k in range(3):
        np.save(root / f"{k}.npy", np.ones((5, 3)))
    (root / "groundtruth.txt").write_text("# t x y z qx qy qz qw\n1 0 0 0 0 0 0 1\n0.5 0 0 0 0 0 0 1\n2 0 0 0 0 0 0 1\n")
    with caplog.at_level(logging.WARNING):
        assert run_cli(["inspect", str(root)]) == 0
    assert f"{root / 'groundtruth.txt'}: 2 lines out of time order; sorted by timestamp" in caplog.text


def test_unsorted_imu_csv(tmp_path, run_cli, capsys):
    root = make_sim(tmp_path / "sim")
    lines = (root / "imu.csv").read_text().splitlines()
    lines[10], lines[11] = lines[11], lines[10]
    (root / "imu.csv").write_text("\n".join(lines) + "\n")
    one_error_line(capsys, run_cli(["inspect", str(root)]), str(root / "imu.csv"), "line 12", "goes backwards")


def test_duplicate_imu_timestamp(tmp_path, run_cli, capsys):
    root = make_sim(tmp_path / "sim")
    lines = (root / "imu.csv").read_text().splitlines()
    lines[6] = lines[5]
    (root / "imu.csv").write_text("\n".join(lines) + "\n")
    one_error_line(capsys, run_cli(["inspect", str(root)]), str(root / "imu.csv"), "line 7", "duplicate timestamp")


@pytest.mark.parametrize(
    "row, needles",
    [
        ("5000000,0,0,0,0,0", ("line 2", "6 columns, expected 7")),
        ("5000000,0,0,abc,0,0,9.81", ("line 2", "non-numeric value 'abc'")),
        ("5000000,0,0,nan,0,0,9.81", ("line 2", "non-finite")),
        ("5.0e6,0,0,0,0,0,9.81", ("line 2", "not an integer number of nanoseconds")),
    ],
)
def test_malformed_imu_csv(tmp_path, run_cli, capsys, row, needles):
    root = make_sim(tmp_path / "sim")
    lines = (root / "imu.csv").read_text().splitlines()
    lines[1] = row
    (root / "imu.csv").write_text("\n".join(lines) + "\n")
    one_error_line(capsys, run_cli(["inspect", str(root)]), str(root / "imu.csv"), *needles)


def test_empty_imu_csv(tmp_path, run_cli, capsys):
    root = make_sim(tmp_path / "sim")
    (root / "imu.csv").write_text("#timestamp [ns],w_x,w_y,w_z,a_x,a_y,a_z\n")
    one_error_line(capsys, run_cli(["inspect", str(root)]), str(root / "imu.csv"), "empty IMU file")


def test_imu_clock_mismatch(tmp_path, run_cli, capsys):
    root = make_sim(tmp_path / "sim")
    t_ns = 1_700_000_000_000_000_000 + np.arange(0, 400_000_000, 5_000_000)
    (root / "imu.csv").write_text("\n".join(_imu_lines(t_ns)) + "\n")
    one_error_line(capsys, run_cli(["inspect", str(root)]), str(root / "imu.csv"), "clocks do not match")


# --------------------------------------------------------------------------- IMU gaps


def _with_gaps(root: Path) -> None:
    t_ns = np.arange(0, 450_000_000, 5_000_000)
    keep = ~(((t_ns > 100_000_000) & (t_ns < 200_000_000)) | ((t_ns > 300_000_000) & (t_ns < 360_000_000)))
    (root / "imu.csv").write_text("\n".join(_imu_lines(t_ns[keep])) + "\n")


def test_imu_gaps_are_an_error(tmp_path, run_cli, capsys):
    root = make_sim(tmp_path / "sim")
    _with_gaps(root)
    line = one_error_line(
        capsys, run_cli(["inspect", str(root)]), str(root / "imu.csv"),
        "IMU gap of 0.100 s at t=0.100 s (nominal period 0.005 s, 2 gaps in all)", "--allow-imu-gaps",
    )
    assert line.endswith("pass --allow-imu-gaps to predict through gaps with constant velocity")


def test_allow_imu_gaps(tmp_path, run_cli, capsys, caplog):
    root = make_sim(tmp_path / "sim")
    _with_gaps(root)
    with caplog.at_level(logging.WARNING):
        rc = run_cli(["inspect", str(root), "--allow-imu-gaps"])
    out = capsys.readouterr().out
    assert rc == 0
    assert "2 gaps" in out and "0.100 s at t=0.100 s" in out and "0.060 s at t=0.300 s" in out
    gap_warnings = [r for r in caplog.records if "IMU gap" in r.getMessage()]
    assert len(gap_warnings) == 2


def test_a_bug_is_an_internal_error_not_bad_input(run_cli, tmp_path, capsys, monkeypatch):
    """An unexpected exception says it is flockmap's fault (exit 70); -v shows its traceback.
    Bad input stays one line at exit 1, and -v adds where it was raised."""
    def broken(args):
        raise ZeroDivisionError("float division by zero")

    real_build = cli.build_parser

    def build_with_a_bug():
        parser = real_build()
        for action in parser._subparsers._group_actions:
            action.choices["inspect"].set_defaults(func=broken)
        return parser

    data = make_sim(tmp_path / "sim")
    monkeypatch.setattr(cli, "build_parser", build_with_a_bug)
    assert run_cli(["inspect", str(data)]) == cli.EXIT_INTERNAL
    err = capsys.readouterr().err
    assert "Traceback" not in err and err.strip().splitlines() == [
        "flockmap: internal error (a bug in flockmap): ZeroDivisionError: float division by zero "
        "(run with -v for the traceback)"]
    assert run_cli(["-v", "inspect", str(data)]) == cli.EXIT_INTERNAL
    err = capsys.readouterr().err
    assert "Traceback" in err and "in broken" in err and "internal error" in err.splitlines()[-1]
    # bad input: one line at exit 1; under -v the same last line, after the traceback
    monkeypatch.setattr(cli, "build_parser", real_build)
    assert run_cli(["inspect", str(tmp_path / "nowhere")]) == 1
    quiet = capsys.readouterr().err.strip().splitlines()
    assert len(quiet) == 1 and quiet[0].startswith("flockmap: error: ")
    assert run_cli(["-v", "inspect", str(tmp_path / "nowhere")]) == 1
    loud = capsys.readouterr().err.strip().splitlines()
    assert loud[-1] == quiet[0] and any(line.startswith("Traceback") for line in loud)


def test_results_folder_is_checked_before_any_work(run_cli, tmp_path, capsys):
    """A file, a path under a file, the input itself, a folder of someone else's files: one line,
    exit 1, before the run starts, and nothing touched."""
    data = make_sim(tmp_path / "sim")
    a_file = tmp_path / "a_file"
    a_file.write_text("keep me\n")
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine\n")
    for out, needle in [(a_file, "exists and is not a folder"), (a_file / "x", "is a file, so nothing can be written"),
                        (data, "lies inside the input"), (data / "results", "lies inside the input"),
                        (foreign, "holds files flockmap did not write (notes.txt)")]:
        rc = run_cli(["run", str(data), "--out", str(out), "--no-progress", "--no-snapshot"])
        one_error_line(capsys, rc, str(out), needle)
    assert a_file.read_text() == "keep me\n" and sorted(p.name for p in foreign.iterdir()) == ["notes.txt"]
    assert not (data / "results").exists() and not (data / "map.ply").exists()


def test_a_failed_run_keeps_the_previous_results_whole(run_cli, tmp_path, capsys, monkeypatch):
    """A results folder is always one run's: a run that fails (or is interrupted) into the folder of
    an earlier run leaves the earlier run as it was; a run that succeeds replaces it whole."""
    import json

    import flockmap.pipeline as pipeline

    data = make_sim(tmp_path / "sim", n=6)
    out = tmp_path / "out"
    assert run_cli(["run", str(data), "--out", str(out), "--no-progress", "--no-snapshot"]) == 0
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    assert json.loads(before["report.json"])["frames"] == 6 and ".flockmap-results" in before

    def interrupted(*args, **kwargs):
        (out / "trajectory_tum.txt").write_text("half\n")  # what a run writes before it dies
        raise KeyboardInterrupt

    monkeypatch.setattr(pipeline, "run_dataset", interrupted)
    assert run_cli(["run", str(data), "--out", str(out), "--no-progress", "--no-snapshot"]) == 130
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    assert not (tmp_path / ".out.previous").exists()
    monkeypatch.undo()
    shorter = make_sim(tmp_path / "sim3", n=3)
    capsys.readouterr()
    assert run_cli(["run", str(shorter), "--out", str(out), "--no-progress", "--no-snapshot"]) == 0
    assert json.loads((out / "report.json").read_text())["frames"] == 3
    assert len((out / "trajectory_tum.txt").read_text().splitlines()) == 1 + 3  # header + the new run's poses
    assert not (tmp_path / ".out.previous").exists()


def test_arguments_that_crashed_late_are_refused_at_the_door(run_cli, tmp_path, capsys):
    """render into a folder, a config that is not UTF-8, seeds OpenCV/Open3D cannot take, a swarm
    that would eat the memory: each is one line before any work (usage errors exit 2)."""
    data = make_sim(tmp_path / "sim")
    (tmp_path / "folder").mkdir()
    map_ply = tmp_path / "m.ply"
    from flockmap.io.clouds import write_points_ply

    write_points_ply(map_ply, np.random.default_rng(0).uniform(-5, 5, (100, 3)))
    one_error_line(capsys, run_cli(["render", str(map_ply), "--out", str(tmp_path / "folder")]), "is a folder")
    bad = tmp_path / "latin1.yaml"
    bad.write_bytes(b"odometry:\n  voxel_size: 1.0  # \xff\xfe\n")
    one_error_line(capsys, run_cli(["run", str(data), "--config", str(bad), "--out", str(tmp_path / "r")]),
                   str(bad), "not UTF-8")
    for argv in (["tune", str(data), "--seed", "-1", "--out", str(tmp_path / "t")],
                 ["register", str(map_ply), str(map_ply), "--method", "ransac", "--seed", str(2**40),
                  "--out", str(tmp_path / "g")],
                 ["tune", str(data), "--particles", "100000000", "--out", str(tmp_path / "t")]):
        with pytest.raises(SystemExit) as exit_info:
            run_cli(argv)
        assert exit_info.value.code == 2
        assert "must be within" in capsys.readouterr().err
    assert not any((tmp_path / name).exists() for name in ("r", "t", "g"))


def test_messages_say_what_went_wrong_and_where(run_cli, tmp_path, capsys):
    """No usable frame, an absurd IMU sample, a bad simulator flag: one line that says so, not a
    failure further down (an Open3D write, a voxel overflow, a 'defaults' config)."""
    far = make_sim(tmp_path / "far")
    for f in (far / "scans").glob("*.bin"):
        a = np.fromfile(f, dtype="<f4").reshape(-1, 4)
        a[:, :3] += 1e12
        a.tofile(f)
    one_error_line(capsys, run_cli(["run", str(far), "--out", str(tmp_path / "o1"), "--no-progress"]),
                   "no frame was usable: the map is empty (4 of 4 scans held no point within 1-80 m")
    broken = make_sim(tmp_path / "broken")
    for f in (broken / "scans").glob("*.bin"):
        f.write_bytes(f.read_bytes()[:8])
    one_error_line(capsys, run_cli(["run", str(broken), "--skip-bad-frames", "--out", str(tmp_path / "o2"),
                                    "--no-progress"]), str(broken), "no frame was usable (all 4 were skipped")
    wild = make_sim(tmp_path / "wild")
    lines = (wild / "imu.csv").read_text().splitlines()
    lines[3] = ",".join(lines[3].split(",")[:4] + ["1e30", "0.0", "9.81"])
    (wild / "imu.csv").write_text("\n".join(lines) + "\n")
    one_error_line(capsys, run_cli(["inspect", str(wild)]), f"{wild / 'imu.csv'} line 4", "specific force beyond")
    one_error_line(capsys, run_cli(["simulate", "--sensor", "rgbd", "--width", "7", "--out", str(tmp_path / "s")]),
                   "command-line options: invalid config: simulator.rgbd", "width, height >= 8")
    assert not any((tmp_path / n).exists() for n in ("o1", "o2", "s"))
