r"""Finite horizons: backward induction on the one backup, exact for the model.

For ``H`` stages and a terminal cost ``g``, with a backup's ``Q_k`` (:mod:`gpi_jax.dp.backup`; its
continuation reads stage ``k + 1`` of the occupancy, stage ``H`` included):

.. math:: V_H = g, \qquad V_k = \min_u Q_k[V_{k+1}](\cdot, u), \qquad
          \pi_k = \operatorname{arg\,min}_u Q_k[V_{k+1}](\cdot, u), \qquad k = H-1, \dots, 0,

``H`` backups in one ``lax.scan``: no iteration, no residual, no stopping rule. ``gamma`` may be 1.
The only error is the dtype's rounding: each computed backup lies within ``delta``
(:func:`gpi_jax.dp.loop.rounding`) of the exact one and the operators are ``gamma``-Lipschitz, so
``max_k ||V_k - V_k^*||_inf <= delta sum_{k<H} gamma^k``, the result's ``error_bound``.

A stage's model is the backup's step ``k`` where it has one per stage (a grid MDP with a horizon), or
its one step (a stationary :class:`~gpi_jax.dp.explicit_mdp.ExplicitMDP`). Two variants, as values:
a ``policy [H, *S]`` evaluates it (``T_pi`` in place of ``T``), and an *absorption* ``(mask [H, *S],
fixed [H, *S])`` holds ``V_k = fixed_k`` where ``mask_k`` (the reach-avoid recursion of
:mod:`gpi_jax.dp.reach`).
"""

from __future__ import annotations

import functools
import math
import time

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from gpi_jax.dp.gpi import SolveResult
from gpi_jax.dp.grid_mdp import node_states
from gpi_jax.dp.loop import rounding
from gpi_jax.dp.memory import require_bytes
from gpi_jax.dp.settings import SolverSettings, discount_sum, or_default

__all__ = ["induction", "solve_horizon", "terminal_values"]


@functools.partial(jax.jit, static_argnums=(0, 1))
def induction(backup, horizon: int, data, terminal, policy=None, absorb=None):
    """Backward induction from ``terminal [*S]`` over ``horizon`` stages (module docstring).

    Args:
        backup: the problem's backup (static); ``data`` its arrays.
        policy: ``[H, *S]`` int32 control indices to evaluate (``None``: minimise).
        absorb: ``(mask [H, *S] bool, fixed [H, *S])``, or ``None``.

    Returns:
        ``(value [H + 1, *S], policy [H, *S] int32)``.
    """
    T = backup.steps
    per_stage = policy is not None and T != horizon  # fewer models than stages: a policy per stage
    pdata = None if policy is None or per_stage else backup.policy_data(data, policy)

    def stage(v_next, k):
        m = k % T if T > 1 else 0
        if policy is None:
            v, p = backup.improve(data, v_next, m)
        else:
            pd = backup.policy_data(data, jnp.broadcast_to(policy[k], (T, *policy.shape[1:]))) if per_stage else pdata
            v, p = backup.evaluate(data, pd, v_next, m), policy[k]
        v = v.astype(terminal.dtype)
        if absorb is not None:
            v = jnp.where(absorb[0][k], absorb[1][k].astype(v.dtype), v)
        return v, (v, p.astype(jnp.int32))

    _, (V, P) = lax.scan(stage, terminal, jnp.arange(horizon, dtype=jnp.int32), reverse=True)
    return jnp.concatenate([V, terminal[None]]), P


def _check_tables(backup, horizon: int) -> None:
    """Refuses a horizon whose value ``[H + 1, *S]`` and policy ``[H, *S]`` (on the device, then on the
    host) would not fit the memory available, before anything is allocated."""
    S = math.prod(backup.state_shape)
    need = 2 * S * ((horizon + 1) * np.dtype(backup.dtype).itemsize + horizon * 4)
    require_bytes(need, f"a horizon of {horizon} stages over {S} states needs",
                  " for its value [H + 1, S] and policy [H, S] (device and host)", "; shorten the horizon")


def solve_horizon(backup, data, terminal, settings: SolverSettings | None = None, *, horizon: int) -> SolveResult:
    """The finite-horizon solve of ``backup`` from ``terminal [*S]``: value ``[H + 1, *S]``, policy ``[H, *S]``.

    The result is exact for the model (``converged=True``, ``residual=0``, ``method="backward_induction"``,
    ``stopping="exact"``); its ``error_bound`` is the rounding bound of the module docstring.

    Raises:
        ValueError: the tables of ``horizon`` stages would not fit the memory available (checked first).
        FloatingPointError: the value became non-finite.
    """
    settings = or_default(settings).resolved(backup.defaults, backup.steps)
    _check_tables(backup, horizon)
    t0 = time.perf_counter()
    induction.lower(backup, horizon, data, terminal).compile()  # JAX's cache: nearly free the second time
    t1, c1 = time.perf_counter(), time.process_time()
    V, P = jax.block_until_ready(induction(backup, horizon, data, terminal))
    t2, c2 = time.perf_counter(), time.process_time()
    value = np.asarray(V)
    if not np.all(np.isfinite(value)):
        raise FloatingPointError(f"backward induction reached non-finite values at stages "
                                 f"{np.flatnonzero(~np.isfinite(value).reshape(len(value), -1).all(1)).tolist()}")
    scale = float(np.abs(value).max(initial=0.0))
    delta = rounding(terms=backup.terms, dtype=value.dtype, scale=scale, collision_cost=backup.collision_cost,
                     gamma=backup.gamma)
    return SolveResult(value=value, policy_index=np.asarray(P), converged=True, residual=0.0,
                       error_bound=delta * discount_sum(backup.gamma, horizon), iterations=horizon,
                       residual_history=(), method="backward_induction", sweep="backward", stopping="exact",
                       backup=backup.name, improvement_steps=horizon, evaluation_sweeps=0, shifted_passes=0,
                       compile_seconds=t1 - t0, solve_seconds=t2 - t1, cpu_seconds=c2 - c1, settings=settings,
                       record=backup.record())


def terminal_values(mdp, dtype=jnp.float32) -> jax.Array:
    """``[n1, ..., nN]``: a grid MDP's terminal cost on every node (0 without ``terminal``).

    Raises:
        TypeError: ``terminal`` returned complex values.
        ValueError: it failed (naming its error), gave a shape that does not broadcast to the nodes', or
            non-finite values.
    """
    shape = mdp.shape[1:]
    if mdp.terminal is None:
        return jnp.zeros(shape, dtype)
    x = node_states(mdp, jnp)
    try:
        raw = jnp.asarray(mdp.terminal(x, jnp))
        v = jnp.broadcast_to(raw, x.shape[:1])
    except Exception as exc:  # noqa: BLE001 - any failure is the user's function's
        raise ValueError(f"terminal(x, xp) failed on the nodes x {tuple(x.shape)}: {type(exc).__name__}: "
                         f"{exc}") from None
    if jnp.iscomplexobj(raw):
        raise TypeError(f"terminal returned complex values ({raw.dtype}); a cost is real")
    v = v.astype(dtype)
    if not bool(jnp.all(jnp.isfinite(v))):
        raise ValueError(f"terminal returned non-finite values on {int((~jnp.isfinite(v)).sum())} nodes")
    return v.reshape(shape)
