"""The README's picture: the default world's closed-loop paths of GPI, the CEC and the hybrid.

    python docs/make_figures.py            # writes docs/figures/closed_loop.png

Solves the default table (``python -m gpi_jax.solve --nx 41``'s problem and grid, into a temporary
folder), then runs the three controllers on the course stream (seed 0, 240 steps) and draws their
paths over the map and the reference.
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path


def main() -> None:
    import cec
    from gpi_jax import Grid, Problem, build_model, load_policy, load_table, run_course, save_table, solve_model
    from gpi_jax.control.plots import plot_paths

    out = Path(__file__).parent / "figures" / "closed_loop.png"
    out.parent.mkdir(exist_ok=True)
    problem = Problem()
    grid = Grid.for_problem(problem, nx=41)
    with tempfile.TemporaryDirectory() as folder:
        path = save_table(Path(folder) / "t.h5", problem, grid, solve_model(build_model(problem, grid)))
        controllers = {"gpi": load_policy(path), "cec": cec.CECController(problem),
                       "hybrid": cec.hybrid_controller(load_table(path), problem)}
        runs = {name: run_course(problem, ctrl) for name, ctrl in controllers.items()}
    plot_paths(problem, runs, out, title="the default world, seed 0: GPI table, CEC and hybrid")
    print(f"wrote {out}")


if __name__ == "__main__":
    sys.exit(main())
