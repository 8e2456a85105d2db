"""The problem definition reproduces the facts of docs/problem.md and validates its inputs."""

from __future__ import annotations

import math
import re

import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from gpi_jax import Grid, Problem, build_model
from gpi_jax import problem as pb

TWO_PI = 2.0 * math.pi


@pytest.fixture(scope="module")
def ref100():
    p = Problem()
    k = np.arange(p.ref_period)
    rx, ry, alpha = pb.reference(p, k)
    return p, np.asarray(rx), np.asarray(ry), np.asarray(alpha)


# --------------------------------------------------------------------------- #
# Reference facts
# --------------------------------------------------------------------------- #

def test_reference_start(ref100):
    _, rx, ry, alpha = ref100
    np.testing.assert_allclose([rx[0], ry[0], alpha[0]], [2.0, 0.0, math.pi / 2], atol=1e-12)


def test_reference_matches_formula_and_is_periodic(ref100):
    p, rx, ry, alpha = ref100
    a = 2 * math.pi / 50
    b = 3 * a
    tau = np.arange(100) * 0.5
    np.testing.assert_allclose(rx, 2 * np.sin(a * tau + math.pi / 2), atol=1e-12)
    np.testing.assert_allclose(ry, 2 * np.sin(b * tau), atol=1e-12)
    np.testing.assert_allclose(alpha, np.arctan2(2 * b * np.cos(b * tau), 2 * a * np.cos(a * tau + math.pi / 2)),
                               atol=1e-12)
    # k is taken modulo the period (also for negative and large k).
    for shift in (100, -100, 1000):
        rx2, ry2, al2 = pb.reference(p, np.arange(100) + shift)
        np.testing.assert_allclose(rx2, rx, atol=1e-9)
        np.testing.assert_allclose(ry2, ry, atol=1e-9)
        np.testing.assert_allclose(pb.wrap_angle(al2 - alpha), 0.0, atol=1e-9)


def test_six_reference_points_inside_obstacle(ref100):
    _, rx, ry, _ = ref100
    d = np.hypot(rx + 2.0, ry + 2.0)
    assert int((d < 0.5).sum()) == 6
    assert round(float(d.min()), 2) == 0.20
    # and the package's own collision test agrees (none in the other obstacle, none outside the map)
    assert int(pb.collides(Problem(), rx, ry).sum()) == 6


def test_twelve_sharp_turns_and_winding(ref100):
    _, _, _, alpha = ref100
    turns = pb.wrap_angle(np.roll(alpha, -1) - alpha)  # includes the step 99 -> 0
    assert int((np.abs(turns) > 0.5).sum()) == 12
    assert turns.sum() == pytest.approx(TWO_PI, abs=1e-9)


def test_max_reference_speed(ref100):
    p, rx, ry, _ = ref100
    speed = np.hypot(np.roll(rx, -1) - rx, np.roll(ry, -1) - ry) / p.dt
    assert round(float(speed.max()), 2) == 0.78
    # the analytic speed of the Lissajous curve (sampled finely) agrees to 0.01
    a = p.omega
    b = 3 * a
    tau = np.linspace(0.0, 50.0, 20001)
    vmax = np.hypot(2 * a * np.cos(a * tau + math.pi / 2), 2 * b * np.cos(b * tau)).max()
    assert round(float(vmax), 2) == 0.78


def test_reference_jax_matches_numpy():
    p = Problem()
    k = np.arange(-5, 205)
    ref_np = pb.reference(p, k)
    ref_j = pb.reference(p, jnp.asarray(k), jnp)
    np.testing.assert_allclose(np.asarray(ref_j[0]), ref_np[0], atol=2e-5)
    np.testing.assert_allclose(np.asarray(ref_j[1]), ref_np[1], atol=2e-5)
    # alpha crosses the atan2 branch cut (k = 30): compare wrapped differences
    np.testing.assert_allclose(pb.wrap_angle(np.asarray(ref_j[2], float) - ref_np[2]), 0.0, atol=2e-5)
    assert np.all((ref_np[2] > -math.pi) & (ref_np[2] <= math.pi))  # documented range (-pi, pi]


# --------------------------------------------------------------------------- #
# wrap_angle
# --------------------------------------------------------------------------- #

@given(st.floats(min_value=-1e4, max_value=1e4, allow_nan=False))
def test_wrap_angle_range_and_congruence(a):
    r = float(pb.wrap_angle(np.float64(a)))
    # Allowed slack: a few ulps of |a| from the subtraction a - 2 pi n (see the strict edge
    # case below for the one-ulp excursion below -pi that this slack hides).
    slack = 8 * np.finfo(float).eps * max(1.0, abs(a))
    assert -math.pi - slack <= r < math.pi
    n = (a - r) / TWO_PI
    assert abs(n - round(n)) < 1e-9


@given(st.floats(min_value=-math.pi, max_value=math.pi, exclude_max=True, allow_nan=False))
def test_wrap_angle_identity_on_range(a):
    if a > math.pi - 1e-12:  # see test_wrap_angle_just_below_pi
        return
    assert float(pb.wrap_angle(np.float64(a))) == a


def test_wrap_angle_endpoints_and_namespaces():
    assert float(pb.wrap_angle(np.float64(-math.pi))) == -math.pi
    assert float(pb.wrap_angle(np.float64(math.pi))) == pytest.approx(-math.pi, abs=1e-15)
    assert float(pb.wrap_angle(np.float64(3 * math.pi))) == pytest.approx(-math.pi, abs=1e-14)
    assert float(pb.wrap_angle(np.float64(-3 * math.pi / 2))) == pytest.approx(math.pi / 2, abs=1e-14)
    x = np.linspace(-20, 20, 1001)
    np.testing.assert_allclose(np.asarray(pb.wrap_angle(jnp.asarray(x, jnp.float32), jnp)),
                               pb.wrap_angle(x), atol=1e-5)


def test_wrap_angle_just_below_pi():
    a = np.nextafter(math.pi, 0.0)
    r = float(pb.wrap_angle(np.float64(a)))
    assert -math.pi <= r < math.pi
    assert r == a


# --------------------------------------------------------------------------- #
# Error dynamics against the world motion model
# --------------------------------------------------------------------------- #

def _error_step_via_world(p, k, e, u, noise):
    """Independent route: world state x = e + r_k, world motion, re-expressed against r_{k+1}."""
    rx0, ry0, a0 = pb.reference(p, k)
    rx1, ry1, a1 = pb.reference(p, k + 1)
    x = (e[0] + rx0, e[1] + ry0, e[2] + a0)
    x1 = pb.motion(p, *x, u[0], u[1], noise=noise)
    return x1[0] - rx1, x1[1] - ry1, x1[2] - a1  # angle not wrapped here


def test_error_step_matches_world_motion():
    p = Problem()
    rng = np.random.default_rng(0)
    n = 5000
    k = rng.integers(-300, 300, n)
    e = (rng.uniform(-2, 2, n), rng.uniform(-2, 2, n), rng.uniform(-math.pi, math.pi, n))
    u = (rng.uniform(0, 1, n), rng.uniform(-1, 1, n))
    noise = tuple(rng.normal(0, s, n) for s in p.sigma)
    ex1, ey1, eth1 = pb.error_step(p, k, *e, *u, noise=noise)
    wx, wy, wth = _error_step_via_world(p, k, e, u, noise)
    np.testing.assert_allclose(ex1, wx, atol=1e-12)
    np.testing.assert_allclose(ey1, wy, atol=1e-12)
    np.testing.assert_allclose(pb.wrap_angle(eth1 - wth), 0.0, atol=1e-12)
    assert np.all((eth1 >= -math.pi - 1e-12) & (eth1 < math.pi))  # error angle comes back wrapped


@given(k=st.integers(-10_000, 10_000),
       e=st.tuples(st.floats(-3, 3), st.floats(-3, 3), st.floats(-10, 10)),
       u=st.tuples(st.floats(0, 1), st.floats(-1, 1)),
       noise=st.tuples(st.floats(-0.2, 0.2), st.floats(-0.2, 0.2), st.floats(-0.02, 0.02)))
def test_error_step_matches_world_motion_property(k, e, u, noise):
    p = Problem()
    got = pb.error_step(p, k, *e, *u, noise=noise)
    want = _error_step_via_world(p, k, e, u, noise)
    assert got[0] == pytest.approx(want[0], abs=1e-9)
    assert got[1] == pytest.approx(want[1], abs=1e-9)
    assert abs(float(pb.wrap_angle(got[2] - want[2]))) < 1e-9
    # displacement independent of (ex, ey)
    shifted = pb.error_step(p, k, e[0] + 0.7, e[1] - 0.3, e[2], *u, noise=noise)
    assert shifted[0] - got[0] == pytest.approx(0.7, abs=1e-9)
    assert shifted[1] - got[1] == pytest.approx(-0.3, abs=1e-9)


def test_stage_cost_formula():
    p = Problem(cost="quadratic", Q=((2.0, 0.5), (0.5, 3.0)), R=(4.0, 5.0), q=7.0)
    ex, ey, eth, v, w = 0.3, -0.2, 1.1, 0.6, -0.4
    want = (2 * ex * ex + 2 * 0.5 * ex * ey + 3 * ey * ey + 7 * (1 - math.cos(eth)) ** 2
            + 4 * v * v + 5 * w * w)
    assert pb.stage_cost(p, ex, ey, eth, v, w) == pytest.approx(want, rel=1e-12)


# --------------------------------------------------------------------------- #
# Input validation (the offending value is named in the message)
# --------------------------------------------------------------------------- #

def _named(name, value):
    return re.escape(name) + r".*" + re.escape(str(value))


@pytest.mark.parametrize("gamma", [0, 0.0, 1, 1.0, 1.5, -0.3])
def test_bad_gamma(gamma):
    with pytest.raises(ValueError, match=_named("gamma", gamma)):
        Problem(gamma=gamma)


def test_nan_gamma():
    with pytest.raises(ValueError, match="gamma"):
        Problem(gamma=float("nan"))


def test_negative_sigma():
    with pytest.raises(ValueError, match=_named("sigma", -0.01)):
        Problem(sigma=(0.04, -0.01, 0.004))
    with pytest.raises(ValueError, match="sigma"):
        Problem(sigma=(0.04, 0.04))


def test_non_symmetric_Q():
    with pytest.raises(ValueError, match=r"Q.*symmetric.*2\.0"):
        Problem(Q=((1.0, 2.0), (0.0, 1.0)))
    with pytest.raises(ValueError, match=r"R.*symmetric"):
        Problem(R=((1.0, 0.0), (3.0, 1.0)))
    with pytest.raises(ValueError, match=r"Q.*semi-definite"):
        Problem(Q=-1.0)


@pytest.mark.parametrize("dt", [0, 0.0, -0.5])
def test_bad_dt(dt):
    with pytest.raises(ValueError, match=_named("dt", dt)):
        Problem(dt=dt)


def test_matrix_forms_accepted():
    assert Problem(Q=3.0).Q == ((3.0, 0.0), (0.0, 3.0))
    assert Problem(Q=(1.0, 2.0)).Q == ((1.0, 0.0), (0.0, 2.0))


@pytest.mark.parametrize("nx", [2, 0, -1])
def test_grid_too_few_nodes(nx):
    with pytest.raises(ValueError, match=_named("nx", nx)):
        Grid(nx=nx)


def test_grid_non_integer_count():
    with pytest.raises(TypeError, match=_named("nth", 4.5)):
        Grid(nth=4.5)
    with pytest.raises(TypeError, match="nv"):
        Grid(nv=True)


@pytest.mark.parametrize("extent", [0.0, -1.0, (0.0, 1.0), (1.0, -0.5), (1.0, float("inf"))])
def test_grid_bad_extent(extent):
    with pytest.raises(ValueError, match=r"extent"):
        Grid(extent=extent)


def test_grid_bad_edge_rule():
    with pytest.raises(ValueError, match=r"edge_rule.*'wrap'"):
        Grid(edge_rule="wrap")


def test_grid_period_mismatch_and_bad_quadrature(tiny_problem):
    g = Grid(nx=5, ny=5, nth=6, nv=2, nw=2, nt=tiny_problem.ref_period + 1)
    with pytest.raises(ValueError, match=r"nt=5.*4"):
        build_model(tiny_problem, g)
    g = Grid.for_problem(tiny_problem, nx=5, ny=5, nth=6, nv=2, nw=2)
    with pytest.raises(ValueError, match=r"quad_nodes.*0"):
        build_model(tiny_problem, g, quad_nodes=0)


# --------------------------------------------------------------------------- #
# Stage costs: one definition, three array namespaces
# --------------------------------------------------------------------------- #

def _user_cost(ex, ey, eth, xp):
    """A user state cost written once against xp: a Huber-like position term and a chord heading term."""
    r2 = ex * ex + ey * ey
    return xp.sqrt(1.0 + r2) - 1.0 + 0.5 * (1.0 - xp.cos(eth))


_E = [(0.3, -0.2, 1.1), (0.0, 0.0, 0.0), (-1.2, 0.7, -3.0), (0.01, 0.0, 3.1), (0.5, 0.5, 7.0)]


@pytest.mark.parametrize("cost", ["norm", "quadratic", _user_cost])
@pytest.mark.parametrize("e", _E)
def test_state_cost_agrees_in_numpy_jax_and_casadi(cost, e):
    import casadi as ca

    p = Problem(cost=cost)
    want = float(pb.state_cost(p, *e, np))
    got_jax = float(pb.state_cost(p, *(jnp.float32(c) for c in e), jnp))
    sym = ca.SX.sym("e", 3)
    f = ca.Function("c", [sym], [pb.state_cost(p, sym[0], sym[1], sym[2], ca)])
    assert got_jax == pytest.approx(want, rel=1e-5, abs=1e-6)
    assert float(f(ca.DM(e))) == pytest.approx(want, rel=1e-12, abs=1e-12)


@pytest.mark.parametrize("e", _E)
def test_norm_cost_is_the_metric_smoothed(e):
    # w_pos * s(||e_p||) + w_head * s(|wrap(eth)|), s(a) = sqrt(a^2 + eps^2) - eps, written out here.
    p = Problem(cost="norm", w_pos=2.0, w_head=0.5, smoothing=0.02)
    ex, ey, eth = e
    head = math.remainder(eth, 2 * math.pi)
    want = 2.0 * (math.sqrt(ex * ex + ey * ey + 0.02**2) - 0.02) + 0.5 * (math.sqrt(head * head + 0.02**2) - 0.02)
    assert pb.state_cost(p, ex, ey, eth) == pytest.approx(want, rel=1e-12, abs=1e-15)
    # never above the exact norm, and within eps of it per term
    exact = 2.0 * math.hypot(ex, ey) + 0.5 * abs(head)
    assert exact - 2.5 * 0.02 - 1e-12 <= pb.state_cost(p, ex, ey, eth) <= exact + 1e-12


def test_bad_costs_are_refused_naming_the_field():
    with pytest.raises(ValueError, match="cost must be one of"):
        Problem(cost="l1")
    with pytest.raises(ValueError, match="w_head"):
        Problem(w_head=-1.0)
    with pytest.raises(ValueError, match="smoothing"):
        Problem(smoothing=0.0)
    with pytest.raises(ValueError, match="user cost"):
        Problem(cost=lambda ex, ey, eth, xp: xp.log(ex))  # non-finite at ex <= 0
    with pytest.raises(ValueError, match="user cost"):
        Problem(cost=lambda ex, ey: ex)  # wrong signature
