"""How often the CEC falls back on a cold start far off the reference.

Draws ``--starts`` feasible world states (at least 0.1 m clear of every disc, inside the map) at
random steps ``k``, up to ``--radius`` m from the reference ``r_k`` and with any heading, and calls
a freshly reset :class:`cec.CECController` once from each. Prints how many calls fell back (no
successful solve), with each one's state and solver status.

    python benchmarks/cec_cold_starts.py
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from cec import CECController
from gpi_jax import Problem
from gpi_jax import problem as pb


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--starts", type=int, default=144)
    ap.add_argument("--radius", type=float, default=2.5, help="largest distance from the reference [m]")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    problem = Problem()
    rng = np.random.default_rng(args.seed)
    ctrl = CECController(problem)
    n = fallbacks = 0
    while n < args.starts:
        k = int(rng.integers(problem.ref_period))
        rx, ry, _ = pb.reference(problem, k)
        d, a = rng.uniform(0.0, args.radius), rng.uniform(-np.pi, np.pi)
        state = np.array([rx + d * np.cos(a), ry + d * np.sin(a), rng.uniform(-np.pi, np.pi)])
        if pb.collides(problem, state[0], state[1], margin=0.1):
            continue
        n += 1
        ctrl.reset()
        ctrl(k, state)
        if ctrl.log[-1]["fallback"] is not None:
            fallbacks += 1
            print(f"k={k} state={np.round(state, 3).tolist()}: {ctrl.log[-1]['status']}")
    print(f"{fallbacks} of {n} cold starts fell back")
    return 0


if __name__ == "__main__":
    sys.exit(main())
