"""Value and policy tables in HDF5 (format contract in the README).

Layout of a table file (all readable with plain ``h5py``)::

    value          float32 [T, X, Y, H]     V(k, ex, ey, eth)
    policy         float32 [T, X, Y, H, 2]  greedy (v, w)
    policy_index   int32   [T, X, Y, H]     index into controls
    controls       float64 [A, 2]           (v, w) per control index
    residual_history float64 [passes]       Bellman residual per improvement pass
    axes/t, axes/x, axes/y, axes/theta      node coordinates
    attrs: format_version, problem/<field>, cost/<key>, grid/<field>, solver/<field>,
           versions (gpi_jax, jax, numpy, h5py), created (ISO 8601, UTC)

Files are written to a temporary file in the target folder and renamed into
place, so a reader never sees a half-written table.
"""

from __future__ import annotations

import dataclasses
import datetime
import os
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from gpi_jax.grid import Grid
from gpi_jax.problem import Problem, RecordedCost, cost_record
from gpi_jax.solver import SolveResult

__all__ = ["Table", "save_table", "load_table", "TableError", "FORMAT_VERSION", "table_mismatch", "check_table"]

#: 2: the cost is recorded (``cost/<key>``) and the heading axis may be non-uniform.
FORMAT_VERSION = 2
_DATASETS = ("value", "policy", "policy_index", "controls", "residual_history",
             "axes/t", "axes/x", "axes/y", "axes/theta")
_REQUIRED_SOLVER_ATTRS = ("method", "sweep", "eval_sweeps", "passes", "residual", "converged", "tol")


class TableError(ValueError):
    """A table file that cannot be used: missing, truncated, wrong format or incomplete."""


@dataclasses.dataclass(frozen=True)
class Table:
    """A loaded table.

    Attributes:
        value: ``[T, X, Y, H]`` float32.
        policy: ``[T, X, Y, H, 2]`` float32, greedy ``(v, w)``.
        policy_index: ``[T, X, Y, H]`` int32 into ``controls``.
        controls: ``[A, 2]``.
        residual_history: ``[passes]``.
        axes: ``(t [T], x [X], y [Y], theta [H])``.
        problem: the problem it was solved for (a user cost is a :class:`gpi_jax.problem.RecordedCost`).
        grid: the grid it was solved on.
        cost: the cost record (:func:`gpi_jax.problem.cost_record` on the table's grid).
        solver: solver figures (method, passes, residual, converged, ...).
        versions: package versions that wrote it.
        created: creation time (ISO 8601).
        path: where it was read from.
    """

    value: np.ndarray  # [T, X, Y, H]
    policy: np.ndarray  # [T, X, Y, H, 2]
    policy_index: np.ndarray  # [T, X, Y, H]
    controls: np.ndarray  # [A, 2]
    residual_history: np.ndarray  # [passes]
    axes: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]
    problem: Problem
    grid: Grid
    cost: dict[str, Any]
    solver: dict[str, Any]
    versions: dict[str, str]
    created: str
    path: str


def _versions() -> dict[str, str]:
    import h5py
    import jax

    import gpi_jax

    return {"gpi_jax": gpi_jax.__version__, "jax": jax.__version__, "numpy": np.__version__, "h5py": h5py.__version__}


def save_table(path: str | os.PathLike, problem: Problem, grid: Grid, result: SolveResult,
               *, extra_solver_attrs: dict[str, Any] | None = None) -> Path:
    """Writes a solve result atomically; returns the final path."""
    import h5py

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    controls = grid.controls(problem)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        with h5py.File(tmp, "w") as f:
            f.attrs["format_version"] = FORMAT_VERSION
            f.attrs["created"] = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
            for name, val in _versions().items():
                f.attrs[f"versions/{name}"] = val
            for name, val in problem.as_attrs().items():
                f.attrs[f"problem/{name}"] = val
            for name, val in cost_record(problem, grid.axes()[1:]).items():
                f.attrs[f"cost/{name}"] = val if isinstance(val, str) else np.asarray(val, dtype=float)
            for fld in dataclasses.fields(grid):
                val = getattr(grid, fld.name)
                if fld.name == "theta_nodes":  # None (a generated axis) is stored as no nodes
                    val = np.asarray(val if val is not None else [], dtype=float)
                f.attrs[f"grid/{fld.name}"] = val if isinstance(val, str) else np.asarray(val)
            s = result.settings
            solver = {"method": s.method, "sweep": s.sweep, "eval_sweeps": s.eval_sweeps, "passes": result.passes,
                      "residual": result.residual, "converged": result.converged, "tol": s.tol,
                      "max_iter": s.max_iter, "error_bound": result.error_bound,
                      "wall_seconds": result.wall_seconds, "compile_seconds": result.compile_seconds}
            solver.update(extra_solver_attrs or {})
            for name, val in solver.items():
                f.attrs[f"solver/{name}"] = val
            f.create_dataset("value", data=result.value.astype(np.float32))
            f.create_dataset("policy_index", data=result.policy.astype(np.int32))
            f.create_dataset("policy", data=controls[result.policy].astype(np.float32))
            f.create_dataset("controls", data=controls)
            f.create_dataset("residual_history", data=np.asarray(result.residual_history, dtype=np.float64))
            for name, ax in zip(("t", "x", "y", "theta"), grid.axes(), strict=True):
                f.create_dataset(f"axes/{name}", data=ax)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def _attrs_with_prefix(attrs, prefix: str) -> dict[str, Any]:
    out = {}
    for key, val in attrs.items():
        if key.startswith(prefix):
            if isinstance(val, np.ndarray):
                val = val.tolist()
            elif isinstance(val, np.generic):
                val = val.item()
            out[key[len(prefix):]] = val
    return out


def load_table(path: str | os.PathLike) -> Table:
    """Reads a table; raises :class:`TableError` naming the problem if the file is unusable."""
    import h5py

    path = Path(path)
    if not path.is_file():
        raise TableError(f"table file {str(path)!r} does not exist")
    try:
        f = h5py.File(path, "r")
    except OSError as exc:
        raise TableError(f"table file {str(path)!r} is not a readable HDF5 file "
                         f"(truncated or corrupt?): {exc}") from None
    with f:
        version = f.attrs.get("format_version")
        if version is None:
            raise TableError(f"table file {str(path)!r} has no format_version attribute; not a gpi_jax table")
        if not (np.ndim(version) == 0 and float(version) == FORMAT_VERSION):
            raise TableError(f"table file {str(path)!r} has format version {version}; this gpi_jax reads "
                             f"version {FORMAT_VERSION} (older tables do not record their cost: solve again)")
        missing = [name for name in _DATASETS if name not in f]
        if missing:
            raise TableError(f"table file {str(path)!r} lacks dataset(s) {', '.join(missing)}")
        problem_attrs = _attrs_with_prefix(f.attrs, "problem/")
        grid_attrs = _attrs_with_prefix(f.attrs, "grid/")
        solver = _attrs_with_prefix(f.attrs, "solver/")
        cost = _attrs_with_prefix(f.attrs, "cost/")
        if "kind" not in cost or "R" not in cost:
            raise TableError(f"table file {str(path)!r} lacks the cost attributes cost/kind and cost/R")
        for label, fields, have in (("problem", dataclasses.fields(Problem), problem_attrs),
                                    ("grid", dataclasses.fields(Grid), grid_attrs)):
            lacking = [fl.name for fl in fields if fl.name not in have and fl.name != "cost"]
            if lacking:
                raise TableError(f"table file {str(path)!r} lacks {label} attribute(s) {', '.join(lacking)}")
        lacking = [name for name in _REQUIRED_SOLVER_ATTRS if name not in solver]
        if lacking:
            raise TableError(f"table file {str(path)!r} lacks solver attribute(s) {', '.join(lacking)}")
        try:
            data = {name: f[name][()] for name in _DATASETS}
        except OSError as exc:
            raise TableError(f"table file {str(path)!r} could not be read (truncated?): {exc}") from None
        versions = _attrs_with_prefix(f.attrs, "versions/")
        created = str(f.attrs.get("created", ""))
    problem_attrs["obstacles"] = tuple(tuple(o) for o in np.reshape(problem_attrs["obstacles"], (-1, 3)).tolist())
    kind = str(cost["kind"])
    problem_attrs["cost"] = RecordedCost(kind, str(cost.get("digest", ""))) if kind.startswith("user:") else kind
    grid_attrs["theta_nodes"] = tuple(np.ravel(grid_attrs.get("theta_nodes", []))) or None
    try:
        problem = Problem(**problem_attrs)
        grid = Grid(**grid_attrs)
    except (TypeError, ValueError) as exc:
        raise TableError(f"table file {str(path)!r} holds an invalid problem or grid: {exc}") from None
    expected = grid.shape
    if data["value"].shape != expected or data["policy_index"].shape != expected \
            or data["policy"].shape != expected + (2,):
        raise TableError(f"table file {str(path)!r}: dataset shapes {data['value'].shape} do not match "
                         f"its grid {expected}")
    return Table(
        value=data["value"], policy=data["policy"], policy_index=data["policy_index"], controls=data["controls"],
        residual_history=data["residual_history"],
        axes=(data["axes/t"], data["axes/x"], data["axes/y"], data["axes/theta"]),
        problem=problem, grid=grid, cost=cost, solver=solver, versions=versions, created=created, path=str(path),
    )


def table_mismatch(table: Table, problem: Problem) -> list[str]:
    """The fields on which ``problem`` differs from the one ``table`` was solved for (empty: it matches).

    Every :class:`Problem` field is compared; the cost through its record (kind, parameters and, for
    a user cost, its fingerprint on the table's grid).
    """
    out = []
    for fld in dataclasses.fields(Problem):
        if fld.name == "cost":
            continue
        a, b = getattr(table.problem, fld.name), getattr(problem, fld.name)
        if not np.array_equal(np.asarray(a, dtype=float), np.asarray(b, dtype=float)):
            out.append(f"{fld.name}: table {a} vs {b}")
    mine = cost_record(problem, table.axes[1:] if problem.cost_name.startswith("user:") else None)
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
