"""The paper's Fig. 3: PSO registration of a displaced cloud, and its MSE convergence curve.

Setup, as the paper describes it: the source is the target displaced by 0.5 along X and 0.3
along Y; a swarm of 50 particles runs 100 iterations with w=0.5, c1=1.8, c2=2.2 and the
velocity clamped to [-0.2, 0.2] (metres for translations, radians for rotation-vector
components). It searches all six degrees of freedom: translations within +-1 m, rotations
within +-0.3 rad (17 deg) per axis, with the unregistered pose (identity) as one particle.

The shape is the Stanford bunny from the shared data, scaled so its bounding-box diagonal is
1 m (the paper's axes are unit-sized and the 0.5/0.3 displacement is of that order); without
the data a generated shape of the same size stands in. The fitness is the MSE over 128 source
points, read from a 1.5 cm distance field truncated at 1 m (beyond any distance reachable in
the search box, so for this full-overlap case it is the plain MSE).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from flockmap.geometry import se3
from flockmap.registration.rigid_objective import DistanceField, RigidObjective
from flockmap.registration.swarm import SwarmParams, minimize

DISPLACEMENT = np.array([0.5, 0.3, 0.0])
TRUNCATION_M = 1.0  # beyond any distance inside the search box: a plain MSE for this full-overlap case
PAPER_SWARM = SwarmParams(particles=50, iterations=100, w=0.5, c1=1.8, c2=2.2, v_max=0.2)


@dataclass
class Fig3Result:
    source: np.ndarray
    target: np.ndarray
    T_target_source: np.ndarray  # the PSO's answer
    T_true: np.ndarray
    mse_history: list[float]
    mse_initial: float  # the unregistered pose's MSE: what the drop is measured against
    runtime_s: float
    setup_s: float
    shape_name: str

    def summary(self) -> dict:
        h = np.asarray(self.mse_history)
        drop = self.mse_initial - h[-1]
        converged = int(np.argmax(h - h[-1] <= 0.01 * drop)) if drop > 0 else 0
        trans, rot = se3.pose_error(self.T_true, self.T_target_source)
        return {
            "mse_history": [float(v) for v in h],
            "mse_initial": float(self.mse_initial),
            "mse_drop_at_iter5": float(1.0 - h[min(5, len(h) - 1)] / self.mse_initial),
            "converged_iteration": converged,
            "final_translation_error_m": trans,
            "final_rotation_error_deg": rot,
            "runtime_s": self.runtime_s,
            "setup_s": self.setup_s,
            "shape": self.shape_name,
            "converged_iteration_rule": "first iteration with 99% of the MSE drop from the initial pose achieved",
            "mse_history_index_0": "global best after the swarm's initialisation; index k after iteration k",
        }


def fig3_shape(data_root: Path | None) -> tuple[np.ndarray, str]:
    """The bunny scaled to a 1 m diagonal, centred at the origin (or a generated stand-in)."""
    from flockmap.io.clouds import read_points

    bunny = None if data_root is None else data_root / "registration_pairs" / "stanford_bunny" / "bun_zipper_res3.ply"
    if bunny is not None and bunny.is_file():
        pts, _ = read_points(bunny)
        name = "stanford bunny (res3), scaled to a 1 m diagonal"
    else:
        pts = generated_shape(np.random.default_rng(0))
        name = "generated bracket (shared data absent), 1 m diagonal"
    pts = pts - pts.mean(axis=0)
    return pts / np.linalg.norm(np.ptp(pts, axis=0)), name


def generated_shape(rng: np.random.Generator, n: int = 2000) -> np.ndarray:
    """An asymmetric stand-in: an L-bracket with a post, sampled on its surfaces."""
    a = np.c_[rng.uniform(0, 1.0, n // 2), rng.uniform(0, 0.4, n // 2), np.zeros(n // 2)]
    b = np.c_[np.zeros(n // 4), rng.uniform(0, 0.4, n // 4), rng.uniform(0, 0.6, n // 4)]
    ang = rng.uniform(0, 2 * np.pi, n - len(a) - len(b))
    c = np.c_[0.7 + 0.08 * np.cos(ang), 0.25 + 0.08 * np.sin(ang), rng.uniform(0, 0.35, len(ang))]
    return np.vstack([a, b, c])


def run_fig3(data_root: Path | None, seed: int = 0) -> Fig3Result:
    target, name = fig3_shape(data_root)
    source = target + DISPLACEMENT
    T_true = se3.make_T(t=-DISPLACEMENT)  # maps the displaced source back onto the target
    rng = np.random.default_rng(seed)
    t0 = time.perf_counter()
    field = DistanceField(target, voxel_size=0.015, truncation=TRUNCATION_M)
    sample = source[rng.choice(len(source), size=min(128, len(source)), replace=False)]
    objective = RigidObjective(sample, field, pivot=source.mean(axis=0), offset=np.zeros(3))
    setup_s = time.perf_counter() - t0
    half = np.r_[[0.3] * 3, [1.0] * 3]
    t0 = time.perf_counter()
    result = minimize(objective, -half, half, PAPER_SWARM, seed=rng, init=np.zeros((1, 6)))
    runtime_s = time.perf_counter() - t0
    mse_initial = float(objective(np.zeros((1, 6)))[0])
    return Fig3Result(source, target, objective.transform(result.x), T_true, result.history, mse_initial,
                      runtime_s, setup_s, name)


def plot_fig3(res: Fig3Result, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from flockmap.io.atomic import atomic_write_figure

    aligned = se3.transform_points(res.T_target_source, res.source)
    fig = plt.figure(figsize=(15, 4.8), dpi=110)
    step = max(1, len(res.target) // 1500)
    for k, (title, clouds) in enumerate([
        ("(a) initial: source (red), target (blue)",
         [(res.source, dict(s=1.5, c="red")), (res.target, dict(s=1.5, c="blue"))]),
        # the target as faint grey, the aligned source on top of it: the alignment shows as green
        # points lying on the grey surface (mplot3d would otherwise sort the target over it)
        ("(b) after PSO: transformed source (green) on target (grey)",
         [(res.target, dict(s=10.0, c="0.6", alpha=0.35)), (aligned, dict(s=1.5, c="green"))]),
    ]):
        ax = fig.add_subplot(1, 3, k + 1, projection="3d")
        ax.computed_zorder = False  # draw in the order given, not by mean depth
        for z, (pts, style) in enumerate(clouds):
            p = pts[::step]
            ax.scatter(p[:, 0], p[:, 1], p[:, 2], depthshade=False, zorder=z + 1, linewidths=0, **style)
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("X")
        ax.set_ylabel("Y")
        ax.set_zlabel("Z")
        ax.view_init(elev=25, azim=-60)
    ax = fig.add_subplot(1, 3, 3)
    h = np.asarray(res.mse_history)
    ax.plot(np.arange(len(h)), h, "k.-", ms=3)
    ax.set_yscale("log")
    ax.set_xlabel("iteration")
    ax.set_ylabel("MSE fitness (global best)")
    drop = 1.0 - h[min(5, len(h) - 1)] / res.mse_initial
    ax.axhline(res.mse_initial, color="red", ls="--", lw=1, label=f"unregistered pose: {res.mse_initial:.3g}")
    ax.axvline(5, color="gray", ls=":", lw=1, label=f"iteration 5: {100 * drop:.1f}% below the initial MSE")
    ax.legend(fontsize=8, loc="upper right")
    ax.set_title("(c) PSO convergence", fontsize=10)
    ax.grid(alpha=0.3, which="both")
    atomic_write_figure(fig, path)
    return path
