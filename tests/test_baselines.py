"""The comparison baselines (kiss-icp, gicp, kiss-slam) against simulator ground truth, their
registry, and ``compare --baselines`` end to end."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

from flockmap.baselines import BaselineError, baseline_names, parse_baselines, run_baseline
from flockmap.baselines.gicp import gicp_params
from flockmap.cli import main
from flockmap.config import load_config
from flockmap.datasets.registry import open_dataset
from flockmap.evaluation.metrics import evaluate
from flockmap.geometry import se3
from flockmap.simulator import simulate

FRAMES = 120  # 12 s: the standstill, the ramp, a straight and a first corner


@pytest.fixture(scope="module")
def sim_dir(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("sim") / "sim50"
    simulate(load_config().simulator, out, max_frames=FRAMES, progress=False)
    return out


def _ate(sim_dir: Path, name: str):
    cfg = load_config()
    ds = open_dataset(sim_dir, cfg.dataset)
    run = run_baseline(name, ds, progress=False)
    assert len(run.trajectory) == FRAMES and run.busy_s > 0
    np.testing.assert_allclose(run.trajectory.timestamps, ds.info.timestamps)
    assert all(se3.is_rigid(T) for T in run.trajectory.poses)
    from flockmap.io.trajectory import Trajectory

    return evaluate(Trajectory(ds.info.gt_poses, ds.info.timestamps), run.trajectory), run


def test_gicp_tracks_the_simulated_street(sim_dir):
    ev, _ = _ate(sim_dir, "gicp")
    # a plain scan-to-map GICP on clean simulated scans: centimetres over 12 s and ~50 m
    assert ev.ate.rmse < 0.03 and ev.rpe_trans_rmse < 0.01, ev.to_json()


@pytest.mark.skipif(importlib.util.find_spec("kiss_slam") is None, reason="kiss-slam not installed (pip install kiss-slam)")
def test_kiss_slam_gives_one_pose_per_scan_and_tracks_as_its_odometry_does(sim_dir, capfd):
    ev, run = _ate(sim_dir, "kiss-slam")
    ev_kiss, _ = _ate(sim_dir, "kiss-icp")
    # no revisit in 12 s: no closure, so its poses are its kiss-icp odometry's (the same ATE) ...
    assert run.info["closures"] == 0
    assert abs(ev.ate.rmse - ev_kiss.ate.rmse) < 0.01 * ev_kiss.ate.rmse + 1e-3
    # ... which follows the street (kiss-icp's 100 m defaults on this 80 m LiDAR: ~0.7 m here)
    assert ev.ate.rmse < 1.0 and ev.rpe_trans_rmse < 0.1, ev.to_json()
    assert "iteration=" not in capfd.readouterr().err  # g2o's chatter is silenced


def test_nearest_rigid_repairs_a_drifted_rotation():
    rng = np.random.default_rng(0)
    T = se3.random_T(rng, max_trans=5.0)
    drifted = T.copy()
    drifted[:3, :3] += 1e-3 * rng.normal(size=(3, 3))
    assert not se3.is_rigid(drifted)
    fixed = se3.nearest_rigid(drifted)
    assert se3.is_rigid(fixed, atol=1e-12)
    trans, rot = se3.pose_error(T, fixed)
    assert trans < 1e-12 and rot < 0.2  # the translation is kept (to rounding: BLAS kernels differ by CPU)
    np.testing.assert_allclose(se3.nearest_rigid(T), T, atol=1e-12)


def test_gicp_lengths_scale_to_a_depth_camera():
    lidar, rgbd = gicp_params(), gicp_params(4.0)
    assert (lidar.downsampling_m, lidar.voxel_m, lidar.max_correspondence_m, lidar.max_range_m) == (0.5, 1.0, 1.0, 100.0)
    assert rgbd.max_range_m == 4.0
    np.testing.assert_allclose([rgbd.downsampling_m, rgbd.voxel_m, rgbd.max_correspondence_m], [0.02, 0.04, 0.04])


def test_the_registry_names_every_baseline_and_refuses_what_it_cannot_run(monkeypatch):
    assert baseline_names() == ("kiss-icp", "kiss-slam", "gicp")
    assert parse_baselines(" kiss-icp, gicp,kiss-icp ") == ("kiss-icp", "gicp")
    with pytest.raises(BaselineError, match=r"unknown baseline 'pv-lio' \(known: kiss-icp, kiss-slam, gicp\)"):
        parse_baselines("kiss-icp,pv-lio")
    with pytest.raises(BaselineError, match="depth-camera"):
        parse_baselines("kiss-slam", rgbd=True)
    assert parse_baselines("kiss-icp,gicp", rgbd=True) == ("kiss-icp", "gicp")
    from flockmap.baselines import registry

    monkeypatch.setitem(registry.BASELINES, "gicp", registry.Baseline("gicp", "no_such_module_xyz", "small-gicp", ""))
    with pytest.raises(BaselineError, match="pip install small-gicp"):
        parse_baselines("gicp")


def test_cli_compare_with_baselines_writes_one_entry_per_system(sim_dir, tmp_path, capsys):
    out = tmp_path / "cmp"
    assert main(["compare", str(sim_dir), "--out", str(out), "--baselines", "kiss-icp,gicp", "--no-progress"]) == 0
    summary = json.loads((out / "compare.json").read_text())
    assert list(summary["systems"]) == ["flockmap", "flockmap-lidar-only", "kiss-icp", "gicp"]
    assert summary["baselines"] == ["kiss-icp", "gicp"]
    for name, s in summary["systems"].items():
        assert {"ate_rmse_m", "rpe_trans_rmse_m", "rpe_rot_rmse_deg", "fps", "frames", "runtime_s"} <= set(s), name
        assert s["frames"] == FRAMES and s["fps"] > 0 and s["ate_rmse_m"] is not None, name
    assert summary["fps_ratio_flockmap_over_kiss"] > 0
    # the ablation row is flockmap without its IMU and back end: it tracks, and it is not the full run
    f, lo = summary["systems"]["flockmap"], summary["systems"]["flockmap-lidar-only"]
    assert lo["ate_rmse_m"] < 0.1 and "loops" in f and "loops" not in lo
    for name in ("flockmap_lidar_only_tum.txt", "kiss_icp_tum.txt", "gicp_tum.txt", "trajectories.png"):
        assert (out / name).is_file(), name
    md = (out / "compare.md").read_text()
    assert "| gicp |" in md and "| flockmap-lidar-only |" in md
    capsys.readouterr()
    assert main(["compare", str(sim_dir), "--out", str(tmp_path / "bad"), "--baselines", "kiss-icp,orb-slam"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "unknown baseline 'orb-slam'" in err[0] and "kiss-icp, kiss-slam, gicp" in err[0]
    assert not (tmp_path / "bad").exists()
