"""The tracking problem's solve: its structured backup (:mod:`gpi_jax.dp.backups.tracking`) in the one loop.

The operators, sweep orders, stopping rule and error bound are those of :mod:`gpi_jax.dp.gpi`; the
defaults are :data:`gpi_jax.dp.settings.TRACKING_DEFAULTS` (backward value iteration: a pass
composes the ``T`` steps of the period and contracts by ``gamma^T``). The solver computes in the
model's dtype (see :func:`gpi_jax.build_model`): in float32 a ``tol`` below about ``1e-6`` times
the largest value cannot be reached; float64 removes that limit.
"""

from __future__ import annotations

import dataclasses
import os
from typing import Any

import jax.numpy as jnp

from gpi_jax.dp.backups.tracking import TrackingBackup
from gpi_jax.dp.checkpoint import model_fingerprint
from gpi_jax.dp.gpi import SolveResult, solve
from gpi_jax.dp.horizon import solve_horizon
from gpi_jax.dp.settings import SolverSettings, or_default
from gpi_jax.dp.transitions import TransitionModel
from gpi_jax.problem.inputs import integer

__all__ = ["SolveResult", "SolverSettings", "solve_model"]


def solve_model(model: TransitionModel, settings: SolverSettings | None = None, *, progress: bool = True,
                checkpoint: str | os.PathLike | None = None, checkpoint_every: float = 600.0, resume: bool = False,
                identity: dict[str, Any] | None = None, horizon: int | None = None) -> SolveResult:
    """Solves the discounted tracking problem on the grid (value iteration unless ``eval_sweeps``).

    Args:
        model: from :func:`gpi_jax.build_model`.
        settings: solver knobs; ``None`` fields take :data:`~gpi_jax.dp.settings.TRACKING_DEFAULTS`.
        progress: show a progress bar (passes, residual) on stderr.
        checkpoint: file the solve state is written to (atomically) between passes once
            ``checkpoint_every`` seconds have passed, and when the solve ends unconverged.
        resume: continue from ``checkpoint``; the result equals an uninterrupted solve's.
        identity: fields the checkpoint must match besides the model, the method, the sweep and the
            step functions (the solve CLI passes every Problem and Grid field).
        horizon: ``H`` steps of a finite horizon (``Problem.horizon``): backward induction from a zero
            terminal (:mod:`gpi_jax.dp.horizon`), value ``[H + 1, X, Y, H]``, policy ``[H, X, Y, H]``; no checkpoints.

    Returns:
        The loop's :class:`~gpi_jax.dp.gpi.SolveResult`; its ``record`` holds the step functions'
        names and the model's parameters (``model``), which :func:`gpi_jax.io.tables.save_table` records.

    Raises:
        FloatingPointError: the value became non-finite (nothing is returned, so nothing is saved).
        gpi_jax.dp.checkpoint.CheckpointError: ``resume`` from a checkpoint of another solve.
    """
    settings = or_default(settings)
    backup = TrackingBackup.of(model, settings)
    if horizon is not None:
        if checkpoint is not None or resume:
            raise ValueError(f"a finite horizon is solved in one pass of {horizon} backups, with no checkpoint")
        terminal = jnp.zeros(model.state_cost.shape, model.state_cost.dtype)
        result = solve_horizon(backup, backup.place(model), backup.place(terminal), settings,
                               horizon=integer("horizon", horizon, 1))
        return dataclasses.replace(result, record={**result.record, "model": model.attrs()})
    # The model's fingerprint hashes every kernel array: only a checkpoint needs it.
    ident = dict(identity or {}, model=model_fingerprint(model)) if checkpoint is not None else identity
    result = solve(backup, backup.place(model), settings, progress=progress, checkpoint=checkpoint,
                   checkpoint_every=checkpoint_every, resume=resume, identity=ident)
    return dataclasses.replace(result, record={**result.record, "model": model.attrs()})
