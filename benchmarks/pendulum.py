"""The pendulum swing-up as a GridMDP: our solve against QuantEcon's DiscreteDP on the same (P, R).

101 x 101 states (angle periodic, 0 upright; angular velocity in [-8, 8] rad/s), 11 torques in
[-2, 2] (below gravity's 9.81: the policy must pump), noise on the velocity, gamma 0.98. QuantEcon
gets our exported state-action-pair form (``gpi_jax.dp.grid_mdp.to_sa_pairs``); both solve to
``tol``; V is compared (relative to max |V|) and the greedy controls (ties counted apart). Times:
ours warm (compiled code reused in this process), ours in a fresh process (``--worker``), QuantEcon.

    python benchmarks/pendulum.py --out docs/data/pendulum_peers.json
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from report import write_report  # noqa: E402

G, DT, W_MAX = 9.81, 0.05, 8.0


def pendulum(n: int = 101, n_u: int = 11, gamma: float = 0.98):
    from gpi_jax import GridMDP

    def step(k, x, u, xp):
        w = xp.clip(x[..., 1] + DT * (G * xp.sin(x[..., 0]) + u[..., 0]), -W_MAX, W_MAX)
        return xp.stack([x[..., 0] + DT * w, w], -1)

    def cost(k, x, u, xp):
        th = (x[..., 0] + np.pi) % (2 * np.pi) - np.pi
        return th**2 + 0.1 * x[..., 1] ** 2 + 0.01 * u[..., 0] ** 2

    theta = -np.pi + 2 * np.pi * np.arange(n) / n
    return GridMDP(step=step, cost=cost, axes=[theta, np.linspace(-W_MAX, W_MAX, n)],
                   controls=np.linspace(-2.0, 2.0, n_u)[:, None], sigma=(0.0, 0.05), gamma=gamma,
                   periodic=[True, False])


def ours(tol: float) -> tuple[dict, object]:
    from gpi_jax import SolverSettings, solve_mdp

    mdp = pendulum()
    t0 = time.perf_counter()
    res = solve_mdp(mdp, SolverSettings(tol=tol, max_iter=10_000), path="stored")
    return dict(wall_s=time.perf_counter() - t0, iterations=res.iterations, residual=res.residual,
                compile_s=res.compile_seconds, path=res.path), res


def _methods(mdp, ddp, tol: float) -> dict:
    """Warm wall time and iterations of each method, QuantEcon's and ours (second call of each, same process)."""
    from gpi_jax import SolverSettings, solve_mdp

    out = {}
    for name, qe_method in (("value_iteration", "value_iteration"), ("policy_iteration", "policy_iteration"),
                            ("modified_policy_iteration", "modified_policy_iteration")):
        t0 = time.perf_counter()
        qe = ddp.solve(method=qe_method, epsilon=tol, max_iter=100_000)
        out[f"quantecon_{name}"] = dict(wall_s=time.perf_counter() - t0, iterations=int(qe.num_iter))
    for name, kw, sweeps in (("value_iteration", {}, 0), ("policy_iteration", {"policy_iteration": True}, 0),
                             ("modified_policy_iteration_m20", {}, 20)):
        settings = SolverSettings(tol=tol, max_iter=10_000, eval_sweeps=sweeps)
        solve_mdp(mdp, settings, path="stored", **kw)
        t0 = time.perf_counter()
        res = solve_mdp(mdp, settings, path="stored", **kw)
        out[f"ours_{name}"] = dict(wall_s=time.perf_counter() - t0, solve_s=res.solve_seconds,
                                   compile_s=res.compile_seconds, iterations=res.iterations)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--tol", type=float, default=1e-4)
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        t0 = time.perf_counter()
        row, _ = ours(args.tol)
        print(json.dumps(dict(row, process_s=time.perf_counter() - t0)))
        return
    import quantecon

    from gpi_jax.dp.grid_mdp import to_sa_pairs

    t0 = time.perf_counter()
    fresh = json.loads(subprocess.run([sys.executable, __file__, "--worker", "--tol", str(args.tol)],
                                      capture_output=True, text=True, check=True).stdout)
    fresh["process_wall_s"] = time.perf_counter() - t0
    cold, _ = ours(args.tol)
    warm, res = ours(args.tol)
    mdp = pendulum()
    R, Q, s_idx, a_idx = to_sa_pairs(mdp)
    t0 = time.perf_counter()
    ddp = quantecon.markov.DiscreteDP(-R, Q, mdp.gamma, s_idx, a_idx)
    qe = ddp.solve(method="value_iteration", epsilon=args.tol, max_iter=100_000)
    qe_s = time.perf_counter() - t0
    v_qe, v = -qe.v, res.value.reshape(-1).astype(float)
    q = (R + mdp.gamma * (Q @ v)).reshape(mdp.n_states, -1)  # our V's Q-values, for the ties
    ours_pol, qe_pol = res.policy_index.reshape(-1), qe.sigma
    differ = ours_pol != qe_pol
    gap = np.abs(q[differ, ours_pol[differ]] - q[differ, qe_pol[differ]])
    out = dict(states=mdp.n_states, controls=mdp.n_controls, tol=args.tol, ours_fresh=fresh, ours_cold=cold,
               ours_warm=warm, quantecon=dict(method="value_iteration", wall_s=qe_s, iterations=int(qe.num_iter)),
               max_rel_dV=float(np.abs(v - v_qe).max() / np.abs(v_qe).max()),
               policy_differs=int(differ.sum()), policy_ties=int((gap <= 1e-3).sum()),
               speedup_warm=qe_s / warm["wall_s"], speedup_fresh=qe_s / fresh["process_wall_s"],
               methods=_methods(mdp, ddp, args.tol))
    write_report(out, args.out)


if __name__ == "__main__":
    main()
