"""Tests for the CasADi receding-horizon CEC controller (``cec``)."""

from __future__ import annotations

import dataclasses
import math
import time
import types

import casadi as ca
import numpy as np
import pytest

from cec import SOLVERS, CECController, QuadraticTableTerminal, error_step_function
from cec.deadline import MAX_STRAYS
from gpi_jax import problem as pb
from gpi_jax.control.simulate import run_course
from gpi_jax.problem import Problem


def _wrap(a):
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


@pytest.fixture(scope="module")
def problem() -> Problem:
    return Problem()


@pytest.fixture(scope="module")
def fatrop_ctrl(problem) -> CECController:
    return CECController(problem, solver="fatrop")


# --------------------------------------------------------------------------- contract


@pytest.mark.parametrize("solver", ["fatrop", "ipopt", "sqpmethod"])
def test_contract_two_floats_in_U(problem, solver):
    ctrl = CECController(problem, solver=solver)
    rng = np.random.default_rng(0)
    for k in [0, 1, 37, 99, 100, 250]:
        rx, ry, a = pb.reference(problem, k)
        state = np.array([rx, ry, a]) + rng.normal(0, [0.2, 0.2, 0.3])
        state[2] += 2 * np.pi * rng.integers(-3, 4)  # unwrapped angle
        out = ctrl(k, state)
        assert isinstance(out, tuple) and len(out) == 2
        v, w = out
        assert type(v) is float and type(w) is float
        assert problem.v_bounds[0] <= v <= problem.v_bounds[1]
        assert problem.w_bounds[0] <= w <= problem.w_bounds[1]
    assert len(ctrl.log) == 6
    assert {"k", "solve_s", "iter", "status", "success", "fallback"} <= set(ctrl.log[0])


def test_course_default_controller_tracks_without_collisions(problem, fatrop_ctrl):
    fatrop_ctrl.reset()
    roll = run_course(problem, fatrop_ctrl, steps=240)
    assert roll.collisions == 0
    assert roll.C < 55.0  # 48.0 measured; the P controller scores 277
    assert roll.PA < 125.0


# --------------------------------------------------------------------------- constraints on the plan


@pytest.mark.parametrize("soft", [True, False])
def test_plan_satisfies_constraints(problem, soft):
    kw = {} if soft else dict(soft_penalty=None)
    ctrl = CECController(problem, solver="fatrop", **kw)
    m_hard = ctrl.settings.hard_margin if soft else ctrl.settings.obstacle_margin
    x = np.array([1.5, 0.0, np.pi / 2])
    rng = np.random.default_rng(3)
    xmin, xmax, ymin, ymax = problem.map_bounds
    checked = near = 0
    for k in range(64):  # passes the obstacle at (-2, -2) around k = 50..60
        v, w = ctrl(k, x)
        plan = ctrl.last_plan
        if ctrl.log[-1]["success"]:
            assert plan is not None and plan.success
            N = ctrl.horizon
            assert plan.controls.shape == (N, 2) and plan.states.shape == (N + 1, 3)
            np.testing.assert_allclose(plan.controls[0], (v, w), atol=1e-7)
            U = plan.controls
            assert np.all(U[:, 0] >= problem.v_bounds[0] - 1e-7) and np.all(U[:, 0] <= problem.v_bounds[1] + 1e-7)
            assert np.all(U[:, 1] >= problem.w_bounds[0] - 1e-7) and np.all(U[:, 1] <= problem.w_bounds[1] + 1e-7)
            P = plan.states[1:]
            for cx, cy, rad in problem.obstacles:
                d = np.hypot(P[:, 0] - cx, P[:, 1] - cy)
                assert np.all(d >= rad + m_hard - 1e-5), (k, d.min())
                near += int(np.any(d < rad + ctrl.settings.obstacle_margin + 0.3))
            assert np.all(P[:, 0] >= xmin + m_hard - 1e-6) and np.all(P[:, 0] <= xmax - m_hard + 1e-6)
            assert np.all(P[:, 1] >= ymin + m_hard - 1e-6) and np.all(P[:, 1] <= ymax - m_hard + 1e-6)
            # World states are errors plus the reference window; the first is the measured state.
            np.testing.assert_allclose(plan.states[0, :2], x[:2], atol=1e-6)
            checked += 1
        n = rng.normal(0, 1, 3) * problem.sigma
        x = np.array(pb.motion(problem, x[0], x[1], x[2], v, w, np, tuple(n)))
    assert checked >= 60
    assert near > 0  # the run did come close to an obstacle


# --------------------------------------------------------------------------- dynamics are the shared ones


def test_nlp_dynamics_equal_error_step(problem):
    f = error_step_function(problem)
    rng = np.random.default_rng(1)
    for _ in range(200):
        k = int(rng.integers(0, 300))
        e = rng.uniform(-2, 2, 3) * (1, 1, 1.5)
        u = rng.uniform((0, -1), (1, 1))
        r0 = np.array(pb.reference(problem, k))
        r1 = np.array(pb.reference(problem, k + 1))
        got = np.array(f(e, u, r0, r1)).ravel()
        want = np.array(pb.error_step(problem, k, *e, *u, np))
        np.testing.assert_allclose(got[:2], want[:2], atol=1e-12)
        assert abs(_wrap(got[2] - want[2])) < 1e-12


@pytest.mark.parametrize("shooting", ["single", "multiple"])
def test_nlp_prediction_equals_error_step_rollout(problem, shooting):
    ctrl = CECController(problem, solver="ipopt", shooting=shooting)
    N = ctrl.horizon
    rng = np.random.default_rng(2)
    for k in (0, 55, 97):
        state = np.array(pb.reference(problem, k)) + rng.normal(0, [0.3, 0.3, 0.5])
        p = ctrl.parameters(k, state)
        U = rng.uniform((0, -1), (1, 1), size=(N, 2))
        E = [p[:3]]
        for t in range(N):
            E.append(np.array(pb.error_step(problem, k + t, *E[-1], *U[t], np)))
        E = np.array(E)
        x = ctrl.nlp.x_guess.copy()
        x[ctrl.nlp.u_index] = U
        if shooting == "multiple":
            x[ctrl.nlp.e_index] = E
            g = np.array(ctrl.nlp.cost_and_constraints(x, p)[1]).ravel()
            gaps = np.array([g[i] for i, (_, kind, _) in enumerate(ctrl.nlp.g_labels) if kind in ("gap", "init")])
            gaps = gaps.reshape(-1, 3)
            gaps[:, 2] = _wrap(gaps[:, 2])
            np.testing.assert_allclose(gaps, 0.0, atol=1e-12)
        else:
            P = np.array(ctrl.nlp.predict(x, p))
            np.testing.assert_allclose(P[:, :2], E[:, :2], atol=1e-12)
            np.testing.assert_allclose(_wrap(P[:, 2] - E[:, 2]), 0.0, atol=1e-12)


def test_nlp_cost_is_discounted_stage_cost(problem):
    cp = problem.replace(cost="quadratic", Q=7.0, R=2.0, q=30.0, gamma=0.8)
    ctrl = CECController(cp, solver="ipopt", shooting="single")
    assert ctrl.problem is cp  # the NLP's weights are the Problem's, no second set
    N = ctrl.horizon
    rng = np.random.default_rng(4)
    k, state = 20, np.array(pb.reference(problem, 20)) + (0.2, -0.1, 0.4)
    p = ctrl.parameters(k, state)
    U = rng.uniform((0, -1), (1, 1), size=(N, 2))
    x = ctrl.nlp.x_guess.copy()
    x[ctrl.nlp.u_index] = U
    x[ctrl.nlp.s_index] = 0.0
    e, J = p[:3], 0.0
    for t in range(N):
        J += 0.8 ** t * pb.stage_cost(cp, *e, *U[t], np)
        e = np.array(pb.error_step(problem, k + t, *e, *U[t], np))
    J += 0.8 ** N * pb.state_cost(cp, *e, np)
    assert float(ctrl.nlp.cost_and_constraints(x, p)[0]) == pytest.approx(J, rel=1e-12)


# --------------------------------------------------------------------------- warm start


def test_warm_start_lowers_iterations(problem):
    its = {}
    for warm in (False, True):
        ctrl = CECController(problem, solver="ipopt", warm_start=warm)
        run_course(problem, ctrl, steps=30)
        assert ctrl.n_fallbacks == 0
        its[warm] = np.mean([r["iter"] for r in ctrl.log[1:]])
    assert its[True] < 0.8 * its[False], its


def test_fatrop_ignores_the_dual_start_so_the_controller_skips_it(problem):
    # The controller passes fatrop zero duals on the grounds that casadi's fatrop interface takes
    # no dual start; this fails if that changes.
    ctrl = CECController(problem, solver="fatrop")
    run_course(problem, ctrl, steps=20)
    assert not ctrl.settings.dual_start and ctrl._warm_lam_x is None
    x0, p = ctrl._warm_x, ctrl.parameters(20, np.array([0.1, 1.2, 2.0]))
    rng = np.random.default_rng(0)
    out = []
    for lam_x, lam_g in ((np.zeros(ctrl.nlp.nx), np.zeros(ctrl.nlp.ng)),
                         (rng.normal(size=ctrl.nlp.nx), rng.normal(size=ctrl.nlp.ng))):
        res = ctrl.nlp.call(x0=x0, p=p, lam_x0=lam_x, lam_g0=lam_g)
        out.append((res["x"].copy(), ctrl.nlp.call.stats()["iter_count"]))
    np.testing.assert_array_equal(out[0][0], out[1][0])
    assert out[0][1] == out[1][1]
    # ipopt does take duals: its controller keeps the shifted multipliers.
    ip = CECController(problem, solver="ipopt")
    ip(0, np.array([1.5, 0.0, math.pi / 2]))
    assert ip.settings.dual_start and ip._warm_lam_g is not None and np.any(ip._warm_lam_g != 0)


# --------------------------------------------------------------------------- fallbacks


def test_forced_failure_uses_user_fallback_and_never_crashes(problem):
    calls = []

    def fb(k, state):
        calls.append(k)
        return 0.3, -0.2

    ctrl = CECController(problem, solver="ipopt", max_iter=1, fallback=fb)
    roll = run_course(problem, ctrl, steps=12)
    assert ctrl.n_fallbacks == 12 and len(calls) == 12
    assert all(not r["success"] and r["fallback"] == "user" for r in ctrl.log)
    np.testing.assert_allclose(roll.controls, [(0.3, -0.2)] * 12)
    assert ctrl.last_plan is None


def test_infeasible_margin_falls_back_to_default(problem):
    # A hard 4 m margin around each disc leaves no free space: every solve is infeasible.
    ctrl = CECController(problem, solver="fatrop", obstacle_margin=4.0, soft_penalty=None, max_iter=30)
    roll = run_course(problem, ctrl, steps=5)
    assert ctrl.n_fallbacks == 5
    assert all(r["fallback"] == "default" for r in ctrl.log)
    np.testing.assert_allclose(roll.controls, 0.0)


def test_solver_exception_falls_back_to_shifted_plan(problem):
    ctrl = CECController(problem, solver="fatrop")
    x = np.array([1.5, 0.0, np.pi / 2])
    ctrl(0, x)
    plan = ctrl.last_plan
    assert plan.success

    def broken(*args, **kwargs):
        raise RuntimeError("solver exploded")

    ctrl.nlp = dataclasses.replace(ctrl.nlp, call=broken)
    for j in range(1, ctrl.horizon):
        v, w = ctrl(j, x)
        np.testing.assert_allclose((v, w), plan.controls[j], atol=1e-7)  # the fallback clips to U
        assert ctrl.log[-1]["fallback"] == "plan" and "exploded" in ctrl.log[-1]["status"]
    # plan exhausted, no user fallback: safe default
    assert ctrl(ctrl.horizon, x) == (0.0, 0.0)
    assert ctrl.log[-1]["fallback"] == "default"
    assert ctrl.n_fallbacks == ctrl.horizon


def test_error_raised_inside_the_solver_call_is_caught_and_falls_back(problem):
    # error_on_fail makes casadi raise from within the buffered evaluation itself.
    ctrl = CECController(problem, solver="ipopt", max_iter=2, solver_options={"error_on_fail": True})
    x = np.array([1.5, 0.0, np.pi / 2])
    assert ctrl(0, x) == (0.0, 0.0)
    rec = ctrl.log[-1]
    assert not rec["success"] and rec["status"].startswith("exception: RuntimeError")
    assert rec["fallback"] == "default" and ctrl.n_fallbacks == 1


# --------------------------------------------------------------------------- terminal cost from a table


def _synthetic_table(T=4, X=3, Y=4, H=6, seed=0):
    rng = np.random.default_rng(seed)
    axes = (np.arange(T), np.linspace(-1.0, 1.0, X), np.linspace(-0.5, 1.0, Y),
            -math.pi + 2 * math.pi / H * np.arange(H))
    return types.SimpleNamespace(value=rng.uniform(0, 10, (T, X, Y, H)).astype(np.float32), axes=axes)


def _feature_quadratic_table(g, Hm, T=3, n=9, H=24):
    """Table of ``V = g.f + f' Hm f / 2`` in the fit's features ``f = (ex, ey, sin eth, 1 - cos eth)``."""
    xs, ys = np.linspace(-1.0, 1.0, n), np.linspace(-0.8, 1.2, n)
    ths = -math.pi + 2 * math.pi / H * np.arange(H)
    _, XX, YY, TH = np.meshgrid(np.arange(T), xs, ys, ths, indexing="ij")
    F = np.stack(QuadraticTableTerminal.features(XX, YY, TH), -1)
    value = F @ g + 0.5 * np.einsum("...i,ij,...j->...", F, Hm, F)
    return types.SimpleNamespace(value=value, axes=(np.arange(T), xs, ys, ths))


@pytest.mark.parametrize("radius", [1, 2, 3])
def test_quadratic_terminal_reproduces_a_quadratic_table(radius):
    # V is exactly a convex quadratic in (ex, ey): the local fit must return it (up to the constant the
    # NLP does not need), wherever it is centred: off-node guesses, near the grid's edge, across the
    # theta seam. Radius 1 sees only 3 headings, fewer than the heading monomials: its least-norm fit,
    # made PSD, is only close (1e-2 relative).
    rng = np.random.default_rng(radius)
    A = rng.normal(size=(2, 2))
    g, Hm = np.zeros(4), np.zeros((4, 4))
    g[:2], Hm[:2, :2] = rng.normal(size=2), A @ A.T + 0.1 * np.eye(2)
    tab = _feature_quadratic_table(g, Hm)
    term = QuadraticTableTerminal(tab, radius=radius)
    e_sym, p_sym = ca.SX.sym("e", 3), ca.SX.sym("p", term.n_params)
    f = ca.Function("f", [e_sym, p_sym], [term.expr(e_sym, p_sym)])

    def vq(e):
        fe = np.array(QuadraticTableTerminal.features(*e))
        return g @ fe + 0.5 * fe @ Hm @ fe

    for guess in ([0.1, 0.2, 0.3], [0.93, -0.75, 3.1], [-0.4, 1.0, -3.0]):
        tp = term.parameters(1, np.array(guess))
        assert tp.shape == (term.n_params,)
        assert float(f(guess, tp)) == pytest.approx(0.0, abs=1e-9)
        xs, ys, ths = tab.axes[1:]
        i = int(np.clip(np.rint((guess[0] - xs[0]) / (xs[1] - xs[0])), radius, xs.size - 1 - radius))
        j = int(np.clip(np.rint((guess[1] - ys[0]) / (ys[1] - ys[0])), radius, ys.size - 1 - radius))
        l = int(np.rint((guess[2] - ths[0]) / (ths[1] - ths[0])))
        tol = 1e-6 if radius >= 2 else 1e-2
        nodes = [[xs[i + a], ys[j - a], ths[(l + a) % ths.size]] for a in (-radius, 0, radius)]  # seen by the fit
        for e in [*nodes, [guess[0] + 0.05, guess[1] - 0.1, guess[2] + 0.2], [0.0, 0.0, 0.0], [0.7, -0.3, 2.0]]:
            assert float(f(e, tp)) == pytest.approx(vq(e) - vq(guess), rel=tol, abs=tol)


def test_quadratic_terminal_follows_heading_terms_near_the_guess():
    # With heading terms the fit is not unique (sin^2 + (1 - cos)^2 = 2 (1 - cos)) and the PSD
    # projection of the least-norm fit can drop a little curvature: close, not exact, near the guess.
    rng = np.random.default_rng(7)
    A = rng.normal(size=(4, 4))
    g, Hm = rng.normal(size=4), A @ A.T + 0.1 * np.eye(4)
    tab = _feature_quadratic_table(g, Hm)
    term = QuadraticTableTerminal(tab, radius=2)
    e_sym, p_sym = ca.SX.sym("e", 3), ca.SX.sym("p", term.n_params)
    f = ca.Function("f", [e_sym, p_sym], [term.expr(e_sym, p_sym)])
    V = lambda e: g @ np.array(term.features(*e)) + 0.5 * np.array(term.features(*e)) @ Hm @ np.array(  # noqa: E731
        term.features(*e))
    guess = np.array([0.1, 0.2, 0.3])
    tp = term.parameters(0, guess)
    for e in ([0.15, 0.1, 0.5], [0.0, 0.3, 0.1], [0.2, 0.2, 0.3]):
        assert float(f(e, tp)) == pytest.approx(V(e) - V(guess), rel=0.05, abs=0.01)


def test_quadratic_terminal_projects_the_hessian_onto_the_psd_cone():
    # A concave table: the fitted Hessian must be PSD (so the NLP's terminal cost stays convex in f).
    tab = _feature_quadratic_table(np.zeros(4), -np.eye(4))
    term = QuadraticTableTerminal(tab, radius=1)
    tp = term.parameters(0, np.array([0.2, 0.1, 0.5]))
    Hm = tp[8:24].reshape(4, 4, order="F")
    np.testing.assert_allclose(Hm, Hm.T, atol=1e-12)
    assert np.linalg.eigvalsh(Hm).min() >= -1e-9


def test_quadratic_terminal_rejects_a_radius_that_does_not_fit():
    tab = _feature_quadratic_table(np.zeros(4), np.eye(4), n=5)
    QuadraticTableTerminal(tab, radius=2)
    for bad in (0, 3, 1.5, -1):
        with pytest.raises(ValueError, match="radius"):
            QuadraticTableTerminal(tab, radius=bad)


def test_backoff_grows_the_soft_margin_with_the_stage(problem):
    ctrl = CECController(problem, solver="fatrop", obstacle_margin=0.05, backoff=2.5)
    sxy = problem.sigma[0]
    for t in range(1, ctrl.horizon + 1):
        assert ctrl.margin(t) == pytest.approx(0.05 + 2.5 * sxy * np.sqrt(t))
    # The NLP's obstacle bounds are the grown discs, stage by stage.
    rad = problem.obstacles[0].radius
    lbs = {s: ctrl.nlp.lbg[j] for j, (s, kind, i) in enumerate(ctrl.nlp.g_labels) if kind == "path" and i == 0}
    assert sorted(lbs) == list(range(1, ctrl.horizon + 1))
    for t, lb in lbs.items():
        assert lb == pytest.approx((rad + ctrl.margin(t)) ** 2)
    with pytest.raises(ValueError, match="backoff"):
        CECController(problem, backoff=-1.0)


def test_a_call_that_does_not_follow_the_last_one_starts_cold(problem):
    ctrl = CECController(problem, solver="fatrop")
    x = np.array([1.5, 0.0, np.pi / 2])
    first = ctrl(0, x)
    ctrl(1, x)
    assert ctrl._warm_x is not None
    # k back at 0 (a new run): same answer as the very first, cold call.
    again = ctrl(0, x)
    np.testing.assert_allclose(again, first, atol=1e-9)
    assert ctrl.log[-1]["iter"] == ctrl.log[0]["iter"]


@pytest.mark.parametrize("solver", SOLVERS)
def test_buffered_solve_equals_a_plain_casadi_call(problem, solver):
    # The controller solves through a FunctionBuffer on arrays bound once (bounds written at build);
    # a plain nlpsol call with every input given must find the same point.
    problem = problem.replace(smoothing=0.05)  # sqpmethod's cold solves need the rounder norm cost
    ctrl = CECController(problem, solver=solver)
    run_course(problem, ctrl, steps=8)
    assert ctrl.log[-1]["success"]  # (sqpmethod's first cold solves hit its iteration limit)
    x0, p = ctrl._warm_x, ctrl.parameters(8, np.array([0.3, 1.4, 2.2]))
    lam_x, lam_g = ((ctrl._warm_lam_x, ctrl._warm_lam_g) if ctrl.settings.dual_start
                    else (np.zeros(ctrl.nlp.nx), np.zeros(ctrl.nlp.ng)))
    plain = ctrl.nlp.solver(x0=x0, p=p, lbx=ctrl.nlp.lbx, ubx=ctrl.nlp.ubx, lbg=ctrl.nlp.lbg, ubg=ctrl.nlp.ubg,
                         lam_x0=lam_x, lam_g0=lam_g)
    buffered = ctrl.nlp.call(x0=x0, p=p, lam_x0=lam_x, lam_g0=lam_g)
    for name in ("x", "f", "g", "lam_x", "lam_g"):
        np.testing.assert_allclose(buffered[name], np.asarray(plain[name]).ravel(), rtol=1e-9, atol=1e-12)


def test_controller_survives_pickle_and_deepcopy(problem):
    # Users copy controllers into worker processes; the solver's FunctionBuffer is rebuilt on load.
    import copy
    import pickle

    ctrl = CECController(problem)
    x = np.array([1.5, 0.0, math.pi / 2])
    ctrl(0, x)
    for clone in (pickle.loads(pickle.dumps(ctrl)), copy.deepcopy(ctrl)):
        assert clone(1, x) == ctrl(1, x) and clone.log[-1]["success"]
        ctrl.reset()
        ctrl(0, x)


def test_split_box_fit_adds_the_exact_norm_cost_to_a_fitted_smooth_rest(problem):
    # V = state cost (the kinked norm) + a convex quadratic in (ex, ey): with split_state_cost the box
    # fit sees only the quadratic (plus the multilinear interpolation error of the kink between
    # nodes), and the terminal is the exact state cost plus that quadratic, kink included.
    from gpi_jax import Grid

    g, Hm = np.zeros(4), np.zeros((4, 4))
    g[:2], Hm[:2, :2] = (0.3, -0.2), np.array([[2.0, 0.4], [0.4, 1.0]])
    grid = Grid(nx=41, ny=41, nth=41, extent=1.0)
    _, xs, ys, ths = grid.axes()
    _, XX, YY, TH = np.meshgrid(np.arange(problem.ref_period), xs, ys, ths, indexing="ij")
    F = np.stack(QuadraticTableTerminal.features(XX, YY, TH), -1)
    smooth = F @ g + 0.5 * np.einsum("...i,ij,...j->...", F, Hm, F)
    tab = types.SimpleNamespace(value=pb.state_cost(problem, XX, YY, TH) + smooth, axes=(np.arange(100), xs, ys, ths))
    with pytest.raises(ValueError, match="split_state_cost needs the problem"):
        QuadraticTableTerminal(tab, box=(0.2, 0.2, 0.3), split_state_cost=True)
    term = QuadraticTableTerminal.__new__(QuadraticTableTerminal)
    QuadraticTableTerminal.__init__(term, tab, box=(0.2, 0.2, 0.3))
    term.problem, term.split, term.clearance = problem, True, None  # a synthetic table has no check_table
    e_sym, p_sym = ca.SX.sym("e", 3), ca.SX.sym("p", term.n_params)
    f = ca.Function("f", [e_sym, p_sym], [term.expr(e_sym, p_sym)])
    guess = np.array([0.1, -0.05, 0.02])
    tp = term.parameters(3, guess)

    def exact(e):
        fe = np.array(QuadraticTableTerminal.features(*e))
        return float(pb.state_cost(problem, *e)) + g @ fe + 0.5 * fe @ Hm @ fe

    base = float(f(guess, tp)) - exact(guess)
    for de in ([0.0, 0.0, 0.0], [0.15, 0.0, 0.0], [-0.1, 0.12, 0.0], [0.0, 0.0, 0.25], [-0.1, 0.05, -0.2]):
        e = guess + de
        assert float(f(e, tp)) - base == pytest.approx(exact(e), abs=0.02)  # the kink interpolated at h = 0.05


def test_a_solve_past_the_limit_keeps_its_solver_and_the_next_call_solves(problem, monkeypatch):
    # Only the first solve is held: while it still runs, the next call must solve with a new solver
    # (the old code fell back on every call until the held solve ended).
    import threading

    ctrl = CECController(problem, time_limit=0.2)
    release, real, held_nlp = threading.Event(), ctrl._solve_now, []

    def first_held(*args):
        if not held_nlp:
            held_nlp.append(ctrl.nlp)
            release.wait(60)
        return real(*args)

    monkeypatch.setattr(ctrl, "_solve_now", first_held)
    x = np.array([1.5, 0.0, np.pi / 2])
    ctrl(0, x)
    assert ctrl.log[-1]["status"].startswith("time limit") and ctrl.nlp is not held_nlp[0]
    ctrl(1, x)
    still_held = not release.is_set()
    release.set()
    assert still_held and ctrl.log[-1]["success"] and ctrl.log[-1]["fallback"] is None
    assert [r["limit"] for r in ctrl.log] == [True, False]


def test_a_time_limit_falls_back_and_never_blocks(problem, monkeypatch):
    # The solve is held until the test releases it: every call must come back while it is still
    # running (a call that waited would never return, and the thread below would stay alive).
    import pickle
    import threading

    ctrl = CECController(problem, time_limit=0.05)
    release, entered, real = threading.Event(), threading.Event(), ctrl._solve_now
    first_nlp = ctrl.nlp

    def held(*args):
        entered.set()
        release.wait(60)
        return real(*args)

    monkeypatch.setattr(ctrl, "_solve_now", held)
    x = np.array([1.5, 0.0, np.pi / 2])
    answers = []
    caller = threading.Thread(target=lambda: answers.extend(ctrl(k, x) for k in range(5)), daemon=True)
    caller.start()
    caller.join(60)
    still_running = not release.is_set() and entered.is_set()
    release.set()
    assert not caller.is_alive() and still_running and len(answers) == 5
    for v, w in answers:
        assert problem.v_bounds[0] <= v <= problem.v_bounds[1] and problem.w_bounds[0] <= w <= problem.w_bounds[1]
    assert all(r["fallback"] is not None for r in ctrl.log)
    assert any("time limit" in r["status"] for r in ctrl.log)
    assert any("solver busy" in r["status"] for r in ctrl.log)  # later calls did not wait for it either
    # The first MAX_STRAYS calls past the limit were left to their solvers, each next call solving with a
    # new one; then the calls fell back at once.
    assert [r["status"].split(" (")[0] for r in ctrl.log] == ["time limit 0.05 s"] * (MAX_STRAYS + 1) + \
        ["solver busy"] * (4 - MAX_STRAYS)
    assert ctrl.nlp is not first_nlp
    assert [r["limit"] for r in ctrl.log] == [True] * (MAX_STRAYS + 1) + [False] * (4 - MAX_STRAYS)
    while ctrl._deadline.busy:
        time.sleep(0.01)
    monkeypatch.setattr(ctrl, "_solve_now", real)
    ctrl.settings = ctrl.settings.replace(time_limit=5.0)
    ctrl(5, x)
    assert ctrl.log[-1]["success"]
    assert pickle.loads(pickle.dumps(ctrl))(6, x) is not None  # a copy gets a worker of its own
    with pytest.raises(ValueError, match="time_limit"):
        CECController(problem, time_limit=0.0)


@pytest.mark.parametrize(("kw", "match"), [
    (dict(backoff=-1.0), "backoff"), (dict(time_limit=0.0), "time_limit"), (dict(horizon=0), "horizon"),
    (dict(horizon=2.5), "horizon"), (dict(hard_margin=0.1), "hard_margin"), (dict(solver="snopt"), "solver"),
    (dict(shooting="double"), "shooting"), (dict(solver="fatrop", shooting="single"), "fatrop"),
    (dict(default_control=(1.0,)), "default_control"), (dict(obstacle_margin=float("nan")), "obstacle_margin"),
])
def test_cec_settings_refuse_bad_values_by_name(kw, match):
    from cec import CECSettings

    with pytest.raises(ValueError, match=match):
        CECSettings(**kw)


def test_cec_controller_takes_settings_or_their_fields(problem):
    from cec import CECSettings

    with pytest.raises(TypeError, match="safety_margin"):  # the CEC's margin is obstacle_margin now
        CECController(problem, safety_margin=0.1)
    with pytest.raises(TypeError, match="CECSettings"):
        CECController(problem, {"horizon": 5})
    ctrl = CECController(problem, CECSettings(horizon=4, solver="ipopt"), max_iter=7)
    assert ctrl.settings == CECSettings(horizon=4, solver="ipopt", max_iter=7) and ctrl.horizon == 4
    assert hash(ctrl.settings) == hash(CECSettings(horizon=4, solver="ipopt", max_iter=7))
