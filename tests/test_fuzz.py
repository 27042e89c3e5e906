"""Property-based fuzzing of every reader: clouds, trajectories, the IMU CSV, times, the config,
the RGB-D image lists and images. Each generated input is a valid file mutated (bytes flipped,
cut, spliced, lines shuffled, numbers swapped for junk) or raw junk; the reader must return a
well-formed result or raise one :class:`FlockmapError`, never anything else, and never hang
(a deadline per input).

``make test`` runs a small seeded slice (the ``ci`` profile); ``make fuzz`` runs the ``fuzz``
profile: 1,500 inputs per reader, 12,000 in all.
"""

from __future__ import annotations

import os

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from flockmap.config import load_config
from flockmap.datasets.generic import read_times
from flockmap.datasets.imu_csv import read_imu_csv
from flockmap.datasets.rgbd import read_color, read_depth
from flockmap.datasets.tum import read_file_list
from flockmap.errors import FlockmapError
from flockmap.io.clouds import read_points
from flockmap.io.trajectory import read_trajectory

settings.register_profile("ci", max_examples=30, deadline=5000, derandomize=True,
                          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
settings.register_profile("fuzz", max_examples=1500, deadline=5000, derandomize=True,
                          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
settings.load_profile(os.environ.get("FLOCKMAP_FUZZ_PROFILE", "ci"))


# ---------------------------------------------------------------------------- valid seeds


def _ply(binary: bool) -> bytes:
    pts = np.random.default_rng(0).uniform(-5, 5, (40, 3))
    head = (f"ply\nformat {'binary_little_endian' if binary else 'ascii'} 1.0\nelement vertex 40\n"
            "property double x\nproperty double y\nproperty double z\nend_header\n").encode()
    body = pts.astype("<f8").tobytes() if binary else "".join(f"{x} {y} {z}\n" for x, y, z in pts).encode()
    return head + body


def _pcd() -> bytes:
    pts = np.random.default_rng(1).uniform(-5, 5, (30, 3)).astype(np.float32)
    head = ("# .PCD v0.7\nVERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 30\nHEIGHT 1\n"
            "VIEWPOINT 0 0 0 1 0 0 0\nPOINTS 30\nDATA ascii\n")
    return (head + "".join(f"{x} {y} {z}\n" for x, y, z in pts)).encode()


SEEDS = {
    ".bin": np.random.default_rng(2).uniform(-5, 5, (50, 4)).astype("<f4").tobytes(),
    ".ply": _ply(True),
    ".pcd": _pcd(),
    ".xyz": "".join(f"{k} {k % 7} {k % 3} 0.5\n" for k in range(20)).encode(),
    "tum": "".join(f"{0.1 * k:.1f} {k} 0 0 0 0 0 1\n" for k in range(12)).encode(),
    "kitti": "".join(f"1 0 0 {k} 0 1 0 0 0 0 1 0\n" for k in range(12)).encode(),
    "log": "".join(f"{k} {k} {k + 1}\n1 0 0 {k}\n0 1 0 0\n0 0 1 0\n0 0 0 1\n" for k in range(5)).encode(),
    "imu": ("#timestamp [ns],w_x,w_y,w_z,a_x,a_y,a_z\n"
            + "".join(f"{5_000_000 * k},0.01,0,0,0,0,9.81\n" for k in range(30))).encode(),
    "times": "".join(f"{0.1 * k:.6f}\n" for k in range(15)).encode(),
    "config": b"odometry:\n  voxel_size: 0.8\nekf:\n  use_imu: false\nbackend:\n  loop_radius: 6.0\n",
    "rgb.txt": ("# color images\n" + "".join(f"{0.033 * k:.6f} rgb/{k:06d}.png\n" for k in range(10))).encode(),
}


@st.composite
def mutated(draw, seed: bytes):
    """A seed file after a few random edits, or raw bytes."""
    if draw(st.integers(0, 9)) == 0:
        return draw(st.binary(max_size=400))
    data = bytearray(seed)
    for _ in range(draw(st.integers(1, 4))):
        op = draw(st.sampled_from(["flip", "cut", "insert", "splice", "line", "number"]))
        at = draw(st.integers(0, max(len(data) - 1, 0)))
        if op == "flip" and data:
            data[at] = draw(st.integers(0, 255))
        elif op == "cut":
            del data[at: at + draw(st.integers(1, 64))]
        elif op == "insert":
            data[at:at] = draw(st.binary(min_size=1, max_size=16))
        elif op == "splice":
            data = data[:at] + data[draw(st.integers(0, max(len(data) - 1, 0))):]
        elif op == "line":
            lines = bytes(data).split(b"\n")
            draw(st.randoms(use_true_random=False)).shuffle(lines)
            data = bytearray(b"\n".join(lines))
        else:
            junk = draw(st.sampled_from([b"nan", b"inf", b"-1e308", b"1e400", b"0x10", b"", b"--", b"\xff\xfe",
                                         b"9" * 40, b"1,2", b" "]))
            data[at:at] = junk
    return bytes(data)


def _judged(call):
    """Run a reader; a FlockmapError is the promised outcome for bad input, anything else a bug."""
    try:
        return call()
    except FlockmapError as exc:
        assert "\n" not in str(exc).strip(), f"a multi-line error: {exc!r}"
        return None


# ------------------------------------------------------------------------------- readers


@pytest.mark.parametrize("ext", [".bin", ".ply", ".pcd", ".xyz"])
def test_fuzz_clouds(tmp_path, ext):
    @given(mutated(SEEDS[ext]))
    def check(data):
        path = tmp_path / f"scan{ext}"
        path.write_bytes(data)
        got = _judged(lambda: read_points(path))
        if got is not None:
            points, intensity = got
            assert points.ndim == 2 and points.shape[1] == 3 and len(points) > 0
            assert np.isfinite(points).all() and (intensity is None or len(intensity) == len(points))

    check()


@pytest.mark.parametrize("fmt", ["tum", "kitti", "log"])
def test_fuzz_trajectories(tmp_path, fmt):
    @given(mutated(SEEDS[fmt]), st.sampled_from(["auto", fmt]))
    def check(data, as_fmt):
        path = tmp_path / ("t.log" if fmt == "log" else "t.txt")
        path.write_bytes(data)
        traj = _judged(lambda: read_trajectory(path, as_fmt))
        if traj is not None:
            assert np.isfinite(traj.poses).all() and len(traj) > 0
            if traj.timestamps is not None:
                assert np.all(np.diff(traj.timestamps) >= 0)

    check()


def test_fuzz_imu_times_config_and_lists(tmp_path):
    @given(mutated(SEEDS["imu"]), mutated(SEEDS["times"]), mutated(SEEDS["config"]), mutated(SEEDS["rgb.txt"]))
    def check(imu, times, config, rgb_list):
        (tmp_path / "imu.csv").write_bytes(imu)
        got = _judged(lambda: read_imu_csv(tmp_path / "imu.csv"))
        if got is not None:
            assert np.isfinite(got.samples.accel).all() and np.all(np.diff(got.samples.t) > 0)
        (tmp_path / "times.txt").write_bytes(times)
        t = _judged(lambda: read_times(tmp_path / "times.txt"))
        if t is not None:
            assert np.isfinite(t).all()
        (tmp_path / "c.yaml").write_bytes(config)
        _judged(lambda: load_config(tmp_path / "c.yaml"))
        (tmp_path / "rgb.txt").write_bytes(rgb_list)
        _judged(lambda: read_file_list(tmp_path / "rgb.txt"))

    check()


def test_fuzz_images(tmp_path):
    import cv2

    ok, png = cv2.imencode(".png", np.random.default_rng(4).integers(0, 255, (12, 16, 3), dtype=np.uint8))
    ok2, depth = cv2.imencode(".png", np.random.default_rng(5).integers(0, 20000, (12, 16), dtype=np.uint16))
    assert ok and ok2

    @given(mutated(png.tobytes()), mutated(depth.tobytes()))
    def check(rgb_bytes, depth_bytes):
        (tmp_path / "c.png").write_bytes(rgb_bytes)
        rgb = _judged(lambda: read_color(tmp_path / "c.png"))
        if rgb is not None:
            assert rgb.dtype == np.uint8 and rgb.ndim == 3
        (tmp_path / "d.png").write_bytes(depth_bytes)
        d = _judged(lambda: read_depth(tmp_path / "d.png", 5000.0, 4.0))
        if d is not None:
            assert d.dtype == np.float32 and np.isfinite(d).all()

    check()

