"""Median whole-call time of the default CEC against the previous default, in one process, alternating.

The previous default minimised the quadratic cost (``Q = 30 I``, ``R = I``, ``q = 3000``,
``gamma = 0.9``, back-off 2.5); the
default now minimises the smoothed norm cost of :class:`gpi_jax.Problem`. Both run the course
stream ``--rounds`` times each, alternating, so that both see the same spells of the host; the
ratio of the medians is what carries over to another machine. Writes
``benchmarks/out/cec_call_time.json``.

    python benchmarks/cec_call_time.py
    python benchmarks/cec_call_time.py --table T.h5 --out docs/data/cec_call_time_chance.json

With ``--table`` (a table holding a collision probability) the pair is the chance-constrained CEC
(``cec.CEC_CHANCE``, no back-off) against the back-off CEC of ``CECSettings()``; with ``--table`` and
``--hybrid``, the hybrid guided by its table (the default) against the hybrid without the guide.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from cec import CECController, hybrid_controller
from gpi_jax import Problem
from gpi_jax.control.simulate import run_course

HERE = Path(__file__).resolve().parent
# name: (problem, CECController options)
VARIANTS = {"default (norm cost)": (Problem(), {}),
            "previous default (quadratic cost)": (Problem(cost="quadratic", Q=30.0, R=1.0, q=3000.0, gamma=0.9),
                                                  {"backoff": 2.5})}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--table", type=Path, default=None, help="table with a collision probability: chance vs back-off")
    ap.add_argument("--hybrid", action="store_true", help="with --table: the guided hybrid against the unguided")
    ap.add_argument("--out", type=Path, default=HERE / "out" / "cec_call_time.json")
    args = ap.parse_args(argv)
    variants = VARIANTS
    if args.table is not None:
        from cec import CEC_CHANCE
        from gpi_jax.io.tables import load_table

        table = load_table(args.table, kind="tracking")
        variants = {"chance-constrained": (Problem(), dict(chance=CEC_CHANCE, obstacle_margin=0.0, backoff=0.0,
                                                           chance_table=table)),
                    "back-off (CECSettings())": (Problem(), {})}
        if args.hybrid:
            variants = {"hybrid, guided": (Problem(), dict(guide=True)),
                        "hybrid, no guide": (Problem(), dict(guide=False))}
    if args.hybrid and args.table is None:
        ap.error("--hybrid needs --table")
    make = (lambda p, kw: hybrid_controller(table, p, **kw)) if args.hybrid else (lambda p, kw: CECController(p, **kw))
    ctrls = {name: make(p, kw) for name, (p, kw) in variants.items()}
    times: dict[str, list[float]] = {name: [] for name in ctrls}
    courses: dict[str, float] = {}
    for _ in range(args.rounds):
        for name, ctrl in ctrls.items():
            ctrl.reset()
            run = run_course(variants[name][0], ctrl)
            times[name].extend(run.step_seconds.tolist())
            courses[name] = run.C
    med = {name: 1e3 * float(np.median(t)) for name, t in times.items()}
    new, old = (med[name] for name in variants)
    for name in ctrls:
        print(f"{name:>36}: median call {med[name]:.3f} ms, p95 {1e3 * np.percentile(times[name], 95):.3f} ms, "
              f"course C {courses[name]:.2f}")
    print(f"ratio {' / '.join(variants)}: {new / old:.3f}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(dict(median_ms=med, ratio=new / old, course_C=courses, rounds=args.rounds,
                                        command="python benchmarks/cec_call_time.py " + " ".join(argv or sys.argv[1:])),
                                   indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
