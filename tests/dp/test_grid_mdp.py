"""Any MDP on a grid: against brute-force value iteration written here, both paths, QuantEcon, refusals."""

from __future__ import annotations

import dataclasses
import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gpi_jax import GridMDP, SolverSettings, solve_mdp
from gpi_jax.dp.grid_mdp import _window as grid_mdp_window
from gpi_jax.dp.grid_mdp import node_states, stored_model
from gpi_jax.io.csr import to_sa_pairs

TIGHT = SolverSettings(tol=1e-7, max_iter=5000, eval_sweeps=0)


def _interp_row(p: float, nodes: np.ndarray, periodic: bool) -> dict[int, float]:
    """Linear interpolation weights of ``p`` on ``nodes`` (clamped, or wrapped with period n h)."""
    n = len(nodes)
    if periodic:
        h = nodes[1] - nodes[0]
        f = (p - nodes[0]) / h
        i = int(np.floor(f))
        t = f - i
        return {i % n: 1 - t, (i + 1) % n: t} if i % n != (i + 1) % n else {i % n: 1.0}
    p = min(max(p, nodes[0]), nodes[-1])
    i = min(int(np.searchsorted(nodes, p, side="right")) - 1, n - 2)
    t = (p - nodes[i]) / (nodes[i + 1] - nodes[i])
    return {i: 1 - t, i + 1: t}


def _brute_force(axes, periodic, step, cost, sigma, controls, gamma, q=3, free=None, lam=0.0, T=1):
    """Dense ``P [T, S, A, S]``, ``R [T, S, A]`` from explicit loops, then value iteration to 1e-11."""
    z, w = np.polynomial.hermite_e.hermegauss(q)
    w = w / w.sum()
    grid = list(itertools.product(*axes))
    S, A, N = len(grid), len(controls), len(axes)
    strides = np.cumprod((1,) + tuple(len(a) for a in axes[::-1]))[:-1][::-1]
    P, R = np.zeros((T, S, A, S)), np.zeros((T, S, A))
    for k, (s, x), (a, u) in itertools.product(range(T), enumerate(grid), enumerate(controls)):
        xa, ua = np.array(x), np.array(u)
        mean = np.asarray(step(k, xa, ua, np), float)
        R[k, s, a] = float(cost(k, xa, ua, np))
        noisy = [i for i in range(N) if sigma[i] > 0]
        for combo in itertools.product(range(q), repeat=len(noisy)):
            pos, wt = mean.copy(), 1.0
            for i, j in zip(noisy, combo, strict=True):
                pos[i] += sigma[i] * z[j]
                wt *= w[j]
            rows = [_interp_row(pos[i], np.asarray(axes[i]), periodic[i]) for i in range(N)]
            for corner in itertools.product(*(r.items() for r in rows)):
                flat = sum(int(strides[i]) * c[0] for i, c in enumerate(corner))
                P[k, s, a, flat] += wt * np.prod([c[1] for c in corner])
    occ = np.zeros((T, S)) if free is None else np.array([[0.0 if free(k, np.array(x), np) else 1.0 for x in grid]
                                                          for k in range(T)])
    V = np.zeros((T, S))
    for _ in range(20000):
        cont = lam * occ + gamma * V
        Q = R + np.stack([P[k] @ cont[(k + 1) % T] for k in range(T)])
        Vn = Q.min(-1)
        if np.abs(Vn - V).max() < 1e-11:
            break
        V = Vn
    return V, Q, P


def _assert_greedy_up_to_ties(policy, Q, tol=1e-9):
    """``policy [T, S]`` picks, at every state, a control whose brute-force ``Q [T, S, A]`` is within
    ``tol`` of the minimum: the brute force's own argmin, or one tied with it."""
    picked = np.take_along_axis(Q, policy[..., None], -1)[..., 0]
    assert np.all(picked <= Q.min(-1) + tol), "a greedy control is worse than the brute force's best"
    assert (policy == Q.argmin(-1)).mean() > 0.9  # ties are few: most states agree outright


def _one_d(**kw):
    nodes = np.linspace(-1.0, 1.0, 9)
    return dict(axes=[nodes], periodic=[False], step=lambda k, x, u, xp: 0.9 * x + 0.2 * u,
                cost=lambda k, x, u, xp: x[..., 0] ** 2 + 0.1 * u[..., 0] ** 2, sigma=(0.15,),
                controls=np.array([[-1.0], [0.0], [1.0]]), gamma=0.9, **kw)


def _wide_noise():
    return dict(_one_d(), sigma=(0.5,))


def _two_d_periodic(**kw):
    th = -np.pi + 2 * np.pi * np.arange(8) / 8
    v = np.linspace(-1.0, 1.0, 5)

    def step(k, x, u, xp):
        return xp.stack([x[..., 0] + 0.3 * x[..., 1], 0.8 * x[..., 1] + 0.3 * u[..., 0]], -1)

    def cost(k, x, u, xp):
        return (1 - xp.cos(x[..., 0])) + 0.2 * x[..., 1] ** 2 + 0.05 * u[..., 0] ** 2

    return dict(axes=[th, v], periodic=[True, False], step=step, cost=cost, sigma=(0.05, 0.1),
                controls=np.array([[-1.0], [0.0], [1.0]]), gamma=0.85, **kw)


def _mdp(spec):
    return GridMDP(step=spec["step"], cost=spec["cost"], axes=spec["axes"], controls=spec["controls"],
                   sigma=spec["sigma"], gamma=spec["gamma"], periodic=spec["periodic"],
                   steps=spec.get("T", 1), free=spec.get("free"), collision_cost=spec.get("lam", 0.0))


@pytest.mark.parametrize("make", [_one_d, _two_d_periodic, _wide_noise])
@pytest.mark.parametrize("path", ["stored", "matrix-free"])
def test_value_iteration_equals_brute_force(make, path):
    spec = make()
    want, Q, _ = _brute_force(spec["axes"], spec["periodic"], spec["step"], spec["cost"], spec["sigma"],
                                spec["controls"], spec["gamma"])
    with jax.enable_x64(True):
        got = solve_mdp(_mdp(spec), TIGHT, path=path, dtype="float64")
    assert got.converged and got.backup == f"grid/{path}"
    np.testing.assert_allclose(got.value.reshape(1, -1), want, atol=1e-6)
    _assert_greedy_up_to_ties(got.policy_index.reshape(1, -1), Q)
    # the span rule's bound, gamma r / (1 - gamma), plus float64 rounding, far below it here
    assert got.stopping == "span"
    g = spec["gamma"]
    assert g * got.residual / (1 - g) < got.error_bound <= g * got.residual / (1 - g) + 1e-10


def test_a_time_periodic_mdp_with_a_free_space_equals_brute_force():
    spec = _one_d(T=3, lam=5.0, free=lambda k, x, xp: x[..., 0] < 0.6 - 0.2 * k)
    spec["step"] = lambda k, x, u, xp: 0.9 * x + 0.2 * u + 0.05 * k
    want, Q, _ = _brute_force(spec["axes"], spec["periodic"], spec["step"], spec["cost"], spec["sigma"],
                                spec["controls"], spec["gamma"], free=spec["free"], lam=5.0, T=3)
    with jax.enable_x64(True):
        got = solve_mdp(_mdp(spec), TIGHT, dtype="float64")
    assert got.value.shape == (3, 9)
    np.testing.assert_allclose(got.value, want, atol=1e-6)
    _assert_greedy_up_to_ties(got.policy_index, Q)


def test_modified_policy_iteration_reaches_the_same_table_in_fewer_iterations():
    mdp = _mdp(_two_d_periodic())
    vi = solve_mdp(mdp, SolverSettings(tol=1e-5, max_iter=5000, eval_sweeps=0))
    mpi = solve_mdp(mdp, SolverSettings(tol=1e-5, max_iter=5000, eval_sweeps=10))
    assert mpi.iterations < vi.iterations
    np.testing.assert_allclose(mpi.value, vi.value, atol=2 * (vi.error_bound + mpi.error_bound))


@pytest.mark.parametrize("path", ["stored", "matrix-free"])
def test_policy_iteration_equals_brute_force_in_a_few_improvements(path):
    spec = _two_d_periodic()
    want, Q, _ = _brute_force(spec["axes"], spec["periodic"], spec["step"], spec["cost"], spec["sigma"],
                                spec["controls"], spec["gamma"])
    with jax.enable_x64(True):
        got = solve_mdp(_mdp(spec), dataclasses.replace(TIGHT, policy_iteration=True), path=path, dtype="float64")
        vi = solve_mdp(_mdp(spec), TIGHT, path=path, dtype="float64")
    assert got.converged and got.method == "policy_iteration" and vi.method == "value_iteration"
    assert got.iterations <= 10 < vi.iterations  # Howard: a handful of improvements
    np.testing.assert_allclose(got.value.reshape(1, -1), want, atol=1e-6)
    _assert_greedy_up_to_ties(got.policy_index.reshape(1, -1), Q)


_IN_TIME = _one_d(T=3, lam=5.0, free=lambda k, x, xp: x[..., 0] < 0.6 - 0.2 * k)


@pytest.mark.parametrize("spec", [_two_d_periodic(), _IN_TIME, _wide_noise()],
                         ids=["2d-periodic", "periodic-in-time", "wide-noise"])
@pytest.mark.parametrize("sweeps", [0, 5])
def test_stored_and_matrix_free_paths_agree_bit_for_bit(spec, sweeps):
    # Both accumulate the same entries in the same order (grid_mdp.expected), so the tables are equal.
    mdp = _mdp(spec)
    a, b = (solve_mdp(mdp, SolverSettings(tol=1e-5, max_iter=3000, eval_sweeps=sweeps), path=p, chunk=16)
            for p in ("stored", "matrix-free"))
    np.testing.assert_array_equal(a.value, b.value)
    np.testing.assert_array_equal(a.policy_index, b.policy_index)
    assert a.iterations == b.iterations


@pytest.mark.slow
@pytest.mark.parametrize("sweeps", [0, 20])
def test_the_paths_stay_equal_on_a_grid_where_xla_rounded_them_apart(sweeps):
    # The 301 x 301 pendulum: the matrix-free entries, fused into their sum, rounded otherwise than the
    # stored ones from the third iteration on, and its modified policy iteration stalled above tol.
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "control"))
    from test_mdp_policy import pendulum

    mdp = pendulum(301)
    settings = SolverSettings(tol=1e-4, max_iter=6 if sweeps == 0 else 100, eval_sweeps=sweeps)
    a, b = (solve_mdp(mdp, settings, path=p) for p in ("stored", "matrix-free"))
    np.testing.assert_array_equal(a.value, b.value)
    np.testing.assert_array_equal(a.policy_index, b.policy_index)
    assert a.residual_history == b.residual_history
    if sweeps:
        assert a.converged and b.converged


def test_a_second_solve_of_the_same_mdp_reuses_the_compiled_loop():
    from gpi_jax.dp import gpi, grid_mdp

    def compiled():
        return gpi._compiled.cache_info().misses, grid_mdp._stored_step._cache_size()

    mdp, settings = _mdp(_two_d_periodic()), SolverSettings(tol=1e-5, max_iter=3000)
    first = solve_mdp(mdp, settings)
    sizes = compiled()
    again = solve_mdp(mdp, settings)
    assert compiled() == sizes
    np.testing.assert_array_equal(first.value, again.value)
    solve_mdp(mdp, SolverSettings(tol=1e-4, max_iter=3000))  # another tol: the same compiled loop
    assert compiled()[0] == sizes[0]
    solve_mdp(mdp, SolverSettings(tol=1e-4, max_iter=3000, eval_sweeps=3))  # another method: one more
    assert compiled()[0] == sizes[0] + 1


@pytest.mark.parametrize("periodic", [False, True])
@pytest.mark.parametrize("sigma", [0.02, 0.1, 0.19])
def test_the_window_of_nodes_is_the_per_point_law_with_duplicates_merged(monkeypatch, periodic, sigma):
    # Same points, same hat weights: the dense rows of P must agree whichever form builds them,
    # for means near both edges (clamped there, or wrapping) and inside.
    from gpi_jax.dp import grid_mdp

    spec = dict(_one_d(), sigma=(sigma,), periodic=[periodic], step=lambda k, x, u, xp: 1.1 * x + 0.45 * u,
                axes=[np.linspace(-1.0, 1.0, 9)[:-1] if periodic else np.linspace(-1.0, 1.0, 9)])
    assert grid_mdp._window(_mdp(spec), 0) > 0
    with jax.enable_x64(True):
        windowed = to_sa_pairs(_mdp(spec))[1].toarray()
        monkeypatch.setattr(grid_mdp, "_window", lambda mdp, i: 0)
        per_point = to_sa_pairs(_mdp(spec))[1].toarray()
    np.testing.assert_allclose(windowed, per_point, atol=1e-12)


@pytest.mark.parametrize("make, window", [(_one_d, 5), (_wide_noise, 0)])
def test_narrow_noise_takes_a_window_of_nodes_and_wide_noise_two_corners_per_point(make, window):
    # sigma / h = 0.6 spans 2.1 nodes over the 3 points: 5 window nodes instead of 6 corners;
    # sigma / h = 2 spans 6.9: the window would be 9, so each point keeps its two corners.
    mdp = _mdp(make())
    assert grid_mdp_window(mdp, 0) == window
    assert mdp.n_successors == (window or 6)
    m = stored_model(mdp, jnp.float32)
    assert m.succ.shape == (1, mdp.n_states, mdp.n_controls, mdp.n_successors)
    np.testing.assert_allclose(np.asarray(m.prob).sum(-1), 1.0, atol=1e-6)


def test_successor_probabilities_sum_to_one_and_keep_the_mean():
    spec = _two_d_periodic()
    mdp = _mdp(spec)
    m = stored_model(mdp, jnp.float32)
    np.testing.assert_allclose(np.asarray(m.prob).sum(-1), 1.0, atol=1e-5)  # [T, S, A, K]
    # The mean of the discrete successor law is the noise-free step (interior, non-periodic axis).
    x = node_states(mdp)
    k = 2 * 5 + 2  # theta node 2, v node 2 (v = 0): the step stays inside the v box
    succ, prob = np.asarray(m.succ[0, k, 1]), np.asarray(m.prob[0, k, 1])
    v_nodes = np.asarray(spec["axes"][1])
    mean_v = float((prob * v_nodes[succ % 5]).sum())
    assert mean_v == pytest.approx(float(spec["step"](0, x[k], np.array([0.0]), np)[1]), abs=1e-6)



def test_the_entries_as_a_bcoo_matrix_give_every_pairs_expected_next_value():
    mdp = _mdp(_IN_TIME)  # several steps: the BCOO's batch dimension
    m = stored_model(mdp, jnp.float32)
    T, S, A, K = m.succ.shape
    v = np.random.default_rng(0).random((T, S)).astype(np.float32)
    got = np.asarray(jax.vmap(lambda p, x: p @ x)(m.as_bcoo(), jnp.asarray(v)))  # [T, S A]
    succ, prob = np.asarray(m.succ), np.asarray(m.prob)
    want = (prob * v[np.arange(T)[:, None, None, None], succ]).sum(-1)  # [T, S, A]
    np.testing.assert_allclose(got, want.reshape(T, S * A), rtol=1e-5, atol=1e-6)

@pytest.mark.parametrize("chunk", [7, 16, 40])
def test_the_stored_build_in_chunks_equals_one_chunk(chunk):
    # 40 nodes: chunks of 7 leave a last one that overlaps the one before (computed twice, alike).
    mdp = _mdp(_two_d_periodic(steps=2))
    whole, parts = stored_model(mdp, jnp.float32, chunk=mdp.n_states), stored_model(mdp, jnp.float32, chunk=chunk)
    for name in ("succ", "prob", "cost", "occupied"):
        np.testing.assert_array_equal(getattr(whole, name), getattr(parts, name))


def test_the_stored_build_writes_the_entries_in_place():
    from gpi_jax.dp import grid_mdp

    spec = _two_d_periodic()
    spec["axes"] = [-np.pi + 2 * np.pi * np.arange(64) / 64, np.linspace(-1.0, 1.0, 41)]
    mdp = _mdp(spec)
    m = stored_model(mdp, jnp.float32, chunk=128)
    x, start = grid_mdp._build_chunks(mdp, 128, jnp.float32)
    model = (m.succ, m.prob, m.cost)
    mem = grid_mdp._stored_step.lower(mdp, 0, jnp.dtype(jnp.float32), x, start, model).compile().memory_analysis()
    model_bytes = sum(a.nbytes for a in model)
    assert mem.alias_size_in_bytes == model_bytes  # the donated model is the output: no second copy
    assert mem.temp_size_in_bytes < model_bytes / 4  # one chunk's temporaries


def test_the_quadrature_matches_monte_carlo_moments():
    # Successor law of one state against samples of the true dynamics: mean exact, variance the noise's
    # plus at most h^2 / 4 of interpolation.
    spec = _one_d()
    mdp = _mdp(spec)
    m = stored_model(mdp, jnp.float32)
    nodes = np.asarray(spec["axes"][0])
    s, a = 4, 2  # x = 0, u = 1: mean 0.2
    succ, prob = np.asarray(m.succ[0, s, a]), np.asarray(m.prob[0, s, a])
    mean = float((prob * nodes[succ]).sum())
    var = float((prob * (nodes[succ] - mean) ** 2).sum())
    samples = 0.2 + 0.15 * np.random.default_rng(0).standard_normal(200_000)
    h = nodes[1] - nodes[0]
    assert mean == pytest.approx(samples.mean(), abs=3e-3)
    assert samples.var() - 3e-3 <= var <= samples.var() + h**2 / 4 + 3e-3


def test_the_state_action_pair_export_gives_quantecon_the_same_values():
    quantecon = pytest.importorskip("quantecon")
    spec = _two_d_periodic()
    mdp = _mdp(spec)
    with jax.enable_x64(True):
        ours = solve_mdp(mdp, TIGHT, dtype="float64")
        R, Q, s_idx, a_idx = to_sa_pairs(mdp)
    np.testing.assert_allclose(np.asarray(Q.sum(axis=1)).ravel(), 1.0, atol=1e-12)
    res = quantecon.markov.DiscreteDP(-R, Q, spec["gamma"], s_idx, a_idx).solve(method="policy_iteration")
    np.testing.assert_allclose(-res.v, ours.value.reshape(-1), rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("change, match", [
    (dict(axes=[np.array([])]), "got 0 nodes"),
    (dict(axes=[np.array([0.0])]), "at least 2"),
    (dict(axes=[np.array([0.0, 0.0, 1.0])]), "strictly increasing"),
    (dict(axes=[np.linspace(0, 1, 3)] * 5, sigma=(0.1,) * 5, periodic=None), "1 to 4 axes"),
    (dict(sigma=(-0.1,)), "sigma"),
    (dict(gamma=1.0), "gamma"),
    (dict(controls=np.array([[np.nan]])), "controls"),
    (dict(T=0), "steps"),
])
def test_bad_mdps_are_refused(change, match):
    spec = {**_one_d(), **change}
    with pytest.raises((ValueError, TypeError), match=match):
        _mdp(spec)


@pytest.mark.parametrize("change, error, match", [
    (dict(axes=[np.linspace(-1, 1, 9) + 1j]), TypeError, r"axes\[0\] must be real numbers, got complex"),
    (dict(axes=[np.stack([np.linspace(-1, 1, 9)] * 2)]), ValueError, r"axes\[0\] must be 1-D"),
    (dict(axes=[[False, True]]), TypeError, "got boolean"),
    (dict(controls=np.array([[-1.0], [1.0]]) + 1j), TypeError, "controls must be real"),
    (dict(sigma=(True,)), TypeError, "sigma must be real"),
    (dict(periodic=["no"]), TypeError, "periodic must hold one bool per axis"),
    (dict(periodic=[2]), TypeError, "periodic must hold one bool per axis"),
    (dict(periodic=True), TypeError, "periodic must hold one bool per axis"),
    (dict(gamma="0.9"), TypeError, "gamma must be a real number"),
    (dict(gamma=None), TypeError, "gamma must be a real number"),
    (dict(lam=True), TypeError, "collision_cost must be a real number"),
    (dict(lam="5"), TypeError, "collision_cost must be a real number"),
])
def test_values_a_cast_would_bend_are_refused_by_name(change, error, match):
    with pytest.raises(error, match=match):
        _mdp({**_one_d(), **change})


def test_a_deviation_of_many_spans_takes_the_per_point_form_instead_of_overflowing():
    mdp = _mdp({**_one_d(), "sigma": (1e308,)})
    assert mdp.n_successors == 2 * mdp.quad_nodes  # two corners per point: no window to count
    tiny = _mdp({**_one_d(), "axes": [np.array([0.0, 1e-309, 2e-309])], "sigma": (0.1,)})
    assert tiny.n_successors == 2 * tiny.quad_nodes


@pytest.mark.parametrize("path", ["stored", "matrix-free"])
def test_a_step_with_non_finite_outputs_is_refused_before_the_solve(path):
    spec = _one_d()
    spec["step"] = lambda k, x, u, xp: xp.log(x - 0.5)  # NaN below 0.5
    with pytest.raises(ValueError, match="non-finite"):
        solve_mdp(_mdp(spec), path=path)


def test_a_progress_bar_reports_the_residual_and_leaves_the_table_alone(capsys):
    mdp, settings = _mdp(_two_d_periodic()), SolverSettings(tol=1e-6, max_iter=3000)
    quiet = solve_mdp(mdp, settings)
    assert capsys.readouterr().err == ""
    shown = solve_mdp(mdp, settings, progress=True, checkpoint_every=7)
    err = capsys.readouterr().err
    assert "gpi(m=20), grid/stored" in err and "span" in err and f"{shown.iterations}/3000" in err
    np.testing.assert_array_equal(quiet.value, shown.value)
    assert quiet.iterations == shown.iterations
