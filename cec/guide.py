"""The table as the hybrid's guide: where its NLP starts, and the check that keeps it no worse than the table.

Two uses of a tracking table beside the hybrid's terminal cost (:mod:`cec.hybrid`):

* **The start.** A cold solve starts from a rollout of the table's ``lookup`` policy over the
  horizon on the noise-free error dynamics (:func:`gpi_jax.problem.error_displacement`): the NLP
  then starts in the basin the table chose (round an obstacle on the side it found shorter), not in
  the straight-ahead guess's.
* **The check.** With ``Q(k, x, u) = l(k, x, u) + E[lambda 1(x' outside F) + gamma V(k + 1, x')]``
  the table's one-step lookahead (:class:`gpi_jax.control.lookahead.TrackingLookahead`), the NLP's
  first control ``u`` is kept only where ``Q(u) <= Q(u_table) + tolerance``. Otherwise the controller
  solves once more from the table's rollout and, if that plan's control fails the check too, applies
  the table's control and starts its next solve from the rollout.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from gpi_jax import problem as pb
from gpi_jax.problem.inputs import finite_number

__all__ = ["GUIDE_TOLERANCE", "TableGuide"]

#: How much worse (in the table's cost units) the NLP's control may score under the table's Q.
GUIDE_TOLERANCE = 5.0


class TableGuide:
    """A tracking table's rollout and lookahead check for the CEC (see the module docstring).

    Args:
        table: a loaded tracking :class:`gpi_jax.io.format.Table`.
        problem: the problem it was solved for (checked).
        horizon: ``N``, the rollout's steps.
        tolerance: the check's slack [cost units], ``>= 0``.

    Attributes:
        policy: the table's ``lookup`` :class:`gpi_jax.control.policy.TablePolicy`.
    """

    def __init__(self, table: Any, problem: Any, horizon: int, *, tolerance: float = GUIDE_TOLERANCE) -> None:
        from gpi_jax.control.lookahead import TrackingLookahead
        from gpi_jax.control.policy import TablePolicy

        self.policy = TablePolicy(table, "lookup", problem=problem)
        self.problem, self.horizon = problem, int(horizon)
        self.tolerance = finite_number("tolerance", tolerance, False)
        look = TrackingLookahead(table, problem)
        self._roll = jax.jit(self._rollout)
        self._q = jax.jit(look.q_controls)
        self._roll(np.int32(0), np.zeros(3, np.float32))  # compile now, not in the loop
        self._q(np.int32(0), np.zeros(3, np.float32), np.zeros((2, 2), np.float32))

    def _rollout(self, k, e0):
        p = self.problem

        def step(e, t):
            r0, r1 = pb.reference(p, k + t, jnp), pb.reference(p, k + t + 1, jnp)
            u = self.policy.batch(k + t, jnp.stack([e[0] + r0[0], e[1] + r0[1], e[2] + r0[2]]))
            e1 = e + jnp.stack(pb.error_displacement(p, e[2], u[0], u[1], r0, r1, jnp))
            return e1, (e1, u)

        _, (E, U) = lax.scan(step, e0, jnp.arange(self.horizon, dtype=jnp.int32))
        return jnp.concatenate([e0[None], E]), U

    def rollout(self, k: int, e0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(errors [N + 1, 3], controls [N, 2])`` of the table's policy from error ``e0`` at step ``k``.

        The heading error is not wrapped along the rollout (it continues ``e0[2]``), as in the NLP.
        """
        E, U = self._roll(np.int32(k % self.problem.ref_period), np.asarray(e0, np.float32))
        return np.asarray(E, dtype=float), np.asarray(U, dtype=float)

    def prefer_table(self, k: int, state: np.ndarray, u: np.ndarray) -> np.ndarray | None:
        """The table's control at world ``state``, step ``k``, where it scores better than ``u`` by more than the
        tolerance under the table's Q; else ``None``."""
        u_tab = np.asarray(self.policy(k, state), dtype=float)
        q = np.asarray(self._q(np.int32(k % self.problem.ref_period), np.asarray(state, np.float32),
                               np.stack([np.asarray(u, float), u_tab]).astype(np.float32)))
        return u_tab if q[0] > q[1] + self.tolerance else None
