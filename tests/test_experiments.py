"""The paper's Fig. 3 and the registration benchmark, end to end on small settings."""

from __future__ import annotations

import json

import numpy as np
import pytest

from flockmap.cli import main
from flockmap.experiments.fig3 import run_fig3
from flockmap.geometry import se3
from flockmap.registration.errors import RegistrationError
from flockmap.registration.voxel import voxel_keys


@pytest.mark.parametrize("use_data", [True, False])
def test_fig3_meets_the_papers_claims(use_data, request):
    root = request.getfixturevalue("shared_data") if use_data else None
    summary = run_fig3(root, seed=0).summary()
    assert summary["mse_drop_at_iter5"] >= 0.98
    assert summary["final_translation_error_m"] <= 0.01
    assert summary["final_rotation_error_deg"] <= 1.0
    assert summary["converged_iteration"] <= 20
    h = np.asarray(summary["mse_history"])
    assert len(h) == 101 and np.all(np.diff(h) <= 0)  # the global best never gets worse
    assert ("bunny" in summary["shape"]) == use_data


def test_fig3_cli_writes_json_and_figure(tmp_path, capsys):
    assert main(["experiment", "fig3", "--out", str(tmp_path)]) == 0
    data = json.loads((tmp_path / "fig3.json").read_text())
    for key in ["mse_history", "mse_drop_at_iter5", "converged_iteration", "final_translation_error_m",
                "final_rotation_error_deg", "runtime_s"]:
        assert key in data
    assert (tmp_path / "fig3.png").stat().st_size > 10_000
    assert "paper: 98%" in capsys.readouterr().out


def test_bench_registration_cli(shared_data, tmp_path):
    assert main(["bench", "registration", "--trials", "1", "--out", str(tmp_path), "--no-progress"]) == 0
    bench = json.loads((tmp_path / "bench.json").read_text())
    cases = bench["cases"]
    assert {c["method"] for c in cases} == {"icp", "ransac", "fgr", "pso-icp"}
    assert {c["bin"] for c in cases} == {"0-30", "30-90", "90-180"}
    assert {"bunny", "redwood-fragments", "lidar-pair"} <= {c["dataset"] for c in cases}
    for c in cases:
        assert set(c) == {"dataset", "bin", "method", "trials", "success_rate", "median_time_s"}
        assert 0.0 <= c["success_rate"] <= 1.0 and c["median_time_s"] > 0
    bunny_pso = [c for c in cases if c["dataset"] == "bunny" and c["method"] == "pso-icp"]
    assert all(c["success_rate"] == 1.0 for c in bunny_pso)
    assert "| 90-180 |" in (tmp_path / "bench.md").read_text()


def test_bench_rejects_zero_trials(tmp_path, capsys):
    assert main(["bench", "registration", "--trials", "0", "--out", str(tmp_path)]) == 1
    assert capsys.readouterr().err.startswith("flockmap: error: --trials must be >= 1")


def test_voxel_keys_refuse_coordinates_that_would_collide():
    from flockmap.registration.errors import RegistrationError

    assert len(set(voxel_keys(np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]]), 0.5))) == 3
    with pytest.raises(RegistrationError, match="km of the origin"):
        voxel_keys(np.array([[0.0, 0.0, 3.0e5]]), 0.2)


def test_voxel_keys_are_the_packed_floor_of_each_point_moved_by_the_pose():
    rng = np.random.default_rng(8)
    pts = rng.uniform(-500.0, 500.0, (5000, 3))
    ijk = np.floor(pts / 0.2).astype(np.int64) + (1 << 20)
    np.testing.assert_array_equal(voxel_keys(pts, 0.2), (ijk[:, 0] << 42) | (ijk[:, 1] << 21) | ijk[:, 2])
    T = se3.from_rotvec_translation([0.3, -0.2, 1.1], [12.0, -4.0, 0.5])
    moved = se3.transform_points(T, pts)
    # the same keys as the points moved first, but for a point on a voxel face by rounding
    assert (voxel_keys(pts, 0.2, T) != voxel_keys(moved, 0.2)).mean() < 1e-3
    np.testing.assert_array_equal(voxel_keys(pts.astype(np.float32), 0.2, T),
                                  voxel_keys(pts.astype(np.float32).astype(np.float64), 0.2, T))
    with pytest.raises(RegistrationError):
        voxel_keys(np.array([[0.0, np.nan, 0.0]]), 0.2)
    assert voxel_keys(np.zeros((0, 3)), 0.2).shape == (0,)


def test_bench_pose_graph_cli(tmp_path, capsys):
    assert main(["bench", "pose-graph", "--keyframes", "300", "--loops", "15", "--out", str(tmp_path)]) == 0
    result = json.loads((tmp_path / "pose_graph.json").read_text())
    assert result["keyframes"] == 300 and result["loops"] == 15
    assert result["ate_after_m"] < 0.5 * result["ate_before_m"]  # the loops pull the drift back
    assert json.loads(capsys.readouterr().out)["optimize_s"] == result["optimize_s"]


def test_adaptive_noise_experiment_runs_both_ways_on_the_same_data(tmp_path, capsys):
    """Adaptive R where it has work to do: an R ten times too confident (the registration term scaled
    by 0.1, floors near zero), so the innovations exceed what the filter predicts and the
    inflate-only adapter raises R. With the default R (2 mm / 0.02 deg floors) this data's NIS
    median stays below 1 (the first 4 s: the standstill and the ramp, the filter's covariance still
    settling; 0.19 with the earlier 2 cm / 0.2 deg floors), and the switch changes nothing (checked last)."""
    from flockmap.config import load_config
    from flockmap.datasets.registry import open_dataset
    from flockmap.export.results import evaluate_against_gt
    from flockmap.pipeline import run_dataset
    from flockmap.simulator import simulate

    data = tmp_path / "sim"
    simulate(load_config().simulator, data, max_frames=40, progress=False)
    overconfident = tmp_path / "overconfident_r.yaml"
    overconfident.write_text("ekf:\n  r_trans_floor: 0.0001\n  r_rot_floor_deg: 0.001\n  r_rmse_scale: 0.1\n")
    assert main(["experiment", "adaptive-noise", str(data), "--out", str(tmp_path / "out"), "--frames", "40",
                 "--config", str(overconfident)]) == 0
    summary = json.loads((tmp_path / "out" / "adaptive_noise.json").read_text())
    off, on = summary["runs"]
    assert (off["adaptive_r"], on["adaptive_r"]) == (False, True)
    for run in (off, on):
        assert run["frames"] == 40 and 0 < run["rpe_trans_m"] < 0.05 and 0 < run["ate_m"] < 0.2
    # the rows are the two runs: the same config run here, switch off and on, gives the same RPE and NIS
    for row in (off, on):
        cfg = load_config(overconfident, {"ekf": {"adaptive_r": row["adaptive_r"]}})
        res = run_dataset(open_dataset(data, cfg.dataset), cfg, progress=False, max_frames=40)
        assert row["rpe_trans_m"] == pytest.approx(evaluate_against_gt(res.gt, res.trajectory, cfg).rpe_trans_rmse,
                                                   rel=1e-9)
        assert row["nis_median"] == pytest.approx(float(np.median(res.stats.nis)), rel=1e-9)
        assert row["nis_rejections"] == res.stats.nis_rejections
        assert row["nis_downweighted"] == res.stats.nis_downweighted
    assert summary["rpe_ratio_on_off"] == pytest.approx(on["rpe_trans_m"] / off["rpe_trans_m"], rel=1e-12)
    # what adaptive R does here (measured: NIS median 9.27 -> 4.24, NIS rejections 4 -> 1,
    # RPE 3.52 -> 3.21 mm, ratio 0.912): the filter gets consistent and rejects less
    assert on["nis_median"] < 0.7 * off["nis_median"], (off["nis_median"], on["nis_median"])
    past_gate = {k: r["nis_rejections"] + r["nis_downweighted"] for k, r in (("off", off), ("on", on))}
    assert past_gate["on"] < past_gate["off"], past_gate
    assert summary["rpe_ratio_on_off"] < 0.97
    assert (tmp_path / "out" / "adaptive_noise.md").is_file() and (tmp_path / "out" / "config.yaml").is_file()
    assert "adaptive R on" in capsys.readouterr().out
    # inflate-only: with the default R, already larger than this data needs, on and off are one run
    assert main(["experiment", "adaptive-noise", str(data), "--out", str(tmp_path / "default"), "--frames", "40"]) == 0
    off, on = json.loads((tmp_path / "default" / "adaptive_noise.json").read_text())["runs"]
    assert off["nis_median"] < 1.0 and on["nis_median"] == pytest.approx(off["nis_median"], rel=1e-9)
    assert on["rpe_trans_m"] == pytest.approx(off["rpe_trans_m"], rel=1e-9)


def test_imu_fusion_experiment_reports_both_runs(tmp_path, capsys):
    from flockmap.config import load_config
    from flockmap.simulator import simulate

    data = tmp_path / "sim"
    simulate(load_config().simulator, data, max_frames=40, progress=False)
    assert main(["experiment", "imu-fusion", str(data), "--out", str(tmp_path / "out")]) == 0
    summary = json.loads((tmp_path / "out" / "imu_fusion.json").read_text())
    off, on = summary["runs"]
    assert (off["use_imu"], on["use_imu"]) == (False, True)
    assert on["rpe_trans_m"] < off["rpe_trans_m"]  # the IMU smooths the frame-to-frame jitter
    assert "RPE on / off" in capsys.readouterr().out


def test_faults_experiment_runs_every_fault_to_the_end(tmp_path, capsys):
    """Each fault is injected into the same frames and every run finishes; the report holds the
    clean ATE and each fault's growth over it (the full 50 m figures are in the README)."""
    from flockmap.config import load_config
    from flockmap.experiments.faults import FAULTS, inject
    from flockmap.datasets.registry import open_dataset
    from flockmap.simulator import simulate

    data = tmp_path / "sim"
    simulate(load_config().simulator, data, max_frames=60, progress=False)
    assert main(["experiment", "faults", str(data), "--out", str(tmp_path / "out")]) == 0
    summary = json.loads((tmp_path / "out" / "faults.json").read_text())
    assert [r["name"] for r in summary["faults"]] == list(FAULTS)
    clean = summary["clean"]["ate_rmse_m"]
    assert 0 < clean < 0.05
    for r in summary["faults"]:
        assert r["growth"] == pytest.approx(r["ate_rmse_m"] / clean) and r["growth"] < 5, r
    assert (tmp_path / "out" / "faults.png").is_file() and "frozen-frame" in capsys.readouterr().out
    # the faults are what they say: 10% of the frames gone, the IMU's samples thinned by bursts
    ds = open_dataset(data, load_config().dataset)
    dropped = inject(ds, "frames-dropped-10pct", np.random.default_rng(0))
    assert len(dropped) == 54 and len(list(dropped)) == 54
    bursts = inject(open_dataset(data, load_config().dataset), "imu-bursts-30pct", np.random.default_rng(0))
    assert 0.5 < len(bursts.info.imu) / len(ds.info.imu) < 0.85
