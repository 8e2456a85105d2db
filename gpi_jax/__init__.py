"""gpi-jax: JAX dynamic programming for stochastic tracking on dense grids."""

from gpi_jax.grid import EDGE_RULES, Grid
from gpi_jax.problem import Problem
from gpi_jax.solver import SolveResult, SolverSettings, solve_model
from gpi_jax.transitions import MDPMatrices, TransitionModel, build_model, to_csr

__version__ = "0.1.0"

__all__ = [
    "EDGE_RULES",
    "Grid",
    "MDPMatrices",
    "Problem",
    "SolveResult",
    "SolverSettings",
    "TransitionModel",
    "build_model",
    "solve_model",
    "to_csr",
    "__version__",
]
