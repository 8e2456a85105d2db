"""Receding-horizon certainty-equivalent control (CasADi) on the shared problem definition.

Public API:
    :class:`CECController`: ``controller(k, state) -> (v, w)``, one NLP built once and re-solved
        with parameters (ipopt, fatrop or sqpmethod/qrqp), warm started, with explicit fallbacks.
    :func:`terminal_from_table`: multilinear terminal cost from a GPI value table.
    :class:`QuadraticTableTerminal`: smooth terminal cost refitted from a table at every solve.
    :func:`hybrid_controller`: the CEC with a table's value as terminal cost (the hybrid).
"""

from cec.controller import SOLVERS, CECController, Plan, error_step_function
from cec.hybrid import HYBRID_HORIZON, hybrid_controller
from cec.terminal import QuadraticTableTerminal, terminal_from_table

__all__ = ["CECController", "HYBRID_HORIZON", "Plan", "QuadraticTableTerminal", "SOLVERS", "error_step_function",
           "hybrid_controller", "terminal_from_table"]
