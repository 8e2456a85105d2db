"""Receding-horizon certainty-equivalent control (CasADi) on the shared problem definition.

Public API:
    :class:`CECController`: ``controller(k, state) -> (v, w)``, one NLP built once and re-solved
        with parameters (ipopt, fatrop or sqpmethod/qrqp), warm started, with explicit fallbacks.
    :class:`CECSettings`: the frozen settings of the transcription and the solver.
    :class:`QuadraticTableTerminal`: smooth terminal cost refitted from a table at every solve.
    :func:`hybrid_controller`: the CEC with a table's value as terminal cost (the hybrid).
"""

from cec.controller import CECController, Plan
from cec.hybrid import HYBRID_HORIZON, hybrid_controller
from cec.nlp import error_step_function
from cec.settings import SOLVERS, CECSettings
from cec.terminal import QuadraticTableTerminal

__all__ = ["CECController", "CECSettings", "HYBRID_HORIZON", "Plan", "QuadraticTableTerminal", "SOLVERS",
           "error_step_function", "hybrid_controller"]
