r"""A user's own MDP in the one loop: a :class:`~gpi_jax.dp.grid_mdp.GridMDP` or an explicit ``(R, Q)``.

The operators, sweeps, stopping rule and error bound are those of :mod:`gpi_jax.dp.gpi`; the backup is
:class:`gpi_jax.dp.backups.grid.GridBackup`. Two ways to apply the operator, with the same arithmetic
(each sums the same successor rows alike, :func:`gpi_jax.dp.grid_mdp.row_values`):
**stored** (every entry computed once, :func:`gpi_jax.dp.grid_mdp.stored_model`) where it fits
``memory_fraction`` of the memory available, else **matrix-free** (recomputed in every backup, in
state chunks: no memory for ``P``). An :class:`~gpi_jax.dp.explicit_mdp.ExplicitMDP` (QuantEcon's
``(R, Q)``) takes the stored path.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np

from gpi_jax.dp.backups.grid import GridBackup
from gpi_jax.dp.checkpoint import check_checkpoint_args
from gpi_jax.dp.explicit_mdp import ExplicitMDP
from gpi_jax.dp.gpi import SolveResult, solve
from gpi_jax.dp.grid_mdp import GridMDP
from gpi_jax.dp.horizon import solve_horizon, terminal_values
from gpi_jax.dp.prepared import PATHS, PreparedMDP, choose_path, prepare, stored_bytes
from gpi_jax.dp.settings import SolverSettings, or_default
from gpi_jax.problem.inputs import discount

__all__ = ["PATHS", "MDPResult", "choose_path", "peak_bytes", "solve_mdp", "stored_bytes"]


#: The one result type, under the name this module gave it before (:class:`gpi_jax.dp.gpi.SolveResult`).
MDPResult = SolveResult


def peak_bytes(mdp: GridMDP, path: str, *, itemsize: int = 4, chunk: int = 16384) -> int:
    """Upper estimate of a solve's peak memory [bytes]: the JAX runtime, the value tables, the state-action
    values of one iteration, the policy's entries (``[T, K, S]``, what its evaluation sweeps read), one
    chunk's temporaries (the build's, or every matrix-free backup's) and, stored, the entries."""
    from gpi_jax.dp.memory import RUNTIME_BYTES

    T, S, A, K, N = mdp.steps, mdp.n_states, mdp.n_controls, mdp.n_successors, len(mdp.axes)
    P = mdp.quad_nodes ** len(mdp.noisy_axes())  # quadrature points per pair
    tables = T * S * (5 * itemsize + 8) + T * S * A * 2 * itemsize  # V, TV, occ, cont, history; q and argmin
    B = min(chunk, S)
    per_chunk = B * A * (P * N * 3 * itemsize + K * (8 + 3 * itemsize) + 4 * itemsize)  # points, corners, gathers
    policy_entries = T * S * (K * (4 + itemsize) + itemsize)
    if path == "stored":  # built chunk by chunk into its place (grid_mdp.stored_model): one copy
        return RUNTIME_BYTES + tables + stored_bytes(mdp, itemsize) + 2 * per_chunk + policy_entries
    return RUNTIME_BYTES + tables + 2 * per_chunk + T * S * N * itemsize + policy_entries


def _prepared(mdp, path, dtype: str, chunk: int, devices) -> tuple[PreparedMDP, float]:
    """``(prepared, build seconds)``: ``mdp`` itself when prepared (its path and dtype kept), else built now."""
    if not isinstance(mdp, PreparedMDP):
        prepared = prepare(mdp, path=path, dtype=dtype, chunk=chunk, devices=devices)
        return prepared, prepared.build_seconds
    if (path not in (None, mdp.path)) or dtype not in ("float32", mdp.dtype):
        raise ValueError(f"a prepared MDP is solved on its own path and dtype ({mdp.path!r}, {mdp.dtype!r}), "
                         f"got path={path!r}, dtype={dtype!r}")
    return mdp, 0.0


def _checked(raw, gamma, checkpoint) -> float | None:
    """``gamma`` as a float (or ``None``), after refusing what this MDP cannot be solved with."""
    if isinstance(raw, ExplicitMDP) and checkpoint is not None:
        raise ValueError("an ExplicitMDP is solved on the stored path without checkpoints (it has none of the "
                         f"functions a checkpoint records), got checkpoint={checkpoint!r}")
    horizon = getattr(raw, "horizon", None)
    if horizon and checkpoint is not None:
        raise ValueError(f"a finite horizon is solved in one pass of {horizon} backups, with no checkpoint; "
                         f"got checkpoint={checkpoint!r}")
    return None if gamma is None else discount(gamma, horizon)


def _finite(backup: GridBackup, prepared: PreparedMDP, settings: SolverSettings) -> SolveResult:
    """Backward induction from the MDP's terminal values (:mod:`gpi_jax.dp.horizon`)."""
    raw, jdt = prepared.mdp, jnp.dtype(prepared.dtype)
    terminal = raw.terminal_values(jdt) if isinstance(raw, ExplicitMDP) else terminal_values(raw, jdt)
    return solve_horizon(backup, prepared.data, terminal, settings, horizon=raw.horizon)


def solve_mdp(mdp: GridMDP | ExplicitMDP | PreparedMDP, settings: SolverSettings | None = None, *,
              gamma: float | None = None, path: str | None = None, dtype: str = "float32", chunk: int = 16384,
              checkpoint=None, checkpoint_every: float = 600.0, resume: bool = False,
              progress: bool = False) -> SolveResult:
    """Solves ``mdp`` in the one loop (:mod:`gpi_jax.dp.gpi`) with its grid backup (:mod:`gpi_jax.dp.backups.grid`).

    ``mdp`` is a :class:`~gpi_jax.dp.grid_mdp.GridMDP`, an :class:`~gpi_jax.dp.explicit_mdp.ExplicitMDP`
    (QuantEcon's ``(R, Q)``; stored path, no checkpoints; its value in its own sense, rewards by default),
    or either one prepared (:func:`gpi_jax.prepare`): then nothing is built again, and the result's
    ``build_seconds`` is 0. Value iteration (``eval_sweeps=0``), modified policy iteration or policy
    iteration (``policy_iteration=True``), backward or synchronous sweeps, the residual or the span
    rule: fields of ``settings``, whose ``None`` fields take :data:`~gpi_jax.dp.settings.MDP_DEFAULTS`.
    An MDP with a ``horizon`` is solved by backward induction instead (:mod:`gpi_jax.dp.horizon`): value
    ``[H + 1, *S]`` (stage ``H`` the terminal), policy ``[H, *S]``, exact for the model.

    Args:
        settings: ``tol``, ``max_iter``, ``eval_sweeps``, ``policy_iteration``, ``sweep``, ``stopping``,
            ``devices`` (local devices the states are split over, ``None``: all; a prepared MDP keeps
            its own). Stored: the entries, and XLA partitions the loop; matrix-free: the state chunks,
            each device backing up its own (``jax.shard_map``). The table is the same bit for bit.
        gamma: a discount in ``(0, 1)`` in place of the MDP's (the entries do not depend on it).
        path: ``"stored"``, ``"matrix-free"`` or ``None`` (:func:`choose_path` by memory); with a prepared
            MDP, ``None`` or its own.
        dtype: ``"float32"`` or ``"float64"`` (x64 mode needed); with a prepared MDP, its own.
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
    settings = or_default(settings)
    check_checkpoint_args(checkpoint, checkpoint_every)  # before the build, not at the first write
    gamma = _checked(getattr(mdp, "mdp", mdp), gamma, checkpoint)
    prepared, built = _prepared(mdp, path, dtype, chunk, settings.devices)
    raw = prepared.mdp
    explicit = isinstance(raw, ExplicitMDP)
    if explicit:
        raw.check_overflow(np.dtype(prepared.dtype), gamma or raw.gamma)
    backup = GridBackup(mdp=raw, path=prepared.path, dtype_name=prepared.dtype,
                        mesh=prepared.mesh if prepared.path == "matrix-free" else None, explicit=explicit,
                        discount=gamma)
    if raw.horizon:
        result = _finite(backup, prepared, settings)
    else:
        result = solve(backup, prepared.data, settings, progress=progress, checkpoint=checkpoint,
                       checkpoint_every=checkpoint_every, resume=resume)
    result = dataclasses.replace(result, build_seconds=built)
    if explicit and raw.maximize:
        result = dataclasses.replace(result, value=-result.value)
    return result
