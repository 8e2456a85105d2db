"""Tracking tables in the one table format (:mod:`gpi_jax.io.format`): the tracking kind, saved and loaded.

:func:`load_table` is the one loader: it reads a table of any kind, with every check of
:func:`gpi_jax.io.format.read_table`; a tracking table also gets its :class:`Problem` and
:class:`Grid` rebuilt from its records and checked against its arrays. ``docs/table-format.md``
specifies the layout.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from gpi_jax.dp.grid import Grid
from gpi_jax.io.files import policy_index_dtype, table_bytes
from gpi_jax.io.format import (
    FORMAT_VERSION,
    Table,
    TableError,
    TableKind,
    read_table,
    solver_record,
    stage_policy,
    write_table,
)
from gpi_jax.io.records import (
    GROUPS,
    MODEL_ATTRS,
    RecordError,
    check_lacking,
    check_records,
    cost_record,
    problem_digest,
    tracking_records,
)
from gpi_jax.io.seal import check_seal
from gpi_jax.problem import Problem, RecordedCost, RecordedFunction
from gpi_jax.problem.obstacles import from_record

if TYPE_CHECKING:
    from gpi_jax.dp.gpi import SolveResult

__all__ = ["FORMAT_VERSION", "MODEL_ATTRS", "TRACKING", "Table", "TableError", "check_table",
           "cost_record", "default_table_path", "load_table", "policy_index_dtype", "problem_digest",
           "save_table", "stage_axes", "stored_digest", "table_bytes", "table_kinds",
           "table_mismatch"]


def default_table_path(grid: Grid, digest: str) -> Path:
    """``tables/gpi_t100_x41_y41_th41c_v11_w21_<digest[:8]>.h5``: the grid's shape and the problem's digest."""
    th = f"th{grid.nth}" + ("" if grid.uniform_theta else "c" if grid.theta_nodes is None else "u")
    return Path("tables") / f"gpi_t{grid.nt}_x{grid.nx}_y{grid.ny}_{th}_v{grid.nv}_w{grid.nw}_{digest[:8]}.h5"


def stored_digest(path: str | os.PathLike) -> str | None:
    """The problem digest a table file records (``None`` if it is not a readable table of this format)."""
    import h5py

    try:
        check_seal(Path(path), TableError)
        with h5py.File(path, "r") as f:
            val = f.attrs.get("digest")
    except Exception:  # noqa: BLE001 - anything unreadable records no digest
        return None
    return val.decode() if isinstance(val, bytes) else (str(val) if val is not None else None)


def save_table(path: str | os.PathLike, problem: Problem, grid: Grid, result: SolveResult,
               *, extra_solver_attrs: dict[str, Any] | None = None, compression: str | None = None,
               force: bool = False, collision_probability=None) -> Path:
    """Writes a tracking solve's result atomically and sealed (:func:`gpi_jax.io.format.write_table`); returns the path.

    Raises:
        ValueError: a result of the wrong shape or with non-finite values, or a target that may not be
            replaced (``force`` replaces a regular file that is not a table).
        OSError: not enough free space for the table (checked before writing).
    """
    records, digest = tracking_records(problem, grid, result)
    return write_table(path, kind=TRACKING.name, value=result.value,
                       policy_index=stage_policy(result.policy_index, problem.horizon),
                       controls=grid.controls(problem), axes=stage_axes(problem, grid),
                       residual_history=result.residual_history,
                       records=records, solver=solver_record(result, **(extra_solver_attrs or {})), digest=digest,
                       compression=compression, force=force, collision_probability=collision_probability)


def stage_axes(problem: Problem, grid: Grid) -> tuple[np.ndarray, ...]:
    """A table's axes: the grid's, its stages ``0 .. T-1`` or, for a finite horizon, ``0 .. H``."""
    axes = grid.axes()
    return axes if problem.horizon is None else (np.arange(problem.horizon + 1), *axes[1:])


def table_kinds() -> dict[str, TableKind]:
    """Every kind :func:`load_table` reads, by name."""
    from gpi_jax.io.mdp_tables import GRID_MDP

    return {TRACKING.name: TRACKING, GRID_MDP.name: GRID_MDP}


def load_table(path: str | os.PathLike, *, kind: str | None = None, allow_unconverged: bool = False) -> Table:
    """Reads a table of any kind (or of ``kind`` only); raises :class:`TableError` naming the problem.

    Every check of :func:`gpi_jax.io.format.read_table` is made, then a tracking table's records
    (:func:`gpi_jax.io.records.check_records`), its axes and controls against the rebuilt grid, and
    that the solve converged (``allow_unconverged=True`` reads a table that did not).
    """
    kinds = table_kinds()
    if kind is not None:
        if kind not in kinds:
            raise ValueError(f"kind must be one of {sorted(kinds)} or None, got {kind!r}")
        kinds = {kind: kinds[kind]}
    return read_table(path, kinds, allow_unconverged=allow_unconverged)


def _tracking_records(rec: dict[str, dict[str, Any]], shape: tuple[int, ...], controls_shape: tuple[int, ...],
                      where: str) -> dict[str, Any]:
    """The tracking kind's record check, before any array is read: ``{"problem", "grid"}``."""
    try:
        check_lacking(rec)
        problem, grid = _problem_and_grid(rec, where)
        want = tuple(len(a) for a in stage_axes(problem, grid))
        if shape != want or controls_shape != (grid.n_controls, 2):
            raise TableError(f"{where}: value {shape} and controls {controls_shape} do not match the grid's "
                             f"{want} and ({grid.n_controls}, 2)")
        check_records(problem, grid, rec)
    except RecordError as exc:
        raise TableError(f"{where} {exc}") from None
    return {"problem": problem, "grid": grid}


def _tracking_arrays(table: Table, where: str) -> None:
    for name, a, b in zip(("t", "x", "y", "theta"), table.axes, stage_axes(table.problem, table.grid), strict=True):
        if not np.array_equal(a, b):
            raise TableError(f"{where}: axes of {name} do not match the grid attributes")
    if not np.array_equal(table.controls, table.grid.controls(table.problem)):
        raise TableError(f"{where}: controls do not match the grid and the control bounds")


#: The tracking problem's kind: records ``problem``, ``cost``, ``grid``, ``model``; axes ``t, x, y, theta``.
TRACKING = TableKind(name="tracking", groups=GROUPS, check_records=_tracking_records, check_arrays=_tracking_arrays)


def _problem_and_grid(rec: dict[str, dict[str, Any]], where: str) -> tuple[Problem, Grid]:
    problem_attrs, grid_attrs, cost = dict(rec["problem"]), dict(rec["grid"]), rec["cost"]
    try:
        problem_attrs["obstacles"] = tuple(from_record(r) for r in json.loads(str(problem_attrs["obstacles"])))
    except (ValueError, TypeError, AttributeError) as exc:
        raise TableError(f"{where} holds an invalid obstacles record: {exc}") from None
    problem_attrs["track"] = tuple(tuple(p) for p in np.reshape(problem_attrs["track"], (-1, 3)).tolist()) or None
    for name in ("motion", "sigma"):  # a user function is known by its record only
        if isinstance(problem_attrs.get(name), str) and problem_attrs[name].startswith("user:"):
            problem_attrs[name] = RecordedFunction(problem_attrs[name], name)
    kind = str(cost["kind"])
    problem_attrs["cost"] = RecordedCost(kind, str(cost.get("digest", ""))) if kind.startswith("user:") else kind
    grid_attrs["theta_nodes"] = tuple(np.ravel(grid_attrs.get("theta_nodes", []))) or None
    try:
        problem, grid = Problem(**problem_attrs), Grid(**grid_attrs)
        grid.check(problem)
    except (TypeError, ValueError) as exc:
        raise TableError(f"{where} holds an invalid problem or grid: {exc}") from None
    return problem, grid


def _summary(a: Any) -> str:
    """A value as a message shows it: small ones whole, arrays by shape and digest."""
    arr = np.asarray(a, dtype=float)
    if arr.size <= 6:
        return str(a)
    return f"array {list(arr.shape)} sha256 {hashlib.sha256(np.ascontiguousarray(arr).tobytes()).hexdigest()[:12]}"


def _differs(name: str, a: Any, b: Any) -> str:
    """``"name: table A vs B"``, arrays summarised with their first differing index."""
    first = ""
    arr_a, arr_b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    if arr_a.shape == arr_b.shape and arr_a.size > 6:
        first = f" (first difference at index {tuple(int(i) for i in np.argwhere(arr_a != arr_b)[0])})"
    return f"{name}: table {_summary(a)} vs {_summary(b)}{first}"


def _text_summary(text: Any) -> str:
    """A recorded text (a motion's name, the obstacles' record) short enough for one line."""
    text = str(text)
    if len(text) <= 80:
        return repr(text)
    return f"text of {len(text)} characters sha256 {hashlib.sha256(text.encode()).hexdigest()[:12]}"


def table_mismatch(table: Table, problem: Problem) -> list[str]:
    """The fields on which ``problem`` differs from the one ``table`` was solved for (empty: it matches).

    Every :class:`Problem` field is compared; the cost through its record (kind, parameters and, for
    a user cost, its fingerprint on the table's grid). Arrays (a track) are named by their shape, a
    digest and the first index that differs, never written out whole.
    """
    out = []
    mine_attrs, table_attrs = problem.as_attrs(), table.problem.as_attrs()
    for name in mine_attrs:
        a, b = table_attrs.get(name), mine_attrs[name]
        if isinstance(a, str) or isinstance(b, str):
            if a != b:
                out.append(f"{name}: table {_text_summary(a)} vs {_text_summary(b)}")
            continue
        if a.shape == b.shape and np.array_equal(a, b):
            continue
        ta, tb = getattr(table.problem, name), getattr(problem, name)
        out.append(_differs(name, ta, tb) if ta is not None and tb is not None
                   else f"{name}: table {_summary(ta) if ta is not None else None} vs "
                        f"{_summary(tb) if tb is not None else None}")
    mine = cost_record(problem, table.state_axes if problem.cost_name.startswith("user:") else None)
    for key in sorted(set(mine) | set(table.cost)):
        if key == "digest" and not mine["kind"].startswith("user:"):
            continue  # built-in costs are identified by their parameters
        a, b = table.cost.get(key), mine.get(key)
        same = a == b if isinstance(a, str) or isinstance(b, str) or a is None or b is None else \
            np.array_equal(np.asarray(a, dtype=float), np.asarray(b, dtype=float))
        if not same:
            out.append(f"cost {key}: table {a} vs {b}" if key != "digest"
                       else "cost digest: the user cost's values on the grid differ")
    return out


def check_table(table: Table, problem: Problem) -> None:
    """Raises :class:`TableError` naming every field on which ``problem`` differs from the table's."""
    diff = table_mismatch(table, problem)
    if diff:
        raise TableError(f"table {table.path!r} was solved for another problem: {'; '.join(diff)}")
