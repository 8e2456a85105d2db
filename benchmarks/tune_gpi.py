"""Sweep of the GPI table policy: cost weights, heading axis and grid, judged in closed loop.

For every combination of the options below the problem is solved on the grid, and the table
policy (``--mode``, default ``lookup``) runs on the course stream (240 steps, noise on) and on
seeds ``--first-seed .. --first-seed + seeds - 1``. Tune on seeds 0-49 (the default); validate a
choice on held-out seeds with ``--first-seed 50 --seeds 200``. Writes ``benchmarks/out/tune_gpi.json``.

    python benchmarks/tune_gpi.py                                   # heading axes at the default cost
    python benchmarks/tune_gpi.py --nth 41 --conc 0.75 --R 0.02 0.05 0.1 --collision-cost 30 100 300
    python benchmarks/tune_gpi.py --nth 41 --conc 0.75 --first-seed 50 --seeds 200   # held out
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
from gpi_jax.control.policy import TablePolicy
from gpi_jax.control.simulate import run_course, run_seeds
from gpi_jax.io.tables import load_table, save_table

HERE = Path(__file__).resolve().parent
P0, G0 = Problem(), Grid()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--nx", type=int, nargs="*", default=[41])
    ap.add_argument("--nth", type=int, nargs="*", default=[41, 81])
    ap.add_argument("--conc", type=float, nargs="*", default=[0.0, 0.75], help="Grid.theta_concentration")
    ap.add_argument("--extent", type=float, nargs="*", default=[G0.extent[0]])
    ap.add_argument("--cost", nargs="*", default=[P0.cost], help="norm or quadratic")
    ap.add_argument("--w-head", type=float, nargs="*", default=[P0.w_head])
    ap.add_argument("--R", type=float, nargs="*", default=[P0.R[0][0]], help="R = value * I")
    ap.add_argument("--smoothing", type=float, nargs="*", default=[P0.smoothing], help="Problem.smoothing")
    ap.add_argument("--gamma", type=float, nargs="*", default=[P0.gamma])
    ap.add_argument("--collision-cost", type=float, nargs="*", default=[P0.collision_cost])
    ap.add_argument("--margin", type=float, nargs="*", default=[P0.safety_margin], help="Problem.safety_margin [m]")
    ap.add_argument("--seeds", type=int, default=50)
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--mode", default="lookup")
    ap.add_argument("--out", type=Path, default=HERE / "out" / "tune_gpi.json")
    args = ap.parse_args(argv)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.out.parent / "tune_gpi_tmp.h5"
    rows = []
    combos = itertools.product(args.nx, args.nth, args.conc, args.extent, args.cost, args.w_head, args.R,
                               args.smoothing, args.gamma, args.collision_cost, args.margin)
    for nx, nth, conc, extent, cost, w_head, R, eps, gamma, lam, margin in combos:
        problem = Problem(cost=cost, w_head=w_head, R=R, smoothing=eps, gamma=gamma, collision_cost=lam,
                          safety_margin=margin)
        grid = Grid.for_problem(problem, nx=nx, ny=nx, nth=nth, extent=extent, theta_concentration=conc)
        t0 = time.perf_counter()
        res = solve_model(build_model(problem, grid), SolverSettings(), progress=False)
        solve_s = time.perf_counter() - t0
        policy = TablePolicy(load_table(save_table(tmp, problem, grid, res)), args.mode, problem=problem)
        course = run_course(problem, policy)
        seeds = run_seeds(problem, policy, range(args.first_seed, args.first_seed + args.seeds)).metrics
        row = dict(nx=nx, nth=nth, theta_concentration=conc, extent=extent, cost=cost, w_head=w_head, R=R,
                   smoothing=eps,
                   gamma=gamma, collision_cost=lam, safety_margin=margin, mode=args.mode, C=course.C,
                   collisions=course.collisions, first_seed=args.first_seed, seeds=args.seeds,
                   seeds_C_mean=float(np.mean(seeds["C"])), seeds_C_per_seed=[float(c) for c in seeds["C"]],
                   seeds_collision_steps=int(np.sum(seeds["collisions"])), solve_s=solve_s, passes=res.iterations,
                   converged=res.converged)
        rows.append(row)
        print(f"nx={nx} nth={nth} conc={conc:g} ext={extent:g} {cost} w_head={w_head:g} R={R:g} eps={eps:g} "
              f"gamma={gamma:g} "
              f"lambda={lam:g} margin={margin:g}: course C={course.C:6.2f} coll={course.collisions}  "
              f"seeds C={row['seeds_C_mean']:6.2f} coll={row['seeds_collision_steps']}  solve {solve_s:5.1f} s",
              flush=True)
    tmp.unlink(missing_ok=True)
    args.out.write_text(json.dumps(dict(command="python benchmarks/tune_gpi.py " + " ".join(argv or sys.argv[1:]),
                                        rows=rows), indent=1))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
