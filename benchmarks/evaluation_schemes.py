"""How many sweeps modified policy iteration needs on the pendulum, by evaluation scheme (counts, not times).

The warm solve of the pendulum visits about as many entries as QuantEcon's modified policy iteration,
at the same rate per core (``docs/performance.md``), so a 2x warm ratio would need about half the
entries. This script asks whether a different evaluation would need fewer sweeps, on the
``to_sa_pairs`` export of ``benchmarks/pendulum.py`` in scipy (float64), every scheme with the same
improvement, the same span stopping rule (``span(T V - V) <= 2 delta (1 - gamma) / gamma``) and the
same evaluation stop (a sweep's change of span ``<= delta (1 - gamma) / gamma``, at most ``--sweeps``):

- ``jacobi``: the engine's sweep ``V <- c_pi + gamma P_pi V``;
- ``gauss-seidel``: in place, one angle row (or velocity column) at a time, ``sym`` alternating the
  direction;
- ``aggregation B``: every ``--every`` sweeps, the residual's correction on ``B x B`` blocks of the grid
  (piecewise constant, the coarse system ``I - gamma D P_pi W`` solved exactly: Bertsekas and
  Castanon's adaptive aggregation with fixed groups);
- ``coarse n``: starting from the value of the ``n x n`` grid's solve, interpolated (its own sweeps
  reported beside).

    python benchmarks/evaluation_schemes.py --n 101
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from pendulum import pendulum  # noqa: E402


def exported(n: int):
    """``(P [S A, S] csr, cost [S, A], gamma)`` of the ``n x n`` pendulum."""
    import jax

    jax.config.update("jax_enable_x64", True)
    from gpi_jax.io.csr import to_sa_pairs

    mdp = pendulum(n)
    cost, Q, s, a = to_sa_pairs(mdp)
    if not np.array_equal(s, np.repeat(np.arange(n * n), mdp.n_controls)):
        raise SystemExit("the export is expected pair by pair, every action of each state in turn")
    return Q.tocsr(), cost.reshape(n * n, -1), mdp.gamma


def mpi(P, C, gamma, delta, sweeps, V0, evaluate):
    """``(V, improvements, sweeps)`` of modified policy iteration from ``V0``; ``evaluate(Ppi, c, V, k)`` one sweep."""
    S, A = C.shape
    span = 2 * delta * (1 - gamma) / gamma
    V, imp, sw = V0.copy(), 0, 0
    while True:
        q = C + gamma * (P @ V).reshape(S, A)
        pol = q.argmin(1)
        TV = q[np.arange(S), pol]
        imp += 1
        d = TV - V
        if d.max() - d.min() <= span:
            return TV, imp, sw
        V = TV
        Ppi, c = P[np.arange(S) * A + pol], C[np.arange(S), pol]
        for k in range(sweeps):
            new = evaluate(Ppi, c, V, k)
            sw += 1
            ch, V = new - V, new
            if ch.max() - ch.min() <= span / 2:
                break


def jacobi(gamma):
    return lambda Ppi, c, V, k: c + gamma * (Ppi @ V)


def gauss_seidel(gamma, n, axis, symmetric):
    idx = np.arange(n * n).reshape(n, n)
    blocks = [idx[j] if axis == 0 else idx[:, j] for j in range(n)]

    def sweep(Ppi, c, V, k):
        V = V.copy()
        order = range(n) if not symmetric or k % 2 == 0 else range(n - 1, -1, -1)
        for j in order:
            b = blocks[j]
            V[b] = c[b] + gamma * (Ppi[b] @ V)
        return V
    return sweep


def aggregation(gamma, n, B, every):
    import scipy.linalg as sla
    import scipy.sparse as sp

    i = np.arange(n * n)
    gid = (i // n * B // n) * B + (i % n * B // n)
    W = sp.csr_matrix((np.ones(n * n), (i, gid)), shape=(n * n, B * B))
    D = sp.csr_matrix((1 / np.bincount(gid, minlength=B * B)[gid], (gid, i)), shape=(B * B, n * n))
    state = {"P": None, "lu": None, "corrections": 0}

    def sweep(Ppi, c, V, k):
        V = c + gamma * (Ppi @ V)
        if (k + 1) % every:
            return V
        if state["P"] is not Ppi:  # one coarse factorisation per policy
            state["P"], state["lu"] = Ppi, sla.lu_factor(np.eye(B * B) - gamma * (D @ (Ppi @ W)).toarray())
        state["corrections"] += 1
        res = c + gamma * (Ppi @ V) - V  # one product more than the sweep
        return V + W @ sla.lu_solve(state["lu"], D @ res)
    sweep.state = state
    return sweep


def interpolated(V, nc: int, n: int) -> np.ndarray:
    """The ``nc x nc`` grid's value at the ``n x n`` grid's nodes (bilinear, the angle periodic)."""
    from scipy.interpolate import RegularGridInterpolator

    th, w = (np.asarray(a) for a in pendulum(nc).axes)  # the grid MDP's own axes: angle, velocity
    grid = V.reshape(nc, nc)
    f = RegularGridInterpolator((np.append(th, th[0] + 2 * np.pi), w), np.vstack([grid, grid[:1]]))
    tf, wf = (np.asarray(a) for a in pendulum(n).axes)
    T, Wf = np.meshgrid(tf, wf, indexing="ij")
    return f(np.stack([T.ravel(), Wf.ravel()], -1))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=101)
    ap.add_argument("--delta", type=float, default=1e-3)
    ap.add_argument("--sweeps", type=int, default=20, help="evaluation sweeps at most per improvement")
    ap.add_argument("--every", type=int, default=10, help="aggregation: a correction every this many sweeps")
    args = ap.parse_args(argv)
    n, delta, m = args.n, args.delta, args.sweeps
    P, C, gamma = exported(n)
    zero = np.zeros(n * n)
    rows = [("jacobi", mpi(P, C, gamma, delta, m, zero, jacobi(gamma)), "")]
    for axis in (0, 1):
        for sym in (False, True):
            name = f"gauss-seidel axis {axis}{' sym' if sym else ''}"
            rows.append((name, mpi(P, C, gamma, delta, m, zero, gauss_seidel(gamma, n, axis, sym)), ""))
    for B in (10, 20, 30):
        agg = aggregation(gamma, n, B, args.every)
        out = mpi(P, C, gamma, delta, m, zero, agg)
        rows.append((f"aggregation {B}", out, f"{B * B} groups, {agg.state['corrections']} corrections (each one "
                     "product more)"))
    for nc in (n // 3 + 1, n // 2 + 1):
        Pc, Cc, _ = exported(nc)
        Vc, ci, cs = mpi(Pc, Cc, gamma, delta, m, np.zeros(nc * nc), jacobi(gamma))
        rows.append((f"coarse {nc}", mpi(P, C, gamma, delta, m, interpolated(Vc, nc, n), jacobi(gamma)),
                     f"its own solve: {ci} improvements, {cs} sweeps"))
    print(f"pendulum {n} x {n}, delta {delta:g}, at most {m} sweeps per evaluation")
    print(f"{'scheme':<28} {'improvements':>12} {'sweeps':>7}  note")
    for name, (_, imp, sw), note in rows:
        print(f"{name:<28} {imp:12d} {sw:7d}  {note}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
