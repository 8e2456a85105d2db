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
import os
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["CheckpointError", "load_checkpoint", "model_fingerprint", "save_checkpoint"]

_VERSION = 1


class CheckpointError(ValueError):
    """A checkpoint that cannot be resumed: unreadable, or from another problem, grid, model or solver."""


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
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    meta = json.dumps({"version": _VERSION, "counters": _jsonable(counters),
                       "identity": {k: _jsonable(v) for k, v in identity.items()}})
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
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


def load_checkpoint(path: str | os.PathLike, identity: dict[str, Any]) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Reads a checkpoint written for ``identity``; returns ``(arrays, counters)``.

    Raises:
        CheckpointError: missing or unreadable, another checkpoint version, or written for another
            identity (the message names every field that differs).
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {str(path)!r} does not exist (nothing to resume)")
    try:
        with np.load(path, allow_pickle=False) as npz:
            meta = json.loads(bytes(npz["__meta__"]).decode())
            arrays = {name: npz[name] for name in npz.files if name != "__meta__"}
    except Exception as exc:  # noqa: BLE001 - a damaged file fails in many places
        raise CheckpointError(f"checkpoint {str(path)!r} could not be read (damaged?): {exc}") from None
    if meta.get("version") != _VERSION:
        raise CheckpointError(f"checkpoint {str(path)!r} has version {meta.get('version')}, expected {_VERSION}")
    have, want = meta["identity"], {k: _jsonable(v) for k, v in identity.items()}
    diff = [f"{key}: checkpoint {have.get(key)!r} vs {want.get(key)!r}"
            for key in sorted(set(have) | set(want)) if have.get(key) != want.get(key)]
    if diff:
        raise CheckpointError(f"checkpoint {str(path)!r} belongs to another solve: {'; '.join(diff)}")
    return arrays, meta["counters"]
