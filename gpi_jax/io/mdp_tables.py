"""Grid-MDP tables in the one table format (:mod:`gpi_jax.io.format`): the ``grid_mdp`` kind.

Beside the arrays every table has (``value [T, n1, ..., nN]``, ``axes/0`` the stages ``0 .. T-1``; a
finite horizon's ``T = H + 1``, its terminal stage's policy the last decision stage's,
``axes/1 .. axes/N`` the MDP's axes), the kind records one group, ``mdp``: ``gamma``, ``steps``,
``periodic``, ``quad_nodes``, ``collision_cost``, ``sigma`` or a noise function's fingerprint, and
``step``, ``cost``, ``free``, SHA-256 fingerprints of the user's functions on a fixed sample of
nodes and every control. The functions themselves cannot be stored: :func:`load_mdp_table` takes the
:class:`GridMDP` and refuses one whose fingerprints, axes, controls or parameters differ, naming the
field.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from gpi_jax.dp.backups.grid import mdp_record
from gpi_jax.dp.gpi import SolveResult
from gpi_jax.dp.grid_mdp import GridMDP
from gpi_jax.io.format import Table, TableError, TableKind, read_table, solver_record, stage_policy, write_table
from gpi_jax.io.records import records_digest

__all__ = ["GRID_MDP", "MDPTable", "check_mdp", "load_mdp_policy", "load_mdp_table", "save_mdp_table"]

#: A loaded grid-MDP table is a :class:`gpi_jax.io.format.Table` of kind ``"grid_mdp"``.
MDPTable = Table


def save_mdp_table(path: str | os.PathLike, mdp: GridMDP, result, *, force: bool = False,
                   compression: str | None = None) -> Path:
    """Writes ``result`` (a :class:`gpi_jax.MDPResult`) of ``mdp`` atomically, sealed; returns the path.

    Raises:
        ValueError: a result of the wrong shape, with non-finite values, indices outside the controls or
            a ``converged`` that contradicts its ``tol``; a target that may not be replaced.
        OSError: not enough free space for the file (checked before anything is created).
    """
    if not isinstance(mdp, GridMDP):
        raise TypeError(f"mdp must be a GridMDP, got {type(mdp).__name__}")
    if not isinstance(result, SolveResult):
        raise TypeError(f"result must be the SolveResult of solve_mdp(mdp), got {type(result).__name__}")
    solved = (getattr(result, "record", None) or {}).get("gamma", mdp.gamma)
    if float(solved) != float(mdp.gamma):  # solve_mdp(..., gamma=) on a prepared MDP: the table must say so
        raise ValueError(f"the result was solved at gamma={solved}, the MDP's is {mdp.gamma}: save it with "
                         f"dataclasses.replace(mdp, gamma={solved})")
    record = mdp_record(mdp)
    stages = mdp.steps + (mdp.horizon is not None)
    axes = (np.arange(stages, dtype=np.float64), *(np.asarray(ax, dtype=np.float64) for ax in mdp.axes))
    policy = stage_policy(result.policy_index, mdp.horizon)
    return write_table(path, kind=GRID_MDP.name, value=result.value, policy_index=policy,
                       controls=mdp.controls, axes=axes, residual_history=result.residual_history,
                       records={"mdp": record}, solver=solver_record(result), digest=records_digest({"mdp": record}),
                       compression=compression, force=force)


def _mdp_records(rec: dict[str, dict[str, Any]], shape: tuple[int, ...], _controls_shape: tuple[int, ...],
                 where: str) -> dict[str, Any]:
    """The ``mdp`` record against the declared shape, before any array is read."""
    mdp = rec["mdp"]
    steps, periodic = mdp.get("steps"), mdp.get("periodic")
    if not (isinstance(steps, int) and not isinstance(steps, bool) and 1 <= steps <= 10**6):
        raise TableError(f"{where}: the mdp record's steps is {steps!r}, expected an integer in [1, 1e6]")
    if not (isinstance(periodic, list) and 1 <= len(periodic) <= 4):
        raise TableError(f"{where}: the mdp record's periodic is {periodic!r}, expected 1 to 4 flags (one per axis)")
    stages = steps + (1 if mdp.get("horizon") else 0)  # a finite horizon's terminal stage
    if shape != (stages, *shape[1:]) or len(shape) != len(periodic) + 1:
        raise TableError(f"{where}: value {shape} disagrees with the mdp record's {stages} stages and "
                         f"{len(periodic)} axes")
    return {}


def _mdp_arrays(table: Table, where: str) -> None:
    if not np.array_equal(table.axes[0], np.arange(len(table.axes[0]))):
        raise TableError(f"{where}: axes/0 holds {table.axes[0].tolist()}, expected the stages 0 .. T-1")


#: The grid MDP's kind: records ``mdp``; axes the stages, then the MDP's own.
GRID_MDP = TableKind(name="grid_mdp", groups=("mdp",), check_records=_mdp_records, check_arrays=_mdp_arrays)


def load_mdp_table(path: str | os.PathLike, mdp: GridMDP | None = None, *,
                   allow_unconverged: bool = False) -> Table:
    """Reads and checks a grid-MDP table; with ``mdp``, refuses one solved for another MDP (naming the field).

    Every check of :func:`gpi_jax.io.format.read_table` is made (the seal, storage in the file itself,
    declared dtypes and shapes before any read, finite values, indices in range, ``converged``
    against ``residual <= tol``).

    Raises:
        TableError: a missing, unsealed, damaged or tampered file, another format or kind, a missing
            record or dataset, shapes or dtypes that disagree with the axes, non-finite values, indices out
            of range, a solve that did not converge, or a mismatch with ``mdp``.
    """
    table = read_table(path, {GRID_MDP.name: GRID_MDP}, allow_unconverged=allow_unconverged)
    if mdp is not None:
        check_mdp(table, mdp)
    return table


def check_mdp(table: Table, mdp: GridMDP) -> None:
    """Raises :class:`TableError` naming every field on which ``mdp`` differs from the one ``table`` was solved for."""
    if not isinstance(mdp, GridMDP):
        raise TypeError(f"a grid-MDP table is used with its GridMDP, got {type(mdp).__name__}")
    diff = _mismatch(table.state_axes, table.controls, table.mdp, mdp)
    if diff:
        raise TableError(f"table file {table.path!r} was solved for another MDP: {'; '.join(diff)}")


def _mismatch(axes, controls, rec: dict[str, Any], mdp: GridMDP) -> list[str]:
    """The fields on which ``mdp`` differs from the recorded axes, controls and ``mdp`` record."""
    pairs = enumerate(zip(axes, mdp.axes, strict=False))
    diff = [f"axes[{i}]" for i, (a, b) in pairs if not np.array_equal(a, b)]
    if len(axes) != len(mdp.axes):
        diff.append(f"axes: {len(axes)} in the table, {len(mdp.axes)} in the MDP")
    if controls.shape != mdp.controls.shape or not np.array_equal(controls, mdp.controls):
        diff.append("controls")
    for key, val in mdp_record(mdp).items():
        a, b = rec.get(key), val
        same = a == b if isinstance(b, str) or isinstance(a, str) else np.array_equal(np.asarray(a), np.asarray(b))
        if not same:
            diff.append(f"{key}: table {a} vs {b if not isinstance(b, np.ndarray) else b.tolist()}")
    return diff


def load_mdp_policy(path: str | os.PathLike, mdp: GridMDP, mode: str = "lookup"):
    """The table's policy as a controller of ``mdp`` (:class:`gpi_jax.control.policy.TablePolicy`), checked."""
    from gpi_jax.control.policy import TablePolicy

    return TablePolicy(load_mdp_table(path, mdp), mode, problem=mdp)
