"""The one table format: value and policy tables of any problem kind, sealed HDF5, and its one reader.

A table holds ``value [T, n1, ..., nN]`` (float32), ``policy_index`` (the smallest unsigned type),
``controls [A, m]``, ``residual_history [I]`` and one node array per dimension of ``value``
(``axes/0`` the stage axis, ``axes/1 .. axes/N`` the state axes). Its records are HDF5 groups of
attributes: ``solver`` and ``versions`` for every kind, and the kind's own (a :class:`TableKind`:
the tracking problem's ``problem``, ``cost``, ``grid``, ``model``; a grid MDP's ``mdp``). The root
holds ``format_version`` (:data:`FORMAT_VERSION`), ``kind``, ``created`` and ``digest``.
``docs/table-format.md`` specifies it.

:func:`read_table` makes every check for every kind, in this order, and raises only :class:`TableError`: the seal
(before HDF5 parses a byte), that every object is stored in the file itself (links refused before they are
followed), the format and kind, the solver record (``converged`` against ``residual <= tol``), every dataset's
declared dtype and shape against the axes, and its bytes against the file's size, all before any array is read; the
kind's records against the shape; then finite values, strictly increasing axes, indices in range and the kind's own
checks of the arrays.
"""

from __future__ import annotations

import dataclasses
import datetime
import functools
import math
import os
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from gpi_jax.io.files import check_free_space, check_target, policy_index_dtype, sealed_hdf5
from gpi_jax.io.hdf5 import check_storage, plain_attrs, read_hdf5
from gpi_jax.io.seal import check_seal
from gpi_jax.tempfiles import path_kind

__all__ = ["FORMAT_VERSION", "SOLVER_KEYS", "Table", "TableError", "TableKind", "read_table", "solver_record",
           "stage_policy", "versions", "write_table"]

#: 7: one N-D format for every problem kind (``kind`` at the root, ``axes/0 .. axes/N``). Versions
#: 1-6 (tracking tables) and ``gpi_jax.mdp/1`` (grid-MDP tables) are refused with "solve again".
FORMAT_VERSION = 7
#: The ``solver`` record's attributes every table has.
SOLVER_KEYS = ("method", "sweep", "iterations", "residual", "converged", "tol", "error_bound")
_MAX_AXIS = 2**24  # nodes on one axis (or controls): far past any grid that fits in memory
_MAX_DIMS = 8  # stage axis and state axes
_MAX_HISTORY = 10**7  # residual_history entries (iterations)
_MAX_RATIO = {None: 1, "gzip": 1100, "lzf": 200}  # declared bytes per stored byte a filter can reach
_DTYPE_KINDS = {"f": "float", "u": "unsigned integer"}


class TableError(ValueError):
    """A table file that cannot be used: missing, truncated, corrupt, wrong format, incomplete or inconsistent."""


@dataclasses.dataclass(frozen=True)
class Table:
    """A loaded table of any kind.

    Attributes:
        value: ``[T, n1, ..., nN]`` float32.
        policy_index: ``[T, n1, ..., nN]`` unsigned integers into ``controls``.
        controls: ``[A, m]`` float64.
        residual_history: ``[I]`` the residual of each iteration.
        axes: ``(stage [T], axis 1 [n1], ..., axis N [nN])`` node coordinates.
        kind: the problem kind (``"tracking"``, ``"grid_mdp"``).
        records: the kind's record groups, each a dict of plain values.
        solver: the ``solver`` record (:data:`SOLVER_KEYS` and more).
        versions: package versions that wrote it.
        created: creation time (ISO 8601, UTC).
        digest: what the writer identifies the problem by (SHA-256 hex).
        path: where it was read from.
        problem: a tracking table's :class:`gpi_jax.problem.Problem` (``None`` for other kinds).
        grid: a tracking table's :class:`gpi_jax.dp.grid.Grid` (``None`` for other kinds).
        collision_probability: ``[T, n1, ..., nN]`` the table policy's probability of a collision within
            ``solver["probability_horizon"]`` steps (:mod:`gpi_jax.dp.collision`), where it was stored.
    """

    value: np.ndarray  # [T, n1, ..., nN]
    policy_index: np.ndarray  # [T, n1, ..., nN]
    controls: np.ndarray  # [A, m]
    residual_history: np.ndarray  # [I]
    axes: tuple[np.ndarray, ...]  # (stage [T], [n1], ..., [nN])
    kind: str
    records: dict[str, dict[str, Any]]
    solver: dict[str, Any]
    versions: dict[str, Any]
    created: str
    digest: str
    path: str
    problem: Any = None
    grid: Any = None
    collision_probability: np.ndarray | None = None  # [T, n1, ..., nN]

    @functools.cached_property
    def policy(self) -> np.ndarray:
        """``[T, n1, ..., nN, m]`` float32, the greedy control: ``controls[policy_index]``."""
        return np.take(self.controls.astype(np.float32), self.policy_index, axis=0)

    @property
    def state_axes(self) -> tuple[np.ndarray, ...]:
        """``axes[1:]``: the node coordinates of the state axes."""
        return self.axes[1:]

    @property
    def cost(self) -> dict[str, Any]:
        """A tracking table's cost record (empty for other kinds)."""
        return self.records.get("cost", {})

    @property
    def model(self) -> dict[str, Any]:
        """A tracking table's transition-model record (empty for other kinds)."""
        return self.records.get("model", {})

    @property
    def mdp(self) -> dict[str, Any]:
        """A grid-MDP table's ``mdp`` record (empty for other kinds)."""
        return self.records.get("mdp", {})


@dataclasses.dataclass(frozen=True)
class TableKind:
    """What one problem kind adds to the format: its record groups and its checks.

    Attributes:
        name: the root ``kind`` attribute.
        groups: the record groups it writes beside ``solver`` and ``versions``.
        check_records: ``(records, shape, controls_shape, where) -> fields``, called before any array
            is read; raises :class:`TableError`, returns extra :class:`Table` fields (``problem``, ``grid``).
        check_arrays: ``(table, where) -> None``, called on the read table; raises :class:`TableError`.
    """

    name: str
    groups: tuple[str, ...]
    check_records: Callable[..., dict[str, Any]]
    check_arrays: Callable[..., None] | None = None


def versions() -> dict[str, str]:
    """The versions of the packages that write a table."""
    from importlib.metadata import version

    return {name: version(dist) for name, dist in
            (("gpi_jax", "gpi-jax"), ("jax", "jax"), ("numpy", "numpy"), ("h5py", "h5py"))}


def solver_record(result, **extra: Any) -> dict[str, Any]:
    """The ``solver`` record of a :class:`gpi_jax.dp.gpi.SolveResult`, with ``extra`` attributes."""
    s = result.settings
    return {"method": result.method, "sweep": result.sweep, "stopping": result.stopping, "eval_sweeps": s.eval_sweeps,
            "iterations": int(result.iterations), "residual": float(result.residual),
            "converged": bool(result.converged), "tol": float(s.tol), "max_iter": s.max_iter,
            "error_bound": float(result.error_bound), "backup": result.backup,
            "solve_seconds": result.solve_seconds, "compile_seconds": result.compile_seconds, **extra}


def _check_solver(solver: dict[str, Any], where: str, error: type[Exception]) -> None:
    missing = [key for key in SOLVER_KEYS if key not in solver]
    if missing:
        raise error(f"{where}: the solver record lacks attribute(s) {', '.join(missing)}")
    residual, converged, tol, it = solver["residual"], solver["converged"], solver["tol"], solver["iterations"]
    if not (isinstance(residual, (int, float)) and not isinstance(residual, bool) and math.isfinite(residual)
            and residual >= 0):
        raise error(f"{where}: solver residual is {residual!r}, expected a finite number >= 0")
    if not isinstance(converged, bool):
        raise error(f"{where}: solver converged is {converged!r}, expected True or False")
    if not (isinstance(tol, (int, float)) and not isinstance(tol, bool) and math.isfinite(tol) and tol > 0):
        raise error(f"{where}: solver tol is {tol!r}, expected a finite number > 0")
    if not (isinstance(it, int) and not isinstance(it, bool) and it >= 0):
        raise error(f"{where}: solver iterations is {it!r}, expected an integer >= 0")
    bound = solver["error_bound"]
    if not (isinstance(bound, (int, float)) and not isinstance(bound, bool) and bound >= 0):
        raise error(f"{where}: solver error_bound is {bound!r}, expected a number >= 0")
    if converged != (residual <= tol):
        raise error(f"{where}: solver converged={converged} contradicts residual {residual} vs tol {tol}")


def _file_bytes(arrays: Mapping[str, np.ndarray], records: Mapping[str, Mapping[str, Any]]) -> int:
    """Bytes ``arrays`` and ``records`` take in the file (stored uncompressed), with room for headers."""
    rec = sum(np.asarray(v).nbytes if not isinstance(v, str) else len(v) for r in records.values() for v in r.values())
    return sum(int(a.nbytes) for a in arrays.values()) + rec + 2**16


def stage_policy(policy_index, horizon: int | None) -> np.ndarray:
    """The policy a table stores: a finite horizon's ``[H, *S]`` with its last decision stage repeated at
    stage ``H`` (the terminal), so that value and policy share the stage axis; others as they are."""
    idx = np.asarray(policy_index)
    if horizon is None or idx.shape[0] != horizon:
        return idx
    return np.concatenate([idx, idx[-1:]])


def _positive_int(v) -> bool:
    return isinstance(v, (int, np.integer)) and not isinstance(v, (bool, np.bool_)) and v >= 1


def _checked_arrays(value, policy_index, controls, axes, compression):
    """``(value, policy, controls [A, m] float64, shape)`` after the checks of :func:`write_table`."""
    if compression not in (None, "gzip", "lzf"):
        raise ValueError(f"compression must be None, 'gzip' or 'lzf', got {compression!r}")
    value, policy = np.asarray(value), np.asarray(policy_index)
    controls = np.asarray(controls, dtype=np.float64)
    shape = tuple(len(a) for a in axes)
    if value.shape != shape or policy.shape != shape:
        raise ValueError(f"result value {value.shape} and policy {policy.shape} must both have the problem's shape "
                         f"{shape}")
    if controls.ndim != 2:
        raise ValueError(f"controls must be [A, m], got shape {controls.shape}")
    with np.errstate(over="ignore"):  # stage by stage: no full float32 copy
        finite = all(np.isfinite(value[k].astype(np.float32, copy=False)).all() for k in range(shape[0]))
    if not finite:  # a finite float64 may overflow float32, which the reader refuses
        raise ValueError("result value holds non-finite entries (in float32); nothing written")
    if policy.min(initial=0) < 0 or policy.max(initial=0) >= len(controls):
        raise ValueError(f"result policy holds indices outside [0, {len(controls)}); nothing written")
    return value, policy, controls, shape


def write_table(path: str | os.PathLike, *, kind: str, value, policy_index, controls, axes, residual_history,
                records: Mapping[str, Mapping[str, Any]], solver: Mapping[str, Any], digest: str,
                compression: str | None = None, force: bool = False, collision_probability=None) -> Path:
    """Writes a table atomically and sealed; returns its path.

    ``value`` and ``policy_index`` are chunked per stage and written one stage at a time, so no second
    full copy of either is made; ``compression="gzip"`` (or ``"lzf"``) compresses those chunks.

    Args:
        kind: the root ``kind`` (a :class:`TableKind`'s name).
        value: ``[T, n1, ..., nN]`` finite in float32.
        policy_index: ``[T, n1, ..., nN]`` integers in ``[0, A)``.
        controls: ``[A, m]``.
        axes: ``N + 1`` node arrays, one per dimension of ``value`` (the stage axis first).
        residual_history: ``[I]``.
        records: the kind's record groups (name -> attributes).
        solver: the solver record (:func:`solver_record`).
        digest: what identifies the problem.
        collision_probability: ``[T, n1, ..., nN]`` in ``[0, 1]``, or ``None`` (not stored).

    Raises:
        ValueError: shapes that disagree, non-finite values, indices out of range, a solver record
            whose ``converged`` contradicts ``residual <= tol``, a target that may not be replaced
            (:func:`gpi_jax.io.files.check_target`; ``force`` replaces a regular file that is not a table).
        OSError: not enough free space (checked before anything is created).
    """
    path = Path(path)
    value, policy, controls, shape = _checked_arrays(value, policy_index, controls, axes, compression)
    stages = [("value", value, np.float32), ("policy_index", policy, policy_index_dtype(len(controls)))]
    if collision_probability is not None:
        prob = np.asarray(collision_probability)
        if prob.shape != shape or not np.all((prob >= 0) & (prob <= 1)):
            raise ValueError(f"collision_probability must be {shape} probabilities in [0, 1], got shape {prob.shape}")
        if not _positive_int(solver.get("probability_horizon")):
            raise ValueError("collision_probability needs the solver record's probability_horizon (its steps, >= 1)")
        stages.append(("collision_probability", prob, np.float32))
    _check_solver(dict(solver), "the result", ValueError)
    check_target(path, force=force)
    small = {"controls": controls, "residual_history": np.asarray(residual_history, dtype=np.float64),
             **{f"axes/{i}": np.asarray(ax, dtype=np.float64) for i, ax in enumerate(axes)}}
    check_free_space(path, _file_bytes(small, records) + sum(value.size * np.dtype(d).itemsize for *_, d in stages))
    path.parent.mkdir(parents=True, exist_ok=True)
    with sealed_hdf5(path) as f:
        f.attrs.update(format_version=FORMAT_VERSION, kind=kind, digest=digest,
                       created=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"))
        for name, rec in {"solver": solver, "versions": versions(), **records}.items():
            group = f.create_group(name)
            for key, val in rec.items():
                if val is not None:  # HDF5 attributes have no null: an unknown figure is left out
                    group.attrs[key] = val
        for name, arr, dtype in stages:
            ds = f.create_dataset(name, shape=shape, dtype=dtype, chunks=(1,) + shape[1:], compression=compression)
            for k in range(shape[0]):  # one stage's slab at a time: no full converted copy
                ds[k] = arr[k].astype(dtype, copy=False)
        for name, arr in small.items():
            f.create_dataset(name, data=arr)
    return path


def _record(f, name: str, where: str) -> dict[str, Any]:
    """The attributes of the record group ``name`` (refused if it is missing or not a group)."""
    import h5py

    if not isinstance(f.get(name), h5py.Group):
        raise TableError(f"{where} lacks the {name} record (an HDF5 group)")
    return plain_attrs(f[name].attrs)


def _declared(f, name: str, where: str, file_bytes: int, dtypes: tuple[str, ...], shape=None, ndim=None,
              sizes=(0, 2**62)):
    """The dataset ``name`` after checking its declared dtype (a name, or a kind letter of :data:`_DTYPE_KINDS`),
    shape (or rank, and each length in ``sizes``), filter, and that the file can hold its bytes; nothing is read."""
    import h5py

    ds = f.get(name)
    if not isinstance(ds, h5py.Dataset):
        raise TableError(f"{where}: {name} is {'missing' if ds is None else 'a ' + type(ds).__name__}, expected "
                         "a dataset")
    if not any(ds.dtype.kind == d if len(d) == 1 else ds.dtype == np.dtype(d) for d in dtypes):
        want = " or ".join(_DTYPE_KINDS.get(d, d) for d in dtypes)
        raise TableError(f"{where}: dataset {name} is {ds.dtype}, expected {want}")
    if (shape is not None and ds.shape != shape) or (ndim is not None and (
            ds.ndim != ndim or not all(sizes[0] <= n <= sizes[1] for n in ds.shape))):
        want = shape if shape is not None else f"{ndim}-D, each length in [{sizes[0]}, {sizes[1]}]"
        raise TableError(f"{where}: dataset {name} has shape {ds.shape}, expected {want}")
    if ds.compression not in _MAX_RATIO or ds.scaleoffset is not None:
        raise TableError(f"{where}: dataset {name} is stored with filter {ds.compression!r}; tables use none, "
                         "gzip or lzf")
    declared = ds.size * ds.dtype.itemsize
    if declared > file_bytes * _MAX_RATIO[ds.compression]:  # its bytes must be in the file (or its compression)
        raise TableError(f"{where}: dataset {name} {ds.shape} declares {declared} bytes, more than the file's "
                         f"{file_bytes}{'' if ds.compression is None else ' can hold ' + ds.compression}")
    return ds


def _axes_shape(f, where: str, file_bytes: int) -> tuple[int, ...]:
    """The lengths of ``axes/0 .. axes/N``, the declared shape of ``value``; nothing is read."""
    import h5py

    group = f.get("axes")
    if not isinstance(group, h5py.Group):
        raise TableError(f"{where} lacks the axes group")
    names = sorted(group)
    want = [str(i) for i in range(len(names))]
    if sorted(names, key=lambda n: (len(n), n)) != want or not 2 <= len(names) <= _MAX_DIMS:
        raise TableError(f"{where}: the axes group holds {names}, expected axes 0 .. N (2 to {_MAX_DIMS} of them)")
    return tuple(_declared(f, f"axes/{i}", where, file_bytes, ("f",), ndim=1, sizes=(1 if i == 0 else 2, _MAX_AXIS)
                           ).shape[0] for i in range(len(names)))


def _read(f, path: Path, where: str, kinds: Mapping[str, TableKind], allow_unconverged: bool) -> Table:
    attrs = plain_attrs(f.attrs)
    version = attrs.get("format_version")
    if version is None:
        old = attrs.get("format")
        raise TableError(f"{where} is a table of the older format {old!r}; this gpi_jax reads format version "
                         f"{FORMAT_VERSION} (solve again)" if old is not None else
                         f"{where} has no format_version attribute; not a gpi_jax table")
    if not (isinstance(version, (int, float)) and not isinstance(version, bool) and version == FORMAT_VERSION):
        raise TableError(f"{where} has format version {version}; this gpi_jax reads version {FORMAT_VERSION} "
                         "(solve again)")
    check_storage(f, where, TableError)  # before anything is dereferenced: a link may lead to a FIFO
    kind = kinds.get(attrs.get("kind")) if isinstance(attrs.get("kind"), str) else None
    if kind is None:
        raise TableError(f"{where} holds a table of kind {attrs.get('kind')!r}, expected one of {sorted(kinds)}")
    solver = _record(f, "solver", where)
    _check_solver(solver, where, TableError)
    if not solver["converged"] and not allow_unconverged:
        raise TableError(f"{where}: the solve did not converge (residual {solver['residual']}); pass "
                         "allow_unconverged=True to use it anyway")
    records = {name: _record(f, name, where) for name in kind.groups}
    file_bytes = path.stat().st_size
    shape = _axes_shape(f, where, file_bytes)
    controls = _declared(f, "controls", where, file_bytes, ("f",), ndim=2, sizes=(1, _MAX_AXIS))
    _declared(f, "value", where, file_bytes, ("float32",), shape=shape)
    _declared(f, "policy_index", where, file_bytes, ("u",), shape=shape)
    _declared(f, "residual_history", where, file_bytes, ("f",), ndim=1, sizes=(0, _MAX_HISTORY))
    if "collision_probability" in f:
        _declared(f, "collision_probability", where, file_bytes, ("float32",), shape=shape)
        if not _positive_int(solver.get("probability_horizon")):
            raise TableError(f"{where}: collision_probability without a solver/probability_horizon of >= 1 steps")
    fields = kind.check_records(records, shape, controls.shape, where)
    axes = tuple(f[f"axes/{i}"][()] for i in range(len(shape)))
    value, policy, ctrl, history = (f[name][()] for name in ("value", "policy_index", "controls", "residual_history"))
    for i, ax in enumerate(axes):
        if not (np.all(np.isfinite(ax)) and np.all(np.diff(ax) > 0)):
            raise TableError(f"{where}: axes/{i} is not finite and strictly increasing")
    if not np.all(np.isfinite(ctrl)):
        raise TableError(f"{where}: controls hold non-finite entries")
    if not np.all(np.isfinite(value)):
        raise TableError(f"{where}: value holds {int(np.sum(~np.isfinite(value)))} non-finite entries")
    if policy.max(initial=0) >= len(ctrl):
        raise TableError(f"{where}: policy_index holds indices up to {policy.max()}, outside [0, {len(ctrl)})")
    if not np.all(np.isfinite(history) & (history >= 0)):
        raise TableError(f"{where}: residual_history holds non-finite or negative residuals")
    prob = f["collision_probability"][()] if "collision_probability" in f else None
    if prob is not None and not np.all((prob >= 0) & (prob <= 1)):
        raise TableError(f"{where}: collision_probability holds values outside [0, 1]")
    table = Table(value=value, policy_index=policy, controls=ctrl, residual_history=history, axes=axes,
                  kind=kind.name, records=records, solver=solver, versions=_record(f, "versions", where),
                  created=str(attrs.get("created", "")), digest=str(attrs.get("digest", "")), path=str(path),
                  collision_probability=prob, **fields)
    if kind.check_arrays is not None:
        kind.check_arrays(table, where)
    return table


def read_table(path: str | os.PathLike, kinds: Mapping[str, TableKind], *, allow_unconverged: bool = False) -> Table:
    """Reads and checks a table of one of ``kinds`` (module docstring); a bad file raises only TableError,
    naming what is wrong with it."""
    if not isinstance(allow_unconverged, (bool, np.bool_)):
        raise TypeError(f"allow_unconverged must be True or False, got {allow_unconverged!r}")
    path = Path(path)
    where = f"table file {str(path)!r}"
    try:  # a name too long, a loop of links: OSError
        kind = path_kind(path)
    except OSError as exc:
        raise TableError(f"{where} cannot be read: {exc.strerror or exc}") from None
    if kind != "file":
        raise TableError(f"{where} {'does not exist' if kind == 'missing' else 'is not a regular file'}")
    check_seal(path, TableError)
    return read_hdf5(path, where, lambda f: _read(f, path, where, kinds, allow_unconverged), TableError)
