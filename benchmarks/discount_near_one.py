"""Discounts near 1 on the pendulum: inexact policy iteration (Krylov evaluations) against VI and MPI(20).

The pendulum of ``benchmarks/pendulum.py`` (float64: at gamma 0.999 its values reach about 700, beyond
what float32 resolves to tol 1e-4), prepared once; each method solved to the same ``tol`` under each
stopping rule, the methods taking turns, ``--rounds`` rounds, the second solve of each timed (the
loop compiled). Reports the min / median wall time of the compiled loop, the iterations, the error
bound against max |V|, and the ratios VI / inexact PI and MPI(20) / inexact PI (min / median).

    python benchmarks/discount_near_one.py --out docs/data/discount_near_one.json
"""

from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path

import jax

sys.path.insert(0, str(Path(__file__).parent))
from pendulum import pendulum  # noqa: E402
from report import write_report  # noqa: E402


def _methods(tol: float, rule):
    from gpi_jax import KRYLOV, SolverSettings

    return {"vi": SolverSettings(tol=tol, eval_sweeps=0, max_iter=1_000_000, stopping=rule),
            "mpi20": SolverSettings(tol=tol, eval_sweeps=20, max_iter=1_000_000, stopping=rule),
            "inexact_pi": SolverSettings(tol=tol, krylov=KRYLOV, max_iter=1_000_000, stopping=rule)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=101, help="nodes per axis")
    ap.add_argument("--gammas", default="0.99,0.999")
    ap.add_argument("--tol", type=float, default=1e-4)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--out", type=Path)
    a = ap.parse_args()
    jax.config.update("jax_enable_x64", True)
    import numpy as np

    from gpi_jax import RESIDUAL, SPAN, prepare, solve_mdp

    rows = []
    for gamma in (float(g) for g in a.gammas.split(",")):
        prepared = prepare(pendulum(a.n, gamma=gamma), dtype="float64")
        for rule in (RESIDUAL, SPAN):
            methods = _methods(a.tol, rule)
            for s in methods.values():
                solve_mdp(prepared, s)  # compile
            times = {m: [] for m in methods}
            last = {}
            for _ in range(a.rounds):
                for m, s in methods.items():  # taking turns
                    r = solve_mdp(prepared, s)
                    times[m].append(r.solve_seconds)
                    last[m] = r
            for m, r in last.items():
                ratio = [t / k for t, k in zip(times[m], times["inexact_pi"], strict=True)]
                rows.append({"gamma": gamma, "stopping": rule.name, "method": m, "converged": r.converged,
                             "iterations": r.iterations, "seconds_min": min(times[m]),
                             "seconds_median": statistics.median(times[m]), "error_bound": r.error_bound,
                             "max_abs_value": float(np.abs(r.value).max()),
                             "bound_over_max_v": r.error_bound / float(np.abs(r.value).max()),
                             "ratio_to_inexact_pi_min": min(ratio),
                             "ratio_to_inexact_pi_median": statistics.median(ratio)})
    write_report({"problem": f"pendulum {a.n}x{a.n}, 11 torques, float64", "tol": a.tol, "rounds": a.rounds,
                  "machine": f"{jax.devices()[0].platform}, {jax.local_device_count()} device(s)", "rows": rows}, a.out)


if __name__ == "__main__":
    main()
