"""The factored Gaussian transition model: 1-D kernels, Monte Carlo moments, CSR export, collisions."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import TINY_GRID_KW, brute_force_mdp, monte_carlo_error_successor, outside_free_space
from hypothesis import given
from hypothesis import strategies as st

from gpi_jax import Grid, Problem, build_model, to_csr
from gpi_jax import problem as pb
from gpi_jax.dp.bellman import q_values_step
from gpi_jax.dp.kernels import kernel_1d, kernel_width
from gpi_jax.dp.transitions import heading_kernel

# --------------------------------------------------------------------------- #
# kernel_1d
# --------------------------------------------------------------------------- #


# Mean positions, standard deviations (node units) and quadrature orders for the kernel properties.
KERNEL_CASES = dict(mu=st.lists(st.floats(-40, 40, allow_subnormal=False), min_size=1, max_size=6),
                    s=st.one_of(st.just(0.0), st.floats(1e-3, 5.0)),
                    quad=st.integers(1, 9))


def _moments(base, weights):
    nodes = base[..., None] + np.arange(weights.shape[-1])
    mean = (weights * nodes).sum(-1)
    var = (weights * (nodes - mean[..., None]) ** 2).sum(-1)
    return mean, var


@given(**KERNEL_CASES)
def test_kernel_1d_rows_mean_variance(mu, s, quad):
    mu = np.asarray(mu, dtype=float)
    base, w, truncated = kernel_1d(mu, s, quad)
    assert base.shape == mu.shape and w.shape[:-1] == mu.shape
    assert np.all(w >= 0)
    np.testing.assert_allclose(w.sum(-1), 1.0, atol=1e-12)
    np.testing.assert_array_equal(truncated, 0.0)
    mean, var = _moments(base, w)
    # Linear interpolation reproduces linear functions and Gauss-Hermite has zero mean: exact mean.
    assert np.all(np.abs(mean - mu) <= 1e-11 * (1 + np.abs(mu)))
    # Variance = s^2 (quadrature, exact for degree 2 when quad >= 2) + E[f (1 - f)] (interpolation,
    # between 0 and 1/4), in node units.
    lo = s * s if (quad >= 2 or s == 0) else 0.0  # a single Gauss-Hermite node is z = 0
    assert np.all(var >= lo - 1e-9)
    assert np.all(var <= s * s + 0.25 + 1e-9)


@pytest.mark.slow
@given(**KERNEL_CASES)
def test_kernel_1d_fixed_width_in_jax_equals_the_numpy_kernel(mu, s, quad):
    import jax
    import jax.numpy as jnp

    mu = np.asarray(mu, dtype=float)
    base, w, _ = kernel_1d(mu, s, quad)
    width = kernel_width(s, quad)
    assert width >= w.shape[-1]
    with jax.enable_x64(True):
        jb, jw, jt = kernel_1d(jnp.asarray(mu), s, quad, xp=jnp, width=width)
    np.testing.assert_array_equal(np.asarray(jb), base)
    np.testing.assert_allclose(np.asarray(jw)[..., :w.shape[-1]], w, atol=1e-12)
    np.testing.assert_array_equal(np.asarray(jw)[..., w.shape[-1]:], 0.0)
    np.testing.assert_array_equal(np.asarray(jt), 0.0)


def test_kernel_1d_refuses_a_fixed_width_with_a_cap():
    with pytest.raises(ValueError, match="width or max_width"):
        kernel_1d(np.array([0.5]), 1.0, 3, max_width=2, width=5)


def test_kernel_1d_exact_on_nodes_and_midpoints():
    base, w, _ = kernel_1d(np.array([3.0, -2.0, 0.5]), 0.0, 3)
    nodes = base[:, None] + np.arange(w.shape[-1])
    dense = {(r, int(n)): p for r in range(3) for n, p in zip(nodes[r], w[r], strict=True) if p > 0}
    assert dense == {(0, 3): 1.0, (1, -2): 1.0, (2, 0): 0.5, (2, 1): 0.5}


def test_kernel_1d_max_width_truncation():
    mu = np.array([0.3, 7.9])
    base, w, truncated = kernel_1d(mu, 3.0, 8)
    assert w.shape[-1] > 3
    base3, w3, tr3 = kernel_1d(mu, 3.0, 8, max_width=3)
    assert w3.shape[-1] == 3
    np.testing.assert_allclose(w3.sum(-1), 1.0, atol=1e-12)
    # the dropped mass is what the best 3-node window of the untruncated row misses
    nodes = base[:, None] + np.arange(w.shape[-1])
    for r in range(2):
        keep = (nodes[r] >= base3[r]) & (nodes[r] < base3[r] + 3)
        assert tr3[r] == pytest.approx(1.0 - w[r][keep].sum(), abs=1e-12)
        assert tr3[r] > 0.05


# --------------------------------------------------------------------------- #
# Monte Carlo against the true (world) dynamics
# --------------------------------------------------------------------------- #

_MC_HEADINGS = {"uniform": {"theta_concentration": 0.0}, "concentrated": {"theta_concentration": 0.8},
                # user nodes: irregular, 2 mrad apart near 0 (the noise's scale), 1.1 rad at the seam
                "user": {"theta_nodes": (-3.1, -2.0, -1.0, -0.4, -0.1, -0.02, -0.004, -0.002, 0.0, 0.002,
                                         0.006, 0.03, 0.12, 0.5, 1.2, 2.0)}}


@pytest.fixture(scope="module", params=list(_MC_HEADINGS))
def mc_model(request):
    p = Problem()
    kw = _MC_HEADINGS[request.param]
    nth = len(kw["theta_nodes"]) if "theta_nodes" in kw else 21
    g = Grid.for_problem(p, nx=21, ny=21, nth=nth, nv=3, nw=3, extent=(1.5, 1.5), **kw)
    return p, g, build_model(p, g)


def test_heading_axes_are_increasing_periodic_and_concentrated():
    uni = Grid(nth=41, theta_concentration=0.0)
    con = Grid(nth=41, theta_concentration=0.75)
    np.testing.assert_allclose(uni.theta_spacing(), 2 * math.pi / 41, rtol=1e-12)
    th, gap = con.theta_axis(), con.theta_spacing()
    assert np.all(gap > 0) and gap.sum() == pytest.approx(2 * math.pi)
    assert th[41 // 2] == 0.0 and np.allclose(th, -th[::-1])  # a node at 0, symmetric
    assert gap.min() == pytest.approx(0.25 * 2 * math.pi / 41, rel=0.03)  # (1 - c) x uniform at 0
    with pytest.raises(ValueError, match="theta_nodes"):
        Grid(nth=3, theta_nodes=(0.0, -1.0, 1.0))
    with pytest.raises(ValueError, match="nth=4"):
        Grid(nth=4, theta_nodes=(-1.0, 0.0, 1.0))
    with pytest.raises(ValueError, match="theta_concentration"):
        Grid(theta_concentration=1.0)


@pytest.mark.parametrize("case", range(8))
def test_successor_moments_match_monte_carlo(mc_model, case):
    p, g, m = mc_model
    T, X, Y, H = g.shape
    rng = np.random.default_rng(1234 + case)
    k = int(rng.integers(0, T))
    l = int(rng.integers(0, H))
    iv = [g.nv - 1, int(rng.integers(0, g.nv))][case % 2]  # half the cases at full speed
    iw = int(rng.integers(0, g.nw))
    _, xs, ys, ths = g.axes()
    vs, ws = g.control_axes(p)
    hx, hy, ht = g.spacing

    sx, kx = int(m.sx[k, l, iv]), np.asarray(m.kx[k, l, iv], np.float64)
    sy, ky = int(m.sy[k, l, iv]), np.asarray(m.ky[k, l, iv], np.float64)
    s_t, kt = int(m.st[k, l, iw]), np.asarray(m.kt[k, l, iw], np.float64)
    # start node (i, j) near the centre such that no successor mass is clamped
    ok = [(i, j) for i in range(X) for j in range(Y)
          if 0 <= i + sx and i + sx + len(kx) - 1 < X and 0 <= j + sy and j + sy + len(ky) - 1 < Y
          and abs(i - X // 2) <= 4 and abs(j - Y // 2) <= 4]
    assert ok
    i, j = ok[int(rng.integers(0, len(ok)))]

    # model successor distribution (product of the three kernels, docstring of TransitionModel)
    xn = xs[i + sx + np.arange(len(kx))]
    yn = ys[j + sy + np.arange(len(ky))]
    joint = kx[:, None] * ky[None, :]
    mx, my = (joint.sum(1) * xn).sum(), (joint.sum(0) * yn).sum()
    cxx = (joint * (xn[:, None] - mx) ** 2).sum()
    cyy = (joint * (yn[None, :] - my) ** 2).sum()
    cxy = (joint * (xn[:, None] - mx) * (yn[None, :] - my)).sum()
    n = l + s_t + np.arange(len(kt))  # destination heading nodes, unwrapped index
    dth_nodes = ths[n % H] + 2 * math.pi * (n // H) - ths[l]  # eth successor relative to the start node
    mt = (kt * dth_nodes).sum()
    ctt = (kt * (dth_nodes - mt) ** 2).sum()

    # Monte Carlo of the true dynamics: world motion from x = e + r_k, re-expressed against r_{k+1}
    N = 200_000
    ex, ey, eth_rel = monte_carlo_error_successor(p, k, (xs[i], ys[j], ths[l]), (vs[iv], ws[iw]), rng, N)

    se = lambda a: a.std() / math.sqrt(N)  # noqa: E731
    assert abs(mx - ex.mean()) <= 4 * se(ex) + 1e-6
    assert abs(my - ey.mean()) <= 4 * se(ey) + 1e-6
    assert abs(mt - eth_rel.mean()) <= 4 * se(eth_rel) + 1e-6
    mc_cov = np.cov(ex, ey)
    # off-diagonal: true covariance is 0 (independent noise, shift by a constant); SE ~ sx sy / sqrt(N)
    assert abs(cxy - mc_cov[0, 1]) <= 4 * math.sqrt(mc_cov[0, 0] * mc_cov[1, 1] / N) + 1e-9
    # Interpolation bound: linear interpolation onto nodes keeps the mean and adds between 0 and
    # h^2/4 of variance per axis (h the node spacing), so the model variance must lie in
    # [sigma^2, sigma^2 + h^2/4]; 5% slack on each side for float32 and the Monte Carlo error.
    # On a non-uniform heading axis h is the widest gap among the destination nodes.
    ht = float(np.max(np.diff(dth_nodes))) if len(kt) > 1 else ht
    for var_model, var_mc, s, h in ((cxx, mc_cov[0, 0], p.sigma[0], hx), (cyy, mc_cov[1, 1], p.sigma[1], hy),
                                    (ctt, eth_rel.var(), p.sigma[2], ht)):
        assert s * s * 0.95 <= var_model <= (s * s + h * h / 4) * 1.05
        assert var_mc * 0.95 <= var_model <= (var_mc + h * h / 4) * 1.05


def test_model_shapes_and_normalisation(mc_model):
    p, g, m = mc_model
    T, X, Y, H = g.shape
    assert m.sx.shape == (T, H, g.nv) and m.kx.shape[:3] == (T, H, g.nv)
    assert m.st.shape == (T, H, g.nw) and m.kt.shape[:3] == (T, H, g.nw)
    assert m.occupancy.shape == (T, X, Y) and m.state_cost.shape == (X, Y, H)
    assert m.control_cost.shape == (g.nv, g.nw)
    for kern in (m.kx, m.ky, m.kt):
        kern = np.asarray(kern, np.float64)
        assert np.all(kern >= 0)
        np.testing.assert_allclose(kern.sum(-1), 1.0, atol=1e-6)
    assert m.truncated_mass == 0.0


# --------------------------------------------------------------------------- #
# CSR export against a brute-force matrix
# --------------------------------------------------------------------------- #

@pytest.fixture(scope="module", params=["clamp", "penalty"])
def tiny_pair(request, tiny_problem):
    g = Grid.for_problem(tiny_problem, **TINY_GRID_KW, edge_rule=request.param)
    m = build_model(tiny_problem, g)
    return g, m, to_csr(g, m), brute_force_mdp(tiny_problem, g, m)


def test_to_csr_is_stochastic(tiny_pair):
    g, _, mdp, _ = tiny_pair
    S, A = g.n_states, g.n_controls
    assert mdp.P.shape == (S * A, S)
    assert mdp.cost.shape == (S * A,)
    assert mdp.P.data.min() >= 0
    np.testing.assert_allclose(np.asarray(mdp.P.sum(1)).ravel(), 1.0, atol=1e-5)
    np.testing.assert_array_equal(mdp.s_indices, np.repeat(np.arange(S), A))
    np.testing.assert_array_equal(mdp.a_indices, np.tile(np.arange(A), S))


def test_to_csr_matches_brute_force(tiny_problem, tiny_pair):
    g, _, mdp, (P_bf, cost_bf, occ_bf) = tiny_pair
    np.testing.assert_allclose(mdp.P.toarray(), P_bf, atol=1e-6)
    np.testing.assert_allclose(mdp.cost, cost_bf, rtol=1e-6, atol=1e-4)
    assert mdp.gamma == tiny_problem.gamma
    # the tiny case exercises collisions: some pairs hit with probability strictly inside (0, 1)
    p_hit = (cost_bf - _collision_free_cost(tiny_problem, g)) / tiny_problem.collision_cost
    assert np.any((p_hit > 1e-3) & (p_hit < 1 - 1e-3))


def _collision_free_cost(problem, grid):
    p0 = problem.replace(collision_cost=0.0)
    return brute_force_mdp(p0, grid, build_model(p0, grid))[1]


def test_penalty_rule_charges_mass_beyond_extent():
    # No obstacles and a huge map: the only collisions are the penalty rule's.
    p = Problem(ref_period=4, ref_amplitude=(0.3, 0.3), obstacles=(), map_bounds=(-50, 50, -50, 50),
                collision_cost=123.0)
    out = {}
    for rule in ("clamp", "penalty"):
        g = Grid.for_problem(p, **TINY_GRID_KW, edge_rule=rule)
        m = build_model(p, g)
        out[rule] = (g, m, to_csr(g, m))
    g, m, clamp = out["clamp"]
    _, _, pen = out["penalty"]
    np.testing.assert_allclose(pen.P.toarray(), clamp.P.toarray(), atol=0)  # same transitions
    # mass beyond the extent, from the kernel fields: the penalty rule's hits with no obstacle at all
    beyond = _hit_probability(g, m, np.zeros_like(np.asarray(m.occupancy)), penalty=True).reshape(-1)
    assert beyond.max() > 0.5 and np.any((beyond > 1e-3) & (beyond < 0.5))
    np.testing.assert_allclose(pen.cost - clamp.cost, 123.0 * beyond, atol=1e-3)


# --------------------------------------------------------------------------- #
# Collisions
# --------------------------------------------------------------------------- #

def test_occupancy_marks_nodes_outside_free_space(mc_model):
    p, g, m = mc_model
    T, X, Y, _ = g.shape
    _, xs, ys, _ = g.axes()
    occ = np.asarray(m.occupancy)
    inside_disc = np.zeros((T, X, Y), bool)
    want = np.zeros((T, X, Y), bool)
    for k in range(T):
        rx, ry, _ = (float(c) for c in pb.reference(p, k))
        for i in range(X):
            for j in range(Y):
                wx, wy = xs[i] + rx, ys[j] + ry
                inside_disc[k, i, j] = any(math.hypot(wx - cx, wy - cy) < r - 1e-9 for cx, cy, r in p.obstacles)
                want[k, i, j] = outside_free_space(p, wx, wy, p.safety_margin)  # the planner's margin
    assert inside_disc.sum() > 50 and (want & ~inside_disc).sum() > 50  # obstacles and map border both seen
    assert np.all(occ[inside_disc] == 1.0)
    np.testing.assert_array_equal(occ, want.astype(np.float32))


_q_values = jax.jit(q_values_step)


def _hit_probability(g, m, occ, penalty):
    """Per pair ``[T, X, Y, H, V, W]``: kernel mass whose successor is a collision.

    A successor is a collision when its clamped node is outside F at step k+1 (``occ``) or,
    under the penalty rule, when it lies beyond the extent. The eth kernel sums to one and
    does not affect (ex, ey), so it factors out.
    """
    T, X, Y, H = g.shape
    sx, kx = np.asarray(m.sx), np.asarray(m.kx, np.float64)
    sy, ky = np.asarray(m.sy), np.asarray(m.ky, np.float64)
    out = np.zeros((T, X, Y, H, g.nv, g.nw))
    for k in range(T):
        kn = (k + 1) % T
        for i in range(X):
            for j in range(Y):
                for l in range(H):
                    for iv in range(g.nv):
                        xi = i + sx[k, l, iv] + np.arange(kx.shape[-1])
                        yj = j + sy[k, l, iv] + np.arange(ky.shape[-1])
                        hit = occ[kn][np.ix_(np.clip(xi, 0, X - 1), np.clip(yj, 0, Y - 1))].astype(bool)
                        if penalty:
                            hit = hit | ~np.outer((xi >= 0) & (xi < X), (yj >= 0) & (yj < Y))
                        out[k, i, j, l, iv, :] = (np.outer(kx[k, l, iv], ky[k, l, iv]) * hit).sum()
    return out


@pytest.mark.parametrize("rule", ["clamp", "penalty"])
def test_collision_cost_raises_q_by_hit_probability(tiny_problem, rule):
    delta = 100.0
    g = Grid.for_problem(tiny_problem, **TINY_GRID_KW, edge_rule=rule)
    m1 = build_model(tiny_problem, g)
    m2 = build_model(tiny_problem.replace(collision_cost=tiny_problem.collision_cost + delta), g)
    P_bf, _, occ = brute_force_mdp(tiny_problem, g, m1)
    T, X, Y, H = g.shape
    p_hit = _hit_probability(g, m1, occ, penalty=rule == "penalty")
    if rule == "clamp":  # cross-check: mass of the brute-force rows on occupied successor nodes
        np.testing.assert_allclose(p_hit.reshape(-1), P_bf @ np.repeat(occ.reshape(-1), H), atol=1e-9)
    assert np.any((p_hit > 1e-3) & (p_hit < 1 - 1e-3))
    rng = np.random.default_rng(7)
    for k in range(T):
        v_next = jnp.asarray(rng.uniform(0, 500, (X, Y, H)), jnp.float32)
        q1 = np.asarray(_q_values(m1, v_next, jnp.int32(k)), np.float64)
        q2 = np.asarray(_q_values(m2, v_next, jnp.int32(k)), np.float64)
        # float32 Q-values up to ~1e3: differences are good to a few ulps (~1e-4)
        np.testing.assert_allclose(q2 - q1, delta * p_hit[k], atol=2e-3)


@given(st.floats(-3.0, 3.0), st.sampled_from(sorted(_MC_HEADINGS)))
def test_heading_kernel_without_noise_is_the_linear_interpolation_between_the_two_nodes(d, axis):
    # sigma_th = 0: each row is one point, split between its two neighbouring nodes by distance
    # (any spacing); the row's mean over the destination angles is the point itself.
    kw = _MC_HEADINGS[axis]
    nth = len(kw["theta_nodes"]) if "theta_nodes" in kw else 21
    p = Problem(sigma=(0.04, 0.04, 0.0))
    g = Grid.for_problem(p, nth=nth, **kw)
    th = g.theta_axis()
    off, kern, _ = heading_kernel(p, g, np.full((p.ref_period, 1), d), 3)
    for l in range(nth):
        n = l + off[0, l, 0] + np.arange(kern.shape[-1])
        ang = th[n % nth] + 2 * math.pi * (n // nth)
        w = kern[0, l, 0]
        assert np.all(w >= 0) and w.sum() == pytest.approx(1.0, abs=1e-12) and np.count_nonzero(w) <= 2
        assert (w * ang).sum() == pytest.approx(th[l] + d, abs=1e-9)
