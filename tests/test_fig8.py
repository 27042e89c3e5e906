"""``flockmap experiment fig8`` end to end on a tiny simulation: fig8.json's schema, the reductions
recomputed from its own rows, and the figure."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from flockmap.cli import main
from flockmap.config import load_config
from flockmap.simulator import simulate

FRAMES = 120


@pytest.fixture(scope="module")
def sim_dir(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("sim") / "sim50"
    simulate(load_config().simulator, out, max_frames=FRAMES, progress=False)
    return out


def test_fig8_on_a_tiny_simulation(sim_dir, tmp_path):
    import matplotlib.image as mpimg

    out = tmp_path / "fig8"
    assert main(["experiment", "fig8", str(sim_dir), "--out", str(out), "--baselines", "kiss-icp,gicp",
                 "--no-progress"]) == 0
    s = json.loads((out / "fig8.json").read_text())
    assert list(s["systems"]) == ["flockmap", "kiss-icp", "gicp"] and s["baselines"] == ["kiss-icp", "gicp"]
    for name, v in s["systems"].items():
        assert {"ate_rmse_m", "rpe_trans_rmse_m", "rpe_rot_rmse_deg", "fps", "frames"} <= set(v), name
        assert v["frames"] == FRAMES and v["ate_rmse_m"] > 0 and v["rpe_trans_rmse_m"] > 0, name
    f, k = s["systems"]["flockmap"], s["systems"]["kiss-icp"]
    assert s["ate_reduction_pct"] == pytest.approx(100 * (1 - f["ate_rmse_m"] / k["ate_rmse_m"]))
    assert s["rpe_reduction_pct"] == pytest.approx(100 * (1 - f["rpe_trans_rmse_m"] / k["rpe_trans_rmse_m"]))
    assert s["paper"] == {"ate_reduction_pct": 32.7, "rpe_reduction_pct": 33.3}
    best = min(("kiss-icp", "gicp"), key=lambda n: s["systems"][n]["ate_rmse_m"])
    assert s["best_baseline"] == best
    assert s["ate_reduction_vs_best_pct"] == pytest.approx(100 * (1 - f["ate_rmse_m"] / s["systems"][best]["ate_rmse_m"]))
    assert f["ate_rmse_m"] < 0.05  # flockmap tracks the street (the simulator's ground truth)
    img = mpimg.imread(out / "fig8.png")[..., :3]
    assert img.shape[1] > 1000 and img.std() > 0.05
    for name in ("fig8.md", "config.yaml", "flockmap_tum.txt", "kiss_icp_tum.txt", "gicp_tum.txt"):
        assert (out / name).is_file(), name


def test_fig8_refuses_data_with_sizes_and_unknown_sizes(sim_dir, tmp_path, capsys):
    assert main(["experiment", "fig8", str(sim_dir), "--sizes", "50", "--out", str(tmp_path / "a")]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not both" in err[0]
    assert main(["experiment", "fig8", "--sizes", "50,75", "--out", str(tmp_path / "b")]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "50, 100, 150" in err[0] and not (tmp_path / "b").exists()
