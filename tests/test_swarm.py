"""The generic PSO (flockmap.registration.swarm) on standard test functions, seeded.

Measured with the paper's parameters (50 particles, 100 iterations, w=0.5, c1=1.8, c2=2.2,
|v| <= 0.2): 2-D Rastrigin on [-5.12, 5.12]^2 reaches its global minimum 0 (within 1e-3) in
10 of seeds 0-9 (and 100 of seeds 0-99); 5-D sphere ends below 1e-10.
"""

from __future__ import annotations

import numpy as np
import pytest

from flockmap.registration.swarm import SwarmParams, SwarmResult, minimize

PAPER = SwarmParams()  # the paper's defaults


def sphere(x: np.ndarray) -> np.ndarray:
    return np.sum(x * x, axis=1)


def rastrigin(x: np.ndarray) -> np.ndarray:
    return 10.0 * x.shape[1] + np.sum(x * x - 10.0 * np.cos(2.0 * np.pi * x), axis=1)


def box(dim: int, half: float) -> tuple[np.ndarray, np.ndarray]:
    return np.full(dim, -half), np.full(dim, half)


def test_paper_defaults():
    assert (PAPER.particles, PAPER.iterations, PAPER.w, PAPER.c1, PAPER.c2, PAPER.v_max) == (50, 100, 0.5, 1.8, 2.2, 0.2)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_sphere_5d(seed):
    lo, hi = box(5, 5.12)
    res = minimize(sphere, lo, hi, PAPER, seed=seed)
    assert res.f < 1e-6 and np.all(np.abs(res.x) < 1e-3)
    assert res.f == pytest.approx(float(sphere(res.x[None])[0]))
    assert len(res.history) == PAPER.iterations + 1 and res.iterations == PAPER.iterations
    assert res.evaluations == PAPER.particles * (PAPER.iterations + 1)
    assert np.all(np.diff(res.history) <= 0)  # the global best never gets worse
    assert not res.converged  # no tol: it ran to the cap


def test_rastrigin_2d_reaches_the_global_minimum_in_most_seeds():
    lo, hi = box(2, 5.12)
    finals = [minimize(rastrigin, lo, hi, PAPER, seed=s).f for s in range(10)]
    successes = sum(f < 1e-3 for f in finals)
    assert successes >= 8, f"only {successes}/10 seeds reached 0 (finals {np.round(finals, 4)})"


def test_positions_never_leave_the_bounds():
    """The optimum (7, -7, 3) lies outside the box in two dimensions and on its wall in the third."""
    lo, hi = np.array([-5.0, -5.0, -3.0]), np.array([5.0, 5.0, 3.0])
    optimum = np.array([7.0, -7.0, 3.0])
    params = SwarmParams(particles=30, iterations=60, v_max=1.0, record_positions=True)
    res = minimize(lambda x: sphere(x - optimum), lo, hi, params, seed=3)
    assert len(res.positions) == params.iterations + 1
    allpos = np.stack(res.positions)
    assert np.all(allpos >= lo) and np.all(allpos <= hi)
    assert np.allclose(res.x, [5.0, -5.0, 3.0], atol=1e-6)  # pinned to the nearest corner
    assert (allpos == hi).any() and (allpos == lo).any()  # particles did press on the walls


def test_velocity_clamp_holds_per_dimension():
    """|x_{k+1} - x_k| <= v_max per dimension (here different per dimension), and the clamp binds."""
    lo, hi = box(3, 100.0)
    v_max = np.array([0.05, 0.5, 2.0])
    params = SwarmParams(particles=20, iterations=40, v_max=tuple(v_max), record_positions=True)
    res = minimize(lambda x: sphere(x - [60.0, -60.0, 30.0]), lo, hi, params, seed=5)
    steps = np.abs(np.diff(np.stack(res.positions), axis=0))  # (iterations, P, D)
    assert np.all(steps <= v_max + 1e-12)
    assert np.all(steps.max(axis=(0, 1)) > 0.99 * v_max)  # far optimum: particles move at the clamp


def test_same_seed_same_run_different_seed_different_run():
    lo, hi = box(4, 5.12)
    params = SwarmParams(particles=20, iterations=30, record_positions=True)
    a = minimize(rastrigin, lo, hi, params, seed=11)
    b = minimize(rastrigin, lo, hi, params, seed=11)
    c = minimize(rastrigin, lo, hi, params, seed=12)
    assert a.history == b.history and np.array_equal(a.x, b.x)
    assert all(np.array_equal(p, q) for p, q in zip(a.positions, b.positions))
    assert a.history != c.history and not np.array_equal(a.positions[0], c.positions[0])
    # a Generator is accepted as the seed and consumed like one made from the int
    d = minimize(rastrigin, lo, hi, params, seed=np.random.default_rng(11))
    assert d.history == a.history


def test_early_stopping_sets_converged_before_the_cap():
    lo, hi = box(2, 5.0)
    floor = lambda x: np.maximum(sphere(x), 1e-2)  # noqa: E731 - a flat floor: improvement stops
    params = SwarmParams(particles=20, iterations=500, tol=1e-6, patience=8)
    res = minimize(floor, lo, hi, params, seed=0)
    assert res.converged
    assert res.iterations < params.iterations
    assert len(res.history) == res.iterations + 1
    assert res.f == pytest.approx(1e-2)
    # the last `patience` iterations brought (relatively) nothing
    tail = np.asarray(res.history[-params.patience - 1:])
    assert np.all((tail[:-1] - tail[1:]) / tail[:-1] < params.tol)
    # without tol the same problem runs to the cap and reports no convergence
    capped = minimize(floor, lo, hi, SwarmParams(particles=20, iterations=50), seed=0)
    assert not capped.converged and capped.iterations == 50


def test_restarts_keep_every_run_and_the_best_of_all():
    lo, hi = box(2, 5.12)
    params = SwarmParams(particles=10, iterations=15, restarts=3)
    res = minimize(rastrigin, lo, hi, params, seed=2)
    assert len(res.run_bests) == params.restarts + 1
    fs = [f for _, f in res.run_bests]
    assert res.f == min(fs)
    best_x = res.run_bests[int(np.argmin(fs))][0]
    assert np.array_equal(res.x, best_x)
    assert res.iterations == (params.restarts + 1) * params.iterations
    assert res.evaluations == (params.restarts + 1) * params.particles * (params.iterations + 1)
    assert len(res.history) == (params.restarts + 1) * (params.iterations + 1)
    assert res.history[-1] == res.f and np.all(np.diff(res.history) <= 0)
    assert len(set(fs)) > 1  # fresh swarms: the runs really differ


@pytest.mark.parametrize("bad", [
    lambda x: np.sum(x * x),  # one scalar for the whole swarm
    lambda x: sphere(x)[:, None],  # (P, 1)
    lambda x: sphere(x)[:-1],  # one value short
])
def test_objective_shape_is_checked(bad):
    lo, hi = box(3, 1.0)
    with pytest.raises(ValueError, match="one value per particle"):
        minimize(bad, lo, hi, SwarmParams(particles=8, iterations=2), seed=0)


@pytest.mark.parametrize("lo,hi,params", [
    (np.zeros(2), np.zeros(2), SwarmParams()),  # empty box
    (np.zeros(2), np.ones(3), SwarmParams()),  # mismatched lengths
    (np.zeros(2), np.ones(2), SwarmParams(v_max=0.0)),
])
def test_bad_bounds_and_clamp_raise(lo, hi, params):
    with pytest.raises(ValueError):
        minimize(sphere, lo, hi, params, seed=0)


def test_non_finite_objective_values_count_as_worst():
    lo, hi = box(2, 2.0)
    f = lambda x: np.where(x[:, 0] > 0, np.nan, sphere(x - [-1.0, 0.5]))  # noqa: E731
    res = minimize(f, lo, hi, SwarmParams(particles=20, iterations=40), seed=0)
    assert np.isfinite(res.f) and res.x[0] <= 0 and res.f < 1e-4


def test_init_seeds_a_particle():
    lo, hi = box(2, 5.12)
    init = np.array([[0.0, 0.0]])  # Rastrigin's global minimum
    params = SwarmParams(particles=10, iterations=5)
    res = minimize(rastrigin, lo, hi, params, seed=4, init=init)
    assert res.history[0] <= float(rastrigin(init)[0]) == 0.0
    assert res.f == 0.0 and np.array_equal(res.x, [0.0, 0.0])
    # an arbitrary point: the start is never worse than the guess
    guess = np.array([[1.7, -3.2]])
    res = minimize(rastrigin, lo, hi, SwarmParams(particles=10, iterations=0, record_positions=True), seed=4, init=guess)
    assert res.history[0] <= float(rastrigin(guess)[0])
    assert np.array_equal(res.positions[0][0], guess[0])


def test_sampler_supplies_the_start_positions_clipped_to_the_box():
    lo, hi = box(2, 1.0)
    sampler = lambda rng, n: np.full((n, 2), 3.0)  # noqa: E731 - outside the box: clipped onto the corner
    res = minimize(sphere, lo, hi, SwarmParams(particles=6, iterations=0, record_positions=True), seed=0, sampler=sampler)
    assert np.all(res.positions[0] == 1.0)
    assert isinstance(res, SwarmResult) and res.history == [2.0]
