"""The tracking problem solved twice: by the structured model and as a generic GridMDP (issue: any MDP).

    python benchmarks/generic_tracking.py --out docs/data/generic_tracking.json

A 20-pose circle track with two discs, a 13 x 13 x 13 error grid (uniform headings, clamped edges),
5 x 5 controls: :func:`gpi_jax.solve_model` on the structured model and :func:`gpi_jax.solve_mdp` on
:func:`gpi_jax.dp.tracking_mdp.tracking_mdp`, both to ``--tol`` in ``--dtype``: the same loop with two
backups, value iteration on both. Reports the largest value difference
relative to ``max |V|`` and the greedy controls that differ, each with the gap of the two controls'
Q-values (float64, from the structured model and its own value) relative to ``max |V|``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from report import write_report  # noqa: E402


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=13)
    ap.add_argument("--tol", type=float, default=1e-5)
    ap.add_argument("--dtype", choices=("float32", "float64"), default="float32", help="both solves' dtype")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args(argv)

    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp

    from gpi_jax import Grid, Problem, SolverSettings, build_model, solve_mdp, solve_model
    from gpi_jax.dp.bellman import q_values_step
    from gpi_jax.dp.tracking_mdp import tracking_mdp

    angle = 2 * np.pi * np.arange(20) / 20
    track = np.stack([0.8 * np.cos(angle), 0.8 * np.sin(angle), angle + np.pi / 2], axis=-1)
    problem = Problem(track=track, obstacles=((0.0, 0.0, 0.35), (1.3, 0.6, 0.25)))
    grid = Grid.for_problem(problem, nx=args.n, nth=args.n, nv=5, nw=5, theta_concentration=0.0)
    settings = SolverSettings(tol=args.tol, max_iter=5000, eval_sweeps=0)  # value iteration on both
    t0 = time.perf_counter()
    model = build_model(problem, grid, dtype=args.dtype)
    structured = solve_model(model, settings, progress=False)
    t1 = time.perf_counter()
    generic = solve_mdp(tracking_mdp(problem, grid), settings, dtype=args.dtype)
    t2 = time.perf_counter()
    va, vb = np.asarray(structured.value, float), np.asarray(generic.value, float)
    scale = float(np.abs(va).max())
    differ = np.argwhere(np.asarray(structured.policy_index) != generic.policy_index)
    model64 = build_model(problem, grid, dtype="float64")
    gaps = []
    for k in np.unique(differ[:, 0]) if len(differ) else []:
        q = np.asarray(q_values_step(model64, jnp.asarray(va[(k + 1) % grid.nt]), jnp.int32(k)))
        q = q.reshape(q.shape[:3] + (-1,))
        for _, i, j, l in differ[differ[:, 0] == k]:
            a, b = structured.policy_index[k, i, j, l], generic.policy_index[k, i, j, l]
            gaps.append(abs(q[i, j, l, a] - q[i, j, l, b]))
    gaps = np.asarray(gaps) / scale
    out = dict(grid=[grid.nt, grid.nx, grid.ny, grid.nth], controls=grid.n_controls, tol=args.tol, dtype=args.dtype,
               structured=dict(converged=structured.converged, residual=structured.residual, method=structured.method,
                               iterations=structured.iterations, seconds=t1 - t0),
               generic=dict(converged=generic.converged, residual=generic.residual, backup=generic.backup,
                            method=generic.method, iterations=generic.iterations, seconds=t2 - t1),
               max_abs_V=scale, max_rel_diff=float(np.abs(va - vb).max() / scale),
               policy_differs=int(len(differ)), states=int(va.size),
               largest_q_gap_rel=float(gaps.max()) if gaps.size else 0.0)
    write_report(out, args.out)


if __name__ == "__main__":
    main()
