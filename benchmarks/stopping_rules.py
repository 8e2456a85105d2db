"""The two stopping rules on a user's MDP: improvements, evaluation sweeps, warm time and the bound (CPU).

The same prepared MDP is solved with ``SolverSettings(tol, stopping=RESIDUAL)`` and ``stopping=SPAN``
(modified policy iteration, at most 20 evaluation sweeps per improvement), taking turns, ``--rounds``
warm solves each; the tol of each rule is the one whose bound is ``--delta`` (the residual rule's
``r / (1 - gamma)``, the span rule's ``gamma r / (1 - gamma)``, both plus the rounding the result
states). Problems: the random MDP of ``peers_mdp.py`` and its pendulum (float64).

    python benchmarks/stopping_rules.py --out docs/data/stopping_rules.json
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from report import write_report  # noqa: E402


def _problem(name: str):
    import scipy.sparse as sp

    from gpi_jax import ExplicitMDP

    kind, size = name.split(":")
    if kind == "random":
        from peers_mdp import random_pairs

        R, data, indices, indptr, s, a = random_pairs(int(float(size)))
        Q = sp.csr_matrix((data, indices, indptr), shape=(R.size, s.max() + 1))
        return ExplicitMDP(R=R, Q=Q, gamma=0.9, s_indices=s, a_indices=a), "float32"
    from pendulum import pendulum

    return pendulum(int(size)), "float64"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--problems", nargs="+", default=["random:1e5", "pendulum:101"])
    ap.add_argument("--delta", type=float, default=1e-3)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    import jax

    jax.config.update("jax_enable_x64", True)
    from gpi_jax import RESIDUAL, SPAN, SolverSettings, prepare, solve_mdp

    out = {"delta": args.delta, "problems": {}}
    for name in args.problems:
        mdp, dtype = _problem(name)
        prepared = prepare(mdp, dtype=dtype)
        g = mdp.gamma
        rows = {}
        for rule in (RESIDUAL, SPAN):
            first = solve_mdp(prepared, SolverSettings(tol=1.0, stopping=rule))  # compiles; its bound's rounding
            rounding = first.error_bound - (g if rule is SPAN else 1.0) * first.residual / (1 - g)
            tol = (args.delta - rounding) * (1 - g) / (g if rule is SPAN else 1.0)
            rows[rule.name] = {"tol": tol, "warm_s": []}
        for _ in range(args.rounds):
            for rule in (RESIDUAL, SPAN):
                row = rows[rule.name]
                t0 = time.perf_counter()
                res = solve_mdp(prepared, SolverSettings(tol=row["tol"], stopping=rule))
                row["warm_s"].append(time.perf_counter() - t0)
                row.update(iterations=res.iterations, evaluation_sweeps=res.evaluation_sweeps,
                           error_bound=res.error_bound, converged=res.converged)
        for row in rows.values():
            row["median_s"] = float(np.median(row["warm_s"]))
        out["problems"][name] = rows
    write_report(out, args.out)


if __name__ == "__main__":
    main()
