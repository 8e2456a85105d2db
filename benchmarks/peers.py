"""gpi_jax against general-purpose MDP solvers on the same MDP (CPU).

The MDP is the one :func:`gpi_jax.to_csr` exports (state-action-pair form, the
same transition kernel, costs, collision charge and edge rule as the solver's
factored model). It is solved by

* ``gpi_jax``: ``solve_model(build_model(problem, grid, dtype=...), SolverSettings(tol=...))``
  (backward value iteration, jit-compiled, float64 by default like the peers). It solves
  twice in its process: *cold* includes compilation (a first solve), *warm* reuses the
  compiled code (any later solve of a grid of that shape, e.g. with other cost weights);
  both ratios are reported. QuantEcon's numba helpers are compiled with ``cache=True``
  (on disk after their first run) and pymdptoolbox is plain NumPy/SciPy, so the peers'
  times carry no compilation;
* QuantEcon ``DiscreteDP`` (sparse ``Q`` in state-action-pair form, reward = -cost),
  ``solve(method="value_iteration")`` and ``solve(method="modified_policy_iteration")``;
* pymdptoolbox ``mdptoolbox.mdp.ValueIteration`` and ``PolicyIterationModified``
  (``P`` as ``A`` sparse ``[S, S]`` matrices, ``R [S, A]`` = -cost).

Same tolerance. Every solver is asked for ``||V - V*||_inf <= tol`` (default 5e-4,
cost units, so that any two of them differ by at most ``2 tol = 1e-3``) by its own
documented guarantee:

* gpi_jax: the sup-norm Bellman residual ``r`` after a backward pass bounds
  ``||V - V*|| <= r / (1 - gamma^T)``; it gets ``tol * (1 - gamma^T)``.
* QuantEcon: value iteration stops at ``||Tv - v|| < eps (1 - b) / (2 b)`` and modified
  policy iteration at ``span(Tv - v) < eps (1 - b) / b`` (with the midrange correction);
  both return an ``eps / 2``-approximation of ``V*``, so ``eps = 2 tol``.
* pymdptoolbox: both stop at ``span(V_{n+1} - V_n) < eps (1 - g) / g`` and return
  ``V_{n+1}`` without the midrange correction, which makes the *policy* ``eps``-optimal
  but bounds ``V`` only in span, so ``eps = tol`` is its nominal equivalent and the
  measured ``max |V diff|`` says what it delivers. Two of its set-up steps are switched
  off (stated in the JSON): ``ValueIteration._boundIter`` (an iteration bound computed
  from ``S * A`` dense column scans of ``P``; minutes to hours here, and it would also
  replace ``max_iter``), and ``util.check`` (it demands every row sum within 10 ulp of
  1, which exported float32 kernel products (``--dtype float32``) miss by ~1e-7; the check is ``O(nnz)``
  and would not change the timings).

Each solve runs in a fresh process (``multiprocessing`` spawn), reads the exported
model from disk (not timed: "model given"), and reports its wall time (the peer's
constructor on the given arrays plus its solve), peak resident memory
(``getrusage(RUSAGE_SELF).ru_maxrss``: the model, the solver's work arrays and the
Python runtime), ``max |V - V_gpi|``, and the share of states whose greedy control
equals gpi_jax's, where a different control counts as a *tie* when its Q-value
under gpi_jax's value (``cost + gamma P V_gpi`` in float64) is within ``1e-6`` of the
minimum, relative to ``max(1, |min Q|)``. A peer stops growing when its next grid
would, extrapolated from its last one, exceed ``--mem-limit-gib`` or ``--time-limit``.

    python benchmarks/peers.py                      # n = 5, 7, 9, 11, 13 (states 100 n^3, 11 x 21 controls)
    python benchmarks/peers.py --sizes 5 7 --solvers qe_vi,mdpt_vi
    python benchmarks/peers.py --quick              # tiny, for the test (n = 3, 4; 5 x 7 controls)

Writes ``peers.json`` and ``peers.png`` (time against states, log-log) under ``--out``
(``benchmarks/out`` by default; ``--quick`` writes ``peers_quick.*``).
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing as mp
import os
import platform
import shutil
import sys
import tempfile
import time
import traceback
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent

PEERS = ("qe_vi", "qe_mpi", "mdpt_vi", "mdpt_mpi")
LABELS = {"gpi_jax": "gpi_jax (backward VI, JAX)", "qe_vi": "QuantEcon DiscreteDP value iteration",
          "qe_mpi": "QuantEcon DiscreteDP modified policy iteration (k=20)",
          "mdpt_vi": "pymdptoolbox ValueIteration", "mdpt_mpi": "pymdptoolbox PolicyIterationModified (max_iter=10)"}
# How a peer's time and memory grow with the grid, for the stop rule: sparse solvers ~ pairs,
# pymdptoolbox's modified policy iteration builds a dense S x S policy matrix ~ S^2.
GROWTH = {"qe_vi": 1, "qe_mpi": 1, "mdpt_vi": 1, "mdpt_mpi": 2}
TIE_RTOL = 1e-6
RUNTIME_GIB = 0.35  # interpreter + numpy/scipy/numba, the part of the peak that does not grow


def _ensure_path() -> None:
    if str(ROOT) not in sys.path:
        sys.path.insert(0, str(ROOT))


def _peak_gib() -> float:
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024 / 2**30


# --------------------------------------------------------------------------- #
# The model on disk
# --------------------------------------------------------------------------- #

def make_problem_grid(cfg: dict):
    _ensure_path()
    from gpi_jax import Grid, Problem

    problem = Problem()
    n = cfg["n"]
    grid = Grid.for_problem(problem, nx=n, ny=n, nth=n, nv=cfg["nv"], nw=cfg["nw"], extent=tuple(cfg["extent"]))
    return problem, grid


def export_blocks(problem, grid, model, *, k_block: int = 1):
    """The pairs of :func:`gpi_jax.to_csr`, ``k_block`` reference steps at a time (see ``csr_blocks``)."""
    from gpi_jax.io.csr import csr_blocks

    return csr_blocks(grid, model, k_block=k_block)


def build_worker(cfg: dict, folder: str, queue) -> None:
    """Builds the model, writes the exported CSR (float64 data) to ``folder``; puts a summary on ``queue``."""
    try:
        import numpy as np

        from gpi_jax import build_model, to_csr

        problem, grid = make_problem_grid(cfg)
        t0 = time.perf_counter()
        model = build_model(problem, grid, dtype=cfg.get("dtype", "float32"))
        folder = Path(folder)
        nnz, rowdev = 0, 0.0
        indptr = [np.zeros(1, np.int64)]
        files = {name: open(folder / f"{name}.bin", "wb") for name in ("data", "indices", "cost")}
        try:
            for P, cost in export_blocks(problem, grid, model, k_block=cfg.get("k_block", 4)):
                P.data.astype(np.float64).tofile(files["data"])
                P.indices.astype(np.int32).tofile(files["indices"])
                cost.tofile(files["cost"])
                indptr.append(P.indptr[1:].astype(np.int64) + nnz)
                nnz += P.nnz
                rowdev = max(rowdev, float(np.abs(np.asarray(P.sum(1)).ravel() - 1).max()))
        finally:
            for f in files.values():
                f.close()
        np.concatenate(indptr).tofile(folder / "indptr.bin")
        build_s = time.perf_counter() - t0
        S, A = grid.n_states, grid.n_controls
        meta = dict(S=S, A=A, nnz=nnz, gamma=float(model.gamma), T=grid.nt)
        (folder / "meta.json").write_text(json.dumps(meta))
        verified = None
        if S * A <= cfg.get("verify_pairs", 0):
            ref = to_csr(grid, model, max_states=S * A)
            mine = load_pairs(folder)
            verified = bool(ref.P.shape == mine["P"].shape and abs(ref.P - mine["P"]).max() == 0
                            and np.array_equal(ref.cost, mine["cost"])
                            and np.array_equal(ref.s_indices, np.repeat(np.arange(S), A))
                            and np.array_equal(ref.a_indices, np.tile(np.arange(A), S)))
            del ref, mine
        queue.put(dict(ok=True, build_s=build_s, nnz=nnz, max_row_sum_dev=rowdev, verified_against_to_csr=verified,
                       csr_gib=nnz * 12 / 2**30, peak_gib=_peak_gib(), widths=list(model.widths)))
    except BaseException as exc:  # noqa: BLE001 - reported to the parent
        queue.put(dict(ok=False, error=f"{type(exc).__name__}: {exc}", trace=traceback.format_exc()))


def _fromfile(path: Path, dtype, offset_items: int = 0, count: int = -1):
    import numpy as np

    itemsize = np.dtype(dtype).itemsize
    return np.fromfile(path, dtype=dtype, count=count, offset=offset_items * itemsize)


def load_pairs(folder) -> dict:
    """The exported pair-form model: ``P`` csr ``[S*A, S]`` float64, ``cost [S*A]``, ``S``, ``A``, ``gamma``."""
    import numpy as np
    import scipy.sparse as sp

    folder = Path(folder)
    meta = json.loads((folder / "meta.json").read_text())
    indptr = _fromfile(folder / "indptr.bin", np.int64)
    data = _fromfile(folder / "data.bin", np.float64)
    indices = _fromfile(folder / "indices.bin", np.int32)
    cost = _fromfile(folder / "cost.bin", np.float64)
    S, A = meta["S"], meta["A"]
    P = sp.csr_matrix((data, indices, indptr), shape=(S * A, S), copy=False)
    return dict(P=P, cost=cost, S=S, A=A, gamma=meta["gamma"])


def load_per_action(folder, meta: dict, block_states: int = 20000) -> list:
    """``A`` csr matrices ``[S, S]`` (action ``a``'s rows), read block by block (one extra copy of one action)."""
    import numpy as np
    import scipy.sparse as sp

    folder = Path(folder)
    S, A = meta["S"], meta["A"]
    indptr = _fromfile(folder / "indptr.bin", np.int64)
    parts: list[list] = [[] for _ in range(A)]
    for s0 in range(0, S, block_states):
        s1 = min(S, s0 + block_states)
        p0, p1 = s0 * A, s1 * A
        n0, n1 = int(indptr[p0]), int(indptr[p1])
        data = _fromfile(folder / "data.bin", np.float64, n0, n1 - n0)
        idx = _fromfile(folder / "indices.bin", np.int32, n0, n1 - n0)
        block = sp.csr_matrix((data, idx, indptr[p0:p1 + 1] - n0), shape=(p1 - p0, S))
        for a in range(A):
            parts[a].append(block[a::A])
        del block, data, idx
    out = []
    for a in range(A):
        out.append(sp.vstack(parts[a], format="csr"))
        parts[a] = None
    return out


# --------------------------------------------------------------------------- #
# Solvers
# --------------------------------------------------------------------------- #

def gpi_worker(cfg: dict, folder: str, queue) -> None:
    """gpi_jax on the same problem and grid; writes its V and policy to ``folder``.

    It solves twice in one process: ``cold`` (compilation included, what a first solve costs) and
    ``warm`` (the compiled solver reused, as for any later solve of a grid of the same shape).
    """
    try:
        import numpy as np

        from gpi_jax import SolverSettings, build_model, solve_model

        if cfg.get("compile_cache"):
            from gpi_jax.dp.cache import enable_compile_cache

            enable_compile_cache(cfg["compile_cache"])
        problem, grid = make_problem_grid(cfg)
        model = build_model(problem, grid, dtype=cfg.get("dtype", "float32"))
        tol = cfg["tol"] * (1 - problem.gamma ** grid.nt)
        settings = SolverSettings(tol=tol, max_iter=200)
        res = solve_model(model, settings, progress=False)
        warm = solve_model(model, settings, progress=False)
        np.asarray(res.value, np.float64).ravel().tofile(Path(folder) / "v_gpi.bin")
        np.asarray(res.policy_index, np.int32).ravel().tofile(Path(folder) / "pi_gpi.bin")
        queue.put(dict(ok=True, wall_s=res.compile_seconds + res.solve_seconds, compile_s=res.compile_seconds,
                       passes_s=res.solve_seconds, warm_wall_s=warm.compile_seconds + warm.solve_seconds,
                       warm_compile_s=warm.compile_seconds, warm_same_value=bool(np.array_equal(warm.value, res.value)),
                       iterations=res.iterations, converged=res.converged, dtype=str(res.value.dtype),
                       residual=res.residual, error_bound=res.error_bound, peak_gib=_peak_gib(),
                       settings=dict(tol=tol, sweep=res.settings.sweep, eval_sweeps=res.settings.eval_sweeps)))
    except BaseException as exc:  # noqa: BLE001
        queue.put(dict(ok=False, error=f"{type(exc).__name__}: {exc}", trace=traceback.format_exc()))


def _disable_mdpt_setup(mdp) -> dict:
    """Switches off pymdptoolbox's ``util.check`` and ``ValueIteration._boundIter`` (see the module docstring)."""
    mdp._util.check = lambda P, R: None
    mdp.ValueIteration._boundIter = lambda self, epsilon: None
    return dict(util_check="disabled (row sums must be within 10 ulp of 1; float32 kernels miss by ~1e-7)",
                value_iteration_boundIter="disabled (S*A dense column scans; max_iter kept as given)")


def solve_peer(name: str, folder, tol: float) -> dict:
    """Loads the model (not timed), runs peer ``name``; returns times, V, policy and its settings."""
    import numpy as np

    folder = Path(folder)
    meta = json.loads((folder / "meta.json").read_text())
    S, A, gamma = meta["S"], meta["A"], meta["gamma"]
    t_load = time.perf_counter()
    if name.startswith("qe"):
        import quantecon as qe  # noqa: F401  (numba start-up outside the timing)
        from quantecon.markov import DiscreteDP

        m = load_pairs(folder)
        R = -m["cost"]
        s_idx = np.repeat(np.arange(S), A)
        a_idx = np.tile(np.arange(A), S)
        load_s = time.perf_counter() - t_load
        eps = 2 * tol
        t0 = time.perf_counter()
        ddp = DiscreteDP(R, m["P"], gamma, s_idx, a_idx)
        setup_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        if name == "qe_vi":
            res = ddp.solve(method="value_iteration", epsilon=eps, max_iter=100_000)
            settings = dict(method="value_iteration", epsilon=eps, max_iter=100_000)
        else:
            res = ddp.solve(method="modified_policy_iteration", epsilon=eps, max_iter=100_000, k=20)
            settings = dict(method="modified_policy_iteration", epsilon=eps, max_iter=100_000, k=20)
        solve_s = time.perf_counter() - t0
        v, pi, iters = -np.asarray(res.v), np.asarray(res.sigma), int(res.num_iter)
        P_pairs, cost = m["P"], m["cost"]
    else:
        import mdptoolbox.mdp as mdp

        notes = _disable_mdpt_setup(mdp)
        Ps = load_per_action(folder, meta)
        cost = _fromfile(folder / "cost.bin", np.float64)
        R = -cost.reshape(S, A)
        load_s = time.perf_counter() - t_load
        t0 = time.perf_counter()
        if name == "mdpt_vi":
            solver = mdp.ValueIteration(Ps, R, gamma, epsilon=tol, max_iter=100_000)
            settings = dict(cls="ValueIteration", epsilon=tol, max_iter=100_000, **notes)
        else:
            solver = mdp.PolicyIterationModified(Ps, R, gamma, epsilon=tol, max_iter=10)
            settings = dict(cls="PolicyIterationModified", epsilon=tol, max_iter=10, **notes)
        setup_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        solver.run()
        solve_s = time.perf_counter() - t0
        v, pi, iters = -np.asarray(solver.V), np.asarray(solver.policy), int(solver.iter)
        del solver, Ps, R
        P_pairs, cost = None, cost
    return dict(load_s=load_s, setup_s=setup_s, solve_s=solve_s, wall_s=setup_s + solve_s, iterations=iters,
                settings=settings, v=v, pi=pi, P=P_pairs, cost=cost)


def compare(folder, v, pi, *, P=None, cost=None) -> dict:
    """Value and greedy-control agreement of ``(v, pi)`` with gpi_jax's solution in ``folder``."""
    import numpy as np

    folder = Path(folder)
    meta = json.loads((folder / "meta.json").read_text())
    S, A, gamma = meta["S"], meta["A"], meta["gamma"]
    v_gpi = _fromfile(folder / "v_gpi.bin", np.float64)
    pi_gpi = _fromfile(folder / "pi_gpi.bin", np.int32).astype(np.int64)
    if P is None:
        m = load_pairs(folder)
        P, cost = m["P"], m["cost"]
    q = (cost + gamma * (P @ v_gpi)).reshape(S, A)  # gpi_jax's Q in float64
    qmin = q.min(1)
    scale = np.maximum(1.0, np.abs(qmin))
    rows = np.arange(S)
    gap_peer = (q[rows, pi] - qmin) / scale
    gap_gpi = (q[rows, pi_gpi] - qmin) / scale
    same = pi == pi_gpi
    tie = ~same & (gap_peer <= TIE_RTOL)
    dv = np.abs(v - v_gpi)
    ref = {}
    if (folder / "v_ref.bin").exists():
        v_ref = _fromfile(folder / "v_ref.bin", np.float64)
        ref = dict(max_abs_err_vs_ref=float(np.abs(v - v_ref).max()))
    return dict(**ref, max_abs_v_diff=float(dv.max()),
                max_rel_v_diff=float((dv / np.maximum(1.0, np.abs(v_gpi))).max()),
                max_abs_v=float(np.abs(v_gpi).max()), mean_abs_v=float(np.abs(v_gpi).mean()),
                same_control_share=float(same.mean()), tie_share=float(tie.mean()),
                non_tie_differences=int((~same & ~tie).sum()),
                max_rel_gap_of_differences=float(gap_peer[~same].max()) if (~same).any() else 0.0,
                gpi_policy_rel_gap_max=float(gap_gpi.max()))


def ref_worker(folder: str, queue) -> None:
    """A float64 reference ``V*`` (QuantEcon modified policy iteration, eps 1e-9, not timed against anything)."""
    try:
        import numpy as np
        from quantecon.markov import DiscreteDP

        folder = Path(folder)
        m = load_pairs(folder)
        S, A = m["S"], m["A"]
        ddp = DiscreteDP(-m["cost"], m["P"], m["gamma"], np.repeat(np.arange(S), A), np.tile(np.arange(A), S))
        t0 = time.perf_counter()
        res = ddp.solve(method="modified_policy_iteration", epsilon=1e-9, max_iter=100_000, k=20)
        v_ref = -np.asarray(res.v)
        v_ref.tofile(folder / "v_ref.bin")
        v_gpi = _fromfile(folder / "v_gpi.bin", np.float64)
        queue.put(dict(ok=True, seconds=time.perf_counter() - t0, iterations=int(res.num_iter),
                       gpi_max_abs_err=float(np.abs(v_gpi - v_ref).max()),
                       gpi_max_rel_err=float((np.abs(v_gpi - v_ref) / np.maximum(1.0, np.abs(v_ref))).max())))
    except BaseException as exc:  # noqa: BLE001
        queue.put(dict(ok=False, error=f"{type(exc).__name__}: {exc}", trace=traceback.format_exc()))


def peer_worker(name: str, folder: str, tol: float, queue) -> None:
    try:
        out = solve_peer(name, folder, tol)
        peak = _peak_gib()
        cmp_ = compare(folder, out.pop("v"), out.pop("pi"), P=out.pop("P"), cost=out.pop("cost"))
        queue.put(dict(ok=True, peak_gib=peak, **out, **cmp_))
    except BaseException as exc:  # noqa: BLE001
        queue.put(dict(ok=False, error=f"{type(exc).__name__}: {exc}", trace=traceback.format_exc()))


def _wants_x64(args: tuple) -> bool:
    return any(isinstance(a, dict) and a.get("dtype") == "float64" for a in args)


def _x64_target(target, *args) -> None:
    """Spawned-process entry: x64 on for the whole (fresh) process, then the worker."""
    import jax

    jax.config.update("jax_enable_x64", True)
    target(*args)


def _run(target, args: tuple, isolate: bool, timeout: float | None = None) -> dict:
    """Runs ``target(*args, queue)`` in a fresh spawned process (or in this one).

    The last positional argument may be the worker's config dict; with ``dtype == "float64"`` the
    worker runs under JAX's x64 mode (in this process only for its duration).
    """
    if not isolate:
        import queue as queue_mod

        import jax

        q = queue_mod.Queue()
        with jax.enable_x64(_wants_x64(args)):
            target(*args, q)
        out = q.get()
        out.pop("peak_gib", None)
        return out
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    x64 = _wants_x64(args)
    proc = ctx.Process(target=_x64_target if x64 else target, args=(target, *args, q) if x64 else (*args, q))
    proc.start()
    try:
        out = q.get(timeout=timeout)
    except Exception:  # noqa: BLE001 - queue.Empty on timeout
        proc.kill()
        out = dict(ok=False, error=f"no result within {timeout:.0f} s (killed)")
    proc.join()
    if proc.exitcode not in (0, None) and out.get("ok"):
        out["exitcode"] = proc.exitcode
    return out


# --------------------------------------------------------------------------- #
# Driver
# --------------------------------------------------------------------------- #

def run_benchmark(sizes, *, nv: int = 11, nw: int = 21, extent=(1.5, 1.5), tol: float = 5e-4, dtype: str = "float64",
                  solvers=PEERS, isolate: bool = True, time_limit: float = 600.0, mem_limit_gib: float = 12.0,
                  verify_pairs: int = 3_000_000, reference: bool = True, workdir=None, log=print) -> dict:
    """Runs gpi_jax and the peers on ``n x n x n`` error grids for each ``n`` in ``sizes``; returns rows."""
    rows, stopped = [], {}
    last: dict[str, dict] = {}
    base = Path(workdir or tempfile.gettempdir())
    for n in sizes:
        cfg = dict(n=n, nv=nv, nw=nw, extent=list(extent), tol=tol, verify_pairs=verify_pairs, dtype=dtype)
        folder = Path(tempfile.mkdtemp(prefix=f"peers_n{n}_", dir=base))
        try:
            S, A = 100 * n**3, nv * nw
            # Which peers still run at this size (extrapolated from their last grid).
            todo = []
            for name in solvers:
                if name in stopped:
                    continue
                prev = last.get(name)
                if prev is not None:
                    ratio = (S / prev["states"]) ** GROWTH[name] * (A / prev["controls"])
                    t_pred = prev["wall_s"] * ratio
                    m_pred = RUNTIME_GIB + max(0.0, (prev.get("peak_gib") or 0.0) - RUNTIME_GIB) * ratio
                    if t_pred > time_limit or (isolate and m_pred > mem_limit_gib):
                        stopped[name] = dict(at_n=n, predicted_s=t_pred, predicted_gib=m_pred)
                        log(f"n={n}: {name} stops (predicted {t_pred:.0f} s, {m_pred:.1f} GiB)")
                        continue
                todo.append(name)
            if not todo:
                log(f"n={n}: no peer left")
                break
            b = _run(build_worker, (cfg, str(folder)), isolate)
            if not b.get("ok"):
                raise RuntimeError(f"export failed at n={n}: {b.get('error')}\n{b.get('trace', '')}")
            log(f"n={n}: {S:,} states x {A} controls, nnz {b['nnz']:,} ({b['csr_gib']:.2f} GiB), "
                f"export {b['build_s']:.1f} s, verified={b['verified_against_to_csr']}")
            g = _run(gpi_worker, (cfg, str(folder)), isolate)
            if not g.get("ok"):
                raise RuntimeError(f"gpi_jax failed at n={n}: {g.get('error')}\n{g.get('trace', '')}")
            # Two more fresh processes with a persistent compile cache: the first fills it (cold,
            # cache empty), the second reads it (cold, cache warm: what a second CLI run costs).
            with tempfile.TemporaryDirectory() as cache:
                empty = _run(gpi_worker, (dict(cfg, compile_cache=str(Path(cache) / "xla")), str(folder)), isolate)
                cached = _run(gpi_worker, (dict(cfg, compile_cache=str(Path(cache) / "xla")), str(folder)), isolate)
            for key, r in (("cache_empty", empty), ("cache_warm", cached)):
                if r.get("ok"):
                    g[f"{key}_wall_s"], g[f"{key}_compile_s"] = r["wall_s"], r["compile_s"]
                    log(f"  gpi_jax in a fresh process, compile cache {key.split('_')[1]}: {r['wall_s']:.2f} s "
                        f"(compile {r['compile_s']:.2f})")
            log(f"  gpi_jax ({g['dtype']}): {g['wall_s']:.2f} s cold (compile {g['compile_s']:.2f}, passes "
                f"{g['passes_s']:.2f}), {g['warm_wall_s']:.2f} s warm, "
                f"{g['iterations']} passes, peak {g.get('peak_gib') or float('nan'):.2f} GiB")
            row = dict(n=n, states=S, controls=A, pairs=S * A, export=b, gpi_jax=g, peers={})
            if reference:
                ref = _run(ref_worker, (str(folder),), isolate, timeout=max(60.0, 3 * time_limit))
                ref.pop("peak_gib", None)
                row["reference"] = ref
                if ref.get("ok"):
                    log(f"  reference V* (float64, QE MPI eps 1e-9, {ref['seconds']:.1f} s): gpi_jax max|V - V*| "
                        f"{ref['gpi_max_abs_err']:.2e} (rel {ref['gpi_max_rel_err']:.1e})")
                else:
                    log(f"  reference FAILED: {ref.get('error')}")
            for name in todo:
                r = _run(peer_worker, (name, str(folder), tol), isolate, timeout=max(60.0, 3 * time_limit))
                r.pop("trace", None) if r.get("ok") else None
                row["peers"][name] = r
                if r.get("ok"):
                    r["ratio_to_gpi"] = r["wall_s"] / g["wall_s"]
                    r["ratio_to_gpi_passes"] = r["wall_s"] / max(g["passes_s"], 1e-9)
                    r["ratio_to_gpi_warm"] = r["wall_s"] / max(g["warm_wall_s"], 1e-9)
                    for key in ("cache_empty", "cache_warm"):
                        if f"{key}_wall_s" in g:
                            r[f"ratio_to_gpi_{key}"] = r["wall_s"] / max(g[f"{key}_wall_s"], 1e-9)
                    last[name] = dict(states=S, controls=A, wall_s=r["wall_s"], peak_gib=r.get("peak_gib"))
                    log(f"  {name}: {r['wall_s']:.2f} s (setup {r['setup_s']:.2f}), {r['iterations']} it, "
                        f"x{r['ratio_to_gpi']:.1f} gpi_jax (x{r['ratio_to_gpi_warm']:.1f} warm, "
                        f"x{r.get('ratio_to_gpi_cache_empty', math.nan):.1f} fresh process with an empty cache, "
                        f"x{r.get('ratio_to_gpi_cache_warm', math.nan):.1f} with a warm one), "
                        f"max|dV| {r['max_abs_v_diff']:.2e} "
                        f"(rel {r['max_rel_v_diff']:.1e}), vs V* {r.get('max_abs_err_vs_ref', math.nan):.1e}, "
                        f"same control {100 * r['same_control_share']:.3f}% "
                        f"+ ties {100 * r['tie_share']:.3f}%, non-tie diffs {r['non_tie_differences']}, "
                        f"peak {r.get('peak_gib') or float('nan'):.2f} GiB")
                else:
                    stopped[name] = dict(at_n=n, error=r.get("error"))
                    log(f"  {name}: FAILED {r.get('error')}\n{r.get('trace', '')}")
            rows.append(row)
        finally:
            shutil.rmtree(folder, ignore_errors=True)
    return dict(rows=rows, stopped=stopped)


def plot(result: dict, path: Path, title: str = "") -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = result["rows"]
    fig, axes = plt.subplots(1, 2, figsize=(13, 6.2))
    series = {"gpi_jax": [(r["states"], r["gpi_jax"]["wall_s"], r["gpi_jax"].get("peak_gib")) for r in rows]}
    for name in PEERS:
        pts = [(r["states"], r["peers"][name]["wall_s"], r["peers"][name].get("peak_gib"))
               for r in rows if r["peers"].get(name, {}).get("ok")]
        if pts:
            series[name] = pts
    for name, pts in series.items():
        s, t, m = zip(*pts, strict=True)
        style = dict(lw=2.5, color="k") if name == "gpi_jax" else {}
        axes[0].loglog(s, t, "o-", label=LABELS[name] + (" cold" if name == "gpi_jax" else ""), **style)
        if all(x is not None for x in m):
            axes[1].loglog(s, m, "o-", label=LABELS[name], **style)
    warm = [(r["states"], r["gpi_jax"]["warm_wall_s"]) for r in rows if "warm_wall_s" in r["gpi_jax"]]
    if warm:
        axes[0].loglog(*zip(*warm, strict=True), "o--", color="k", lw=1.5,
                       label=LABELS["gpi_jax"] + " warm (compiled code reused)")
    for key, marker, text in (("cache_empty_wall_s", "s", "fresh process, compile cache empty"),
                              ("cache_warm_wall_s", "^", "fresh process, compile cache warm")):
        pts = [(r["states"], r["gpi_jax"][key]) for r in rows if key in r["gpi_jax"]]
        if pts:
            axes[0].loglog(*zip(*pts, strict=True), marker + ":", color="0.4", label=f"{LABELS['gpi_jax']} {text}")
    axes[0].set_ylabel("wall time [s] (model given; gpi_jax cold = incl. compile)")
    axes[1].set_ylabel("peak resident memory [GiB]")
    for ax in axes:
        ax.set_xlabel("states (100 n^3)")
        ax.grid(True, which="both", alpha=0.3)
    # One legend for both panels (the same colours), below them, where it covers no data.
    fig.suptitle(title)
    fig.tight_layout(rect=(0, 0.2, 1, 1))
    fig.legend(*axes[0].get_legend_handles_labels(), loc="lower center", ncol=2, fontsize=8, frameon=False)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def print_table(result: dict, file=sys.stdout) -> None:
    head = (f"{'n':>3} {'states':>9} {'solver':>9} {'wall s':>9} {'x cold':>7} {'x warm':>7} {'iters':>6} "
            f"{'max|dV|':>9} {'rel dV':>8} {'|V-V*|':>8} {'same %':>8} {'ties %':>7} {'other':>6} {'peak GiB':>8}")
    print(head, file=file)
    blank = f"{'':>9} {'':>8} "
    for r in result["rows"]:
        g = r["gpi_jax"]
        g_err = r.get("reference", {}).get("gpi_max_abs_err", math.nan)
        tail = f"{g_err:8.1e} {'':>8} {'':>7} {'':>6} {g.get('peak_gib') or math.nan:8.2f}"
        print(f"{r['n']:>3} {r['states']:>9,} {'gpi cold':>9} {g['wall_s']:9.2f} {1:7.1f} {'':>7} "
              f"{g['iterations']:>6} {blank}{tail}", file=file)
        print(f"{'':>3} {'':>9} {'gpi warm':>9} {g.get('warm_wall_s', math.nan):9.2f} {'':>7} {1:7.1f} "
              f"{g['iterations']:>6}", file=file)
        for name, p in r["peers"].items():
            if not p.get("ok"):
                print(f"{'':>3} {'':>9} {name:>9} FAILED: {p.get('error')}", file=file)
                continue
            print(f"{'':>3} {'':>9} {name:>9} {p['wall_s']:9.2f} {p['ratio_to_gpi']:7.1f} "
                  f"{p.get('ratio_to_gpi_warm', math.nan):7.1f} {p['iterations']:>6} "
                  f"{p['max_abs_v_diff']:9.2e} {p['max_rel_v_diff']:8.1e} {p.get('max_abs_err_vs_ref', math.nan):8.1e} "
                  f"{100 * p['same_control_share']:8.3f} "
                  f"{100 * p['tie_share']:7.3f} {p['non_tie_differences']:>6} {p.get('peak_gib') or math.nan:8.2f}",
                  file=file)
    for name, why in result.get("stopped", {}).items():
        print(f"{name} stopped at n={why['at_n']}: {why}", file=file)


QUICK = dict(sizes=(3, 4), nv=5, nw=7)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", type=int, nargs="*", default=[5, 7, 9, 11, 13], help="n: grids n x n x n, 100 steps")
    ap.add_argument("--nv", type=int, default=11)
    ap.add_argument("--nw", type=int, default=21)
    ap.add_argument("--extent", type=float, default=1.5)
    ap.add_argument("--tol", type=float, default=5e-4,
                    help="target ||V - V*||_inf for every solver [cost units]; two solvers then differ by <= 2 tol")
    ap.add_argument("--dtype", choices=("float32", "float64"), default="float64",
                    help="gpi_jax's working precision and the exported kernel's (the peers compute in float64)")
    ap.add_argument("--solvers", default=",".join(PEERS), help=f"comma-separated peers from {','.join(PEERS)}")
    ap.add_argument("--time-limit", type=float, default=600.0, help="stop a peer whose next grid would take longer [s]")
    ap.add_argument("--mem-limit-gib", type=float, default=12.0, help="stop a peer whose next grid would need more")
    ap.add_argument("--verify-pairs", type=int, default=3_000_000,
                    help="check the blockwise export against gpi_jax.to_csr up to this many pairs")
    ap.add_argument("--no-reference", action="store_true", help="skip the float64 reference V* (tight QE MPI)")
    ap.add_argument("--quick", action="store_true", help=f"tiny run for the tests: {QUICK}")
    ap.add_argument("--out", type=Path, default=HERE / "out")
    args = ap.parse_args(argv)
    solvers = tuple(s.strip() for s in args.solvers.split(",") if s.strip())
    bad = [s for s in solvers if s not in PEERS]
    if bad:
        ap.error(f"unknown solver(s) {bad}; choose from {PEERS}")
    kw = dict(sizes=args.sizes, nv=args.nv, nw=args.nw)
    if args.quick:
        kw = dict(QUICK)
    t0 = time.perf_counter()
    result = run_benchmark(kw["sizes"], nv=kw["nv"], nw=kw["nw"], extent=(args.extent, args.extent), tol=args.tol,
                           dtype=args.dtype, solvers=solvers, time_limit=args.time_limit,
                           mem_limit_gib=args.mem_limit_gib, verify_pairs=args.verify_pairs,
                           reference=not args.no_reference)
    import numpy as np
    import scipy

    versions = dict(numpy=np.__version__, scipy=scipy.__version__)
    for mod in ("jax", "quantecon", "numba"):
        try:
            versions[mod] = __import__(mod).__version__
        except Exception:  # noqa: BLE001 - metadata only
            pass
    result["meta"] = dict(command="python benchmarks/peers.py " + " ".join(argv if argv is not None else sys.argv[1:]),
                          machine=platform.platform(), processor=platform.processor(), cpus=os.cpu_count(),
                          python=sys.version.split()[0], versions=versions, tol=args.tol, tie_rtol=TIE_RTOL,
                          time=time.strftime("%Y-%m-%d %H:%M:%S"), total_s=time.perf_counter() - t0,
                          labels=LABELS)
    args.out.mkdir(parents=True, exist_ok=True)
    stem = "peers_quick" if args.quick else "peers"
    (args.out / f"{stem}.json").write_text(json.dumps(result, indent=1, default=float))
    plot(result, args.out / f"{stem}.png",
         title=f"same MDP, tol {args.tol:g}: gpi_jax vs QuantEcon / pymdptoolbox ({os.cpu_count()} CPUs)")
    print_table(result)
    print(f"wrote {args.out / (stem + '.json')} and {args.out / (stem + '.png')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
