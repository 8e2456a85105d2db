"""The tracking kind's records in a table: groups of attributes for the problem, cost, grid and model.

The layout is ``docs/table-format.md``'s: one HDF5 group per record (:data:`GROUPS`), each holding
its fields as attributes, beside the ``solver`` and ``versions`` records every kind has
(:mod:`gpi_jax.io.format`); the root ``digest`` is :func:`problem_digest`. Reading checks each
record on its own and against the others.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from typing import TYPE_CHECKING, Any

import numpy as np

from gpi_jax.dp.grid import Grid
from gpi_jax.dp.kernels import MAX_QUAD_NODES
from gpi_jax.problem import Problem, state_cost

if TYPE_CHECKING:
    from gpi_jax.dp.gpi import SolveResult

__all__ = ["GROUPS", "MODEL_ATTRS", "RecordError", "check_lacking", "check_records", "cost_record",
           "problem_digest", "records_digest", "tracking_records"]

#: The record groups, in the order they are written.
GROUPS = ("problem", "cost", "grid", "model")
#: ``model`` attributes every table has (:meth:`gpi_jax.dp.transitions.TransitionModel.attrs`).
MODEL_ATTRS = ("quad_nodes", "dtype", "truncated_mass", "widths", "pad")


class RecordError(ValueError):
    """A record that is missing, malformed or inconsistent (wrapped in a ``TableError`` by the loader)."""


def cost_record(problem: Problem, grid_axes: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
                ) -> dict[str, Any]:
    """What a table records of the cost: kind, its parameters and, on the grid, a fingerprint.

    Args:
        grid_axes: ``(x [X], y [Y], theta [H])`` node coordinates; with them the record holds
            ``digest``, a SHA-256 of the state cost on every node (float64), which identifies a
            user cost by its values.

    Returns:
        ``{"kind", "w_pos", "w_head", "smoothing", "Q", "q", "R"[, "digest"]}`` (only the
        parameters the kind uses, plus ``R``).
    """
    rec: dict[str, Any] = {"kind": problem.cost_name, "R": problem.R}
    if problem.cost == "norm":
        rec.update(w_pos=problem.w_pos, w_head=problem.w_head, smoothing=problem.smoothing)
    elif problem.cost == "quadratic":
        rec.update(Q=problem.Q, q=problem.q)
    if grid_axes is not None:
        x, y, th = (np.asarray(a, dtype=float) for a in grid_axes)
        vals = np.asarray(state_cost(problem, x[:, None, None], y[None, :, None], th[None, None, :], np), float)
        vals = np.ascontiguousarray(np.broadcast_to(vals, (x.size, y.size, th.size)))
        rec["digest"] = hashlib.sha256(vals.tobytes()).hexdigest()
    return rec


def _jsonable(val: Any) -> Any:
    return np.asarray(val).tolist() if isinstance(val, (np.ndarray, np.generic, tuple)) else val


def problem_digest(problem: Problem, grid: Grid, cost: dict[str, Any] | None = None) -> str:
    """SHA-256 (hex) of the problem record, the cost record on the grid, and the grid: which problem a table solves.

    Args:
        cost: ``cost_record(problem, grid.axes()[1:])`` when the caller has it (it evaluates the cost on every node).
    """
    cost = cost if cost is not None else cost_record(problem, grid.axes()[1:])
    return records_digest({"problem": problem.as_attrs(), "cost": cost,
                           "grid": {f.name: getattr(grid, f.name) for f in dataclasses.fields(grid)}})


def records_digest(records: dict[str, dict[str, Any]]) -> str:
    """SHA-256 (hex) of record groups (name -> attributes; arrays and tuples as lists), as a table's root ``digest``."""
    plain = {name: {k: _jsonable(v) for k, v in rec.items()} for name, rec in records.items()}
    return hashlib.sha256(json.dumps(plain, sort_keys=True).encode()).hexdigest()


def tracking_records(problem: Problem, grid: Grid, result: SolveResult) -> tuple[dict[str, dict[str, Any]], str]:
    """``(records, digest)``: the tracking kind's record groups (module docstring) and :func:`problem_digest`."""
    cost = cost_record(problem, grid.axes()[1:])
    grid_rec = {}
    for fld in dataclasses.fields(grid):
        val = getattr(grid, fld.name)
        if fld.name == "theta_nodes":  # None (a generated axis) is stored as no nodes
            val = np.asarray(val if val is not None else [], dtype=float)
        grid_rec[fld.name] = val if isinstance(val, str) else np.asarray(val)
    records = {"problem": problem.as_attrs(),
               "cost": {k: v if isinstance(v, str) else np.asarray(v, dtype=float) for k, v in cost.items()},
               "grid": grid_rec, "model": {**result.record["model"], "improve": result.record["improve"]}}
    return records, problem_digest(problem, grid, cost)


def check_lacking(records: dict[str, dict[str, Any]]) -> None:
    """Raises :class:`RecordError` if a tracking record lacks a field its reader needs."""
    if "kind" not in records["cost"] or "R" not in records["cost"]:
        raise RecordError("lacks the cost attributes kind and R")
    optional = ("cost", "horizon")  # the cost has its own record; no horizon is recorded as none
    for label, names in (("problem", [fl.name for fl in dataclasses.fields(Problem) if fl.name not in optional]),
                         ("grid", [fl.name for fl in dataclasses.fields(Grid)]), ("model", MODEL_ATTRS)):
        lacking = [n for n in names if n not in records[label]]
        if lacking:
            raise RecordError(f"lacks {label} attribute(s) {', '.join(lacking)}")


def _is_int(val: Any, lo: int, hi: int) -> bool:
    return isinstance(val, (int, np.integer)) and not isinstance(val, bool) and lo <= val <= hi


def check_records(problem: Problem, grid: Grid, records: dict[str, dict[str, Any]]) -> None:
    """Raises :class:`RecordError` unless the model and cost records are valid and agree with the rest.

    The model's widths and padding must be the ones its quadrature order gives on this problem and
    grid (a changed ``quad_nodes`` would silently change the lookahead policy), and the cost record
    the problem's own.
    """
    model = records["model"]
    if not _is_int(model["quad_nodes"], 1, MAX_QUAD_NODES):
        raise RecordError(f"model/quad_nodes is {model['quad_nodes']!r}, expected an integer in [1, {MAX_QUAD_NODES}]")
    if model["dtype"] not in ("float32", "float64"):
        raise RecordError(f"model/dtype is {model['dtype']!r}, expected 'float32' or 'float64'")
    from gpi_jax.dp.transitions import widths_and_padding
    from gpi_jax.problem import RecordedFunction

    if isinstance(problem.motion, RecordedFunction) or isinstance(problem.sigma, RecordedFunction):
        return _check_cost(problem, records)  # the user's functions are not here to rebuild the kernels
    widths, pad = widths_and_padding(problem, grid, int(model["quad_nodes"]))
    want = {"widths": widths, "pad": list(pad)}
    for key, val in want.items():
        if list(np.ravel(model[key])) != val:
            raise RecordError(f"model/{key} is {model[key]}, but quad_nodes = {model['quad_nodes']} on this "
                              f"problem and grid gives {val}")
    _check_cost(problem, records)


def _check_cost(problem: Problem, records: dict[str, dict[str, Any]]) -> None:
    cost = records["cost"]
    for key, val in cost_record(problem).items():
        if key != "kind" and not np.array_equal(np.asarray(cost.get(key), dtype=float), np.asarray(val, dtype=float)):
            raise RecordError(f"cost/{key} is {cost.get(key)} but problem records {val}")
