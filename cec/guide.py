"""The table as the hybrid's guide: where its NLP starts, and the check that keeps it no worse than the table.

Two uses of a tracking table beside the hybrid's terminal cost (:mod:`cec.hybrid`):

* **The start.** A cold solve starts from a rollout of the table's ``lookup`` policy over the
  horizon on the noise-free error dynamics (:func:`gpi_jax.problem.error_displacement`): the NLP
  then starts in the basin the table chose (round an obstacle on the side it found shorter), not in
  the straight-ahead guess's.
* **The check.** A plan ``(e_0 .. e_N, u_0 .. u_{N-1})`` scores, under the table's own value, its
  ``N``-step lookahead ``J = sum_t gamma^t l(e_t, u_t) + gamma^N V(k + N, e_N)`` (noise-free stages,
  the table's multilinear ``V`` at the end: the table's Q of the plan, not the NLP's local quadratic
  fit of it). The NLP's plan is kept only where ``J(plan) <= J(rollout) + tolerance``. Otherwise the
  controller solves once more from the table's rollout and, if that plan fails the check too,
  applies the table's control and starts its next solve from the rollout. Collision costs are not in
  ``J``'s stages (the NLP's constraints keep its plans out; ``V`` carries them past the end).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from gpi_jax import problem as pb
from gpi_jax.dp.interp import multilinear
from gpi_jax.problem.inputs import finite_number

__all__ = ["GUIDE_TOLERANCE", "TableGuide"]

#: How much worse (in the table's cost units) the NLP's plan may score than the table's rollout.
GUIDE_TOLERANCE = 1.0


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
        from gpi_jax.control.policy import TablePolicy

        self.policy = TablePolicy(table, "lookup", problem=problem)
        self.problem, self.horizon = problem, int(horizon)
        self.tolerance = finite_number("tolerance", tolerance, False)
        self._value = jnp.asarray(table.value, jnp.float32)  # [T, X, Y, H]
        self._axes = tuple(np.asarray(a, dtype=float) for a in table.axes[1:])
        self._roll = jax.jit(self._rollout)
        self._check = jax.jit(self._scores)
        e0, N = np.zeros(3, np.float32), self.horizon
        self._roll(np.int32(0), e0)  # compile now, not in the loop
        self._check(np.int32(0), e0, np.zeros((N + 1, 3), np.float32), np.zeros((N, 2), np.float32))

    def _rollout(self, k, e0):
        p = self.problem

        def step(e, t):
            r0, r1 = pb.reference(p, k + t, jnp), pb.reference(p, k + t + 1, jnp)
            u = self.policy.batch(k + t, jnp.stack([e[0] + r0[0], e[1] + r0[1], e[2] + r0[2]]))
            e1 = e + jnp.stack(pb.error_displacement(p, e[2], u[0], u[1], r0, r1, jnp))
            return e1, (e1, u)

        _, (E, U) = lax.scan(step, e0, jnp.arange(self.horizon, dtype=jnp.int32))
        return jnp.concatenate([e0[None], E]), U

    def _score(self, k, E, U):
        """``J`` of a plan ``E [N + 1, 3]``, ``U [N, 2]`` from step ``k`` (module docstring)."""
        p, N = self.problem, self.horizon
        disc = p.gamma ** jnp.arange(N, dtype=jnp.float32)
        stages = pb.stage_cost(p, E[:-1, 0], E[:-1, 1], E[:-1, 2], U[:, 0], U[:, 1], jnp)
        vN = multilinear(self._value[(k + N) % self._value.shape[0]], self._axes, (False, False, True), E[-1][None],
                         jnp, periods=(None, None, 2 * np.pi))[0]
        return (disc * stages).sum() + p.gamma ** N * vN

    def _scores(self, k, e0, E, U):
        Er, Ur = self._rollout(k, e0)
        return self._score(k, E, U), self._score(k, Er, Ur), Er, Ur

    def rollout(self, k: int, e0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(errors [N + 1, 3], controls [N, 2])`` of the table's policy from error ``e0`` at step ``k``.

        The heading error is not wrapped along the rollout (it continues ``e0[2]``), as in the NLP.
        """
        E, U = self._roll(np.int32(k % self.problem.ref_period), np.asarray(e0, np.float32))
        return np.asarray(E, dtype=float), np.asarray(U, dtype=float)

    def check(self, k: int, errors: np.ndarray, controls: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """The table's rollout ``(errors, controls)`` from ``errors[0]`` where it scores better than the plan
        ``(errors [N + 1, 3], controls [N, 2])`` by more than the tolerance; else ``None``."""
        j_plan, j_roll, E, U = self._check(np.int32(k % self.problem.ref_period), np.asarray(errors[0], np.float32),
                                           np.asarray(errors, np.float32), np.asarray(controls, np.float32))
        if float(j_plan) <= float(j_roll) + self.tolerance:
            return None
        return np.asarray(E, dtype=float), np.asarray(U, dtype=float)
