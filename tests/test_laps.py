"""``flockmap simulate --laps N`` (the same closed tour driven N times without stopping) and ``flockmap bench lidar``."""

from __future__ import annotations

import numpy as np
import yaml

from flockmap.cli import main
from flockmap.config import load_config
from flockmap.simulator import build_scenario


def _scenario(laps: int):
    return build_scenario(load_config(None, {"simulator": {"size": 50, "seed": 1, "laps": laps}}).simulator)


def test_two_laps_drive_the_tour_twice_and_close_it():
    one, two = _scenario(1), _scenario(2)
    traj1, traj2 = one.trajectory, two.trajectory
    assert traj2.length == traj1.length and np.isclose(traj2.driven_length, 2 * traj1.length)
    # twice the driving, without the second lap's stand-still, start-up and stop (measured 1040 / 551)
    assert 1.85 < two.total_frames / one.total_frames < 2.0, (one.total_frames, two.total_frames)
    # the first lap follows the same path, and at its end the robot passes the start at speed
    t_lap = traj1.law.t_decel_start
    s1 = traj1.state(np.array([0.0, 0.5 * t_lap]))
    s2 = traj2.state(np.array([0.0, 0.5 * t_lap]))
    np.testing.assert_allclose(s2.position, s1.position, atol=1e-6)
    t = np.linspace(traj2.law.t_start, traj2.law.t_end, 200001)
    t_pass = np.interp(traj1.length, traj2.law(t)[0], t)  # when the second lap begins (s increases)
    passing = traj2.state(np.array([t_pass]))
    np.testing.assert_allclose(passing.position[0], s1.position[0], atol=1e-3)
    assert np.linalg.norm(passing.velocity[0]) > 1.0
    # the tour closes: back at rest where it started, after both laps
    end = traj2.state(np.array([traj2.duration + 1.0]))
    np.testing.assert_allclose(end.position[0], s1.position[0], atol=1e-6)
    assert np.linalg.norm(end.velocity[0]) == 0.0
    # the ground truth's positions keep to the one lap's path
    body = two.trajectory.state(two.scan_times()[::25]).position[:, :2]
    path = traj1.path_xy(0.2)
    d = np.min(np.linalg.norm(body[:, None, :] - path[None, :, :], axis=2), axis=1)
    assert d.max() < 0.15, d.max()


def test_cli_laps_are_recorded_and_refused_for_rgbd(tmp_path, capsys):
    out = tmp_path / "sim"
    assert main(["simulate", "--size", "50", "--laps", "2", "--frames", "3", "--out", str(out), "--no-progress"]) == 0
    meta = yaml.safe_load((out / "meta.yaml").read_text())
    assert meta["laps"] == 2 and meta["frames"] == 3
    assert main(["simulate", "--sensor", "rgbd", "--laps", "2", "--out", str(tmp_path / "room")]) == 1
    assert "--laps" in capsys.readouterr().err


def test_bench_lidar_runs_both_systems_on_the_same_frames(tmp_path, capsys):
    import json

    from flockmap.simulator import simulate

    sim = tmp_path / "sim"
    simulate(load_config().simulator, sim, max_frames=40, progress=False)
    out = tmp_path / "bench"
    assert main(["bench", "lidar", str(sim), "--frames", "40", "--repeats", "2", "--warmup", "3", "--out", str(out)]) == 0
    result = json.loads((out / "bench_lidar.json").read_text())
    fl, kiss = result["systems"]["flockmap"], result["systems"]["kiss-icp"]
    assert result["frames"] == 40 and len(fl["fps"]) == len(kiss["fps"]) == 2
    assert np.isclose(result["fps_ratio_flockmap_over_kiss"], fl["fps_median"] / kiss["fps_median"])
    pairs = [a / b for a, b in zip(fl["fps"], kiss["fps"])]  # each repeat's interleaved pair
    assert np.allclose(result["fps_ratio_pairs"], pairs, rtol=1e-2)
    assert np.isclose(result["fps_ratio_pairs_median"], np.median(result["fps_ratio_pairs"]), rtol=1e-2)
    assert fl["ate_rmse_m"] < 0.05 and kiss["ate_rmse_m"] is not None  # both against the simulator's truth
    assert "fps ratio flockmap/kiss-icp" in capsys.readouterr().out
