"""Motion models: the vehicle's mean move in one step, as one function for numpy, jax.numpy and casadi.

A motion is ``motion(theta, u1, u2, dt, xp) -> (dx, dy, dth)``: the mean change of the world pose
``(x [m], y [m], theta [rad])`` in ``dt`` seconds under the control ``(u1, u2)``, written once
against the array namespace ``xp``. It may depend on the heading and the controls, never on the
position: that keeps the error-state step a shift on the grid (:mod:`gpi_jax.dp.transitions`).

Built-ins (``Problem(motion=name)``), each with its controls' names and units:

* ``"unicycle"`` (default): ``dt [v cos th, v sin th, w]``; ``u = (v [m/s], w [rad/s])``.
* ``"unicycle_exact"``: the unicycle integrated along its arc, ``dt v [cos, sin](th + w dt / 2)
  sinc(w dt / 2)`` and ``dt w``; the position move depends on ``w`` as well.
* ``"bicycle"``: the kinematic bicycle about the rear axle, ``dt [v cos th, v sin th, v tan(delta) / L]``
  with ``L = Problem.wheelbase``; ``u = (v [m/s], delta [rad])``, ``delta`` within ``w_bounds``
  (inside ``(-pi/2, pi/2)``).
* ``"dubins"``: constant speed ``Problem.speed``, ``dt [s cos th, s sin th, w]``; one control
  ``w [rad/s]`` (the first control is unused: the grid gives it one node).

A user callable is accepted too; it is checked on sample inputs (finite, real, broadcastable).
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
from typing import Any

import numpy as np

__all__ = ["MOTIONS", "Motion", "builtin_motion", "check_motion", "motion_fingerprint", "sinc"]

#: The built-in motions by name.
MOTIONS = ("unicycle", "unicycle_exact", "bicycle", "dubins")

_SMALL = 1e-4  # below this |a|, sinc's series (exact to float64 rounding there) replaces sin(a) / a


def sinc(a: Any, xp: Any = np) -> Any:
    """``sin(a) / a`` with its value 1 at 0, for numpy, jax.numpy and casadi (no division by 0)."""
    series = 1.0 - a * a / 6.0 + a * a * a * a / 120.0
    if hasattr(xp, "if_else"):  # casadi
        return xp.if_else(xp.fabs(a) < _SMALL, series, xp.sin(a) / a)
    small = xp.abs(a) < _SMALL
    safe = xp.where(small, 1.0, a)
    return xp.where(small, series, xp.sin(safe) / safe)


@dataclasses.dataclass(frozen=True)
class Motion:
    """A motion bound to its parameters, with its controls' names and units.

    Attributes:
        name: a built-in name or ``"user:<function name>"``.
        fn: ``fn(theta, u1, u2, dt, xp) -> (dx, dy, dth)``.
        controls: names of the controls the motion reads (one or two).
        units: their units.
    """

    name: str
    fn: Any
    controls: tuple[str, ...] = ("v", "w")
    units: tuple[str, ...] = ("m/s", "rad/s")

    def __call__(self, theta: Any, u1: Any, u2: Any, dt: float, xp: Any = np) -> tuple[Any, Any, Any]:
        return self.fn(theta, u1, u2, dt, xp)

    @property
    def n_controls(self) -> int:
        return len(self.controls)


def _unicycle(theta, v, w, dt, xp):
    return dt * v * xp.cos(theta), dt * v * xp.sin(theta), dt * w


def _unicycle_exact(theta, v, w, dt, xp):
    half = 0.5 * dt * w
    run = dt * v * sinc(half, xp)  # the chord of the arc
    return run * xp.cos(theta + half), run * xp.sin(theta + half), dt * w


@dataclasses.dataclass(frozen=True)
class _Bicycle:
    wheelbase: float

    def __call__(self, theta, v, delta, dt, xp):
        return dt * v * xp.cos(theta), dt * v * xp.sin(theta), dt * v * xp.tan(delta) / self.wheelbase


@dataclasses.dataclass(frozen=True)
class _Dubins:
    speed: float

    def __call__(self, theta, _unused, w, dt, xp):
        return dt * self.speed * xp.cos(theta), dt * self.speed * xp.sin(theta), dt * w


def builtin_motion(name: str, *, wheelbase: float, speed: float) -> Motion:
    """The built-in motion ``name`` (one of :data:`MOTIONS`) with its parameters."""
    if name == "unicycle":
        return Motion(name, _unicycle)
    if name == "unicycle_exact":
        return Motion(name, _unicycle_exact)
    if name == "bicycle":
        return Motion(name, _Bicycle(float(wheelbase)), ("v", "delta"), ("m/s", "rad"))
    if name == "dubins":
        return Motion(name, _Dubins(float(speed)), ("w",), ("rad/s",))
    raise ValueError(f"motion must be one of {MOTIONS} or a callable motion(theta, u1, u2, dt, xp), got {name!r}")


def _samples(v_bounds, w_bounds) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Headings, first and second controls ``[16, 5, 5]`` over the control box: the checks' inputs."""
    th = np.linspace(-math.pi, math.pi, 16, endpoint=False)
    u1, u2 = np.linspace(*v_bounds, 5), np.linspace(*w_bounds, 5)
    return np.meshgrid(th, u1, u2, indexing="ij")


def check_motion(fn: Any, dt: float, v_bounds, w_bounds, what: str = "motion") -> None:
    """Raises ValueError unless ``fn(theta, u1, u2, dt, np)`` gives three finite real arrays on the samples."""
    th, u1, u2 = _samples(v_bounds, w_bounds)
    try:
        with np.errstate(all="ignore"):  # a non-finite result is reported below, not warned about
            out = fn(th, u1, u2, dt, np)
            parts = [np.broadcast_to(np.asarray(o), th.shape) for o in out]
    except Exception as exc:  # noqa: BLE001 - any failure is the user's function's
        raise ValueError(f"{what} {fn!r} failed on numpy arrays of shape {th.shape}: "
                         f"{type(exc).__name__}: {exc}") from None
    if len(parts) != 3:
        raise ValueError(f"{what} {fn!r} must return three arrays (dx, dy, dth), got {len(parts)}")
    for name, part in zip(("dx", "dy", "dth"), parts, strict=True):
        if np.iscomplexobj(part) or not np.all(np.isfinite(part.astype(float))):
            bad = np.argwhere(~np.isfinite(part.astype(complex)))[0] if not np.iscomplexobj(part) else None
            where = "" if bad is None else (f" at theta={th[tuple(bad)]:.3g}, u1={u1[tuple(bad)]:.3g}, "
                                            f"u2={u2[tuple(bad)]:.3g}")
            raise ValueError(f"{what} {fn!r} returned a non-finite or complex {name}{where} "
                             "(every control in the box must give a finite move)")


def motion_fingerprint(fn: Any, dt: float, v_bounds, w_bounds) -> str:
    """First 16 hex digits of a SHA-256 of ``fn`` on the sample inputs: a user motion's identity in a table."""
    th, u1, u2 = _samples(v_bounds, w_bounds)
    vals = np.stack([np.broadcast_to(np.asarray(o, dtype=float), th.shape) for o in fn(th, u1, u2, dt, np)])
    return hashlib.sha256(np.ascontiguousarray(vals).tobytes()).hexdigest()[:16]
