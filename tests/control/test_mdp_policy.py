"""Policies and closed loops of any grid MDP: lookup in N dimensions, the simulator, the pendulum swing-up."""

from __future__ import annotations

import math

import numpy as np
import pytest

from gpi_jax import GridMDP, SolverSettings, solve_mdp
from gpi_jax.control.mdp_policy import MDPPolicy
from gpi_jax.control.simulate_mdp import simulate_mdp

G, DT, W_MAX = 9.81, 0.05, 8.0


def pendulum(n: int = 101) -> GridMDP:
    """Angle periodic (0 upright), angular velocity in [-8, 8] rad/s, 11 torques in [-2, 2] (below gravity)."""
    def step(k, x, u, xp):
        w = xp.clip(x[..., 1] + DT * (G * xp.sin(x[..., 0]) + u[..., 0]), -W_MAX, W_MAX)
        return xp.stack([x[..., 0] + DT * w, w], -1)

    def cost(k, x, u, xp):
        th = (x[..., 0] + math.pi) % (2 * math.pi) - math.pi
        return th**2 + 0.1 * x[..., 1] ** 2 + 0.01 * u[..., 0] ** 2

    theta = -math.pi + 2 * math.pi * np.arange(n) / n
    return GridMDP(step=step, cost=cost, axes=[theta, np.linspace(-W_MAX, W_MAX, n)],
                   controls=np.linspace(-2.0, 2.0, 11)[:, None], sigma=(0.0, 0.05), gamma=0.98,
                   periodic=[True, False])


@pytest.fixture(scope="module")
def solved():
    mdp = pendulum()
    return mdp, solve_mdp(mdp, SolverSettings(tol=1e-4, max_iter=10_000))


def test_the_pendulum_swings_up_from_hanging_and_holds_upright_on_20_of_20_seeds(solved):
    mdp, res = solved
    assert res.converged
    runs = simulate_mdp(mdp, MDPPolicy(mdp, res.policy_index), (math.pi, 0.0), steps=400, seeds=range(20))
    th = np.abs((runs.states[:, :, 0] + math.pi) % (2 * math.pi) - math.pi)  # [20, 401] from upright
    assert np.all(th[:, 0] > 3.0)  # starts hanging
    assert np.all(np.abs(runs.controls) <= 2.0 + 1e-6)  # never more torque than allowed: it had to pump
    reached = np.argmax(th < 0.1, axis=1)
    assert np.all(th[np.arange(20), reached] < 0.1)  # every seed gets within 0.1 rad of upright ...
    assert max(reached) < 300 and np.all(th[:, 300:] < 0.1)  # ... and stays there


def test_lookup_returns_the_node_control_on_nodes_and_clamps_outside_the_box(solved):
    mdp, res = solved
    pol = MDPPolicy(mdp, res.policy_index)
    theta, omega = mdp.axes
    for i, j in ((3, 50), (70, 10), (0, 100)):
        want = mdp.controls[res.policy_index[0, i, j]]
        np.testing.assert_allclose(pol(0, (theta[i], omega[j])), want, atol=1e-6)
        np.testing.assert_allclose(MDPPolicy(mdp, res.policy_index, "nearest")(0, (theta[i], omega[j])), want)
    assert pol.n_clamped == 0
    inside = pol(0, (theta[5], W_MAX))
    np.testing.assert_allclose(pol(0, (theta[5], 50.0)), inside)  # beyond the velocity box: its edge
    assert pol.n_clamped == 1
    np.testing.assert_allclose(pol(0, (theta[5] + 2 * math.pi, 0.0)), pol(0, (theta[5], 0.0)), atol=1e-6)  # periodic
    assert pol.n_clamped == 1
    pol(0, (math.nan, 0.0))
    assert pol.n_bad_states == 1
    with pytest.raises(ValueError, match="shape"):
        pol(0, (0.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="policy_index has shape"):
        MDPPolicy(mdp, res.policy_index[:, :5])
    with pytest.raises(TypeError, match=r"got a SolveResult: pass MDPPolicy\(mdp, result.policy_index"):
        MDPPolicy(mdp, res)
    with pytest.raises(ValueError, match="mode"):
        MDPPolicy(mdp, res.policy_index, "cubic")


def test_the_simulator_applies_step_and_scaled_noise_as_written():
    def step(k, x, u, xp):
        return 0.5 * x + u

    mdp = GridMDP(step=step, cost=lambda k, x, u, xp: x[..., 0] ** 2, axes=[np.linspace(-2, 2, 9)],
                  controls=np.array([[0.1]]), sigma=(0.2,), gamma=0.9)

    def controller(k, x):
        return np.array([0.1])

    runs = simulate_mdp(mdp, controller, (1.0,), steps=5, seeds=[3], metric=lambda s, c: s[-1, 0])
    z = np.random.RandomState(3).standard_normal((5, 1))
    x = 1.0
    for t in range(5):
        x = 0.5 * x + 0.1 + 0.2 * z[t, 0]
        assert runs.states[0, t + 1, 0] == pytest.approx(x, abs=1e-6)
    assert runs.metric[0] == pytest.approx(x, abs=1e-6)
    with pytest.raises(ValueError, match="x0 must have shape"):
        simulate_mdp(mdp, controller, (1.0, 2.0), steps=5, seeds=[0])


def test_the_mountain_car_rocks_back_and_reaches_the_goal_on_every_seed():
    def step(k, x, u, xp):
        pos, vel = x[..., 0], x[..., 1]
        v2 = xp.clip(vel + 0.001 * u[..., 0] - 0.0025 * xp.cos(3 * pos), -0.07, 0.07)
        p2 = xp.clip(pos + v2, -1.2, 0.6)
        v2 = xp.where(p2 <= -1.2, xp.maximum(v2, 0.0), v2)
        done = pos >= 0.5
        return xp.stack([xp.where(done, pos, p2), xp.where(done, 0.0, v2)], -1)

    def cost(k, x, u, xp):
        return xp.where(x[..., 0] >= 0.5, 0.0, 1.0) + 0.0 * u[..., 0]

    car = GridMDP(step=step, cost=cost, axes=[np.linspace(-1.2, 0.6, 121), np.linspace(-0.07, 0.07, 121)],
                  controls=np.array([[-1.0], [0.0], [1.0]]), sigma=(0.0, 0.0005), gamma=0.99)
    res = solve_mdp(car, SolverSettings(tol=1e-3, max_iter=20_000))
    runs = simulate_mdp(car, MDPPolicy(car, res.policy_index), (-0.5, 0.0), steps=300, seeds=range(10))
    pos = runs.states[:, :, 0]
    assert np.all(pos.max(1) >= 0.5)  # every seed reaches the goal ...
    assert np.all(pos.min(1) < -0.7)  # ... after rocking back up the left slope first (the engine is too weak)


def test_a_noise_function_of_one_row_scales_every_axis_as_it_says():
    # sigma(k, x, u, xp) may return any shape that broadcasts against [..., N]: here one row [N].
    def step(k, x, u, xp):
        return x + 0.0 * u

    mdp = GridMDP(step=step, cost=lambda k, x, u, xp: x[..., 0] ** 2 + 0.0 * u[..., 0],
                  axes=[np.linspace(-5, 5, 5), np.linspace(-5, 5, 5)], controls=np.array([[0.0]]),
                  sigma=lambda k, x, u, xp: xp.asarray([0.1, 0.3]), gamma=0.9)
    runs = simulate_mdp(mdp, lambda k, x: (0.0,), (0.0, 0.0), steps=3, seeds=[4])
    z = np.random.RandomState(4).standard_normal((3, 2))
    np.testing.assert_allclose(runs.states[0, 1:], np.cumsum(z * [0.1, 0.3], axis=0), atol=1e-6)


def test_bad_simulation_and_policy_arguments_are_refused_by_name():
    mdp = GridMDP(step=lambda k, x, u, xp: 0.5 * x + u, cost=lambda k, x, u, xp: x[..., 0] ** 2,
                  axes=[np.linspace(-2, 2, 9)], controls=np.array([[-0.1], [0.1]]), sigma=(0.2,), gamma=0.9,
                  horizon=3)
    res = solve_mdp(mdp)
    with pytest.raises(ValueError, match=r"x0 must have shape \(1,\) and be finite"):
        simulate_mdp(mdp, lambda k, x: np.array([0.1]), (np.nan,), steps=2, seeds=[0])
    with pytest.raises(TypeError, match="controller must be callable"):
        simulate_mdp(mdp, 42, (1.0,), steps=2, seeds=[0])
    with pytest.raises(TypeError, match=r"seeds\[0\] must be an integer, got 1.5"):
        simulate_mdp(mdp, lambda k, x: np.array([0.1]), (1.0,), steps=2, seeds=[1.5])
    with pytest.raises(ValueError, match=r"seeds must lie in \[0, 2\*\*32\)"):
        simulate_mdp(mdp, lambda k, x: np.array([0.1]), (1.0,), steps=2, seeds=[2**40])
    with pytest.raises(TypeError, match="steps must be an integer"):
        simulate_mdp(mdp, lambda k, x: np.array([0.1]), (1.0,), steps="ten", seeds=[0])
    runs = simulate_mdp(mdp, lambda k, x: np.array([0.1]), (1.0,), steps=2, seeds=(s for s in [4, 5]))
    assert runs.seeds.tolist() == [4, 5] and runs.states.shape[0] == 2  # a generator of seeds, read once
    policy = MDPPolicy(mdp, res.policy_index)
    assert policy(np.int64(1), np.array([0.3])) == policy(1, np.array([0.3]))
    for k in (-1, 1.5, True, "1"):
        with pytest.raises(ValueError, match=r"k must be (an integer|>= 0)"):
            policy(k, np.array([0.3]))
    with pytest.raises(ValueError, match="value must be finite"):
        MDPPolicy(mdp, res.policy_index, mode="lookahead", value=np.full(res.value.shape, np.nan))


def test_a_metric_that_fails_is_named():
    mdp = GridMDP(step=lambda k, x, u, xp: 0.5 * x + u, cost=lambda k, x, u, xp: x[..., 0] ** 2,
                  axes=[np.linspace(-2, 2, 9)], controls=np.array([[0.1]]), sigma=(0.2,), gamma=0.9)
    with pytest.raises(ValueError, match=r"metric\(states, controls\) failed: ZeroDivisionError"):
        simulate_mdp(mdp, lambda k, x: np.array([0.1]), (1.0,), steps=2, seeds=[0], metric=lambda s, c: 1 / 0)
