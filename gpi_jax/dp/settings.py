"""Solver settings: a frozen, hashable record of the solver's knobs, readable without JAX.

The command line builds its parser from these defaults, so this module imports neither JAX nor
the solver. Variants of the algorithm are values here: ``sweep`` is one of :data:`SWEEPS`, and
``improve`` / ``evaluate`` are step functions (when ``None``, the improvement step
:func:`gpi_jax.dp.box.cheaper_step` picks for the grid, and :func:`gpi_jax.dp.bellman.evaluate_step`).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

from gpi_jax.problem.inputs import integer

__all__ = ["SWEEPS", "SolverSettings", "step_name"]

#: Orders of the sweep over ``k``: ``"backward"`` (Gauss-Seidel, the default) or ``"synchronous"`` (Jacobi).
SWEEPS = ("backward", "synchronous")


@dataclasses.dataclass(frozen=True)
class SolverSettings:
    """Frozen solver knobs (see :mod:`gpi_jax.dp.solver` for the stopping rule).

    Attributes:
        tol: stop when the sup-norm Bellman residual is ``<= tol`` [cost units].
        max_iter: most improvement passes (honoured exactly).
        eval_sweeps: evaluation sweeps between improvement passes (0: value iteration).
        sweep: one of :data:`SWEEPS`.
        chunk: steps per compiled call (progress granularity); a divisor of T is used.
        devices: devices the source headings of each improvement step are split over
            (:mod:`gpi_jax.dp.sharding`; the table is the same bit for bit); ``None`` uses all.
        heading_batch: source headings evaluated at once per device (``None``: 1 on a CPU, 8 on
            an accelerator, :func:`gpi_jax.dp.sharding.default_heading_batch`).
        improve: the improvement step ``improve(model, v_next, k, *, mesh, heading_batch) -> (value
            [X, Y, H], policy [X, Y, H] int32)``; ``None``: the one :func:`gpi_jax.dp.box.cheaper_step`
            picks for the grid (:func:`gpi_jax.dp.bellman.improve_step` from about 21^3 on).
            A module-level function, so that it is hashable and names itself in checkpoints.
        evaluate: the policy backup ``evaluate(model, v_next, k, policy, *, mesh, heading_batch) ->
            [X, Y, H]``; ``None``: :func:`gpi_jax.dp.bellman.evaluate_step`.
    """

    tol: float = 1e-3
    max_iter: int = 50
    eval_sweeps: int = 0
    sweep: str = "backward"
    chunk: int = 10
    devices: int | None = 1
    heading_batch: int | None = None
    improve: Callable | None = None
    evaluate: Callable | None = None

    def __post_init__(self) -> None:
        if not (isinstance(self.tol, (int, float)) and math.isfinite(self.tol) and self.tol > 0):
            raise ValueError(f"tol must be a finite number > 0, got {self.tol!r}")
        integer("max_iter", self.max_iter, 1)
        integer("chunk", self.chunk, 1)
        integer("eval_sweeps", self.eval_sweeps, 0)
        integer("devices", self.devices, 1, none_ok=True)
        integer("heading_batch", self.heading_batch, 1, none_ok=True)
        if self.sweep not in SWEEPS:
            raise ValueError(f"sweep must be one of {SWEEPS}, got {self.sweep!r}")
        for name in ("improve", "evaluate"):
            fn = getattr(self, name)
            if fn is not None and not callable(fn):
                raise TypeError(f"{name} must be a step function or None, got {fn!r}")

    @property
    def method(self) -> str:
        """``"value_iteration"`` or ``"gpi(m=N)"``, as tables record it."""
        return "value_iteration" if self.eval_sweeps == 0 else f"gpi(m={self.eval_sweeps})"

    def steps(self, model) -> tuple[Callable, Callable]:
        """``(improve, evaluate)`` for ``model``, the defaults filled in (imports the JAX operators)."""
        from gpi_jax.dp import bellman, box

        return self.improve or box.cheaper_step(model), self.evaluate or bellman.evaluate_step


def step_name(fn: Callable) -> str:
    """``module.qualname`` of a step function: what checkpoints and tables record of it."""
    return f"{getattr(fn, '__module__', '?')}.{getattr(fn, '__qualname__', type(fn).__name__)}"
