r"""Value iteration and modified policy iteration for a :class:`gpi_jax.dp.grid_mdp.GridMDP`.

Operators (``C_k = \lambda\, occ_k + \gamma V_k`` the continuation, successors per
:mod:`gpi_jax.dp.grid_mdp`):

.. math:: (T V)_k(x) = \min_u \big(\ell_k(x, u) + \textstyle\sum_j p_j(x, u)\, C_{k+1}(x_j)\big),
          \qquad (T_\pi V)_k(x) = \ell_k(x, \pi) + \textstyle\sum_j p_j(x, \pi)\, C_{k+1}(x_j),

both monotone ``gamma``-contractions in the sup norm (``k + 1`` modulo ``T``; ``T = 1`` is stationary).
Each iteration is one synchronous improvement ``(T V, greedy policy)`` followed by ``eval_sweeps``
applications of ``T_pi`` (0: value iteration), or, with ``policy_iteration=True``, by applications of
``T_pi`` until ``||T_pi v - v|| <= tol (1 - gamma)`` (Howard's policy iteration, the evaluation
done iteratively on the device). **Stopping rule:** the first iteration whose exact
residual ``r = ||T V - V||_inf`` is at most ``tol``; the returned ``V`` is the one that residual was
measured at, the returned policy is greedy with respect to it, and ``||V - V*||_inf <= r / (1 - gamma)``.
At most ``max_iter`` iterations, honoured exactly.

Two ways to apply the operator, with the same arithmetic: **stored** (every successor entry computed
once, :func:`gpi_jax.dp.grid_mdp.stored_model`) where it fits ``memory_fraction`` of the memory
available, else **matrix-free** (recomputed in every backup, in state chunks: no memory for ``P``).
The whole loop runs on the device (``lax.while_loop``).
"""

from __future__ import annotations

import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from gpi_jax.dp.grid_mdp import GridMDP, StoredModel, node_states, occupied_nodes, stored_model, successors
from gpi_jax.dp.settings import SolverSettings
from gpi_jax.problem.inputs import integer

__all__ = ["MDPResult", "choose_path", "peak_bytes", "solve_mdp", "stored_bytes"]

PATHS = ("stored", "matrix-free")
_MAX_EVAL_SWEEPS = 100_000  # a cap on one policy evaluation (gamma^n below any float's resolution long before)


@dataclasses.dataclass(frozen=True)
class MDPResult:
    """What :func:`solve_mdp` returns.

    Attributes:
        value: ``[T, n1, ..., nN]`` value per step and node.
        policy_index: ``[T, n1, ..., nN]`` int32, greedy control index into ``mdp.controls``.
        converged: whether ``residual <= tol``.
        residual: sup-norm Bellman residual ``||T V - V||`` of the returned value.
        error_bound: ``residual / (1 - gamma)``, a bound on ``||V - V*||``.
        iterations: improvement iterations run.
        residual_history: residual of each iteration.
        path: ``"stored"`` or ``"matrix-free"``.
        method: ``"value_iteration"``, ``"gpi(m=N)"`` or ``"policy_iteration"``.
        compile_seconds, solve_seconds: wall time compiling, and running the compiled loop.
    """

    value: np.ndarray
    policy_index: np.ndarray
    converged: bool
    residual: float
    error_bound: float
    iterations: int
    residual_history: tuple[float, ...]
    path: str
    method: str
    compile_seconds: float
    solve_seconds: float


def stored_bytes(mdp: GridMDP, itemsize: int = 4) -> int:
    """Bytes the stored successor entries take (indices and probabilities, plus the costs)."""
    pairs = mdp.steps * mdp.n_states * mdp.n_controls
    return pairs * (mdp.n_successors * (4 + itemsize) + itemsize)


def peak_bytes(mdp: GridMDP, path: str, *, itemsize: int = 4, chunk: int = 4096) -> int:
    """Upper estimate of a solve's peak memory [bytes]: the JAX runtime, the value tables, the state-action
    values of one iteration and either the stored entries or one matrix-free chunk's temporaries."""
    from gpi_jax.dp.memory import _RUNTIME_BYTES

    T, S, A, K, N = mdp.steps, mdp.n_states, mdp.n_controls, mdp.n_successors, len(mdp.axes)
    P = K // 2 ** N  # quadrature points per pair
    tables = T * S * (5 * itemsize + 8) + T * S * A * 2 * itemsize  # V, TV, occ, cont, history; q and argmin
    if path == "stored":
        # built in chunks, concatenated per step, then stacked: three copies at the peak
        return _RUNTIME_BYTES + tables + stored_bytes(mdp, itemsize) * 3
    B = min(chunk, S)
    per_chunk = B * A * (P * N * 3 * itemsize + K * (8 + 3 * itemsize) + 4 * itemsize)  # points, corners, gathers
    return _RUNTIME_BYTES + tables + 2 * per_chunk + T * S * N * itemsize


def choose_path(mdp: GridMDP, *, memory_fraction: float = 0.25, itemsize: int = 4) -> str:
    """``"stored"`` where the successor entries fit ``memory_fraction`` of the memory available, else matrix-free."""
    from gpi_jax.dp.memory import available_bytes

    return "stored" if stored_bytes(mdp, itemsize) <= memory_fraction * available_bytes() else "matrix-free"


def _gather(c, succ):
    """``c[t, succ[t, ...]]`` for every step ``t``: one flat gather (``c [T, S]``, ``succ [T, ...]`` in range).

    Flat, with in-range indices promised, XLA's CPU gather runs several times faster than the batched,
    bounds-checked one that plain indexing under ``vmap`` gives.
    """
    T, S = c.shape
    offset = (jnp.arange(T, dtype=succ.dtype) * S).reshape((T,) + (1,) * (succ.ndim - 1))
    return c.reshape(-1).at[succ + offset].get(mode="promise_in_bounds")


def _q_stored(model, cont, k_next):
    """``[T, S, A]`` state-action values from the stored entries and ``cont [T, S]``."""
    c = cont[k_next]  # [T, S]: the continuation of each step's successor step
    return model.cost + jnp.einsum("tsak,tsak->tsa", model.prob, _gather(c, model.succ))


def _q_free(mdp: GridMDP, x_chunks, cont, k_next, dtype):
    """The same, recomputing the entries chunk by chunk (``x_chunks [C, B, N]``)."""
    def per_k(k):
        def per_chunk(xc):
            succ, prob, cost = successors(mdp, k, xc, dtype)
            return cost + jnp.einsum("bak,bak->ba", prob, cont[k_next[k]].at[succ].get(mode="promise_in_bounds"))
        q = lax.map(per_chunk, x_chunks)  # [C, B, A]
        return q.reshape(-1, q.shape[-1])[: mdp.n_states]
    return jnp.stack([per_k(k) for k in range(mdp.steps)])


def _evaluated(sweep, V, eval_tol: float):
    """Policy iteration's evaluation: ``sweep`` applied until the evaluation residual is ``<= eval_tol``."""
    def go(c):
        return (c[2] > eval_tol) & (c[1] < _MAX_EVAL_SWEEPS)

    def one(c):
        v, n, _ = c
        vn = sweep(n, v)
        return vn, n + 1, jnp.abs(vn - v).max()

    return lax.while_loop(go, one, (V, jnp.int32(0), jnp.asarray(jnp.inf, V.dtype)))[0]


def _solver(mdp: GridMDP, settings: SolverSettings, path: str, dtype, chunk: int, exact: bool):
    """The loop ``(V, policy, residual, iterations, history, stop_at, occ, model) -> (V, policy, residual,
    iterations, history)``: iterations continue from the given state until ``stop_at`` (a checkpoint's
    boundary, or ``max_iter``) or convergence."""
    T, S = mdp.steps, mdp.n_states
    k_next = jnp.asarray((np.arange(T) + 1) % T)
    x = node_states(mdp, jnp).astype(dtype)
    n_chunks = -(-S // chunk)
    x_chunks = jnp.concatenate([x, jnp.repeat(x[-1:], n_chunks * chunk - S, 0)]).reshape(n_chunks, chunk, -1)

    def q_values(V, occ, model):
        cont = mdp.collision_cost * occ + mdp.gamma * V  # [T, S]
        return _q_stored(model, cont, k_next) if path == "stored" else _q_free(mdp, x_chunks, cont, k_next, dtype)

    def evaluations(V, pol, occ, model):
        """``eval_sweeps`` applications of ``T_pi`` to ``V``."""
        if path == "stored":  # the policy's entries picked once: a sweep costs 1 / A of an improvement
            def pick(a):
                return jnp.take_along_axis(a, pol.reshape(pol.shape + (1,) * (a.ndim - 2)), 2)[:, :, 0]

            succ, prob, cost = pick(model.succ), pick(model.prob), pick(model.cost)  # [T, S, K] / [T, S]
            def sweep(_, v):
                cont = mdp.collision_cost * occ + mdp.gamma * v
                return cost + jnp.einsum("tsk,tsk->ts", prob, _gather(cont[k_next], succ))
        else:
            def sweep(_, v):
                q = q_values(v, occ, model)
                return jnp.take_along_axis(q, pol[..., None], -1)[..., 0]
        if not exact:
            return lax.fori_loop(0, settings.eval_sweeps, sweep, V)
        return _evaluated(sweep, V, settings.tol * (1.0 - mdp.gamma))

    def body(carry):
        V, _, _, it, hist, occ, model = carry
        q = q_values(V, occ, model)
        TV, pol = q.min(-1), q.argmin(-1).astype(jnp.int32)
        r = jnp.abs(TV - V).max()
        done = r <= settings.tol
        Vn = evaluations(TV, pol, occ, model) if settings.eval_sweeps or exact else TV
        # The value the last iteration returns (converged, or at max_iter) is the one its residual
        # was measured at, so that the bound holds for it and the policy is greedy with respect to it.
        V_out = jnp.where(done | (it + 1 >= settings.max_iter), V, Vn)
        return V_out, pol, r, it + 1, hist.at[it].set(r), occ, model

    @jax.jit
    def run(V, pol, r, it, hist, stop_at, occ, model):
        def cond(carry):
            return (carry[3] < stop_at) & (carry[2] > settings.tol)

        V, pol, r, it, hist, _, _ = lax.while_loop(cond, body, (V, pol, r, it, hist, occ, model))
        return V, pol, r, it, hist

    return run


def _start(mdp: GridMDP, settings: SolverSettings, method: str, jdt, checkpoint, resume: bool) -> tuple:
    """The loop's first state: ``V = 0``, or the one ``checkpoint`` holds (checked against the solve)."""
    state = (jnp.zeros((mdp.steps, mdp.n_states), jdt), jnp.zeros((mdp.steps, mdp.n_states), jnp.int32),
             jnp.asarray(jnp.inf, jdt), jnp.int32(0), jnp.full((settings.max_iter,), jnp.nan, jdt))
    if not resume:
        return state
    if checkpoint is None:
        raise ValueError("resume needs the checkpoint file to continue from")
    from gpi_jax.io import mdp_tables

    saved = mdp_tables.read_mdp_checkpoint(checkpoint, mdp, method, settings)
    return tuple(jnp.asarray(a, b.dtype) for a, b in zip(saved, state, strict=True))


def _run_blocks(compiled, state, occ, model, mdp, settings, method, checkpoint, every: int):
    """Runs the compiled loop to the end, in blocks of ``every`` iterations with a checkpoint after each."""
    while True:
        it = int(state[3])
        stop = settings.max_iter if checkpoint is None else min(it + every, settings.max_iter)
        state = jax.block_until_ready(compiled(*state, jnp.int32(stop), occ, model))
        if checkpoint is not None:
            from gpi_jax.io import mdp_tables

            mdp_tables.write_mdp_checkpoint(checkpoint, mdp, method, settings, state)
        if float(state[2]) <= settings.tol or int(state[3]) >= settings.max_iter:
            return state


def _sharded(model, devices: int | None):
    """The stored entries split along the states over ``devices`` local devices (as is for one)."""
    n = jax.local_device_count() if devices is None else integer("devices", devices, 1)
    if n > jax.local_device_count():
        raise ValueError(f"devices={n} but this process has {jax.local_device_count()} local devices")
    if model is None or n == 1:
        return model
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    mesh = Mesh(np.array(jax.local_devices()[:n]), ("states",))
    S = model.cost.shape[1]
    if S % n:
        raise ValueError(f"{S} states do not split evenly over {n} devices; choose a divisor of the state count")
    split = NamedSharding(mesh, PartitionSpec(None, "states"))
    return jax.device_put(model, StoredModel(succ=split, prob=split, cost=split,
                                             occupied=NamedSharding(mesh, PartitionSpec())))


def solve_mdp(mdp: GridMDP, settings: SolverSettings | None = None, *, path: str | None = None,
              dtype: str = "float32", chunk: int = 4096, policy_iteration: bool = False,
              checkpoint=None, checkpoint_every: int = 50, resume: bool = False,
              devices: int | None = 1) -> MDPResult:
    """Solves ``mdp`` by value iteration (``settings.eval_sweeps == 0``), modified policy iteration, or
    policy iteration (``policy_iteration=True``; ``eval_sweeps`` is then unused).

    Args:
        settings: ``tol``, ``max_iter`` and ``eval_sweeps`` are used (default ``SolverSettings()``).
        policy_iteration: evaluate each greedy policy to ``tol (1 - gamma)`` before the next improvement.
        checkpoint: a file the solve state is written to every ``checkpoint_every`` iterations
            (:func:`gpi_jax.io.mdp_tables.write_mdp_checkpoint`, sealed and atomic).
        resume: continue from ``checkpoint`` (refused when it belongs to another MDP or method); the
            result is the one an uninterrupted solve gives.
        devices: the stored successor entries are split over this many local devices along the
            states (``None``: all); XLA partitions the loop, and the table is the same bit for bit.
        path: ``"stored"``, ``"matrix-free"`` or ``None`` (:func:`choose_path` by memory).
        dtype: ``"float32"`` or ``"float64"`` (x64 mode needed).
        chunk: states per matrix-free batch (bounds its peak memory).

    Raises:
        ValueError: an unknown path, or non-finite step, sigma or cost values on the nodes.
        FloatingPointError: the value became non-finite.
    """
    settings = settings or SolverSettings()
    if not isinstance(mdp, GridMDP):
        raise TypeError(f"mdp must be a GridMDP, got {type(mdp).__name__}")
    path = path or choose_path(mdp, itemsize=np.dtype(dtype).itemsize)
    if path not in PATHS:
        raise ValueError(f"path must be one of {PATHS} or None, got {path!r}")
    if dtype == "float64" and not jax.config.read("jax_enable_x64"):
        raise ValueError("dtype='float64' needs JAX's x64 mode (jax.config.update('jax_enable_x64', True))")
    jdt = jnp.dtype(dtype)
    model = stored_model(mdp, jdt) if path == "stored" else None
    if model is None:  # the matrix-free path checks the user's functions on a first chunk
        probe = successors(mdp, 0, node_states(mdp, jnp)[:chunk].astype(jdt), jdt)
        if not all(bool(jnp.all(jnp.isfinite(a))) for a in probe[1:]):
            raise ValueError("step, sigma or cost returned non-finite values on the grid's nodes (check them)")
    occ = occupied_nodes(mdp, jdt)
    run = _solver(mdp, settings, path, jdt, min(chunk, mdp.n_states), bool(policy_iteration))
    method = "policy_iteration" if policy_iteration else settings.method
    state = _start(mdp, settings, method, jdt, checkpoint if resume else None, resume)
    integer("checkpoint_every", checkpoint_every, 1)
    model = _sharded(model, devices)
    t0 = time.perf_counter()
    compiled = run.lower(*state, jnp.int32(0), occ, model).compile()
    t1 = time.perf_counter()
    state = _run_blocks(compiled, state, occ, model, mdp, settings, method, checkpoint, checkpoint_every)
    t2 = time.perf_counter()
    V, pol, r, it, hist = state
    residual, iterations = float(r), int(it)
    if not np.isfinite(residual):
        raise FloatingPointError(f"the value became non-finite (residual {residual}); the costs overflow {dtype}")
    return MDPResult(value=np.asarray(V).reshape(mdp.shape), policy_index=np.asarray(pol).reshape(mdp.shape),
                     converged=residual <= settings.tol, residual=residual,
                     error_bound=residual / (1 - mdp.gamma), iterations=iterations,
                     residual_history=tuple(float(h) for h in np.asarray(hist)[:iterations]), path=path,
                     method=method, compile_seconds=t1 - t0, solve_seconds=t2 - t1)
