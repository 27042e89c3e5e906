"""``flockmap experiment real-imu`` on the real EuRoC V1_01 IMU (issue 11): fusing it with noisy
ground-truth poses beats the poses, and the filter finds the gyro bias on its own."""

from __future__ import annotations

import json

import numpy as np
import pytest

from flockmap.cli import main
from flockmap.config import load_config
from flockmap.experiments.real_imu import run_real_imu
from flockmap.geometry import se3
from flockmap.io.trajectory import read_trajectory

from conftest import require

# EuRoC's own estimate of V1_01's gyro bias (rad/s, IMU frame): the first row (t = 1403715274.302 s)
# of mav0/state_groundtruth_estimate0/data.csv, which the shared data lacks (public EuRoC readers'
# tests check these values). The gyro's random walk (1.9e-5 rad/s^2/sqrt(Hz)) moves it by ~2e-4
# rad/s over the sequence.
EUROC_V101_GYRO_BIAS = np.array([-0.002229, 0.020700, 0.076350])


@pytest.fixture(scope="module")
def euroc(shared_data):
    root = require(shared_data / "euroc_V1_01_easy_micro")
    return root / "mav0" / "imu0" / "data.csv", root / "groundtruth_evo" / "V101_gt.txt"


def test_fused_poses_beat_the_measurements_and_the_gyro_bias_is_found(euroc, tmp_path):
    imu, gt = euroc
    s = run_real_imu(imu, gt, load_config(), tmp_path / "out", seed=3, duration_s=25.0)
    assert s["updates"] == 250 and s["rejected"] == 0
    assert s["rpe_trans_rmse_m"]["measurements"] == pytest.approx(np.sqrt(2 * 3) * 0.03, rel=0.15)
    assert s["rpe_trans_rmse_m"]["fused"] < 0.5 * s["rpe_trans_rmse_m"]["measurements"]
    assert s["rpe_rot_rmse_deg"]["fused"] < 0.5 * s["rpe_rot_rmse_deg"]["measurements"]
    # started from zero, the gyro bias ends within 1.5 mrad/s of EuRoC's own estimate on every axis
    assert np.abs(np.array(s["gyro_bias_rad_s"]) - EUROC_V101_GYRO_BIAS).max() < 0.0015
    assert s["gyro_bias_converged"]
    assert 2.0 < s["nis_median"] < 15.0  # near the chi-square median (5.35) with the injected R
    assert s["euroc_bias"] is None  # a TUM ground truth has no biases
    assert (tmp_path / "out" / "real_imu.png").stat().st_size > 10_000
    assert json.loads((tmp_path / "out" / "real_imu.json").read_text())["gyro_bias_rad_s"] == s["gyro_bias_rad_s"]


def test_cli_reads_a_euroc_state_groundtruth_and_reports_its_biases(euroc, tmp_path, capsys):
    imu, gt = euroc
    tum = read_trajectory(gt)
    rows = []
    for t, T in zip(tum.timestamps[:200], tum.poses[:200]):  # the first 10 s as EuRoC's 17-column csv
        q = se3.to_quat_xyzw(T[:3, :3])
        rows.append(",".join([str(int(round(t * 1e9))), *(f"{v:.6f}" for v in T[:3, 3]),
                              *(f"{v:.6f}" for v in (q[3], q[0], q[1], q[2])), "0,0,0",
                              "-0.002229,0.020700,0.076350", "-0.012492,0.547666,0.069073"]))
    state = tmp_path / "data.csv"
    state.write_text("#timestamp, p_RS_R_x [m], ..., b_a_RS_S_z [m s^-2]\n" + "\n".join(rows) + "\n")
    out = tmp_path / "out"
    assert main(["experiment", "real-imu", "--imu", str(imu), "--groundtruth", str(state), "--pose-rate", "10",
                 "--pose-noise", "0.03", "--rot-noise-deg", "1.0", "--seed", "1", "--out", str(out)]) == 0
    s = json.loads((out / "real_imu.json").read_text())
    assert s["euroc_bias"]["gyro_bias_rad_s"] == [-0.002229, 0.0207, 0.07635]
    assert s["euroc_bias"]["accel_bias_m_s2"] == [-0.012492, 0.547666, 0.069073]
    assert set(s["rpe_trans_rmse_m"]) == set(s["rpe_rot_rmse_deg"]) == {"measurements", "fused"}
    assert len(s["gyro_bias_rad_s"]) == len(s["accel_bias_m_s2"]) == 3 and (out / "config.yaml").is_file()
    assert "EuRoC's estimate" in capsys.readouterr().out
    # no overlap left after --start: one line, exit 1
    assert main(["experiment", "real-imu", "--imu", str(imu), "--groundtruth", str(state), "--start", "60",
                 "--out", str(tmp_path / "none")]) == 1
    assert "overlap" in capsys.readouterr().err
