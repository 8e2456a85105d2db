"""A user's own MDP: gpi_jax against QuantEcon and mdpsolver, at the same guaranteed accuracy (CPU).

Problems:

* ``random:S``: mdpsolver's published benchmark shape: ``S`` states, 5 actions, 20 uniformly random
  successors per pair with random weights, rewards uniform in [0, 1), gamma 0.9 (seed 0);
* ``pendulum:n``: the pendulum of ``benchmarks/pendulum.py`` on an ``n x n`` grid (gamma 0.98). Ours
  solves it as the :class:`gpi_jax.GridMDP` it is; the peers get its ``to_sa_pairs`` export (rewards
  are minus its costs).

Every solver is set so that its documented guarantee gives ``||V - V*|| <= delta``:

* ours: the span rule (default for a user's MDP) bounds the returned value by ``gamma r / (1 - gamma)``
  plus the rounding of the backups, which it states (``SolveResult.error_bound``). ``tol`` is
  ``(delta - rounding) (1 - gamma) / gamma`` with the rounding taken at ``max|V| <= max|R| / (1 - gamma)``
  in float32 where that rounding is at most ``delta / 2``, else in float64 (the pendulum's values reach
  400: float32 cannot guarantee 1e-3 there); the run is refused unless the reported bound is ``<= delta``;
* QuantEcon ``DiscreteDP``: modified policy iteration (``k = 20``) and value iteration both return
  an ``epsilon / 2``-approximation, so ``epsilon = 2 delta`` (float64);
* mdpsolver: ``solve(algorithm="mpi", tolerance=delta)`` (its docs' epsilon-optimality), every solve from
  its own default start (Puterman's ``v0 = max_a r + gamma / (1 - gamma) min_s max_a r`` and its greedy
  policy, passed in: left alone, a second solve starts from the first one's answer, one iteration); its
  model is given as nested Python lists, its only in-memory form, so its build time and memory include
  them.

Every answer's V is checked against a float64 reference (ours, float64, span rule, bound ``<= 1e-10``;
``1e-9`` with float64 rounding;
QuantEcon's float64 answers are measured against it too), and every greedy control ``pi`` must be
optimal to ``2 gamma delta``: ``V*(s) - Q*(s, pi(s)) <= 2 gamma delta``.

Each measurement is a fresh process (``subprocess``): it reads the model from disk, builds the
solver's model, solves once (*fresh*: interpreter start to answer, timed by the parent), then solves
``--warm-solves`` times more in the same process (*warm*: the median of those solve calls alone; ours on
the prepared model, QuantEcon on its ``DiscreteDP``, mdpsolver on its model: one sample of a solve of a
few milliseconds is mostly the host's noise), and reports its peak resident memory. ``--compile-cache DIR``
gives ours JAX's persistent compilation cache (``gpi_jax.dp.cache.enable_compile_cache``), filled by
an untimed first run: the fresh time of a user's second run of a script. The solvers take turns,
``--rounds`` rounds; ratios are peer / ours within a round, min and median over rounds.

    pip install -e ".[bench]"   # quantecon and mdpsolver
    python benchmarks/peers_mdp.py --problems random:1e4 random:1e5 random:1e6 pendulum:101 pendulum:301 \\
        pendulum:1001 --out docs/data/peers_mdp.json
    python benchmarks/peers_mdp.py --table docs/data/peers_mdp.json   # the markdown table again
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from report import write_report  # noqa: E402

SOLVERS = ("ours", "qe_mpi", "qe_vi", "mdpsolver")


def random_pairs(S: int, A: int = 5, K: int = 20, seed: int = 0):
    """``(R [L], data, indices, indptr, s [L], a [L])`` of the random MDP, rewards to maximise."""
    rng = np.random.default_rng(seed)
    succ = rng.integers(0, S, (S * A, K), dtype=np.int32)
    prob = rng.random((S * A, K))
    prob /= prob.sum(-1, keepdims=True)
    R = rng.random(S * A)
    return R, prob.ravel(), succ.ravel(), np.arange(0, S * A * K + 1, K), np.repeat(np.arange(S), A), \
        np.tile(np.arange(A), S)


def _model_file(problem: str, folder: Path) -> Path:
    kind, size = problem.split(":")
    path = folder / f"{kind}_{size}.npz"
    if kind == "random":
        R, data, indices, indptr, s, a = random_pairs(int(float(size)))
        gamma = 0.9
    else:
        import jax
        from pendulum import pendulum

        jax.config.update("jax_enable_x64", True)
        from gpi_jax.io.csr import to_sa_pairs

        mdp = pendulum(int(size))
        cost, Q, s, a = to_sa_pairs(mdp)
        R, data, indices, indptr, gamma = -cost, Q.data, Q.indices, Q.indptr, mdp.gamma
    np.savez(path, R=R, data=data, indices=indices.astype(np.int32), indptr=indptr, s=s, a=a, gamma=gamma,
             n_states=int(s.max()) + 1)
    return path


def _load(path: Path):
    import scipy.sparse as sp

    z = np.load(path)
    S, L = int(z["n_states"]), z["R"].size
    Q = sp.csr_matrix((z["data"], z["indices"], z["indptr"]), shape=(L, S))
    return z["R"], Q, z["s"], z["a"], float(z["gamma"])


def _ours_tol(R, gamma: float, delta: float, K: int) -> tuple[str, float]:
    """``(dtype, tol)``: float32 where its rounding (``gpi_jax.dp.loop.error_bound`` at ``max|V| <=
    max|R| / (1 - gamma)``) leaves at least half of ``delta`` to the span, else float64; the span tol
    whose bound, rounding included, is ``delta``."""
    from gpi_jax.dp.loop import error_bound

    scale = float(np.abs(R).max()) / (1 - gamma)
    for dtype in (np.float32, np.float64):
        rounding = error_bound(0.0, gamma=gamma, steps=1, backward=False, terms=K + 1, dtype=dtype, scale=scale)
        if rounding <= delta / 2:
            return np.dtype(dtype).name, (delta - rounding) * (1 - gamma) / gamma
    raise SystemExit(f"float64 rounding alone bounds the error by {rounding:.3g} > delta / 2 = {delta / 2:g}")


def _ours(problem: str, path: Path, delta: float, reference: bool = False):
    """``(build_s, solve callable)`` for ours (float32 where it can guarantee ``delta``; the reference float64)."""
    import jax

    kind, size = problem.split(":")
    z = np.load(path)  # only what the tol needs: a grid MDP is built from its functions, not from the export
    gamma, K = float(z["gamma"]), int(np.diff(z["indptr"]).max())
    dtype, tol = ("float64", 1e-10 * (1 - gamma) / gamma) if reference else _ours_tol(z["R"], gamma, delta, K)
    jax.config.update("jax_enable_x64", dtype == "float64")
    from gpi_jax import ExplicitMDP, SolverSettings, prepare, solve_mdp

    R, Q, s, a, _ = _load(path) if kind == "random" else (None,) * 5
    t0 = time.perf_counter()
    if kind == "random":
        mdp = ExplicitMDP(R=R, Q=Q, gamma=gamma, s_indices=s, a_indices=a)
    else:
        from pendulum import pendulum

        mdp = pendulum(int(size))
    prepared = prepare(mdp, dtype=dtype)
    build = time.perf_counter() - t0
    limit = 1e-9 if reference else delta
    settings = SolverSettings(tol=tol, max_iter=10**6)
    sign = 1.0 if kind == "random" else -1.0  # a GridMDP's value is a cost

    def solve():
        res = solve_mdp(prepared, settings)
        if not res.converged or res.error_bound > limit:
            raise SystemExit(f"our bound {res.error_bound:.3g} exceeds {limit:g} (converged: {res.converged})")
        return sign * res.value.reshape(-1).astype(np.float64), res.policy_index.reshape(-1), res.error_bound, dtype

    return build, solve


def _quantecon(method: str, path: Path, delta: float):
    import quantecon

    R, Q, s, a, gamma = _load(path)
    t0 = time.perf_counter()
    ddp = quantecon.markov.DiscreteDP(R, Q, gamma, s, a)
    build = time.perf_counter() - t0

    def solve():
        res = ddp.solve(method=method, epsilon=2 * delta, max_iter=10**6, **({"k": 20} if method == "mpi" else {}))
        return np.asarray(res.v, np.float64), np.asarray(res.sigma), delta, "float64"

    return build, solve


def _mdpsolver(path: Path, delta: float):
    import mdpsolver

    R, Q, s, a, gamma = _load(path)
    S, A = int(s.max()) + 1, int(a.max()) + 1
    if s.size != S * A:
        raise SystemExit("mdpsolver takes every action in every state")
    t0 = time.perf_counter()
    K = np.diff(Q.indptr)
    starts = Q.indptr[:-1]
    probs = [[Q.data[starts[i]:starts[i] + K[i]].tolist() for i in range(j * A, j * A + A)] for j in range(S)]
    cols = [[Q.indices[starts[i]:starts[i] + K[i]].tolist() for i in range(j * A, j * A + A)] for j in range(S)]
    model = mdpsolver.model()
    model.mdp(discount=gamma, rewards=R.reshape(S, A).tolist(), tranMatProbs=probs, tranMatColumns=cols)
    del probs, cols
    build = time.perf_counter() - t0

    r = R.reshape(S, A)
    best = r.max(1)
    start = {"initValueVector": (best + gamma / (1 - gamma) * best.min()).tolist(), "initPolicy": r.argmax(1).tolist()}

    def solve():
        model.solve(algorithm="mpi", tolerance=delta, verbose=False, **start)
        return np.asarray(model.getValueVector(), np.float64), np.asarray(model.getPolicy()), delta, "float64"

    return build, solve


def _worker(args) -> None:
    path = Path(args.model)
    if args.compile_cache:
        from gpi_jax.dp.cache import enable_compile_cache

        enable_compile_cache(args.compile_cache)
    if args.worker == "ours":
        build, solve = _ours(args.problem, path, args.delta)
    elif args.worker == "reference":
        build, solve = _ours(args.problem, path, args.delta, reference=True)
    elif args.worker.startswith("qe_"):
        build, solve = _quantecon(args.worker[3:], path, args.delta)
    else:
        build, solve = _mdpsolver(path, args.delta)
    v, pol, bound, dtype = solve()
    warm = []
    for _ in range(args.warm_solves if args.worker != "reference" else 0):
        t0 = time.perf_counter()
        v, pol, bound, dtype = solve()
        warm.append(time.perf_counter() - t0)
    np.savez(args.answer, v=v, pol=pol)
    print(json.dumps({"build_s": build, "warm_s": float(np.median(warm)) if warm else 0.0,
                      "warm_total_s": sum(warm), "bound": float(bound), "dtype": dtype, "peak_gib": _peak_gib()}))


def _peak_gib() -> float:
    """This process's peak resident memory [GiB]: ``VmHWM``, which starts afresh at ``exec`` (``ru_maxrss``
    keeps the forking parent's peak across it)."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 2**20
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20


def _run(solver: str, problem: str, model: Path, answer: Path, delta: float, timeout: float,
         cache: Path | None = None, warm_solves: int = 3) -> dict:
    flags = ["--compile-cache", str(cache)] if cache and solver == "ours" else []
    t0 = time.perf_counter()
    done = subprocess.run([sys.executable, __file__, "--worker", solver, "--problem", problem, "--model", str(model),
                           "--answer", str(answer), "--delta", str(delta), "--warm-solves", str(warm_solves), *flags],
                          capture_output=True, text=True, timeout=timeout)
    wall = time.perf_counter() - t0
    if done.returncode:
        return {"error": (done.stderr.strip().splitlines() or ["?"])[-1]}
    row = json.loads(done.stdout.strip().splitlines()[-1])
    # fresh: the first answer, from the interpreter's start (the warm solves after it are taken out)
    return dict(row, fresh_s=wall - row["warm_total_s"])


def _check(answer: Path, reference: Path, model: Path, delta: float) -> dict:
    """``max |V - V*|`` and the worst greedy loss ``V*(s) - Q*(s, pi(s))`` against the reference."""
    R, Q, s, a, gamma = _load(model)
    got, ref = np.load(answer), np.load(reference)
    vstar = ref["v"]
    S, A = vstar.size, int(a.max()) + 1
    q = np.full((S, A), -np.inf)
    q[s, a] = R + gamma * (Q @ vstar)
    pol = got["pol"].astype(int)
    loss = vstar - q[np.arange(S), pol]
    err = float(np.abs(got["v"] - vstar).max())
    return {"max_err": err, "within_delta": err <= delta, "worst_greedy_loss": float(loss.max()),
            "greedy_within_2_gamma_delta": bool(loss.max() <= 2 * gamma * delta)}


def _ratios(rounds: list[dict], solver: str, key: str) -> dict:
    r = [x[solver][key] / x["ours"][key] for x in rounds if key in x.get(solver, {}) and key in x["ours"]]
    return {"min": float(min(r)), "median": float(np.median(r))} if r else {}


def table(out: dict) -> str:
    """The markdown table of ``out``: per problem and peer, warm and fresh ratios (peer / ours, min and
    median over rounds), peak memory, and whether every answer met delta and the greedy check."""
    lines = ["| problem | solver | warm s (median) | warm peer / ours | fresh peer / ours | peak GiB | "
             "max err / delta | greedy ok |", "| --- | --- | ---: | ---: | ---: | ---: | ---: | :---: |"]
    for problem, entry in out["problems"].items():
        for solver in out["solvers"]:
            rows = [r[solver] for r in entry["rounds"] if "error" not in r.get(solver, {"error": 1})]
            if not rows:
                err = next((r[solver]["error"] for r in entry["rounds"] if solver in r), "not run")
                lines.append(f"| {problem} | {solver} | - | - | - | - | - | {err} |")
                continue
            rat = entry["ratios"].get(solver, {})

            def fmt(key, rat=rat):
                r = rat.get(key) or {}
                return f"{r['min']:.2f} / {r['median']:.2f}" if r else "1"

            warm = float(np.median([r["warm_s"] for r in rows]))
            peak = float(np.median([r["peak_gib"] for r in rows]))
            err = max(r["max_err"] for r in rows) / out["delta"]
            ok = all(r["greedy_within_2_gamma_delta"] and r["within_delta"] for r in rows)
            lines.append(f"| {problem} | {solver} | {warm:.3g} | {fmt('warm_s')} | {fmt('fresh_s')} | {peak:.2f} | "
                         f"{err:.2g} | {'yes' if ok else 'NO'} |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--problems", nargs="+", default=["random:1e4", "random:1e5", "pendulum:101"])
    ap.add_argument("--solvers", default=",".join(SOLVERS))
    ap.add_argument("--delta", type=float, default=1e-3)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--warm-solves", type=int, default=3, help="solves after the first in each process")
    ap.add_argument("--timeout", type=float, default=900.0, help="seconds one process may take")
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--table", type=Path, default=None, help="print the markdown table of a written JSON and exit")
    ap.add_argument("--compile-cache", type=Path, default=None,
                    help="ours keeps its compiled programs in this folder (filled by an untimed first run): "
                         "the fresh time of a user's second run")
    ap.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--problem", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--model", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--answer", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        return _worker(args)
    if args.table:
        return print(table(json.loads(args.table.read_text())))
    solvers = args.solvers.split(",")
    t0 = time.perf_counter()
    imp = subprocess.run([sys.executable, "-c", "import jax; jax.numpy.zeros(1).block_until_ready()"], check=True)
    out = {"delta": args.delta, "rounds": args.rounds, "solvers": solvers, "problems": {},
           "import_jax_s": time.perf_counter() - t0 if imp.returncode == 0 else None}
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        for problem in args.problems:
            model = _model_file(problem, folder)
            ref = folder / f"reference_{problem.replace(':', '_')}.npz"
            ref_row = _run("reference", problem, model, ref, args.delta, args.timeout)
            if "error" in ref_row:
                raise SystemExit(f"{problem}: the reference failed: {ref_row['error']}")
            entry = {"reference": ref_row, "rounds": [], "compile_cache": bool(args.compile_cache)}
            if args.compile_cache:  # fills the cache: the timed runs find every program compiled
                _run("ours", problem, model, folder / "warmup.npz", args.delta, args.timeout, args.compile_cache)
            for _ in range(args.rounds):
                row = {}
                for solver in solvers:
                    ans = folder / f"{solver}.npz"
                    row[solver] = _run(solver, problem, model, ans, args.delta, args.timeout, args.compile_cache,
                                       args.warm_solves)
                    if "error" not in row[solver]:
                        row[solver].update(_check(ans, ref, model, args.delta))
                entry["rounds"].append(row)
                print(problem, json.dumps({k: {x: v.get(x) for x in ("warm_s", "fresh_s", "peak_gib", "max_err")}
                                           for k, v in row.items()}), file=sys.stderr, flush=True)
            entry["ratios"] = {s: {k: _ratios(entry["rounds"], s, k) for k in ("warm_s", "fresh_s", "peak_gib")}
                               for s in solvers if s != "ours"}
            out["problems"][problem] = entry
    write_report(out, args.out)
    print(table(out))


if __name__ == "__main__":
    main()
