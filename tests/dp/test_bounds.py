"""The error bound is honest in the dtype the solve ran in: the true error is within it on every state.

References are float64 value iterations written here, run to a change of 1e-13 (an error under 1e-12
for these discounts), against pymdptoolbox's forest MDPs and random 20-state MDPs.
"""

from __future__ import annotations

import jax
import mdptoolbox.example
import numpy as np
import pytest

from gpi_jax import RESIDUAL, ExplicitMDP, SolverSettings, solve_mdp


def _reference(R, Q, gamma):
    """``V*`` of the reward MDP ``(R [S, A], Q [S, A, S])`` by float64 value iteration."""
    v = np.zeros(R.shape[0])
    while True:
        new = (R + gamma * Q @ v).max(1)
        if np.abs(new - v).max() < 1e-13 * (1 - gamma):
            return new
        v = new


def _forest(S):
    P, R = mdptoolbox.example.forest(S=S)  # P [A, S, S], R [S, A]
    return R, np.transpose(P, (1, 0, 2)), 0.96


def _random(seed, S=20, A=3):
    rng = np.random.default_rng(seed)
    Q = rng.random((S, A, S)) * (rng.random((S, A, S)) < 0.3)
    Q[..., 0] += 1e-3  # no empty row
    Q /= Q.sum(-1, keepdims=True)
    return rng.normal(0, 10, (S, A)), Q, float(rng.uniform(0.5, 0.99))


CASES = {"forest 3": lambda: _forest(3), "forest 1000": lambda: _forest(1000),
         **{f"random {s}": (lambda s=s: _random(s)) for s in range(4)}}


@pytest.mark.parametrize("dtype", ["float32", "float64"])
@pytest.mark.parametrize("case", sorted(CASES))
@pytest.mark.parametrize("settings", [SolverSettings(tol=1e-3), SolverSettings(tol=1e-6, eval_sweeps=0),
                                      SolverSettings(tol=1e-3, stopping=RESIDUAL),
                                      SolverSettings(tol=1e-6, eval_sweeps=0, stopping=RESIDUAL)],
                         ids=["mpi 1e-3 span", "vi 1e-6 span", "mpi 1e-3 residual", "vi 1e-6 residual"])
def test_the_true_error_is_within_the_bound_on_every_state(case, dtype, settings):
    R, Q, gamma = CASES[case]()
    want = _reference(R, Q, gamma)
    with jax.enable_x64(dtype == "float64"):
        got = solve_mdp(ExplicitMDP(R=R, Q=Q, gamma=gamma), settings, dtype=dtype)
    err = np.abs(got.value[0].astype(np.float64) - want)
    assert got.error_bound > 0
    assert np.all(err <= got.error_bound), (err.max(), got.error_bound, got.residual)
