"""gpi-jax: JAX dynamic programming for stochastic tracking on dense grids.

Subpackages by role: :mod:`gpi_jax.problem` (definition), :mod:`gpi_jax.dp` (grid, model, operators,
solver), :mod:`gpi_jax.io` (tables), :mod:`gpi_jax.control` (policies, simulator, plots) and
:mod:`gpi_jax.cli` (command lines). The public names below load their modules on first use, so that
importing one part (``gpi_jax.problem`` from the CEC, say) does not load the solver.
"""

from __future__ import annotations

from importlib.metadata import PackageNotFoundError, version

from gpi_jax.lazy import lazy_exports

try:
    __version__ = version("gpi-jax")
except PackageNotFoundError:  # a source tree that was not installed
    __version__ = "0+unknown"

_EXPORTS = {
    "EDGE_RULES": "dp.grid", "Grid": "dp.grid",
    "Problem": "problem", "read_track": "problem",
    "TransitionModel": "dp.transitions", "build_model": "dp.transitions",
    "SolveResult": "dp.solver", "SolverSettings": "dp.settings", "solve_model": "dp.solver",
    "MDPMatrices": "io.csr", "csr_blocks": "io.csr", "to_csr": "io.csr", "to_sa_pairs": "io.csr",
    "Table": "io.tables", "TableError": "io.tables", "load_table": "io.tables", "save_table": "io.tables",
    "TablePolicy": "control.policy", "load_policy": "control.policy",
    "p_controller": "control.simulate", "run_course": "control.simulate", "run_seeds": "control.simulate",
    "Controller": "control.controller",
    "GridMDP": "dp.grid_mdp", "ExplicitMDP": "dp.explicit_mdp", "MDPResult": "dp.solve_mdp",
    "solve_mdp": "dp.solve_mdp", "prepare": "dp.prepared", "PreparedMDP": "dp.prepared",
    "RESIDUAL": "dp.settings", "SPAN": "dp.settings", "StoppingRule": "dp.settings",
    "KRYLOV": "dp.settings", "Krylov": "dp.settings",
    "reach_avoid": "dp.reach", "ReachResult": "dp.reach", "policy_probability": "control.probability",
    "Estimate": "control.probability", "ReachPolicy": "control.reach_policy",
    "tracking_mdp": "dp.tracking_mdp", "save_mdp_table": "io.mdp_tables", "load_mdp_table": "io.mdp_tables",
    "load_mdp_policy": "io.mdp_tables", "MDPPolicy": "control.mdp_policy", "simulate_mdp": "control.simulate_mdp",
}

__all__ = sorted(_EXPORTS) + ["__version__"]


__getattr__, __dir__ = lazy_exports("gpi_jax", _EXPORTS, globals())
