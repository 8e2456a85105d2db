"""Inexact policy iteration (Krylov evaluations) against exact policy iteration written here; the loose-bound
warning."""

from __future__ import annotations

import warnings

import jax
import numpy as np
import pytest
from jax.scipy.sparse.linalg import gmres

from gpi_jax import KRYLOV, RESIDUAL, SPAN, ExplicitMDP, GridMDP, Krylov, SolverSettings, solve_mdp


def _howard(R, Q, gamma):
    """Exact policy iteration on dense ``R [S, A]``, ``Q [S, A, S]`` (rewards): ``V*``."""
    S = R.shape[0]
    sigma = np.zeros(S, int)
    while True:
        P, r = Q[np.arange(S), sigma], R[np.arange(S), sigma]
        V = np.linalg.solve(np.eye(S) - gamma * P, r)
        new = (R + gamma * Q @ V).argmax(-1)
        if np.array_equal(new, sigma):
            return V
        sigma = new


def _random(seed, S=60, A=4):
    rng = np.random.default_rng(seed)
    R = rng.normal(size=(S, A))
    Q = rng.random((S, A, S)) ** 6
    Q /= Q.sum(-1, keepdims=True)
    return R, Q


@pytest.mark.parametrize("gamma", [0.9, 0.999])
@pytest.mark.parametrize("rule", [RESIDUAL, SPAN], ids=["residual", "span"])
@pytest.mark.parametrize("krylov", [KRYLOV, Krylov(solver=gmres, forcing=0.3)], ids=["bicgstab", "gmres"])
def test_inexact_policy_iteration_lands_within_its_bound_of_v_star(gamma, rule, krylov):
    R, Q = _random(3)
    with jax.enable_x64(True):
        r = solve_mdp(ExplicitMDP(R, Q, gamma), SolverSettings(tol=1e-8, krylov=krylov, stopping=rule),
                      dtype="float64")
    err = np.abs(r.value[0] - _howard(R, Q, gamma)).max()
    assert r.converged and err <= r.error_bound
    assert r.iterations < 20 and r.method.startswith("inexact_pi(")


def test_inexact_policy_iteration_on_a_periodic_grid_mdp_agrees_with_value_iteration():
    mdp = GridMDP(step=lambda k, x, u, xp: x + 0.1 * u * (1 + k), cost=lambda k, x, u, xp: x[..., 0] ** 2 + 0.1 * k,
                  axes=[np.linspace(-1, 1, 21)], controls=np.linspace(-1, 1, 3), sigma=[0.05], gamma=0.99, steps=3)
    with jax.enable_x64(True):
        a = solve_mdp(mdp, SolverSettings(tol=1e-9, krylov=KRYLOV, stopping=RESIDUAL), dtype="float64")
        b = solve_mdp(mdp, SolverSettings(tol=1e-9, eval_sweeps=0, max_iter=100_000, stopping=RESIDUAL),
                      dtype="float64")
    assert a.converged and b.converged
    assert np.abs(a.value - b.value).max() <= a.error_bound + b.error_bound
    assert a.iterations < b.iterations / 10


def test_krylov_settings_refuse_bad_values():
    with pytest.raises(ValueError, match="forcing"):
        Krylov(forcing=1.5)
    with pytest.raises(TypeError, match="solver"):
        Krylov(solver="gmres")
    with pytest.raises(ValueError, match="max_iter"):
        Krylov(max_iter=0)
    with pytest.raises(TypeError, match="krylov"):
        SolverSettings(krylov="bicgstab")


def test_a_converged_solve_whose_bound_dwarfs_the_value_warns_what_to_do():
    R, Q = _random(4, S=20, A=2)
    mdp = ExplicitMDP(R, Q, 0.999)
    with pytest.warns(RuntimeWarning, match="lower tol"):
        r = solve_mdp(mdp, SolverSettings(tol=0.5, stopping=RESIDUAL, eval_sweeps=0))
    assert r.converged and r.error_bound > 0.1 * np.ptp(r.value)
    with warnings.catch_warnings(), jax.enable_x64(True):
        warnings.simplefilter("error")
        solve_mdp(mdp, SolverSettings(tol=1e-6, krylov=KRYLOV), dtype="float64")
