"""An explicit (R, Q) in QuantEcon's two forms: against value iteration written here, QuantEcon, refusals."""

from __future__ import annotations

import jax
import numpy as np
import pytest
import scipy.sparse as sp

from gpi_jax import ExplicitMDP, SolverSettings, solve_mdp

TIGHT = SolverSettings(tol=1e-9, max_iter=20_000, eval_sweeps=0)


def _random_mdp(seed=0, S=7, A=3, infeasible=3):
    """Rewards ``R [S, A]`` with ``infeasible`` pairs at ``-inf`` (never a whole state), sparse rows of ``Q``."""
    rng = np.random.default_rng(seed)
    R = rng.normal(size=(S, A))
    Q = rng.random((S, A, S)) * (rng.random((S, A, S)) < 0.4)
    Q[..., 0] += 0.05  # no empty row
    Q /= Q.sum(-1, keepdims=True)
    for s, a in zip(rng.choice(S, infeasible, replace=False), rng.integers(1, A, infeasible), strict=True):
        R[s, a] = -np.inf
    return R, Q


def _brute_force(R, Q, gamma):
    """Value iteration on the dense arrays to 1e-13 (rewards maximised), and its Q-values."""
    V = np.zeros(R.shape[0])
    for _ in range(100_000):
        q = np.where(np.isinf(R), -np.inf, R + gamma * Q @ V)
        Vn = q.max(-1)
        if np.abs(Vn - V).max() < 1e-13:
            return Vn, q
        V = Vn
    raise AssertionError("brute force did not converge")


@pytest.mark.parametrize("kw", [dict(eval_sweeps=0), dict(eval_sweeps=5), dict(policy_iteration=True)],
                         ids=["vi", "mpi", "pi"])
def test_the_product_form_equals_brute_force(kw):
    R, Q = _random_mdp()
    want, q = _brute_force(R, Q, 0.9)
    with jax.enable_x64(True):
        settings = SolverSettings(tol=1e-9, max_iter=20_000, **kw)
        got = solve_mdp(ExplicitMDP(R=R, Q=Q, gamma=0.9), settings, dtype="float64")
    assert got.converged and got.backup == "explicit/rows" and got.value.shape == (1, 7)
    np.testing.assert_allclose(got.value[0], want, atol=1e-7)
    pol = got.policy_index[0]
    assert np.all(np.isfinite(R[np.arange(7), pol])), "an infeasible action was chosen"
    np.testing.assert_allclose(q[np.arange(7), pol], q.max(-1), atol=1e-7)


def test_the_pair_form_with_a_sparse_q_gives_the_product_forms_table():
    R, Q = _random_mdp(seed=1)
    s, a = np.nonzero(np.isfinite(R))
    pairs = ExplicitMDP(R=R[s, a], Q=sp.csr_matrix(Q[s, a]), gamma=0.95, s_indices=s, a_indices=a)
    product = ExplicitMDP(R=R, Q=Q, gamma=0.95)
    assert pairs.n_successors == product.n_successors == int((Q[s, a] > 0).sum(-1).max())
    x, y = solve_mdp(pairs, TIGHT), solve_mdp(product, TIGHT)
    np.testing.assert_array_equal(x.value, y.value)
    np.testing.assert_array_equal(x.policy_index, y.policy_index)


def test_costs_are_minimised_when_asked():
    R, Q = _random_mdp(seed=2, infeasible=0)
    with jax.enable_x64(True):
        rewards = solve_mdp(ExplicitMDP(R=R, Q=Q, gamma=0.9), TIGHT, dtype="float64")
        costs = solve_mdp(ExplicitMDP(R=-R, Q=Q, gamma=0.9, maximize=False), TIGHT, dtype="float64")
    np.testing.assert_array_equal(costs.value, -rewards.value)
    np.testing.assert_array_equal(costs.policy_index, rewards.policy_index)


def test_quantecon_reads_the_same_mdp_and_finds_the_same_values():
    quantecon = pytest.importorskip("quantecon")
    R, Q = _random_mdp(seed=3, S=30, A=4, infeasible=6)
    with jax.enable_x64(True):
        ours = solve_mdp(ExplicitMDP(R=R, Q=Q, gamma=0.95), TIGHT, dtype="float64")
    theirs = quantecon.markov.DiscreteDP(R, Q, 0.95).solve(method="policy_iteration")
    np.testing.assert_allclose(ours.value[0], theirs.v, atol=1e-6)
    np.testing.assert_array_equal(ours.policy_index[0], theirs.sigma)


def _pair_kw():
    R, Q = _random_mdp(infeasible=0)
    s, a = np.repeat(np.arange(7), 3), np.tile(np.arange(3), 7)
    return dict(R=R.ravel(), Q=Q.reshape(21, 7), s_indices=s, a_indices=a)


@pytest.mark.parametrize("change, match", [
    (lambda kw: dict(kw, Q=kw["Q"] * 1.01), "sums to"),
    (lambda kw: dict(kw, Q=np.where(np.arange(7) == 0, -0.1, kw["Q"]) + np.where(np.arange(7) == 1, 0.1, 0)),
     "negative"),
    (lambda kw: dict(kw, R=np.where(np.arange(21) == 4, np.nan, kw["R"])), "not finite at pair 4"),
    (lambda kw: dict(kw, s_indices=kw["s_indices"][:-1]), "integer arrays of R's length"),
    (lambda kw: dict(kw, s_indices=kw["s_indices"] * 1.0), "integer arrays"),
    (lambda kw: dict(kw, a_indices=np.zeros(21, int)), "listed twice"),
    (lambda kw: dict(kw, s_indices=np.minimum(kw["s_indices"], 5)), "listed twice"),
    (lambda kw: dict(kw, s_indices=kw["s_indices"] + 1), r"s_indices must lie in \[0, 7\)"),
    (lambda kw: {k: kw[k] for k in ("R", "Q")}, "needs s_indices and a_indices"),
    (lambda kw: dict(kw, gamma=1.0), "gamma"),
    (lambda kw: dict(kw, Q=kw["Q"][:-1]), "one row per pair"),
])
def test_bad_explicit_mdps_are_refused(change, match):
    kw = change(_pair_kw())
    with pytest.raises(ValueError, match=match):
        ExplicitMDP(**{"gamma": 0.9, **kw})


def test_product_form_refusals():
    R, Q = _random_mdp(infeasible=0)
    with pytest.raises(ValueError, match=r"shape \(S, A, S\)"):
        ExplicitMDP(R=R, Q=Q[:, :, :-1], gamma=0.9)
    R[2] = -np.inf
    with pytest.raises(ValueError, match="state 2 has no feasible action"):
        ExplicitMDP(R=R, Q=Q, gamma=0.9)
    with pytest.raises(TypeError, match="maximize"):
        ExplicitMDP(R=np.ones((7, 3)), Q=Q, gamma=0.9, maximize="yes")


def test_an_explicit_mdp_has_no_matrix_free_path_nor_checkpoints(tmp_path):
    mdp = ExplicitMDP(R=np.ones((2, 1)), Q=np.full((2, 1, 2), 0.5), gamma=0.5)
    with pytest.raises(ValueError, match="stored path without checkpoints"):
        solve_mdp(mdp, path="matrix-free")
    with pytest.raises(ValueError, match="stored path without checkpoints"):
        solve_mdp(mdp, checkpoint=tmp_path / "c.h5")
    with pytest.raises(TypeError, match="GridMDP or an ExplicitMDP"):
        solve_mdp((np.ones(2), np.eye(2)))


def test_absurd_action_indices_are_refused_before_the_dense_layout_is_built():
    import tracemalloc

    Q = sp.csr_matrix(np.eye(2))
    tracemalloc.start()
    try:
        with pytest.raises(ValueError, match=r"a_indices reach 1000000000: the dense layout \[S, A\] = "
                                             r"\[2, 1000000001\] .*for 2 listed pairs; number each state's "
                                             r"actions 0, 1, ... \(then A = 1"):
            ExplicitMDP(R=np.ones(2), Q=Q, gamma=0.9, s_indices=np.array([0, 1]), a_indices=np.array([0, 10**9]))
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 2**20, f"{peak} bytes allocated before the refusal"


def test_large_action_indices_that_overflowed_the_duplicate_test_are_refused_for_their_layout():
    # s (max a + 1) + a wrapped in int64: (4, 0) and (0, 0) both gave 4 * 2^62 = 0, "listed twice"
    s, a = np.array([0, 1, 2, 3, 4, 0]), np.array([0, 0, 0, 0, 0, 2**62 - 1])
    with pytest.raises(ValueError, match="number each state's actions"):
        ExplicitMDP(R=np.ones(6), Q=sp.csr_matrix(np.eye(5)[s]), gamma=0.9, s_indices=s, a_indices=a)


def test_sparse_but_plausible_action_indices_are_solved_as_their_compact_numbering():
    R, Q = _random_mdp(seed=4, infeasible=0)
    s, a = np.repeat(np.arange(7), 3), np.tile(np.arange(3), 7)
    labels = np.array([0, 400, 999])  # A = 1000 with 3 actions used: the dense layout is 7000 slots, it fits
    sparse_ = ExplicitMDP(R=R.ravel(), Q=Q.reshape(21, 7), gamma=0.9, s_indices=s, a_indices=labels[a])
    compact = ExplicitMDP(R=R.ravel(), Q=Q.reshape(21, 7), gamma=0.9, s_indices=s, a_indices=a)
    assert sparse_.n_controls == 1000
    x, y = solve_mdp(sparse_, TIGHT), solve_mdp(compact, TIGHT)
    np.testing.assert_array_equal(x.value, y.value)
    np.testing.assert_array_equal(x.policy_index, labels[y.policy_index])


class _NoDenseNumpy:
    """numpy, but for the dense allocations of ``stored_model``, which fail the test."""

    def __getattr__(self, name):
        return getattr(np, name)

    def zeros(self, shape, *args, **kwargs):
        raise AssertionError(f"np.zeros{shape} allocated before the memory check")

    full = zeros


def test_a_dense_layout_beyond_the_memory_available_is_refused_before_allocating(monkeypatch):
    from gpi_jax.dp import explicit_mdp, memory

    R, Q = _random_mdp(infeasible=0)
    mdp = ExplicitMDP(R=R, Q=Q, gamma=0.9)
    one = mdp.model_bytes(4)
    assert one == mdp.n_successors * 7 * 3 * 8 + 7 * 3 * 4 + 7 * 4
    monkeypatch.setattr(memory, "available_bytes", lambda: one)  # one copy fits, the build's two do not
    monkeypatch.setattr(explicit_mdp, "np", _NoDenseNumpy())
    with pytest.raises(ValueError, match=r"the dense entries \[S, A, K\] = \[7, 3, \d+\] take .* GiB \(2 copies, "
                                         r"4-byte floats\), more than the"):
        mdp.stored_model()
    monkeypatch.setattr(memory, "available_bytes", lambda: one - 1)
    with pytest.raises(ValueError, match=r"\(1 copy, 4-byte floats\), more than the"):
        ExplicitMDP(R=R, Q=Q, gamma=0.9)


def test_rewards_that_overflow_float32_once_discounted_are_refused():
    R, Q = _random_mdp(infeasible=0)
    R[3, 1] = 1e38  # finite in float64 and in float32; its value 1e39 is not
    with pytest.raises(ValueError, match=r"R reaches \|R\| = 1e\+38: .*beyond float32's largest"):
        ExplicitMDP(R=R, Q=Q, gamma=0.9).stored_model()
    with jax.enable_x64(True):
        assert np.isfinite(ExplicitMDP(R=R, Q=Q, gamma=0.9).stored_model(np.float64).cost[:, :7]).all()


@pytest.mark.parametrize("change, error, match", [
    (lambda kw: dict(kw, R=kw["R"] + 1j), TypeError, "R must be real numbers, got complex"),
    (lambda kw: dict(kw, Q=kw["Q"] + 0.5j), TypeError, "Q must be real numbers, got complex"),
    (lambda kw: dict(kw, Q=sp.csr_matrix(kw["Q"] + 0.5j)), TypeError, "Q must hold real probabilities"),
    (lambda kw: dict(kw, R=kw["R"] > 0.5), TypeError, "got boolean"),
    (lambda kw: dict(kw, R=kw["R"].astype(str)), TypeError, "got string"),
    (lambda kw: dict(kw, Q=kw["Q"].reshape(21, 7, 1)), ValueError, r"Q must be \[L, S\]"),
    (lambda kw: dict(kw, gamma="0.9"), TypeError, "gamma must be a real number"),
    (lambda kw: dict(kw, gamma=True, horizon=2), TypeError, "gamma must be a real number"),
    (lambda kw: dict(kw, horizon=2, terminal=np.zeros(7) + 1j), TypeError, "terminal must be real"),
])
def test_values_a_cast_would_bend_are_refused(change, error, match):
    with pytest.raises(error, match=match):
        ExplicitMDP(**{"gamma": 0.9, **change(_pair_kw())})


@pytest.mark.parametrize("maximize, wrong", [(True, np.inf), (False, -np.inf)])
def test_an_infinity_of_the_wrong_sign_is_refused_not_dropped_as_infeasible(maximize, wrong):
    R, Q = _random_mdp(infeasible=0)
    R[3, 1] = wrong
    with pytest.raises(ValueError, match=r"R\[3, 1\] is .*inf: an infeasible action is marked by"):
        ExplicitMDP(R=R, Q=Q, gamma=0.9, maximize=maximize)
    R[3, 1] = -wrong  # the mark of an infeasible action in this sense: dropped
    assert ExplicitMDP(R=R, Q=Q, gamma=0.9, maximize=maximize).n_states == 7


def test_a_sparse_q_with_a_product_form_r_is_refused_with_the_form_it_needs():
    R, Q = _random_mdp(infeasible=0)
    with pytest.raises(ValueError, match="a sparse Q"):
        ExplicitMDP(R=R, Q=sp.csr_matrix(Q.reshape(21, 7)), gamma=0.9)


def test_a_missing_state_among_very_many_is_named_without_an_array_of_every_state():
    Q = sp.csr_matrix(([1.0], ([0], [0])), shape=(1, 10**10))
    with pytest.raises(ValueError, match="state 1 has no feasible action"):
        ExplicitMDP(R=np.ones(1), Q=Q, s_indices=[0], a_indices=[0], gamma=0.9)


def test_a_numpy_bool_maximize_is_a_bool():
    R, Q = _random_mdp(infeasible=0)
    assert ExplicitMDP(R=R, Q=Q, gamma=0.9, maximize=np.bool_(False)).maximize is False


def test_a_boolean_transition_matrix_is_a_deterministic_one():
    R, _ = _random_mdp(infeasible=0)
    Q = np.zeros((7, 3, 7), dtype=bool)
    Q[np.arange(7), :, (np.arange(7) + 1) % 7] = True  # every action moves one state on
    settings = SolverSettings(tol=1e-6, max_iter=10**4)
    got = solve_mdp(ExplicitMDP(R=R, Q=Q, gamma=0.9), settings).value
    want = solve_mdp(ExplicitMDP(R=R, Q=Q.astype(float), gamma=0.9), settings).value
    np.testing.assert_array_equal(got, want)
