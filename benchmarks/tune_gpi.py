"""Sweep of the GPI cost weights: closed-loop tracking of the resulting table policy.

For each (Q, R, q, gamma) the problem is solved on an ``nx^3`` error grid and the
table policy is run on the course stream (240 steps, noise on) and on extra seeds.
The defaults of :class:`gpi_jax.Problem` were chosen from this sweep (README).

    python benchmarks/tune_gpi.py                     # the sweep behind the defaults (nx=41, 50 seeds)
    python benchmarks/tune_gpi.py --nx 31 --q 1 10 --Rv 0.5 1 2 --gamma 0.9 0.95 --margin 0 --collision-cost 200
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
import time
from pathlib import Path

import numpy as np

from gpi_jax import Grid, Problem, SolverSettings, build_model, solve_model
from gpi_jax.policy import TablePolicy
from gpi_jax.simulate import run_course, run_seeds
from gpi_jax.tables import load_table, save_table

HERE = Path(__file__).resolve().parent


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--nx", type=int, default=41)
    ap.add_argument("--extent", type=float, default=1.5)
    ap.add_argument("--seeds", type=int, default=50, help="extra seeds 0..seeds-1 (besides the course stream)")
    ap.add_argument("--mode", default="lookup")
    ap.add_argument("--Q", type=float, nargs="*", default=[10.0])
    ap.add_argument("--Rv", type=float, nargs="*", default=[1.0])
    ap.add_argument("--Rw-ratio", type=float, nargs="*", default=[0.1])
    ap.add_argument("--q", type=float, nargs="*", default=[30.0, 60.0])
    ap.add_argument("--gamma", type=float, nargs="*", default=[0.9])
    ap.add_argument("--collision-cost", type=float, nargs="*", default=[200.0, 1000.0])
    ap.add_argument("--margin", type=float, nargs="*", default=[0.0, 0.025])
    ap.add_argument("--out", type=Path, default=HERE / "out" / "tune_gpi.json")
    args = ap.parse_args()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    rows = []
    for Q, rv, ratio, q, gamma, lam, margin in itertools.product(args.Q, args.Rv, args.Rw_ratio, args.q, args.gamma,
                                                               args.collision_cost, args.margin):
        problem = Problem(Q=Q, R=(rv, rv * ratio), q=q, gamma=gamma, collision_cost=lam, safety_margin=margin)
        grid = Grid.for_problem(problem, nx=args.nx, ny=args.nx, nth=args.nx, extent=args.extent)
        t0 = time.perf_counter()
        res = solve_model(build_model(problem, grid), SolverSettings(), progress=False)
        path = save_table(args.out.parent / "tune_tmp.h5", problem, grid, res)
        policy = TablePolicy(load_table(path), args.mode)
        course = run_course(problem, policy)
        seeds = run_seeds(problem, policy, range(args.seeds)).metrics if args.seeds else None
        row = dict(Q=Q, R=(rv, rv * ratio), q=q, gamma=gamma, collision_cost=lam, safety_margin=margin,
                   C=course.C, PA=course.PA, collisions=course.collisions,
                   seeds_C_mean=float(np.mean(seeds["C"])) if seeds else None,
                   seeds_collisions=int(np.sum(seeds["collisions"])) if seeds else 0,
                   solve_s=time.perf_counter() - t0)
        rows.append(row)
        print(f"Q={Q:5g} R=({rv:g},{rv * ratio:g}) q={q:5g} gamma={gamma:4g} lambda={lam:g} margin={margin:g}: "
              f"C={course.C:6.1f} PA={course.PA:6.1f} "
              f"coll={course.collisions}  seeds C={row['seeds_C_mean'] or float('nan'):6.1f} "
              f"coll={row['seeds_collisions']}", flush=True)
    (args.out.parent / "tune_tmp.h5").unlink(missing_ok=True)
    args.out.write_text(json.dumps(dict(nx=args.nx, extent=args.extent, mode=args.mode, rows=rows), indent=1))
    best = min(rows, key=lambda r: (r["collisions"] + r["seeds_collisions"] > 0, r["C"]))
    print("best (no collisions first, then C):", best)
    return 0


if __name__ == "__main__":
    sys.exit(main())
