"""The hybrid controller: the CEC with a GPI table's value as its terminal cost.

One cost everywhere: the NLP's stage costs are the table's :class:`gpi_jax.Problem` costs, and its
terminal cost at stage ``N`` is a smooth local fit of the table's ``V(k + N, .)``
(:class:`cec.terminal.QuadraticTableTerminal`), so the short horizon is closed by the value of
the stochastic problem instead of the state cost alone. When a solve fails and no plan is left,
the table's own ``lookup`` policy acts. The table also guides the NLP (:mod:`cec.guide`): cold solves
start from a rollout of its policy, and a plan that the table's value scores worse than that rollout
is re-solved from the rollout or replaced by the table's control. ``settings.chance`` adds the chance
constraint of :mod:`cec.chance` (the table must then hold a collision probability).
"""

from __future__ import annotations

import dataclasses
from typing import Any

from cec.controller import CECController
from cec.settings import CECSettings
from cec.terminal import QuadraticTableTerminal

__all__ = ["HYBRID_BACKOFF", "HYBRID_BOX", "HYBRID_CLEARANCE", "HYBRID_HORIZON", "hybrid_controller"]

#: The hybrid's horizon (``benchmarks/tune_hybrid.py --horizon ...``, README).
HYBRID_HORIZON = 10
#: The hybrid's obstacle back-off (:attr:`cec.settings.CECSettings.backoff`), one step safer than the plain CEC's.
HYBRID_BACKOFF = 2.8
#: Half-widths (m, m, rad) of the neighbourhood the terminal quadratic is fitted over.
HYBRID_BOX = (0.3, 0.3, 0.6)
#: Samples of the fit closer than this to a disc [m] are left out (None: none are).
HYBRID_CLEARANCE = 0.3


def hybrid_controller(table: Any, problem: Any = None, settings: CECSettings | None = None, *, radius: int = 1,
                      scale: float = 1.0, box: tuple[float, float, float] | None = HYBRID_BOX,
                      split_state_cost: bool = True, clearance: float | None = HYBRID_CLEARANCE,
                      guide: bool = True, tolerance: float | None = None, **cec_options: Any) -> CECController:
    """The CEC of ``problem`` with ``table``'s value as terminal cost and its lookup policy as fallback.

    Args:
        table: a loaded tracking :class:`gpi_jax.io.format.Table`, or the path of its file (loaded with
            :func:`gpi_jax.load_table`).
        problem: the problem to control; the table must have been solved for it (checked, naming the
            fields that differ). ``None`` takes the table's own (not possible for a user cost).
        settings: the CEC's settings (default: ``CECSettings(horizon=HYBRID_HORIZON,
            backoff=HYBRID_BACKOFF)``). With ``settings.chance`` the table must hold a collision probability.
        radius, scale, box, split_state_cost, clearance: of the terminal fit
            (:class:`cec.terminal.QuadraticTableTerminal`; ``box`` ``None`` fits the
            ``(2 radius + 1)^3`` nodes around the terminal guess instead).
        guide: whether the table guides the NLP (:class:`cec.guide.TableGuide`: rollout starts, plan check).
        tolerance: the guide's slack (default :data:`cec.guide.GUIDE_TOLERANCE`).
        cec_options: further :class:`cec.CECController` arguments: ``solver_options`` and
            :class:`cec.settings.CECSettings` fields (``horizon``, ``solver``, margins, ...).
    """
    import os

    from gpi_jax.control.policy import TablePolicy
    from gpi_jax.io.format import Table
    from gpi_jax.io.tables import TableError, load_table

    if isinstance(table, (str, os.PathLike)):
        table = load_table(table, kind="tracking")
    elif not isinstance(table, Table):
        raise TypeError(f"table must be a loaded Table or the path of a table file, got {type(table).__name__}")
    elif table.kind != "tracking":
        raise TableError(f"table {table.path!r} is of kind {table.kind!r}; the hybrid needs a tracking table")
    if table.problem.horizon is not None:
        raise TableError(f"table {table.path!r} holds a finite horizon of {table.problem.horizon} steps; the hybrid's "
                         "terminal reads a discounted table's value")
    if problem is None:
        problem = table.problem
    if settings is None:
        settings = CECSettings(horizon=HYBRID_HORIZON, backoff=HYBRID_BACKOFF)
    fields = {f.name for f in dataclasses.fields(CECSettings)}  # the rest goes to CECController (it names unknowns)
    settings = settings.replace(**{k: cec_options.pop(k) for k in list(cec_options) if k in fields})
    terminal = QuadraticTableTerminal(table, radius=radius, scale=scale, problem=problem, box=box,
                                      split_state_cost=split_state_cost, clearance=clearance)
    if guide:
        from cec.guide import GUIDE_TOLERANCE, TableGuide

        guide = TableGuide(table, problem, settings.horizon,
                           tolerance=GUIDE_TOLERANCE if tolerance is None else tolerance)
    return CECController(problem, settings, terminal=terminal, fallback=TablePolicy(table, "lookup", problem=problem),
                         chance_table=table if settings.chance is not None else None, guide=guide or None,
                         **cec_options)
