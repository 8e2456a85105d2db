"""Receding-horizon certainty-equivalent control (CasADi) on the shared problem definition.

Public API:
    :class:`CECController`: ``controller(k, state) -> (v, w)``, one NLP built once and re-solved
        with parameters (ipopt, fatrop or sqpmethod/qrqp), warm started, with explicit fallbacks.
    :func:`terminal_from_table`: terminal cost from a GPI value table (hybrid controller hook).
    :data:`TUNED_WEIGHTS`: the CEC's default cost weights.
"""

from cec.controller import SOLVERS, TUNED_WEIGHTS, CECController, Plan, error_step_function
from cec.terminal import terminal_from_table

__all__ = ["CECController", "Plan", "SOLVERS", "TUNED_WEIGHTS", "error_step_function", "terminal_from_table"]
