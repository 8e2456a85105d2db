"""A prepared MDP: built once on the device, solved again at another gamma, tol or method without a rebuild."""

from __future__ import annotations

import jax
import numpy as np
import pytest
import scipy.sparse as sp

from gpi_jax import ExplicitMDP, GridMDP, PreparedMDP, SolverSettings, prepare, solve_mdp
from gpi_jax.dp import explicit_mdp, grid_mdp


def _pairs(seed=0, S=9, A=3, drop=4):
    """A pair-form MDP whose rows hold 1..S entries, listed out of order, with ``drop`` pairs unlisted."""
    rng = np.random.default_rng(seed)
    s, a = np.repeat(np.arange(S), A), np.tile(np.arange(A), S)
    keep = np.ones(S * A, bool)
    keep[rng.choice(np.flatnonzero(a > 0), drop, replace=False)] = False
    s, a = s[keep], a[keep]
    Q = rng.random((s.size, S)) * (rng.random((s.size, S)) < 0.3)
    Q[np.arange(s.size), rng.integers(0, S, s.size)] += 0.1
    Q /= Q.sum(-1, keepdims=True)
    order = rng.permutation(s.size)
    return rng.normal(size=s.size)[order], sp.csr_matrix(Q[order]), s[order], a[order]


def _dense_reference(R, Q, s, a, S, A):
    """``(R [S, A] with -inf unlisted, P [S, A, S])`` written out by hand."""
    Rd, P = np.full((S, A), -np.inf), np.zeros((S, A, S))
    Rd[s, a] = R
    P[s, a] = Q.toarray()
    return Rd, P


@pytest.mark.parametrize("seed", [0, 1])
def test_the_compiled_build_places_every_entry_where_the_dense_form_has_it(seed):
    R, Q, s, a = _pairs(seed)
    mdp = ExplicitMDP(R=R, Q=Q, gamma=0.9, s_indices=s, a_indices=a)
    assert not mdp._regular  # out of order, ragged: the scatter, not the reshape
    m = mdp.stored_model()
    S, A = mdp.n_states, mdp.n_controls
    succ, prob, cost = (np.asarray(x[0, :S]) for x in (m.succ, m.prob, m.cost))  # [S, A, K], [S, A]
    assert m.succ.shape == (1, S, A, mdp.n_successors)  # one row per state, none padded
    Rd, P = _dense_reference(R, Q, s, a, S, A)
    rebuilt = np.zeros((S, A, S))
    np.add.at(rebuilt, (np.arange(S)[:, None, None], np.arange(A)[None, :, None], succ), prob)
    np.testing.assert_allclose(rebuilt, P, atol=1e-7)
    np.testing.assert_array_equal(np.isinf(cost), np.isinf(Rd))
    np.testing.assert_allclose(cost[np.isfinite(Rd)], -Rd[np.isfinite(Rd)], rtol=1e-6)


def test_pairs_in_order_with_equal_rows_are_reshaped_and_equal_the_scatter():
    rng = np.random.default_rng(3)
    S, A, K = 11, 2, 4
    succ = rng.integers(0, S, (S * A, K))
    prob = rng.random((S * A, K))
    prob /= prob.sum(-1, keepdims=True)
    Q = sp.csr_matrix((prob.ravel(), succ.ravel(), np.arange(0, S * A * K + 1, K)), shape=(S * A, S))
    s, a = np.repeat(np.arange(S), A), np.tile(np.arange(A), S)
    R = rng.random(S * A)
    mdp = ExplicitMDP(R=R, Q=Q, gamma=0.9, s_indices=s, a_indices=a)
    assert mdp._regular
    m = mdp.stored_model()
    np.testing.assert_array_equal(np.asarray(m.succ[0, :S]).reshape(-1, K), succ)
    scattered = explicit_mdp._scatter(jax.numpy.asarray(Q.data, np.float32), jax.numpy.asarray(Q.indices),
                                      jax.numpy.asarray(Q.indptr, np.int32), jax.numpy.asarray(s, np.int32),
                                      jax.numpy.asarray(a, np.int32), jax.numpy.asarray(-R, np.float32),
                                      S=m.succ.shape[1], A=A, K=K)
    for got, want in zip(scattered, (m.succ, m.prob, m.cost), strict=True):
        np.testing.assert_array_equal(np.asarray(got), np.asarray(want))


def test_a_second_solve_builds_nothing_and_another_gamma_equals_a_fresh_solve():
    R, Q, s, a = _pairs(2)
    with jax.enable_x64(True):
        mdp = ExplicitMDP(R=R, Q=Q, gamma=0.9, s_indices=s, a_indices=a)
        prepared = prepare(mdp, dtype="float64")
        assert isinstance(prepared, PreparedMDP) and prepared.build_seconds > 0 and prepared.nbytes > 0
        settings = SolverSettings(tol=1e-10)
        first, again = (solve_mdp(prepared, settings) for _ in range(2))
        assert first.build_seconds == again.build_seconds == 0.0
        np.testing.assert_array_equal(first.value, again.value)
        other = solve_mdp(prepared, settings, gamma=0.7)
        fresh = solve_mdp(ExplicitMDP(R=R, Q=Q, gamma=0.7, s_indices=s, a_indices=a), settings, dtype="float64")
        assert fresh.build_seconds > 0 and other.record["gamma"] == 0.7
        np.testing.assert_allclose(other.value, fresh.value, atol=1e-9)
        assert not np.allclose(other.value, first.value, atol=1e-3)
        pi = solve_mdp(prepared, SolverSettings(tol=1e-10, policy_iteration=True))
        np.testing.assert_allclose(pi.value, first.value, atol=1e-8)


def test_a_prepared_grid_mdp_solves_as_the_raw_one_on_both_paths():
    mdp = GridMDP(step=lambda k, x, u, xp: x + 0.3 * u, cost=lambda k, x, u, xp: x[..., 0] ** 2 + 0.1 * u[..., 0] ** 2,
                  axes=(np.linspace(-1, 1, 15),), controls=np.array([[-1.0], [0.0], [1.0]]), sigma=(0.1,), gamma=0.9)
    for path in ("stored", "matrix-free"):
        raw = solve_mdp(mdp, SolverSettings(tol=1e-5), path=path)
        prepared = prepare(mdp, path=path)
        np.testing.assert_array_equal(solve_mdp(prepared, SolverSettings(tol=1e-5)).value, raw.value)
    assert grid_mdp.StoredModel  # the grid path keeps its entry-major layout (bit-equal paths)


def test_a_prepared_mdp_refuses_another_path_or_dtype_and_bad_gamma():
    mdp = ExplicitMDP(R=np.ones((2, 1)), Q=np.full((2, 1, 2), 0.5), gamma=0.5)
    prepared = prepare(mdp)
    with pytest.raises(ValueError, match="its own path and dtype"):
        solve_mdp(prepared, dtype="float64")
    with pytest.raises(ValueError, match=r"gamma must lie in \(0, 1\), got 1.0"):
        solve_mdp(prepared, gamma=1.0)
    with pytest.raises(ValueError, match="dtype must be 'float32' or 'float64'"):
        prepare(mdp, dtype="float16")
    with pytest.raises(TypeError, match="GridMDP or an ExplicitMDP"):
        prepare("not an mdp")


def test_a_table_of_a_solve_at_another_gamma_is_refused_unless_the_mdp_says_so(tmp_path):
    import dataclasses

    from gpi_jax import load_mdp_table, save_mdp_table

    mdp = GridMDP(step=lambda k, x, u, xp: x + 0.3 * u, cost=lambda k, x, u, xp: x[..., 0] ** 2,
                  axes=(np.linspace(-1, 1, 9),), controls=np.array([[-1.0], [1.0]]), sigma=(0.1,), gamma=0.9)
    res = solve_mdp(prepare(mdp), SolverSettings(tol=1e-4), gamma=0.6)
    with pytest.raises(ValueError, match=r"solved at gamma=0.6, the MDP's is 0.9"):
        save_mdp_table(tmp_path / "t.h5", mdp, res)
    save_mdp_table(tmp_path / "t.h5", dataclasses.replace(mdp, gamma=0.6), res)
    assert load_mdp_table(tmp_path / "t.h5").records["mdp"]["gamma"] == 0.6
