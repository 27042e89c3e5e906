"""Particle Swarm Optimization: generic, vectorised over particles, seeded, with full history.

The paper's update (Section II.C), per particle and dimension::

    v <- w*v + c1*r1*(p_best - x) + c2*r2*(g_best - x),   r1, r2 ~ U[0, 1]
    x <- x + v

with the velocity clamped per dimension to ``[-v_max, v_max]`` and positions kept inside the
bounds (a particle that hits a wall stops there: its velocity along that axis is zeroed).
Paper defaults: 50 particles, 100 iterations, w=0.5, c1=1.8, c2=2.2, |v| <= 0.2.

Units: ``v_max`` is in each dimension's own units (metres for a translation, radians for a
rotation-vector component). Callers that mix units choose it per dimension; the registration
objective uses the paper's 0.2 for both in Fig. 3, and a fraction of each range in the global
registrar. The optimizer knows nothing of point clouds: the back-end tuner reuses it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

Objective = Callable[[np.ndarray], np.ndarray]  # (P, D) -> (P,)


@dataclass(frozen=True)
class SwarmParams:
    particles: int = 50
    iterations: int = 100
    w: float = 0.5
    c1: float = 1.8
    c2: float = 2.2
    v_max: float | tuple[float, ...] = 0.2
    tol: float | None = None  # early stop: relative improvement of g_best below tol ...
    patience: int = 10  # ... for this many iterations in a row
    restarts: int = 0  # extra runs from fresh random swarms (keeping the best ever)
    record_positions: bool = False


@dataclass
class SwarmResult:
    x: np.ndarray  # (D,) best position found
    f: float  # its objective value
    history: list[float]  # global-best value after initialisation (index 0) and each iteration
    iterations: int  # iterations run, over all restarts
    evaluations: int
    converged: bool  # stopped early by tol/patience (False: ran out of iterations)
    positions: list[np.ndarray] = field(default_factory=list)  # (P, D) per iteration, if recorded
    run_bests: list[tuple[np.ndarray, float]] = field(default_factory=list)  # (x, f) of every run
    p_best: np.ndarray | None = None  # (P, D) personal bests of the last run
    p_best_f: np.ndarray | None = None  # (P,)


Sampler = Callable[[np.random.Generator, int], np.ndarray]  # (rng, P) -> (P, D) start positions


def minimize(objective: Objective, lower: np.ndarray, upper: np.ndarray, params: SwarmParams = SwarmParams(),
             seed: int | np.random.Generator = 0, init: np.ndarray | None = None,
             sampler: Sampler | None = None) -> SwarmResult:
    """Minimise ``objective`` over the box ``[lower, upper]``.

    Start positions come from ``sampler`` (default: uniform in the box); ``init`` (K, D) then
    replaces the first K particles of the first run (an initial guess, say). Velocities start
    uniform in ``[-v_max, v_max]``. Each restart is a fresh swarm; ``run_bests`` keeps the best of
    every run, so callers can refine several distinct answers.
    """
    lower = np.asarray(lower, dtype=np.float64)
    upper = np.asarray(upper, dtype=np.float64)
    if lower.shape != upper.shape or lower.ndim != 1 or np.any(upper <= lower):
        raise ValueError("bounds must be 1-D arrays of equal length with upper > lower")
    dim = len(lower)
    v_max = np.broadcast_to(np.asarray(params.v_max, dtype=np.float64), (dim,)).copy()
    if np.any(v_max <= 0):
        raise ValueError("v_max must be > 0 in every dimension")
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    P = params.particles
    best_x, best_f = None, np.inf
    history: list[float] = []
    positions: list[np.ndarray] = []
    iterations = evaluations = 0
    converged = False
    p_best = p_best_f = None
    run_bests: list[tuple[np.ndarray, float]] = []
    for run in range(params.restarts + 1):
        x = rng.uniform(lower, upper, size=(P, dim)) if sampler is None else np.clip(sampler(rng, P), lower, upper)
        if init is not None and run == 0:
            k = min(len(init), P)
            x[:k] = np.clip(np.asarray(init, dtype=np.float64).reshape(-1, dim)[:k], lower, upper)
        v = rng.uniform(-v_max, v_max, size=(P, dim))
        f = _evaluate(objective, x)
        evaluations += P
        p_best, p_best_f = x.copy(), f.copy()
        g = int(np.argmin(f))
        g_best, g_best_f = x[g].copy(), float(f[g])

        def record(x_now: np.ndarray) -> None:
            nonlocal best_x, best_f
            if g_best_f < best_f:
                best_x, best_f = g_best.copy(), g_best_f
            history.append(best_f)
            if params.record_positions:
                positions.append(x_now.copy())

        record(x)
        stall = 0
        converged = False
        for _ in range(params.iterations):
            r1 = rng.random((P, dim))
            r2 = rng.random((P, dim))
            v = params.w * v + params.c1 * r1 * (p_best - x) + params.c2 * r2 * (g_best - x)
            np.clip(v, -v_max, v_max, out=v)
            x = x + v
            out = (x < lower) | (x > upper)
            if out.any():
                np.clip(x, lower, upper, out=x)
                v[out] = 0.0
            f = _evaluate(objective, x)
            evaluations += P
            iterations += 1
            improved = f < p_best_f
            p_best[improved], p_best_f[improved] = x[improved], f[improved]
            g = int(np.argmin(p_best_f))
            previous = g_best_f
            if p_best_f[g] < g_best_f:
                g_best, g_best_f = p_best[g].copy(), float(p_best_f[g])
            record(x)
            if params.tol is not None:
                rel = (previous - g_best_f) / max(abs(previous), 1e-300)
                stall = stall + 1 if rel < params.tol else 0
                if stall >= params.patience:
                    converged = True
                    break
        run_bests.append((g_best.copy(), g_best_f))
    return SwarmResult(best_x, float(best_f), history, iterations, evaluations, converged, positions=positions,
                       run_bests=run_bests, p_best=p_best, p_best_f=p_best_f)


def _evaluate(objective: Objective, x: np.ndarray) -> np.ndarray:
    f = np.asarray(objective(x), dtype=np.float64)
    if f.shape != (len(x),):
        raise ValueError(f"the objective must return one value per particle: got shape {f.shape} for {len(x)}")
    return np.where(np.isfinite(f), f, np.inf)
