"""Receding-horizon certainty-equivalent control (CasADi) on the shared problem definition.

The controller itself is tracked in its own issue; this package is a placeholder
so that the distribution layout is final.
"""

__all__: list[str] = []
