"""flockmap tune: parameter mapping, a tuned config that round-trips, a tiny end-to-end run."""

from __future__ import annotations

import json

import numpy as np
import pytest

from flockmap.cli import main
from flockmap.config import load_config
from flockmap.simulator import simulate
from flockmap.experiments.tune import DEFAULT_PARAMS, TUNABLES, _default_vector, overrides_for


def test_default_vector_maps_back_to_the_default_config():
    base = load_config()
    over = overrides_for(DEFAULT_PARAMS, _default_vector(DEFAULT_PARAMS, base), base)
    assert over["backend"]["loop_min_fitness"] == pytest.approx(base.backend.loop_min_fitness)
    assert over["backend"]["loop_info_scale"] == pytest.approx(base.backend.loop_info_scale)
    assert over["backend"]["loop_kernel"] == base.backend.loop_kernel
    assert over["ekf"]["q_scale"] == pytest.approx(base.ekf.q_scale)
    assert over["ekf"]["r_trans_floor"] == pytest.approx(base.ekf.r_trans_floor)
    assert over["backend"]["keyframe_distance"] == pytest.approx(base.backend.keyframe_distance)


def test_log_parameters_are_searched_in_log_space():
    t = TUNABLES["loop_info_scale"]
    lo, hi = t.bounds
    assert (lo, hi) == (-3.0, 0.0) and t.value(-2.0) == pytest.approx(0.01)


def test_tune_cli_end_to_end_and_tuned_config_round_trips(tmp_path, capsys):
    data = tmp_path / "sim"
    simulate(load_config().simulator, data, max_frames=40, progress=False)
    out = tmp_path / "tune"
    # ekf_r_scale, not ekf_q_scale: with the 2 mm / 0.02 deg R floors the default q_scale beat both
    # seeded particles on these 40 frames, and a tuned config equal to the default cannot show
    # that tuned.yaml is what gets applied (the last check below)
    assert main(["tune", str(data), "--params", "ekf_r_scale,keyframe_dist", "--particles", "2",
                 "--iterations", "1", "--workers", "2", "--out", str(out), "--no-progress"]) == 0
    report = json.loads((out / "tune.json").read_text())
    assert set(report["params"]) == {"ekf_r_scale", "keyframe_dist"}
    assert report["evaluations"] == 2 * 2 + 1 and (out / "convergence.png").is_file()
    history = np.asarray(report["history"])
    assert len(history) == 2 and np.all(np.diff(history) <= 0) and history[-1] == report["cost"]
    tuned = load_config(out / "tuned.yaml")  # usable by `flockmap run --config`
    base = load_config()
    assert tuned.ekf.r_trans_floor == pytest.approx(base.ekf.r_trans_floor * report["params"]["ekf_r_scale"])
    assert tuned.ekf.r_rot_floor_deg == pytest.approx(base.ekf.r_rot_floor_deg * report["params"]["ekf_r_scale"])
    assert tuned.backend.keyframe_distance == pytest.approx(report["params"]["keyframe_dist"])
    capsys.readouterr()
    # the reported costs are what the configs cost: `flockmap run` with tuned.yaml, and with the
    # defaults, on the same data, give those ATEs (measured: 0.000824 and 0.000831 m, equal to the
    # report's to 1e-16)
    assert main(["run", str(data), "--config", str(out / "tuned.yaml"), "--out", str(tmp_path / "run"),
                 "--no-progress", "--no-snapshot"]) == 0
    assert main(["run", str(data), "--out", str(tmp_path / "default"), "--no-progress", "--no-snapshot"]) == 0
    ate = {k: json.loads((tmp_path / k / "report.json").read_text())["ate"]["rmse"] for k in ("run", "default")}
    assert report["objective"] == "ATE RMSE [m]"
    assert report["cost"] == pytest.approx(ate["run"], rel=1e-9)
    assert report["default_cost"] == pytest.approx(ate["default"], rel=1e-9)
    assert report["cost"] != pytest.approx(report["default_cost"], rel=1e-6)  # the two configs differ in effect


def test_unknown_tunable_is_a_clear_error(tmp_path, capsys):
    data = tmp_path / "sim"
    simulate(load_config().simulator, data, max_frames=5, progress=False)
    assert main(["tune", str(data), "--params", "warp_factor", "--out", str(tmp_path / "t")]) == 1
    assert "unknown tunable parameter(s) warp_factor" in capsys.readouterr().err
    # parameters the LiDAR pipeline never reads are refused, not tuned to noise
    assert main(["tune", str(data), "--params", "orb_nfeatures", "--out", str(tmp_path / "t")]) == 1
    assert "orb_nfeatures tune the RGB-D visual odometry; this is LiDAR data" in capsys.readouterr().err
    no_imu = tmp_path / "no_imu.yaml"
    no_imu.write_text("ekf:\n  use_imu: false\n")
    assert main(["tune", str(data), "--config", str(no_imu), "--params", "ekf_q_scale", "--out", str(tmp_path / "t")]) == 1
    assert "ekf_q_scale scales the IMU's noise, and no IMU is fused here" in capsys.readouterr().err
    assert not (tmp_path / "t").exists()


def test_orb_thresholds_map_to_the_rgbd_config_and_round_trip():
    import math

    from flockmap.config import build_config, config_to_dict, load_config, merge
    from flockmap.experiments.tune import overrides_for

    base = load_config()
    over = overrides_for(("orb_nfeatures", "orb_fast_threshold", "ekf_r_scale"),
                         np.array([math.log10(812.4), 12.6, math.log10(2.0)]), base)
    assert over["rgbd"]["vo"] == {"nfeatures": 812, "fast_threshold": 13}
    assert over["rgbd"]["fusion"]["r_trans_floor"] == pytest.approx(2.0 * base.rgbd.fusion.r_trans_floor)
    cfg = build_config(merge(config_to_dict(base), over), "tuned")
    assert cfg.rgbd.vo.nfeatures == 812 and cfg.ekf.r_trans_floor == pytest.approx(2.0 * base.ekf.r_trans_floor)


def test_odometry_sigma_scale_multiplies_both_back_ends_edge_sigmas():
    import math

    from flockmap.config import build_config, config_to_dict, load_config, merge
    from flockmap.experiments.tune import overrides_for

    base = load_config()
    keys = ("odom_sigma_trans_per_m", "odom_sigma_rot_deg_per_m", "odom_sigma_trans_floor", "odom_sigma_rot_floor_deg")
    cfg = build_config(merge(config_to_dict(base), overrides_for(("odom_sigma_scale",), np.array([math.log10(0.2)]), base)),
                       "tuned")
    for k in keys:
        assert getattr(cfg.backend, k) == pytest.approx(0.2 * getattr(base.backend, k))
        assert getattr(cfg.rgbd.backend, k) == pytest.approx(0.2 * getattr(base.rgbd.backend, k))
    # the base value (1.0) maps back to the base config exactly
    same = overrides_for(("odom_sigma_scale",), np.array([0.0]), base)
    assert all(same["backend"][k] == getattr(base.backend, k) for k in keys)
