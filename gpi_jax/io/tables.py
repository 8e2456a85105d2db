"""Value and policy tables in HDF5: written atomically and sealed, loaded and validated.

The file layout (datasets, attributes, the seal, what is refused) is specified in
``docs/table-format.md``; :data:`FORMAT_VERSION` is its version.

Each file is sealed (:mod:`gpi_jax.io.seal`: a digest of its bytes in the HDF5 user block), and
:func:`load_table` checks the seal before HDF5 parses anything. Files are written to a temporary
file in the target folder, sealed and renamed into place, so a reader never sees a half-written
table.
"""

from __future__ import annotations

import dataclasses
import datetime
import functools
import os
import tempfile
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from gpi_jax.dp.grid import Grid
from gpi_jax.io.seal import USERBLOCK, check_seal, seal
from gpi_jax.problem import Problem, RecordedCost, state_cost

if TYPE_CHECKING:
    from gpi_jax.dp.solver import SolveResult

__all__ = ["Table", "save_table", "load_table", "TableError", "FORMAT_VERSION", "table_mismatch", "check_table",
           "cost_record", "policy_index_dtype", "MODEL_ATTRS"]

#: 2: the cost is recorded (``cost/<key>``) and the heading axis may be non-uniform.
#: 3: the file is sealed by a digest in its user block; ``policy_index`` is the smallest unsigned type;
#: the greedy ``(v, w)`` is not stored twice (``Table.policy`` is ``controls[policy_index]``).
#: 4: the transition model's parameters (``model/<field>``: quadrature nodes, kernel widths, padding,
#: dtype, truncated mass) are written by :func:`save_table` itself; ``problem/track`` holds the reference
#: poses of a track (none for the Lissajous curve).
FORMAT_VERSION = 4
#: ``model/<field>`` attributes every table has (:meth:`gpi_jax.dp.transitions.TransitionModel.attrs`).
MODEL_ATTRS = ("quad_nodes", "dtype", "truncated_mass", "widths", "pad")
_DATASETS = ("value", "policy_index", "controls", "residual_history",
             "axes/t", "axes/x", "axes/y", "axes/theta")
_REQUIRED_SOLVER_ATTRS = ("method", "sweep", "eval_sweeps", "passes", "residual", "converged", "tol")


class TableError(ValueError):
    """A table file that cannot be used: missing, truncated, corrupt, wrong format, incomplete or inconsistent."""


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
    import hashlib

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


def policy_index_dtype(n_controls: int) -> np.dtype:
    """The smallest unsigned integer type that holds ``n_controls - 1``."""
    return np.dtype(np.min_scalar_type(max(n_controls - 1, 0)))


@dataclasses.dataclass(frozen=True)
class Table:
    """A loaded table.

    Attributes:
        value: ``[T, X, Y, H]`` float32.
        policy_index: ``[T, X, Y, H]`` unsigned integers into ``controls`` (:func:`policy_index_dtype`).
        controls: ``[A, 2]``.
        residual_history: ``[passes]``.
        axes: ``(t [T], x [X], y [Y], theta [H])``.
        problem: the problem it was solved for (a user cost is a :class:`gpi_jax.problem.RecordedCost`).
        grid: the grid it was solved on.
        cost: the cost record (:func:`cost_record` on the table's grid).
        model: the transition model's parameters (:data:`MODEL_ATTRS`).
        solver: solver figures (method, passes, residual, converged, ...).
        versions: package versions that wrote it.
        created: creation time (ISO 8601).
        path: where it was read from.
    """

    value: np.ndarray  # [T, X, Y, H]
    policy_index: np.ndarray  # [T, X, Y, H]
    controls: np.ndarray  # [A, 2]
    residual_history: np.ndarray  # [passes]
    axes: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]
    problem: Problem
    grid: Grid
    cost: dict[str, Any]
    model: dict[str, Any]
    solver: dict[str, Any]
    versions: dict[str, str]
    created: str
    path: str

    @functools.cached_property
    def policy(self) -> np.ndarray:
        """``[T, X, Y, H, 2]`` float32, the greedy ``(v, w)``: ``controls[policy_index]``."""
        return np.take(self.controls.astype(np.float32), self.policy_index, axis=0)


def _versions() -> dict[str, str]:
    from importlib.metadata import version

    return {name: version(dist) for name, dist in
            (("gpi_jax", "gpi-jax"), ("jax", "jax"), ("numpy", "numpy"), ("h5py", "h5py"))}


def _write_attrs(f, problem: Problem, grid: Grid, result: SolveResult, extra: dict[str, Any] | None) -> None:
    """The format version, creation time, versions, problem, cost record, grid and solver attributes."""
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
    for name, val in result.model.items():
        f.attrs[f"model/{name}"] = val
    s = result.settings
    solver = {"method": s.method, "sweep": s.sweep, "eval_sweeps": s.eval_sweeps, "passes": result.passes,
              "residual": result.residual, "converged": result.converged, "tol": s.tol,
              "max_iter": s.max_iter, "error_bound": result.error_bound,
              "wall_seconds": result.wall_seconds, "compile_seconds": result.compile_seconds,
              "improve": result.improve}
    solver.update(extra or {})
    for name, val in solver.items():
        f.attrs[f"solver/{name}"] = val


def save_table(path: str | os.PathLike, problem: Problem, grid: Grid, result: SolveResult,
               *, extra_solver_attrs: dict[str, Any] | None = None, compression: str | None = None) -> Path:
    """Writes a solve result atomically; returns the final path.

    ``value`` and ``policy_index`` are chunked per step ``k`` and written one step at a time, so
    no second full copy of either is made; ``compression="gzip"`` compresses those chunks (the
    policy index compresses well, the values little; reading and writing get slower).
    """
    if compression not in (None, "gzip", "lzf"):
        raise ValueError(f"compression must be None, 'gzip' or 'lzf', got {compression!r}")
    import h5py

    path = Path(path)
    value, policy = np.asarray(result.value), np.asarray(result.policy)
    if value.shape != grid.shape or policy.shape != grid.shape:
        raise ValueError(f"result value {value.shape} and policy {policy.shape} must both have the grid's shape "
                         f"{grid.shape}")
    if not np.all(np.isfinite(value)):
        raise ValueError("result value holds non-finite entries; a table of them is refused (nothing written)")
    path.parent.mkdir(parents=True, exist_ok=True)
    controls = grid.controls(problem)
    _remove_stale_temporaries(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.{os.getpid()}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        with h5py.File(tmp, "w", userblock_size=USERBLOCK) as f:
            _write_attrs(f, problem, grid, result, extra_solver_attrs)
            for name, arr, dtype in (("value", value, np.float32),
                                     ("policy_index", policy, policy_index_dtype(len(controls)))):
                ds = f.create_dataset(name, shape=grid.shape, dtype=dtype, chunks=(1,) + grid.shape[1:],
                                      compression=compression)
                for k in range(grid.nt):  # one step's slab at a time: no full converted copy
                    ds[k] = arr[k].astype(dtype, copy=False)
            f.create_dataset("controls", data=controls)
            f.create_dataset("residual_history", data=np.asarray(result.residual_history, dtype=np.float64))
            for name, ax in zip(("t", "x", "y", "theta"), grid.axes(), strict=True):
                f.create_dataset(f"axes/{name}", data=ax)
        seal(Path(tmp))
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp's 0600 would make every table private
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def _remove_stale_temporaries(path: Path) -> None:
    """Deletes temporary files of earlier writes of ``path`` whose process is gone (killed mid-write)."""
    for tmp in path.parent.glob(f".{path.name}.*.tmp"):
        pid = tmp.name[len(path.name) + 2:].split(".", 1)[0]
        if not pid.isdigit():
            continue
        try:
            os.kill(int(pid), 0)  # still running: its write may be in progress
        except ProcessLookupError:
            tmp.unlink(missing_ok=True)
        except PermissionError:
            pass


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


def load_table(path: str | os.PathLike, *, allow_unconverged: bool = False) -> Table:
    """Reads a table; raises :class:`TableError` naming the problem if the file is unusable.

    Everything is checked: the seal (the digest of the file's bytes), every dataset's dtype and
    shape against the grid, the axes against the grid, finite values, policy indices in range, the
    problem and grid attributes through the validation of :class:`Problem` and :class:`Grid`, and
    that the solve converged (``allow_unconverged=True`` reads a table that did not).
    """
    import h5py

    path = Path(path)
    if not path.is_file():
        raise TableError(f"table file {str(path)!r} does not exist")
    check_seal(path, TableError)
    try:
        f = h5py.File(path, "r")
    except Exception as exc:  # noqa: BLE001 - h5py raises several kinds on a damaged file
        raise TableError(f"table file {str(path)!r} is not a readable HDF5 file "
                         f"(truncated or corrupt?): {exc}") from None
    try:
        with f:
            return _load_open(f, path, allow_unconverged)
    except TableError:
        raise
    except Exception as exc:  # noqa: BLE001 - a damaged file fails in many places; all are the file's fault
        raise TableError(f"table file {str(path)!r} could not be read (corrupt?): "
                         f"{type(exc).__name__}: {exc}") from None


def _load_open(f, path: Path, allow_unconverged: bool) -> Table:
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
    model = _attrs_with_prefix(f.attrs, "model/")
    cost = _attrs_with_prefix(f.attrs, "cost/")
    if "kind" not in cost or "R" not in cost:
        raise TableError(f"table file {str(path)!r} lacks the cost attributes cost/kind and cost/R")
    for label, fields, have in (("problem", dataclasses.fields(Problem), problem_attrs),
                                ("grid", dataclasses.fields(Grid), grid_attrs)):
        lacking = [fl.name for fl in fields if fl.name not in have and fl.name != "cost"]
        if lacking:
            raise TableError(f"table file {str(path)!r} lacks {label} attribute(s) {', '.join(lacking)}")
    for label, names, have in (("solver", _REQUIRED_SOLVER_ATTRS, solver), ("model", MODEL_ATTRS, model)):
        lacking = [name for name in names if name not in have]
        if lacking:
            raise TableError(f"table file {str(path)!r} lacks {label} attribute(s) {', '.join(lacking)}")
    try:
        data = {name: f[name][()] for name in _DATASETS}
    except OSError as exc:
        raise TableError(f"table file {str(path)!r} could not be read (truncated?): {exc}") from None
    versions = _attrs_with_prefix(f.attrs, "versions/")
    created = str(f.attrs.get("created", ""))
    problem_attrs["obstacles"] = tuple(tuple(o) for o in np.reshape(problem_attrs["obstacles"], (-1, 3)).tolist())
    problem_attrs["track"] = tuple(tuple(p) for p in np.reshape(problem_attrs["track"], (-1, 3)).tolist()) or None
    kind = str(cost["kind"])
    problem_attrs["cost"] = RecordedCost(kind, str(cost.get("digest", ""))) if kind.startswith("user:") else kind
    grid_attrs["theta_nodes"] = tuple(np.ravel(grid_attrs.get("theta_nodes", []))) or None
    try:
        problem = Problem(**problem_attrs)
        grid = Grid(**grid_attrs)
    except (TypeError, ValueError) as exc:
        raise TableError(f"table file {str(path)!r} holds an invalid problem or grid: {exc}") from None
    _check_contents(path, problem, grid, data, solver, allow_unconverged)
    return Table(
        value=data["value"], policy_index=data["policy_index"], controls=data["controls"],
        residual_history=data["residual_history"],
        axes=(data["axes/t"], data["axes/x"], data["axes/y"], data["axes/theta"]),
        problem=problem, grid=grid, cost=cost, model=model, solver=solver, versions=versions, created=created,
        path=str(path),
    )


def _check_contents(path: Path, problem: Problem, grid: Grid, data: dict[str, np.ndarray], solver: dict[str, Any],
                    allow_unconverged: bool) -> None:
    """Raises :class:`TableError` unless the datasets are what the grid and the problem imply."""
    where = f"table file {str(path)!r}"
    try:
        grid.check(problem)
    except ValueError as exc:
        raise TableError(f"{where}: {exc}") from None
    S, A = grid.shape, grid.n_controls
    want = {"value": (np.float32, S), "policy_index": (policy_index_dtype(A), S),
            "controls": (np.float64, (A, 2))}
    for name, (dtype, shape) in want.items():
        arr = data[name]
        if arr.dtype != dtype or arr.shape != shape:
            raise TableError(f"{where}: dataset {name} is {arr.dtype} {arr.shape}, expected "
                             f"{np.dtype(dtype)} {shape} for its grid")
    for name, ax in zip(("t", "x", "y", "theta"), grid.axes(), strict=True):
        if not np.array_equal(data[f"axes/{name}"], ax):
            raise TableError(f"{where}: axes/{name} does not match the grid attributes")
    if not np.array_equal(data["controls"], grid.controls(problem)):
        raise TableError(f"{where}: controls do not match the grid and the control bounds")
    if not np.all(np.isfinite(data["value"])):
        raise TableError(f"{where}: dataset value holds non-finite values")
    idx = data["policy_index"]
    if idx.max() >= A:
        raise TableError(f"{where}: policy_index outside [0, {A}) (got up to {idx.max()})")
    if not isinstance(solver.get("converged"), (bool, np.bool_, int)):
        raise TableError(f"{where}: solver/converged is {solver.get('converged')!r}, expected a bool")
    if not bool(solver["converged"]) and not allow_unconverged:
        raise TableError(f"{where}: the solve did not converge (residual {solver.get('residual')}); "
                         "pass allow_unconverged=True to use it anyway")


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
        if a is None and b is None:
            continue
        if (a is None) != (b is None) or not np.array_equal(np.asarray(a, dtype=float), np.asarray(b, dtype=float)):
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
