r"""A user's own MDP in the one loop: a :class:`~gpi_jax.dp.grid_mdp.GridMDP` or an explicit ``(R, Q)``.

The operators, sweeps, stopping rule and error bound are those of :mod:`gpi_jax.dp.gpi`; the backup is
:class:`gpi_jax.dp.backups.grid.GridBackup`. Two ways to apply the operator, with the same arithmetic
(each accumulates the same successor entries in the same order, :func:`gpi_jax.dp.grid_mdp.expected`):
**stored** (every entry computed once, :func:`gpi_jax.dp.grid_mdp.stored_model`) where it fits
``memory_fraction`` of the memory available, else **matrix-free** (recomputed in every backup, in
state chunks: no memory for ``P``). An :class:`~gpi_jax.dp.explicit_mdp.ExplicitMDP` (QuantEcon's
``(R, Q)``) takes the stored path.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh

from gpi_jax.dp import grid_mdp
from gpi_jax.dp.backups.grid import GridBackup, stored_sharding
from gpi_jax.dp.explicit_mdp import ExplicitMDP
from gpi_jax.dp.gpi import SolveResult, solve
from gpi_jax.dp.grid_mdp import GridMDP, occupied_nodes, stored_model
from gpi_jax.dp.settings import SolverSettings
from gpi_jax.dp.user_checks import check_functions
from gpi_jax.problem.inputs import integer

__all__ = ["MDPResult", "choose_path", "peak_bytes", "solve_mdp", "stored_bytes"]

PATHS = ("stored", "matrix-free")


#: The one result type, under the name this module gave it before (:class:`gpi_jax.dp.gpi.SolveResult`).
MDPResult = SolveResult


def stored_bytes(mdp: GridMDP, itemsize: int = 4) -> int:
    """Bytes the stored successor entries take (indices and probabilities, plus the costs)."""
    pairs = mdp.steps * mdp.n_states * mdp.n_controls
    return pairs * (mdp.n_successors * (4 + itemsize) + itemsize)


def peak_bytes(mdp: GridMDP, path: str, *, itemsize: int = 4, chunk: int = 16384) -> int:
    """Upper estimate of a solve's peak memory [bytes]: the JAX runtime, the value tables, the state-action
    values of one iteration and either the stored entries or one matrix-free chunk's temporaries and the
    policy's entries (``[T, K, S]``, what its evaluation sweeps read)."""
    from gpi_jax.dp.memory import RUNTIME_BYTES

    T, S, A, K, N = mdp.steps, mdp.n_states, mdp.n_controls, mdp.n_successors, len(mdp.axes)
    P = mdp.quad_nodes ** len(mdp.noisy_axes())  # quadrature points per pair
    tables = T * S * (5 * itemsize + 8) + T * S * A * 2 * itemsize  # V, TV, occ, cont, history; q and argmin
    if path == "stored":
        # built chunk by chunk on the device, laid out per step, then stacked: three copies at the peak
        return RUNTIME_BYTES + tables + stored_bytes(mdp, itemsize) * 3
    B = min(chunk, S)
    per_chunk = B * A * (P * N * 3 * itemsize + K * (8 + 3 * itemsize) + 4 * itemsize)  # points, corners, gathers
    policy_entries = T * S * (K * (4 + itemsize) + itemsize)
    return RUNTIME_BYTES + tables + 2 * per_chunk + T * S * N * itemsize + policy_entries


def choose_path(mdp: GridMDP, *, memory_fraction: float = 0.25, itemsize: int = 4) -> str:
    """``"stored"`` where the successor entries fit ``memory_fraction`` of the memory available, else matrix-free."""
    from gpi_jax.dp.memory import available_bytes

    return "stored" if stored_bytes(mdp, itemsize) <= memory_fraction * available_bytes() else "matrix-free"


def _mesh(devices: int | None) -> Mesh | None:
    """A one-axis mesh over ``devices`` local devices (``None``: all); ``None`` for one device."""
    n = jax.local_device_count() if devices is None else integer("devices", devices, 1)
    if n > jax.local_device_count():
        raise ValueError(f"devices={n} but this process has {jax.local_device_count()} local devices")
    return None if n == 1 else Mesh(np.array(jax.local_devices()[:n]), ("states",))


def _placed(mdp, path: str, jdt, chunk: int, mesh: Mesh | None):
    """The loop's data: the stored entries (split along the states over the mesh: XLA partitions the
    loop), or the matrix-free path's state chunks (their count a multiple of the mesh's devices) and
    the occupancy."""
    occ = occupied_nodes(mdp, jdt) if not isinstance(mdp, ExplicitMDP) else None
    if path == "matrix-free":
        n = 1 if mesh is None else mesh.size
        x_chunks = grid_mdp.chunked_states(mdp, min(chunk, -(-mdp.n_states // n)), jdt, multiple=n)
        return x_chunks, occ
    model = mdp.stored_model(jdt) if isinstance(mdp, ExplicitMDP) else stored_model(mdp, jdt)
    if mesh is None:
        return model
    pad = -mdp.n_states % mesh.size  # rows of state 0's successors, never read back: the mesh splits evenly
    if pad:
        def padded(a, axis):
            return jnp.pad(a, [(0, pad) if i == axis else (0, 0) for i in range(a.ndim)])

        model = dataclasses.replace(model, succ=padded(model.succ, 2), prob=padded(model.prob, 2),
                                    cost=padded(model.cost, 1))
    return jax.device_put(model, stored_sharding(mesh))


@functools.lru_cache(maxsize=32)
def _checked_functions(mdp: GridMDP, dtype: str) -> None:
    """The user's functions checked on every node once per MDP object and dtype (a second solve of the same
    MDP, as a warm benchmark or a sweep over ``tol`` runs it, does not pay for the check again)."""
    check_functions(mdp, jnp.dtype(dtype))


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
              dtype: str = "float32", chunk: int = 16384, checkpoint=None, checkpoint_every: float = 600.0,
              resume: bool = False, progress: bool = False) -> SolveResult:
    """Solves ``mdp`` in the one loop (:mod:`gpi_jax.dp.gpi`) with its grid backup (:mod:`gpi_jax.dp.backups.grid`).

    ``mdp`` is a :class:`~gpi_jax.dp.grid_mdp.GridMDP`, or an :class:`~gpi_jax.dp.explicit_mdp.ExplicitMDP`
    (QuantEcon's ``(R, Q)``; stored path, no checkpoints; its value in its own sense, rewards by default).
    Value iteration (``eval_sweeps=0``), modified policy iteration or policy iteration
    (``policy_iteration=True``), backward or synchronous sweeps: fields of ``settings``, whose ``None``
    fields take :data:`~gpi_jax.dp.settings.MDP_DEFAULTS` (backward passes for a time-periodic MDP).

    The loop is compiled once per MDP object and settings: a second solve of the same ``mdp`` in the
    process reuses the compiled code and the stored entries' build (JAX's caches).

    Args:
        settings: ``tol``, ``max_iter``, ``eval_sweeps``, ``policy_iteration``, ``sweep``, ``devices``.
            ``devices``: local devices the states are split over (``None``: all). Stored: the entries,
            and XLA partitions the loop; matrix-free: the state chunks, each device backing up its own
            (``jax.shard_map``). The table is the same bit for bit.
        path: ``"stored"``, ``"matrix-free"`` or ``None`` (:func:`choose_path` by memory).
        dtype: ``"float32"`` or ``"float64"`` (x64 mode needed).
        chunk: states per matrix-free batch (bounds its peak memory).
        checkpoint: a file the solve state is written to (:mod:`gpi_jax.dp.checkpoint`, atomic) once
            ``checkpoint_every`` seconds have passed, and when the solve ends unconverged.
        resume: continue from ``checkpoint`` (refused when it belongs to another MDP or method); the
            result is the one an uninterrupted solve gives.
        progress: a progress bar on stderr (iterations and residual); the table is the same bit for bit.

    Raises:
        ValueError, TypeError: an unknown path, or user functions that fail
            :func:`gpi_jax.dp.user_checks.check_functions` on the nodes (checked once per MDP object).
        FloatingPointError: the value became non-finite.
    """
    settings = settings or SolverSettings()
    path = _checked_path(mdp, path, dtype, checkpoint)
    jdt = jnp.dtype(dtype)
    integer("chunk", chunk, 1)
    mesh = _mesh(settings.devices)
    explicit = isinstance(mdp, ExplicitMDP)
    if not explicit:
        _checked_functions(mdp, jdt.name)
    data = _placed(mdp, path, jdt, chunk, mesh)
    backup = GridBackup(mdp=mdp, path=path, dtype_name=jdt.name, mesh=mesh if path == "matrix-free" else None,
                        explicit=explicit)
    result = solve(backup, data, settings, progress=progress, checkpoint=checkpoint,
                   checkpoint_every=checkpoint_every, resume=resume)
    if explicit and mdp.maximize:
        result = dataclasses.replace(result, value=-result.value)
    return result
