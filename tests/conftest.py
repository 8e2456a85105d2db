"""Shared fixtures and independent reference implementations for the test suite.

The reference implementations here are deliberately naive (explicit Python
loops, float64, formulas written out from ``docs/problem.md``) so that they
share as little code as possible with the package under test.
"""

from __future__ import annotations

import math
import os
import pathlib
import sys
import tempfile

import numpy as np
import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

# The solve CLI caches compiled code under $XDG_CACHE_HOME; keep the tests' (and their
# subprocesses') out of the user's own cache.
os.environ["XDG_CACHE_HOME"] = tempfile.mkdtemp(prefix="gpi_jax_test_cache_")

import jax  # noqa: E402

# float32 is the package's working precision; keep JAX's default (x64 off).
jax.config.update("jax_enable_x64", False)

from hypothesis import settings as hyp_settings  # noqa: E402

# JAX traces/compiles on first call, so per-example deadlines are meaningless.
hyp_settings.register_profile("gpi", deadline=None, max_examples=25, derandomize=False)
hyp_settings.load_profile("gpi")

from gpi_jax import Grid, Problem, build_model  # noqa: E402
from gpi_jax.problem import reference  # noqa: E402

TINY_GRID_KW = dict(nx=5, ny=5, nth=6, nv=3, nw=3, extent=(0.6, 0.6))

# A 4-step reference with the default 2 m amplitude jumps ~2.8 m per step, so on a +-0.6 m grid
# every successor is clamped into one corner and no transition ever reaches an obstacle: a
# degenerate test case. With a 0.3 m amplitude the reference moves ~0.4 m per step (comparable
# to dt * v_max = 0.5 m), some successors are clamped and some are not, and the obstacle and the
# map border below are hit with probabilities strictly between 0 and 1.
# The cost is pinned (the quadratic kind and its weights, not the tuned defaults) so that values
# stay ~1e2-1e3, where float32 resolves the tolerances these tests ask for, and so that the brute
# force below can write the cost out independently.
TINY_PROBLEM_KW = dict(cost="quadratic", ref_period=4, ref_amplitude=(0.3, 0.3), obstacles=((0.5, 0.4, 0.25),),
                       map_bounds=(-3.0, 0.8, -3.0, 3.0), Q=10.0, R=(1.0, 0.1), q=10.0, collision_cost=200.0,
                       safety_margin=0.025)


@pytest.fixture(scope="session")
def tiny_problem() -> Problem:
    return Problem(**TINY_PROBLEM_KW)


@pytest.fixture(scope="session")
def tiny_grid(tiny_problem) -> Grid:
    return Grid.for_problem(tiny_problem, **TINY_GRID_KW)


@pytest.fixture(scope="session")
def tiny_model(tiny_problem, tiny_grid):
    return build_model(tiny_problem, tiny_grid)


# --------------------------------------------------------------------------- #
# Independent reference implementations
# --------------------------------------------------------------------------- #

def random_tables(model, seed: int, *, with_src: bool):
    """``(value, policy, src)`` drawn for a block test: ``value``, ``src`` ``[T, X, Y, H]`` float32 in
    [0, 50), ``policy`` valid control indices; ``src`` is ``None`` unless ``with_src``."""
    shape = (model.occupancy.shape[0], *model.state_cost.shape)
    rng = np.random.default_rng(seed)
    value = rng.uniform(0, 50, shape).astype(np.float32)
    policy = rng.integers(0, model.control_cost.size, shape).astype(np.int32)
    src = rng.uniform(0, 50, shape).astype(np.float32) if with_src else None
    return value, policy, src


def monte_carlo_error_successor(problem: Problem, k: int, e, u, rng, n: int = 200_000):
    """``n`` draws of the true (world) successor of error ``e = (ex, ey, eth)`` under ``u = (v, w)`` at step ``k``:
    the world motion from ``e + r_k`` with the noise, re-expressed against ``r_{k+1}``.

    Returns:
        ``(ex [n], ey [n], deth [n])``, ``deth`` the heading error's change, wrapped.
    """
    from gpi_jax import problem as pb

    noise = rng.normal(0.0, 1.0, (3, n)) * np.asarray(problem.sigma)[:, None]
    rx0, ry0, a0 = pb.reference(problem, k)
    rx1, ry1, a1 = pb.reference(problem, k + 1)
    px, py, th = pb.motion(problem, e[0] + rx0, e[1] + ry0, e[2] + a0, u[0], u[1], noise=tuple(noise))
    return px - rx1, py - ry1, pb.wrap_angle(pb.wrap_angle(th - a1) - e[2])


def outside_free_space(problem: Problem, px: float, py: float, margin: float = 0.0) -> bool:
    """Written out from docs/problem.md: outside the map or strictly inside a disc (both grown by ``margin``)."""
    xmin, xmax, ymin, ymax = problem.map_bounds
    if px < xmin + margin or px > xmax - margin or py < ymin + margin or py > ymax - margin:
        return True
    for cx, cy, r in problem.obstacles:
        if (px - cx) ** 2 + (py - cy) ** 2 < (r + margin) ** 2:
            return True
    return False


def brute_force_mdp(problem: Problem, grid: Grid, model):
    """Dense ``P [S*A, S]`` and ``cost [S*A]`` from explicit loops over the model's kernel taps.

    Semantics taken from the ``TransitionModel`` docstring and ``grid.EDGE_RULES``:
    x, y successor indices clamped to the grid, eth index modulo H; a successor is
    a collision when the world position of its (clamped) node at step k+1 is
    outside F, or, under ``"penalty"``, when it lies beyond the extent.
    """
    T, X, Y, H = grid.shape
    V, W = grid.nv, grid.nw
    S, A = grid.n_states, grid.n_controls
    sx, sy, st = (np.asarray(a).astype(int) for a in (model.sx, model.sy, model.st))
    kx, ky, kt = (np.asarray(a, dtype=np.float64) for a in (model.kx, model.ky, model.kt))
    Wx, Wy, Wt = kx.shape[-1], ky.shape[-1], kt.shape[-1]
    _, xs, ys, ths = grid.axes()
    vs, ws = grid.control_axes(problem)
    (q00, q01), (q10, q11) = problem.Q
    (r00, r01), (r10, r11) = problem.R
    penalty = grid.edge_rule == "penalty"

    occ = np.zeros((T, X, Y), dtype=bool)
    for k in range(T):
        rx, ry, _ = (float(c) for c in reference(problem, k))
        for i in range(X):
            for j in range(Y):
                occ[k, i, j] = outside_free_space(problem, xs[i] + rx, ys[j] + ry, problem.safety_margin)

    P = np.zeros((S * A, S))
    cost = np.zeros(S * A)
    for k in range(T):
        kn = (k + 1) % T
        for i in range(X):
            for j in range(Y):
                for l in range(H):
                    s = ((k * X + i) * Y + j) * H + l
                    ex, ey, eth = xs[i], ys[j], ths[l]
                    c_state = (q00 * ex * ex + (q01 + q10) * ex * ey + q11 * ey * ey
                               + problem.q * (1.0 - math.cos(eth)) ** 2)
                    for iv in range(V):
                        for iw in range(W):
                            row = s * A + iv * W + iw
                            v, w = vs[iv], ws[iw]
                            c = c_state + r00 * v * v + (r01 + r10) * v * w + r11 * w * w
                            for a in range(Wx):
                                ii = i + sx[k, l, iv] + a
                                out_x = ii < 0 or ii >= X
                                ii = min(max(ii, 0), X - 1)
                                for b in range(Wy):
                                    jj = j + sy[k, l, iv] + b
                                    out_y = jj < 0 or jj >= Y
                                    jj = min(max(jj, 0), Y - 1)
                                    pxy = kx[k, l, iv, a] * ky[k, l, iv, b]
                                    hit = occ[kn, ii, jj] or (penalty and (out_x or out_y))
                                    for cc in range(Wt):
                                        ll = (l + st[k, l, iw] + cc) % H
                                        p = pxy * kt[k, l, iw, cc]
                                        col = ((kn * X + ii) * Y + jj) * H + ll
                                        P[row, col] += p
                                        if hit:
                                            c += problem.collision_cost * p
                            cost[row] = c
    return P, cost, occ


def dense_value_iteration(P: np.ndarray, cost: np.ndarray, gamma: float, n_states: int, n_controls: int,
                          tol: float = 1e-9, max_iter: int = 100_000):
    """Plain float64 Jacobi value iteration to ``||V_{n+1} - V_n||_inf <= tol``."""
    V = np.zeros(n_states)
    for _ in range(max_iter):
        Qsa = (cost + gamma * (P @ V)).reshape(n_states, n_controls)
        V_new = Qsa.min(1)
        if np.max(np.abs(V_new - V)) <= tol:
            V = V_new
            break
        V = V_new
    else:  # pragma: no cover
        raise RuntimeError("reference value iteration did not converge")
    Qsa = (cost + gamma * (P @ V)).reshape(n_states, n_controls)
    return V, Qsa


@pytest.fixture(scope="session")
def tiny_brute(tiny_problem, tiny_grid, tiny_model):
    """Brute-force dense MDP and its float64 optimal value for the tiny clamp grid."""
    P, cost, occ = brute_force_mdp(tiny_problem, tiny_grid, tiny_model)
    V, Qsa = dense_value_iteration(P, cost, tiny_problem.gamma, tiny_grid.n_states, tiny_grid.n_controls)
    return dict(P=P, cost=cost, occ=occ, V=V, Q=Qsa)
