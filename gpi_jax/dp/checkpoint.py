"""Solver checkpoints: the state of a solve, written atomically, resumed only by the same solve.

A checkpoint holds the value and policy tables and the solver's counters, and an *identity*:
the model's fingerprint (a SHA-256 of all its arrays and static fields), the solver settings that
change the result, and whatever the caller adds (the solve CLI adds every ``Problem`` and ``Grid``
field). :func:`load_checkpoint` refuses a checkpoint whose identity differs, naming each field.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from gpi_jax.problem.inputs import real_number
from gpi_jax.tempfiles import unwritable

__all__ = ["CheckpointError", "check_checkpoint_args", "load_checkpoint", "model_fingerprint", "save_checkpoint"]

_VERSION = 2


class CheckpointError(ValueError):
    """A checkpoint that cannot be resumed: unreadable, or from another problem, grid, model or solver."""


def check_checkpoint_args(path, every: Any):
    """``every`` (seconds ``>= 0``; ``inf``: a write only at the end), after refusing a checkpoint ``path``
    that could never be written (a folder, a name under a file, a name the system refuses): checked
    before a solve starts, not at its first write. Without a checkpoint, ``every`` is returned unread.

    Raises:
        ValueError: naming the path or ``checkpoint_every``.
    """
    if path is None:
        return every
    seconds = real_number("checkpoint_every", every)
    if not seconds >= 0:
        raise ValueError(f"checkpoint_every must be a number of seconds >= 0 (inf: at the end only), got {every!r}")
    problem = unwritable(Path(path))
    if problem:
        raise ValueError(f"checkpoint {str(path)!r} {problem}")
    return seconds


def model_fingerprint(model) -> str:
    """SHA-256 over a transition model's arrays (dtype, shape, bytes) and static fields."""
    h = hashlib.sha256()
    for fld in dataclasses.fields(model):
        val = getattr(model, fld.name)
        if hasattr(val, "shape"):
            arr = np.ascontiguousarray(np.asarray(val))
            h.update(f"{fld.name}|{arr.dtype.str}|{arr.shape}|".encode())
            h.update(memoryview(arr.reshape(-1)).cast("B"))
        else:
            h.update(f"{fld.name}={val!r}|".encode())
    return h.hexdigest()


def _jsonable(val: Any) -> Any:
    if isinstance(val, np.ndarray):
        return val.tolist()
    if isinstance(val, np.generic):
        return val.item()
    if isinstance(val, tuple):
        return [_jsonable(v) for v in val]
    return val


def save_checkpoint(path: str | os.PathLike, arrays: dict[str, np.ndarray], counters: dict[str, Any],
                    identity: dict[str, Any]) -> None:
    """Writes a checkpoint atomically (a temporary file in the same folder, then a rename)."""
    from gpi_jax.tempfiles import temporary_file

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    meta = json.dumps({"version": _VERSION, "counters": _jsonable(counters),
                       "identity": {k: _jsonable(v) for k, v in identity.items()}})
    fd, tmp = temporary_file(path)
    try:
        with os.fdopen(fd, "wb") as fh:
            np.savez(fh, __meta__=np.frombuffer(meta.encode(), np.uint8), **arrays)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


#: The counters of a solve's state and the types they must have.
_COUNTERS = {"iteration": int, "history": list, "ended_early": bool, "steps": int, "sweeps": int, "shifted": int}


def _check_arrays(where: str, arrays: dict[str, np.ndarray], tables: dict[str, tuple], n_controls: int) -> None:
    """Each table present with its shape and dtype, values finite, policy indices in range."""
    for name, (shape, dtype, required) in tables.items():
        arr = arrays.get(name)
        if arr is None:
            if required:
                raise CheckpointError(f"{where} lacks the {name} table")
            continue
        if arr.shape != tuple(shape) or arr.dtype != np.dtype(dtype):
            raise CheckpointError(f"{where}: {name} is {arr.dtype} {arr.shape}, expected {np.dtype(dtype)} "
                                  f"{tuple(shape)} for this solve")
        if arr.dtype.kind == "f" and not np.all(np.isfinite(arr)):
            raise CheckpointError(f"{where}: {name} holds non-finite values")
        if arr.dtype.kind == "i" and arr.size and (arr.min() < 0 or arr.max() >= n_controls):
            raise CheckpointError(f"{where}: {name} holds control indices outside [0, {n_controls})")
    extra = sorted(set(arrays) - set(tables))
    if extra:
        raise CheckpointError(f"{where} holds unknown arrays {extra}")


def _check_counters(where: str, counters: Any) -> dict[str, Any]:
    if not isinstance(counters, dict) or set(counters) != set(_COUNTERS):
        raise CheckpointError(f"{where}: its counters are not the solve state's {sorted(_COUNTERS)}")
    for name, kind in _COUNTERS.items():
        val = counters[name]
        ok = isinstance(val, kind) and not (kind is int and isinstance(val, bool))
        if kind is float:
            ok = isinstance(val, (int, float)) and not isinstance(val, bool) and math.isfinite(val)
        if kind is list:
            ok = ok and all(isinstance(v, (int, float)) and math.isfinite(v) for v in val)
        if kind is int:
            ok = ok and val >= 0
        if not ok:
            raise CheckpointError(f"{where}: counter {name} is {val!r}, expected {kind.__name__}")
    return counters


_MAX_META = 2**28  # bytes of the counters and identity (a residual history of millions of iterations)


def _check_members(path: Path, where: str, tables: dict[str, tuple] | None) -> None:
    """Each member's declared size against what this solve's array takes, before any member is read."""
    import zipfile

    try:
        with zipfile.ZipFile(path) as zf:
            infos = zf.infolist()
    except (zipfile.BadZipFile, OSError, ValueError) as exc:
        raise CheckpointError(f"{where} could not be read (damaged?): {exc}") from None
    for info in infos:
        name = info.filename.removesuffix(".npy")
        if name == "__meta__":
            limit = _MAX_META
        elif tables is None:
            continue
        elif name in tables:
            shape, dtype, _ = tables[name]
            limit = math.prod(shape) * 8 + 2**12  # any dtype up to 8 bytes (its check names it), a header
        else:
            raise CheckpointError(f"{where} holds unknown arrays {[name]}")
        if info.file_size > limit:
            raise CheckpointError(f"{where}: {name} declares {info.file_size} bytes, more than the {limit} "
                                  "this solve's state takes (refused before reading)")


def load_checkpoint(path: str | os.PathLike, identity: dict[str, Any], tables: dict[str, tuple] | None = None,
                    n_controls: int = 2**31 - 1) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Reads a checkpoint written for ``identity``; returns ``(arrays, counters)``.

    Args:
        tables: ``{name: (shape, dtype, required)}`` the arrays must match (checked before use).
        n_controls: control indices in an integer table must lie in ``[0, n_controls)``.

    Raises:
        CheckpointError: missing or unreadable, another checkpoint version, written for another
            identity (the message names every field that differs), or holding arrays or counters
            that are not this solve's state (shapes, dtypes, non-finite values, types).
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {str(path)!r} does not exist (nothing to resume)")
    _check_members(path, f"checkpoint {str(path)!r}", tables)
    try:
        with np.load(path, allow_pickle=False) as npz:
            meta = json.loads(bytes(npz["__meta__"]).decode())
            arrays = {name: npz[name] for name in npz.files if name != "__meta__"}
    except Exception as exc:  # noqa: BLE001 - a damaged file fails in many places
        raise CheckpointError(f"checkpoint {str(path)!r} could not be read (damaged?): {exc}") from None
    where = f"checkpoint {str(path)!r}"
    if not isinstance(meta, dict) or meta.get("version") != _VERSION:
        raise CheckpointError(f"{where} has version {meta.get('version') if isinstance(meta, dict) else None}, "
                              f"expected {_VERSION}")
    have, want = meta.get("identity"), {k: _jsonable(v) for k, v in identity.items()}
    if not isinstance(have, dict):
        raise CheckpointError(f"{where} records no identity")
    diff = [f"{key}: checkpoint {have.get(key)!r} vs {want.get(key)!r}"
            for key in sorted(set(have) | set(want)) if have.get(key) != want.get(key)]
    if diff:
        raise CheckpointError(f"{where} belongs to another solve: {'; '.join(diff)}")
    if tables is not None:
        _check_arrays(where, arrays, tables, n_controls)
    return arrays, _check_counters(where, meta.get("counters"))
