"""Solver and Bellman operators against an independent dense value iteration on a tiny grid."""

from __future__ import annotations

import math
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import TINY_GRID_KW, brute_force_mdp, dense_value_iteration
from hypothesis import given
from hypothesis import settings as hsettings
from hypothesis import strategies as st

from gpi_jax import Grid, Problem, SolverSettings, build_model, solve_model
from gpi_jax.dp.backups.tracking import QUICK_COMPILE_MAX_BACKUPS, TrackingBackup, quick_compile
from gpi_jax.dp.bellman import evaluate_step, improve_step, improve_step_direct, q_values_step
from gpi_jax.dp.box import cheaper_step, improve_step_box, work_per_heading
from gpi_jax.dp.settings import step_name

_improve = jax.jit(improve_step)
_STEPS = {"windows": jax.jit(improve_step), "box": jax.jit(improve_step_box)}
_evaluate = jax.jit(evaluate_step)
_q_values = jax.jit(q_values_step)


@pytest.fixture(scope="module")
def solved(tiny_model):
    """Memoised ``solve_model(tiny_model, settings)`` (the tiny clamp model)."""
    cache = {}

    def run(**kw):
        s = SolverSettings(**kw)
        if s not in cache:
            cache[s] = solve_model(tiny_model, s, progress=False)
        return cache[s]

    return run


def _greedy_gap(Q, policy):
    """``Q(s, pi(s)) - min_a Q(s, a)`` per state."""
    a = np.asarray(policy).reshape(-1)
    return Q[np.arange(Q.shape[0]), a] - Q.min(1)


# --------------------------------------------------------------------------- #
# Against brute force
# --------------------------------------------------------------------------- #

@pytest.fixture(scope="module", params=["clamp", "penalty", "non-uniform heading", "user heading nodes"])
def brute_case(request, tiny_problem, tiny_model, tiny_brute):
    if request.param == "clamp":
        return tiny_problem, tiny_model, tiny_brute
    kw = {"penalty": dict(edge_rule="penalty"), "non-uniform heading": dict(theta_concentration=0.6),
          "user heading nodes": dict(theta_nodes=(-3.0, -0.9, -0.2, 0.0, 0.05, 1.7))}[request.param]
    g = Grid.for_problem(tiny_problem, **{**TINY_GRID_KW, **kw})
    m = build_model(tiny_problem, g)
    P, cost, occ = brute_force_mdp(tiny_problem, g, m)
    V, Q = dense_value_iteration(P, cost, tiny_problem.gamma, g.n_states, g.n_controls)
    return tiny_problem, m, dict(P=P, cost=cost, occ=occ, V=V, Q=Q)


def test_solve_matches_brute_force_value_iteration(brute_case):
    problem, model, bf = brute_case
    res = solve_model(model, SolverSettings(tol=1e-6, max_iter=200), progress=False)
    V_star = bf["V"]
    scale = np.abs(V_star).max()
    assert scale > 100  # collisions and the control cost make this a non-trivial problem
    err = np.abs(res.value.reshape(-1).astype(np.float64) - V_star).max()
    # The solver works in float32 with values up to ~6e2 (one ulp ~6e-5, and rounding accumulates
    # over ~1/(1-gamma) backups), so an absolute 1e-5 is impossible; compare relative to the scale.
    assert err <= 1e-5 * scale
    # Greedy policy: if ||V - V*|| <= eps then the solver's action is 2 gamma eps-optimal for Q*.
    gap = _greedy_gap(bf["Q"], res.policy_index)
    assert gap.max() <= 2 * problem.gamma * err + 1e-4
    assert res.value.shape == res.policy_index.shape == (4, 5, 5, 6)
    assert res.policy_index.min() >= 0 and res.policy_index.max() < 9


@pytest.mark.parametrize("sweep", ["backward", "synchronous"])
@pytest.mark.parametrize("n", [1, 2, 3, 8])
def test_error_bound_and_residual(tiny_problem, tiny_brute, solved, sweep, n):
    res = solved(tol=1e-6, max_iter=n, sweep=sweep)
    gamma, T = tiny_problem.gamma, 4
    assert res.iterations == n == len(res.residual_history)
    assert res.residual == res.residual_history[-1]
    assert not res.converged
    # The residual's bound plus float32 rounding: (terms + 3) u (max|V| + 2 (lambda + gamma max|V|)) per backup.
    terms = int(sum(res.record["model"]["widths"])) + 1
    scale = float(np.abs(res.value).max())
    u = float(np.finfo(np.float32).eps) / 2
    delta = (terms + 3) * u * (scale + 2 * (tiny_problem.collision_cost + gamma * scale))
    want = res.residual / (1 - gamma**T) + delta / (1 - gamma) if sweep == "backward" else \
        (res.residual + delta) / (1 - gamma)
    assert res.error_bound == pytest.approx(want, rel=1e-6)
    V = res.value.reshape(-1).astype(np.float64)
    err = np.abs(V - tiny_brute["V"]).max()
    assert err <= res.error_bound
    # the residual is the exact sup-norm Bellman residual ||T V - V|| of the returned V (both sweeps)
    Q = (tiny_brute["cost"] + gamma * tiny_brute["P"] @ V).reshape(V.size, -1)
    bellman_residual = np.abs(Q.min(1) - V).max()
    assert res.residual == pytest.approx(bellman_residual, rel=1e-5, abs=1e-3)


@pytest.mark.parametrize("sweep", ["backward", "synchronous"])
def test_policy_greedy_for_returned_value(tiny_problem, tiny_brute, solved, sweep):
    """solver docstring: 'the returned policy is greedy with respect to the returned value'."""
    for n in (1, 3):
        res = solved(tol=1e-6, max_iter=n, sweep=sweep)
        V = res.value.reshape(-1).astype(np.float64)
        Q = (tiny_brute["cost"] + tiny_problem.gamma * tiny_brute["P"] @ V).reshape(V.size, -1)
        assert _greedy_gap(Q, res.policy_index).max() <= 1e-5 * np.abs(V).max()


def test_max_iter_one(solved):
    for kw in (dict(), dict(eval_sweeps=3), dict(sweep="synchronous")):
        res = solved(tol=1e-6, max_iter=1, **kw)
        assert res.iterations == 1
        assert len(res.residual_history) == 1
        assert res.converged is False
        assert res.evaluation_sweeps == 0  # no evaluation after the last improvement pass
        assert res.residual > 1.0
        assert res.settings.max_iter == 1


def test_max_iter_large_tol_converges_in_one_pass(solved):
    res = solved(tol=1e6, max_iter=50)
    assert res.iterations == 1 and res.converged is True and res.residual <= 1e6


def test_backward_and_synchronous_agree(solved, tiny_brute):
    b = solved(tol=1e-3, max_iter=500, sweep="backward")
    s = solved(tol=1e-3, max_iter=500, sweep="synchronous")
    assert b.converged and s.converged
    assert b.residual <= 1e-3 and s.residual <= 1e-3
    scale = np.abs(tiny_brute["V"]).max()
    diff = np.abs(b.value.astype(np.float64) - s.value).max()
    assert diff <= b.error_bound + s.error_bound + 1e-5 * scale
    # each within its own bound of V*
    for r in (b, s):
        assert np.abs(r.value.reshape(-1) - tiny_brute["V"]).max() <= r.error_bound + 1e-5 * scale
    # backward contracts by gamma^T = 0.66 per pass, synchronous by gamma = 0.9
    assert 2 * b.iterations <= s.iterations


@pytest.mark.parametrize("sweep", ["backward", "synchronous"])
def test_value_iteration_and_gpi_agree(tiny_problem, tiny_brute, solved, sweep):
    vi = solved(tol=1e-3, max_iter=500, sweep=sweep)
    gpi = solved(tol=1e-3, max_iter=500, sweep=sweep, eval_sweeps=3)
    assert vi.converged and gpi.converged
    assert gpi.evaluation_sweeps == 3 * (gpi.iterations - 1)
    assert gpi.iterations <= vi.iterations
    scale = np.abs(tiny_brute["V"]).max()
    diff = np.abs(vi.value.astype(np.float64) - gpi.value).max()
    assert diff <= vi.error_bound + gpi.error_bound + 1e-5 * scale
    # same greedy policy up to ties: both are near-optimal for Q* within 2 gamma (bound + rounding)
    for r in (vi, gpi):
        eps = np.abs(r.value.reshape(-1) - tiny_brute["V"]).max()
        assert eps <= r.error_bound + 1e-5 * scale
        if sweep == "backward":
            gap = _greedy_gap(tiny_brute["Q"], r.policy_index)
            assert gap.max() <= 2 * tiny_problem.gamma * eps + 1e-4
    if sweep == "backward":
        differ = vi.policy_index != gpi.policy_index
        Q = tiny_brute["Q"].reshape(*vi.policy_index.shape, -1)
        tie = np.abs(np.take_along_axis(Q, vi.policy_index[..., None], -1)
                     - np.take_along_axis(Q, gpi.policy_index[..., None], -1))[..., 0]
        assert np.all(tie[differ] <= 2 * tiny_problem.gamma * (vi.error_bound + gpi.error_bound) + 1e-3)


def test_chunking_does_not_change_results(tiny_model):
    for sweep in ("backward", "synchronous"):
        ref = solve_model(tiny_model, SolverSettings(tol=1e-6, max_iter=5, sweep=sweep, chunk=10), progress=False)
        for chunk in (1, 2, 3):
            got = solve_model(tiny_model, SolverSettings(tol=1e-6, max_iter=5, sweep=sweep, chunk=chunk),
                        progress=False)
            np.testing.assert_allclose(got.value, ref.value, rtol=1e-6, atol=1e-3)
            assert got.residual_history == pytest.approx(ref.residual_history, rel=1e-5, abs=1e-3)
            np.testing.assert_array_equal(got.policy_index, ref.policy_index)


# --------------------------------------------------------------------------- #
# Bellman operators
# --------------------------------------------------------------------------- #

@pytest.fixture(scope="module")
def models(tiny_problem):
    out = {}
    for rule in ("clamp", "penalty"):
        g = Grid.for_problem(tiny_problem, **TINY_GRID_KW, edge_rule=rule)
        out[rule] = (g, build_model(tiny_problem, g))
    return out


def _float_tol(*arrays):
    # float32 backups of values up to ~1e3 are good to a few ulps: 1e-4 absolute plus 1e-6 relative
    return 1e-4 + 1e-6 * max(float(np.abs(a).max()) for a in arrays)


SHAPE = (5, 5, 6)
seeds = st.integers(0, 2**31 - 1)
ks = st.integers(0, 3)
rules = st.sampled_from(["clamp", "penalty"])


@hsettings(max_examples=12)
@given(seed=seeds, k=ks, rule=rules, scale=st.sampled_from([1.0, 50.0, 500.0]))
def test_bellman_monotone(models, seed, k, rule, scale):
    _, m = models[rule]
    rng = np.random.default_rng(seed)
    v1 = rng.uniform(-scale, scale, SHAPE)
    v2 = v1 + rng.uniform(0, scale, SHAPE) * (rng.random(SHAPE) < 0.5)
    t1, p1 = _improve(m, jnp.asarray(v1, jnp.float32), jnp.int32(k))
    t2, _ = _improve(m, jnp.asarray(v2, jnp.float32), jnp.int32(k))
    t1, t2 = np.asarray(t1, np.float64), np.asarray(t2, np.float64)
    assert np.all(t1 <= t2 + _float_tol(t1, t2))
    # the policy operator is monotone too (fixed policy)
    e1 = np.asarray(_evaluate(m, jnp.asarray(v1, jnp.float32), jnp.int32(k), p1), np.float64)
    e2 = np.asarray(_evaluate(m, jnp.asarray(v2, jnp.float32), jnp.int32(k), p1), np.float64)
    assert np.all(e1 <= e2 + _float_tol(e1, e2))
    assert np.all(t2 <= e2 + _float_tol(t2, e2))  # T V <= T_pi V for any pi


@hsettings(max_examples=12)
@given(seed=seeds, k=ks, rule=rules, scale=st.sampled_from([1.0, 50.0, 500.0]))
def test_bellman_contraction(tiny_problem, models, seed, k, rule, scale):
    _, m = models[rule]
    rng = np.random.default_rng(seed)
    v1 = rng.uniform(-scale, scale, SHAPE)
    v2 = rng.uniform(-scale, scale, SHAPE)
    v1, v2 = (np.asarray(jnp.asarray(v, jnp.float32), np.float64) for v in (v1, v2))
    t1, _ = _improve(m, jnp.asarray(v1, jnp.float32), jnp.int32(k))
    t2, _ = _improve(m, jnp.asarray(v2, jnp.float32), jnp.int32(k))
    t1, t2 = np.asarray(t1, np.float64), np.asarray(t2, np.float64)
    assert np.abs(t1 - t2).max() <= tiny_problem.gamma * np.abs(v1 - v2).max() + _float_tol(t1, t2)


@hsettings(max_examples=12)
@given(seed=seeds, k=ks, rule=rules, c=st.floats(-300, 300))
def test_bellman_constant_shift(tiny_problem, models, seed, k, rule, c):
    _, m = models[rule]
    rng = np.random.default_rng(seed)
    v = rng.uniform(0, 300, SHAPE)
    t0, p0 = _improve(m, jnp.asarray(v, jnp.float32), jnp.int32(k))
    t1, _ = _improve(m, jnp.asarray(v + c, jnp.float32), jnp.int32(k))
    t0, t1 = np.asarray(t0, np.float64), np.asarray(t1, np.float64)
    np.testing.assert_allclose(t1 - t0, tiny_problem.gamma * c, atol=_float_tol(t0, t1))
    e0 = np.asarray(_evaluate(m, jnp.asarray(v, jnp.float32), jnp.int32(k), p0), np.float64)
    e1 = np.asarray(_evaluate(m, jnp.asarray(v + c, jnp.float32), jnp.int32(k), p0), np.float64)
    np.testing.assert_allclose(e1 - e0, tiny_problem.gamma * c, atol=_float_tol(e0, e1))


@pytest.mark.parametrize("rule", ["clamp", "penalty"])
def test_step_operators_match_brute_force(tiny_problem, models, rule):
    g, m = models[rule]
    P, cost, _ = brute_force_mdp(tiny_problem, g, m)
    T, X, Y, H = g.shape
    A = g.n_controls
    rng = np.random.default_rng(3)
    for k in range(T):
        v_next = rng.uniform(0, 400, (X, Y, H)).astype(np.float32)
        V_full = np.zeros((T, X, Y, H))
        V_full[(k + 1) % T] = v_next
        rows = slice(k * X * Y * H * A, (k + 1) * X * Y * H * A)
        Q_bf = (cost[rows] + tiny_problem.gamma * P[rows] @ V_full.reshape(-1)).reshape(X, Y, H, g.nv, g.nw)
        tol = _float_tol(Q_bf)
        q = np.asarray(_q_values(m, jnp.asarray(v_next), jnp.int32(k)), np.float64)
        np.testing.assert_allclose(q, Q_bf, atol=tol)
        val, pol = _improve(m, jnp.asarray(v_next), jnp.int32(k))
        val, pol = np.asarray(val, np.float64), np.asarray(pol)
        np.testing.assert_allclose(val, Q_bf.reshape(X, Y, H, A).min(-1), atol=tol)
        # the policy is a minimiser of the (float32) Q-values, the first one at exact ties
        qf = q.reshape(X, Y, H, A)
        np.testing.assert_allclose(np.take_along_axis(qf, pol[..., None], -1)[..., 0], qf.min(-1), atol=tol)
        # evaluate_step with the greedy policy reproduces improve_step's value
        ev = np.asarray(_evaluate(m, jnp.asarray(v_next), jnp.int32(k), jnp.asarray(pol)), np.float64)
        np.testing.assert_allclose(ev, val, atol=tol)
        # and with an arbitrary policy it picks that policy's Q-value
        rand_pol = rng.integers(0, A, (X, Y, H)).astype(np.int32)
        ev = np.asarray(_evaluate(m, jnp.asarray(v_next), jnp.int32(k), jnp.asarray(rand_pol)), np.float64)
        np.testing.assert_allclose(ev, np.take_along_axis(Q_bf.reshape(X, Y, H, A), rand_pol[..., None], -1)[..., 0],
                                   atol=tol)


@hsettings(max_examples=10)
@given(seed=seeds, k=ks, rule=rules)
def test_evaluate_greedy_equals_improve(models, seed, k, rule):
    _, m = models[rule]
    v = np.random.default_rng(seed).uniform(-200, 800, SHAPE)
    val, pol = _improve(m, jnp.asarray(v, jnp.float32), jnp.int32(k))
    ev = _evaluate(m, jnp.asarray(v, jnp.float32), jnp.int32(k), pol)
    val, ev = np.asarray(val, np.float64), np.asarray(ev, np.float64)
    np.testing.assert_allclose(ev, val, atol=_float_tol(val))


# --------------------------------------------------------------------------- #
# Settings validation
# --------------------------------------------------------------------------- #

@pytest.mark.parametrize("kw, match", [
    (dict(tol=0.0), r"tol.*0\.0"),
    (dict(tol=-1e-3), r"tol.*-0\.001"),
    (dict(tol=math.nan), r"tol.*nan"),
    (dict(tol=math.inf), r"tol.*inf"),
    (dict(max_iter=0), r"max_iter.*0"),
    (dict(max_iter=2.5), r"max_iter.*2\.5"),
    (dict(max_iter=True), r"max_iter.*True"),
    (dict(eval_sweeps=-1), r"eval_sweeps.*-1"),
    (dict(sweep="sideways"), r"sweep.*'sideways'"),
    (dict(chunk=0), r"chunk.*0"),
])
def test_bad_settings(kw, match):
    with pytest.raises(ValueError, match=match):
        SolverSettings(**kw)


def test_settings_method_names():
    assert SolverSettings().method == "value_iteration"
    assert SolverSettings(eval_sweeps=3).method == "gpi(m=3)"


def test_early_stopped_last_pass_keeps_the_exact_residual(tiny_problem, tiny_brute, tiny_model):
    """A loose tol lets the last backward pass stop part-way; the residual is still exact and bounded."""
    from gpi_jax.dp.solver import solve_model

    res = solve_model(tiny_model, SolverSettings(tol=0.5, chunk=1), progress=False)
    T = tiny_model.occupancy.shape[0]
    assert res.converged and res.iterations >= 2
    assert res.improvement_steps < res.iterations * T  # the last pass did not go round
    V = res.value.reshape(-1).astype(np.float64)
    Q = (tiny_brute["cost"] + tiny_problem.gamma * tiny_brute["P"] @ V).reshape(V.size, -1)
    assert res.residual == pytest.approx(np.abs(Q.min(1) - V).max(), rel=1e-4, abs=1e-3)
    assert res.residual <= 0.5
    assert np.abs(V - tiny_brute["V"]).max() <= res.error_bound
    assert _greedy_gap(Q, res.policy_index).max() <= 1e-5 * np.abs(V).max()  # greedy for the returned V


def test_a_pass_ended_by_a_constant_shift_keeps_the_exact_residual_and_bound(tiny_problem, tiny_brute, tiny_model):
    """Once a pass's change is nearly the same everywhere, the loop shifts the table and stops.

    The shift path must be taken here (counted), and the table it leaves must be what the stopping
    rule says: the reported residual is the exact sup-norm residual over every state (brute force),
    and the value is within the error bound of the brute-force fixed point.
    """
    res = solve_model(tiny_model, SolverSettings(tol=1e-3, chunk=1), progress=False)
    assert res.converged and res.shifted_passes >= 1, "the shift path was not taken"
    g = tiny_problem.gamma
    T = tiny_model.occupancy.shape[0]
    V = res.value.reshape(-1).astype(np.float64)
    Q = (tiny_brute["cost"] + g * tiny_brute["P"] @ V).reshape(V.size, -1)
    assert res.residual == pytest.approx(np.abs(Q.min(1) - V).max(), rel=1e-3, abs=2e-4)
    assert np.abs(V - tiny_brute["V"]).max() <= res.error_bound
    assert res.improvement_steps < res.iterations * T


def test_a_pass_after_one_that_ended_early_runs_in_full(tiny_model):
    """If an early end left a seam below ``T - 1``, the next pass must not end early too: it starts at
    ``T - 1``, above that seam, where its first changes say nothing about the residual there."""
    from gpi_jax.dp import loop

    settings = SolverSettings(tol=1e3, chunk=1).resolved(TrackingBackup.of(tiny_model, SolverSettings()).defaults, 2)
    backup = TrackingBackup.of(tiny_model, settings)
    cfg = loop.config(backup, settings)
    T = backup.steps
    for ended, full in ((False, False), (True, True)):
        st = loop.start_state(backup, cfg.max_iter)._replace(iteration=jnp.int32(1), ended_early=jnp.bool_(ended),
                                                            history=jnp.zeros((cfg.max_iter,), jnp.float32))
        out = loop.runner(())(cfg, st, jnp.int32(2), tiny_model, cfg.tolerances())
        assert int(out.iteration) == 2
        assert (int(out.steps) == T) is full  # the huge tol ends every pass it may at its first check


def test_float64_solve_matches_brute_force_to_1e5_absolute(tiny_problem, tiny_grid):
    with jax.enable_x64(True):
        model = build_model(tiny_problem, tiny_grid, dtype="float64")
        assert model.kx.dtype == jnp.float64
        P, cost, _ = brute_force_mdp(tiny_problem, tiny_grid, model)
        V_star, _ = dense_value_iteration(P, cost, tiny_problem.gamma, tiny_grid.n_states, tiny_grid.n_controls,
                                          tol=1e-11)
        res = solve_model(model, SolverSettings(tol=1e-7, max_iter=200), progress=False)
    assert res.value.dtype == np.float64 and res.converged
    assert np.abs(V_star).max() > 100
    assert np.abs(res.value.reshape(-1) - V_star).max() <= 1e-5


def test_float64_needs_x64(tiny_problem, tiny_grid):
    with pytest.raises(ValueError, match="x64"):
        build_model(tiny_problem, tiny_grid, dtype="float64")
    with pytest.raises(ValueError, match="dtype"):
        build_model(tiny_problem, tiny_grid, dtype="float16")


def test_second_solve_of_the_same_shapes_reuses_the_compiled_code(tiny_problem, tiny_grid):
    # Other cost weights are other model arrays of the same shapes: no new compilation.
    grid = Grid.for_problem(tiny_problem, **{**TINY_GRID_KW, "nth": 7})
    xla = SolverSettings(tol=1e-4)
    first = solve_model(build_model(tiny_problem, grid), xla, progress=False)
    other = tiny_problem.replace(Q=20.0)
    model = build_model(other, grid)
    compiled = []
    listener = lambda name, secs, **kw: compiled.append(name) if "backend_compile" in name else None  # noqa: E731
    jax.monitoring.register_event_duration_secs_listener(listener)
    try:
        second = solve_model(model, xla, progress=False)
    finally:
        jax.monitoring.unregister_event_duration_listener(listener)
    assert compiled == []  # XLA compiled nothing for the second solve
    assert not np.allclose(first.value, second.value)
    again = solve_model(build_model(tiny_problem, grid), xla, progress=False)
    np.testing.assert_array_equal(again.value, first.value)


@pytest.mark.parametrize("order", sorted(_STEPS))
@pytest.mark.parametrize("controls", [None, (2, 45)])
def test_improve_step_equals_the_direct_sums(tiny_problem, tiny_model, controls, order):
    # improve_step's convolutions against q_values_step's eth-first direct sums, ties included;
    # 45 values of w are minimised over in three chunks.
    model = tiny_model
    if controls is not None:
        kw = {**TINY_GRID_KW, "nv": controls[0], "nw": controls[1]}
        model = build_model(tiny_problem, Grid.for_problem(tiny_problem, **kw))
    T, X, Y, H = 4, *model.state_cost.shape
    v_next = jnp.asarray(np.random.default_rng(1).uniform(0, 50, (X, Y, H)), jnp.float32)
    v_next = v_next.at[0, 0, 0].set(v_next[0, 0, 1])  # some exact ties between neighbouring nodes
    for k in range(T):
        want = np.asarray(_q_values(model, v_next, jnp.int32(k))).reshape(X, Y, H, -1)
        got_v, got_p = _STEPS[order](model, v_next, jnp.int32(k))
        np.testing.assert_allclose(got_v, want.min(-1), rtol=1e-6, atol=1e-4)
        np.testing.assert_array_equal(got_p, want.argmin(-1))


@pytest.mark.parametrize("order", sorted(_STEPS))
def test_improve_step_ties_take_the_first_control(tiny_problem, order):
    # Two copies of one control, in different v and in different chunks of w, tie exactly; the
    # policy is the first of them (argmin's rule), across the w chunks and the v fold.
    import dataclasses

    model = build_model(tiny_problem, Grid.for_problem(tiny_problem, **{**TINY_GRID_KW, "nv": 2, "nw": 45}))
    st, kt = np.asarray(model.st).copy(), np.asarray(model.kt).copy()
    st[:, :, 40], kt[:, :, 40] = st[:, :, 3], kt[:, :, 3]
    sv = {name: np.asarray(getattr(model, name)).copy() for name in ("sx", "kx", "sy", "ky")}
    for a in sv.values():
        a[:, :, 1] = a[:, :, 0]
    cu = np.asarray(model.control_cost).copy()
    cu[:, 3] = cu[:, 40] = -1e5  # cheap enough to win everywhere
    model = dataclasses.replace(model, st=jnp.asarray(st), kt=jnp.asarray(kt), control_cost=jnp.asarray(cu),
                                **{n: jnp.asarray(a) for n, a in sv.items()})
    X, Y, H = model.state_cost.shape
    v_next = jnp.asarray(np.random.default_rng(4).uniform(0, 50, (X, Y, H)), jnp.float32)
    for k in range(2):
        q = np.asarray(_q_values(model, v_next, jnp.int32(k)))
        assert np.array_equal(q[..., 0, 3], q[..., 1, 40])  # the four copies really tie
        _, pol = _STEPS[order](model, v_next, jnp.int32(k))
        np.testing.assert_array_equal(pol, 3)


@pytest.mark.parametrize("order", sorted(_STEPS))
def test_improve_step_window_at_the_pad_edge(tiny_model, order):
    # A heading whose x and y offsets all sit at the largest one needs a window clamped to the
    # padded plane's far edge; each v's window must follow the clamped start. A step whose eth
    # offsets all sit at the largest one does the same along eth.
    import dataclasses

    m = tiny_model
    sx, sy, sth = np.asarray(m.sx).copy(), np.asarray(m.sy).copy(), np.asarray(m.st).copy()
    sx[:, 1, :], sy[:, 2, :] = m.pad[0] - m.kx.shape[-1] + 1, m.pad[1] - m.ky.shape[-1] + 1
    sx[:, 3, 0], sy[:, 3, 0] = -m.pad[0], -m.pad[1]  # and one spread as wide as the pad allows
    sth[1, :, :] = m.pad[2] - m.kt.shape[-1] + 1
    sth[0, :, 0], sth[0, :, -1] = -m.pad[2], m.pad[2] - m.kt.shape[-1] + 1
    span = (int(np.ptp(sx, -1).max()), int(np.ptp(sy, -1).max()), int(np.ptp(sth, -1).max()))
    m = dataclasses.replace(m, sx=jnp.asarray(sx), sy=jnp.asarray(sy), st=jnp.asarray(sth), span=span)
    X, Y, H = m.state_cost.shape
    v_next = jnp.asarray(np.random.default_rng(2).uniform(0, 50, (X, Y, H)), jnp.float32)
    for k in (0, 1):
        want = q_values_step(m, v_next, jnp.int32(k)).reshape(X, Y, H, -1)
        got = (improve_step if order == "windows" else improve_step_box)(m, v_next, jnp.int32(k))
        np.testing.assert_allclose(got[0], want.min(-1), rtol=1e-6, atol=1e-4)
        np.testing.assert_array_equal(got[1], want.argmin(-1))


def test_a_solve_with_the_direct_sum_step_gives_the_same_table(tiny_model):
    # The improvement step is a value in the settings: the direct sums, written apart from the
    # convolutions, solve to the same table, and the result names the step it used.
    ref = solve_model(tiny_model, SolverSettings(tol=1e-5, max_iter=100), progress=False)
    got = solve_model(tiny_model, SolverSettings(tol=1e-5, max_iter=100, improve=improve_step_direct), progress=False)
    assert ref.record["improve"] == step_name(cheaper_step(tiny_model))
    assert got.record["improve"] == step_name(improve_step_direct)
    np.testing.assert_allclose(got.value, ref.value, rtol=1e-6, atol=1e-5)
    np.testing.assert_array_equal(got.policy_index, ref.policy_index)


def test_the_default_step_is_the_order_that_counts_less_work():
    # The box order pays for the spread of offsets over controls (spans), the windows order does
    # not: a coarse uniform grid has small spans (box), a concentrated heading axis a wide one.
    problem = Problem()
    coarse = build_model(problem, Grid.for_problem(problem, nx=9, ny=9, nth=9, theta_concentration=0.0))
    dense = build_model(problem, Grid.for_problem(problem, nx=15, ny=15, nth=41, theta_concentration=0.9))
    assert coarse.span[2] < dense.span[2]
    for model in (coarse, dense):
        work = work_per_heading(model)
        assert cheaper_step(model) is (improve_step if 2 * work["windows"] < work["box"] else improve_step_box)
    assert cheaper_step(coarse) is improve_step_box and cheaper_step(dense) is improve_step
    assert SolverSettings().steps(coarse)[0] is improve_step_box
    assert SolverSettings(improve=improve_step).steps(coarse)[0] is improve_step


def test_settings_refuse_a_step_that_is_not_callable():
    with pytest.raises(TypeError, match="improve must be a step function"):
        SolverSettings(improve="windows")
    with pytest.raises(TypeError, match="max_iter must be an integer"):
        SolverSettings(max_iter=2.5)


def test_quick_compile_options_below_the_threshold(tiny_model):
    # Small steps (a solve that is mostly compilation) compile with the quick options.
    def shaped(n_controls):
        return SimpleNamespace(state_cost=np.zeros((100, 100, 1)), control_cost=np.zeros((n_controls, 1)))

    assert quick_compile(tiny_model)
    assert quick_compile(shaped(QUICK_COMPILE_MAX_BACKUPS // 10_000 - 1))
    assert not quick_compile(shaped(QUICK_COMPILE_MAX_BACKUPS // 10_000))
