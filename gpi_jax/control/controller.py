"""The controller contract every closed loop relies on (table policies, the CEC, baselines, yours).

A controller is any callable ``controller(k, state) -> (v, w)``: ``k`` the course step (reference
``r_k``, any integer), ``state`` the world state ``[3]`` ``(x [m], y [m], theta [rad])`` as numpy
(theta not wrapped); it answers a non-finite state with ``problem.safe_control`` and raises
``ValueError`` for a state of another shape. Three optional parts change what the simulator does:

* :class:`BatchController`: a pure-JAX ``batch(k, state) -> u [2]``; :func:`gpi_jax.control.simulate.run_seeds`
  then runs all seeds at once under ``vmap``;
* :class:`ReportsFallback`: ``last_fallback`` says whether the last call used a fallback instead of
  a fresh solution (counted per step in the rollout);
* :class:`TableController`: a ``table`` it was solved from; the simulator checks it against the
  simulated problem first.

The protocols are ``runtime_checkable``: ``isinstance`` tests for the attributes' presence.
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import numpy as np

__all__ = ["Controller", "BatchController", "DEFAULT_POLICY_MODE", "POLICY_MODES", "ReportsFallback", "TableController"]

#: How a table policy acts (:class:`gpi_jax.control.policy.TablePolicy`): ``"lookup"`` (the table's
#: greedy control, interpolated), ``"nearest"`` (the nearest node's control) or ``"lookahead"`` (a
#: one-step lookahead on the table's value from the exact state).
POLICY_MODES = ("lookup", "nearest", "lookahead")
#: The mode the library, the command lines and the tuning use.
DEFAULT_POLICY_MODE = "lookup"


@runtime_checkable
class Controller(Protocol):
    """``controller(k, state [3]) -> (v [m/s], w [rad/s])``."""

    def __call__(self, k: int, state: np.ndarray) -> tuple[float, float]: ...


@runtime_checkable
class BatchController(Controller, Protocol):
    """A controller with a pure-JAX policy ``batch(k [], state [3]) -> u [2]`` (vmapped over seeds)."""

    def batch(self, k: Any, state: Any) -> Any: ...


@runtime_checkable
class ReportsFallback(Protocol):
    """A controller that says whether its last call fell back (e.g. a failed NLP solve)."""

    @property
    def last_fallback(self) -> bool: ...


@runtime_checkable
class TableController(Protocol):
    """A controller read from a GPI table (:class:`gpi_jax.io.tables.Table`), checked against the problem."""

    table: Any
