"""The tracking table policy's collision probability: against a dense first-hit probability written here,
its invariants, and the windows' prediction the compare CLI prints."""

from __future__ import annotations

import types

import numpy as np
import pytest

from gpi_jax import RESIDUAL, Grid, Problem, SolverSettings, build_model, solve_model
from gpi_jax.control.collisions import collision_windows
from gpi_jax.dp.collision import collision_probability


@pytest.fixture(scope="module")
def ring():
    angle = 2 * np.pi * np.arange(8) / 8
    track = np.stack([0.6 * np.cos(angle), 0.6 * np.sin(angle), angle + np.pi / 2], axis=-1)
    p = Problem(track=track, obstacles=((0.0, 0.0, 0.3),), sigma=(0.08, 0.08, 0.02))
    g = Grid.for_problem(p, nx=7, nth=8, nv=3, nw=3, theta_concentration=0.0)
    model = build_model(p, g)
    result = solve_model(model, SolverSettings(tol=1e-5, max_iter=5000, stopping=RESIDUAL), progress=False)
    return p, g, model, result


def test_the_collision_probability_is_the_dense_first_hit_probability_of_the_same_law(tiny_model, tiny_grid,
                                                                                       tiny_brute):
    result = solve_model(tiny_model, progress=False)
    H = 6
    C = collision_probability(tiny_model, result.policy_index, H)
    P, occ = tiny_brute["P"], tiny_brute["occ"]  # [S A, S], [T, X, Y]
    S, A = tiny_grid.n_states, tiny_grid.n_controls
    hit = np.broadcast_to(occ[..., None], tiny_grid.shape).reshape(-1).astype(float)
    rows = P[np.arange(S) * A + result.policy_index.reshape(-1)]  # [S, S]: the policy's law, every step at once
    c = np.zeros(S)
    for _ in range(H):
        c = rows @ (hit + (1 - hit) * c)
    np.testing.assert_allclose(C.reshape(-1), c, atol=2e-5)
    assert c.max() > 0.05  # the obstacle is within reach


def test_the_probability_grows_with_the_horizon_and_stays_a_probability(ring):
    _, _, model, result = ring
    short, long = (collision_probability(model, result.policy_index, h) for h in (2, 8))
    assert short.shape == result.policy_index.shape
    assert 0 <= short.min() and long.max() <= 1
    assert np.all(long >= short - 1e-6)
    with pytest.raises(ValueError, match="horizon"):
        collision_probability(model, result.policy_index, 0)
    with pytest.raises(ValueError, match="shape"):
        collision_probability(model, result.policy_index[:1], 3)


def test_windows_predict_the_sum_of_their_probabilities(ring):
    p, g, _, result = ring
    T = result.policy_index.shape[0]
    table = types.SimpleNamespace(collision_probability=np.full(result.policy_index.shape, 0.25, np.float32),
                                  solver={"probability_horizon": 4}, state_axes=g.axes()[1:])
    states = np.zeros((5, 2 * T + 1, 3))
    states[..., 0] = 5.0  # far outside the map: every step collides
    out = collision_windows(p, table, states)
    windows = 5 * (2 * T // 4)
    assert out["collision_windows"] == windows and out["observed_collision_windows"] == windows
    assert out["predicted_collision_windows"] == pytest.approx(0.25 * windows)
    half = 1.96 * np.sqrt(windows * 0.25 * 0.75)
    assert out["predicted_hi"] == pytest.approx(0.25 * windows + half)
    table.collision_probability = None
    assert collision_windows(p, table, states) is None
