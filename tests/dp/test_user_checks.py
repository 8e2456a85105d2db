"""A grid MDP's functions checked on every node before a solve, and its sizes: each refusal, and good MDPs passing."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gpi_jax import GridMDP
from gpi_jax.dp.user_checks import MAX_STEPS, check_functions, check_sizes, min_working_bytes

NODES = np.linspace(-1.0, 1.0, 9)
CONTROLS = np.array([[-1.0], [0.0], [1.0]])


def _step(k, x, u, xp):
    return 0.9 * x + 0.2 * u


def _cost(k, x, u, xp):
    return x[..., 0] ** 2 + 0.1 * u[..., 0] ** 2


def _one_d(**kw) -> GridMDP:
    base = dict(axes=[NODES], step=_step, cost=_cost, sigma=(0.15,), controls=CONTROLS, gamma=0.9)
    return GridMDP(**{**base, **kw})


def _two_d(**kw) -> GridMDP:
    th = -np.pi + 2 * np.pi * np.arange(8) / 8

    def step(k, x, u, xp):
        return xp.stack([x[..., 0] + 0.3 * x[..., 1], 0.8 * x[..., 1] + 0.3 * u[..., 0]], -1)

    def cost(k, x, u, xp):
        return (1 - xp.cos(x[..., 0])) + 0.2 * x[..., 1] ** 2 + 0.05 * u[..., 0] ** 2

    base = dict(axes=[th, np.linspace(-1.0, 1.0, 5)], periodic=[True, False], step=step, cost=cost,
                sigma=(0.05, 0.1), controls=CONTROLS, gamma=0.85)
    return GridMDP(**{**base, **kw})


def _at(value, where):
    """A function of ``(k, x, u, xp)`` equal to ``value`` where ``where(x, u)``, else the good step."""
    return lambda k, x, u, xp: xp.where(where(x, u)[..., None], value, _step(k, x, u, xp))


def _positive_x(x, u):
    return x[..., 0] > 0.3


def test_good_mdps_pass():
    sigma = lambda k, x, u, xp: 0.05 + 0.02 * xp.abs(x) + 0.0 * u[..., :1]  # noqa: E731
    free = lambda k, x, xp: xp.abs(x[..., 0]) < 2.5  # noqa: E731 - boolean
    assert check_functions(_two_d(sigma=sigma, free=free, collision_cost=5.0, steps=3)) is None
    assert check_functions(_one_d(free=lambda k, x, xp: (x[..., 0] < 0.5).astype(int)), chunk=4) is None
    # constant results broadcast, as the solver broadcasts them
    assert check_functions(_one_d(cost=lambda k, x, u, xp: 1.0, sigma=lambda k, x, u, xp: 0.1)) is None
    assert check_functions(_one_d(cost=lambda k, x, u, xp: 1e36 + 0.0 * x[..., 0])) is None  # 2e37 fits float32


@pytest.mark.parametrize("kw, match", [
    (dict(step=lambda k, x, u, xp: xp.concatenate([x, x], -1)),
     r"step returned shape \(3, 2\) .*broadcast to \(3, 1\)"),
    (dict(step=lambda k, x, u, xp: x[..., 0] + u[..., 0]), "step returned shape"),  # [...] is not [..., N]
    (dict(cost=lambda k, x, u, xp: x + u), r"cost returned shape \(3, 1\) .*broadcast to \(3,\)"),
    (dict(cost=lambda k, x, u, xp: xp.ones((2, 5))), r"cost returned shape \(2, 5\)"),
    (dict(sigma=lambda k, x, u, xp: xp.ones(x.shape[:-1] + (3,))), "sigma returned shape"),
    (dict(free=lambda k, x, xp: x > 0), r"free returned shape \(3, 1\) .*broadcast to \(3,\)"),
])
def test_wrong_shapes_are_refused(kw, match):
    with pytest.raises(ValueError, match=match):
        check_functions(_one_d(**kw))


def test_a_shape_right_only_for_the_every_control_layout_is_refused():
    step = lambda k, x, u, xp: x[:, :, :] * 0.9  # noqa: E731 - needs x [B, A, N]; a policy's x is [B, N]
    with pytest.raises(ValueError, match=r"step raised IndexError at step k=0 on x of shape \(3, 1\)"):
        check_functions(_one_d(step=step))


@pytest.mark.parametrize("name", ["step", "cost", "sigma", "free"])
def test_complex_results_are_refused_before_the_cast(name):
    fns = dict(step=lambda k, x, u, xp: x + 0j, cost=lambda k, x, u, xp: _cost(k, x, u, xp) + 1j,
               sigma=lambda k, x, u, xp: 0.1 + 0j * x, free=lambda k, x, xp: (x[..., 0] > 0) + 0j)
    with pytest.raises(TypeError, match=rf"{name} returned complex values \(complex64\) at step k=0"):
        check_functions(_one_d(**{name: fns[name]}))


@pytest.mark.parametrize("value", [np.nan, np.inf, -np.inf])
def test_non_finite_successors_are_refused_naming_the_first_node_and_control(value):
    with pytest.raises(ValueError, match=r"step returned a non-finite successor at step k=0 on 9 node-control "
                                         r"pairs; the first, node 6 x=\(0.5,\) under control 0 u=\(-1.0,\)"):
        check_functions(_one_d(step=_at(value, _positive_x)))


@pytest.mark.parametrize("value", [np.nan, np.inf])
def test_non_finite_costs_are_refused(value):
    cost = lambda k, x, u, xp: xp.where(u[..., 0] > 0.5, value, _cost(k, x, u, xp))  # noqa: E731
    with pytest.raises(ValueError, match=r"cost returned a non-finite cost at step k=0 on 9 node-control pairs; "
                                         r"the first, node 0 x=\(-1.0,\) under control 2"):
        check_functions(_one_d(cost=cost))


def test_a_cost_that_overflows_float32_once_discounted_is_refused():
    cost = lambda k, x, u, xp: xp.where(x[..., 0] > 0.9, 1e38, 0.0) + 0.0 * u[..., 0]  # noqa: E731
    with pytest.raises(ValueError, match=r"\|cost\| = 1e\+38 at step k=0 \(node 8 .*beyond float32's largest"):
        check_functions(_one_d(cost=cost))
    with pytest.raises(ValueError, match="collision_cost=1e\\+38 .*beyond float32's largest"):
        check_functions(_one_d(free=lambda k, x, xp: x[..., 0] < 0.5, collision_cost=1e38))
    assert check_functions(_one_d(collision_cost=1e38)) is None  # without free no collision is ever charged


@pytest.mark.parametrize("value, shown", [(-0.1, "-0.1"), (np.nan, "nan"), (np.inf, "inf")])
def test_a_bad_sigma_function_is_refused(value, shown):
    sigma = lambda k, x, u, xp: xp.where(_positive_x(x, u)[..., None], value, 0.1)  # noqa: E731
    with pytest.raises(ValueError, match=rf"sigma returned a non-finite or negative deviation at step k=0 on 9 "
                                         rf"node-control pairs; the first, node 6 .* gives {shown}"):
        check_functions(_one_d(sigma=sigma))


@pytest.mark.parametrize("value", [5, 0.5, np.nan])
def test_free_must_be_boolean_or_zero_one(value):
    free = lambda k, x, xp: xp.where(x[..., 0] > 0.3, value, 1)  # noqa: E731
    with pytest.raises(ValueError, match=r"free returned a value other than 0 or 1 .* at step k=0 on 3 nodes; "
                                         r"the first, node 6 x=\(0.5,\), gives"):
        check_functions(_one_d(free=free))


def test_the_bad_step_k_is_named():
    step = lambda k, x, u, xp: x * (np.nan if k == 2 else 0.9)  # noqa: E731 - k is a Python int
    with pytest.raises(ValueError, match="step returned a non-finite successor at step k=2 on 27 "):
        check_functions(_one_d(step=step, steps=4))


def test_a_function_that_fails_is_named_with_its_error_kind():
    with pytest.raises(TypeError, match="cost raised TracerArrayConversionError at step k=0"):
        check_functions(_one_d(cost=lambda k, x, u, xp: np.asarray(x)[..., 0]))  # numpy on JAX arrays
    with pytest.raises(ValueError, match="step raised ZeroDivisionError at step k=1"):
        check_functions(_one_d(step=lambda k, x, u, xp: 1.0 / (1 - k) * x, steps=2))


def test_collision_cost_must_be_finite():
    with pytest.raises(ValueError, match="collision_cost must be a finite number"):
        _one_d(collision_cost=np.inf)  # GridMDP refuses it
    mdp = _one_d()
    object.__setattr__(mdp, "collision_cost", np.nan)  # past the frozen dataclass: still refused
    with pytest.raises(ValueError, match="collision_cost must be a finite number"):
        check_functions(mdp)


def test_wrong_arguments_are_refused():
    with pytest.raises(TypeError, match="must be a GridMDP"):
        check_functions((_step, _cost))
    with pytest.raises(TypeError, match="floating type"):
        check_functions(_one_d(), dtype=jnp.int32)
    with pytest.raises(ValueError, match="chunk must be >= 1"):
        check_functions(_one_d(), chunk=0)


@settings(max_examples=12)
@given(s=st.integers(0, 39), a=st.integers(0, 2), chunk=st.integers(1, 45), extra=st.integers(0, 3))
def test_the_first_bad_pair_and_the_count_are_exact_over_any_chunking(s, a, chunk, extra):
    """The pairs ``(s, a)`` and, later in C order, ``extra`` more are NaN: the count and the first are
    reported exactly, whatever the chunking and its padding (copies of the last node)."""
    mdp = _two_d()  # 8 x 5 nodes, 3 controls
    flat = s * 3 + a
    bad = np.zeros(40 * 3, bool)
    bad[flat: flat + 1 + extra] = True

    def step(k, x, u, xp):
        i = xp.round((x[..., 0] + np.pi) / (np.pi / 4)).astype(int) * 5 + xp.round((x[..., 1] + 1) * 2).astype(int)
        j = xp.round(u[..., 0] + 1).astype(int)
        return xp.where(xp.asarray(bad)[i * 3 + j][..., None], xp.nan, mdp.step(k, x, u, xp))

    want = rf"on {int(bad.sum())} node-control pairs; the first, node {s} .* under control {a} "
    with pytest.raises(ValueError, match=want):
        check_functions(_two_d(step=step), chunk=chunk)


def test_check_sizes_refuses_absurd_steps_before_any_evaluation():
    never = lambda k, x, u, xp: pytest.fail("evaluated")  # noqa: E731
    with pytest.raises(ValueError, match=f"steps=1000000000 is more than {MAX_STEPS}"):
        check_functions(_one_d(step=never, steps=10**9))
    assert check_sizes(_one_d(steps=20_000), max_steps=20_000) == min_working_bytes(_one_d(steps=20_000))


def test_check_sizes_refuses_what_no_solve_can_hold():
    mdp = _one_d(steps=3)
    need = min_working_bytes(mdp)
    assert need == 3 * 9 * (3 * 4 + 4) + 9 * 3 * (mdp.n_successors * 8 + 3 * 4)
    assert check_sizes(mdp, available=need) == need
    with pytest.raises(ValueError, match=r"tables \[T, S\] = \[3, 9\] .*more than the .* GiB available; a smaller"):
        check_sizes(mdp, available=need - 1)
    with pytest.raises(ValueError, match=r"8-byte floats\), more than the"):
        check_sizes(mdp, itemsize=8, available=need)
    big = _one_d(axes=[np.arange(216.0)] * 4, sigma=(0.1,) * 4)  # 216^4 > 2^31 nodes: int32 indices overflow
    with pytest.raises(ValueError, match="node indices are int32"):
        check_sizes(big)
    with pytest.raises(TypeError, match="must be a GridMDP"):
        check_sizes(None)


def test_check_sizes_fits_the_host_or_a_device_reporting_less(monkeypatch):
    from gpi_jax.dp import memory

    mdp = _one_d()
    need = min_working_bytes(mdp)
    monkeypatch.setattr(memory, "device_memory_bytes", lambda device: None)  # a CPU reports none
    monkeypatch.setattr(memory, "available_bytes", lambda: need - 1)
    with pytest.raises(ValueError, match="more than the"):
        check_sizes(mdp)
    monkeypatch.setattr(memory, "available_bytes", lambda: 2**40)
    assert check_sizes(mdp) == need
    monkeypatch.setattr(memory, "device_memory_bytes", lambda device: need - 1)  # a GPU's memory is the limit
    with pytest.raises(ValueError, match="more than the"):
        check_sizes(mdp)
