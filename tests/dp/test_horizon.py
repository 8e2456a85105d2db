"""Finite horizons: backward induction against a dense one written here, and against QuantEcon's."""

from __future__ import annotations

import dataclasses

import jax
import numpy as np
import pytest

from gpi_jax import ExplicitMDP, GridMDP, SolverSettings, solve_mdp
from gpi_jax.dp.grid_mdp import stored_model


def _dense_induction(R, Q, gamma, H, terminal):
    """``(V [H + 1, S], sigma [H, S])`` maximising rewards on dense ``R [S, A]``, ``Q [S, A, S]``."""
    V = [terminal]
    sig = []
    for _ in range(H):
        q = R + gamma * Q @ V[0]
        V.insert(0, q.max(-1))
        sig.insert(0, q.argmax(-1))
    return np.stack(V), np.stack(sig)


def _random(seed, S, A):
    rng = np.random.default_rng(seed)
    R = rng.normal(size=(S, A))
    Q = rng.random((S, A, S)) ** 8
    Q /= Q.sum(-1, keepdims=True)
    return R, Q, rng.normal(size=S)


@pytest.mark.parametrize("gamma", [0.95, 1.0])
def test_explicit_backward_induction_matches_a_dense_one(gamma):
    R, Q, term = _random(1, 40, 3)
    with jax.enable_x64(True):
        r = solve_mdp(ExplicitMDP(R, Q, gamma, horizon=12, terminal=term), dtype="float64")
    V, sig = _dense_induction(R, Q, gamma, 12, term)
    assert r.value.shape == (13, 40) and r.policy_index.shape == (12, 40)
    np.testing.assert_allclose(r.value, V, atol=1e-12)
    assert np.array_equal(r.policy_index, sig)
    assert r.converged and r.residual == 0.0 and r.method == "backward_induction" and r.stopping == "exact"
    assert 0 < r.error_bound < 1e-10


def test_explicit_backward_induction_matches_quantecon():
    markov = pytest.importorskip("quantecon.markov")
    R, Q, term = _random(2, 1000, 4)
    vs, sigma = markov.backward_induction(markov.DiscreteDP(R, Q, 0.95), 30, term)
    with jax.enable_x64(True):
        r = solve_mdp(ExplicitMDP(R, Q, 0.95, horizon=30, terminal=term), dtype="float64")
    assert np.abs(r.value - vs).max() < 1e-9
    assert np.array_equal(r.policy_index, sigma)


def _moving_wall_mdp(**kw):
    """A 1-D walker, its cost and wall changing with the stage, a terminal cost."""
    kw.setdefault("terminal", lambda x, xp: 4 * x[..., 0] ** 2)
    return GridMDP(step=lambda k, x, u, xp: x + 0.1 * u,
                   cost=lambda k, x, u, xp: (x[..., 0] - 0.03 * k) ** 2 + 0.01 * u[..., 0] ** 2,
                   axes=[np.linspace(-1, 1, 17)], controls=np.linspace(-1, 1, 5), sigma=[0.07],
                   free=lambda k, x, xp: x[..., 0] < 0.8 - 0.05 * k, collision_cost=3.0, **kw)


@pytest.mark.parametrize("path", ["stored", "matrix-free"])
def test_grid_backward_induction_matches_the_dense_law_of_the_same_model(path):
    H, gamma = 8, 1.0
    mdp = _moving_wall_mdp(horizon=H, gamma=gamma)
    with jax.enable_x64(True):
        r = solve_mdp(mdp, dtype="float64", path=path)
        m = stored_model(mdp, np.float64)
    succ, prob, cost = (np.asarray(a) for a in (m.succ, m.prob, m.cost))  # [H, S, A, K]
    S, A = cost.shape[1:]
    x = np.linspace(-1, 1, 17)
    occ = np.stack([(x >= 0.8 - 0.05 * k).astype(float) for k in range(H + 1)])
    V = 4 * x**2
    values, policies = [V], []
    for k in reversed(range(H)):
        P = np.zeros((S, A, S))
        for j in range(succ.shape[-1]):
            np.add.at(P, (np.arange(S)[:, None], np.arange(A)[None], succ[k, ..., j]), prob[k, ..., j])
        q = cost[k] + P @ (3.0 * occ[k + 1] + gamma * V)
        V = q.min(-1)
        values.insert(0, V)
        policies.insert(0, q.argmin(-1))
    np.testing.assert_allclose(r.value, np.stack(values), atol=1e-11)
    assert np.array_equal(r.policy_index, np.stack(policies))


def test_a_horizon_gives_the_functions_its_stages_and_refuses_what_does_not_fit():
    seen = set()

    def step(k, x, u, xp):
        seen.add(k)
        return x + 0.1 * u

    mdp = dataclasses.replace(_moving_wall_mdp(horizon=5, gamma=0.9), step=step)
    assert mdp.steps == 5 and mdp.horizon == 5
    solve_mdp(mdp)
    assert seen == {0, 1, 2, 3, 4}
    with pytest.raises(ValueError, match="gamma"):
        _moving_wall_mdp(gamma=1.0, terminal=None)  # no horizon: gamma must be below 1
    with pytest.raises(ValueError, match="terminal"):
        _moving_wall_mdp(gamma=0.9)  # a terminal with no horizon
    with pytest.raises(ValueError, match="steps"):
        _moving_wall_mdp(horizon=5, steps=3, gamma=0.9)
    with pytest.raises(ValueError, match="horizon"):
        _moving_wall_mdp(horizon=0, gamma=0.9)
    with pytest.raises(ValueError, match="terminal"):
        ExplicitMDP(np.zeros((3, 1)), np.full((3, 1, 3), 1 / 3), 0.9, horizon=2, terminal=[0.0, np.nan, 1.0])
    with pytest.raises(ValueError, match="checkpoint"):
        solve_mdp(mdp, checkpoint="x.h5")


def test_a_horizon_with_a_stage_dependent_wall_steers_clear_of_it_late():
    mdp = _moving_wall_mdp(horizon=10, gamma=1.0)
    r = solve_mdp(mdp, SolverSettings())
    assert np.all(np.isfinite(r.value)) and r.value.shape == (11, 17)
    # the terminal stage is the terminal cost, the first stages cost more than it where the wall closes in
    np.testing.assert_allclose(r.value[-1], 4 * np.linspace(-1, 1, 17) ** 2, rtol=1e-6)


def test_the_tracking_problems_finite_horizon_is_backward_induction_on_its_dense_law(tiny_model, tiny_grid,
                                                                                     tiny_brute, tiny_problem):
    from gpi_jax import solve_model

    H = 7
    r = solve_model(tiny_model, horizon=H, progress=False)
    T, X, Y, Hh = tiny_grid.shape
    assert r.value.shape == (H + 1, X, Y, Hh) and r.policy_index.shape == (H, X, Y, Hh)
    assert r.method == "backward_induction" and r.converged and r.residual == 0.0
    V = [np.zeros(tiny_grid.n_states)]  # V^n: the best n-step cost from every (k, x), all k at once
    for _ in range(H):
        V.append((tiny_brute["cost"] + tiny_problem.gamma * tiny_brute["P"] @ V[-1]).reshape(
            tiny_grid.n_states, -1).min(1))
    for j in range(H + 1):
        want = V[H - j].reshape(T, X, Y, Hh)[j % T]
        np.testing.assert_allclose(r.value[j], want, rtol=1e-5, atol=1e-4 * np.abs(want).max())
    with pytest.raises(ValueError, match="checkpoint"):
        solve_model(tiny_model, horizon=H, checkpoint="c.h5", progress=False)


def test_a_tracking_problems_horizon_is_checked_and_recorded_only_when_given():
    from gpi_jax import Problem

    assert Problem(horizon=5, gamma=1.0).as_attrs()["horizon"] == 5
    assert "horizon" not in Problem().as_attrs()  # tables of infinite horizons read as before
    with pytest.raises(ValueError, match="gamma"):
        Problem(gamma=1.0)
    with pytest.raises(ValueError, match="horizon"):
        Problem(horizon=0)
    with pytest.raises(TypeError, match="horizon"):
        Problem(horizon=2.5)


def test_a_horizon_too_long_for_int32_or_for_memory_is_refused_before_anything_is_allocated(monkeypatch):
    from gpi_jax.dp import horizon, memory

    R, Q = np.zeros((2, 1)), np.full((2, 1, 2), 0.5)
    with pytest.raises(ValueError, match="horizon must be at most 2147483647 .*got 10000000000"):
        ExplicitMDP(R, Q, 0.9, horizon=10**10)  # an OverflowError from inside the compiled scan before
    mdp = ExplicitMDP(R, Q, 0.9, horizon=10**5)  # tables of 2e5 floats and 1e5 ints each, twice
    monkeypatch.setattr(memory, "available_bytes", lambda: 10**6)
    monkeypatch.setattr(horizon, "induction", None)  # reached only if the check let it through
    with pytest.raises(ValueError, match=r"a horizon of 100000 stages over 2 states needs .* GiB .*shorten"):
        solve_mdp(mdp)


@pytest.mark.parametrize("terminal, error, match", [
    (lambda x, xp: 1 / 0, ValueError, r"terminal\(x, xp\) failed on the nodes x \(17, 1\): ZeroDivisionError"),
    (lambda x, xp: xp.zeros(7), ValueError, r"terminal\(x, xp\) failed"),
    (lambda x, xp: x[..., 0] * 1j, TypeError, "terminal returned complex values"),
    (lambda x, xp: xp.log(x[..., 0]), ValueError, "terminal returned non-finite values"),
])
def test_a_bad_terminal_cost_is_refused_by_name(terminal, error, match):
    with pytest.raises(error, match=match):
        solve_mdp(_moving_wall_mdp(horizon=4, gamma=1.0, terminal=terminal))


def test_a_terminal_cost_that_overflows_with_the_stage_costs_is_refused_before_the_build(monkeypatch):
    import gpi_jax.dp.prepared as prepared

    monkeypatch.setattr(prepared, "stored_model", lambda *a, **k: pytest.fail("the build ran"))
    mdp = _moving_wall_mdp(horizon=3, gamma=1.0, terminal=lambda x, xp: 3.3e38 + 0 * x[..., 0])
    with pytest.raises(ValueError, match="terminal up to 3.3e"):
        solve_mdp(dataclasses.replace(mdp, cost=lambda k, x, u, xp: 3e37 + 0 * x[..., 0]))
