"""Where the CEC's C goes: the share of it from the stretches near the obstacles, against the rest.

A step counts as near an obstacle when its reference point lies within ``--near`` metres of one
(signed distance; the Lissajous reference passes through the disc at (-2, -2)). Each controller runs
seeds ``--first-seed ..``; per controller the script reports C over the near steps and over the rest
(both summed per run, averaged over the runs), and collisions::

    python benchmarks/where_c_goes.py --table T.h5 --seeds 50 --first-seed 50 --out docs/data/where_c_goes.json
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from tune_cec import save_rows  # same directory: this file runs as a script

from cec import CECController
from gpi_jax import Problem
from gpi_jax import problem as pb
from gpi_jax.control.simulate import run_seeds

HERE = Path(__file__).resolve().parent


def variants(table):
    """name: CECController options (the back-off default, no margin at all, the chance family)."""
    out = {"back-off 2.75 (default)": {}, "back-off 2.5": {"backoff": 2.5},
           "no margin (collides)": {"obstacle_margin": 0.0, "backoff": 0.0}}
    if table is not None:
        out["chance 0.003"] = {"obstacle_margin": 0.0, "backoff": 0.0, "chance": 0.003, "chance_table": table}
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--table", type=Path, default=None, help="a table with a collision probability (chance row)")
    ap.add_argument("--seeds", type=int, default=50)
    ap.add_argument("--first-seed", type=int, default=50)
    ap.add_argument("--near", type=float, default=0.5, help="reference within this of an obstacle [m]")
    ap.add_argument("--out", type=Path, default=HERE / "out" / "where_c_goes.json")
    args = ap.parse_args(argv)
    table = None
    if args.table is not None:
        from gpi_jax.io.tables import load_table

        table = load_table(args.table, kind="tracking")
    problem = Problem()
    steps = 240
    k = np.arange(1, steps + 1)
    rx, ry, alpha = pb.reference(problem, k)
    d_ref = np.min([ob.signed_distance(rx, ry) for ob in problem.obstacles], axis=0)
    near = d_ref < args.near  # [steps]
    rows = []
    print(f"{'controller':>26} {'C':>7} {'C near':>7} {'C rest':>7} {'share near':>10} {'coll steps':>10}   "
          f"({near.sum()} of {steps} steps near)")
    for name, kw in variants(table).items():
        runs = run_seeds(problem, CECController(problem, **kw), range(args.first_seed, args.first_seed + args.seeds))
        X = runs.states[:, 1:]  # [S, steps, 3]
        err = np.hypot(X[..., 0] - rx, X[..., 1] - ry) + np.abs(pb.wrap_angle(X[..., 2] - alpha))
        c_near, c_rest = float(err[:, near].sum(1).mean()), float(err[:, ~near].sum(1).mean())
        row = dict(controller=name, C=c_near + c_rest, C_near=c_near, C_rest=c_rest,
                   collision_steps=int(np.sum(runs.metrics["collisions"])), near_steps=int(near.sum()))
        rows.append(row)
        print(f"{name:>26} {row['C']:7.2f} {c_near:7.2f} {c_rest:7.2f} {c_near / row['C']:10.2f} "
              f"{row['collision_steps']:10d}", flush=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    save_rows(args.out, rows, "where_c_goes.py", argv)
    return 0


if __name__ == "__main__":
    sys.exit(main())
