"""The pendulum swing-up as a GridMDP: our solve against QuantEcon's DiscreteDP on the same (P, R).

101 x 101 states (angle periodic, 0 upright; angular velocity in [-8, 8] rad/s), 11 torques in
[-2, 2] (below gravity's 9.81: the policy must pump), noise on the velocity, gamma 0.98. QuantEcon
gets our exported state-action-pair form (``gpi_jax.to_sa_pairs``); both stop at a
Bellman residual of ``tol`` (QuantEcon's ``epsilon`` chosen to match, :func:`_epsilon`); V is
compared (relative to max |V|) and the greedy controls (ties counted apart).

Times, each tool by each method (VI, PI, MPI with 20 sweeps):

- warm: the second solve of the same MDP object in the process (ours: compiled loop and stored
  entries reused; QuantEcon: its second ``solve``);
- fresh: a new process from interpreter start to the solved table, imports included: ours builds
  the MDP and solves it, with no compile cache and with a filled JAX persistent cache
  (``gpi_jax.dp.cache.enable_compile_cache``); QuantEcon loads the exported ``(R, Q)`` and solves.

    python benchmarks/pendulum.py --out docs/data/pendulum_peers.json
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from report import write_report  # noqa: E402

G, DT, W_MAX = 9.81, 0.05, 8.0
METHODS = {"value_iteration": (0, False), "policy_iteration": (0, True), "modified_policy_iteration": (20, False)}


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


def _ours(mdp, method: str, tol: float):
    from gpi_jax import SolverSettings, solve_mdp

    sweeps, pi = METHODS[method]
    t0 = time.perf_counter()
    res = solve_mdp(mdp, SolverSettings(tol=tol, max_iter=10_000, eval_sweeps=sweeps, policy_iteration=pi),
                    path="stored")
    return dict(wall_s=time.perf_counter() - t0, solve_s=res.solve_seconds, compile_s=res.compile_seconds,
                iterations=res.iterations, residual=res.residual), res


def _epsilon(method: str, tol: float, beta: float) -> float:
    """QuantEcon's ``epsilon`` that makes it stop where ours does: at a Bellman residual of ``tol``.

    Its value iteration stops when ``||v' - v|| < epsilon (1 - beta) / (2 beta)`` and its modified
    policy iteration when the span of ``T v - v`` is below ``epsilon (1 - beta) / beta``; ours stops
    when ``||T V - V|| <= tol``. Policy iteration stops when the policy repeats (``epsilon`` unused).
    """
    return tol * (2 * beta if method == "value_iteration" else beta) / (1 - beta)


def _quantecon(ddp, method: str, tol: float) -> tuple[dict, object]:
    eps = _epsilon(method, tol, ddp.beta)
    t0 = time.perf_counter()
    res = ddp.solve(method=method, epsilon=eps, max_iter=100_000, **({"k": 20} if method.startswith("mod") else {}))
    return dict(wall_s=time.perf_counter() - t0, iterations=int(res.num_iter), epsilon=eps), res


def _worker(args) -> None:
    """One fresh solve (``--worker ours|quantecon``); prints its row."""
    if args.worker == "ours":
        if args.cache:
            from gpi_jax.dp.cache import enable_compile_cache

            enable_compile_cache(args.cache)
        row, _ = _ours(pendulum(), args.method, args.tol)
    else:
        import quantecon
        import scipy.sparse as sp

        data = np.load(args.pairs)
        Q = sp.csr_matrix((data["data"], data["indices"], data["indptr"]), shape=tuple(data["shape"]))
        ddp = quantecon.markov.DiscreteDP(-data["R"], Q, float(data["gamma"]), data["s"], data["a"])
        row, _ = _quantecon(ddp, args.method, args.tol)
    print(json.dumps(row))


def _fresh(kind: str, method: str, tol: float, **extra) -> dict:
    """The worker's row in a new process; ``process_s`` counts from before the interpreter started."""
    flags = [f"--{k}={v}" for k, v in extra.items()]
    t0 = time.perf_counter()
    out = subprocess.run([sys.executable, __file__, "--worker", kind, "--method", method, "--tol", str(tol), *flags],
                         capture_output=True, text=True, check=True).stdout
    row = json.loads(out.splitlines()[-1])
    return dict(row, process_s=time.perf_counter() - t0)


def _agreement(mdp, R, Q, ours, theirs) -> dict:
    v_qe, v = -theirs.v, ours.value.reshape(-1).astype(float)
    q = (R + mdp.gamma * (Q @ v)).reshape(mdp.n_states, -1)  # our V's Q-values, for the ties
    ours_pol, qe_pol = ours.policy_index.reshape(-1), theirs.sigma
    differ = ours_pol != qe_pol
    gap = np.abs(q[differ, ours_pol[differ]] - q[differ, qe_pol[differ]])
    return dict(max_rel_dV=float(np.abs(v - v_qe).max() / np.abs(v_qe).max()), policy_differs=int(differ.sum()),
                policy_ties=int((gap <= 1e-3).sum()))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--tol", type=float, default=1e-4)
    ap.add_argument("--out", type=Path, default=None)
    for hidden in ("--worker", "--method", "--cache", "--pairs"):
        ap.add_argument(hidden, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        return _worker(args)
    import quantecon

    from gpi_jax.io.csr import to_sa_pairs

    mdp = pendulum()
    R, Q, s_idx, a_idx = to_sa_pairs(mdp)
    ddp = quantecon.markov.DiscreteDP(-R, Q, mdp.gamma, s_idx, a_idx)
    warm, results = {}, {}
    for method in METHODS:
        _ours(mdp, method, args.tol)
        warm[f"ours_{method}"], results[method] = _ours(mdp, method, args.tol)
        _quantecon(ddp, method, args.tol)
        warm[f"quantecon_{method}"], results["qe_" + method] = _quantecon(ddp, method, args.tol)
    with tempfile.TemporaryDirectory() as tmp:
        pairs = Path(tmp) / "pairs.npz"
        np.savez(pairs, R=R, data=Q.data, indices=Q.indices, indptr=Q.indptr, shape=Q.shape, gamma=mdp.gamma,
                 s=s_idx, a=a_idx)
        cache = Path(tmp) / "xla"
        fresh = {"ours_no_cache": _fresh("ours", "value_iteration", args.tol),
                 "quantecon": _fresh("quantecon", "value_iteration", args.tol, pairs=pairs)}
        _fresh("ours", "value_iteration", args.tol, cache=cache)  # fills the cache
        fresh["ours_cached"] = _fresh("ours", "value_iteration", args.tol, cache=cache)
    vi = "value_iteration"
    best = {who: min((k for k in warm if k.startswith(who)), key=lambda k: warm[k]["wall_s"])
            for who in ("ours", "quantecon")}
    out = dict(states=mdp.n_states, controls=mdp.n_controls, successors_per_pair=mdp.n_successors, tol=args.tol,
               warm=warm, fresh_value_iteration=fresh,
               agreement=_agreement(mdp, R, Q, results[vi], results["qe_" + vi]),
               speedup=dict(warm_value_iteration=warm[f"quantecon_{vi}"]["wall_s"] / warm[f"ours_{vi}"]["wall_s"],
                            warm_best=dict(ours=best["ours"], quantecon=best["quantecon"],
                                           ratio=warm[best["quantecon"]]["wall_s"] / warm[best["ours"]]["wall_s"]),
                            fresh_no_cache=fresh["quantecon"]["process_s"] / fresh["ours_no_cache"]["process_s"],
                            fresh_cached=fresh["quantecon"]["process_s"] / fresh["ours_cached"]["process_s"]))
    write_report(out, args.out)


if __name__ == "__main__":
    main()
