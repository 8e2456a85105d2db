r"""Value, modified policy and policy iteration for a :class:`gpi_jax.dp.grid_mdp.GridMDP` (or an explicit MDP).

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

Two ways to apply the operator, with the same arithmetic, bit for bit (each accumulates the same
successor entries in the same order, :func:`gpi_jax.dp.grid_mdp.expected`): **stored** (every
entry computed once, :func:`gpi_jax.dp.grid_mdp.stored_model`) where it fits ``memory_fraction`` of
the memory available, else **matrix-free** (recomputed in every backup, in state chunks: no memory
for ``P``). An :class:`gpi_jax.dp.explicit_mdp.ExplicitMDP` (QuantEcon's ``(R, Q)``) takes the
stored path. The whole loop runs on the device (``lax.while_loop``), compiled once per MDP object
and settings (JAX's cache).
"""

from __future__ import annotations

import dataclasses
import functools
import time

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from gpi_jax.dp import grid_mdp
from gpi_jax.dp.explicit_mdp import ExplicitMDP
from gpi_jax.dp.grid_mdp import GridMDP, StoredModel, entries, expected, occupied_nodes, stored_model
from gpi_jax.dp.settings import SolverSettings
from gpi_jax.problem.inputs import integer

__all__ = ["DEFAULT_SETTINGS", "MDPResult", "choose_path", "peak_bytes", "solve_mdp", "stored_bytes"]

PATHS = ("stored", "matrix-free")
#: What :func:`solve_mdp` uses when given no settings: modified policy iteration (20 evaluation sweeps per
#: improvement) to a residual of 1e-3, at most 10,000 improvements. (``SolverSettings()``'s own
#: defaults suit the tracking solver's Gauss-Seidel passes, not synchronous iterations.)
DEFAULT_SETTINGS = SolverSettings(tol=1e-3, max_iter=10_000, eval_sweeps=20)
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


def peak_bytes(mdp: GridMDP, path: str, *, itemsize: int = 4, chunk: int = 16384) -> int:
    """Upper estimate of a solve's peak memory [bytes]: the JAX runtime, the value tables, the state-action
    values of one iteration and either the stored entries or one matrix-free chunk's temporaries."""
    from gpi_jax.dp.memory import _RUNTIME_BYTES

    T, S, A, K, N = mdp.steps, mdp.n_states, mdp.n_controls, mdp.n_successors, len(mdp.axes)
    P = mdp.quad_nodes ** len(mdp.noisy_axes())  # quadrature points per pair
    tables = T * S * (5 * itemsize + 8) + T * S * A * 2 * itemsize  # V, TV, occ, cont, history; q and argmin
    if path == "stored":
        # built chunk by chunk on the device, laid out per step, then stacked: three copies at the peak
        return _RUNTIME_BYTES + tables + stored_bytes(mdp, itemsize) * 3
    B = min(chunk, S)
    per_chunk = B * A * (P * N * 3 * itemsize + K * (8 + 3 * itemsize) + 4 * itemsize)  # points, corners, gathers
    return _RUNTIME_BYTES + tables + 2 * per_chunk + T * S * N * itemsize


def choose_path(mdp: GridMDP, *, memory_fraction: float = 0.25, itemsize: int = 4) -> str:
    """``"stored"`` where the successor entries fit ``memory_fraction`` of the memory available, else matrix-free."""
    from gpi_jax.dp.memory import available_bytes

    return "stored" if stored_bytes(mdp, itemsize) <= memory_fraction * available_bytes() else "matrix-free"


def _stored_expected(c, succ, prob):
    """``sum_j prob[t, j] c[t, succ[t, j]]`` for every step ``t`` (``c [T, S]``; ``succ, prob [T, K, ...]``).

    One flat gather per entry slab with in-range indices promised (XLA's CPU gather is several times
    faster so than batched and bounds-checked), accumulated as :func:`gpi_jax.dp.grid_mdp.expected`
    does for the matrix-free path: the two paths share the arithmetic, bit for bit.
    """
    T, S = c.shape
    offset = (jnp.arange(T, dtype=succ.dtype) * S).reshape((T,) + (1,) * (succ.ndim - 2))
    return expected([(succ[:, j] + offset, prob[:, j]) for j in range(succ.shape[1])], c.reshape(-1))


@dataclasses.dataclass(frozen=True)
class _Loop:
    """What the compiled loop is specialised on: static, hashed by the MDP's identity and the settings'
    values, so that JAX's cache serves a second solve of the same MDP without compiling again."""

    mdp: GridMDP
    settings: SolverSettings
    path: str
    dtype: jnp.dtype
    exact: bool  # policy iteration: each evaluation iterated to tol (1 - gamma)
    mesh: Mesh | None  # matrix-free: the devices the state chunks are split over

    @property
    def k_next(self) -> np.ndarray:
        return (np.arange(self.mdp.steps) + 1) % self.mdp.steps


def _free(loop: _Loop, k: int, c, x_chunks, pol_chunks=None):
    """Matrix-free backups at step ``k`` against the continuation ``c [S]``: ``[S, A]`` for every
    control, or ``[S]`` for the policy's (``pol_chunks [C, B]``), recomputed chunk by chunk."""
    mdp, dt = loop.mdp, loop.dtype
    u = jnp.asarray(mdp.controls, dt)

    def per_chunk(c, xc, pc):
        pairs, cost = entries(mdp, k, *(grid_mdp.all_pairs(xc, u) if pc is None else (xc, u[pc])), dt)
        return cost + expected(pairs, c)

    def local(c, xs, ps):
        return lax.map(lambda a: per_chunk(c, *a), (xs, ps))

    if loop.mesh is not None:
        split = PartitionSpec("states")
        local = jax.shard_map(local, mesh=loop.mesh, in_specs=(PartitionSpec(), split, split), out_specs=split)
    q = local(c, x_chunks, pol_chunks)
    return q.reshape((-1,) + q.shape[2:])[: mdp.n_states]


def _continuation(loop: _Loop, V, occ):
    """``[T, S]``: ``lambda occ + gamma V`` of each step's successor step."""
    return (loop.mdp.collision_cost * occ + loop.mdp.gamma * V)[loop.k_next]


def _q_values(loop: _Loop, V, occ, model, x_chunks):
    """``[T, S, A]`` state-action values against ``V [T, S]``."""
    mdp = loop.mdp
    cont = _continuation(loop, V, occ)
    if loop.path == "stored":
        return model.cost + _stored_expected(cont, model.succ, model.prob)
    return jnp.stack([_free(loop, k, cont[k], x_chunks) for k in range(mdp.steps)])


def _evaluated(sweep, V, eval_tol: float):
    """Policy iteration's evaluation: ``sweep`` applied until the evaluation residual is ``<= eval_tol``."""
    def go(c):
        return (c[2] > eval_tol) & (c[1] < _MAX_EVAL_SWEEPS)

    def one(c):
        v, n, _ = c
        vn = sweep(n, v)
        return vn, n + 1, jnp.abs(vn - v).max()

    return lax.while_loop(go, one, (V, jnp.int32(0), jnp.asarray(jnp.inf, V.dtype)))[0]


def _evaluations(loop: _Loop, V, pol, occ, model, x_chunks):
    """``eval_sweeps`` applications of ``T_pi`` to ``V`` (to ``tol (1 - gamma)`` for policy iteration)."""
    mdp = loop.mdp
    if loop.path == "stored":  # the policy's entries picked once: a sweep costs 1 / A of an improvement
        def pick(a):  # [T, (K,) S, A] -> [T, (K,) S]
            idx = pol.reshape(pol.shape[:1] + (1,) * (a.ndim - 3) + pol.shape[1:] + (1,))
            return jnp.take_along_axis(a, idx, -1)[..., 0]

        succ, prob, cost = pick(model.succ), pick(model.prob), pick(model.cost)  # [T, K, S] / [T, S]

        def sweep(_, v):
            cont = _continuation(loop, v, occ)
            return cost + _stored_expected(cont, succ, prob)
    else:  # the policy's control only: a sweep recomputes 1 / A of an improvement's entries
        C, B = x_chunks.shape[:2]
        pol_chunks = jnp.pad(pol, ((0, 0), (0, C * B - mdp.n_states)), mode="edge").reshape(mdp.steps, C, B)

        def sweep(_, v):
            cont = _continuation(loop, v, occ)
            return jnp.stack([_free(loop, k, cont[k], x_chunks, pol_chunks[k]) for k in range(mdp.steps)])
    if not loop.exact:
        return lax.fori_loop(0, loop.settings.eval_sweeps, sweep, V)
    return _evaluated(sweep, V, loop.settings.tol * (1.0 - mdp.gamma))


@functools.partial(jax.jit, static_argnums=0)
def _run(loop: _Loop, V, pol, r, it, hist, stop_at, occ, model, x_chunks):
    """The loop: iterations continue from ``(V, pol, r, it, hist)`` until ``stop_at`` (a checkpoint's
    boundary, or ``max_iter``) or convergence; returns the same five."""
    settings = loop.settings

    def body(carry):
        V, _, _, it, hist = carry
        q = _q_values(loop, V, occ, model, x_chunks)
        TV, pol = q.min(-1), q.argmin(-1).astype(jnp.int32)
        r = jnp.abs(TV - V).max()
        done = r <= settings.tol
        Vn = _evaluations(loop, TV, pol, occ, model, x_chunks) if settings.eval_sweeps or loop.exact else TV
        # The value the last iteration returns (converged, or at max_iter) is the one its residual
        # was measured at, so that the bound holds for it and the policy is greedy with respect to it.
        V_out = jnp.where(done | (it + 1 >= settings.max_iter), V, Vn)
        return V_out, pol, r, it + 1, hist.at[it].set(r)

    def cond(carry):
        return (carry[3] < stop_at) & (carry[2] > settings.tol)

    return lax.while_loop(cond, body, (V, pol, r, it, hist))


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


def _run_blocks(loop: _Loop, state, args, method, checkpoint, every: int, progress: bool):
    """Runs the compiled loop to the end: in one call, or (with a checkpoint or a progress bar) in
    blocks of ``every`` iterations, each followed by its checkpoint and the bar's update."""
    from tqdm.auto import tqdm

    mdp, settings = loop.mdp, loop.settings
    with tqdm(total=settings.max_iter, initial=int(state[3]), unit="it", desc=f"{method}, {loop.path}",
              disable=not progress, dynamic_ncols=True, leave=False) as bar:
        while True:
            it = int(state[3])
            stop = min(it + every, settings.max_iter) if checkpoint is not None or progress else settings.max_iter
            state = jax.block_until_ready(_run(loop, *state, jnp.int32(stop), *args))
            if checkpoint is not None:
                from gpi_jax.io import mdp_tables

                mdp_tables.write_mdp_checkpoint(checkpoint, mdp, method, settings, state)
            bar.update(int(state[3]) - it)
            bar.set_postfix_str(f"residual {float(state[2]):.3g} (tol {settings.tol:g})")
            if float(state[2]) <= settings.tol or int(state[3]) >= settings.max_iter:
                return state


def _mesh(devices: int | None) -> Mesh | None:
    """A one-axis mesh over ``devices`` local devices (``None``: all); ``None`` for one device."""
    n = jax.local_device_count() if devices is None else integer("devices", devices, 1)
    if n > jax.local_device_count():
        raise ValueError(f"devices={n} but this process has {jax.local_device_count()} local devices")
    return None if n == 1 else Mesh(np.array(jax.local_devices()[:n]), ("states",))


def _placed(mdp: GridMDP, path: str, jdt, chunk: int, mesh: Mesh | None):
    """``(model, x_chunks)``: the stored entries split along the states over the mesh (XLA partitions the
    loop), or the matrix-free path's state chunks, their count a multiple of the mesh's devices."""
    if path == "matrix-free":
        n = 1 if mesh is None else mesh.size
        x_chunks = grid_mdp.chunked_states(mdp, min(chunk, -(-mdp.n_states // n)), jdt, multiple=n)
        pairs = grid_mdp.successors(mdp, 0, x_chunks[0], jdt)  # the user's functions checked on a first chunk
        if not all(bool(jnp.all(jnp.isfinite(a))) for a in pairs[1:]):
            raise ValueError("step, sigma or cost returned non-finite values on the grid's nodes (check them)")
        return None, x_chunks
    model = mdp.stored_model(jdt) if isinstance(mdp, ExplicitMDP) else stored_model(mdp, jdt)
    if mesh is None:
        return model, None
    if mdp.n_states % mesh.size:
        raise ValueError(f"{mdp.n_states} states do not split evenly over {mesh.size} devices; "
                         "choose a divisor of the state count")
    split, entry_split = (NamedSharding(mesh, PartitionSpec(*lead, "states")) for lead in ((None,), (None, None)))
    return jax.device_put(model, StoredModel(succ=entry_split, prob=entry_split, cost=split,
                                             occupied=NamedSharding(mesh, PartitionSpec()))), None


def _checked_path(mdp, path: str | None, dtype: str, checkpoint) -> str:
    """The path the solve takes (by memory when ``None``), after refusing what cannot be solved so."""
    if not isinstance(mdp, (GridMDP, ExplicitMDP)):
        raise TypeError(f"mdp must be a GridMDP or an ExplicitMDP, got {type(mdp).__name__}")
    explicit = isinstance(mdp, ExplicitMDP)
    path = path or ("stored" if explicit else choose_path(mdp, itemsize=np.dtype(dtype).itemsize))
    if path not in PATHS:
        raise ValueError(f"path must be one of {PATHS} or None, got {path!r}")
    if explicit and (path != "stored" or checkpoint is not None):
        raise ValueError("an ExplicitMDP is solved on the stored path without checkpoints (it has no step to "
                         f"recompute, nor the functions a checkpoint records), got path={path!r}, "
                         f"checkpoint={checkpoint!r}")
    if dtype == "float64" and not jax.config.read("jax_enable_x64"):
        raise ValueError("dtype='float64' needs JAX's x64 mode (jax.config.update('jax_enable_x64', True))")
    return path


def solve_mdp(mdp: GridMDP | ExplicitMDP, settings: SolverSettings | None = None, *, path: str | None = None,
              dtype: str = "float32", chunk: int = 16384, policy_iteration: bool = False,
              checkpoint=None, checkpoint_every: int = 50, resume: bool = False,
              devices: int | None = 1, progress: bool = False) -> MDPResult:
    """Solves ``mdp`` by value iteration (``settings.eval_sweeps == 0``), modified policy iteration, or
    policy iteration (``policy_iteration=True``; ``eval_sweeps`` is then unused).

    ``mdp`` is a :class:`~gpi_jax.dp.grid_mdp.GridMDP`, or an :class:`~gpi_jax.dp.explicit_mdp.ExplicitMDP`
    (QuantEcon's ``(R, Q)``; stored path, no checkpoints; its value in its own sense, rewards by default).

    The loop is compiled once per MDP object and settings: a second solve of the same ``mdp`` in the
    process reuses the compiled code and the stored entries' build (JAX's caches).

    Args:
        settings: ``tol``, ``max_iter`` and ``eval_sweeps`` are used (default :data:`DEFAULT_SETTINGS`).
        policy_iteration: evaluate each greedy policy to ``tol (1 - gamma)`` before the next improvement.
        checkpoint: a file the solve state is written to every ``checkpoint_every`` iterations
            (:func:`gpi_jax.io.mdp_tables.write_mdp_checkpoint`, sealed and atomic).
        resume: continue from ``checkpoint`` (refused when it belongs to another MDP or method); the
            result is the one an uninterrupted solve gives.
        devices: local devices the states are split over (``None``: all). Stored: the entries, and XLA
            partitions the loop; matrix-free: the state chunks, each device backing up its own
            (``jax.shard_map``). The table is the same bit for bit.
        path: ``"stored"``, ``"matrix-free"`` or ``None`` (:func:`choose_path` by memory).
        dtype: ``"float32"`` or ``"float64"`` (x64 mode needed).
        chunk: states per matrix-free batch (bounds its peak memory).
        progress: a progress bar on stderr (iterations and residual), updated every
            ``checkpoint_every`` iterations; the table is the same bit for bit.

    Raises:
        ValueError: an unknown path, or non-finite step, sigma or cost values on the nodes.
        FloatingPointError: the value became non-finite.
    """
    settings = settings or DEFAULT_SETTINGS
    path = _checked_path(mdp, path, dtype, checkpoint)
    jdt = jnp.dtype(dtype)
    integer("chunk", chunk, 1)
    integer("checkpoint_every", checkpoint_every, 1)
    mesh = _mesh(devices)
    model, x_chunks = _placed(mdp, path, jdt, chunk, mesh)
    args = (occupied_nodes(mdp, jdt), model, x_chunks)
    method = "policy_iteration" if policy_iteration else settings.method
    state = _start(mdp, settings, method, jdt, checkpoint if resume else None, resume)
    loop = _Loop(mdp=mdp, settings=settings, path=path, dtype=jdt, exact=bool(policy_iteration),
                 mesh=mesh if path == "matrix-free" else None)
    t0 = time.perf_counter()
    _run.lower(loop, *state, jnp.int32(0), *args).compile()  # JAX's cache: a no-op for a compiled loop
    t1 = time.perf_counter()
    V, pol, r, it, hist = _run_blocks(loop, state, args, method, checkpoint, checkpoint_every, progress)
    t2 = time.perf_counter()
    residual, iterations = float(r), int(it)
    if not np.isfinite(residual):
        raise FloatingPointError(f"the value became non-finite (residual {residual}); the costs overflow {dtype}")
    value = np.asarray(V).reshape(mdp.shape)
    return MDPResult(value=-value if isinstance(mdp, ExplicitMDP) and mdp.maximize else value,
                     policy_index=np.asarray(pol).reshape(mdp.shape),
                     converged=residual <= settings.tol, residual=residual,
                     error_bound=residual / (1 - mdp.gamma), iterations=iterations,
                     residual_history=tuple(float(h) for h in np.asarray(hist)[:iterations]), path=path,
                     method=method, compile_seconds=t1 - t0, solve_seconds=t2 - t1)
