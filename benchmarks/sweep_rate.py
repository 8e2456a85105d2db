"""A backup's rate in nonzeros per second, against scipy's CSR product on the same matrix (CPU).

The matrix is the random MDP of ``benchmarks/peers_mdp.py`` (``S`` states, 5 actions, 20 random
successors per pair). One *improvement* reads every entry (``L = 5 S`` rows of ``K = 20``) and takes
the least of each state's 5 values; one *evaluation* reads one row per state (``S`` rows). The
candidates, each a jitted JAX function over the same entries:

* ``entries``: entry-major planes ``[K, L]``, accumulated plane by plane (what the engine used before);
* ``rows``: row-major ``[L, K]``, ``sum(-1)``;
* ``rows_seq``: row-major, accumulated column by column (one fused loop);
* ``rows_chunkedB``: ``rows``, ``B`` states at a time under ``lax.map`` (what an explicit MDP's
  improvement runs, ``B = 2048``: the gathered rows are never laid out whole);
* ``*_i64``: the same with int64 indices; ``*_clip``: the default index mode (bounds handled) in place
  of ``promise_in_bounds``;
* ``bcsr``: ``jax.experimental.sparse.BCSR`` matvec;
* ``callback``: scipy's CSR product called from the compiled function (``jax.pure_callback``).

The yardstick, ``scipy``, is ``Q @ c`` on the same CSR matrix (one core). Every candidate is timed in
turns with the others, ``--rounds`` rounds, best of ``--repeats`` calls per round; the JSON keeps
every round, and the table prints the median rate per candidate [1e9 nonzeros / s] and its ratio to
scipy's median in the same dtype.

    python benchmarks/sweep_rate.py --states 1e6 --out docs/data/sweep_rate.json
"""

from __future__ import annotations

import argparse
import json
import platform
import time

import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse as sp
from jax import lax

jax.config.update("jax_enable_x64", True)

A, K = 5, 20


def _matrix(S: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    succ = rng.integers(0, S, (S * A, K), dtype=np.int32)
    prob = rng.random((S * A, K))
    prob /= prob.sum(-1, keepdims=True)
    return succ, prob, rng.random(S)


def _gather(c, idx, mode):
    return c.at[idx].get(mode=mode)


def _candidates(S: int, succ, prob, dtype):
    """``{name: (kind, fn, args)}``: kind ``"improve"`` (every row) or ``"evaluate"`` (row 0 of each state)."""
    P, I = jnp.asarray(prob, dtype), jnp.asarray(succ)
    PT, IT = jnp.asarray(prob.T.copy(), dtype), jnp.asarray(succ.T.copy())
    I64, IT64 = I.astype(jnp.int64), IT.astype(jnp.int64)
    Pe, Ie, PeT, IeT = P[::A], I[::A], PT[:, ::A], IT[:, ::A]  # one row per state: a policy's

    def planes(mode):
        return lambda I, P, c: sum(P[j] * _gather(c, I[j], mode) for j in range(K))

    def rows(mode):
        return lambda I, P, c: (P * _gather(c, I, mode)).sum(-1)

    def rows_seq(I, P, c):
        return sum(P[:, j] * _gather(c, I[:, j], "promise_in_bounds") for j in range(K))

    def least(f):
        return jax.jit(lambda I, P, c: f(I, P, c).reshape(S, A).min(-1))

    def chunked(B):  # the engine's explicit improvement: lax.map over B states at a time
        def f(I, P, c):
            split = lambda a: a.reshape(S // B, B * A, K)  # noqa: E731
            return lax.map(lambda t: rows(promise)(*t, c).reshape(B, A).min(-1), (split(I), split(P))).reshape(S)

        return jax.jit(f)

    promise = "promise_in_bounds"
    out = {}
    for kind, (pI, pP, tI, tP, tI64, pI64) in {"improve": (I, P, IT, PT, IT64, I64),
                                               "evaluate": (Ie, Pe, IeT, PeT, IT64[:, ::A], I64[::A])}.items():
        wrap = least if kind == "improve" else jax.jit
        out[f"{kind}/entries"] = (kind, wrap(planes(promise)), (tI, tP))
        out[f"{kind}/entries_clip"] = (kind, wrap(planes("clip")), (tI, tP))
        out[f"{kind}/entries_i64"] = (kind, wrap(planes(promise)), (tI64, tP))
        out[f"{kind}/rows"] = (kind, wrap(rows(promise)), (pI, pP))
        out[f"{kind}/rows_i64"] = (kind, wrap(rows(promise)), (pI64, pP))
        out[f"{kind}/rows_seq"] = (kind, wrap(rows_seq), (pI, pP))
    for B in (500, 2000, 8000):
        if S % B == 0:
            out[f"improve/rows_chunked{B}"] = ("improve", chunked(B), (I, P))
    return out


def _scipy_parts(S: int, succ, prob, dtype):
    nd = np.dtype(dtype)
    full = sp.csr_matrix((prob.ravel().astype(nd), succ.ravel(), np.arange(0, succ.size + 1, K)), shape=(S * A, S))
    pol = full[::A]
    return full, pol


def _extra(S: int, full, pol, dtype):
    """``bcsr`` and ``callback`` candidates (both kinds)."""
    from jax.experimental import sparse

    out = {}
    for kind, m in (("improve", full), ("evaluate", pol)):
        B = sparse.BCSR((jnp.asarray(m.data), jnp.asarray(m.indices), jnp.asarray(m.indptr)), shape=m.shape)
        post = (lambda q: q.reshape(S, A).min(-1)) if kind == "improve" else (lambda q: q)
        out[f"{kind}/bcsr"] = (kind, jax.jit(lambda B, c, post=post: post(B @ c)), (B,))

        def host(c, m=m):
            return (m @ np.asarray(c)).astype(c.dtype)

        def cb(c, host=host, m=m, post=post):
            return post(jax.pure_callback(host, jax.ShapeDtypeStruct((m.shape[0],), c.dtype), c))

        out[f"{kind}/callback"] = (kind, jax.jit(cb), ())
    return out


def _best(fn, args, c, repeats: int) -> float:
    jax.block_until_ready(fn(*args, c))
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args, c))
        best = min(best, time.perf_counter() - t0)
    return best


def run(S: int, rounds: int, repeats: int) -> dict:
    succ, prob, c0 = _matrix(S)
    report = {"states": S, "actions": A, "successors": K, "rounds": rounds, "repeats": repeats,
              "machine": f"{platform.machine()}, {jax.local_device_count()} {jax.default_backend()} device(s)",
              "jax": jax.__version__, "rates": {}}
    for dtype in (jnp.float32, jnp.float64):
        name = jnp.dtype(dtype).name
        full, pol = _scipy_parts(S, succ, prob, dtype)
        cands = {**_candidates(S, succ, prob, dtype), **_extra(S, full, pol, dtype)}
        c = jnp.asarray(c0, dtype)
        cn = np.asarray(c)
        ref = {"improve": (full @ cn).reshape(S, A).min(-1), "evaluate": pol @ cn}
        for key, (kind, fn, args) in cands.items():
            got = np.asarray(fn(*args, c))
            if not np.allclose(got, ref[kind], rtol=1e-5, atol=1e-6):
                raise RuntimeError(f"{name} {key} disagrees with scipy")
        rates = {}
        for _ in range(rounds):
            for kind, m in (("improve", full), ("evaluate", pol)):
                rates.setdefault(f"{kind}/scipy", []).append(m.nnz / _best(lambda c, m=m: m @ c, (), cn, repeats))
            for key, (kind, fn, args) in cands.items():
                nnz = full.nnz if kind == "improve" else pol.nnz
                rates.setdefault(key, []).append(nnz / _best(fn, args, c, repeats))
        report["rates"][name] = rates
    return report


def table(report: dict) -> str:
    lines = ["| dtype | candidate | median rate [1e9 nnz/s] | / scipy |", "| --- | --- | ---: | ---: |"]
    for name, rates in report["rates"].items():
        for key in sorted(rates):
            kind = key.split("/")[0]
            med, ref = np.median(rates[key]), np.median(rates[f"{kind}/scipy"])
            lines.append(f"| {name} | {key} | {med / 1e9:.3f} | {med / ref:.2f} |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--states", type=float, default=1e6)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--out", default=None, help="JSON file for every round's rates")
    args = ap.parse_args()
    report = run(int(args.states), args.rounds, args.repeats)
    print(table(report))
    if args.out:
        with open(args.out, "w") as f:
            json.dump(report, f, indent=1)


if __name__ == "__main__":
    main()
