"""The one loop with a backup written here: the protocol alone is enough, and the loop's own guarantees hold."""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest

from gpi_jax import ExplicitMDP, SolverSettings, solve_mdp
from gpi_jax.dp.backup import Backup
from gpi_jax.dp.gpi import solve
from gpi_jax.dp.settings import MDP_DEFAULTS


@dataclasses.dataclass(frozen=True)
class Dense:
    """A dense, time-periodic MDP backup: ``data = (P [T, A, S, S], cost [T, S, A])``, written from the protocol."""

    steps: int
    state_shape: tuple
    n_controls: int
    gamma: float
    poison: float = 0.0  # added to every backup (NaN or inf to test the loop's refusal)
    name: str = "dense"
    terms: int = 8
    collision_cost: float = 0.0
    dtype: str = "float32"

    @property
    def defaults(self):
        return MDP_DEFAULTS

    def improve(self, data, v_next, k):
        P, cost = data
        q = cost[k] + jnp.einsum("ast,t->sa", P[k], v_next) * self.gamma + self.poison
        return q.min(-1), q.argmin(-1).astype(jnp.int32)

    def policy_data(self, data, policy):
        return policy

    def evaluate(self, data, policy, v_next, k):
        P, cost = data
        pk = policy[k]
        s = jnp.arange(pk.shape[0])
        return cost[k][s, pk] + self.gamma * jnp.einsum("st,t->s", P[k][pk, s], v_next) + self.poison

    def place(self, tree):
        return tree

    def record(self):
        return {"dense": self.steps}


def _dense(T=3, S=6, A=2, seed=0, gamma=0.8, **kw):
    rng = np.random.default_rng(seed)
    P = rng.random((T, A, S, S))
    P /= P.sum(-1, keepdims=True)
    cost = rng.uniform(0, 5, (T, S, A))
    backup = Dense(steps=T, state_shape=(S,), n_controls=A, gamma=gamma, **kw)
    return backup, (jnp.asarray(P, jnp.float32), jnp.asarray(cost, jnp.float32)), (P, cost)


def _reference(P, cost, gamma):
    """Time-periodic value iteration in float64, to convergence."""
    T = P.shape[0]
    V = np.zeros(cost.shape[:2])
    for _ in range(5000):
        new = np.stack([(cost[k] + gamma * np.einsum("ast,t->sa", P[k], V[(k + 1) % T])).min(-1) for k in range(T)])
        if np.abs(new - V).max() < 1e-12:
            return new
        V = new
    raise AssertionError("no convergence")


def test_a_backup_written_from_the_protocol_alone_is_solved_by_every_method_and_sweep():
    backup, data, (P, cost) = _dense()
    assert isinstance(backup, Backup)
    want = _reference(P, cost, backup.gamma)
    for sweep in ("backward", "synchronous"):
        for kw in (dict(eval_sweeps=0), dict(eval_sweeps=5), dict(policy_iteration=True)):
            res = solve(backup, data, SolverSettings(tol=1e-5, sweep=sweep, **kw))
            assert res.converged and res.sweep == sweep and res.backup == "dense"
            assert np.abs(res.value - want).max() <= res.error_bound


def test_backward_passes_contract_by_gamma_to_the_period():
    backup, data, _ = _dense(T=6, gamma=0.9)
    settings = dict(tol=1e-5, eval_sweeps=0)
    back = solve(backup, data, SolverSettings(sweep="backward", **settings))
    sync = solve(backup, data, SolverSettings(sweep="synchronous", **settings))
    assert back.converged and sync.converged
    assert back.iterations * 3 <= sync.iterations  # gamma^6 = 0.53 per pass against 0.9


@pytest.mark.parametrize("poison", [np.nan, np.inf])
def test_a_non_finite_value_raises_naming_the_iteration_instead_of_looping(poison):
    backup, data, _ = _dense(poison=poison)
    with pytest.raises(FloatingPointError, match="in iteration 1"):
        solve(backup, data, SolverSettings(tol=1e-5, max_iter=10**6))


def test_max_iter_is_honoured_exactly_and_unconverged_is_said():
    backup, data, _ = _dense()
    res = solve(backup, data, SolverSettings(tol=1e-12, max_iter=3, eval_sweeps=0))
    assert res.iterations == 3 == len(res.residual_history) and not res.converged
    assert res.residual == res.residual_history[-1] > 1e-12


def test_settings_that_set_only_tol_reach_it_on_a_generic_mdp():
    # The tracking defaults (50 value-iteration passes) stopped such a solve short of tol before.
    rng = np.random.default_rng(3)
    Q = rng.random((30, 3, 30))
    Q /= Q.sum(-1, keepdims=True)
    res = solve_mdp(ExplicitMDP(R=rng.normal(size=(30, 3)), Q=Q, gamma=0.99), SolverSettings(tol=1e-4))
    assert res.converged and res.residual <= 1e-4 and res.method == "gpi(m=20)"


def test_a_solve_longer_than_the_device_history_is_the_same_bit_for_bit(monkeypatch):
    from gpi_jax.dp import loop

    backup, data, _ = _dense(gamma=0.9)
    settings = SolverSettings(tol=1e-6, eval_sweeps=0, sweep="synchronous")
    whole = solve(backup, data, settings)
    monkeypatch.setattr(loop, "HISTORY", 4)
    assert loop.start_state(backup, 10**6).history.shape == (4,)
    for progress in (False, True):
        ringed = solve(backup, data, settings, progress=progress)
        assert ringed.iterations == whole.iterations > 4 * 5  # many turns of the ring
        assert ringed.residual_history == whole.residual_history
        np.testing.assert_array_equal(ringed.value, whole.value)
        np.testing.assert_array_equal(ringed.policy_index, whole.policy_index)


def test_a_huge_max_iter_allocates_nothing_in_proportion():
    # The residual history was [max_iter] on the device: 1e9 asked for 4 GB before the first iteration.
    from gpi_jax.dp import loop
    from gpi_jax.dp.settings import MAX_ITER, Krylov

    backup, data, _ = _dense()
    assert loop.start_state(backup, MAX_ITER).history.shape == (loop.HISTORY,)
    res = solve(backup, data, SolverSettings(tol=1e-5, max_iter=MAX_ITER))
    assert res.converged and len(res.residual_history) == res.iterations
    for name in ("max_iter", "eval_sweeps"):  # an OverflowError from inside the compiled loop before
        with pytest.raises(ValueError, match=rf"{name} must be at most 2147483647 .*got 100000000000"):
            SolverSettings(**{name: 10**11})
    with pytest.raises(ValueError, match=r"max_iter must be at most 2147483647 .*got 100000000000"):
        Krylov(max_iter=10**11)


def _grid_mdp():
    from gpi_jax import GridMDP

    return GridMDP(step=lambda k, x, u, xp: xp.clip(x + 0.1 * u, -1, 1), cost=lambda k, x, u, xp: x[..., 0] ** 2,
                   axes=[np.linspace(-1, 1, 11)], controls=np.linspace(-1, 1, 3)[:, None], sigma=(0.05,), gamma=0.9)


@pytest.mark.parametrize("kwargs, error, match", [
    (dict(settings="fast"), TypeError, "settings must be a SolverSettings or None, got str"),
    (dict(settings={"tol": 1e-3}), TypeError, "settings must be a SolverSettings or None, got dict"),
    (dict(settings=0.001), TypeError, "settings must be a SolverSettings"),
    (dict(checkpoint="ckpt.npz", checkpoint_every=-1), ValueError, "checkpoint_every must be a number of seconds >= 0"),
    (dict(checkpoint="ckpt.npz", checkpoint_every="often"), TypeError, "checkpoint_every must be a real number"),
    (dict(checkpoint="ckpt.npz", checkpoint_every=float("nan")), ValueError, "checkpoint_every"),
    (dict(checkpoint="."), ValueError, "is a directory"),
    (dict(checkpoint=__file__ + "/ckpt.npz"), ValueError, "which is not a directory"),
    (dict(checkpoint="c" * 5000 + ".npz"), ValueError, "cannot be written"),
])
def test_bad_solve_arguments_are_refused_before_the_build(monkeypatch, tmp_path, kwargs, error, match):
    import gpi_jax.dp.solve_mdp as solve_module

    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(solve_module, "_prepared", lambda *a, **k: pytest.fail("the build ran"))
    with pytest.raises(error, match=match):
        solve_mdp(_grid_mdp(), **kwargs)


@pytest.mark.parametrize("tol, error", [(True, TypeError), ("1e-3", TypeError), (float("nan"), ValueError)])
def test_a_tolerance_that_is_no_number_is_refused(tol, error):
    with pytest.raises(error, match="tol"):
        SolverSettings(tol=tol)


def test_a_numpy_float_tolerance_is_taken_as_a_float():
    tol = SolverSettings(tol=np.float32(1e-3)).tol
    assert type(tol) is float and tol == pytest.approx(1e-3)


def test_the_loop_refuses_settings_that_are_no_solver_settings():
    with pytest.raises(TypeError, match="settings must be a SolverSettings or None, got dict"):
        solve(None, None, {"tol": 1e-3})
