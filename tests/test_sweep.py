"""flockmap sweep and tune on an engine: the sweep file's errors, results against direct runs,
resume, a broken dataset, local == Dask (bit for bit), tune local == tune Dask over two datasets.

Tiny inputs: 40-scan simulations (the shortest whose trajectory is not a line). One Dask
LocalCluster (2 single-threaded worker processes) serves the whole module through ``--address``.
"""

from __future__ import annotations

import csv
import json
import math

import numpy as np
import pytest

from flockmap.cli import main
from flockmap.config import load_config
from flockmap.simulator import simulate
from flockmap.sweep.spec import SweepError, load_sweep
from flockmap.sweep.tasks import COLUMNS

FRAMES = 40


@pytest.fixture(scope="module")
def worlds(tmp_path_factory):
    """Two short simulated drives (seeds 0 and 1) and a broken dataset (a truncated scan)."""
    root = tmp_path_factory.mktemp("worlds")
    cfg = load_config()
    out = {}
    for seed in (0, 1):
        sim = cfg.simulator.model_copy(update={"seed": seed})
        simulate(sim, root / f"sim{seed}", max_frames=FRAMES, progress=False)
        out[seed] = root / f"sim{seed}"
    broken = root / "broken"
    broken.mkdir()
    rng = np.random.default_rng(0)
    for k in range(3):
        pts = np.c_[rng.uniform(-20, 20, (500, 3)), np.zeros(500)].astype(np.float32)
        (broken / f"{k:06d}.bin").write_bytes(pts.tobytes()[: None if k != 1 else 1001])  # scan 1 cut short
    out["broken"] = broken
    return out


@pytest.fixture(scope="module")
def cluster():
    distributed = pytest.importorskip("distributed", reason="Dask distributed: pip install 'flockmap[cluster]'")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as c:
        yield c.scheduler_address


def _sweep_file(path, worlds, broken=True) -> str:
    datasets = [f"  - path: {worlds[0]}\n    name: sim0",
                f"  - simulate: {{size: 50, seed: 1, frames: {FRAMES}}}"]  # generated on the worker
    if broken:
        datasets.append(f"  - path: {worlds['broken']}\n    format: generic")
    path.write_text("datasets:\n" + "\n".join(datasets) + "\nsystems: [flockmap, kiss-icp]\n"
                    "configs:\n  default: {}\n")
    return str(path)


def _rows(folder) -> list[dict]:
    with open(folder / "results.csv") as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def local_sweep(tmp_path_factory, worlds):
    """The sweep on the local process pool: (exit code, folder)."""
    tmp = tmp_path_factory.mktemp("local")
    code = main(["sweep", _sweep_file(tmp / "sweep.yaml", worlds), "--out", str(tmp / "out"), "--workers", "2", "--no-progress"])
    return code, tmp / "out", tmp


def test_sweep_file_errors_name_the_file_and_key(tmp_path, worlds, capsys):
    bad = {
        "datasets: []\n": "datasets: list at least one",
        f"datasets:\n  - path: {worlds[0]}\nsystem: [flockmap]\n": "system: Extra inputs are not permitted",
        f"datasets:\n  - path: {worlds[0]}\nsystems: [flockmap, orb-slam]\n": "systems.1: unknown system 'orb-slam'",
        f"datasets:\n  - path: {worlds[0]}\nconfigs:\n  fast: {{odometry: {{voxel_size: -1}}}}\n":
            "configs.fast: invalid config: odometry.voxel_size",
        "datasets:\n  - path: no/such/folder\n": "datasets.0.path:",
        "datasets:\n  - simulate: {size: 40}\n": "datasets.0.simulate: invalid config: simulator.size",
        f"datasets:\n  - path: {worlds[0]}\n    frames: many\n": "datasets.0.frames:",
        f"datasets:\n  - path: {worlds[0]}\n    simulate: {{}}\n": "exactly one of simulate",
    }
    for k, (text, expected) in enumerate(bad.items()):
        path = tmp_path / f"bad{k}.yaml"
        path.write_text(text)
        with pytest.raises(SweepError, match=None) as exc:
            load_sweep(path)
        message = str(exc.value)
        assert message.startswith(f"{path}: ") and expected in message and "\n" not in message, message
    # through the CLI: one line, exit 1, before any work (no results folder)
    assert main(["sweep", str(tmp_path / "bad0.yaml"), "--out", str(tmp_path / "never")]) == 1
    assert capsys.readouterr().err.count("\n") == 1 and not (tmp_path / "never").exists()
    good = _sweep_file(tmp_path / "good.yaml", worlds, broken=False)
    assert load_sweep(good).systems == ("flockmap", "kiss-icp")
    assert main(["sweep", good, "--out", str(tmp_path / "n2"), "--executor", "ray"]) == 1
    assert "not supported" in capsys.readouterr().err


def test_sweep_results_match_direct_runs_and_a_broken_dataset_fails_alone(local_sweep, worlds, tmp_path, capsys):
    code, out, _ = local_sweep
    assert code == 1  # one dataset is broken: the others finish, the command exits non-zero
    rows = _rows(out)
    assert list(rows[0]) == list(COLUMNS)
    assert [(r["dataset"], r["system"], r["config"]) for r in rows] == [
        ("sim0", "flockmap", "default"), ("sim0", "kiss-icp", "-"), ("sim50-s1", "flockmap", "default"),
        ("sim50-s1", "kiss-icp", "-"), ("broken", "flockmap", "default"), ("broken", "kiss-icp", "-")]
    assert [r["status"] for r in rows] == ["ok"] * 4 + ["error"] * 2
    assert all("000001.bin" in r["error"] for r in rows[4:]), rows[4]["error"]
    assert rows[2]["seed"] == "1" and rows[0]["seed"] == ""
    for r in rows[:4]:
        assert int(r["frames"]) == FRAMES and float(r["fps"]) > 0 and float(r["runtime_s"]) > 0
        assert (out / r["folder"] / "config.yaml").is_file() and (out / r["folder"] / "result.json").is_file()
    doc = json.loads((out / "results.json").read_text())
    assert doc["tasks"] == 6 and doc["failed"] == 2 and doc["ran"] == 6 and doc["rows"][0]["key"] == rows[0]["key"]
    summary = (out / "summary.md").read_text()
    assert "| flockmap | default | 2 | 1 |" in summary and "## Failed tasks" in summary
    assert (out / "sweep.png").stat().st_size > 0
    # the simulated dataset was generated on the worker: the same bytes as a direct simulation
    generated = next(p for p in (out / "datasets").iterdir() if not p.name.startswith("."))
    assert (generated / "groundtruth.txt").read_bytes() == (worlds[1] / "groundtruth.txt").read_bytes()
    # each row's ATE is what `flockmap run` gives on the same data (this process is not pinned to
    # one CPU, so its last bits may differ: see docs/SWEEP.md)
    assert main(["run", str(worlds[0]), "--out", str(tmp_path / "direct"), "--no-progress", "--no-snapshot"]) == 0
    direct = json.loads((tmp_path / "direct" / "report.json").read_text())["ate"]["rmse"]
    assert float(rows[0]["ate_rmse_m"]) == pytest.approx(direct, rel=1e-9)
    task_report = json.loads((out / rows[0]["folder"] / "report.json").read_text())
    assert task_report["ate"]["rmse"] == pytest.approx(float(rows[0]["ate_rmse_m"]), rel=1e-15)
    assert float(rows[1]["ate_rmse_m"]) > 5 * float(rows[0]["ate_rmse_m"])  # kiss-icp, as compare finds
    capsys.readouterr()


def test_rerun_skips_finished_tasks_and_reruns_missing_and_failed(local_sweep):
    _, out, tmp = local_sweep
    first = _rows(out)
    (out / first[1]["folder"] / "result.json").unlink()  # a task cut short: its result.json is written last
    # the rerun runs that one and the two failed ones (which fail again); the other three are reused
    assert main(["sweep", str(tmp / "sweep.yaml"), "--out", str(out), "--no-progress"]) == 1
    doc = json.loads((out / "results.json").read_text())
    assert (doc["tasks"], doc["reused"], doc["ran"], doc["failed"]) == (6, 3, 3, 2)
    assert [r["ate_rmse_m"] for r in _rows(out)] == [r["ate_rmse_m"] for r in first]  # bit for bit


def test_local_and_dask_give_identical_ate(local_sweep, worlds, cluster, tmp_path, capsys):
    _, out, tmp = local_sweep
    dask_out = tmp_path / "dask"
    assert main(["sweep", str(tmp / "sweep.yaml"), "--out", str(dask_out), "--executor", "dask",
                 "--address", cluster, "--no-progress"]) == 1
    local, dask = _rows(out), _rows(dask_out)
    assert [r["key"] for r in dask] == [r["key"] for r in local]
    assert [r["status"] for r in dask] == [r["status"] for r in local]
    assert [r["error"] for r in dask] == [r["error"] for r in local]  # the worker's one line, through Dask
    for a, b in zip(local[:4], dask[:4]):  # every worker on one CPU: the same sums, bit for bit
        assert a["ate_rmse_m"] == b["ate_rmse_m"] and a["rpe_trans_rmse_m"] == b["rpe_trans_rmse_m"]
    assert "dask (scheduler " in json.loads((dask_out / "results.json").read_text())["executor"]
    capsys.readouterr()


def test_tune_on_dask_equals_local_and_minimises_the_mean_over_datasets(local_sweep, worlds, cluster, tmp_path):
    _, out, _ = local_sweep
    args = [str(worlds[0]), str(worlds[1]), "--params", "ekf_q_scale", "--particles", "2", "--iterations", "1",
            "--seed", "3", "--no-progress"]
    assert main(["tune", *args, "--out", str(tmp_path / "local")]) == 0
    assert main(["tune", *args, "--executor", "dask", "--address", cluster, "--out", str(tmp_path / "dask")]) == 0
    local, dask = (json.loads((tmp_path / k / "tune.json").read_text()) for k in ("local", "dask"))
    for key in ("params", "cost", "default_cost", "history", "evaluations"):
        assert local[key] == dask[key], key
    # 5 swarm evaluations x 2 datasets, less the default config's second visit (the swarm starts there)
    assert local["runs"] == 2 * (local["evaluations"] - 1) and "mean over 2 datasets" in local["objective"]
    # the default config's cost is the mean of its ATEs on the two datasets, which the sweep measured
    ate = {r["dataset"]: float(r["ate_rmse_m"]) for r in _rows(out) if r["system"] == "flockmap" and r["ate_rmse_m"]}
    assert local["default_cost"] == pytest.approx((ate["sim0"] + ate["sim50-s1"]) / 2, rel=1e-12)
    assert math.isfinite(local["cost"]) and local["cost"] <= local["default_cost"]


def test_tasks_and_keys(tmp_path, worlds):
    """flockmap once per dataset x config, a baseline once per dataset; seeds expand simulations;
    the key follows what decides the result and nothing else."""
    from flockmap.sweep.tasks import expand

    path = tmp_path / "s.yaml"
    path.write_text(f"datasets:\n  - simulate: {{size: 50, frames: 40}}\n  - path: {worlds[0]}\n    name: sim0\n"
                    "systems: [flockmap, kiss-icp]\nseeds: [4, 5]\n"
                    "configs:\n  a: {}\n  b: {ekf: {use_imu: false}}\n  c: {ekf: {use_imu: true}}\n")
    sweep = load_sweep(path)
    assert [d.name for d in sweep.datasets] == ["sim50-s4", "sim50-s5", "sim0"]
    assert [d.seed for d in sweep.datasets] == [4, 5, None]
    tasks = expand(sweep)
    assert len(tasks) == 3 * 3 + 3  # 3 datasets x 3 configs for flockmap, 3 x 1 for kiss-icp
    keys = {(t.dataset, t.system, t.config_name): t.key for t in tasks}
    assert keys[("sim0", "flockmap", "a")] == keys[("sim0", "flockmap", "c")]  # c resolves to the defaults
    assert keys[("sim0", "flockmap", "a")] != keys[("sim0", "flockmap", "b")]
    assert keys[("sim50-s4", "flockmap", "a")] != keys[("sim50-s5", "flockmap", "a")]
    assert keys[("sim0", "kiss-icp", "-")] != keys[("sim0", "flockmap", "a")]
    assert [t.key for t in expand(load_sweep(path))] == [t.key for t in tasks]  # stable


def test_dask_retries_the_task_of_a_worker_that_died(cluster, tmp_path):
    """The first attempt kills its worker process (os._exit); the scheduler reruns the task on a
    live worker, and the result comes back. (Last in the module: it costs the cluster a worker.)"""
    from flockmap.experiments.executors import die_once, open_executor

    flag = tmp_path / "died-once"
    with open_executor("dask", address=cluster, retries=2) as ex:
        assert ex.map(die_once, [str(flag)]) == ["ok"]
    assert flag.is_file()  # the first attempt did run, and die
