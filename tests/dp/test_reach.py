"""Reach-avoid probabilities: closed forms, brute force, a policy's own probability, Monte Carlo, refusals."""

from __future__ import annotations

import jax
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gpi_jax import ExplicitMDP, GridMDP, ReachPolicy, policy_probability, reach_avoid
from gpi_jax.control.probability import wilson

GOAL = 20


def _walk(p: float, n: int = GOAL):
    """A 1-D random walk on ``0 .. n`` (up with probability ``p``), both ends absorbing: one action."""
    S = n + 1
    Q = np.zeros((S, 1, S))
    for s in range(S):
        if s in (0, n):
            Q[s, 0, s] = 1
        else:
            Q[s, 0, s + 1], Q[s, 0, s - 1] = p, 1 - p
    return ExplicitMDP(np.zeros((S, 1)), Q, 0.9)


def _ruin(p: float, n: int = GOAL):
    """Gambler's ruin: the probability of reaching ``n`` before 0 from each ``i``."""
    i = np.arange(n + 1)
    if p == 0.5:
        return i / n
    q = (1 - p) / p
    return (1 - q**i) / (1 - q**n)


def _target(k, x, xp):
    return x == GOAL


def _ruined(k, x, xp):
    return x == 0


@pytest.mark.parametrize("p", [0.45, 0.5, 0.6])
def test_the_unbounded_walk_reaches_its_goal_with_the_gamblers_ruin_probability(p):
    with jax.enable_x64(True):
        r = reach_avoid(_walk(p), target=_target, avoid=_ruined, horizon=None, dtype="float64", tol=1e-13,
                        max_stages=200_000)
    assert r.converged and r.probability.shape == (1, GOAL + 1)
    assert np.abs(r.probability[0] - _ruin(p)).max() < 1e-6


def test_a_finite_horizon_walk_matches_its_probability_written_here():
    p, H = 0.45, 25
    with jax.enable_x64(True):
        r = reach_avoid(_walk(p), target=_target, avoid=_ruined, horizon=H, dtype="float64")
    P = (np.arange(GOAL + 1) == GOAL).astype(float)
    rows = [P]
    for _ in range(H):
        P = np.concatenate([[0.0], p * P[2:] + (1 - p) * P[:-2], [1.0]])
        rows.insert(0, P)
    np.testing.assert_allclose(r.probability, np.stack(rows), atol=1e-14)
    assert r.probability[0, 10] < r.probability[-2, 19] and r.residual == 0.0 and r.error_bound < 1e-12


def _choice_walk():
    """Two actions: a fair walk, or a bolder one (up 2 with 0.45, down 1 with 0.55), absorbing ends."""
    n = GOAL
    S = n + 1
    Q = np.zeros((S, 2, S))
    for s in range(S):
        if s in (0, n):
            Q[s, :, s] = 1
            continue
        Q[s, 0, s + 1], Q[s, 0, s - 1] = 0.5, 0.5
        Q[s, 1, min(s + 2, n)], Q[s, 1, s - 1] = 0.45, 0.55
    return ExplicitMDP(np.zeros((S, 2)), Q, 0.9)


def test_the_best_policy_beats_every_fixed_one_and_its_own_evaluation_agrees():
    mdp, H = _choice_walk(), 30
    with jax.enable_x64(True):
        best = reach_avoid(mdp, target=_target, avoid=_ruined, horizon=H, dtype="float64")
        own = policy_probability(mdp, best.policy_index, target=_target, avoid=_ruined, horizon=H, dtype="float64")
        for a in (0, 1):
            fixed = policy_probability(mdp, np.full((H, GOAL + 1), a), target=_target, avoid=_ruined, horizon=H,
                                       dtype="float64")
            assert np.all(fixed.probability <= best.probability + 1e-12)
    np.testing.assert_allclose(own.probability, best.probability, atol=1e-14)
    assert best.probability[0, 10] > 0.5  # the bold walk pays near the goal


def _double_integrator(n: int = 61, quad_nodes: int = 5):
    dt = 0.2

    def step(k, x, u, xp):
        return xp.stack([x[..., 0] + dt * x[..., 1], x[..., 1] + dt * u[..., 0]], -1)

    return GridMDP(step=step, cost=lambda k, x, u, xp: xp.zeros(x.shape[:-1]),
                   axes=[np.linspace(-2, 2, n), np.linspace(-2, 2, n)], controls=np.linspace(-1, 1, 5),
                   sigma=[0.0, 0.15], gamma=0.9, quad_nodes=quad_nodes)


def _box(k, x, xp):
    return (abs(x[..., 0]) <= 0.3) & (abs(x[..., 1]) <= 0.3)


def _wall(k, x, xp):
    return (x[..., 0] <= -1.2) | (abs(x[..., 0]) >= 2) | (abs(x[..., 1]) >= 2)


@pytest.mark.slow
def test_the_double_integrators_probability_lies_in_the_simulated_interval_of_its_own_policy():
    import scipy.interpolate as si

    mdp, H = _double_integrator(161, 9), 30
    r = reach_avoid(mdp, target=_box, avoid=_wall, horizon=H)
    policy = ReachPolicy(mdp, r, target=_box, avoid=_wall)
    at = si.RegularGridInterpolator(mdp.axes, r.probability[0])
    for x0 in [(-1.1, -0.3), (-0.8, -0.8), (0.0, 1.5), (-0.6, -1.2)]:  # two near the wall
        est = policy_probability(mdp, policy, target=_box, avoid=_wall, horizon=H, x0=np.array(x0),
                                 seeds=range(2000))
        dp = float(np.ravel(at(np.array(x0)))[0])
        assert est.low - 1e-6 <= dp <= est.high + 1e-6, (x0, dp, est)


def test_the_reach_policy_is_the_tables_on_the_nodes():
    from gpi_jax.dp.grid_mdp import node_states

    mdp = _double_integrator(21, 3)
    r = reach_avoid(mdp, target=_box, avoid=_wall, horizon=8)
    policy = ReachPolicy(mdp, r, target=_box, avoid=_wall)
    x = node_states(mdp)
    for k in (0, 7):
        q = np.stack([np.asarray(policy.q_values(k, xi)) for xi in x])  # [S, A]
        chosen = q[np.arange(len(x)), r.policy_index[k].reshape(-1)]
        np.testing.assert_allclose(chosen, q.max(1), atol=1e-5)  # the table's control is a maximiser
        np.testing.assert_allclose(q.max(1), r.value[k].reshape(-1), atol=1e-5)  # and Q's max the value


def test_set_membership_is_tested_at_the_points_so_the_grid_does_not_move_it():
    import math

    def one_step(n, q):
        mdp = GridMDP(step=lambda k, x, u, xp: x + 0 * u, cost=lambda k, x, u, xp: xp.zeros(x.shape[:-1]),
                      axes=[np.linspace(-4, 4, n)], controls=[0.0], sigma=[1.0], gamma=0.9, quad_nodes=q)
        with jax.enable_x64(True):
            r = reach_avoid(mdp, target=lambda k, x, xp: x[..., 0] >= 0.5, horizon=1, dtype="float64")
        return r.probability[0][n // 2]  # from x = 0

    z, w = np.polynomial.hermite_e.hermegauss(9)
    assert one_step(11, 9) == pytest.approx(w[z >= 0.5].sum() / w.sum(), abs=1e-12)  # the rule's own answer
    assert one_step(11, 9) == pytest.approx(one_step(81, 9), abs=1e-12)  # wherever the nodes lie
    exact = 0.5 * math.erfc(0.5 / math.sqrt(2))
    assert abs(one_step(11, 20) - exact) < abs(one_step(11, 3) - exact)  # more points, nearer the Gaussian


def test_the_double_integrators_grid_reaches_more_from_nearer_the_box_and_never_leaves_0_1():
    mdp = _double_integrator(31, 3)
    r = reach_avoid(mdp, target=_box, avoid=_wall, horizon=15)
    P = r.probability
    assert P.shape == (16, 31, 31) and P.min() >= 0 and P.max() <= 1
    assert np.all(np.diff(P, axis=0) <= 1e-6)  # more stages left, never less probability
    x = np.linspace(-2, 2, 31)
    inside = (abs(x)[:, None] <= 0.3) & (abs(x)[None] <= 0.3)
    assert np.all(P[:, inside] == 1) and np.all(P[:, x <= -1.2] == 0)


def test_reach_refuses_sets_that_are_not_sets_and_policies_of_the_wrong_shape():
    mdp = _walk(0.5)
    with pytest.raises(ValueError, match="booleans"):
        reach_avoid(mdp, target=lambda k, x, xp: x * 0.5, horizon=3)
    with pytest.raises(TypeError, match="target"):
        reach_avoid(mdp, target="goal", horizon=3)
    with pytest.raises(TypeError, match="target"):
        reach_avoid(mdp, target=None, horizon=3)
    with pytest.raises(ValueError, match="stored"):
        reach_avoid(_double_integrator(5, 1), target=_box, horizon=2, path="matrix-free")
    with pytest.raises(ValueError, match="x64"):
        reach_avoid(_double_integrator(5, 1), target=_box, horizon=2, dtype="float64")
    with pytest.raises(ValueError, match="horizon"):
        reach_avoid(mdp, target=_target, horizon=0)
    with pytest.raises(ValueError, match="shape"):
        policy_probability(mdp, np.zeros((2, GOAL + 1), int), target=_target, horizon=3)
    with pytest.raises(ValueError, match=r"\[0, 1\)"):
        policy_probability(mdp, np.ones((3, GOAL + 1), int), target=_target, horizon=3)
    with pytest.raises(ValueError, match="x0 and seeds"):
        policy_probability(mdp, lambda k, x: 0, target=_target, horizon=3)


@settings(max_examples=40, deadline=None)
@given(st.integers(1, 400), st.integers(0, 400))
def test_wilsons_interval_holds_its_estimate_inside_0_1(runs, k):
    k = min(k, runs)
    e = wilson(k, runs)
    assert 0.0 <= e.low <= e.probability <= e.high <= 1.0
    assert e.high - e.low <= 2 * 1.96 / np.sqrt(runs) + 1e-12


def test_a_target_that_fails_is_named():
    def broken(k, x, xp):
        raise ZeroDivisionError("no")

    with pytest.raises(ValueError, match=r"target\(k=0, x, xp\) failed .*ZeroDivisionError: no"):
        reach_avoid(_walk(0.5), target=broken, horizon=3)
