"""gpi-jax: JAX dynamic programming for stochastic tracking on dense grids.

The public names load their modules on first use, so that importing one part (``gpi_jax.problem``
from the CEC, say) does not load the solver.
"""

from __future__ import annotations

import importlib
from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("gpi-jax")
except PackageNotFoundError:  # a source tree that was not installed
    __version__ = "0+unknown"

_EXPORTS = {
    "EDGE_RULES": "grid", "Grid": "grid",
    "Problem": "problem",
    "TransitionModel": "transitions", "build_model": "transitions",
    "MDPMatrices": "csr", "csr_blocks": "csr", "to_csr": "csr",
    "read_track": "problem",
    "SolveResult": "solver", "SolverSettings": "solver", "solve_model": "solver",
    "Table": "tables", "TableError": "tables", "load_table": "tables", "save_table": "tables",
    "TablePolicy": "policy", "load_policy": "policy",
    "p_controller": "simulate", "run_course": "simulate", "run_seeds": "simulate",
    "Controller": "controller",
}

__all__ = sorted(_EXPORTS) + ["__version__"]


def __getattr__(name: str):
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'gpi_jax' has no attribute {name!r}")
    value = getattr(importlib.import_module(f"gpi_jax.{module}"), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))
