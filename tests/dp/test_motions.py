"""Every built-in motion through the transition model: moments against Monte Carlo of the true dynamics,
brute-force value iteration, the coupled layout, and refusals of non-finite moves."""

from __future__ import annotations

import itertools
import math

import jax.numpy as jnp
import numpy as np
import pytest
from conftest import monte_carlo_error_successor

from gpi_jax import Grid, Problem, SolverSettings, build_model, solve_model
from gpi_jax import problem as pb
from gpi_jax.dp.bellman import improve_step
from gpi_jax.dp.box import cheaper_step, improve_step_box
from gpi_jax.dp.kernels import gauss_hermite

MOTION_KW = {
    "unicycle": {},
    "unicycle_exact": {},
    "bicycle": {"w_bounds": (-0.5, 0.5), "wheelbase": 0.4},
    "dubins": {"speed": 0.6},
}


def _grid(p: Problem, **kw) -> Grid:
    nv = 1 if p.n_controls == 1 else 3
    return Grid.for_problem(p, **{"nx": 21, "nth": 21, "nv": nv, "nw": 3, "extent": (1.5, 1.5), **kw})


@pytest.fixture(scope="module", params=list(MOTION_KW))
def motion_model(request):
    p = Problem(motion=request.param, **MOTION_KW[request.param])
    g = _grid(p)
    return p, g, build_model(p, g)


def _kernels(m, k, l, iv, iw, nw):
    """The x, y, heading kernels of control ``(iv, iw)`` in either layout."""
    ixy, ith = (iv * nw + iw,) * 2 if m.coupled else (iv, iw)
    return ((int(m.sx[k, l, ixy]), np.asarray(m.kx[k, l, ixy], float)),
            (int(m.sy[k, l, ixy]), np.asarray(m.ky[k, l, ixy], float)),
            (int(m.st[k, l, ith]), np.asarray(m.kt[k, l, ith], float)))


def test_the_layout_follows_what_each_motion_couples(motion_model):
    p, g, m = motion_model
    assert m.coupled == (p.motion in ("unicycle_exact", "bicycle"))
    A = g.n_controls
    assert m.kx.shape[2] == (A if m.coupled else g.nv) and m.kt.shape[2] == (A if m.coupled else g.nw)
    for kern in (m.kx, m.ky, m.kt):
        np.testing.assert_allclose(np.asarray(kern).sum(-1), 1.0, atol=1e-6)


@pytest.mark.parametrize("case", range(4))
def test_successor_moments_match_monte_carlo_for_each_motion(motion_model, case):
    p, g, m = motion_model
    T, X, Y, H = g.shape
    rng = np.random.default_rng(99 + case)
    k, l = int(rng.integers(0, T)), int(rng.integers(0, H))
    iv, iw = g.nv - 1, int(rng.integers(0, g.nw))  # the fastest speed: the largest moves
    _, xs, ys, ths = g.axes()
    vs, ws = g.control_axes(p)
    (sx, kx), (sy, ky), (s_t, kt) = _kernels(m, k, l, iv, iw, g.nw)
    i, j = X // 2, Y // 2
    xn, yn = xs[i + sx + np.arange(kx.size)], ys[j + sy + np.arange(ky.size)]
    mx, my = (kx * xn).sum(), (ky * yn).sum()
    vx, vy = (kx * (xn - mx) ** 2).sum(), (ky * (yn - my) ** 2).sum()
    n = l + s_t + np.arange(kt.size)
    dn = ths[n % H] + 2 * math.pi * (n // H) - ths[l]
    mt, vt = (kt * dn).sum(), (kt * (dn - (kt * dn).sum()) ** 2).sum()

    N = 200_000
    ex, ey, et = monte_carlo_error_successor(p, k, (xs[i], ys[j], ths[l]), (vs[iv], ws[iw]), rng, N)
    se = lambda a: a.std() / math.sqrt(N)  # noqa: E731
    assert abs(mx - ex.mean()) <= 4 * se(ex) + 1e-6
    assert abs(my - ey.mean()) <= 4 * se(ey) + 1e-6
    assert abs(mt - et.mean()) <= 4 * se(et) + 1e-6
    hx, hy, _ = g.spacing
    ht = float(np.max(np.diff(dn)))  # the widest gap among the destination headings (concentrated axis)
    # Linear interpolation keeps the mean and adds between 0 and h^2 / 4 of variance.
    for var, mc, h in ((vx, ex.var(), hx), (vy, ey.var(), hy), (vt, et.var(), ht)):
        assert mc * 0.95 <= var <= (mc + h * h / 4) * 1.05


def _corners(f: float) -> tuple[tuple[int, float], tuple[int, float]]:
    """The two nodes around fractional index ``f`` and their linear weights."""
    lo = math.floor(f)
    return (lo, 1.0 - (f - lo)), (lo + 1, f - lo)


def _brute_force_value(p: Problem, g: Grid, tol: float = 1e-10) -> np.ndarray:
    """Value iteration on a dense P built from the problem alone: tensor Gauss-Hermite points around
    ``error_step``'s mean, multilinear weights on the nodes (x, y clamped, heading periodic)."""
    T, X, Y, H = g.shape
    _, xs, ys, ths = g.axes()
    hx, hy, ht = g.spacing
    ctrl = g.controls(p)
    A, S = len(ctrl), g.n_states
    z, wq = gauss_hermite(1.0, 3)
    P = np.zeros((S * A, S))
    cost = np.zeros(S * A)
    for s in range(S):
        k, i, j, l = np.unravel_index(s, g.shape)
        for a, (v, w) in enumerate(ctrl):
            mex, mey, met = pb.error_step(p, k, xs[i], ys[j], ths[l], v, w)
            row = s * A + a
            cost[row] = pb.stage_cost(p, xs[i], ys[j], ths[l], v, w)
            kn = (k + 1) % T
            rx, ry, _ = pb.reference(p, kn)
            for zx, wx in zip(z, wq, strict=True):
                for zy, wy in zip(z, wq, strict=True):
                    for zt, wt in zip(z, wq, strict=True):
                        fx = (mex + p.sigma[0] * zx - xs[0]) / hx
                        fy = (mey + p.sigma[1] * zy - ys[0]) / hy
                        ft = (met + p.sigma[2] * zt - ths[0]) / ht
                        for (cx, px_), (cy, py_), (ct, pt_) in itertools.product(*map(_corners, (fx, fy, ft))):
                            prob = wx * wy * wt * px_ * py_ * pt_
                            ii, jj, ll = min(max(cx, 0), X - 1), min(max(cy, 0), Y - 1), ct % H
                            if pb.collides(p, xs[ii] + rx, ys[jj] + ry, margin=p.safety_margin):
                                cost[row] += p.collision_cost * prob
                            P[row, np.ravel_multi_index((kn, ii, jj, ll), g.shape)] += prob
    V = np.zeros(S)
    while True:
        new = (cost + p.gamma * (P @ V)).reshape(S, A).min(1)
        if np.abs(new - V).max() <= tol:
            return new.reshape(g.shape)
        V = new


@pytest.mark.parametrize("name", ["bicycle", "unicycle_exact"])
def test_brute_force_value_iteration_on_a_tiny_grid(name):
    kw = dict(MOTION_KW[name], ref_period=3, obstacles=((0.9, 0.0, 0.3),), gamma=0.8)
    p = Problem(**kw)
    g = Grid.for_problem(p, nx=5, ny=5, nth=6, nv=2, nw=3, extent=(1.0, 1.0), theta_concentration=0.0)
    want = _brute_force_value(p, g)
    res = solve_model(build_model(p, g), SolverSettings(tol=1e-6, max_iter=2000))
    assert res.converged
    np.testing.assert_allclose(np.asarray(res.value), want, atol=2e-5 * np.abs(want).max())


def test_a_coupled_model_takes_the_pair_step_and_the_box_order_refuses_it():
    p = Problem(motion="bicycle", **{k: v for k, v in MOTION_KW["bicycle"].items()})
    g = _grid(p, nx=9, nth=9)
    m = build_model(p, g)
    assert cheaper_step(m) is improve_step
    with pytest.raises(ValueError, match="coupled"):
        improve_step_box(m, jnp.zeros(g.shape[1:]), jnp.int32(0))


def test_a_noise_that_grows_with_speed_couples_only_where_it_must():
    grow = lambda v, w, xp: (0.02 + 0.04 * v, 0.02 + 0.04 * v, 0.004 + 0.0 * v)  # noqa: E731
    p = Problem(sigma=grow)
    g = _grid(p, nx=9, nth=9)
    m = build_model(p, g)
    assert not m.coupled  # x, y kernels per v, heading kernel per w: still factored
    hx = g.spacing[0]

    def var(iv):  # the x kernel's variance [m^2]
        kern = np.asarray(m.kx[0, 0, iv], float)
        n = np.arange(kern.size) * hx
        return (kern * (n - (kern * n).sum()) ** 2).sum()

    # The faster control spreads wider: by the noise's growth, give or take the interpolation's h^2 / 4.
    assert var(g.nv - 1) - var(0) >= (0.06**2 - 0.02**2) - hx * hx / 4
    turn = Problem(sigma=lambda v, w, xp: (0.04, 0.04, 0.004 + 0.01 * v))
    assert build_model(turn, _grid(turn, nx=9, nth=9)).coupled  # heading noise of the speed


@pytest.mark.parametrize("bad", [
    lambda th, u1, u2, dt, xp: (dt * u1 / u2, dt * u1 * xp.sin(th), dt * u2),  # divides by w = 0
    lambda th, u1, u2, dt, xp: (dt * u1 * xp.cos(th), xp.sqrt(u2 - 2.0), dt * u2),  # nan
])
def test_non_finite_motion_outputs_are_refused(bad):
    with pytest.raises(ValueError, match="non-finite"):
        Problem(motion=bad)


def test_a_motion_finite_on_the_samples_but_not_on_the_grid_is_refused_at_build_model():
    def spiky(th, u1, u2, dt, xp):
        # infinite exactly at the grid's w node 0.1, which the Problem's samples miss
        return dt * u1 * xp.cos(th), dt * u1 * xp.sin(th), dt * u2 + 0.0 / (xp.abs(u2 - 0.1) > 1e-12)

    p = Problem(motion=spiky)
    g = Grid.for_problem(p, nx=5, nth=6, nv=2, nw=21)
    with pytest.raises(ValueError, match="non-finite dth"):
        build_model(p, g)


def test_dubins_needs_one_speed_node_and_ignores_the_first_control():
    p = Problem(motion="dubins", speed=0.6)
    with pytest.raises(ValueError, match="nv=1"):
        Grid.for_problem(p, nx=5, nth=6, nv=3).check(p)
    g = Grid.for_problem(p, nx=5, nth=6, nv=1, nw=5)
    v, _ = g.control_axes(p)
    assert v.tolist() == [p.safe_control[0]]
    a = pb.motion(p, 0.0, 0.0, 0.3, 0.0, 0.2)
    b = pb.motion(p, 0.0, 0.0, 0.3, 1.0, 0.2)
    assert a == b and a[0] == pytest.approx(0.5 * 0.6 * math.cos(0.3))
