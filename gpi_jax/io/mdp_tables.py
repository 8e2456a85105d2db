"""HDF5 tables of generic grid MDPs (``N``-D axes), sealed and validated like the tracking tables.

Layout: datasets ``value [T, n1, ..., nN]`` (float32), ``policy_index`` (the smallest unsigned type),
``controls [A, m]``, ``axes/0 .. axes/{N-1}``, ``residual_history``; attribute groups ``mdp``
(``gamma``, ``steps``, ``periodic``, ``quad_nodes``, ``collision_cost``, ``sigma`` or a noise
function's fingerprint, and ``step``, ``cost``, ``free``: SHA-256 fingerprints of the user's functions
on a fixed sample of nodes and every control) and ``solver``; root ``format`` = :data:`MDP_FORMAT`.
The functions themselves cannot be stored: :func:`load_mdp_policy` takes the :class:`GridMDP` and
refuses one whose fingerprints, axes, controls or parameters differ, naming the field.
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
from pathlib import Path
from typing import Any

import numpy as np

from gpi_jax.dp.grid_mdp import GridMDP, all_pairs, node_states
from gpi_jax.io.files import check_target, policy_index_dtype, sealed_hdf5
from gpi_jax.io.seal import check_seal
from gpi_jax.io.tables import TableError

__all__ = ["MDP_FORMAT", "MDPTable", "load_mdp_policy", "load_mdp_table", "mdp_record", "read_mdp_checkpoint",
           "save_mdp_table", "write_mdp_checkpoint"]

#: The root ``format`` attribute of a grid-MDP table.
MDP_FORMAT = "gpi_jax.mdp/1"
_SAMPLE = 512  # nodes the fingerprints evaluate the user's functions on (evenly spread)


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


def _digest(*arrays) -> str:
    h = hashlib.sha256()
    for a in arrays:
        h.update(np.ascontiguousarray(np.asarray(a, dtype=np.float64)).tobytes())
    return h.hexdigest()[:16]


def mdp_record(mdp: GridMDP) -> dict[str, Any]:
    """What a table records of ``mdp``: its parameters and its functions' fingerprints (numpy evaluations)."""
    x = node_states(mdp)
    x = x[np.linspace(0, len(x) - 1, min(_SAMPLE, len(x))).astype(int)]  # [B, N]
    u = mdp.controls
    xb, ub = all_pairs(x, u, np)
    steps, costs, frees, sigmas = [], [], [], []
    with np.errstate(all="ignore"):
        for k in range(mdp.steps):
            steps.append(np.broadcast_to(mdp.step(k, xb, ub, np), xb.shape))
            costs.append(np.broadcast_to(mdp.cost(k, xb, ub, np), xb.shape[:2]))
            frees.append(np.zeros(len(x)) if mdp.free is None else mdp.free(k, x, np))
            if callable(mdp.sigma):
                sigmas.append(np.broadcast_to(mdp.sigma(k, xb, ub, np), xb.shape))
    return {"gamma": mdp.gamma, "steps": mdp.steps, "periodic": np.asarray(mdp.periodic, dtype=np.int8),
            "quad_nodes": mdp.quad_nodes, "collision_cost": float(mdp.collision_cost),
            "sigma": f"function#{_digest(*sigmas)}" if callable(mdp.sigma) else np.asarray(mdp.sigma),
            "step": _digest(*steps), "cost": _digest(*costs), "free": "none" if mdp.free is None else _digest(*frees)}


def save_mdp_table(path: str | os.PathLike, mdp: GridMDP, result, *, force: bool = False) -> Path:
    """Writes ``result`` (a :class:`gpi_jax.MDPResult`) of ``mdp`` atomically, sealed; returns the path."""
    path = Path(path)
    value, policy = np.asarray(result.value), np.asarray(result.policy_index)
    if value.shape != mdp.shape or policy.shape != mdp.shape:
        raise ValueError(f"result value {value.shape} and policy {policy.shape} must have the MDP's shape {mdp.shape}")
    if not np.all(np.isfinite(value)):
        raise ValueError("result value holds non-finite entries; nothing written")
    check_target(path, force=force)
    path.parent.mkdir(parents=True, exist_ok=True)
    solver = {"method": result.method, "residual": result.residual, "converged": result.converged,
              "error_bound": result.error_bound, "iterations": result.iterations, "path": result.path}
    with sealed_hdf5(path) as f:
        f.attrs["format"] = MDP_FORMAT
        _write_record(f, "mdp", mdp_record(mdp))
        _write_record(f, "solver", solver)
        f.create_dataset("value", data=value.astype(np.float32))
        f.create_dataset("policy_index", data=policy.astype(policy_index_dtype(mdp.n_controls)))
        f.create_dataset("controls", data=mdp.controls)
        f.create_dataset("residual_history", data=np.asarray(result.residual_history, dtype=np.float64))
        for i, ax in enumerate(mdp.axes):
            f.create_dataset(f"axes/{i}", data=np.asarray(ax))
    return path


def _write_record(f, name: str, record: dict[str, Any]) -> None:
    group = f.create_group(name)
    for key, val in record.items():
        group.attrs[key] = val


def _plain(attrs) -> dict[str, Any]:
    return {k: (v.decode() if isinstance(v, bytes) else v.tolist() if isinstance(v, np.ndarray) else
                v.item() if isinstance(v, np.generic) else v) for k, v in attrs.items()}


def load_mdp_table(path: str | os.PathLike, mdp: GridMDP | None = None, *,
                   allow_unconverged: bool = False) -> MDPTable:
    """Reads and checks a grid-MDP table; with ``mdp``, refuses one solved for another MDP (naming the field).

    Raises:
        TableError: a missing, unsealed or tampered file, another format, shapes that disagree with the
            axes, non-finite values, indices out of range, a solve that did not converge, or a mismatch.
    """
    import h5py

    path = Path(path)
    where = f"table file {str(path)!r}"
    if not path.is_file():
        raise TableError(f"{where} does not exist or is not a regular file")
    check_seal(path, TableError)
    with h5py.File(path, "r") as f:
        fmt = f.attrs.get("format")
        if (fmt.decode() if isinstance(fmt, bytes) else fmt) != MDP_FORMAT:
            raise TableError(f"{where} is not a grid-MDP table (format {fmt!r}, expected {MDP_FORMAT!r})")
        rec, solver = _plain(f["mdp"].attrs), _plain(f["solver"].attrs)
        n_axes = len(rec["periodic"])
        axes = tuple(f[f"axes/{i}"][()] for i in range(n_axes))
        value, policy, controls = f["value"][()], f["policy_index"][()], f["controls"][()]
    shape = (int(rec["steps"]), *(len(a) for a in axes))
    if value.shape != shape or policy.shape != shape:
        raise TableError(f"{where}: value {value.shape} and policy_index {policy.shape} disagree with the axes {shape}")
    if not np.all(np.isfinite(value)) or policy.max(initial=0) >= len(controls):
        raise TableError(f"{where}: non-finite values or policy indices outside [0, {len(controls)})")
    if not bool(solver["converged"]) and not allow_unconverged:
        raise TableError(f"{where}: the solve did not converge (residual {solver['residual']}); pass "
                         "allow_unconverged=True to use it anyway")
    table = MDPTable(value=value, policy_index=policy, controls=controls, axes=axes, mdp=rec, solver=solver,
                     path=str(path))
    if mdp is not None:
        _check(table, mdp, where)
    return table


def _check(table: MDPTable, mdp: GridMDP, where: str) -> None:
    pairs = enumerate(zip(table.axes, mdp.axes, strict=False))
    diff = [f"axes[{i}]" for i, (a, b) in pairs if not np.array_equal(a, b)]
    if len(table.axes) != len(mdp.axes):
        diff.append(f"axes: {len(table.axes)} in the table, {len(mdp.axes)} in the MDP")
    if table.controls.shape != mdp.controls.shape or not np.array_equal(table.controls, mdp.controls):
        diff.append("controls")
    mine = mdp_record(mdp)
    for key, val in mine.items():
        a, b = table.mdp.get(key), val
        same = a == b if isinstance(b, str) or isinstance(a, str) else np.array_equal(np.asarray(a), np.asarray(b))
        if not same:
            diff.append(f"{key}: table {a} vs {b if not isinstance(b, np.ndarray) else b.tolist()}")
    if diff:
        raise TableError(f"{where} was solved for another MDP: {'; '.join(diff)}")


def load_mdp_policy(path: str | os.PathLike, mdp: GridMDP, mode: str = "lookup"):
    """The table's policy as a controller of ``mdp`` (:class:`gpi_jax.control.mdp_policy.MDPPolicy`), checked."""
    from gpi_jax.control.mdp_policy import MDPPolicy

    return MDPPolicy(mdp, load_mdp_table(path, mdp).policy_index, mode)


def write_mdp_checkpoint(path: str | os.PathLike, mdp: GridMDP, method: str, settings, state) -> None:
    """Writes a :func:`gpi_jax.solve_mdp` state ``(V, policy, residual, iterations, history)`` atomically, sealed."""
    path = Path(path)
    check_target(path, force=False)
    path.parent.mkdir(parents=True, exist_ok=True)
    with sealed_hdf5(path, shared=False) as f:
        f.attrs["format"] = MDP_FORMAT + "/checkpoint"
        f.attrs["method"], f.attrs["tol"], f.attrs["max_iter"] = method, settings.tol, settings.max_iter
        _write_record(f, "mdp", mdp_record(mdp))
        for name, arr in zip(("value", "policy_index", "residual", "iterations", "history"), state, strict=True):
            f.create_dataset(name, data=np.asarray(arr))


def read_mdp_checkpoint(path: str | os.PathLike, mdp: GridMDP, method: str, settings) -> tuple[np.ndarray, ...]:
    """The state a checkpoint holds, after checking it belongs to ``mdp``, ``method`` and ``settings``.

    Raises:
        TableError: missing, unsealed or tampered, another MDP (naming the field), method, ``tol`` or
            ``max_iter``, or arrays of the wrong shape.
    """
    import h5py

    path = Path(path)
    where = f"checkpoint {str(path)!r}"
    if not path.is_file():
        raise TableError(f"{where} does not exist")
    check_seal(path, TableError)
    with h5py.File(path, "r") as f:
        attrs = _plain(f.attrs)
        rec = _plain(f["mdp"].attrs)
        state = tuple(f[n][()] for n in ("value", "policy_index", "residual", "iterations", "history"))
    if attrs.get("format") != MDP_FORMAT + "/checkpoint":
        raise TableError(f"{where} is not a grid-MDP checkpoint")
    for key, want in (("method", method), ("tol", settings.tol), ("max_iter", settings.max_iter)):
        if attrs.get(key) != want:
            raise TableError(f"{where} was written by another solve: {key} {attrs.get(key)!r} vs {want!r}")
    table = MDPTable(value=state[0], policy_index=state[1], controls=mdp.controls, axes=mdp.axes, mdp=rec,
                     solver={}, path=str(path))
    _check(table, mdp, where)
    if state[0].shape != (mdp.steps, mdp.n_states) or state[4].shape != (settings.max_iter,):
        raise TableError(f"{where} holds arrays of the wrong shape for this MDP")
    return state
