"""The reach-avoid model against the world: DP-predicted against simulated probability, over start states.

A double integrator (position p, velocity v, dt 0.2, 5 accelerations in [-1, 1], velocity noise
sigma 0.15) must reach the box |p|, |v| <= 0.3 within 30 steps, avoiding the wall p <= -1.2 and the
edge of the 4 x 4 box. For each grid size and ``quad_nodes``, :func:`gpi_jax.reach_avoid` gives the
DP's probability (read at the start state by multilinear interpolation) and its policy; the simulator
runs that policy from each of 10 start states (some near the wall) on 2,000 seeds
(:func:`gpi_jax.policy_probability`, Wilson's 95% interval), as :class:`gpi_jax.ReachPolicy` (the
DP's decision at the exact state) and as a lookup of the table's controls (``MDPPolicy``, interpolated
between nodes). A row says whether the DP lies inside.

    python benchmarks/reach_fidelity.py --out docs/data/reach_fidelity.json
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from report import write_report  # noqa: E402

DT, HORIZON = 0.2, 30
STARTS = [(1.5, 0.0), (1.0, -0.5), (-1.0, 0.0), (-1.0, 0.5), (-1.1, -0.3), (0.5, 1.0), (1.8, 1.0),
          (-0.8, -0.8), (0.0, 1.5), (-0.6, -1.2)]


def double_integrator(n: int = 81, quad_nodes: int = 5):
    """The double integrator on an ``n x n`` grid of ``[-2, 2]^2`` (a :class:`gpi_jax.GridMDP`)."""
    from gpi_jax import GridMDP

    def step(k, x, u, xp):
        return xp.stack([x[..., 0] + DT * x[..., 1], x[..., 1] + DT * u[..., 0]], -1)

    return GridMDP(step=step, cost=lambda k, x, u, xp: xp.zeros(x.shape[:-1]),
                   axes=[np.linspace(-2, 2, n), np.linspace(-2, 2, n)], controls=np.linspace(-1, 1, 5),
                   sigma=[0.0, 0.15], gamma=0.9, quad_nodes=quad_nodes)


def target(k, x, xp):
    return (abs(x[..., 0]) <= 0.3) & (abs(x[..., 1]) <= 0.3)


def avoid(k, x, xp):
    return (x[..., 0] <= -1.2) | (abs(x[..., 0]) >= 2) | (abs(x[..., 1]) >= 2)


def fidelity(n: int, quad_nodes: int, runs: int, starts=STARTS) -> dict:
    """The DP's and the simulator's probability at each start, for one grid and rule."""
    import scipy.interpolate as si

    from gpi_jax import MDPPolicy, ReachPolicy, policy_probability, reach_avoid

    mdp = double_integrator(n, quad_nodes)
    t0 = time.perf_counter()
    r = reach_avoid(mdp, target=target, avoid=avoid, horizon=HORIZON, dtype="float64")
    solve_s = time.perf_counter() - t0
    at = si.RegularGridInterpolator(mdp.axes, r.probability[0])
    policies = {"reach_policy": ReachPolicy(mdp, r, target=target, avoid=avoid),
                "table_lookup": MDPPolicy(dataclasses.replace(mdp, horizon=HORIZON), r.policy_index)}
    out = {"n": n, "quad_nodes": quad_nodes, "solve_seconds": solve_s}
    for name, policy in policies.items():
        rows = []
        for x0 in starts:
            est = policy_probability(mdp, policy, target=target, avoid=avoid, horizon=HORIZON, x0=np.array(x0),
                                     seeds=range(runs))
            dp = float(np.ravel(at(np.array(x0)))[0])
            rows.append({"start": list(x0), "dp": dp, "simulated": est.probability, "low": est.low,
                         "high": est.high, "inside": bool(est.low <= dp <= est.high)})
        out[name] = {"inside": sum(r["inside"] for r in rows),
                     "largest_gap": max(abs(r["dp"] - r["simulated"]) for r in rows), "starts": rows}
    return out


def main() -> None:
    import jax

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--grids", default="41,81,161", help="nodes per axis, comma-separated (9 points)")
    ap.add_argument("--quad-nodes", default="3,5,15", help="Gauss-Hermite points, comma-separated (on the 161 grid)")
    ap.add_argument("--runs", type=int, default=2000)
    ap.add_argument("--out", type=Path)
    a = ap.parse_args()
    jax.config.update("jax_enable_x64", True)
    grids = [fidelity(int(n), 9, a.runs) for n in a.grids.split(",")]
    quad = [fidelity(161, int(q), a.runs) for q in a.quad_nodes.split(",")]
    write_report({"horizon": HORIZON, "runs": a.runs, "by_grid": grids, "by_quad_nodes": quad}, a.out)


if __name__ == "__main__":
    main()
