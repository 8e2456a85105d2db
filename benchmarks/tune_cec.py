"""Sweep of the CEC's obstacle margin: closed-loop tracking against collisions.

The CEC is certainty-equivalent: it plans as if there were no noise. Next to a
disc, a plan that stops the robot (``v = 0``) to turn in place leaves it there for
several steps while the noise random-walks it (``sigma = 0.04`` m per step and
axis), which is how the CEC collided. The soft margin at stage ``t`` of the plan is
``obstacle_margin + backoff * sigma_xy * sqrt(t)`` (``sigma_xy * sqrt(t)``: the
open-loop spread of the position after ``t`` noisy steps), so plans that linger
near a disc must keep a clearance that grows with the time spent there. This
script runs each ``(obstacle_margin, backoff)`` on the course stream and on seeds
``0 .. seeds - 1``; the defaults of :class:`cec.CECController` come from it (README).

    python benchmarks/tune_cec.py                              # the sweep behind the defaults
    python benchmarks/tune_cec.py --margin 0.2 --backoff 0     # the old default (soft 0.2 m, no back-off)
    python benchmarks/tune_cec.py --margin 0.05 --backoff 2.5 --seeds 250   # more seeds for one setting
    python benchmarks/tune_cec.py --table T.h5 --chance 0.01 0.02 --backoff 0 1   # chance-constrained

``--chance`` bounds each predicted state's collision probability read from ``--table`` (solved with
``--probability-horizon H``; :mod:`cec.chance`); ``0`` in the list means no chance constraint.
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
import time
from pathlib import Path

import numpy as np

from cec import CECController
from gpi_jax import Problem
from gpi_jax.control.simulate import run_course, run_seeds

HERE = Path(__file__).resolve().parent


def closed_loop_row(problem, ctrl, n_seeds: int, first_seed: int = 0) -> dict:
    """Course-stream metrics of ``ctrl``, then seeds ``first_seed ..`` (``n_seeds`` of them; fallbacks per part)."""
    t0 = time.perf_counter()
    course = run_course(problem, ctrl)
    ms = float(np.median(1e3 * course.step_seconds))
    ctrl.reset()
    n_fb = ctrl.n_fallbacks
    seeds = run_seeds(problem, ctrl, range(first_seed, first_seed + n_seeds)).metrics if n_seeds else None
    return dict(C=course.C, PA=course.PA, collisions=course.collisions, step_ms_median=ms, seeds=n_seeds,
                first_seed=first_seed, seeds_C_mean=float(np.mean(seeds["C"])) if seeds else None,
                seeds_C_per_seed=[float(c) for c in seeds["C"]] if seeds else [],
                seeds_collision_steps=int(np.sum(seeds["collisions"])) if seeds else 0,
                seeds_runs_with_collision=int(np.sum(seeds["collisions"] > 0)) if seeds else 0,
                seeds_fallbacks=ctrl.n_fallbacks - n_fb, seconds=time.perf_counter() - t0)


def save_rows(out: Path, rows: list[dict], script: str, argv: list[str] | None) -> None:
    """Writes ``rows`` and the command that made them to ``out`` (JSON) and says so."""
    args = argv if argv is not None else sys.argv[1:]
    out.write_text(json.dumps(dict(rows=rows, command=f"python benchmarks/{script} " + " ".join(args)), indent=1))
    print(f"wrote {out}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--margin", type=float, nargs="*", default=[0.0, 0.05, 0.1, 0.2],
                    help="CECSettings.obstacle_margin [m]")
    ap.add_argument("--backoff", type=float, nargs="*", default=[0.0, 1.5, 2.0, 2.5, 3.0],
                    help="back-off in noise standard deviations times sqrt(stage)")
    ap.add_argument("--horizon", type=int, default=10)
    ap.add_argument("--hard-margin", type=float, default=0.0, help="CECSettings.hard_margin [m]")
    ap.add_argument("--R", type=float, nargs="*", default=[Problem().R[0][0]], help="Problem R = value * I")
    ap.add_argument("--smoothing", type=float, nargs="*", default=[Problem().smoothing], help="Problem.smoothing")
    ap.add_argument("--gamma", type=float, nargs="*", default=[Problem().gamma], help="Problem.gamma")
    ap.add_argument("--table", type=Path, default=None, help="tracking table with a collision probability")
    ap.add_argument("--chance", type=float, nargs="*", default=[0.0],
                    help="CECSettings.chance (delta; 0: none), needs --table")
    ap.add_argument("--first-seed", type=int, default=0, help="seeds first-seed .. first-seed + seeds - 1")
    ap.add_argument("--seeds", type=int, default=50, help="extra seeds 0..seeds-1 (besides the course stream)")
    ap.add_argument("--out", type=Path, default=HERE / "out" / "tune_cec.json")
    args = ap.parse_args(argv)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    rows = []
    table = None
    if args.table is not None:
        from gpi_jax.io.tables import load_table

        table = load_table(args.table, kind="tracking")
    print(f"{'R':>5} {'eps':>5} {'gamma':>5} {'margin':>7} {'backoff':>7} {'chance':>7} "
          f"{'course C':>9} {'coll':>5} {'seeds mean C':>13} {'coll steps':>10} "
          f"{'runs hit':>8} {'fallbacks':>9} {'ms median':>9} {'s':>6}")
    for R, eps, gamma, margin, backoff, chance in itertools.product(args.R, args.smoothing, args.gamma, args.margin,
                                                                   args.backoff, args.chance):
        problem = Problem(R=R, smoothing=eps, gamma=gamma)
        delta = chance or None
        ctrl = CECController(problem, horizon=args.horizon, obstacle_margin=margin, backoff=backoff,
                             hard_margin=args.hard_margin, chance=delta, chance_table=table if delta else None)
        row = dict(R=R, smoothing=eps, gamma=gamma, obstacle_margin=margin, backoff=backoff, chance=delta,
                   horizon=args.horizon, hard_margin=args.hard_margin,
                   **closed_loop_row(problem, ctrl, args.seeds, args.first_seed))
        seeds, ms = row["seeds"], row["step_ms_median"]
        rows.append(row)
        print(f"{R:5g} {eps:5g} {gamma:5g} {margin:7.2f} {backoff:7.2f} {chance:7.3f} {row['C']:9.2f} "
              f"{row['collisions']:5d} "
              f"{row['seeds_C_mean'] if seeds else float('nan'):13.2f} {row['seeds_collision_steps']:10d} "
              f"{row['seeds_runs_with_collision']:8d} {row['seeds_fallbacks']:9d} {ms:9.2f} {row['seconds']:6.0f}",
              flush=True)
    save_rows(args.out, rows, "tune_cec.py", argv)
    return 0


if __name__ == "__main__":
    sys.exit(main())
