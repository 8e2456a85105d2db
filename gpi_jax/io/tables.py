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
import functools
import hashlib
import json
import os
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from gpi_jax.dp.grid import Grid
from gpi_jax.io.files import check_free_space, check_target, policy_index_dtype, sealed_hdf5, table_bytes
from gpi_jax.io.records import (
    FORMAT_VERSION,
    MODEL_ATTRS,
    RecordError,
    check_records,
    cost_record,
    problem_digest,
    read_records,
    write_records,
)
from gpi_jax.io.seal import check_seal
from gpi_jax.problem import Problem, RecordedCost, RecordedFunction
from gpi_jax.problem.obstacles import from_record

if TYPE_CHECKING:
    from gpi_jax.dp.solver import SolveResult

__all__ = ["Table", "save_table", "load_table", "TableError", "FORMAT_VERSION", "table_mismatch", "check_storage",
           "check_table", "cost_record", "default_table_path", "policy_index_dtype", "MODEL_ATTRS", "problem_digest",
           "read_hdf5", "stored_digest", "table_bytes"]

_DATASETS = ("value", "policy_index", "controls", "residual_history",
             "axes/t", "axes/x", "axes/y", "axes/theta")


class TableError(ValueError):
    """A table file that cannot be used: missing, truncated, corrupt, wrong format, incomplete or inconsistent."""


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
               force: bool = False) -> Path:
    """Writes a solve result atomically; returns the final path.

    ``value`` and ``policy_index`` are chunked per step ``k`` and written one step at a time, so
    no second full copy of either is made; ``compression="gzip"`` compresses those chunks (the
    policy index compresses well, the values little; reading and writing get slower).

    Raises:
        ValueError: a result of the wrong shape or with non-finite values, or a target that may not
            be replaced (:func:`check_target`; ``force`` replaces a regular file that is not a table).
        OSError: not enough free space for the table (checked before writing).
    """
    if compression not in (None, "gzip", "lzf"):
        raise ValueError(f"compression must be None, 'gzip' or 'lzf', got {compression!r}")
    path = Path(path)
    value, policy = np.asarray(result.value), np.asarray(result.policy_index)
    if value.shape != grid.shape or policy.shape != grid.shape:
        raise ValueError(f"result value {value.shape} and policy {policy.shape} must both have the grid's shape "
                         f"{grid.shape}")
    if not np.all(np.isfinite(value)):
        raise ValueError("result value holds non-finite entries; a table of them is refused (nothing written)")
    if policy.min(initial=0) < 0 or policy.max(initial=0) >= grid.n_controls:
        raise ValueError(f"result policy holds indices outside [0, {grid.n_controls}); nothing written")
    check_target(path, force=force)
    path.parent.mkdir(parents=True, exist_ok=True)
    check_free_space(path, grid)
    controls = grid.controls(problem)
    with sealed_hdf5(path) as f:
        write_records(f, problem, grid, result, extra_solver_attrs)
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
    return path


def load_table(path: str | os.PathLike, *, allow_unconverged: bool = False) -> Table:
    """Reads a table; raises :class:`TableError` naming the problem if the file is unusable.

    Everything is checked before the arrays are read: the seal (the digest of the file's bytes), that
    every object is stored in the file itself (no links, no external or virtual storage), every
    dataset's dtype and shape against the grid, the records (:func:`gpi_jax.io.records.check_records`);
    then the axes against the grid, finite values, policy indices in range, and that the solve
    converged (``allow_unconverged=True`` reads a table that did not).
    """
    path = Path(path)
    if path.exists() and not path.is_file():
        raise TableError(f"table file {str(path)!r} is not a regular file")
    if not path.is_file():
        raise TableError(f"table file {str(path)!r} does not exist")
    check_seal(path, TableError)

    def read(f):
        try:
            return _load_open(f, path, allow_unconverged)
        except RecordError as exc:
            raise TableError(f"table file {str(path)!r} {exc}") from None

    return read_hdf5(path, f"table file {str(path)!r}", read)


def read_hdf5(path: Path, where: str, read):
    """``read(f)`` on ``path`` open in HDF5; any failure of a damaged file becomes a one-line :class:`TableError`."""
    import h5py

    try:
        f = h5py.File(path, "r")
    except Exception as exc:  # noqa: BLE001 - h5py raises several kinds on a damaged file
        raise TableError(f"{where} is not a readable HDF5 file (truncated or corrupt?): "
                         f"{' '.join(str(exc).split())}") from None
    try:
        with f:
            return read(f)
    except TableError:
        raise
    except Exception as exc:  # noqa: BLE001 - a damaged file fails in many places; all are the file's fault
        raise TableError(f"{where} could not be read (corrupt?): {type(exc).__name__}: "
                         f"{' '.join(str(exc).split())}") from None


def check_storage(f, where: str, error: type[Exception] = TableError) -> None:
    """Raises ``error`` unless every object of the open HDF5 file ``f`` is stored in the file itself.

    Links (soft, external) are refused before they are followed, so that one to a FIFO or a device
    cannot block the reader; so are datasets stored elsewhere (external raw storage, virtual) and
    objects that are neither groups nor datasets (committed datatypes).
    """
    import h5py

    def visit(group, prefix):
        for name in group:
            link = group.get(name, getlink=True)
            if not isinstance(link, h5py.HardLink):
                raise error(f"{where}: {prefix}{name} is a {type(link).__name__}; tables hold their data themselves")
            obj = group[name]
            if isinstance(obj, h5py.Group):
                visit(obj, f"{prefix}{name}/")
            elif not isinstance(obj, h5py.Dataset):
                raise error(f"{where}: {prefix}{name} is a {type(obj).__name__}, expected a group or a dataset")
            elif obj.external or obj.is_virtual:
                raise error(f"{where}: dataset {prefix}{name} is stored outside the file")

    visit(f, "")


def _load_open(f, path: Path, allow_unconverged: bool) -> Table:
    where = f"table file {str(path)!r}"
    version = f.attrs.get("format_version")
    if version is None:
        raise TableError(f"{where} has no format_version attribute; not a gpi_jax table")
    if not (np.ndim(version) == 0 and float(version) == FORMAT_VERSION):
        raise TableError(f"{where} has format version {version}; this gpi_jax reads version {FORMAT_VERSION} "
                         "(solve again)")
    check_storage(f, where)
    missing = [name for name in _DATASETS if name not in f]
    if missing:
        raise TableError(f"{where} lacks dataset(s) {', '.join(missing)}")
    rec = read_records(f)
    problem, grid = _problem_and_grid(rec, where)
    _check_shapes(f, where, grid)
    check_records(problem, grid, rec)
    try:
        data = {name: f[name][()] for name in _DATASETS}
    except OSError as exc:
        raise TableError(f"{where} could not be read (truncated?): {exc}") from None
    _check_contents(where, problem, grid, data, rec["solver"], allow_unconverged)
    return Table(
        value=data["value"], policy_index=data["policy_index"], controls=data["controls"],
        residual_history=data["residual_history"],
        axes=(data["axes/t"], data["axes/x"], data["axes/y"], data["axes/theta"]),
        problem=problem, grid=grid, cost=rec["cost"], model=rec["model"], solver=rec["solver"],
        versions=rec["versions"], created=str(f.attrs.get("created", "")), path=str(path),
    )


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


def _check_shapes(f, where: str, grid: Grid) -> None:
    """Each dataset's declared dtype and shape against the grid, before anything is read."""
    S, A = grid.shape, grid.n_controls
    want = {"value": (np.float32, S), "policy_index": (policy_index_dtype(A), S), "controls": (np.float64, (A, 2)),
            "axes/t": (None, (grid.nt,)), "axes/x": (None, (grid.nx,)), "axes/y": (None, (grid.ny,)),
            "axes/theta": (None, (grid.nth,))}
    for name, (dtype, shape) in want.items():
        ds = f[name]
        if ds.shape != shape or (dtype is not None and ds.dtype != dtype):
            raise TableError(f"{where}: dataset {name} is {ds.dtype} {ds.shape}, expected "
                             f"{np.dtype(dtype) if dtype is not None else 'float'} {shape} for its grid")
    if f["residual_history"].ndim != 1 or f["residual_history"].shape[0] > 10**6:
        raise TableError(f"{where}: dataset residual_history has shape {f['residual_history'].shape}")


def _check_contents(where: str, problem: Problem, grid: Grid, data: dict[str, np.ndarray], solver: dict[str, Any],
                    allow_unconverged: bool) -> None:
    """Raises :class:`TableError` unless the datasets' values are what the grid and the problem imply."""
    for name, ax in zip(("t", "x", "y", "theta"), grid.axes(), strict=True):
        if not np.array_equal(data[f"axes/{name}"], ax):
            raise TableError(f"{where}: axes/{name} does not match the grid attributes")
    if not np.array_equal(data["controls"], grid.controls(problem)):
        raise TableError(f"{where}: controls do not match the grid and the control bounds")
    if not np.all(np.isfinite(data["value"])):
        raise TableError(f"{where}: dataset value holds non-finite values")
    A = grid.n_controls
    idx = data["policy_index"]
    if idx.max() >= A:
        raise TableError(f"{where}: policy_index outside [0, {A}) (got up to {idx.max()})")
    if not bool(solver["converged"]) and not allow_unconverged:
        raise TableError(f"{where}: the solve did not converge (residual {solver.get('residual')}); "
                         "pass allow_unconverged=True to use it anyway")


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
