r"""Generalized policy iteration over the periodic error grid.

One *improvement pass* applies the Bellman optimality operator :math:`T` to
every step ``k``; one *evaluation sweep* applies :math:`T_\pi` for the current
greedy policy. GPI alternates one improvement pass with ``eval_sweeps``
evaluation sweeps; ``eval_sweeps=0`` is value iteration.

Sweep order. Step ``k`` reads only :math:`V_{k+1}` and ``k`` only moves
forward (mod ``T``), so a *backward* (Gauss-Seidel) sweep ``k = T-1, ..., 0``
uses the value it has just computed: after one pass
:math:`V_k = T_k V_{k+1}` holds exactly for every ``k < T-1``, and one pass
composes ``T`` backups, contracting the error by :math:`\gamma^T` instead of
:math:`\gamma`. A *synchronous* (Jacobi) sweep computes every
:math:`V_k = T_k V^{\mathrm{old}}_{k+1}` and contracts by :math:`\gamma` per
pass. ``benchmarks/grid_sizes.py`` measures both; backward is the default.

Stopping rule. The residual is the sup-norm Bellman residual
:math:`r = \|T V - V\|_\infty`, computed exactly:

* backward sweeps: after an improvement pass only one step (the *seam*,
  ``T-1`` after a full pass) can be inconsistent, so
  :math:`r = \|T_j V_{j+1} - V_j\|_\infty` at the seam ``j`` (one extra step
  backup); the returned ``V`` satisfies
  :math:`\|V - V^*\|_\infty \le r / (1 - \gamma^T)`. In value iteration a
  pass after the first stops early once the change it makes at some step
  ``j + 1`` is at most ``tol / gamma``: redoing ``k = T-1 .. j+1`` moved the seam
  to ``j``, where the residual is then at most ``tol``; the steps below ``j``
  would change by less still, so the pass ends there. It also ends once that
  change is nearly the same at every state (spread at most ``2 tol / gamma``):
  :math:`T_k(V + c) = T_k V + \gamma c` for a constant ``c``, so adding to every
  step ``k`` the constant ``s \gamma^{(j - k) \bmod T}`` keeps every step but ``j``
  consistent, and the right ``s`` leaves at most ``tol`` at ``j`` (``_end_pass_early``).
  The change becomes uniform once the chain has mixed, long before it becomes small;
* synchronous sweeps: :math:`r = \|T V - V\|_\infty` for the value ``V``
  the pass started from, which is the one returned, and
  :math:`\|V - V^*\|_\infty \le r / (1 - \gamma)`.

The solver stops at the first improvement pass with ``r <= tol`` (default
``1e-3``, in cost units) or after exactly ``max_iter`` improvement passes, and
the returned policy is greedy with respect to the returned value. The solver
computes in the model's dtype (see :func:`gpi_jax.build_model`): in float32 a
``tol`` below about ``1e-6`` times the largest value cannot be reached, and the
values carry rounding of about that size; float64 removes both limits.
"""

from __future__ import annotations

import dataclasses
import math
import os
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import NamedSharding, PartitionSpec

from gpi_jax.dp.checkpoint import load_checkpoint, model_fingerprint, save_checkpoint
from gpi_jax.dp.settings import SolverSettings, step_name
from gpi_jax.dp.sharding import default_heading_batch, heading_mesh
from gpi_jax.dp.sweeps import Programs, chunk_length, compile_programs
from gpi_jax.dp.transitions import TransitionModel

__all__ = ["SolveResult", "SolverSettings", "solve_model"]

@dataclasses.dataclass(frozen=True)
class SolveResult:
    """What a solve returns.

    Attributes:
        value: ``[T, X, Y, H]`` in the model's dtype, V(k, ex, ey, eth).
        policy: ``[T, X, Y, H]`` int32, greedy control index into ``Grid.controls``.
        converged: whether ``residual <= tol``.
        residual: sup-norm Bellman residual of the last improvement pass.
        residual_history: residual after each improvement pass.
        error_bound: bound on ``||V - V*||_inf`` implied by ``residual``.
        passes: improvement passes run (the last one may stop early, see the module docstring).
        improvement_steps: step backups done by improvement passes (``T`` per full pass).
        eval_sweeps: evaluation sweeps run in total.
        compile_seconds: time spent compiling (near 0 when this process compiled the same shapes before).
        pass_seconds: wall time of each improvement pass (compile excluded).
        pass_cpu_seconds: CPU time of the process (all threads) over the same passes; divided by
            ``sum(pass_seconds)`` it says how many cores the passes kept busy.
        wall_seconds: total solver wall time, compile included.
        settings: the settings used.
        improve: the improvement step used (:func:`gpi_jax.dp.settings.step_name`).
        model: the transition model's parameters (:meth:`gpi_jax.dp.transitions.TransitionModel.attrs`),
            which :func:`gpi_jax.io.tables.save_table` records.
    """

    value: np.ndarray  # [T, X, Y, H]
    policy: np.ndarray  # [T, X, Y, H]
    converged: bool
    residual: float
    residual_history: tuple[float, ...]
    error_bound: float
    passes: int
    improvement_steps: int
    eval_sweeps: int
    compile_seconds: float
    pass_seconds: tuple[float, ...]
    pass_cpu_seconds: float
    wall_seconds: float
    settings: SolverSettings
    improve: str
    model: dict[str, Any]


def _host(x) -> np.ndarray:
    """A device array on the host; under ``jax.distributed`` a replicated array's local copy."""
    if isinstance(x, np.ndarray):
        return x
    return np.asarray(x if x.is_fully_addressable else x.addressable_data(0))


def _replicated(tree, mesh):
    """``tree`` placed whole on every device of ``mesh`` (as every process must for a global mesh)."""
    return tree if mesh is None else jax.device_put(tree, NamedSharding(mesh, PartitionSpec()))


@dataclasses.dataclass
class _State:
    """The mutable state of one solve (what a checkpoint holds)."""

    value: jax.Array  # [T, X, Y, H]
    policy: jax.Array  # [T, X, Y, H] int32
    src: jax.Array | None  # [T, X, Y, H]: the value a synchronous pass reads
    it: int = 0  # improvement pass under way (0-based)
    block: int = 0  # next block of steps of that pass
    delta: float = 0.0  # synchronous pass: largest change so far
    history: list = dataclasses.field(default_factory=list)
    pass_seconds: list = dataclasses.field(default_factory=list)
    pass_cpu: float = 0.0
    n_steps: int = 0
    n_eval: int = 0
    # The last pass ended early with its seam below T - 1: the next one must run in full (it starts
    # at T - 1, above that seam, so its first changes say nothing about the residual there).
    ended_early: bool = False

    _ARRAYS = ("value", "policy", "src")
    _COUNTERS = ("it", "block", "delta", "history", "pass_seconds", "pass_cpu", "n_steps", "n_eval", "ended_early")

    def save(self, path, identity) -> None:
        arrays = {n: _host(getattr(self, n)) for n in self._ARRAYS if getattr(self, n) is not None}
        save_checkpoint(path, arrays, {n: getattr(self, n) for n in self._COUNTERS}, identity)

    @classmethod
    def start(cls, model: TransitionModel, settings: SolverSettings) -> _State:
        """The state before the first pass: ``V = 0``."""
        shape = model.occupancy.shape[:1] + model.state_cost.shape
        # On a CPU copied from numpy: jnp.zeros would compile two small programs.
        make = (lambda dt: jnp.asarray(np.zeros(shape, dt))) if jax.default_backend() == "cpu" \
            else (lambda dt: jnp.zeros(shape, dt))
        dtype = model.state_cost.dtype
        return cls(value=make(dtype), policy=make(np.int32), src=None if settings.sweep == "backward" else make(dtype))

    @classmethod
    def load(cls, path, identity, model: TransitionModel, settings: SolverSettings) -> _State:
        """The state a checkpoint holds, its tables checked against this solve's shapes first."""
        shape = model.occupancy.shape[:1] + model.state_cost.shape
        dtype = model.state_cost.dtype
        tables = {"value": (shape, dtype, True), "policy": (shape, np.int32, True),
                  "src": (shape, dtype, settings.sweep != "backward")}
        arrays, counters = load_checkpoint(path, identity, tables, int(model.control_cost.size))
        return cls(value=jnp.asarray(arrays["value"]), policy=jnp.asarray(arrays["policy"]),
                   src=jnp.asarray(arrays["src"]) if "src" in arrays else None, **counters)


def _improvement_pass(model, settings: SolverSettings, prog: Programs, st: _State, bar, save) -> float:
    """Runs (the rest of) improvement pass ``st.it``; returns its residual. ``save(st)`` may checkpoint."""
    T = model.occupancy.shape[0]
    gs = settings.sweep == "backward"
    if st.block == 0:
        st.delta = 0.0
        if not gs:
            st.src, st.value = st.value, jnp.empty_like(st.value)
    seam = T - 1
    may_end_early = gs and st.it > 0 and settings.eval_sweeps == 0 and not st.ended_early
    while st.block < len(prog.his):
        k_hi = prog.his[st.block]
        st.value, st.policy, d = prog.improve(model, st.value, st.policy, st.src, jnp.int32(k_hi),
                                              jnp.int32(prog.length), np.bool_(True))
        bar.update(prog.length)
        st.n_steps += prog.length
        st.block += 1
        if not gs:
            st.delta = max(st.delta, float(np.abs(_host(d)).max()))
        elif may_end_early and k_hi - prog.length >= 0 \
                and _end_pass_early(model, prog, st, k_hi - prog.length, _host(d)[-1], settings.tol):
            seam = k_hi - prog.length
            break
        if st.block < len(prog.his):
            save(st)
    st.block = len(prog.his)
    st.ended_early = seam != T - 1
    if gs:
        # The seam check: step `seam` computed, its greedy policy kept, its value not.
        st.value, st.policy, d = prog.improve(model, st.value, st.policy, st.src, jnp.int32(seam), jnp.int32(1),
                                              np.bool_(False))
        return float(np.abs(_host(d)[0]).max())
    return st.delta


def _end_pass_early(model, prog: Programs, st: _State, seam: int, change: np.ndarray, tol: float) -> bool:
    """Whether a backward improvement pass ends with the seam at ``seam`` (shifting the table if that needs it).

    The table entered the pass consistent except at one step; the steps redone so far moved that
    seam down to ``seam``, where the residual lies between ``gamma * lo`` and ``gamma * hi``
    (``change = (lo, hi)``, the smallest and largest change at ``seam + 1``). If ``gamma * max(|lo|,
    |hi|) <= tol`` the rest of the pass cannot matter. Else, since ``T_k (V + c) = T_k V + gamma c``
    for a constant ``c``, adding ``s_k = s gamma^((seam - k) mod T)`` to every step ``k`` keeps every
    other step consistent, and ``s = gamma kappa / (1 - gamma^T)`` with ``kappa = (lo + hi) / 2``
    leaves at the seam a residual of at most ``gamma (hi - lo) / 2``: once the change has become
    nearly the same everywhere (the chain has mixed), that is ``<= tol`` long before the change
    itself is. The seam's residual is then computed exactly, as after any pass.
    """
    lo, hi = (float(c) for c in change)
    g = model.gamma
    if g * max(abs(lo), abs(hi)) <= tol:
        return True
    if g * (hi - lo) / 2 > tol:
        return False
    T = model.occupancy.shape[0]
    s = g * (lo + hi) / 2 / (1 - g**T)
    shifts = s * g ** ((seam - np.arange(T)) % T)
    st.value = prog.shift(st.value, np.asarray(shifts, np.dtype(model.state_cost.dtype)))
    return True


def _evaluation_sweeps(model, settings: SolverSettings, prog: Programs, st: _State, bar) -> None:
    for m in range(settings.eval_sweeps):
        bar.set_description_str(_pass_label(st.it, settings.max_iter, f"evaluate {m + 1}/{settings.eval_sweeps}"))
        if settings.sweep != "backward":
            st.src, st.value = st.value, jnp.empty_like(st.value)
        for k_hi in prog.his:
            st.value = prog.evaluate(model, st.value, st.policy, st.src, jnp.int32(k_hi))
            bar.update(prog.length)
        st.n_eval += 1


def _pass_label(it: int, max_iter: int, what: str) -> str:
    """The progress bar's text: ``pass 2 (of at most 50) improve`` (tqdm adds the step count after it)."""
    return f"pass {it + 1} (of at most {max_iter}) {what}"


def _checkpointer(path, every: float, ident: dict):
    """``save(state, force=False)``: writes ``state`` to ``path`` when forced or ``every`` seconds on."""
    last = [time.perf_counter()]

    def save(state: _State, force: bool = False) -> None:
        if path is not None and (force or time.perf_counter() - last[0] >= every):
            if jax.process_index() == 0:  # under jax.distributed one writer; all processes resume from it
                state.save(path, ident)
            last[0] = time.perf_counter()

    return save


def _run_passes(model, settings: SolverSettings, prog: Programs, st: _State, bar, save) -> float:
    """Improvement passes (each followed by its evaluation sweeps) until converged or ``max_iter``."""
    residual = st.history[-1] if st.history and st.block == len(prog.his) else math.inf
    while st.it < settings.max_iter:
        if st.block < len(prog.his):  # (the rest of) the improvement pass; else resumed after it
            tp, cp = time.perf_counter(), time.process_time()
            bar.set_description_str(_pass_label(st.it, settings.max_iter, "improve"))
            residual = _improvement_pass(model, settings, prog, st, bar, save)
            if not math.isfinite(residual):
                raise FloatingPointError(f"the value became non-finite in improvement pass {st.it + 1} "
                                         f"(residual {residual}); the costs overflow the model's dtype")
            st.pass_seconds.append(time.perf_counter() - tp)
            st.pass_cpu += time.process_time() - cp
            st.history.append(residual)
            bar.set_postfix(residual=f"{residual:.3g}")
        if residual <= settings.tol:
            break
        if st.it + 1 == settings.max_iter:
            save(st, force=True)  # a later solve with a larger max_iter resumes here
            break
        _evaluation_sweeps(model, settings, prog, st, bar)
        st.it, st.block = st.it + 1, 0
        save(st, force=True)
    jax.block_until_ready(st.value)
    return residual


def solve_model(model: TransitionModel, settings: SolverSettings | None = None, *, progress: bool = True,
                checkpoint: str | os.PathLike | None = None, checkpoint_every: float = 600.0, resume: bool = False,
                identity: dict[str, Any] | None = None) -> SolveResult:
    """Solves the discounted problem on the grid by GPI (value iteration when ``eval_sweeps == 0``).

    Args:
        model: from :func:`gpi_jax.build_model`.
        settings: solver knobs (defaults: backward value iteration, tol 1e-3).
        progress: show a progress bar (pass, residual, elapsed) on stderr.
        checkpoint: file the solve state is written to (atomically) after every improvement pass
            that does not finish the solve, and within a pass every ``checkpoint_every`` seconds.
        resume: continue from ``checkpoint``; the result equals an uninterrupted solve's.
        identity: fields the checkpoint must match besides the model, the sweep, the evaluation
            sweeps, the chunk and the step functions (the solve CLI passes every Problem and Grid field).

    Raises:
        FloatingPointError: the value became non-finite (nothing is returned, so nothing is saved).
        gpi_jax.dp.checkpoint.CheckpointError: ``resume`` from a checkpoint of another solve.
    """
    from tqdm.auto import tqdm

    settings = settings or SolverSettings()
    if resume and checkpoint is None:
        raise ValueError("resume=True needs the checkpoint path")
    t_start = time.perf_counter()
    T = model.occupancy.shape[0]
    mesh = heading_mesh(settings.devices)
    improve, evaluate = settings.steps(model)
    ident = dict(identity or {}, model=model_fingerprint(model), sweep=settings.sweep,
                 eval_sweeps=settings.eval_sweeps, chunk=chunk_length(T, settings.chunk),
                 improve=step_name(improve), evaluate=step_name(evaluate))
    st = _State.load(checkpoint, ident, model, settings) if resume else _State.start(model, settings)
    model = _replicated(model, mesh)
    st.value, st.policy, st.src = _replicated((st.value, st.policy, st.src), mesh)
    t0 = time.perf_counter()
    batch = settings.heading_batch or default_heading_batch()
    prog = compile_programs(model, settings, mesh, batch)
    compile_seconds = time.perf_counter() - t0
    save = _checkpointer(checkpoint, checkpoint_every, ident)
    bar = tqdm(total=None, unit="step", desc="gpi", disable=not progress, dynamic_ncols=True, leave=False)
    try:
        residual = _run_passes(model, settings, prog, st, bar, save)
    finally:
        bar.close()
    # A synchronous pass returns the value it started from: its residual is the pass's largest
    # change, and the policy just computed is greedy with respect to it.
    value = st.value if settings.sweep == "backward" else st.src
    gamma = model.gamma
    bound = residual / (1 - gamma**T) if settings.sweep == "backward" else residual / (1 - gamma)
    return SolveResult(
        value=_host(value), policy=_host(st.policy), converged=bool(residual <= settings.tol),
        residual=residual, residual_history=tuple(st.history), error_bound=float(bound), passes=len(st.history),
        improvement_steps=st.n_steps, eval_sweeps=st.n_eval, compile_seconds=compile_seconds,
        pass_seconds=tuple(st.pass_seconds), pass_cpu_seconds=st.pass_cpu,
        wall_seconds=time.perf_counter() - t_start, settings=settings, improve=step_name(improve),
        model=model.attrs(),
    )
