"""One table policy for every kind: the same modes and the same contract for a bad state."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from gpi_jax import (
    Grid,
    GridMDP,
    Problem,
    SolverSettings,
    TablePolicy,
    build_model,
    load_mdp_policy,
    load_table,
    save_mdp_table,
    save_table,
    solve_mdp,
    solve_model,
)
from gpi_jax.control.rollout import host_rollout, noise_draws
from gpi_jax.control.simulate_mdp import simulate_mdp
from gpi_jax.io.tables import TableError


def _mdp(**kw) -> GridMDP:
    def step(k, x, u, xp):
        return xp.stack([x[..., 0] + 0.3 * x[..., 1], 0.8 * x[..., 1] + 0.3 * u[..., 0]], -1)

    def cost(k, x, u, xp):
        return x[..., 0] ** 2 + 0.1 * x[..., 1] ** 2 + 0.05 * u[..., 0] ** 2

    return GridMDP(step=step, cost=cost, axes=[np.linspace(-2, 2, 9), np.linspace(-1, 1, 7)],
                   controls=np.array([[-1.0], [-0.5], [0.5], [1.0]]), sigma=(0.05, 0.1), gamma=0.9, **kw)


@pytest.fixture(scope="module")
def tables(tmp_path_factory):
    """``{kind: (table path, the problem or MDP, a state inside the box, one outside)}``."""
    folder = tmp_path_factory.mktemp("one_policy")
    mdp = _mdp()
    res = solve_mdp(mdp, SolverSettings(tol=1e-6))
    problem = Problem(ref_period=4, gamma=0.7)
    grid = Grid.for_problem(problem, nx=7, ny=7, nth=8, nv=3, nw=3, extent=0.6)
    tres = solve_model(build_model(problem, grid), SolverSettings(tol=1e-5, max_iter=500), progress=False)
    return {"grid_mdp": (save_mdp_table(folder / "m.h5", mdp, res), mdp, (0.3, 0.2), (9.0, 0.2)),
            "tracking": (save_table(folder / "t.h5", problem, grid, tres), problem, (1.5, 0.1, 1.6), (9.0, 0.0, 1.6))}


@pytest.mark.parametrize("kind", ["grid_mdp", "tracking"])
@pytest.mark.parametrize("mode", ["lookup", "nearest", "lookahead"])
def test_every_kind_has_every_mode_and_one_bad_state_contract(tables, kind, mode):
    path, problem, inside, outside = tables[kind]
    pol = TablePolicy(load_table(path), mode, problem=problem)
    u = pol(0, inside)
    assert np.all(np.isfinite(u)) and pol.n_bad_states == 0 and pol.n_clamped == 0
    assert pol(0, (math.nan,) * len(inside)) == pol.safe_control == tuple(problem.safe_control)
    assert pol.n_bad_states == 1
    pol(0, outside)
    assert pol.n_clamped == 1
    with pytest.raises(ValueError, match="shape"):
        pol(0, (0.0,) * (len(inside) + 1))


def test_a_grid_mdp_safe_control_is_its_least_norm_control_unless_given():
    assert _mdp().safe_control == (-0.5,)
    assert _mdp(safe_control=[1.0]).safe_control == (1.0,)
    with pytest.raises(ValueError, match="safe_control must hold 1 finite values"):
        _mdp(safe_control=[0.0, 1.0])


def test_a_grid_mdp_lookahead_reproduces_the_greedy_policy_on_nodes(tables):
    path, mdp, _, _ = tables["grid_mdp"]
    table = load_table(path)
    pol = TablePolicy(table, "lookahead", problem=mdp)
    x0, x1 = np.meshgrid(*mdp.axes, indexing="ij")
    nodes = np.stack([x0.ravel(), x1.ravel()], -1)
    q = np.stack([np.asarray(pol.q_values(0, n.astype(np.float32))) for n in nodes])  # [S, A]
    greedy = table.policy_index[0].ravel()
    gap = q[np.arange(len(q)), greedy] - q.min(1)
    assert np.all(gap <= 1e-5 * np.abs(table.value).max())  # the table's control is a minimiser (up to ties)
    assert np.mean(q.argmin(1) == greedy) > 0.95


def test_a_lookahead_without_what_it_needs_is_refused(tables):
    path, mdp, _, _ = tables["grid_mdp"]
    with pytest.raises(ValueError, match="lookahead' needs the GridMDP"):
        TablePolicy(load_table(path), "lookahead")
    with pytest.raises(TableError, match="another MDP: .*gamma"):
        load_mdp_policy(path, dataclasses.replace(mdp, gamma=0.8))


def test_the_batched_and_the_host_rollout_are_the_same_loop(tables):
    path, mdp, inside, _ = tables["grid_mdp"]
    pol = TablePolicy(load_table(path), "lookup", problem=mdp)
    batched = simulate_mdp(mdp, pol, inside, steps=30, seeds=[3, 4])
    host = simulate_mdp(mdp, lambda k, x: pol(k, x), inside, steps=30, seeds=[3, 4])
    np.testing.assert_allclose(batched.states, host.states, atol=1e-5)
    np.testing.assert_allclose(batched.controls, host.controls, atol=1e-5)
    assert host.errors == (None, None)


def test_the_noise_stream_is_numpys_legacy_standard_normal_per_seed():
    draws = noise_draws([7, 8], 5, 3)
    for i, seed in enumerate((7, 8)):
        rs = np.random.RandomState(seed)
        want = np.array([[rs.standard_normal() for _ in range(3)] for _ in range(5)])
        np.testing.assert_array_equal(draws[i], want)
    with pytest.raises(ValueError, match="seeds must not be empty"):
        noise_draws([], 5, 3)


def test_a_rollout_too_large_for_memory_is_refused_before_its_draws(monkeypatch):
    from gpi_jax.control import rollout
    from gpi_jax.dp import memory

    monkeypatch.setattr(memory, "available_bytes", lambda: 10**6)
    monkeypatch.setattr(rollout.np.random, "RandomState", None)  # reached only if the check let it through
    with pytest.raises(ValueError, match=r"100 seeds of 1000 steps need about .* GiB .*fewer seeds or steps"):
        noise_draws(range(100), 1000, 3)


def test_a_run_ends_at_a_controller_that_fails_and_says_why():
    mdp = _mdp()

    def bad(k, x):
        if k == 3:
            raise RuntimeError("lost")
        return (0.5,)

    runs = simulate_mdp(mdp, bad, (0.0, 0.0), steps=6, seeds=[0], metric=lambda s, c: 1.0)
    assert "RuntimeError at step 3: lost" in runs.errors[0] and math.isnan(runs.metric[0])
    assert np.all(np.isfinite(runs.states[0, :4])) and np.all(np.isnan(runs.states[0, 4:]))
    two = host_rollout(lambda t, x, u, z: (x, u), lambda k, x: (1.0, 2.0), (0.0,), np.zeros((2, 1)), m=1)
    assert two.error == "controller returned 2 values at step 0, expected 1"
