"""ATE/RPE: parity with evo (the reference implementation, a test-only GPL dependency), the
checks at the door, and ``flockmap evaluate`` end to end.

Parity cases are seeded synthetic pairs the code was never tuned on, plus the real EuRoC and
KITTI pairs when the shared data is present. Files are written with our writers and read by
both sides, so the I/O is part of what is compared.
"""

from __future__ import annotations

import copy
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from flockmap import cli
from flockmap.errors import EvaluationError
from flockmap.evaluation.metrics import apply_alignment, associate, evaluate, umeyama_alignment
from flockmap.io.trajectory import Trajectory, read_trajectory, write_kitti, write_tum
from conftest import require
from flockmap.geometry import se3

evo_metrics = pytest.importorskip("evo.core.metrics")
from evo.core import sync as evo_sync  # noqa: E402
from evo.main_ape import ape as evo_ape  # noqa: E402
from evo.main_rpe import rpe as evo_rpe  # noqa: E402
from evo.tools import file_interface as evo_files  # noqa: E402

REL = 1e-6

# ------------------------------------------------------------------------------------------
# synthetic trajectories


def smooth_motion(rng: np.random.Generator):
    """A random smooth trajectory t -> T_world_sensor(t) (sums of sinusoids, a slow spin)."""
    amp = rng.uniform(0.5, 5.0, size=(3, 3))
    freq = rng.uniform(0.05, 0.4, size=(3, 3))
    phase = rng.uniform(0, 2 * np.pi, size=(3, 3))
    vel = rng.uniform(-0.5, 0.5, size=3)
    rot_amp = rng.uniform(0.1, 0.6, size=3)
    rot_freq = rng.uniform(0.05, 0.3, size=3)
    spin = rng.uniform(-0.2, 0.2)

    def poses(times: np.ndarray) -> np.ndarray:
        out = np.empty((len(times), 4, 4))
        for k, t in enumerate(times):
            p = (amp * np.sin(freq * t + phase)).sum(axis=0) + vel * t
            rotvec = rot_amp * np.sin(rot_freq * t) + np.array([0.0, 0.0, spin * t])
            out[k] = se3.make_T(se3.so3_exp(rotvec), p)
        return out

    return poses


def perturbed(rng, poses, times, *, noise_t=0.02, noise_r=0.005, drift=0.01, yaw_drift=0.002, scale=1.0):
    """An estimate: drift D(t) on the left, noise on the right, then scale and a random world offset."""
    T_off = se3.random_T(rng, max_trans=20.0)
    out = np.empty_like(poses)
    drift_dir = rng.normal(size=3)
    for k, (Q, t) in enumerate(zip(poses, times)):
        D = se3.make_T(se3.so3_exp([0.0, 0.0, yaw_drift * t]), drift * t * drift_dir)
        N = se3.make_T(se3.so3_exp(rng.normal(scale=noise_r, size=3)), rng.normal(scale=noise_t, size=3))
        P = D @ Q @ N
        P[:3, 3] *= scale
        out[k] = T_off @ P
    return out


def tum_pair(seed: int, gt_hz: float, est_hz: float, jitter: float, offset: float, scale: float = 1.0,
             span: tuple[float, float] = (2.0, 28.0)):
    """GT over 30 s and an estimate over ``span`` at another rate, jittered and offset in time."""
    rng = np.random.default_rng(seed)
    motion = smooth_motion(rng)
    t0 = 1.6e9 + rng.uniform(0, 1000)
    t_gt = t0 + np.arange(0.0, 30.0, 1.0 / gt_hz)
    t_est = t0 + np.arange(*span, 1.0 / est_hz) + offset
    t_est = np.sort(t_est + rng.uniform(-jitter, jitter, size=len(t_est)))
    gt = Trajectory(motion(t_gt), t_gt)
    est = Trajectory(perturbed(rng, motion(t_est), t_est - t0, scale=scale), t_est)
    return gt, est


def kitti_pair(seed: int, n: int = 400, scale: float = 1.0):
    rng = np.random.default_rng(seed)
    motion = smooth_motion(rng)
    times = np.arange(n) * 0.1
    gt_poses = motion(times)
    return Trajectory(gt_poses), Trajectory(perturbed(rng, gt_poses, times, scale=scale))


# ------------------------------------------------------------------------------------------
# evo as the oracle


def evo_result(fmt: str, gt_path: Path, est_path: Path, align: str, delta, max_diff: float = 0.01, unit: str = "f"):
    """The numbers of ``evo_ape``/``evo_rpe <fmt> gt est [-a|-as] --delta d --delta_unit f|m``."""
    read = evo_files.read_tum_trajectory_file if fmt == "tum" else evo_files.read_kitti_poses_file
    ref, est = read(str(gt_path)), read(str(est_path))
    if fmt == "tum":
        ref, est = evo_sync.associate_trajectories(ref, est, max_diff=max_diff)
    kw = dict(align=align != "none", correct_scale=align == "sim3")
    rel = evo_metrics.PoseRelation

    def run(fn, relation, **extra):
        return fn(copy.deepcopy(ref), copy.deepcopy(est), relation, **kw, **extra).stats

    ape = run(evo_ape, rel.translation_part)
    rpe_kw = dict(delta=delta, delta_unit=evo_metrics.Unit.frames if unit == "f" else evo_metrics.Unit.meters)
    rpe_t = run(evo_rpe, rel.translation_part, **rpe_kw)
    rpe_r = run(evo_rpe, rel.rotation_angle_deg, **rpe_kw)
    summary = {
        "ate": {k: float(ape[k]) for k in ("rmse", "mean", "median", "max")},
        "rpe": {"trans_rmse": float(rpe_t["rmse"]), "rot_rmse_deg": float(rpe_r["rmse"]), "delta": delta},
        "pairs": ref.num_poses,
    }
    return summary, ref


def assert_same(ours: dict, theirs: dict) -> None:
    """Every number evo gives is ours (ours also hold the delta unit, the RPE pair count, the KITTI drift)."""
    assert ours["pairs"] == theirs["pairs"]
    for group in ("ate", "rpe"):
        assert set(theirs[group]) <= set(ours[group])
        for key, value in theirs[group].items():
            assert ours[group][key] == pytest.approx(value, rel=REL, abs=0), f"{group}.{key}"


def check_parity(tmp_path, fmt, gt, est, align, delta, max_diff=0.01):
    write = write_tum if fmt == "tum" else write_kitti
    gt_path, est_path = write(tmp_path / "gt.txt", gt), write(tmp_path / "est.txt", est)
    ours = evaluate(read_trajectory(gt_path), read_trajectory(est_path), align, delta, max_diff)
    theirs, evo_ref = evo_result(fmt, gt_path, est_path, align, delta, max_diff)
    assert_same(ours.to_json(), theirs)
    return ours, evo_ref


TUM_CASES = [
    # seed, gt_hz, est_hz, jitter, offset, scale, est span, align, delta
    (11, 20.0, 30.0, 0.004, 0.003, 1.0, (2.0, 28.0), "se3", 1),  # est longer: GT stamps searched in est
    (12, 20.0, 10.0, 0.012, -0.002, 1.0, (2.0, 28.0), "se3", 1),  # est shorter
    (13, 25.0, 25.0, 0.012, 0.001, 0.7, (0.0, 30.0), "sim3", 1),  # equal lengths: est searched in GT
    (14, 30.0, 20.0, 0.003, 0.004, 1.3, (2.0, 28.0), "sim3", 5),
    (15, 20.0, 20.0, 0.002, 0.0, 1.0, (2.0, 28.0), "none", 3),  # every est pose matched
]


@pytest.mark.parametrize("seed,gt_hz,est_hz,jitter,offset,scale,span,align,delta", TUM_CASES)
def test_tum_parity_with_evo(tmp_path, seed, gt_hz, est_hz, jitter, offset, scale, span, align, delta):
    gt, est = tum_pair(seed, gt_hz, est_hz, jitter, offset, scale, span)
    if seed == 13:
        assert len(gt) == len(est)
    ours, evo_ref = check_parity(tmp_path, "tum", gt, est, align, delta)
    i_ref, _ = associate(read_trajectory(tmp_path / "gt.txt"), read_trajectory(tmp_path / "est.txt"))
    np.testing.assert_array_equal(gt.timestamps[i_ref], evo_ref.timestamps)  # the same association
    all_matched = seed == 15
    assert (ours.pairs == len(est)) if all_matched else (0 < ours.pairs < min(len(gt), len(est)))


def test_tum_parity_with_wider_window(tmp_path):
    gt, est = tum_pair(16, 20.0, 30.0, 0.01, 0.005)
    check_parity(tmp_path, "tum", gt, est, "se3", 2, max_diff=0.02)


@pytest.mark.parametrize("seed,scale,align,delta", [(21, 1.0, "se3", 1), (22, 0.5, "sim3", 1),
                                                    (23, 1.0, "none", 10), (24, 2.0, "sim3", 4)])
def test_kitti_parity_with_evo(tmp_path, seed, scale, align, delta):
    gt, est = kitti_pair(seed, scale=scale)
    check_parity(tmp_path, "kitti", gt, est, align, delta)


@pytest.mark.parametrize("align,delta", [("se3", 1), ("sim3", 1), ("none", 1), ("se3", 10)])
def test_euroc_openvins_parity_with_evo(shared_data, align, delta):
    root = shared_data / "euroc_V1_01_easy_micro"
    gt_path = require(root / "groundtruth_evo" / "V101_gt.txt")
    est_path = require(root / "estimate_evo" / "V101_openvins.txt")
    ours = evaluate(read_trajectory(gt_path), read_trajectory(est_path), align, delta)
    theirs, _ = evo_result("tum", gt_path, est_path, align, delta)
    assert_same(ours.to_json(), theirs)
    assert ours.pairs == 2760


@pytest.mark.parametrize("align", ["se3", "sim3"])
def test_kitti_00_perturbed_parity_with_evo(shared_data, tmp_path, align):
    gt_path = require(shared_data / "kitti_odometry_00_scans_1-10" / "poses" / "00.txt")
    gt = read_trajectory(gt_path)
    rng = np.random.default_rng(7)
    est = Trajectory(perturbed(rng, gt.poses, np.arange(len(gt)) * 0.1, noise_t=0.05, drift=0.02,
                               scale=1.1 if align == "sim3" else 1.0))
    est_path = write_kitti(tmp_path / "est.txt", est)
    ours = evaluate(gt, read_trajectory(est_path), align)
    theirs, _ = evo_result("kitti", gt_path, est_path, align, 1)
    assert_same(ours.to_json(), theirs)


def test_evo_cli_scripts_agree(shared_data, tmp_path):
    """The installed ``evo_ape``/``evo_rpe`` scripts themselves, not only their Python API."""
    root = shared_data / "euroc_V1_01_easy_micro"
    gt = str(require(root / "groundtruth_evo" / "V101_gt.txt"))
    est = str(require(root / "estimate_evo" / "V101_openvins.txt"))
    bindir = Path(sys.executable).parent
    stats = {}
    for name, tool, extra in (("ape", "evo_ape", []), ("rpe_t", "evo_rpe", ["--delta", "1", "--delta_unit", "f"]),
                              ("rpe_r", "evo_rpe", ["--delta", "1", "--delta_unit", "f", "-r", "angle_deg"])):
        out = tmp_path / f"{name}.zip"
        subprocess.run([str(bindir / tool), "tum", gt, est, "-as", *extra, "--save_results", str(out),
                        "--no_warnings"], check=True, capture_output=True, timeout=60)
        stats[name] = evo_files.load_res_file(out).stats
    ours = evaluate(read_trajectory(gt), read_trajectory(est), "sim3").to_json()
    assert ours["ate"]["rmse"] == pytest.approx(stats["ape"]["rmse"], rel=REL)
    assert ours["ate"]["max"] == pytest.approx(stats["ape"]["max"], rel=REL)
    assert ours["rpe"]["trans_rmse"] == pytest.approx(stats["rpe_t"]["rmse"], rel=REL)
    assert ours["rpe"]["rot_rmse_deg"] == pytest.approx(stats["rpe_r"]["rmse"], rel=REL)


# ------------------------------------------------------------------------------------------
# building blocks


def test_umeyama_recovers_a_known_similarity():
    rng = np.random.default_rng(3)
    src = rng.normal(size=(50, 3)) * 4.0
    T = se3.random_T(rng, max_trans=10.0)
    dst = 2.5 * src @ T[:3, :3].T + T[:3, 3]
    R, t, s = umeyama_alignment(src, dst, with_scale=True)
    np.testing.assert_allclose(R, T[:3, :3], atol=1e-12)
    np.testing.assert_allclose(t, T[:3, 3], atol=1e-10)
    assert s == pytest.approx(2.5, rel=1e-12)
    R, t, s = umeyama_alignment(src, dst / 2.5, with_scale=False)
    assert s == 1.0 and se3.is_rigid(se3.make_T(R, t))


def test_umeyama_matches_evo():
    from evo.core.geometry import umeyama_alignment as evo_umeyama

    rng = np.random.default_rng(4)
    src, dst = rng.normal(size=(40, 3)), rng.normal(size=(40, 3))
    for with_scale in (False, True):
        ours, theirs = umeyama_alignment(src, dst, with_scale), evo_umeyama(src.T, dst.T, with_scale)
        for a, b in zip(ours, theirs):
            np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-14)


def test_apply_alignment_keeps_poses_rigid_and_scales_translation():
    rng = np.random.default_rng(5)
    poses = np.array([se3.random_T(rng) for _ in range(5)])
    R = se3.random_T(rng)[:3, :3]
    out = apply_alignment(poses, R, np.array([1.0, 2.0, 3.0]), 2.0)
    assert all(se3.is_rigid(T) for T in out)
    np.testing.assert_allclose(out[:, :3, 3], 2.0 * poses[:, :3, 3] @ R.T + [1, 2, 3], atol=1e-12)


def test_association_rule_matches_evo_on_edge_cases():
    """Ties go to the earlier stamp; the window is inclusive; out-of-range stamps are dropped."""
    from evo.core.sync import matching_time_indices

    long_stamps = np.array([0.0, 0.5, 1.0, 1.5, 2.0, 2.5])
    short_stamps = np.array([-0.25, 0.25, 0.75, 1.0, 1.375, 2.75, 3.0])
    ref = Trajectory(np.stack([np.eye(4)] * 6), long_stamps)
    est = Trajectory(np.stack([np.eye(4)] * 7), short_stamps)
    for max_diff in (0.0, 0.125, 0.25, 0.3):
        i_ref, i_est = associate(ref, est, max_diff)  # est longer: ref searched in est
        evo_ref, evo_est = matching_time_indices(long_stamps, short_stamps, max_diff)
        assert (list(i_ref), list(i_est)) == (evo_ref, evo_est)
        i_est2, i_ref2 = associate(est, ref, max_diff)
        assert (list(i_ref2), list(i_est2)) == (evo_ref, evo_est)
    i_ref, i_est = associate(ref, est, 0.25)
    assert list(zip(i_ref, i_est)) == [(0, 0), (1, 1), (2, 3), (3, 4), (5, 5)]


def test_association_direction_on_equal_lengths_matches_evo():
    """Nearest-neighbour matching is not symmetric: on a tie in length evo searches the estimate."""
    from evo.core.trajectory import PoseTrajectory3D

    ref_t, est_t = np.array([0.0, 1.0, 1.1]), np.array([0.95, 1.04, 5.0])
    ref, est = Trajectory(np.stack([np.eye(4)] * 3), ref_t), Trajectory(np.stack([np.eye(4)] * 3), est_t)
    i_ref, i_est = associate(ref, est, 0.1)
    assert list(zip(i_ref, i_est)) == [(1, 0), (1, 1)]  # searching ref in est would give (1,1), (2,1)

    def evo_traj(t):
        return PoseTrajectory3D(np.zeros((len(t), 3)), np.tile([1.0, 0, 0, 0], (len(t), 1)), t)

    evo_ref, evo_est = evo_sync.associate_trajectories(evo_traj(ref_t), evo_traj(est_t), max_diff=0.1)
    np.testing.assert_array_equal(ref_t[i_ref], evo_ref.timestamps)
    np.testing.assert_array_equal(est_t[i_est], evo_est.timestamps)


def test_index_association_needs_equal_lengths(tmp_path, capsys):
    """Untimed trajectories pair by index only when they are equally long: a KITTI estimate cut to
    4 of 7 poses is refused, as ``evo_ape kitti`` refuses it ("data matrices must have the same shape")."""
    from flockmap import cli
    from flockmap.io.trajectory import write_kitti

    a = Trajectory(np.stack([se3.make_T(t=[float(k), float(k * k), 0.0]) for k in range(7)]))
    b = Trajectory(a.poses[:4], np.arange(4.0))
    with pytest.raises(EvaluationError, match="the reference has 7 poses and the estimate 4, with no timestamps on one"):
        associate(a, b)
    i_a, i_b = associate(a, Trajectory(a.poses))
    assert list(i_a) == list(i_b) == list(range(7))
    write_kitti(tmp_path / "gt.txt", a)
    write_kitti(tmp_path / "cut.txt", Trajectory(a.poses[:4]))
    assert cli.main(["evaluate", str(tmp_path / "gt.txt"), str(tmp_path / "cut.txt")]) == 1
    assert "7 poses and the estimate 4" in capsys.readouterr().err


def test_a_thin_timestamp_association_is_warned_with_the_counts(caplog):
    gt = Trajectory(np.stack([se3.make_T(t=[float(k), float(k % 3), 0.0]) for k in range(20)]), np.arange(20.0))
    est = Trajectory(gt.poses[:10], np.arange(10.0) + 15.0)  # only 5 stamps overlap
    with caplog.at_level("WARNING"):
        assert evaluate(gt, est, align="none").pairs == 5
    assert "associated only 5 of 10 possible poses" in caplog.text


def test_perfect_estimate_has_zero_error_and_recovers_the_offset():
    gt, _ = kitti_pair(31, n=50)
    T = se3.random_T(np.random.default_rng(0), max_trans=5.0)
    est = Trajectory(np.array([se3.inv(T) @ Q for Q in gt.poses]))
    result = evaluate(gt, est, "se3")
    assert result.ate.max < 1e-9 and result.rpe_trans_rmse < 1e-9 and result.rpe_rot_rmse_deg < 1e-6
    np.testing.assert_allclose(result.T_ref_est, T, atol=1e-9)
    assert result.pairs == 50 and len(result.ate_errors) == 50 and len(result.rpe_trans_errors) == 49


def test_ate_axes_split_a_known_error_into_horizontal_and_vertical():
    """Without alignment, errors of +-3 cm in z and 4 cm in x on alternate poses: vertical RMSE
    3 cm / sqrt(2), horizontal 4 cm / sqrt(2), and the split's squares sum to the ATE's."""
    gt, _ = kitti_pair(33, n=40)
    est = copy.deepcopy(gt)
    est.poses[0::2, 2, 3] += 0.03
    est.poses[1::2, 0, 3] -= 0.04
    r = evaluate(gt, est, "none")
    horizontal, vertical = r.ate_axes_rmse()
    assert vertical == pytest.approx(0.03 / np.sqrt(2)) and horizontal == pytest.approx(0.04 / np.sqrt(2))
    assert horizontal**2 + vertical**2 == pytest.approx(r.ate.rmse**2)


def test_rpe_uses_consecutive_not_overlapping_pairs():
    gt, est = kitti_pair(32, n=23)
    assert len(evaluate(gt, est, "none", delta=5).rpe_trans_errors) == 4  # (0,5) (5,10) (10,15) (15,20)


# ------------------------------------------------------------------------------------------
# checks at the door


def _line(n: int, stamps: bool = False) -> Trajectory:
    poses = np.stack([se3.make_T(t=[float(i), 0.0, 0.0]) for i in range(n)])
    return Trajectory(poses, np.arange(n, dtype=float) if stamps else None)


@pytest.mark.parametrize("kwargs,problem", [
    (dict(align="affine"), "unknown alignment 'affine'"),
    (dict(delta=0), "delta must be a whole number"),
    (dict(delta=1.5), "delta must be a whole number"),
    (dict(max_time_diff=-1.0), "max_time_diff"),
    (dict(max_time_diff=float("nan")), "max_time_diff"),
])
def test_bad_arguments(kwargs, problem):
    gt, est = kitti_pair(33, n=10)
    with pytest.raises(EvaluationError, match=problem):
        evaluate(gt, est, **kwargs)


def test_too_few_pairs_and_too_large_delta():
    gt, est = kitti_pair(34, n=10)
    with pytest.raises(EvaluationError, match="only 2 associated pose.*se3 alignment needs at least 3"):
        evaluate(Trajectory(gt.poses[:2]), Trajectory(est.poses[:2]), "se3")
    with pytest.raises(EvaluationError, match="only 1 associated pose.*needs at least 2"):
        evaluate(Trajectory(gt.poses[:1]), Trajectory(est.poses[:1]), "none")
    with pytest.raises(EvaluationError, match="RPE delta 10 needs at least 11 associated poses, got 10"):
        evaluate(gt, est, "se3", delta=10)
    assert evaluate(gt, est, "se3", delta=9).rpe_trans_errors.size == 1


def test_no_matching_timestamps():
    gt = _line(10, stamps=True)
    est = Trajectory(gt.poses, gt.timestamps + 100.0)
    with pytest.raises(EvaluationError, match="no timestamps match within 0.01 s"):
        evaluate(gt, est)


def test_unsorted_timestamps_built_in_code():
    gt = _line(5, stamps=True)
    est = Trajectory(gt.poses, gt.timestamps[::-1].copy())
    with pytest.raises(EvaluationError, match="estimate timestamps are not in increasing order"):
        evaluate(gt, est)


def test_a_repeated_ground_truth_stamp_matches_evo(tmp_path):
    """Real TUM ground truth repeats a timestamp (fr2/desk); evo reads and associates it, and so
    does flockmap, to the same numbers (1e-6)."""
    from evo.core import sync
    from evo.tools import file_interface

    from flockmap.io.trajectory import read_tum, write_tum

    rng = np.random.default_rng(11)
    t = np.round(np.arange(60) * 0.1, 6)
    t[30] = t[29]  # the repeat
    gt = Trajectory(np.stack([se3.from_yaw(0.05 * k, [0.3 * k, np.sin(0.2 * k), 0.01 * k]) for k in range(60)]), t)
    est_t = t[::2] + 0.003  # one estimate stamp falls on the repeated pair
    est = Trajectory(np.stack([gt.poses[2 * i] @ se3.random_T(rng, 0.01, 0.02) for i in range(len(est_t))]), est_t)
    write_tum(tmp_path / "gt.txt", gt)
    write_tum(tmp_path / "est.txt", est)
    ours = evaluate(read_tum(tmp_path / "gt.txt"), read_tum(tmp_path / "est.txt"), "se3")
    ref, e = sync.associate_trajectories(file_interface.read_tum_trajectory_file(str(tmp_path / "gt.txt")),
                                         file_interface.read_tum_trajectory_file(str(tmp_path / "est.txt")), max_diff=0.01)
    e.align(ref, correct_scale=False)
    evo_ate = float(np.sqrt(np.mean(np.sum((e.positions_xyz - ref.positions_xyz) ** 2, axis=1))))
    assert ours.pairs == len(ref.timestamps) == 30 and np.count_nonzero(np.isclose(est_t, 2.903)) == 1
    assert ours.ate.rmse == pytest.approx(evo_ate, abs=1e-6)


def test_degenerate_alignment_on_a_straight_line(tmp_path, capsys):
    from flockmap import cli
    from flockmap.io.trajectory import write_tum

    gt = _line(10)
    with pytest.raises(EvaluationError, match="degenerate"):
        evaluate(gt, gt, "se3")
    assert evaluate(gt, gt, "none").ate.rmse == 0.0
    # the evaluate command, whose flag can fix it, says which one
    write_tum(tmp_path / "line.txt", _line(10, stamps=True))
    assert cli.main(["evaluate", str(tmp_path / "line.txt"), str(tmp_path / "line.txt")]) == 1
    assert "degenerate (coincident or on one line); use --align none" in capsys.readouterr().err


# ------------------------------------------------------------------------------------------
# the CLI



@pytest.fixture
def pair_files(tmp_path):
    gt, est = tum_pair(41, 20.0, 20.0, 0.002, 0.0)
    return write_tum(tmp_path / "gt.txt", gt), write_tum(tmp_path / "est.txt", est)


def test_cli_json(pair_files, capsys):
    gt, est = pair_files
    rc = cli.main(["evaluate", str(gt), str(est), "--json", "--align", "sim3", "--delta", "2"])
    captured = capsys.readouterr()
    assert rc == 0
    data = json.loads(captured.out)
    assert set(data) == {"ate", "rpe", "pairs", "kitti_drift"}
    assert set(data["ate"]) == {"rmse", "mean", "median", "max"}
    assert set(data["rpe"]) == {"trans_rmse", "rot_rmse_deg", "delta", "delta_unit", "pairs"}
    assert data["kitti_drift"] is None  # a 30 s trajectory of a few metres
    ev = evaluate(read_trajectory(gt), read_trajectory(est), "sim3", delta=2)
    expected = ev.to_json()
    expected["rpe"].update(delta_unit="f", pairs=int(ev.rpe_trans_errors.size))
    assert data == expected and data["rpe"]["delta"] == 2
    theirs, _ = evo_result("tum", gt, est, "sim3", 2)
    assert_same(data, theirs)


def test_cli_table_and_config_defaults(pair_files, capsys):
    gt, est = pair_files
    assert cli.main(["-q", "evaluate", str(gt), str(est), "--format", "tum"]) == 0
    out = capsys.readouterr().out
    assert "ATE rmse" in out and "RPE rot rmse" in out and "(delta 1 frames)" in out


def test_cli_bad_file_is_one_line_error(pair_files, tmp_path, capsys):
    gt, _ = pair_files
    bad = tmp_path / "bad.txt"
    bad.write_text("1.0 0 0 0 0 0 0 1\n2.0 0 0 zero 0 0 0 1\n")
    rc = cli.main(["evaluate", str(gt), str(bad), "--json"])
    captured = capsys.readouterr()
    assert rc == 1 and captured.out == ""
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("flockmap: error:")
    assert f"{bad}:2:" in lines[0] and "not a number" in lines[0] and "Traceback" not in captured.err


def test_cli_evaluation_error_is_one_line(pair_files, capsys):
    gt, est = pair_files
    assert cli.main(["evaluate", str(gt), str(est), "--delta", "100000"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("flockmap: error: RPE delta 100000")


# ------------------------------------------------------------------------------------------
# RPE with the delta in metres (evo's --delta_unit m)


def metric_tum_pair(seed: int, scale: float = 1.0):
    """GT at 20 Hz over 30 s and a jittered 30 Hz estimate, the motion a function of time since the start."""
    rng = np.random.default_rng(seed)
    motion = smooth_motion(rng)
    t0 = 1.6e9 + rng.uniform(0, 1000)
    t_gt = np.arange(0.0, 30.0, 1 / 20)
    t_est = np.sort(np.arange(1.0, 29.0, 1 / 30) + rng.uniform(-0.004, 0.004, size=840))
    return (Trajectory(motion(t_gt), t0 + t_gt),
            Trajectory(perturbed(rng, motion(t_est), t_est, scale=scale), t0 + t_est))


@pytest.mark.parametrize("fmt,seed,align,delta", [("tum", 31, "se3", 0.5), ("tum", 32, "sim3", 2.0),
                                                  ("kitti", 33, "none", 1.0), ("kitti", 34, "sim3", 3.5)])
def test_rpe_delta_in_metres_parity_with_evo(tmp_path, fmt, seed, align, delta):
    gt, est = metric_tum_pair(seed, scale=1.2 if align == "sim3" else 1.0) if fmt == "tum" \
        else kitti_pair(seed, scale=0.8 if align == "sim3" else 1.0)
    write = write_tum if fmt == "tum" else write_kitti
    gt_path, est_path = write(tmp_path / "gt.txt", gt), write(tmp_path / "est.txt", est)
    ours = evaluate(read_trajectory(gt_path), read_trajectory(est_path), align, delta, delta_unit="m")
    theirs, _ = evo_result(fmt, gt_path, est_path, align, delta, unit="m")
    assert_same(ours.to_json(), theirs)
    assert ours.delta_unit == "m" and ours.delta == delta and 3 < ours.rpe_trans_errors.size < ours.pairs / 2


def test_cli_delta_in_metres(tmp_path, capsys):
    g, e = metric_tum_pair(35)
    gt, est = write_tum(tmp_path / "gt.txt", g), write_tum(tmp_path / "est.txt", e)
    assert cli.main(["evaluate", str(gt), str(est), "--json", "--delta", "1.5", "--delta-unit", "m"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["rpe"]["delta"] == 1.5 and data["rpe"]["delta_unit"] == "m"
    theirs, _ = evo_result("tum", gt, est, "se3", 1.5, unit="m")
    assert_same(data, theirs)
    assert cli.main(["evaluate", str(gt), str(est), "--delta", "1.5"]) == 1
    assert "whole number" in capsys.readouterr().err
    assert cli.main(["evaluate", str(gt), str(est), "--delta", "1e6", "--delta-unit", "m"]) == 1
    assert "gives no pair" in capsys.readouterr().err


# ------------------------------------------------------------------------------------------
# KITTI drift (the odometry devkit's translation % and deg/100 m over 100-800 m segments)


def straight_line(n: int, step_m: float) -> np.ndarray:
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, 0, 3] = np.arange(n) * step_m
    return poses


def test_a_one_percent_scale_error_is_one_percent_drift():
    Q = straight_line(9001, 0.1)  # 900 m at 10 cm a frame
    P = Q.copy()
    P[:, :3, 3] *= 1.01
    d = evaluate(Trajectory(Q), Trajectory(P), align="none").drift
    # each segment ends at the first frame past its length: at most 10 cm more than 100..800 m
    assert d.trans_pct == pytest.approx(1.00, abs=0.001) and d.rot_deg_per_100m == pytest.approx(0.0, abs=1e-9)
    assert d.lengths_m == (100.0, 200.0, 300.0, 400.0, 500.0, 600.0, 700.0, 800.0)
    # the devkit's segment count: first frames every 10th, 8 lengths, only where the path is long enough
    assert d.segments == sum(len(range(0, 9001 - round(L / 0.1) - 1, 10)) for L in d.lengths_m)


def test_a_steady_heading_drift_is_its_rate_per_100m():
    Q = straight_line(3001, 0.1)  # 300 m: only the 100 and 200 m segments
    P = Q.copy()
    yaw = np.radians(1.0) * np.arange(3001) * 0.1 / 100.0  # 1 deg per 100 m travelled
    P[:, :3, :3] = np.stack([se3.so3_exp([0.0, 0.0, a]) for a in yaw])
    d = evaluate(Trajectory(Q), Trajectory(P), align="none").drift
    assert d.rot_deg_per_100m == pytest.approx(1.0, abs=0.002) and d.lengths_m == (100.0, 200.0)


def devkit_errors(Q: np.ndarray, P: np.ndarray) -> tuple[float, float]:
    """evaluate_odometry.cpp's calcSequenceErrors, line by line, averaged (t %, r deg/100 m)."""
    dist = [0.0]
    for i in range(1, len(Q)):
        dist.append(dist[-1] + float(np.linalg.norm(Q[i - 1][:3, 3] - Q[i][:3, 3])))
    t_errs, r_errs = [], []
    for first in range(0, len(Q), 10):
        for length in (100, 200, 300, 400, 500, 600, 700, 800):
            last = next((i for i in range(first, len(dist)) if dist[i] > dist[first] + length), -1)
            if last == -1:
                continue
            delta_gt = np.linalg.inv(Q[first]) @ Q[last]
            delta_res = np.linalg.inv(P[first]) @ P[last]
            err = np.linalg.inv(delta_res) @ delta_gt
            d = 0.5 * (err[0, 0] + err[1, 1] + err[2, 2] - 1.0)
            r_errs.append(np.arccos(max(min(d, 1.0), -1.0)) / length)
            t_errs.append(np.linalg.norm(err[:3, 3]) / length)
    return 100.0 * float(np.mean(t_errs)), float(np.degrees(np.mean(r_errs))) * 100.0


def test_drift_matches_the_devkit_on_kitti_00(shared_data):
    gt = read_trajectory(require(shared_data / "kitti_odometry_00_scans_1-10" / "poses" / "00.txt"))
    rng = np.random.default_rng(5)
    est = Trajectory(perturbed(rng, gt.poses, np.arange(len(gt)) * 0.1, noise_t=0.05, drift=0.02))
    d = evaluate(gt, est, align="se3").drift
    t_pct, r_deg = devkit_errors(gt.poses, est.poses)
    assert d.trans_pct == pytest.approx(t_pct, rel=1e-6) and d.rot_deg_per_100m == pytest.approx(r_deg, rel=1e-5)
    assert d.segments > 3000 and 0.1 < d.trans_pct < 50


def test_no_drift_on_a_short_trajectory():
    Q = straight_line(500, 0.1)  # 50 m
    assert evaluate(Trajectory(Q), Trajectory(Q.copy()), align="none").drift is None
