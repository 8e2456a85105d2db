"""Receding-horizon certainty-equivalent control (CasADi) on the shared problem definition.

Public API:
    :class:`CECController`: ``controller(k, state) -> (v, w)``, one NLP built once and re-solved
        with parameters (ipopt, fatrop or sqpmethod/qrqp), warm started, with explicit fallbacks.
    :func:`terminal_from_table`: multilinear terminal cost from a GPI value table.
    :class:`QuadraticTableTerminal`: smooth terminal cost refitted from a table at every solve
        (the hybrid controller's).
"""

from cec.controller import SOLVERS, CECController, Plan, error_step_function
from cec.terminal import QuadraticTableTerminal, terminal_from_table

__all__ = ["CECController", "Plan", "QuadraticTableTerminal", "SOLVERS", "error_step_function",
           "terminal_from_table"]
