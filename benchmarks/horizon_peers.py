"""Finite horizons against QuantEcon's ``backward_induction``, and the reach probability against the gambler's ruin.

- a random explicit MDP (1,000 states, 4 actions, rewards N(0, 1), rows of ``Q`` random to the 8th power,
  ``beta`` 0.95, ``H = 30``, a random terminal vector), float64: the largest difference of ``V`` over every
  stage, and the stages whose policies differ;
- a random walk on 0..20 (up with 0.45), both ends absorbing: the unbounded reach probability of 20
  before 0 against the closed form, float64;
- the wall time of each solve (ours prepared and compiled once, then timed; QuantEcon's second call).

    python benchmarks/horizon_peers.py --out docs/data/horizon_peers.json
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from report import write_report  # noqa: E402


def main() -> None:
    import jax

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path)
    a = ap.parse_args()
    jax.config.update("jax_enable_x64", True)
    from quantecon.markov import DiscreteDP, backward_induction

    from gpi_jax import ExplicitMDP, prepare, reach_avoid, solve_mdp

    rng = np.random.default_rng(2)
    S, A, H = 1000, 4, 30
    R = rng.normal(size=(S, A))
    Q = rng.random((S, A, S)) ** 8
    Q /= Q.sum(-1, keepdims=True)
    term = rng.normal(size=S)
    ddp = DiscreteDP(R, Q, 0.95)
    backward_induction(ddp, H, term)
    t0 = time.perf_counter()
    vs, sigma = backward_induction(ddp, H, term)
    qe_s = time.perf_counter() - t0
    prepared = prepare(ExplicitMDP(R, Q, 0.95, horizon=H, terminal=term), dtype="float64")
    solve_mdp(prepared)
    ours = solve_mdp(prepared)
    finite = {"states": S, "actions": A, "horizon": H, "max_abs_value_difference": float(np.abs(ours.value - vs).max()),
              "stages_whose_policy_differs": int((ours.policy_index != sigma).any(axis=1).sum()),
              "error_bound": ours.error_bound, "ours_seconds": ours.solve_seconds, "quantecon_seconds": qe_s}

    n, p = 20, 0.45
    Qw = np.zeros((n + 1, 1, n + 1))
    for s in range(n + 1):
        if s in (0, n):
            Qw[s, 0, s] = 1
        else:
            Qw[s, 0, s + 1], Qw[s, 0, s - 1] = p, 1 - p
    walk = ExplicitMDP(np.zeros((n + 1, 1)), Qw, 0.9)
    r = reach_avoid(walk, target=lambda k, x, xp: x == n, avoid=lambda k, x, xp: x == 0, horizon=None,
                    dtype="float64", tol=1e-13, max_stages=200_000)
    q = (1 - p) / p
    exact = (1 - q ** np.arange(n + 1)) / (1 - q**n)
    ruin = {"states": n + 1, "p_up": p, "stages": r.horizon, "converged": r.converged,
            "max_abs_difference_from_closed_form": float(np.abs(r.probability[0] - exact).max())}
    write_report({"backward_induction_vs_quantecon": finite, "gamblers_ruin": ruin}, a.out)


if __name__ == "__main__":
    main()
