"""``flockmap tune``: the paper's PSO feedback loop over the back end's and the EKF's parameters.

The generic swarm (``flockmap.registration.swarm``) searches a small vector of parameters; each particle
is scored by running the whole pipeline on the data with those parameters, as parallel tasks on
an engine (a local process pool or a Dask cluster: ``flockmap.experiments.executors``). The inner optimiser of every run is still gtsam: PSO over thousands of pose
coordinates would not be a sane optimiser, PSO over six parameters is.

Objective: the ATE RMSE (m) when the data has ground truth. Without it, a self-consistency
cost: ``|log(mean NIS / 6)|``, how far the filter's normalised innovations are from what a
consistent 6-dof filter produces (it only informs the EKF's parameters).
"""

from __future__ import annotations

import json
import logging
import math
from dataclasses import dataclass

import numpy as np
from tqdm import tqdm

from flockmap.config import FlockmapConfig, build_config, config_to_dict, merge
from flockmap.errors import ConfigError

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Tunable:
    name: str
    lower: float
    upper: float
    log: bool  # searched in log10 space

    def value(self, u: float):
        return float(10.0**u) if self.log else float(u)

    @property
    def bounds(self) -> tuple[float, float]:
        return (math.log10(self.lower), math.log10(self.upper)) if self.log else (self.lower, self.upper)


TUNABLES = {
    "loop_threshold": Tunable("loop_threshold", 0.3, 0.8, False),  # backend.loop_min_fitness
    "loop_info_scale": Tunable("loop_info_scale", 1e-3, 1.0, True),
    "robust_kernel": Tunable("robust_kernel", 0.0, 1.0, False),  # < 1/3 none, < 2/3 cauchy, else huber
    "ekf_q_scale": Tunable("ekf_q_scale", 1.0, 30.0, True),
    "ekf_r_scale": Tunable("ekf_r_scale", 0.25, 4.0, True),  # multiplies both R floors
    "keyframe_dist": Tunable("keyframe_dist", 1.0, 4.0, False),
    # multiplies the odometry edges' four sigmas (both back ends); opt-in (--params): on the
    # static simulated worlds the LiDAR defaults are 5-9x the front end's actual error
    "odom_sigma_scale": Tunable("odom_sigma_scale", 0.05, 3.0, True),
    # RGB-D: the paper's "ORB thresholds" (rounded to integers)
    "orb_nfeatures": Tunable("orb_nfeatures", 300.0, 3000.0, True),  # rgbd.vo.nfeatures
    "orb_fast_threshold": Tunable("orb_fast_threshold", 5.0, 40.0, False),  # rgbd.vo.fast_threshold
}
_ODOM_SIGMAS = ("odom_sigma_trans_per_m", "odom_sigma_rot_deg_per_m", "odom_sigma_trans_floor", "odom_sigma_rot_floor_deg")
DEFAULT_PARAMS = ("loop_threshold", "loop_info_scale", "robust_kernel", "ekf_q_scale", "ekf_r_scale", "keyframe_dist")
RGBD_DEFAULT_PARAMS = ("ekf_q_scale", "ekf_r_scale", "orb_nfeatures", "orb_fast_threshold")


def overrides_for(names: tuple[str, ...], values: np.ndarray, base: FlockmapConfig) -> dict:
    """The config overrides a parameter vector (in search coordinates) stands for.

    A coordinate equal to the base config's own yields the base value exactly (no log10 round trip).
    """
    out: dict = {"backend": {}, "ekf": {}, "rgbd": {}}
    base_vec = dict(zip(names, _default_vector(names, base, quiet=True)))
    base_val = _base_values(base)
    for name, u in zip(names, values):
        v = base_val[name] if float(u) == base_vec[name] else TUNABLES[name].value(float(u))
        # the loop parameters go to both back ends (LiDAR: backend, RGB-D: rgbd.backend)
        if name == "loop_threshold":
            out["backend"]["loop_min_fitness"] = v
            out["rgbd"].setdefault("backend", {})["min_fitness"] = v
        elif name == "loop_info_scale":
            out["backend"]["loop_info_scale"] = v
            out["rgbd"].setdefault("backend", {})["info_scale"] = v
        elif name == "robust_kernel":
            kernel = None if v < 1 / 3 else "cauchy" if v < 2 / 3 else "huber"
            out["backend"]["loop_kernel"] = kernel
            out["rgbd"].setdefault("backend", {})["loop_kernel"] = kernel
        elif name == "ekf_q_scale":
            out["ekf"]["q_scale"] = v
        elif name == "ekf_r_scale":  # the LiDAR and the visual update floors alike
            out["ekf"]["r_trans_floor"] = base.ekf.r_trans_floor * v
            out["ekf"]["r_rot_floor_deg"] = base.ekf.r_rot_floor_deg * v
            out["rgbd"]["fusion"] = {"r_trans_floor": base.rgbd.fusion.r_trans_floor * v,
                                     "r_rot_floor_deg": base.rgbd.fusion.r_rot_floor_deg * v}
        elif name == "keyframe_dist":
            out["backend"]["keyframe_distance"] = v
        elif name == "odom_sigma_scale":
            for key in _ODOM_SIGMAS:
                out["backend"][key] = getattr(base.backend, key) * v
                out["rgbd"].setdefault("backend", {})[key] = getattr(base.rgbd.backend, key) * v
        elif name in ("orb_nfeatures", "orb_fast_threshold"):
            key = "nfeatures" if name == "orb_nfeatures" else "fast_threshold"
            out["rgbd"].setdefault("vo", {})[key] = int(round(v))
    return {k: v for k, v in out.items() if v}


def evaluate_config(data: str, config: dict) -> float:
    """One pipeline run; its cost (see the module docstring). Runs in a worker process."""
    from flockmap.datasets.registry import open_dataset
    from flockmap.export.results import evaluate_against_gt
    from flockmap.pipeline import run_dataset

    cfg = build_config(config, "tune")
    result = run_dataset(open_dataset(data, cfg.dataset), cfg, progress=False)
    ev = evaluate_against_gt(result.gt, result.trajectory, cfg)
    if ev is not None:
        return float(ev.ate.rmse)
    nis = np.asarray(result.stats.nis)
    return float(abs(np.log(max(np.mean(nis), 1e-9) / 6.0))) if len(nis) else float("inf")


def tune(data, base: FlockmapConfig, names: tuple[str, ...] = DEFAULT_PARAMS, particles: int = 8,
         iterations: int = 6, seed: int = 0, workers: int = 2, progress: bool = True, executor: str = "local",
         address: str | None = None, retries: int = 2) -> dict:
    """PSO over ``names``; returns the best config (as a dict), its cost and the history.

    ``data``: one dataset or several; the cost of a config is then the mean of its costs over them
    (so the tuning does not overfit one sequence). Every PSO iteration's runs (particles x
    datasets) are parallel tasks on ``executor`` (``local``: a process pool of ``workers``;
    ``dask``: a Dask cluster at ``address``, or a local one of ``workers`` processes); the swarm is
    seeded, so the same seed gives the same result on either."""
    from flockmap.experiments.executors import open_executor
    from flockmap.registration.swarm import SwarmParams, minimize

    datas = [str(d) for d in (data if isinstance(data, (list, tuple)) else [data])]
    if not datas:
        raise ConfigError("tune needs at least one dataset")
    unknown = [n for n in names if n not in TUNABLES]
    if unknown:
        raise ConfigError(f"unknown tunable parameter(s) {', '.join(unknown)}; choose from {', '.join(TUNABLES)}")
    if particles < 2 or iterations < 1:
        raise ConfigError(f"need --particles >= 2 and --iterations >= 1, got {particles} and {iterations}")
    infos = [_info(d, base) for d in datas]
    kinds = {d: ("RGB-D" if i.intrinsics is not None else "LiDAR") for d, i in zip(datas, infos)}
    if len(set(kinds.values())) > 1:
        raise ConfigError("tune: " + ", ".join(f"{d} is {k}" for d, k in kinds.items())
                          + "; one tune searches one pipeline's parameters, so give datasets of one kind")
    gts = {d: i.gt_poses is not None for d, i in zip(datas, infos)}
    if len(set(gts.values())) > 1:
        raise ConfigError("tune: " + ", ".join(d for d, g in gts.items() if not g) + " has no ground truth and "
                          + ", ".join(d for d, g in gts.items() if g) + " has: their costs (NIS, ATE) cannot be averaged")
    for d, info in zip(datas, infos):
        names = _check_names(d, info, base, names)
    base_dict = config_to_dict(base)
    lower = np.array([TUNABLES[n].bounds[0] for n in names])
    upper = np.array([TUNABLES[n].bounds[1] for n in names])
    bar = tqdm(total=(particles * (iterations + 1) + 1) * len(datas), desc="tune", unit="run", disable=not progress)

    known: dict[tuple[str, str], float] = {}  # (config, dataset) -> cost: runs are bit-reproducible
    with open_executor(executor, workers, address, retries) as ex:
        def objective(x: np.ndarray) -> np.ndarray:
            configs = [merge(base_dict, overrides_for(names, xi, base)) for xi in x]
            keys = [json.dumps(c, sort_keys=True) for c in configs]
            jobs = list(dict.fromkeys((k, d) for k in keys for d in datas if (k, d) not in known))
            by_key = dict(zip(keys, configs))
            costs = ex.map(evaluate_config, [d for _, d in jobs], [by_key[k] for k, _ in jobs], on_done=bar.update)
            known.update(zip(jobs, costs))
            bar.update((len(keys) * len(datas)) - len(jobs))  # the runs a config already had
            return np.array([np.mean([known[(k, d)] for d in datas]) for k in keys], dtype=float)

        default_cost = float(objective(np.array([_default_vector(names, base)]))[0])
        swarm = SwarmParams(particles=particles, iterations=iterations, v_max=tuple(0.2 * (upper - lower)),
                            tol=1e-3, patience=3)
        result = minimize(objective, lower, upper, swarm, seed=seed, init=np.array([_default_vector(names, base)]))
        described = ex.describe()
    bar.close()
    best_over = overrides_for(names, result.x, base)
    return {
        "params": {n: TUNABLES[n].value(float(u)) for n, u in zip(names, result.x)},
        "overrides": best_over,
        "config": merge(base_dict, best_over),
        "cost": result.f,
        "default_cost": default_cost,
        "objective": ("ATE RMSE [m]" if gts[datas[0]] else "|log(mean NIS / 6)|")
                     + (f", mean over {len(datas)} datasets" if len(datas) > 1 else ""),
        "datasets": datas,
        "executor": described,
        "history": result.history,
        "evaluations": result.evaluations + 1,
        "runs": len(known),  # pipeline runs: a config met twice (the default, say) runs once
        "stopped_early": result.converged,
    }


def _check_names(data: str, info, base: FlockmapConfig, names: tuple[str, ...]) -> tuple[str, ...]:
    """The parameters that mean something on this dataset (refusing those its pipeline never reads)."""
    rgbd = info.intrinsics is not None
    if rgbd:
        lidar_only = [n for n in names if n == "keyframe_dist"]
        if lidar_only:
            raise ConfigError(f"{', '.join(lidar_only)} is a LiDAR back-end parameter; the RGB-D odometry "
                              "chooses its own keyframes")
    else:  # a parameter the LiDAR pipeline never reads would be "tuned" to noise
        rgbd_only = [n for n in names if n.startswith("orb_")]
        if rgbd_only:
            raise ConfigError(f"{data}: {', '.join(rgbd_only)} tune the RGB-D visual odometry; this is LiDAR data")
        if not (base.ekf.use_imu and info.has_imu) and "ekf_q_scale" in names:
            raise ConfigError(f"{data}: ekf_q_scale scales the IMU's noise, and no IMU is fused here")
    no_ekf = rgbd and not (base.ekf.use_imu and info.has_imu)  # the RGB-D path runs the EKF only with an IMU
    if no_ekf:
        ekf_only = [n for n in names if n.startswith("ekf_")]
        if ekf_only:
            log.warning("tune: %s: no IMU fused, so no EKF runs; not tuning %s", data, ", ".join(ekf_only))
        names = tuple(n for n in names if not n.startswith("ekf_"))
        if info.gt_poses is None:
            raise ConfigError(f"{data}: no ground truth and no IMU (so no EKF and no NIS): nothing to tune against")
    if not names:
        raise ConfigError("no parameter left to tune for this data")
    if info.gt_poses is None:
        dropped = [n for n in names if not n.startswith("ekf_")]
        if dropped:
            log.warning("tune: no ground truth, so the cost is the NIS consistency, which only the EKF's "
                        "parameters affect; not tuning %s", ", ".join(dropped))
        names = tuple(n for n in names if n.startswith("ekf_"))
        if not names:
            raise ConfigError("without ground truth only ekf_q_scale and ekf_r_scale can be tuned")
    return names


def _base_values(base: FlockmapConfig) -> dict:
    return {
        "loop_threshold": base.backend.loop_min_fitness,
        "loop_info_scale": base.backend.loop_info_scale,
        "robust_kernel": {None: 1 / 6, "cauchy": 0.5, "huber": 5 / 6}[base.backend.loop_kernel],
        "ekf_q_scale": base.ekf.q_scale,
        "ekf_r_scale": 1.0,
        "keyframe_dist": base.backend.keyframe_distance,
        "odom_sigma_scale": 1.0,
        "orb_nfeatures": float(base.rgbd.vo.nfeatures),
        "orb_fast_threshold": float(base.rgbd.vo.fast_threshold),
    }


def _default_vector(names: tuple[str, ...], base: FlockmapConfig, quiet: bool = False) -> np.ndarray:
    current = _base_values(base)
    vec = []
    for n in names:
        t = TUNABLES[n]
        v = min(max(current[n], t.lower), t.upper)
        if v != current[n] and not quiet:
            log.warning("tune: the base %s=%g lies outside the search range [%g, %g]; the swarm starts at %g",
                        n, current[n], t.lower, t.upper, v)
        vec.append(math.log10(v) if t.log else v)
    return np.array(vec)


def _info(data: str, base: FlockmapConfig):
    from flockmap.datasets.registry import open_dataset

    return open_dataset(data, base.dataset).info


