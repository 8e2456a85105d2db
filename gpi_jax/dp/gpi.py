r"""The one generalized-policy-iteration loop, for every problem: the backup is a value.

Every problem kind (the tracking error grid, a :class:`~gpi_jax.dp.grid_mdp.GridMDP`, an explicit
``(R, Q)``) gives this loop a backup (:mod:`gpi_jax.dp.backup`): its operators ``T`` and ``T_pi``
step by step, over a value table ``V [T, *S]`` whose step ``k`` reads only step ``k + 1`` (mod ``T``).

One *iteration* is an improvement pass, then (unless it stopped) ``eval_sweeps`` evaluation sweeps
of the greedy policy (0: value iteration), or evaluations until a sweep changes the value by at most
``tol (1 - gamma)`` (``policy_iteration``: Howard's, evaluated iteratively on the device).

Sweep order. A *backward* (Gauss-Seidel) pass computes ``k = T-1, ..., 0``, each from the value just
computed: after it ``V_k = T_k V_{k+1}`` holds exactly for every ``k`` but the seam ``T-1``, and one
pass composes ``T`` backups, contracting the error by ``gamma^T``. A *synchronous* (Jacobi) pass
computes every ``V_k = T_k V_{k+1}`` from the value it started from and contracts by ``gamma``.
Backward is the default of a time-periodic problem, synchronous of a stationary one (``T = 1``,
where a backward pass would only add the seam's extra backup).

Stopping rule. The residual is the exact sup-norm Bellman residual ``r = ||T V - V||_inf``:

* backward: ``r = ||T_j V_{j+1} - V_j||_inf`` at the seam ``j`` (one extra step backup; every other
  step is consistent), and ``||V - V*||_inf <= r / (1 - gamma^T)``. A value-iteration pass after the
  first may end early: at every ``chunk``-th step ``j + 1`` it looks at the change it made there,
  ``lo..hi``. If ``gamma max(|lo|, |hi|) <= tol`` the seam is at ``j`` with a residual of at most
  ``tol``; if the change is nearly uniform (``gamma (hi - lo) / 2 <= tol``), then since
  ``T_k (V + c) = T_k V + gamma c`` for a constant ``c``, adding ``s gamma^((j - k) mod T)`` to every
  step ``k``, ``s = gamma (lo + hi) / 2 / (1 - gamma^T)``, keeps every step but ``j`` consistent and
  leaves at most ``tol`` at ``j``. The change becomes uniform once the chain has mixed, long before it
  becomes small. The seam's residual is then computed exactly, as after any pass;
* synchronous: ``r = ||T V - V||_inf`` for the value the pass started from, which is the one
  returned, and ``||V - V*||_inf <= r / (1 - gamma)``.

The loop stops at the first iteration with ``r <= tol`` or after exactly ``max_iter`` iterations; the
returned ``V`` is the one its residual was measured at and the policy is greedy with respect to it.
The bound is honest in the dtype the solve ran in: each computed backup may differ from the exact one
by ``delta = (terms + 2) eps (max|V| + 2 (lambda + gamma max|V|))`` (``terms`` products summed, ``eps``
the dtype's machine epsilon), so the error bound is ``r / (1 - gamma^T) + delta / (1 - gamma)``
(backward; ``(r + delta) / (1 - gamma)`` synchronous): it never reads 0 while the value is off.
A non-finite residual raises :class:`FloatingPointError` naming the iteration, with nothing returned.

The whole loop runs on the device (a ``lax.while_loop``), compiled once per backup and settings
(JAX's cache), for at most :data:`~gpi_jax.dp.loop.HISTORY` iterations a call: the device keeps that
many residuals and the host collects them. With a progress bar or a checkpoint it runs in blocks of
iterations, each block about ``block_seconds`` long, between which the bar moves and the checkpoint
is written.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
import warnings
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from gpi_jax.dp.checkpoint import check_checkpoint_args
from gpi_jax.dp.loop import Config, LoopState, config, error_bound, runner, start_state
from gpi_jax.dp.settings import SolverSettings, or_default

__all__ = ["SolveResult", "solve"]


@dataclasses.dataclass(frozen=True)
class SolveResult:
    """What a solve returns, for every problem kind.

    Attributes:
        value: ``[T, *S]`` value per step and state (``S`` the backup's state shape).
        policy_index: ``[T, *S]`` int32, greedy control index (first minimiser).
        converged: whether ``residual <= tol``.
        residual: exact sup-norm Bellman residual of the returned value.
        error_bound: a bound on ``||value - V*||_inf`` (the rounding of the dtype included).
        iterations: improvement passes run.
        residual_history: the residual of each iteration.
        method: ``"value_iteration"``, ``"gpi(m=N)"`` or ``"policy_iteration"``.
        sweep: ``"backward"`` or ``"synchronous"``.
        stopping: the stopping rule's name (``"residual"`` or ``"span"``, :class:`~gpi_jax.dp.settings.StoppingRule`).
        backup: the backup's name (``"tracking"``, ``"grid/stored"``, ``"grid/matrix-free"``, ``"explicit"``).
        improvement_steps: step backups done by improvement passes (``T`` per full pass, fewer for a
            pass that ended early), the seam checks not counted.
        evaluation_sweeps: evaluation sweeps run in total.
        shifted_passes: backward passes that ended early by a constant shift (module docstring).
        compile_seconds: wall time compiling (near 0 when this process compiled the same loop before).
        solve_seconds: wall time of the compiled loop.
        cpu_seconds: CPU time of the process (all threads) over the same loop.
        settings: the settings used, every ``None`` filled in.
        record: what the backup says of the problem (:meth:`gpi_jax.dp.backup.Backup.record`).
        build_seconds: wall time building the model before the loop (0 for a prepared one) [s].
    """

    value: np.ndarray  # [T, *S]
    policy_index: np.ndarray  # [T, *S] int32
    converged: bool
    residual: float
    error_bound: float
    iterations: int
    residual_history: tuple[float, ...]
    method: str
    sweep: str
    stopping: str
    backup: str
    improvement_steps: int
    evaluation_sweeps: int
    shifted_passes: int
    compile_seconds: float
    solve_seconds: float
    cpu_seconds: float
    settings: SolverSettings
    record: dict[str, Any]
    build_seconds: float = 0.0


def _host(x) -> np.ndarray:
    """A device array on the host; under ``jax.distributed`` a replicated array's local copy."""
    if isinstance(x, np.ndarray):
        return x
    return np.asarray(x if x.is_fully_addressable else x.addressable_data(0))


def _identity(record: dict, settings: SolverSettings, cfg: Config, extra: dict | None) -> dict[str, Any]:
    """What a checkpoint of this solve must match: the problem's record, the caller's fields and the
    settings that change the result (not ``tol`` or ``max_iter``: a resumed solve may change them)."""
    return {**record, **(extra or {}), "method": settings.method, "sweep": settings.sweep,
            "stopping": settings.stopping.name,
            "eval_sweeps": cfg.eval_sweeps, "chunk": cfg.chunk}


def solve(backup, data, settings: SolverSettings | None = None, *, progress: bool = False, checkpoint=None,
          checkpoint_every: float = 600.0, resume: bool = False, identity: dict | None = None,
          block_seconds: float = 0.5) -> SolveResult:
    """Solves the problem ``backup`` describes (its arrays ``data``) by the one loop (module docstring).

    Args:
        settings: ``None`` fields take the backup's defaults (:meth:`SolverSettings.resolved`).
        progress: a progress bar on stderr (iterations, residual), moved between blocks.
        checkpoint: a file the loop state is written to (atomically, :mod:`gpi_jax.dp.checkpoint`)
            after the first iteration, then between blocks once ``checkpoint_every`` seconds have
            passed since the last write, and when the solve ends unconverged (a later solve with a
            larger ``max_iter`` resumes there).
        resume: continue from ``checkpoint`` (checked against this solve first); the result is the
            one an uninterrupted solve gives, bit for bit.
        identity: fields the checkpoint must also match (the solve CLI passes the problem's).
        block_seconds: with a bar or a checkpoint, the loop runs in blocks of iterations of about
            this wall time (doubling from one iteration).

    Raises:
        FloatingPointError: the residual became non-finite (the value overflowed the dtype, or a
            user function returned NaN); nothing is returned, so nothing is written.
        gpi_jax.dp.checkpoint.CheckpointError: ``resume`` from a checkpoint of another solve.
    """
    from tqdm.auto import tqdm

    checkpoint_every = check_checkpoint_args(checkpoint, checkpoint_every)
    settings = or_default(settings).resolved(backup.defaults, backup.steps)
    cfg = config(backup, settings)
    if resume and checkpoint is None:
        raise ValueError("resume=True needs the checkpoint path")
    record = backup.record()  # a grid MDP's evaluates its functions on sample nodes: once per solve
    ident = _identity(record, settings, cfg, identity)
    st, hist = _resumed(checkpoint, ident, backup, cfg) if resume else (start_state(backup, cfg.max_iter), [])
    st = backup.place(st)
    t0 = time.perf_counter()
    run = _executable(runner(tuple(getattr(backup, "compiler_options", ()))), cfg, st, data)
    t1, c1 = time.perf_counter(), time.process_time()
    blocks = progress or checkpoint is not None
    with tqdm(total=cfg.max_iter, initial=int(st.iteration), unit="it", desc=f"{settings.method}, {backup.name}",
              disable=not progress, dynamic_ncols=True, leave=False) as bar:
        st = _run_blocks(run, cfg, st, hist, data, bar, blocks, block_seconds, checkpoint, checkpoint_every, ident)
    t2, c2 = time.perf_counter(), time.process_time()
    return _result(backup, record, cfg, settings, st, hist, t1 - t0, t2 - t1, c2 - c1)


def _executable(run, cfg: Config, st: LoopState, data):
    """The compiled loop ``run`` for ``cfg`` and the arrays' shapes, dtypes and placements: compiled on the
    first solve of them, then kept (a second solve skips tracing and lowering as well as compiling)."""
    leaves, treedef = jax.tree_util.tree_flatten((st, np.int32(0), data, cfg.tolerances()))
    sig = tuple(jax.ShapeDtypeStruct(np.shape(a), a.dtype, sharding=a.sharding if getattr(a, "committed", False)
                                     else None) for a in leaves)  # an uncommitted array goes where jit puts it
    return _compiled(run, cfg, sig, treedef)


@functools.lru_cache(maxsize=64)
def _compiled(run, cfg: Config, sig: tuple, treedef):
    return run.lower(cfg, *jax.tree_util.tree_unflatten(treedef, sig)).compile()


def _run_blocks(run, cfg: Config, st: LoopState, hist: list, data, bar, blocks: bool, block_seconds: float,
                checkpoint, every: float, ident: dict) -> LoopState:
    """Runs the compiled loop to the end, appending each iteration's residual to ``hist``: in calls of at
    most the device's history length, or in blocks that grow to ``block_seconds``."""
    n, last_save, ring = 1, None, st.history.shape[0]
    while True:
        it = int(st.iteration)
        stop = min(it + n if blocks else cfg.max_iter, it + ring, cfg.max_iter)
        t = time.perf_counter()
        st = jax.block_until_ready(run(st, np.int32(stop), data, cfg.tolerances()))
        n = n * 2 if time.perf_counter() - t < block_seconds / 2 else n
        done_it = int(st.iteration)
        last = _host(st.history)
        hist.extend(float(last[i % ring]) for i in range(it, done_it))
        r = hist[-1] if hist else math.inf
        if not math.isfinite(r):
            raise FloatingPointError(f"the residual became {r} in iteration {done_it}: the value is not finite "
                                     f"(costs overflow {np.dtype(cfg.backup.dtype).name}, or a user function "
                                     "returned NaN or inf); nothing was written")
        bar.update(done_it - it)
        bar.set_postfix_str(f"{cfg.rule.name} {r:.3g} (tol {cfg.tol:g})")
        finished = r <= cfg.tol or done_it >= cfg.max_iter
        due = last_save is None or time.perf_counter() - last_save >= every
        if checkpoint is not None and jax.process_index() == 0 and (r > cfg.tol if finished else due):
            _save(checkpoint, st, hist, ident)
            last_save = time.perf_counter()
        if finished:
            return st


def _save(path, st: LoopState, hist: list, ident: dict) -> None:
    from gpi_jax.dp.checkpoint import save_checkpoint

    it = int(st.iteration)
    counters = {"iteration": it, "history": list(hist),
                "ended_early": bool(st.ended_early), "steps": int(st.steps), "sweeps": int(st.sweeps),
                "shifted": int(st.shifted)}
    save_checkpoint(path, {"value": _host(st.value), "policy": _host(st.policy)}, counters, ident)


def _resumed(path, ident: dict, backup, cfg: Config) -> tuple[LoopState, list]:
    """The state a checkpoint holds, checked, and its residual history; its residual is not trusted (the
    next iteration recomputes it)."""
    from gpi_jax.dp.checkpoint import CheckpointError, load_checkpoint

    shape = (backup.steps, *backup.state_shape)
    tables = {"value": (shape, np.dtype(backup.dtype), True), "policy": (shape, np.int32, True)}
    arrays, c = load_checkpoint(path, ident, tables, backup.n_controls)
    it = c["iteration"]
    if it != len(c["history"]) or it < 1:
        raise CheckpointError(f"checkpoint {str(path)!r}: iteration {it} disagrees with its "
                              f"{len(c['history'])} residuals")
    if it >= cfg.max_iter:
        raise ValueError(f"checkpoint {str(path)!r} has run {it} iterations already; give max_iter > {it} "
                         "to continue it")
    st = start_state(backup, cfg.max_iter)  # its residual, inf, is recomputed by the next iteration
    ring = np.zeros(st.history.shape, np.dtype(backup.dtype))
    for i in range(max(0, it - len(ring)), it):
        ring[i % len(ring)] = c["history"][i]
    st = st._replace(value=jnp.asarray(arrays["value"]), policy=jnp.asarray(arrays["policy"]),
                     iteration=jnp.int32(it), history=jnp.asarray(ring), ended_early=jnp.bool_(c["ended_early"]),
                     steps=jnp.int32(c["steps"]), sweeps=jnp.int32(c["sweeps"]), shifted=jnp.int32(c["shifted"]))
    return st, [float(h) for h in c["history"]]


def _result(backup, record: dict, cfg: Config, settings: SolverSettings, st: LoopState, hist: list,
            compile_s: float, solve_s: float, cpu_s: float) -> SolveResult:
    it = int(st.iteration)
    history = tuple(hist)
    residual = history[-1] if history else math.inf
    value = _host(st.value)
    bound = error_bound(residual, gamma=backup.gamma, steps=backup.steps, backward=cfg.backward,
                        terms=backup.terms, dtype=value.dtype, scale=float(np.abs(value).max(initial=0.0)),
                        collision_cost=backup.collision_cost, rule=cfg.rule)
    _warn_loose(residual <= cfg.tol, float(bound), value, cfg.tol)
    return SolveResult(value=value, policy_index=_host(st.policy), converged=residual <= cfg.tol,
                       residual=residual, error_bound=float(bound), iterations=it, residual_history=history,
                       method=settings.method, sweep=settings.sweep, stopping=settings.stopping.name,
                       backup=backup.name,
                       improvement_steps=int(st.steps), evaluation_sweeps=int(st.sweeps),
                       shifted_passes=int(st.shifted),
                       compile_seconds=compile_s, solve_seconds=solve_s, cpu_seconds=cpu_s, settings=settings,
                       record=record)


def _warn_loose(converged: bool, bound: float, value: np.ndarray, tol: float) -> None:
    """Warns when a converged solve's error bound exceeds a tenth of the value's range (``gamma`` near 1)."""
    spread = float(value.max() - value.min()) if value.size else 0.0
    if converged and spread > 0 and bound > 0.1 * spread:
        warnings.warn(f"converged at tol={tol:g}, but the error bound {bound:.3g} is more than a tenth of the "
                      f"value's range {spread:.3g}: lower tol (the bound scales with tol / (1 - gamma)), or solve "
                      "in float64 if the bound is rounding", RuntimeWarning, stacklevel=5)
