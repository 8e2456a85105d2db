"""The pendulum of ``pendulum.py`` as the peer benchmark solves it, warm, in one process: float64, stored,
the span rule at the tol whose bound is ``delta`` (1e-3); prints one JSON row (build and solve seconds,
the process's peak memory).

Run under each checkout's ``gpi_jax`` (``PYTHONPATH``) to compare two of them taking turns::

    bash benchmarks/pendulum_old_new.sh OLD_CHECKOUT 301 3 > docs/data/pendulum_old_new.txt
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("n", type=int, help="nodes per axis")
    ap.add_argument("--solves", type=int, default=7, help="warm solves after the first")
    args = ap.parse_args()
    import jax

    jax.config.update("jax_enable_x64", True)
    import numpy as np
    from pendulum import pendulum

    from gpi_jax import SolverSettings, prepare, solve_mdp
    from gpi_jax.dp.memory import peak_rss_bytes

    mdp = pendulum(args.n)
    t0 = time.perf_counter()
    prepared = prepare(mdp, dtype="float64")
    build = time.perf_counter() - t0
    gamma, delta = mdp.gamma, 1e-3
    settings = SolverSettings(tol=delta * (1 - gamma) / gamma, max_iter=10**6)
    first = solve_mdp(prepared, settings)
    warm = []
    for _ in range(args.solves):
        t0 = time.perf_counter()
        res = solve_mdp(prepared, settings)
        warm.append(time.perf_counter() - t0)
    if not np.array_equal(res.value, first.value):
        raise SystemExit("a warm solve's value differs from the first's")
    print(json.dumps({"n": args.n, "build_s": round(build, 3), "first_s": round(first.solve_seconds, 4),
                      "warm_min_s": round(min(warm), 4), "warm_median_s": round(float(np.median(warm)), 4),
                      "improvements": res.improvement_steps, "sweeps": res.evaluation_sweeps,
                      "peak_gib": round(peak_rss_bytes() / 2**30, 3)}))


if __name__ == "__main__":
    main()
