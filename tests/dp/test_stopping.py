"""The two stopping rules: the span rule's midpoint value and bound against a brute-force V*, both sweep orders."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from gpi_jax import RESIDUAL, SPAN, ExplicitMDP, GridMDP, SolverSettings, solve_mdp


def _random(seed, S=25, A=3):
    rng = np.random.default_rng(seed)
    Q = rng.random((S, A, S)) ** 6
    Q /= Q.sum(-1, keepdims=True)
    return rng.random((S, A)), Q


def _vstar(R, Q, gamma):
    """V* (rewards maximised) by value iteration to 1e-14, written here."""
    V = np.zeros(R.shape[0])
    for _ in range(200_000):
        Vn = (R + gamma * Q @ V).max(-1)
        if np.abs(Vn - V).max() < 1e-14:
            return Vn
        V = Vn
    raise AssertionError("no convergence")


@pytest.mark.parametrize("dtype", ["float32", "float64"])
@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("sweeps", [0, 10])
def test_the_span_rule_stops_no_later_and_its_midpoint_is_within_its_bound(seed, dtype, sweeps):
    R, Q = _random(seed)
    want = _vstar(R, Q, 0.95)
    with jax.enable_x64(dtype == "float64"):
        mdp = ExplicitMDP(R=R, Q=Q, gamma=0.95)
        span, res = (solve_mdp(mdp, SolverSettings(tol=1e-5, eval_sweeps=sweeps, stopping=rule), dtype=dtype)
                     for rule in (SPAN, RESIDUAL))
    assert span.converged and res.converged and (span.stopping, res.stopping) == ("span", "residual")
    assert span.iterations <= res.iterations
    for got in (span, res):
        assert np.abs(got.value[0] - want).max() <= got.error_bound
    if dtype == "float64":  # rounding far below: the bounds are the rules' own
        assert span.error_bound == pytest.approx(0.95 * span.residual / 0.05, rel=1e-6, abs=1e-10)
        assert res.error_bound == pytest.approx(res.residual / 0.05, rel=1e-6, abs=1e-10)


def _periodic(T=4):
    """A 1-D grid MDP whose cost moves with the step: time-periodic, solved by backward passes."""
    return GridMDP(step=lambda k, x, u, xp: x + 0.25 * u,
                   cost=lambda k, x, u, xp: (x[..., 0] - 0.5 * xp.cos(2 * np.pi * k / T)) ** 2 + 0.05 * u[..., 0] ** 2,
                   axes=(np.linspace(-1, 1, 21),), controls=np.array([[-1.0], [0.0], [1.0]]), sigma=(0.15,),
                   gamma=0.9, steps=T)


@pytest.mark.parametrize("sweep", ["backward", "synchronous"])
def test_the_span_midpoint_of_a_time_periodic_mdp_is_within_its_bound(sweep):
    mdp = _periodic()
    with jax.enable_x64(True):
        ref = solve_mdp(mdp, SolverSettings(tol=1e-13, eval_sweeps=0, stopping=RESIDUAL, max_iter=100_000),
                        dtype="float64")
        got = solve_mdp(mdp, SolverSettings(tol=1e-4, eval_sweeps=0, sweep=sweep, stopping=SPAN), dtype="float64")
        res = solve_mdp(mdp, SolverSettings(tol=1e-4, eval_sweeps=0, sweep=sweep, stopping=RESIDUAL), dtype="float64")
    err = np.abs(got.value - ref.value).max()
    assert got.converged and err <= got.error_bound
    assert got.iterations <= res.iterations
    contraction = 0.9**4 if sweep == "backward" else 0.9
    assert got.error_bound == pytest.approx(0.9 * got.residual / (1 - contraction), rel=1e-6, abs=1e-11)
    np.testing.assert_array_equal(got.policy_index.shape, ref.policy_index.shape)


def test_a_stopping_rule_is_a_value_not_a_string():
    with pytest.raises(TypeError, match="stopping must be RESIDUAL, SPAN or None, got 'span'"):
        SolverSettings(stopping="span")


def test_a_settled_policy_is_evaluated_on_until_the_next_improvement_can_stop():
    # A ring walked one state a step mixes never: each sweep shrinks the span by gamma only, so 20 sweeps
    # per improvement would take about seven improvements to reach tol. The policy cannot change (two
    # actions, the second far dearer everywhere), so from the second improvement on it is settled and its
    # evaluation runs on until the third improvement stops.
    S, gamma = 30, 0.9
    rng = np.random.default_rng(3)
    R = np.stack([rng.random(S), rng.random(S) - 10.0], -1)
    Q = np.zeros((S, 2, S))
    Q[np.arange(S), :, (np.arange(S) + 1) % S] = 1.0
    want = _vstar(R, Q, gamma)
    with jax.enable_x64(True):
        got = solve_mdp(ExplicitMDP(R=R, Q=Q, gamma=gamma), SolverSettings(tol=1e-6, eval_sweeps=20))
    assert got.converged and got.stopping == "span"
    assert got.iterations == 3 and got.evaluation_sweeps > 40
    assert np.abs(got.value[0] - want).max() <= got.error_bound


@pytest.mark.parametrize("sweeps", [2**30, 2**31 - 1])
def test_a_huge_evaluation_budget_still_solves(sweeps):
    # A settled policy's evaluation may run on for ten times the budget, which for these budgets lies
    # beyond the loop's int32 counters: the longer evaluation is capped instead.
    R, Q = _random(4, S=6, A=2)
    got = solve_mdp(ExplicitMDP(R=R, Q=Q, gamma=0.9), SolverSettings(tol=1e-4, eval_sweeps=sweeps))
    assert got.converged and np.abs(got.value[0] - _vstar(R, Q, 0.9)).max() <= got.error_bound
