"""The CEC in the box-on-track world, seed by seed: what its calls past the time limit did.

A fatrop solve near the box on the track can enter a restoration phase that does not return in
minutes. The call falls back when the time limit passes; the question is what the calls after it do.
This runs the plain CEC (the table policy as its fallback) on the course stream and then on each seed,
and prints per seed its C and how its calls ended (solved, fell back to the rest of the plan or to the
table policy, or refused because a solve was still running: ``busy``), and ``limit``, the calls in which a
solve ran past the time limit (counted apart: such a call also falls back)::

    python benchmarks/cec_strays.py --nx 21 --seeds 10
"""

from __future__ import annotations

import argparse
import collections
import sys
import tempfile
from pathlib import Path

from box_on_track import box_problem, solved_table  # same directory: this file runs as a script


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--world", default="issue")
    ap.add_argument("--nx", type=int, default=21)
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--steps", type=int, default=160)
    args = ap.parse_args(argv)
    import cec
    from gpi_jax.control.policy import TablePolicy
    from gpi_jax.control.simulate import run_course, run_seeds

    problem = box_problem(args.world)
    with tempfile.TemporaryDirectory() as tmp:
        table = solved_table(problem, args.nx, 10, Path(tmp))
        ctrl = cec.CECController(problem, fallback=TablePolicy(table, "lookup", problem=problem))
        run_course(problem, ctrl, steps=args.steps)
        ctrl.reset()
        print(f"{'seed':>4} {'C':>8} {'solved':>6} {'plan':>5} {'table':>5} {'limit':>5} {'busy':>5}")
        for seed in range(args.seeds):
            n0 = len(ctrl.log)
            C = float(run_seeds(problem, ctrl, [seed], steps=args.steps).metrics["C"][0])
            log = ctrl.log[n0:]
            ends = collections.Counter("busy" if r["status"].startswith("solver busy") else "solved" if r["fallback"]
                                       is None else "table" if r["fallback"] == "user" else r["fallback"] for r in log)
            ends["limit"] = sum(bool(r.get("limit")) for r in log)  # a solve (or retry) past the limit, left running
            print(f"{seed:4d} {C:8.2f} {ends['solved']:6d} {ends['plan']:5d} {ends['table']:5d} {ends['limit']:5d} "
                  f"{ends['busy']:5d}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
