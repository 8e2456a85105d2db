"""Value and policy tables in HDF5 (format contract in the README).

Layout of a table file (all readable with plain ``h5py``)::

    value          float32 [T, X, Y, H]     V(k, ex, ey, eth)
    policy         float32 [T, X, Y, H, 2]  greedy (v, w)
    policy_index   int32   [T, X, Y, H]     index into controls
    controls       float64 [A, 2]           (v, w) per control index
    residual_history float64 [passes]       Bellman residual per improvement pass
    axes/t, axes/x, axes/y, axes/theta      node coordinates
    attrs: format_version, problem/<field>, grid/<field>, solver/<field>,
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
from gpi_jax.problem import Problem
from gpi_jax.solver import SolveResult

__all__ = ["Table", "save_table", "load_table", "TableError", "FORMAT_VERSION"]

FORMAT_VERSION = 1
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
        problem: the problem it was solved for.
        grid: the grid it was solved on.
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
            for fld in dataclasses.fields(grid):
                val = getattr(grid, fld.name)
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
        if int(version) != FORMAT_VERSION:
            raise TableError(f"table file {str(path)!r} has format version {int(version)}; "
                             f"this gpi_jax reads version {FORMAT_VERSION}")
        missing = [name for name in _DATASETS if name not in f]
        if missing:
            raise TableError(f"table file {str(path)!r} lacks dataset(s) {', '.join(missing)}")
        problem_attrs = _attrs_with_prefix(f.attrs, "problem/")
        grid_attrs = _attrs_with_prefix(f.attrs, "grid/")
        solver = _attrs_with_prefix(f.attrs, "solver/")
        for label, fields, have in (("problem", dataclasses.fields(Problem), problem_attrs),
                                    ("grid", dataclasses.fields(Grid), grid_attrs)):
            lacking = [fl.name for fl in fields if fl.name not in have]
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
    problem = Problem(**problem_attrs)
    grid = Grid(**grid_attrs)
    expected = grid.shape
    if data["value"].shape != expected or data["policy_index"].shape != expected \
            or data["policy"].shape != expected + (2,):
        raise TableError(f"table file {str(path)!r}: dataset shapes {data['value'].shape} do not match "
                         f"its grid {expected}")
    return Table(
        value=data["value"], policy=data["policy"], policy_index=data["policy_index"], controls=data["controls"],
        residual_history=data["residual_history"],
        axes=(data["axes/t"], data["axes/x"], data["axes/y"], data["axes/theta"]),
        problem=problem, grid=grid, solver=solver, versions=versions, created=created, path=str(path),
    )
