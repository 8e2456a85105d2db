"""Receding-horizon certainty-equivalent control (CasADi) on the shared problem definition.

Public API:
    :class:`CECController`: ``controller(k, state) -> (v, w)``, one NLP built once and re-solved
        with parameters (ipopt, fatrop or sqpmethod/qrqp), warm started, with explicit fallbacks.
    :class:`CECSettings`: the frozen settings of the transcription and the solver.
    :class:`QuadraticTableTerminal`: smooth terminal cost refitted from a table at every solve.
    :func:`hybrid_controller`: the CEC with a table's value as terminal cost (the hybrid).
    :class:`TableChance`: the chance constraint from a table's collision probability.
    :class:`TableGuide`: a table's rollout starts and lookahead check for the hybrid.

The names load their modules on first use, so that ``python -m cec.compare --help`` does not load
CasADi.
"""

from __future__ import annotations

from gpi_jax.lazy import lazy_exports

_EXPORTS = {
    "CECController": "controller", "Plan": "controller",
    "HYBRID_HORIZON": "hybrid", "hybrid_controller": "hybrid",
    "error_step_function": "nlp",
    "SOLVERS": "settings", "CECSettings": "settings", "TIME_LIMIT": "settings",
    "QuadraticTableTerminal": "terminal",
    "CEC_CHANCE": "chance", "TableChance": "chance", "TableGuide": "guide",
}

__all__ = sorted(_EXPORTS)


__getattr__, __dir__ = lazy_exports("cec", _EXPORTS, globals())
