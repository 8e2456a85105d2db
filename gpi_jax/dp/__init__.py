"""The dynamic-programming core: grid, transition model, Bellman operators, sweeps and the solver.

Import the modules themselves (``gpi_jax.dp.solver``, ...); this package file loads nothing, so that
reading the settings (:mod:`gpi_jax.dp.settings`) does not start JAX.
"""
