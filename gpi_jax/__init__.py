"""gpi-jax: JAX dynamic programming for stochastic tracking on dense grids."""

from gpi_jax.grid import EDGE_RULES, Grid
from gpi_jax.policy import TablePolicy, load_policy
from gpi_jax.problem import Problem
from gpi_jax.simulate import p_controller, run_course, run_seeds
from gpi_jax.solver import SolveResult, SolverSettings, solve_model
from gpi_jax.tables import Table, TableError, load_table, save_table
from gpi_jax.transitions import MDPMatrices, TransitionModel, build_model, csr_blocks, to_csr

__version__ = "0.1.0"

__all__ = [
    "EDGE_RULES",
    "Grid",
    "MDPMatrices",
    "Problem",
    "SolveResult",
    "SolverSettings",
    "Table",
    "TableError",
    "TablePolicy",
    "TransitionModel",
    "build_model",
    "csr_blocks",
    "load_policy",
    "load_table",
    "p_controller",
    "run_course",
    "run_seeds",
    "save_table",
    "solve_model",
    "to_csr",
    "__version__",
]
