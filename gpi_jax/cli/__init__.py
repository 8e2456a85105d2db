"""Command lines: ``gpi-solve`` (:mod:`.solve`) and ``gpi-compare`` (:mod:`.compare`).

Their parsers are built without importing JAX, numba or CasADi, so ``--help`` and bad arguments answer at once.
"""
