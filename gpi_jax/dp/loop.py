"""The compiled part of the one GPI loop: one iteration, and the ``lax.while_loop`` over iterations.

What it computes, its sweep orders, its early end of a backward pass and its stopping rule are stated
in :mod:`gpi_jax.dp.gpi`; this module holds the pure, jitted functions, specialised on a static
:class:`Config` (the backup and the settings that change the program).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from gpi_jax.dp.settings import RESIDUAL

__all__ = ["HISTORY", "Config", "LoopState", "chunk_length", "config", "error_bound", "rounding", "runner",
           "start_state"]

_MAX_EVAL_SWEEPS = 100_000  # a cap on one policy evaluation (gamma^n below any float's resolution long before)
#: Under the span rule, a policy's evaluation ends once a sweep's change has a half-span at most this share
#: of the last improvement's: what is left of the change is then mostly a constant, which the span ignores.
EVAL_SHARE = 0.1
#: Under the span rule, once an improvement changes the policy at no more than ``STABLE_CHANGES`` of the
#: states (near-ties flicker to the end), that policy is likely optimal, or as good as, and improvements
#: (a sweep's work per control each) are left mostly to confirm it: its evaluation then runs on, up to
#: ``STABLE_SWEEPS`` times ``eval_sweeps``, until a sweep's change has a half-span of at most
#: ``STABLE_SHARE tol``, so that the next improvement can stop (``docs/performance.md``).
STABLE_CHANGES = 1e-3
STABLE_SWEEPS = 10
STABLE_SHARE = 0.5
#: Residuals the device keeps, the last iterations' (a ring): the host reads them after each call of the
#: compiled loop, which runs at most this many iterations, so that no state grows with ``max_iter``.
HISTORY = 1024


class LoopState(NamedTuple):
    """The loop's carry: what a checkpoint holds."""

    value: jax.Array  # [T, *S]
    policy: jax.Array  # [T, *S] int32
    residual: jax.Array  # [] the last iteration's
    iteration: jax.Array  # [] int32, iterations run
    history: jax.Array  # [min(max_iter, HISTORY)] residuals, iteration i at i mod length (0 before any)
    ended_early: jax.Array  # [] bool: the last pass ended early (the next runs in full)
    steps: jax.Array  # [] int32 improvement step backups
    sweeps: jax.Array  # [] int32 evaluation sweeps
    shifted: jax.Array  # [] int32 passes ended early by a constant shift


@dataclasses.dataclass(frozen=True)
class Config:
    """What the compiled loop is specialised on (static and hashable)."""

    backup: Any
    tol: Any = dataclasses.field(compare=False)  # a value of the solve, not of the program (``tolerances``)
    max_iter: int
    eval_sweeps: int
    exact: bool  # policy iteration
    backward: bool
    chunk: int  # steps between early-end checks of a backward value-iteration pass
    rule: Any  # a StoppingRule: what is compared with tol, and whether the value is corrected
    krylov: Any = None  # a Krylov: evaluations by a Krylov solver
    eval_tol: Any = dataclasses.field(default=None, compare=False)  # policy iteration's: tol (1 - gamma)

    def tolerances(self):
        """``[tol, eval_tol]`` in the backup's dtype: arguments of the compiled loop, so that another
        ``tol`` reuses it."""
        return np.asarray([self.tol, self.tol * (1.0 - self.backup.gamma)], np.dtype(self.backup.dtype))


def _at(V, k):
    return lax.dynamic_index_in_dim(V, k, 0, keepdims=False)


def _put(V, v, k):
    return lax.dynamic_update_index_in_dim(V, v.astype(V.dtype), k, 0)


def _backward_pass(cfg: Config, data, V, pol, may_end):
    """``k = T-1 .. 0`` (or fewer, ended early); returns ``(V, pol, seam, steps done, shifted)``.

    Each step reads the value it has just computed from the carry, and the early-end check compares
    with rows gathered before the loop: a read of the table the loop writes into would make XLA copy
    it whole at every step.
    """
    b = cfg.backup
    T, g, tol, n = b.steps, b.gamma, cfg.tol, cfg.chunk
    checked = np.arange(n - 1, T, n)  # the pass's i at which it may end, k = T - 1 - i
    old = V[T - 1 - checked]  # [T / chunk, *S]

    def body(c):
        i, v_next, V, pol, seam, shift = c
        k = T - 1 - i
        vk, pk = b.improve(data, v_next, k)
        vk = vk.astype(V.dtype)
        V, pol = _put(V, vk, k), _put(pol, pk, k)
        d = vk - _at(old, jnp.minimum(i // n, len(checked) - 1))
        lo, hi = _extremes(d)
        check = may_end & ((i + 1) % n == 0) & (k >= 1)
        small = g * jnp.maximum(jnp.abs(lo), jnp.abs(hi)) <= tol
        end = check & (small | (g * (hi - lo) / 2 <= tol))
        shift = jnp.where(end & ~small, g * (lo + hi) / 2 / (1 - g**T), shift)
        return i + 1, vk, V, pol, jnp.where(end, k - 1, seam), shift

    def cond(c):
        return (c[0] < T) & (c[4] == T - 1)

    zero = jnp.zeros((), V.dtype)
    init = (jnp.int32(0), V[0], V, pol, jnp.int32(T - 1), zero)  # step T - 1 reads step 0
    i, _, V, pol, seam, shift = lax.while_loop(cond, body, init)
    powers = jnp.asarray(g, V.dtype) ** ((seam - jnp.arange(T)) % T).astype(V.dtype)
    shifts = (shift * powers).reshape((T,) + (1,) * (V.ndim - 1))
    V = lax.cond(shift != 0, lambda v: v + shifts, lambda v: v, V)
    return V, pol, seam, i, shift != 0


def _synchronous(b, fn, V):
    """``fn(v_next, k)`` of every step from the value ``V`` as it is: ``[T, ...]`` per output."""
    T = b.steps
    if T == 1:
        return jax.tree_util.tree_map(lambda a: a[None], fn(V[0], 0))
    return lax.map(lambda k: fn(_at(V, (k + 1) % T), k), jnp.arange(T, dtype=jnp.int32))


def _evaluation_sweep(cfg: Config, data, pdata, V):
    b = cfg.backup
    if not cfg.backward:
        return _synchronous(b, lambda v, k: b.evaluate(data, pdata, v, k), V).astype(V.dtype)
    T = b.steps

    def step(i, c):  # the value just computed comes from the carry (see _backward_pass)
        v_next, V = c
        k = T - 1 - i
        vk = b.evaluate(data, pdata, v_next, k).astype(V.dtype)
        return vk, _put(V, vk, k)

    return lax.fori_loop(0, T, step, (V[0], V))[1]


def _evaluations(cfg: Config, data, V, pol, r, stable):
    """``eval_sweeps`` sweeps of ``T_pi`` (until a sweep moves ``V`` by ``<= tol (1 - gamma)`` for
    policy iteration; under the span rule, at most ``eval_sweeps``, until a sweep's change has a
    half-span ``<= EVAL_SHARE r`` of the improvement's ``r``, or, where the improvement changed the
    policy at no more than ``STABLE_CHANGES`` of the states (``stable``), ``<= STABLE_SHARE tol`` within
    ``STABLE_SWEEPS eval_sweeps``); returns ``(V, sweeps run)``."""
    pdata = cfg.backup.policy_data(data, pol)
    if cfg.krylov is not None:
        return _krylov(cfg, data, pdata, V, r)
    if not cfg.exact and not cfg.rule.midpoint:
        return lax.fori_loop(0, cfg.eval_sweeps, lambda _, v: _evaluation_sweep(cfg, data, pdata, v), V), \
            jnp.int32(cfg.eval_sweeps)
    if not cfg.exact:  # a change of small span only shifts V: the next improvement sees through a shift
        deep = max(cfg.eval_sweeps, min(STABLE_SWEEPS * cfg.eval_sweeps, _MAX_EVAL_SWEEPS))  # within int32
        limit = jnp.where(stable, deep, cfg.eval_sweeps)
        aim = jnp.where(stable, STABLE_SHARE * cfg.tol, EVAL_SHARE * r)
        return _sweeps_while(cfg, data, pdata, V, limit, lambda lo, hi: hi - lo > 2 * aim)
    return _sweeps_while(cfg, data, pdata, V, _MAX_EVAL_SWEEPS,
                         lambda lo, hi: jnp.maximum(-lo, hi) > cfg.eval_tol)


def _sweeps_while(cfg: Config, data, pdata, V, limit: int, go):
    """``(V, n)``: sweeps of ``T_pi`` from ``V``, at least one and at most ``limit``, while ``go(lo, hi)`` of
    the last one's change (its least and greatest entry, :func:`_extremes`). The change is measured in the
    loop's condition, apart from the sweep: measured beside it, XLA recomputes the sweep in the measure's
    fusion and lays out its gathers for both."""
    def body(c):
        _, d, n = c
        return d, _evaluation_sweep(cfg, data, pdata, d), n + 1

    def cond(c):
        v, d, n = c
        return (n == 0) | ((n < limit) & go(*_extremes(d - v)))

    # The first sweep inside the loop too: one made before it would have XLA copy the policy's entries.
    _, v, n = lax.while_loop(cond, body, (V, V, jnp.int32(0)))
    return v, n


def _extremes(x):
    """``(min, max)`` of ``x`` in one pass (one variadic reduction: two would lay a fused ``x`` out first)."""
    x = x.reshape(-1)
    inf = jnp.asarray(jnp.inf, x.dtype)
    return lax.reduce((x, x), (inf, -inf), lambda a, b: (jnp.minimum(a[0], b[0]), jnp.maximum(a[1], b[1])), (0,))


def _krylov(cfg: Config, data, pdata, V, r):
    """``(V, 0)``: ``(I - gamma P_pi) V = c_pi`` solved from ``V`` by the settings' Krylov solver until its
    residual's 2-norm is ``<= forcing r`` (:class:`~gpi_jax.dp.settings.Krylov`); ``P_pi`` is ``T_pi`` less
    its constant part, applied synchronously to every step (one period's equations at once)."""
    b, kr = cfg.backup, cfg.krylov
    solver = kr.solver or jax.scipy.sparse.linalg.bicgstab

    def t_pi(v):
        return _synchronous(b, lambda vn, k: b.evaluate(data, pdata, vn, k), v).astype(V.dtype)

    c = t_pi(jnp.zeros_like(V))
    g = jnp.asarray(b.gamma, V.dtype)
    # Rows of P_pi sum to 1, so (I - gamma P_pi) 1 = (1 - gamma) 1: the slowest direction for gamma near 1,
    # moved to 1 by a right preconditioner, M = I + gamma / (1 - gamma) * mean (M^-1 = I - gamma * mean).
    precond = lambda y: y + g / (1 - g) * y.mean()  # noqa: E731
    operator = lambda y: (lambda v: v - (t_pi(v) - c))(precond(y))  # noqa: E731
    y, _ = solver(operator, c, V - g * V.mean(), tol=0.0, atol=(kr.forcing * r).astype(V.dtype),
                  maxiter=kr.max_iter)
    return precond(y).astype(V.dtype), jnp.int32(0)


def _measure(rule, d):
    """``(r, mid)``: the rule's measure of ``d = T V - V`` and the midrange ``(lo + hi) / 2``."""
    if not rule.midpoint:
        return jnp.abs(d).max(), None
    lo, hi = _extremes(d)
    return (hi - lo) / 2, (lo + hi) / 2


def _corrected_backward(b, V, v_seam, seam, mid):
    """The midpoint of the McQueen-Porteus bounds after a backward pass whose seam is ``seam``.

    Every step but the seam is consistent, so the period map at the seam has moved the seam's value by
    ``d``; step ``k`` lies ``(seam - k) mod T`` backups before the seam and moves by ``gamma`` to that
    power of the seam's correction ``mid / (1 - gamma^T)``; the seam takes its new value ``v_seam``,
    ``T`` backups on (:mod:`gpi_jax.dp.gpi`).
    """
    T, g = b.steps, b.gamma
    V = _put(V, v_seam, seam)
    powers = ((seam - 1 - jnp.arange(T)) % T + 1).astype(V.dtype)
    shifts = (mid / (1 - g**T) * jnp.asarray(g, V.dtype) ** powers).astype(V.dtype)
    return V + shifts.reshape((T,) + (1,) * (V.ndim - 1))


def _iteration(cfg: Config, data, st: LoopState) -> LoopState:
    """One improvement pass, its exact residual, then the evaluations (skipped once it stops)."""
    b = cfg.backup
    T = b.steps
    V = st.value
    if cfg.backward:
        may_end = (st.iteration > 0) & ~st.ended_early & (cfg.eval_sweeps == 0) & (not cfg.exact) \
            & (cfg.krylov is None)
        V, pol, seam, steps, shifted = _backward_pass(cfg, data, V, st.policy, may_end)
        v_seam, p_seam = b.improve(data, _at(V, (seam + 1) % T), seam)
        v_seam = v_seam.astype(V.dtype)
        r, mid = _measure(cfg.rule, v_seam - _at(V, seam))
        pol = _put(pol, p_seam, seam)
        nxt, ended = V, seam != T - 1
        measured = _corrected_backward(b, V, v_seam, seam, mid) if cfg.rule.midpoint else V
    else:
        TV, pol = _synchronous(b, lambda v, k: b.improve(data, v, k), V)
        TV = TV.astype(V.dtype)
        r, mid = _measure(cfg.rule, TV - V)
        nxt, ended, steps, shifted = TV, jnp.bool_(False), jnp.int32(T), jnp.bool_(False)
        measured = TV + (b.gamma / (1 - b.gamma) * mid).astype(V.dtype) if cfg.rule.midpoint else V
    stop = (r <= cfg.tol) | (st.iteration + 1 >= cfg.max_iter) | ~jnp.isfinite(r)
    work = cfg.eval_sweeps > 0 or cfg.exact or cfg.krylov is not None
    changed = jnp.sum(pol != st.policy)
    stable = (st.iteration > 0) & (changed <= STABLE_CHANGES * pol.size)
    V_next, n = lax.cond(stop, lambda: (measured, jnp.int32(0)),
                         lambda: _evaluations(cfg, data, nxt, pol, r, stable) if work else (nxt, jnp.int32(0)))
    return LoopState(value=V_next, policy=pol.astype(jnp.int32), residual=r, iteration=st.iteration + 1,
                     history=st.history.at[st.iteration % st.history.shape[0]].set(r), ended_early=ended,
                     steps=st.steps + steps, sweeps=st.sweeps + n, shifted=st.shifted + shifted.astype(jnp.int32))


def _run_impl(cfg: Config, st: LoopState, stop_at, data, tols) -> LoopState:
    """Iterations from ``st`` until ``stop_at`` (a block's end, or ``max_iter``; at most :data:`HISTORY`
    on), convergence or a non-finite residual; ``tols`` is :meth:`Config.tolerances`."""
    cfg = dataclasses.replace(cfg, tol=tols[0], eval_tol=tols[1])

    def cond(s):
        last = s.history[jnp.maximum(s.iteration - 1, 0) % s.history.shape[0]]
        bad = (s.iteration > 0) & ~jnp.isfinite(last)
        return (s.iteration < stop_at) & (s.residual > cfg.tol) & ~bad

    return lax.while_loop(cond, functools.partial(_iteration, cfg, data), st)


@functools.cache
def runner(options: tuple):
    """The compiled loop for XLA compiler ``options`` (``(name, value)`` pairs, a backup's choice)."""
    return jax.jit(_run_impl, static_argnums=0, donate_argnums=1, compiler_options=dict(options) or None)


def start_state(backup, max_iter: int) -> LoopState:
    """The state before the first iteration: ``V = 0``."""
    return _zero_state((backup.steps, *backup.state_shape), jnp.dtype(backup.dtype).name, min(int(max_iter), HISTORY))


@functools.partial(jax.jit, static_argnums=(0, 1, 2))
def _zero_state(shape: tuple, dtype: str, n_history: int) -> LoopState:
    # One compiled call in place of nine op-by-op dispatches, each a round trip that a small solve feels.
    return LoopState(value=jnp.zeros(shape, dtype), policy=jnp.zeros(shape, jnp.int32),
                     residual=jnp.asarray(jnp.inf, dtype), iteration=jnp.int32(0),
                     history=jnp.zeros((n_history,), dtype), ended_early=jnp.bool_(False),
                     steps=jnp.int32(0), sweeps=jnp.int32(0), shifted=jnp.int32(0))


def error_bound(residual: float, *, gamma: float, steps: int, backward: bool, terms: int, dtype,
                scale: float, collision_cost: float = 0.0, rule=None) -> float:
    """The bound on ``||V - V*||_inf`` the residual implies, the dtype's rounding included (module docstring).

    Args:
        scale: ``max |V|`` of the returned value.
        rule: the :class:`~gpi_jax.dp.settings.StoppingRule` that measured ``residual`` (``None``: the
            residual rule).
    """
    delta = rounding(terms=terms, dtype=dtype, scale=scale, collision_cost=collision_cost, gamma=gamma)
    contraction = gamma**steps if backward else gamma
    return (rule or RESIDUAL).bound(residual, gamma=gamma, contraction=contraction) + delta / (1 - gamma)


def rounding(*, terms: int, dtype, scale: float, collision_cost: float, gamma: float) -> float:
    """How far one computed backup may lie from the exact one, ``(terms + 3) u (scale + 2 (lambda + gamma
    scale))`` with ``u`` the dtype's unit roundoff (:mod:`gpi_jax.dp.gpi`)."""
    u = float(np.finfo(np.dtype(dtype)).eps) / 2  # round to nearest
    return (terms + 3) * u * (scale + 2 * (collision_cost + gamma * scale))


def chunk_length(T: int, chunk: int) -> int:
    """The largest divisor of ``T`` that is at most ``chunk``."""
    return max(d for d in range(1, min(T, chunk) + 1) if T % d == 0)


def config(backup, settings) -> Config:
    """The static part of a solve of ``backup`` with resolved ``settings``."""
    return Config(backup=backup, tol=float(settings.tol), max_iter=int(settings.max_iter),
                   eval_sweeps=int(settings.eval_sweeps or 0), exact=settings.policy_iteration,
                   backward=settings.sweep == "backward", chunk=chunk_length(backup.steps, settings.chunk),
                   rule=settings.stopping, krylov=settings.krylov)
