"""Improvement kernels of ``gpi_jax.bellman`` against each other, in one process (CPU).

On large steps (``bellman.MATMUL_MIN_WORK``) the improvement step can filter eth first (``matmul``: banded x and
y products on every ``w``'s plane) or last (``theta_last``: x and y on the few destination
headings, then the eth mixture). ``improve_step`` picks one by the kernel widths; this
script forces each in turn on the same model and solves to tol, alternating the order, so
that both see the same spell of a shared host. It reports ms per improvement step (pass
time over step backups) and the largest value difference between the two tables.

    python benchmarks/kernel_paths.py                 # nx = 41, 2 rounds
    python benchmarks/kernel_paths.py --nx 61 --rounds 1
"""

from __future__ import annotations

import argparse
import time

import jax
import numpy as np

from gpi_jax import Grid, Problem, SolverSettings, bellman, build_model, solve_model
from gpi_jax import solver as solver_module

PATHS = ("matmul", "theta_last")


def solve_with(model, path: str):
    """Solves ``model`` to the default tol with ``improve_step`` forced onto ``path``."""
    chosen = bellman._improve_path
    bellman._improve_path = lambda m: path
    # Compiled chunks are cached per process and traced functions per jit: both would hand back
    # the other path's code.
    solver_module._COMPILED.clear()
    jax.clear_caches()
    try:
        t0 = time.perf_counter()
        res = solve_model(model, SolverSettings(), progress=False)
        return res, time.perf_counter() - t0
    finally:
        bellman._improve_path = chosen
        solver_module._COMPILED.clear()
        jax.clear_caches()


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--nx", type=int, default=41, help="cells along ex, ey and eth")
    ap.add_argument("--rounds", type=int, default=2, help="alternating rounds of both paths")
    args = ap.parse_args(argv)
    if args.nx < 3:
        ap.error(f"--nx must be >= 3, got {args.nx}")
    if args.rounds < 1:
        ap.error(f"--rounds must be >= 1, got {args.rounds}")
    problem = Problem()
    model = build_model(problem, Grid.for_problem(problem, nx=args.nx, ny=args.nx, nth=args.nx))
    if bellman._improve_path(model) == "vmap":
        ap.error(f"--nx {args.nx} is below bellman.MATMUL_MIN_WORK ({bellman.MATMUL_MIN_WORK} state-control "
                 "pairs per heading): neither path is used there")
    print(f"nx = {args.nx}: the default choice is {bellman._improve_path(model)!r}; widths {model.widths}, "
          f"spans {model.span}")
    per_step = {p: [] for p in PATHS}
    tables = {}
    for r in range(args.rounds):
        for path in PATHS:
            res, wall = solve_with(model, path)
            ms = 1e3 * sum(res.pass_seconds) / res.improvement_steps
            per_step[path].append(ms)
            tables[path] = res.value
            print(f"round {r + 1} {path:>10}: {ms:6.1f} ms per step, {res.passes} passes, compile "
                  f"{res.compile_seconds:.1f} s, solve {wall:.1f} s, converged {res.converged}", flush=True)
    ratios = [a / b for a, b in zip(per_step["matmul"], per_step["theta_last"], strict=True)]
    diff = float(np.max(np.abs(tables["matmul"] - tables["theta_last"])))
    print(f"matmul / theta_last per step, by round: {', '.join(f'{x:.2f}x' for x in ratios)}; "
          f"max |V difference| {diff:.3g} (max |V| {float(np.abs(tables['matmul']).max()):.3g})")


if __name__ == "__main__":
    main()
