"""Pose-graph benchmark: a drifting multi-lap keyframe trajectory closed by many loop edges.

Ground truth: laps of a 60 m x 40 m block at 1 m keyframe spacing (200 keyframes a lap), each
lap shifted sideways and up a little so revisits are near, not identical. Odometry between
consecutive keyframes is the true relative pose times ``Exp(noise)`` (right perturbation,
[rotation, translation]) with a consistent yaw bias, so the chained trajectory drifts. Loop
edges join a keyframe to the same place on an earlier lap, with small noise and a Cauchy
kernel. Only :meth:`PoseGraph.solve` (LM) is timed; each repeat solves a freshly built graph.

``python -m flockmap.bench.pose_graph`` prints the result as JSON.
"""

from __future__ import annotations

import json
import time

import numpy as np

from flockmap.errors import ConfigError
from flockmap.mapping.pose_graph import PoseGraph, PoseGraphParams
from flockmap.geometry import se3

BLOCK_M = (60.0, 40.0)
STEP_M = 1.0
ODOM_SIGMA_ROT = 0.002  # rad per keyframe step
ODOM_SIGMA_TRANS = 0.02  # m per keyframe step
ODOM_YAW_BIAS = 2e-4  # rad per step, the same sign every step
LOOP_SIGMA_ROT = np.radians(0.2)
LOOP_SIGMA_TRANS = 0.05


def information(sigma_rot: float, sigma_trans: float) -> np.ndarray:
    """Diagonal information in the pose graph's [rotation, translation] order."""
    return np.diag(np.r_[[sigma_rot**-2] * 3, [sigma_trans**-2] * 3])


def lap_trajectory(n: int, block: tuple[float, float] = BLOCK_M, step: float = STEP_M) -> tuple[list[np.ndarray], int]:
    """``n`` ground-truth poses T_world_kf around a rectangular block, and keyframes per lap."""
    w, h = block
    perimeter = 2 * (w + h)
    per_lap = int(round(perimeter / step))
    poses = []
    for k in range(n):
        lap, s = divmod(k * step, perimeter)
        corners = np.cumsum([0.0, w, h, w])
        side = int(np.searchsorted(corners, s, side="right") - 1)
        u = s - corners[side]
        start = [(0.0, 0.0), (w, 0.0), (w, h), (0.0, h)][side]
        yaw = side * np.pi / 2
        heading = np.array([np.cos(yaw), np.sin(yaw)])
        normal = np.array([-heading[1], heading[0]])
        xy = np.asarray(start) + u * heading + 0.4 * np.sin(0.9 * lap) * normal
        z = 0.3 * np.sin(2 * np.pi * s / perimeter) + 0.05 * lap
        poses.append(se3.from_yaw(yaw, np.r_[xy, z]))
    return poses, per_lap


def noisy(T: np.ndarray, rng: np.random.Generator, sigma_rot: float, sigma_trans: float,
          yaw_bias: float = 0.0) -> np.ndarray:
    """``T @ Exp([dtheta, drho])``: the pose graph's right-perturbation noise model."""
    dtheta = rng.normal(0.0, sigma_rot, 3) + np.r_[0.0, 0.0, yaw_bias]
    return T @ se3.from_rotvec_translation(dtheta, rng.normal(0.0, sigma_trans, 3))


def ate_m(poses: dict[int, np.ndarray], truth: list[np.ndarray]) -> float:
    """RMS position error (m), without alignment: the first node's prior pins the frame."""
    d = np.array([poses[k][:3, 3] - T[:3, 3] for k, T in enumerate(truth)])
    return float(np.sqrt(np.mean(np.sum(d**2, axis=1))))


def build_graph(n_keyframes: int, n_loops: int, seed: int, params: PoseGraphParams | None = None,
                kernel: str | None = "cauchy", kernel_scale: float = 1.0
                ) -> tuple[PoseGraph, list[np.ndarray], dict[int, np.ndarray]]:
    """(graph with dead-reckoned initial guesses, ground truth, the initial guesses)."""
    rng = np.random.default_rng(seed)
    truth, per_lap = lap_trajectory(n_keyframes)
    if n_loops and n_keyframes <= per_lap:
        raise ConfigError(f"--loops needs --keyframes beyond one lap ({per_lap}): loops join a lap to the next")
    graph = PoseGraph(params)
    odom_info = information(ODOM_SIGMA_ROT, ODOM_SIGMA_TRANS)
    T = truth[0].copy()
    graph.add_node(0, T)
    for k in range(1, n_keyframes):
        T_meas = noisy(se3.relative(truth[k - 1], truth[k]), rng, ODOM_SIGMA_ROT, ODOM_SIGMA_TRANS, ODOM_YAW_BIAS)
        T = T @ T_meas
        graph.add_node(k, T)
        graph.add_odometry(k - 1, k, T_meas, odom_info)
    loop_info = information(LOOP_SIGMA_ROT, LOOP_SIGMA_TRANS)
    pairs: set[tuple[int, int]] = set()
    while len(pairs) < n_loops:
        j = int(rng.integers(per_lap, n_keyframes))
        laps_back = int(rng.integers(1, j // per_lap + 1))
        i = j - laps_back * per_lap
        pairs.add((i, j))
    for i, j in sorted(pairs):
        T_meas = noisy(se3.relative(truth[i], truth[j]), rng, LOOP_SIGMA_ROT, LOOP_SIGMA_TRANS)
        graph.add_loop(i, j, T_meas, loop_info, kernel=kernel, kernel_scale=kernel_scale)
    return graph, truth, graph.poses()


def bench_pose_graph(n_keyframes: int = 2000, n_loops: int = 100, seed: int = 0, repeats: int = 3,
                     kernel: str | None = "cauchy", kernel_scale: float = 1.0) -> dict:
    """Median wall time of LM over ``repeats`` freshly built, identical graphs."""
    times, solution = [], None
    for _ in range(repeats):
        graph, truth, initial = build_graph(n_keyframes, n_loops, seed, kernel=kernel, kernel_scale=kernel_scale)
        t0 = time.perf_counter()
        solution = graph.solve("lm")
        times.append(time.perf_counter() - t0)
    return {
        "keyframes": n_keyframes,
        "loops": n_loops,
        "kernel": kernel,
        "kernel_scale": kernel_scale,
        "optimize_s": float(np.median(times)),
        "optimize_runs_s": [round(t, 4) for t in times],
        "iterations": solution.iterations,
        "converged": solution.converged,
        "error_before": solution.error_before,
        "error_after": solution.error_after,
        "ate_before_m": ate_m(initial, truth),
        "ate_after_m": ate_m(solution.poses, truth),
    }


if __name__ == "__main__":
    print(json.dumps(bench_pose_graph(), indent=2))
