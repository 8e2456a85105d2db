"""Checks and readers of user input: numbers, matrices, costs, states, tracks, obstacle lists.

Each raises ``ValueError`` (or ``TypeError`` for a value of the wrong kind) naming the bad value
and what was expected; :class:`gpi_jax.problem.Problem` and the command lines use them.
"""

from __future__ import annotations

import csv
import math
import numbers
import os
from typing import Any

import numpy as np

__all__ = ["NotAnInteger", "as_matrix", "check_user_cost", "checked_state", "checked_track", "discount",
           "finite_number", "finite_tuple", "integer", "parse_obstacles", "read_track", "real_array", "real_number"]

Pair = tuple[float, float]


def as_matrix(value: Any, name: str) -> tuple[Pair, Pair]:
    """Normalises a scalar (times identity), a diagonal pair or a 2x2 matrix."""
    arr = real_array(name, value)
    if arr.ndim == 0:
        arr = float(arr) * np.eye(2)
    elif arr.shape == (2,):
        arr = np.diag(arr)
    if arr.shape != (2, 2):
        raise ValueError(f"{name} must be a scalar, a pair or a 2x2 matrix, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite, got {arr.tolist()}")
    if not np.allclose(arr, arr.T):
        raise ValueError(f"{name} must be symmetric, got {arr.tolist()}")
    if np.linalg.eigvalsh(arr).min() < 0:
        raise ValueError(f"{name} must be positive semi-definite, got {arr.tolist()}")
    return ((float(arr[0, 0]), float(arr[0, 1])), (float(arr[1, 0]), float(arr[1, 1])))


def checked_state(state: Any) -> tuple[np.ndarray, bool]:
    """The controllers' contract for their input: ``(state [3] float64, finite)``.

    Raises:
        ValueError: ``state`` is not three numbers ``(x [m], y [m], theta [rad])``.
    """
    try:
        x = np.asarray(state, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"state must be (x, y, theta) numbers, got {state!r}") from None
    if x.shape != (3,):
        raise ValueError(f"state must be (x, y, theta), shape (3,), got shape {x.shape}")
    return x, bool(np.all(np.isfinite(x)))


def checked_track(track: Any) -> tuple[tuple[float, float, float], ...]:
    """A track as a tuple of ``(x, y, theta)`` triples; ValueError unless ``[T >= 2, 3]`` finite."""
    try:
        arr = np.asarray(track, dtype=float)
    except (TypeError, ValueError):
        raise TypeError(f"track must be [T, 3] numbers (x, y, theta per step), got {type(track).__name__}") from None
    if arr.ndim != 2 or arr.shape[1] != 3 or arr.shape[0] < 2:
        raise ValueError(f"track must have shape [T >= 2, 3] (x, y, theta per step), got shape {arr.shape}")
    bad = np.argwhere(~np.isfinite(arr))
    if bad.size:
        raise ValueError(f"track must be finite; pose {int(bad[0, 0])} is {arr[bad[0, 0]].tolist()}")
    return tuple((float(x), float(y), float(t)) for x, y, t in arr)


_MAX_TRACK_BYTES = 2**26  # a million poses of 60 characters


def read_track(path: str | os.PathLike) -> np.ndarray:
    """Reads a track from a CSV file: one ``x, y, theta`` row per step ([m], [m], [rad]).

    A first row that is not numbers is taken for a header. Returns ``[T, 3]`` float64.

    Raises:
        ValueError: the file is missing, or a row is not three numbers (naming the line), or the
            poses are fewer than 2 or not finite.
    """
    if os.path.exists(path) and not os.path.isfile(path):  # a FIFO or a device would block the reader
        raise ValueError(f"track file {str(path)!r} is not a regular file")
    if os.path.isfile(path) and os.path.getsize(path) > _MAX_TRACK_BYTES:
        raise ValueError(f"track file {str(path)!r} has {os.path.getsize(path)} bytes, more than the "
                         f"{_MAX_TRACK_BYTES} a track of poses takes")
    try:
        with open(path, newline="") as f:
            rows = [(i, r) for i, r in enumerate(csv.reader(f), start=1) if r and any(c.strip() for c in r)]
    except OSError as exc:
        raise ValueError(f"track file {str(path)!r} cannot be read: {exc.strerror or exc}") from None
    out = []
    for n, (line, row) in enumerate(rows):
        try:
            vals = [float(c) for c in row]
        except ValueError:
            if n == 0:
                continue  # a header
            raise ValueError(f"track file {str(path)!r} line {line}: expected three numbers x, y, theta, "
                             f"got {row}") from None
        if len(vals) != 3:
            raise ValueError(f"track file {str(path)!r} line {line}: expected three numbers x, y, theta, got {row}")
        out.append(vals)
    arr = np.asarray(out, dtype=float).reshape(-1, 3)
    checked_track(arr)
    return arr


def parse_obstacles(text: str) -> tuple[tuple[float, float, float], ...]:
    """Obstacle discs from ``"CX,CY,R;CX,CY,R;..."`` [m] (``"none"`` or ``""``: no obstacles).

    Raises:
        ValueError: a part is not three numbers (naming it).
    """
    if text.strip().lower() in ("", "none"):
        return ()
    out = []
    for part in text.split(";"):
        try:
            vals = tuple(float(c) for c in part.split(","))
        except ValueError:
            vals = ()
        if len(vals) != 3 or not all(math.isfinite(v) for v in vals) or vals[2] <= 0:
            raise ValueError(f"obstacle {part.strip()!r} must be 'CX,CY,R' with radius R > 0 (discs separated by ';')")
        out.append(vals)
    return tuple(out)


class NotAnInteger(TypeError, ValueError):
    """A count that is not an integer: a wrong kind (TypeError) of a bad value (ValueError), caught as either."""


def real_number(name: str, value: Any) -> float:
    """``value`` as a float: one real number (a bool, a string, a complex number or an array is refused).

    Raises:
        TypeError: naming ``name`` and the value.
    """
    if isinstance(value, (bool, np.bool_)):
        raise TypeError(f"{name} must be a real number, got {value!r}")
    if isinstance(value, numbers.Real):  # int, float, numpy's, Fraction
        return float(value)
    try:
        kind = np.asarray(value).dtype.kind if np.ndim(value) == 0 else "array"  # a 0-d (numpy, JAX) array
    except (TypeError, ValueError):
        kind = "?"
    if kind not in ("i", "u", "f"):
        raise TypeError(f"{name} must be a real number, got {value!r}")
    return float(value)


def real_array(name: str, value: Any, *, bools: bool = False) -> np.ndarray:
    """``value`` as a float64 array of real numbers (a cast would drop a complex part, or take a bool for 0/1).

    Args:
        bools: booleans are numbers 0 and 1 here (a deterministic transition matrix).

    Raises:
        TypeError: complex, boolean, string or ragged entries, naming ``name``.
    """
    try:
        arr = np.asarray(value)
    except (TypeError, ValueError) as exc:  # ragged nesting
        raise TypeError(f"{name} must be an array of real numbers: {exc}") from None
    if not bools and isinstance(value, (list, tuple)) and any(isinstance(v, (bool, np.bool_)) for v in value):
        raise TypeError(f"{name} must be real numbers, got boolean values among {value!r}")  # numpy casts them
    if arr.dtype.kind == "O" and all(isinstance(v, numbers.Real) and not isinstance(v, (bool, np.bool_))
                                     for v in arr.ravel()):
        return arr.astype(float)  # numbers held as objects (a pandas column)
    if arr.dtype.kind not in ("i", "u", "f") + (("b",) if bools else ()):
        what = {"c": "complex", "b": "boolean", "U": "string", "S": "string"}.get(arr.dtype.kind, arr.dtype.name)
        raise TypeError(f"{name} must be real numbers, got {what} values (dtype {arr.dtype})")
    return arr.astype(float, copy=False)


def discount(gamma: Any, horizon: int | None) -> float:
    """``gamma`` as a float in ``(0, 1)``, or 1 as well where there is a finite ``horizon`` (an undiscounted sum).

    Raises:
        TypeError: ``gamma`` is not a real number (a bool or a string is not).
        ValueError: naming the range and the value.
    """
    g = real_number("gamma", gamma)
    if not (0.0 < g < 1.0 or (horizon is not None and g == 1.0)):
        raise ValueError(f"gamma must lie in (0, 1){' or be 1' if horizon is not None else ''}, got {gamma}")
    return g


def integer(name: str, value: Any, minimum: int, *, none_ok: bool = False) -> int | None:
    """``value`` as an int ``>= minimum`` (``None`` passes through where ``none_ok``).

    Raises:
        NotAnInteger: ``value`` is not an integer (a bool or a float with a fraction is not).
        ValueError: ``value < minimum``.
    """
    if value is None and none_ok:
        return None
    try:
        ok = not isinstance(value, bool) and int(value) == value
    except (TypeError, ValueError, OverflowError):
        ok = False
    if not ok:
        raise NotAnInteger(f"{name} must be an integer{' or None' if none_ok else ''}, got {value!r}")
    if value < minimum:
        raise ValueError(f"{name} must be >= {minimum}, got {value}")
    return int(value)


def finite_number(name: str, value: Any, positive: bool | None) -> float:
    """``value`` as a float; finite, and ``> 0`` (``positive``), ``>= 0`` (``False``) or any (``None``)."""
    val = real_number(name, value)
    if not math.isfinite(val) or (positive and val <= 0) or (positive is False and val < 0):
        need = {True: " > 0", False: " >= 0", None: ""}[positive]
        raise ValueError(f"{name} must be a finite number{need}, got {value!r}")
    return val


def finite_tuple(name: str, value: Any, n: int) -> tuple[float, ...]:
    """``value`` as ``n`` finite floats."""
    try:
        vals = tuple(float(v) for v in np.ravel(real_array(name, value)))
    except TypeError:
        raise TypeError(f"{name} must hold {n} real numbers, got {value!r}") from None
    if len(vals) != n or not all(math.isfinite(v) for v in vals):
        raise ValueError(f"{name} must hold {n} finite numbers, got {value!r}")
    return vals


def check_user_cost(fn: Any) -> None:
    """Raises ValueError unless ``fn(ex, ey, eth, np)`` gives finite values of the broadcast shape."""
    ex, ey, eth = np.array([0.0, 0.3, -1.0]), np.array([0.0, -0.2, 0.5]), np.array([0.0, 3.0, -2.0])
    try:
        with np.errstate(all="ignore"):  # a non-finite result is reported below, not warned about
            raw = np.asarray(fn(ex, ey, eth, np))
            if np.iscomplexobj(raw):
                raise TypeError(f"it returned complex values ({raw.dtype}); a cost is real")
            val = np.broadcast_to(np.asarray(raw, dtype=float), ex.shape)
    except Exception as exc:  # noqa: BLE001 - any failure is the user's function's
        raise ValueError(f"user cost {fn!r} failed on numpy arrays of shape (3,): "
                         f"{type(exc).__name__}: {exc}") from None
    if not np.all(np.isfinite(val)):
        raise ValueError(f"user cost {fn!r} must return finite values, got {val.tolist()}")
