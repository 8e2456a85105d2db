r"""The tracking table policy's collision probability over its next ``H`` steps, exact for the model.

With ``occ_k`` the occupancy of step ``k`` (1 where a node's world position is outside the free
space) and ``pi`` the table policy, the probability ``C^h_k(e)`` of at least one collision in the
next ``h`` steps from error state ``e`` at step ``k`` is

.. math:: C^0 = 0, \qquad C^h_k(e) = \sum_j p_j \big(occ_{k+1}(e_j) + (1 - occ_{k+1}(e_j))\, C^{h-1}_{k+1}(e_j)\big),

the tracking backup's ``T_pi`` with no stage cost, ``gamma = 1``, a collision cost of 1 and the value
held at 0 on occupied nodes (a collision ends the count); ``H`` synchronous sweeps over the period's
``T`` steps give every start step at once. The model is the solve's: the same quadrature, kernels and
occupancy on the nodes; how far that is from the simulated world, ``docs/method.md`` says.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from gpi_jax.dp.backups.tracking import TrackingBackup
from gpi_jax.dp.settings import SolverSettings, or_default
from gpi_jax.dp.transitions import TransitionModel
from gpi_jax.problem.inputs import integer

__all__ = ["collision_probability"]


@functools.partial(jax.jit, static_argnums=(0, 3))
def _sweeps(backup: TrackingBackup, model: TransitionModel, policy, horizon: int):
    T = backup.steps
    held = model.occupancy[..., None] > 0  # [T, X, Y, 1]: the count ends at a collision

    def sweep(C):
        return lax.map(lambda k: backup.evaluate(model, policy, C[(k + 1) % T], k), jnp.arange(T, dtype=jnp.int32))

    masked = lax.fori_loop(0, horizon - 1, lambda _, C: jnp.where(held, 0.0, sweep(C)).astype(C.dtype),
                           jnp.zeros(policy.shape, model.state_cost.dtype))
    return sweep(masked)


def collision_probability(model: TransitionModel, policy_index, horizon: int,
                          settings: SolverSettings | None = None) -> np.ndarray:
    """``[T, X, Y, H]``: the probability, under the model, that ``policy_index`` collides within ``horizon`` steps.

    Args:
        model: the solve's :class:`~gpi_jax.dp.transitions.TransitionModel`.
        policy_index: ``[T, X, Y, H]`` the table policy's control indices.
        horizon: ``H >= 1`` steps.
        settings: the devices and heading batch of the sweeps (the solve's).
    """
    horizon = integer("horizon", horizon, 1)
    pol = jnp.asarray(np.asarray(policy_index, np.int32))
    if pol.shape != (model.occupancy.shape[0], *model.state_cost.shape):
        raise ValueError(f"policy_index has shape {pol.shape}, expected {(model.occupancy.shape[0],)}"
                         f" + {model.state_cost.shape}")
    counting = dataclasses.replace(model, state_cost=jnp.zeros_like(model.state_cost),
                                   control_cost=jnp.zeros_like(model.control_cost), gamma=1.0, collision_cost=1.0)
    backup = TrackingBackup.of(counting, or_default(settings))
    out = np.asarray(_sweeps(backup, backup.place(counting), backup.place(pol), horizon))
    return np.clip(out, 0.0, 1.0)
