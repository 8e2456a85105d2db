"""Where a warm solve's time goes: JAX's profiler over one solve, its XLA kernels summed by name.

The pendulum of ``pendulum.py`` (float64, stored, the span rule at the tol whose bound is 1e-3, as
``peers_mdp.py`` solves it) or the random MDP of ``peers_mdp.py`` (float32). Prints one markdown table:
each kernel's calls, total and per-call milliseconds, and its share of the solve's wall time (the
compiled loop's ``while`` and ``cond`` thunks, which hold the kernels, are left out); the kernel names
are XLA's (read them beside ``jax.jit(...).lower(...).compile().as_text()``).

    python benchmarks/loop_profile.py pendulum:301 > docs/data/loop_profile_301.md
"""

from __future__ import annotations

import argparse
import collections
import gzip
import json
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))


def _prepared(problem: str):
    import jax

    kind, size = problem.split(":")
    if kind == "pendulum":
        jax.config.update("jax_enable_x64", True)
        from pendulum import pendulum

        from gpi_jax import SolverSettings, prepare

        mdp = pendulum(int(size))
        return prepare(mdp, dtype="float64"), SolverSettings(tol=1e-3 * (1 - mdp.gamma) / mdp.gamma, max_iter=10**6)
    import scipy.sparse as sp
    from peers_mdp import random_pairs

    from gpi_jax import ExplicitMDP, SolverSettings, prepare

    S = int(float(size))
    R, data, indices, indptr, s, a = random_pairs(S)
    Q = sp.csr_matrix((data, indices, indptr), shape=(len(R), S))
    mdp = ExplicitMDP(R=R, Q=Q, gamma=0.9, s_indices=s, a_indices=a)
    return prepare(mdp, dtype="float32"), SolverSettings(tol=0.5e-3 * 0.1 / 0.9, max_iter=10**6)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("problem", help="pendulum:N or random:S")
    ap.add_argument("--top", type=int, default=12, help="kernels listed")
    args = ap.parse_args()
    import jax

    from gpi_jax import solve_mdp

    prepared, settings = _prepared(args.problem)
    for _ in range(2):  # compiled, then warm
        res = solve_mdp(prepared, settings)
    with tempfile.TemporaryDirectory() as d:
        with jax.profiler.trace(d):
            res = solve_mdp(prepared, settings)
        events = json.load(gzip.open(next(Path(d).rglob("*.trace.json.gz"))))["traceEvents"]
    total, calls = collections.Counter(), collections.Counter()
    for e in events:
        if e.get("ph") == "X" and "dur" in e:
            total[e["name"]] += e["dur"] / 1e3
            calls[e["name"]] += 1
    wall = res.solve_seconds * 1e3
    skip = ("$", "ThunkExecutor", "Slinky", "while", "cond", "PjitFunction", "CommonPjRt")
    kernels = [(k, v) for k, v in total.most_common() if not k.startswith(skip)]
    print(f"`python benchmarks/loop_profile.py {args.problem}`: {res.improvement_steps} improvements, "
          f"{res.evaluation_sweeps} evaluation sweeps, {wall:.1f} ms (profiled; the kernels listed sum to "
          f"{sum(v for _, v in kernels[: args.top]):.1f} ms)\n")
    print("| kernel | calls | total ms | ms per call | share of the solve |\n| --- | ---: | ---: | ---: | ---: |")
    for name, ms in kernels[: args.top]:
        print(f"| `{name}` | {calls[name]} | {ms:.2f} | {ms / calls[name]:.3f} | {ms / wall:.0%} |")


if __name__ == "__main__":
    main()
