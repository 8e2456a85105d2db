"""A grid MDP's reach-avoid policy at any state: the DP's own decision rule, evaluated where the state is.

:func:`gpi_jax.reach_avoid` decides on the nodes by ``argmax_u Q_k(x, u)`` with the sets tested at the
quadrature points (:mod:`gpi_jax.dp.reach_model`). :class:`ReachPolicy` makes the same decision at the
exact, off-node state: the points of ``step(k, x, u) + sigma z``, their membership, and the next stage's
value interpolated at the free ones. On the nodes it is the table's policy (up to ties); between them it
is the policy whose probability the DP computes, which a lookup of the table's controls is not (controls
interpolated across a switch of a bang-bang policy are neither of its sides).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from gpi_jax.dp.grid_mdp import GridMDP
from gpi_jax.dp.reach import ReachResult, outside_free
from gpi_jax.dp.reach_model import point_terms

__all__ = ["ReachPolicy"]


class ReachPolicy:
    """The controller of a grid MDP's :class:`~gpi_jax.dp.reach.ReachResult` (``batch`` for the simulator).

    Args:
        mdp: the :class:`GridMDP` it was solved for.
        result: ``reach_avoid(mdp, target=target, avoid=avoid, horizon=H)``.
        target, avoid: the same sets (``avoid=None``: outside ``mdp.free``).
    """

    def __init__(self, mdp: GridMDP, result: ReachResult, *, target, avoid=None) -> None:
        if not isinstance(mdp, GridMDP):
            raise TypeError(f"mdp must be a GridMDP, got {type(mdp).__name__}")
        if not isinstance(result, ReachResult) or result.value.shape[1:] != mdp.shape[1:]:
            raise ValueError(f"result must be this MDP's ReachResult (value [H + 1, {mdp.shape[1:]}])")
        self.mdp, self.target = mdp, target
        self.avoid = avoid if avoid is not None else outside_free(mdp)
        self._value = jnp.asarray(result.value.reshape(len(result.value), -1))  # [H + 1, S] (unbounded: [1, S])
        self._controls = jnp.asarray(mdp.controls, self._value.dtype)
        self._single = jax.jit(self.batch)

    def q_values(self, k, state):
        """``[A]``: the probability of each control at ``state [N]`` and stage ``k`` (the DP's ``Q_k``)."""
        idx, prob, won = point_terms(self.mdp, k, jnp.asarray(state)[None], self._controls, self.target, self.avoid,
                                     self._value.dtype)
        nxt = self._value[jnp.minimum(k + 1, len(self._value) - 1)]  # past the horizon: its terminal, 0
        return won[0] + (prob[0] * nxt[idx[0]]).sum(-1)

    def batch(self, k, state):
        """Pure JAX: ``(k [], state [N]) -> u [m]``, the first maximiser."""
        return self._controls[jnp.argmax(self.q_values(k, state))]

    def __call__(self, k: int, state) -> tuple[float, ...]:
        x = np.asarray(state, dtype=float)
        return tuple(np.asarray(self._single(np.int32(k), x.astype(self._value.dtype))).tolist())
