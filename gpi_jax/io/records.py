"""What a table records beside its arrays: groups of attributes for the problem, cost, grid, model and solver.

The layout is ``docs/table-format.md``'s: one HDF5 group per record (``problem``, ``cost``,
``grid``, ``model``, ``solver``, ``versions``), each holding its fields as attributes, and at the
root ``format_version``, ``created`` and ``digest`` (:func:`problem_digest`). Reading checks each
record on its own and against the others.
"""

from __future__ import annotations

import dataclasses
import datetime
import hashlib
import json
import math
from typing import TYPE_CHECKING, Any

import numpy as np

from gpi_jax.dp.grid import Grid
from gpi_jax.dp.kernels import MAX_QUAD_NODES
from gpi_jax.problem import Problem, state_cost

if TYPE_CHECKING:
    from gpi_jax.dp.gpi import SolveResult

__all__ = ["FORMAT_VERSION", "GROUPS", "MODEL_ATTRS", "RecordError", "check_records", "cost_record",
           "problem_digest", "read_records", "write_records"]

#: 2: the cost is recorded and the heading axis may be non-uniform. 3: the file is sealed; the policy
#: index is the smallest unsigned type. 4: the transition model's parameters are recorded; a track's
#: poses too. 5: each record is an HDF5 group with attributes (``f["problem"].attrs``), and the root
#: holds ``digest``, which identifies the problem and grid.
#: 6: the problem records its motion (a name, or a user function's fingerprint), a noise function's
#: fingerprint and its obstacles as shape records (text); the model records whether it is coupled.
FORMAT_VERSION = 6
#: The record groups, in the order they are written.
GROUPS = ("problem", "cost", "grid", "model", "solver", "versions")
#: ``model`` attributes every table has (:meth:`gpi_jax.dp.transitions.TransitionModel.attrs`).
MODEL_ATTRS = ("quad_nodes", "dtype", "truncated_mass", "widths", "pad")
_REQUIRED_SOLVER_ATTRS = ("method", "sweep", "eval_sweeps", "passes", "residual", "converged", "tol")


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
    record = {"problem": {k: _jsonable(v) for k, v in problem.as_attrs().items()},
              "cost": {k: _jsonable(v) for k, v in cost.items()},
              "grid": {f.name: _jsonable(getattr(grid, f.name)) for f in dataclasses.fields(grid)}}
    return hashlib.sha256(json.dumps(record, sort_keys=True).encode()).hexdigest()


def _versions() -> dict[str, str]:
    from importlib.metadata import version

    return {name: version(dist) for name, dist in
            (("gpi_jax", "gpi-jax"), ("jax", "jax"), ("numpy", "numpy"), ("h5py", "h5py"))}


def write_records(f, problem: Problem, grid: Grid, result: SolveResult, extra: dict[str, Any] | None) -> None:
    """The root attributes and one group of attributes per record (see the module docstring)."""
    f.attrs["format_version"] = FORMAT_VERSION
    f.attrs["created"] = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
    cost = cost_record(problem, grid.axes()[1:])
    f.attrs["digest"] = problem_digest(problem, grid, cost)
    grid_rec = {}
    for fld in dataclasses.fields(grid):
        val = getattr(grid, fld.name)
        if fld.name == "theta_nodes":  # None (a generated axis) is stored as no nodes
            val = np.asarray(val if val is not None else [], dtype=float)
        grid_rec[fld.name] = val if isinstance(val, str) else np.asarray(val)
    s = result.settings
    solver = {"method": s.method, "sweep": s.sweep, "eval_sweeps": s.eval_sweeps, "passes": result.iterations,
              "residual": result.residual, "converged": result.converged, "tol": s.tol,
              "max_iter": s.max_iter, "error_bound": result.error_bound,
              "solve_seconds": result.solve_seconds, "compile_seconds": result.compile_seconds,
              "improve": result.record["improve"], **(extra or {})}
    records = {"problem": problem.as_attrs(),
               "cost": {k: v if isinstance(v, str) else np.asarray(v, dtype=float) for k, v in cost.items()},
               "grid": grid_rec, "model": result.record["model"], "solver": solver, "versions": _versions()}
    for name in GROUPS:
        group = f.create_group(name)
        for key, val in records[name].items():
            group.attrs[key] = val


def _plain(attrs) -> dict[str, Any]:
    out = {}
    for key, val in attrs.items():
        if isinstance(val, np.ndarray):
            val = val.tolist()
        elif isinstance(val, np.generic):
            val = val.item()
        elif isinstance(val, bytes):
            val = val.decode("utf-8", "replace")
        out[key] = val
    return out


def read_records(f) -> dict[str, dict[str, Any]]:
    """Every record group's attributes as plain Python values; :class:`RecordError` if one is missing or lacking."""
    import h5py

    out = {}
    for name in GROUPS:
        group = f.get(name, getlink=True)
        if not isinstance(group, h5py.HardLink) or not isinstance(f[name], h5py.Group):
            raise RecordError(f"lacks the {name} group")
        out[name] = _plain(f[name].attrs)
    if "kind" not in out["cost"] or "R" not in out["cost"]:
        raise RecordError("lacks the cost attributes kind and R")
    for label, names in (("problem", [fl.name for fl in dataclasses.fields(Problem) if fl.name != "cost"]),
                         ("grid", [fl.name for fl in dataclasses.fields(Grid)]),
                         ("solver", _REQUIRED_SOLVER_ATTRS), ("model", MODEL_ATTRS)):
        lacking = [n for n in names if n not in out[label]]
        if lacking:
            raise RecordError(f"lacks {label} attribute(s) {', '.join(lacking)}")
    return out


def _is_int(val: Any, lo: int, hi: int) -> bool:
    return isinstance(val, (int, np.integer)) and not isinstance(val, bool) and lo <= val <= hi


def check_records(problem: Problem, grid: Grid, records: dict[str, dict[str, Any]]) -> None:
    """Raises :class:`RecordError` unless the model, cost and solver records are valid and agree with the rest.

    The model's widths and padding must be the ones its quadrature order gives on this problem and
    grid (a changed ``quad_nodes`` would silently change the lookahead policy), the cost record the
    problem's own, and ``converged`` must agree with ``residual <= tol``.
    """
    model = records["model"]
    if not _is_int(model["quad_nodes"], 1, MAX_QUAD_NODES):
        raise RecordError(f"model/quad_nodes is {model['quad_nodes']!r}, expected an integer in [1, {MAX_QUAD_NODES}]")
    if model["dtype"] not in ("float32", "float64"):
        raise RecordError(f"model/dtype is {model['dtype']!r}, expected 'float32' or 'float64'")
    from gpi_jax.dp.transitions import widths_and_padding
    from gpi_jax.problem import RecordedFunction

    if isinstance(problem.motion, RecordedFunction) or isinstance(problem.sigma, RecordedFunction):
        return _check_cost_and_solver(problem, records)  # the user's functions are not here to rebuild the kernels
    widths, pad = widths_and_padding(problem, grid, int(model["quad_nodes"]))
    want = {"widths": widths, "pad": list(pad)}
    for key, val in want.items():
        if list(np.ravel(model[key])) != val:
            raise RecordError(f"model/{key} is {model[key]}, but quad_nodes = {model['quad_nodes']} on this "
                              f"problem and grid gives {val}")
    _check_cost_and_solver(problem, records)


def _check_cost_and_solver(problem: Problem, records: dict[str, dict[str, Any]]) -> None:
    solver, cost = records["solver"], records["cost"]
    mine = cost_record(problem)
    for key, val in mine.items():
        if key != "kind" and not np.array_equal(np.asarray(cost.get(key), dtype=float), np.asarray(val, dtype=float)):
            raise RecordError(f"cost/{key} is {cost.get(key)} but problem records {val}")
    residual, tol, converged = solver["residual"], solver["tol"], solver["converged"]
    if not isinstance(converged, (bool, np.bool_, int)):
        raise RecordError(f"solver/converged is {converged!r}, expected a bool")
    try:
        residual, tol = float(residual), float(tol)
    except (TypeError, ValueError):
        raise RecordError(f"solver/residual {residual!r} and solver/tol {tol!r} must be numbers") from None
    if not (math.isfinite(tol) and tol > 0 and residual >= 0) or bool(converged) != (residual <= tol):
        raise RecordError(f"solver/converged = {bool(converged)} disagrees with residual {residual} and tol {tol}")
