"""HDF5 tables of generic grid MDPs (``N``-D axes), sealed and validated like the tracking tables.

Layout: datasets ``value [T, n1, ..., nN]`` (float32), ``policy_index`` (the smallest unsigned type),
``controls [A, m]``, ``axes/0 .. axes/{N-1}``, ``residual_history``; attribute groups ``mdp``
(``gamma``, ``steps``, ``periodic``, ``quad_nodes``, ``collision_cost``, ``sigma`` or a noise
function's fingerprint, and ``step``, ``cost``, ``free``: SHA-256 fingerprints of the user's functions
on a fixed sample of nodes and every control) and ``solver`` (``method``, ``residual``, ``converged``,
``error_bound``, ``iterations``, ``path``, and ``tol`` where it is known: tables written without it
still load); root ``format`` = :data:`MDP_FORMAT`. Arrays are stored uncompressed and in the file itself.
The functions themselves cannot be stored: :func:`load_mdp_policy` takes the :class:`GridMDP` and
refuses one whose fingerprints, axes, controls or parameters differ, naming the field.
"""

from __future__ import annotations

import dataclasses
import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from gpi_jax.dp.backups.grid import mdp_record
from gpi_jax.dp.grid_mdp import GridMDP
from gpi_jax.io.files import check_free_space, check_target, policy_index_dtype, sealed_hdf5
from gpi_jax.io.seal import check_seal
from gpi_jax.io.tables import TableError, check_storage, read_hdf5

__all__ = ["MDP_FORMAT", "MDPTable", "load_mdp_policy", "load_mdp_table", "save_mdp_table"]

#: The root ``format`` attribute of a grid-MDP table.
MDP_FORMAT = "gpi_jax.mdp/1"
_MAX_AXIS = 2**24  # nodes on one axis: far past any grid that fits in memory
_MAX_HISTORY = 10**7  # residual_history entries (iterations)
_DATASETS = ("value", "policy_index", "controls", "residual_history")
_SOLVER_KEYS = ("method", "residual", "converged", "error_bound", "iterations", "path")
_STATE = ("value", "policy_index", "residual", "iterations", "history")
_KINDS = {"f": "float", "u": "unsigned integer", "i": "signed integer"}


@dataclasses.dataclass(frozen=True)
class MDPTable:
    """A loaded grid-MDP table."""

    value: np.ndarray  # [T, n1, ..., nN] float32
    policy_index: np.ndarray  # [T, n1, ..., nN]
    controls: np.ndarray  # [A, m]
    axes: tuple[np.ndarray, ...]  # N node arrays
    mdp: dict[str, Any]  # the mdp record
    solver: dict[str, Any]
    path: str


def _file_bytes(*arrays: np.ndarray) -> int:
    """Bytes a sealed HDF5 file of ``arrays`` takes (stored uncompressed), with room for headers and records."""
    return sum(int(a.nbytes) for a in arrays) + 2**16


def save_mdp_table(path: str | os.PathLike, mdp: GridMDP, result, *, force: bool = False,
                   tol: float | None = None) -> Path:
    """Writes ``result`` (a :class:`gpi_jax.MDPResult`) of ``mdp`` atomically, sealed; returns the path.

    Args:
        tol: the tolerance the solve stopped at (default: ``result.tol`` or ``result.settings.tol``,
            where the result has one), recorded so that a reader can check ``converged`` against ``residual <= tol``.

    Raises:
        ValueError: a result of the wrong shape, with non-finite values, indices outside the controls or
            a ``converged`` that contradicts ``tol``; a target that may not be replaced.
        OSError: not enough free space for the file (checked before anything is created).
    """
    path = Path(path)
    value, policy = np.asarray(result.value), np.asarray(result.policy_index)
    if value.shape != mdp.shape or policy.shape != mdp.shape:
        raise ValueError(f"result value {value.shape} and policy {policy.shape} must have the MDP's shape {mdp.shape}")
    value32 = value.astype(np.float32)
    if not np.all(np.isfinite(value32)):  # a finite float64 may overflow float32, which the loader refuses
        raise ValueError("result value holds non-finite entries (in float32); nothing written")
    if policy.min(initial=0) < 0 or policy.max(initial=0) >= mdp.n_controls:
        raise ValueError(f"result policy holds indices outside [0, {mdp.n_controls}); nothing written")
    # results of the older solve_mdp name their path; the newer ones their backup and settings
    solver = {"method": result.method, "residual": float(result.residual), "converged": bool(result.converged),
              "error_bound": float(result.error_bound), "iterations": int(result.iterations),
              "path": str(getattr(result, "path", None) or getattr(result, "backup", ""))}
    if tol is None:
        tol = getattr(result, "tol", None) or getattr(getattr(result, "settings", None), "tol", None)
    if tol is not None:
        if not (isinstance(tol, (int, float)) and math.isfinite(tol) and tol > 0):
            raise ValueError(f"tol must be a finite number > 0, got {tol!r}")
        if bool(result.converged) != (result.residual <= tol):
            raise ValueError(f"result converged={result.converged} contradicts residual {result.residual} vs tol {tol}")
        solver["tol"] = float(tol)
    check_target(path, force=force)
    arrays = {"value": value32, "policy_index": policy.astype(policy_index_dtype(mdp.n_controls)),
              "controls": mdp.controls, "residual_history": np.asarray(result.residual_history, dtype=np.float64),
              **{f"axes/{i}": np.asarray(ax) for i, ax in enumerate(mdp.axes)}}
    check_free_space(path, _file_bytes(*arrays.values()))
    path.parent.mkdir(parents=True, exist_ok=True)
    with sealed_hdf5(path) as f:
        f.attrs["format"] = MDP_FORMAT
        _write_record(f, "mdp", mdp_record(mdp))
        _write_record(f, "solver", solver)
        for name, arr in arrays.items():
            f.create_dataset(name, data=arr)
    return path


def _write_record(f, name: str, record: dict[str, Any]) -> None:
    group = f.create_group(name)
    for key, val in record.items():
        group.attrs[key] = val


def _plain(attrs) -> dict[str, Any]:
    return {k: (v.decode() if isinstance(v, bytes) else v.tolist() if isinstance(v, np.ndarray) else
                v.item() if isinstance(v, np.generic) else v) for k, v in attrs.items()}


def _record(f, name: str, where: str) -> dict[str, Any]:
    """The attributes of the record group ``name`` (refused if it is missing or not a group)."""
    import h5py

    if not isinstance(f.get(name), h5py.Group):
        raise TableError(f"{where} lacks the {name} record (an HDF5 group)")
    return _plain(f[name].attrs)


def _declared(f, name: str, where: str, file_bytes: int, dtypes: tuple[str, ...], shape=None, ndim=None,
              sizes=(0, 2**62)):
    """The dataset ``name`` after checking its declared dtype (a name, or a kind letter of :data:`_KINDS`),
    shape (or rank, and each length in ``sizes``), and that the file can hold its bytes, all before it is read."""
    import h5py

    ds = f.get(name)
    if not isinstance(ds, h5py.Dataset):
        raise TableError(f"{where}: {name} is {'missing' if ds is None else 'a ' + type(ds).__name__}, expected "
                         "a dataset")
    if not any(ds.dtype.kind == d if len(d) == 1 else ds.dtype == np.dtype(d) for d in dtypes):
        want = " or ".join(_KINDS.get(d, d) for d in dtypes)
        raise TableError(f"{where}: dataset {name} is {ds.dtype}, expected {want}")
    if (shape is not None and ds.shape != shape) or (ndim is not None and (
            ds.ndim != ndim or not all(sizes[0] <= n <= sizes[1] for n in ds.shape))):
        want = shape if shape is not None else f"{ndim}-D, each length in [{sizes[0]}, {sizes[1]}]"
        raise TableError(f"{where}: dataset {name} has shape {ds.shape}, expected {want}")
    if ds.size * ds.dtype.itemsize > file_bytes:  # stored uncompressed, so its bytes must be in the file
        raise TableError(f"{where}: dataset {name} {ds.shape} declares {ds.size * ds.dtype.itemsize} bytes, more "
                         f"than the file's {file_bytes}")
    return ds


def _record_shape(rec: dict[str, Any], where: str) -> tuple[int, int]:
    """``(steps, number of axes)`` from the ``mdp`` record, checked (a missing attribute reads as ``None``)."""
    steps, periodic = rec.get("steps"), rec.get("periodic")
    if not (isinstance(steps, int) and not isinstance(steps, bool) and 1 <= steps <= 10**6):
        raise TableError(f"{where}: the mdp record's steps is {steps!r}, expected an integer in [1, 1e6]")
    if not (isinstance(periodic, list) and 1 <= len(periodic) <= 4):
        raise TableError(f"{where}: the mdp record's periodic is {periodic!r}, expected 1 to 4 flags (one per axis)")
    return steps, len(periodic)


def _read_table(f, where: str, path: Path) -> MDPTable:
    """The table in the open file ``f``: every dataset's declaration checked against the records, then read."""
    file_bytes = path.stat().st_size
    fmt = _plain(f.attrs).get("format")
    if fmt != MDP_FORMAT:
        raise TableError(f"{where} is not a grid-MDP table (format {fmt!r}, expected {MDP_FORMAT!r})")
    check_storage(f, where)  # before anything is dereferenced: a link may lead to a FIFO
    rec, solver = _record(f, "mdp", where), _record(f, "solver", where)
    steps, n_axes = _record_shape(rec, where)
    shape = (steps, *(_declared(f, f"axes/{i}", where, file_bytes, ("f",), ndim=1, sizes=(2, _MAX_AXIS)).shape[0]
                      for i in range(n_axes)))
    _declared(f, "controls", where, file_bytes, ("f",), ndim=2, sizes=(1, _MAX_AXIS))
    _declared(f, "value", where, file_bytes, ("float32",), shape=shape)
    _declared(f, "policy_index", where, file_bytes, ("u",), shape=shape)
    _declared(f, "residual_history", where, file_bytes, ("f",), ndim=1, sizes=(0, _MAX_HISTORY))
    axes = tuple(f[f"axes/{i}"][()] for i in range(n_axes))
    value, policy, controls, history = (f[name][()] for name in _DATASETS)
    _check_contents(where, value, policy, controls, axes, history)
    return MDPTable(value=value, policy_index=policy, controls=controls, axes=axes, mdp=rec, solver=solver,
                    path=str(path))


def _check_contents(where: str, value, policy, controls, axes, history) -> None:
    for i, ax in enumerate(axes):
        if not (np.all(np.isfinite(ax)) and np.all(np.diff(ax) > 0)):
            raise TableError(f"{where}: axes/{i} is not finite and strictly increasing")
    if not np.all(np.isfinite(controls)):
        raise TableError(f"{where}: controls hold non-finite entries")
    if not np.all(np.isfinite(value)):
        raise TableError(f"{where}: value holds {int(np.sum(~np.isfinite(value)))} non-finite entries")
    if policy.max(initial=0) >= len(controls):
        raise TableError(f"{where}: policy_index holds indices up to {policy.max()}, outside [0, {len(controls)})")
    if not np.all(np.isfinite(history) & (history >= 0)):
        raise TableError(f"{where}: residual_history holds non-finite or negative residuals")


def _check_solver(solver: dict[str, Any], where: str, allow_unconverged: bool) -> None:
    """The solver record: its figures, ``converged`` against ``residual <= tol`` where ``tol`` is recorded."""
    missing = [key for key in _SOLVER_KEYS if key not in solver]
    if missing:
        raise TableError(f"{where}: the solver record lacks attribute(s) {', '.join(missing)}")
    residual, converged, tol = solver["residual"], solver["converged"], solver.get("tol")
    if not (isinstance(residual, (int, float)) and math.isfinite(residual) and residual >= 0):
        raise TableError(f"{where}: solver residual is {residual!r}, expected a finite number >= 0")
    if not isinstance(converged, bool):
        raise TableError(f"{where}: solver converged is {converged!r}, expected True or False")
    if tol is not None:  # older tables do not record it
        if not (isinstance(tol, (int, float)) and math.isfinite(tol) and tol > 0):
            raise TableError(f"{where}: solver tol is {tol!r}, expected a finite number > 0")
        if converged != (residual <= tol):
            raise TableError(f"{where}: solver converged={converged} contradicts residual {residual} vs tol {tol}")
    if not converged and not allow_unconverged:
        raise TableError(f"{where}: the solve did not converge (residual {residual}); pass "
                         "allow_unconverged=True to use it anyway")


def load_mdp_table(path: str | os.PathLike, mdp: GridMDP | None = None, *,
                   allow_unconverged: bool = False) -> MDPTable:
    """Reads and checks a grid-MDP table; with ``mdp``, refuses one solved for another MDP (naming the field).

    Before any dataset is read: the seal, that everything is stored in the file itself (no links, no
    external or virtual storage), and every dataset's dtype and shape against the records and the axes.

    Raises:
        TableError: a missing, unsealed, damaged or tampered file, another format, a missing record or
            dataset, shapes or dtypes that disagree with the axes, non-finite values, indices out of range,
            a solve that did not converge (or whose ``converged`` contradicts its ``tol``), or a mismatch.
    """
    path = Path(path)
    where = f"table file {str(path)!r}"
    if not path.is_file():
        raise TableError(f"{where} does not exist or is not a regular file")
    check_seal(path, TableError)
    table = read_hdf5(path, where, lambda f: _read_table(f, where, path))
    _check_solver(table.solver, where, allow_unconverged)
    if mdp is not None:
        diff = _mismatch(table.axes, table.controls, table.mdp, mdp)
        if diff:
            raise TableError(f"{where} was solved for another MDP: {'; '.join(diff)}")
    return table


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
    """The table's policy as a controller of ``mdp`` (:class:`gpi_jax.control.mdp_policy.MDPPolicy`), checked."""
    from gpi_jax.control.mdp_policy import MDPPolicy

    return MDPPolicy(mdp, load_mdp_table(path, mdp).policy_index, mode)
