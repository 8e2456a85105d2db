"""The tracking problem: one definition of world, reference, dynamics and cost.

Everything physical lives here and is shared by the GPI core, the CasADi CEC
controller and the simulator. Functions are written once against an array
namespace ``xp`` (``numpy``, ``jax.numpy`` or ``casadi``), so the same formula
serves numeric arrays and symbolic expressions. States and controls are passed
as separate components (``ex, ey, eth``), which works for all three namespaces.

Conventions (see ``docs/problem.md``):
    world state ``x = (px, py, theta)``, control ``u = (v, w)``,
    error state ``e = (ex, ey, eth)`` with ``eth = wrap(theta - alpha_k)``,
    motion ``x' = x + m(theta, u, dt) + noise`` with ``m`` the problem's motion
    (:mod:`gpi_jax.problem.motion`; the default unicycle ``dt [v cos theta, v sin theta, w]``),
    noise ``~ N(0, diag(sigma)^2)`` (``sigma`` are standard deviations, constant or ``sigma(u1, u2, xp)``).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
from typing import Any

import numpy as np

from gpi_jax.problem.checks import check_scales, check_track
from gpi_jax.problem.cost import control_cost, smooth_abs, stage_cost, state_cost
from gpi_jax.problem.dynamics import collides, error_displacement, error_step, motion, noise_std
from gpi_jax.problem.inputs import (
    as_matrix,
    check_user_cost,
    checked_state,
    checked_track,
    discount,
    finite_number,
    finite_tuple,
    integer,
    parse_obstacles,
    read_track,
)
from gpi_jax.problem.motion import MOTIONS, Motion, builtin_motion, check_motion, motion_fingerprint
from gpi_jax.problem.obstacles import as_shape
from gpi_jax.problem.recorded import RecordedCost, RecordedFunction
from gpi_jax.problem.recorded import function_record as _function_record
from gpi_jax.problem.reference import reference, wrap_angle

__all__ = [
    "Problem",
    "wrap_angle",
    "reference",
    "read_track",
    "parse_obstacles",
    "motion",
    "error_displacement",
    "error_step",
    "stage_cost",
    "state_cost",
    "smooth_abs",
    "control_cost",
    "collides",
    "COST_KINDS",
    "RecordedCost",
    "RecordedFunction",
    "MOTIONS",
    "noise_std",
    "checked_state",
]

#: Built-in state costs: ``"norm"``, the scored metric's own shape (smoothed
#: ``w_pos ||e_p|| + w_head |wrap(eth)|``), and ``"quadratic"``
#: (``ep' Q ep + q (1 - cos eth)^2``). A callable ``cost(ex, ey, eth, xp)`` is a user state cost.
COST_KINDS = ("norm", "quadratic")

Pair = tuple[float, float]

_LISSAJOUS_PERIOD = 100  # the default ref_period (a track replaces it by its own length)


@dataclasses.dataclass(frozen=True)
class Problem:
    """Frozen, hashable description of the tracking problem.

    World, reference, dynamics and noise default to ``docs/problem.md``. The
    stage cost is ``state_cost(e) + u' R u``; its state part is chosen by ``cost``:

    * ``"norm"`` (default): ``w_pos * s(||e_p||) + w_head * s(|wrap(eth)|)`` with the
      smoothed absolute value ``s(a) = sqrt(a^2 + eps^2) - eps``, ``eps = smoothing``:
      the shape of the scored metric ``C``, differentiable for the CEC's NLP; ``s``
      undercuts ``|a|`` by at most ``eps``;
    * ``"quadratic"``: ``ep' Q ep + q (1 - cos eth)^2`` (the seed report's shape;
      its starting values ``Q = R = I, q = 1, gamma = 0.5`` and tuned CEC values
      ``Q = 10 I, R = 15 I, q = 10, gamma = 0.9`` are one ``replace`` away);
    * a callable ``cost(ex, ey, eth, xp) -> array``, written once against the array
      namespace ``xp`` (numpy, jax.numpy, casadi) like the rest of this module, and
      ``2 pi`` periodic in ``eth`` (the CEC passes unwrapped heading errors).

    The defaults of the weights, ``gamma``, the collision cost and the safety margin
    come from ``benchmarks/tune_gpi.py`` and ``benchmarks/tune_cec.py`` (README).
    ``Q`` and ``R`` accept a scalar (times identity), a diagonal pair or a 2x2
    matrix and are stored as 2x2 tuples.

    Attributes:
        dt: time step [s].
        sigma: motion-noise standard deviations ``(x [m], y [m], theta [rad])``, or a callable
            ``sigma(u1, u2, xp) -> (sx, sy, sth)`` of the control (noise that grows with speed, say).
        cost: ``"norm"``, ``"quadratic"`` or a user state-cost callable (see above).
        w_pos: ``"norm"`` cost: weight of the position error [1/m].
        w_head: ``"norm"`` cost: weight of the heading error [1/rad].
        smoothing: ``"norm"`` cost: ``eps`` of the smoothed absolute value [m and rad].
        Q: ``"quadratic"`` cost: position-error weight, 2x2.
        R: control weight, 2x2 (every cost kind).
        q: ``"quadratic"`` cost: heading-error weight on ``(1 - cos eth)^2``.
        gamma: discount factor in (0, 1) (with a ``horizon``, in (0, 1]).
        v_bounds: ``(low, high)`` of the first control (``v`` [m/s] for every built-in motion; unused by
            ``"dubins"``).
        w_bounds: ``(low, high)`` of the second control (``w`` [rad/s]; the steering angle ``delta`` [rad]
            of ``"bicycle"``).
        map_bounds: ``(x_min, x_max, y_min, y_max)`` [m].
        obstacles: shapes of :mod:`gpi_jax.problem.obstacles` (discs, rectangles, rotated rectangles, convex
            polygons, occupancy grids); a ``(cx, cy, radius)`` triple [m] is a :class:`Disc`.
        ref_amplitude: Lissajous amplitudes ``(Ax, Ay)`` [m].
        ref_period: reference period in steps (the time index is periodic); with a ``track``, its length.
        ref_ratio: frequency ratio ``b / a`` of the y to the x component.
        ref_phase: phase of the x component [rad].
        track: the reference as data, ``[T, 3]`` poses ``(x [m], y [m], theta [rad])`` of steps
            ``0 .. T - 1`` repeated periodically (stored as a tuple of triples, ``theta`` wrapped to
            ``[-pi, pi)``); ``None`` (default) is the Lissajous curve of the ``ref_*`` fields, which a
            track makes unused. :func:`read_track` reads one from a CSV file.
        collision_cost: cost paid by each transition whose successor lies
            outside the free space (obstacle or map), weighted by its probability.
        safety_margin: clearance [m] added to obstacle radii and map borders in the
            GPI model's collision test (the CEC has its own ``safety_margin``); the
            simulator always scores against the true free space.
        motion: a name of :data:`gpi_jax.problem.motion.MOTIONS` (default ``"unicycle"``) or a callable
            ``motion(theta, u1, u2, dt, xp) -> (dx, dy, dth)`` (:mod:`gpi_jax.problem.motion`).
        wheelbase: ``"bicycle"``: the distance ``L`` between the axles [m].
        speed: ``"dubins"``: the constant speed [m/s].
        horizon: ``H`` steps of a finite-horizon problem (no terminal cost; ``None``: discounted, infinite):
            solved by backward induction, its table holds ``H + 1`` stages (:mod:`gpi_jax.dp.horizon`).
    """

    dt: float = 0.5
    sigma: tuple[float, float, float] = (0.04, 0.04, 0.004)
    cost: Any = "norm"
    w_pos: float = 1.0
    w_head: float = 1.0
    smoothing: float = 0.05
    Q: Any = ((30.0, 0.0), (0.0, 30.0))
    R: Any = ((0.05, 0.0), (0.0, 0.05))
    q: float = 3000.0
    gamma: float = 0.95
    v_bounds: Pair = (0.0, 1.0)
    w_bounds: Pair = (-1.0, 1.0)
    map_bounds: tuple[float, float, float, float] = (-3.0, 3.0, -3.0, 3.0)
    obstacles: tuple[Any, ...] = ((-2.0, -2.0, 0.5), (1.0, 2.0, 0.5))
    ref_amplitude: Pair = (2.0, 2.0)
    ref_period: int = 100
    ref_ratio: float = 3.0
    ref_phase: float = math.pi / 2
    track: tuple[tuple[float, float, float], ...] | None = None
    collision_cost: float = 100.0
    safety_margin: float = 0.05
    motion: Any = "unicycle"
    wheelbase: float = 0.5
    speed: float = 0.5
    horizon: int | None = None

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        for name in ("wheelbase", "speed"):
            set_(self, name, finite_number(name, getattr(self, name), True))
        set_(self, "Q", as_matrix(self.Q, "Q"))
        set_(self, "R", as_matrix(self.R, "R"))
        for name, positive in (("dt", True), ("q", False), ("w_pos", False), ("w_head", False),
                               ("smoothing", True), ("safety_margin", False), ("collision_cost", False),
                               ("ref_ratio", False), ("ref_phase", None)):
            set_(self, name, finite_number(name, getattr(self, name), positive))
        set_(self, "horizon", integer("horizon", self.horizon, 1, none_ok=True))
        set_(self, "gamma", discount(self.gamma, self.horizon))
        if not (callable(self.cost) or self.cost in COST_KINDS):
            raise ValueError(f"cost must be one of {COST_KINDS} or a callable cost(ex, ey, eth, xp), got {self.cost!r}")
        if callable(self.cost) and not isinstance(self.cost, RecordedCost):
            check_user_cost(self.cost)
        for name in ("v_bounds", "w_bounds"):
            lo, hi = finite_tuple(name, getattr(self, name), 2)
            if not lo < hi:
                raise ValueError(f"{name} must be (low, high) with low < high, got {(lo, hi)}")
            set_(self, name, (lo, hi))
        xmin, xmax, ymin, ymax = finite_tuple("map_bounds", self.map_bounds, 4)
        if not (xmin < xmax and ymin < ymax):
            raise ValueError(f"map_bounds must be (x_min, x_max, y_min, y_max), got {self.map_bounds}")
        set_(self, "map_bounds", (xmin, xmax, ymin, ymax))
        set_(self, "obstacles", _shapes(self.obstacles))
        if int(self.ref_period) != self.ref_period or self.ref_period < 2:
            raise ValueError(f"ref_period must be an integer >= 2, got {self.ref_period}")
        set_(self, "ref_period", int(self.ref_period))
        raw_headings = None  # the track's headings as given, before wrapping (check_track reads them)
        if self.track is not None:
            given = checked_track(self.track)
            raw_headings = [t for _, _, t in given]
            track = tuple((x, y, float(wrap_angle(t))) for x, y, t in given)
            if self.ref_period not in (len(track), _LISSAJOUS_PERIOD):
                raise ValueError(f"ref_period {self.ref_period} differs from the track's {len(track)} poses "
                                 "(a track sets the period; leave ref_period at its default)")
            set_(self, "track", track)
            set_(self, "ref_period", len(track))
        set_(self, "ref_amplitude", finite_tuple("ref_amplitude", self.ref_amplitude, 2))
        self._check_motion()
        sigma = self._checked_sigma()
        # Absurd scales: a step or a noise draw larger than the map makes every grid meaningless
        # (and the transition kernels as wide as memory allows).
        size = math.hypot(xmax - xmin, ymax - ymin)
        reach = self.step_reach
        if reach > size:
            raise ValueError(f"dt = {self.dt} s moves the robot up to {reach:.3g} m a step, more than the map's "
                             f"diagonal {size:.3g} m")
        if max(sigma[:2]) > size / 4 or sigma[2] > math.pi:
            raise ValueError(f"sigma {sigma} is absurd for a {size:.3g} m map: position noise must be <= "
                             f"{size / 4:.3g} m, heading noise <= pi rad")
        check_scales(self, size)
        if raw_headings is not None:
            check_track(self, raw_headings)

    def _checked_sigma(self) -> tuple[float, float, float]:
        """Validates ``sigma`` (three deviations >= 0, or a function giving finite ones); returns its bound."""
        if not callable(self.sigma):
            sigma = finite_tuple("sigma", self.sigma, 3)
            if min(sigma) < 0:
                raise ValueError(f"sigma must be three finite standard deviations >= 0, got {self.sigma}")
            object.__setattr__(self, "sigma", sigma)
            return sigma
        if isinstance(self.sigma, RecordedFunction):
            return (0.0, 0.0, 0.0)
        check_motion(_as_motion(self.sigma), self.dt, self.v_bounds, self.w_bounds, "sigma")
        if min(self.sigma_bound) < 0:
            raise ValueError(f"sigma {self.sigma!r} must return standard deviations >= 0, got {self.sigma_bound}")
        return self.sigma_bound

    def _check_motion(self) -> None:
        """Validates ``motion`` (a known name, or a callable giving finite moves over the control box)."""
        if isinstance(self.motion, RecordedFunction):
            return
        if callable(self.motion):
            check_motion(self.motion, self.dt, self.v_bounds, self.w_bounds)
        elif self.motion not in MOTIONS:
            raise ValueError(f"motion must be one of {MOTIONS} or a callable motion(theta, u1, u2, dt, xp), "
                             f"got {self.motion!r}")
        if self.motion == "bicycle" and max(map(abs, self.w_bounds)) >= 0.5 * math.pi:
            raise ValueError(f"the bicycle's steering angle bounds w_bounds {self.w_bounds} must lie inside "
                             "(-pi/2, pi/2) [rad]")

    @functools.cached_property
    def motion_model(self) -> Motion:
        """The motion as a :class:`gpi_jax.problem.motion.Motion`: a built-in bound to its parameters, or the user's."""
        if callable(self.motion):
            return Motion(self.motion_record, self.motion)
        return builtin_motion(self.motion, wheelbase=self.wheelbase, speed=self.speed)

    @functools.cached_property
    def motion_record(self) -> str:
        """How a table records the motion: its name, or ``"user:<name>#<fingerprint>"``."""
        return self._record(self.motion, self.motion)

    @functools.cached_property
    def sigma_record(self) -> Any:
        """How a table records the noise: the three deviations, or ``"user:<name>#<fingerprint>"``."""
        return self._record(self.sigma, _as_motion(self.sigma) if callable(self.sigma) else None)

    def _record(self, value: Any, as_motion: Any) -> Any:
        """``value`` as a table records it: a recorded function's record, a user function's name and
        fingerprint (of ``as_motion``, its motion-signature form, on the control box's samples), else itself."""
        if isinstance(value, RecordedFunction):
            return value.record
        if callable(value):
            return _function_record(value, motion_fingerprint(as_motion, self.dt, self.v_bounds, self.w_bounds))
        return value

    @functools.cached_property
    def sigma_bound(self) -> tuple[float, float, float]:
        """The largest noise deviations over the control box ``(x [m], y [m], theta [rad])`` (``sigma`` if constant)."""
        if not callable(self.sigma):
            return self.sigma
        if isinstance(self.sigma, RecordedFunction):
            raise ValueError(f"this problem's sigma is only a record ({self.sigma.record!r}); pass the Problem "
                             "that holds the function")
        u1, u2 = np.meshgrid(np.linspace(*self.v_bounds, 11), np.linspace(*self.w_bounds, 11), indexing="ij")
        out = self.sigma(u1, u2, np)
        return tuple(float(np.max(np.broadcast_to(np.asarray(o, float), u1.shape))) if np.size(o) else 0.0
                     for o in out)

    @property
    def n_controls(self) -> int:
        """Controls the motion reads: 2, or 1 for ``"dubins"`` (whose first control is unused)."""
        return self.motion_model.n_controls

    @property
    def step_reach(self) -> float:
        """The longest position move of one step over the control box [m] (sampled for a user motion)."""
        if isinstance(self.motion, RecordedFunction):
            return self.dt * max(abs(v) for v in self.v_bounds)
        th, u1, u2 = np.meshgrid(np.linspace(-math.pi, math.pi, 8), np.linspace(*self.v_bounds, 9),
                                 np.linspace(*self.w_bounds, 9), indexing="ij")
        dx, dy, _ = self.motion_model(th, u1, u2, self.dt, np)
        return float(np.max(np.hypot(dx, dy)))

    def far_off_map(self, state: Any) -> bool:
        """Whether world ``state (x, y, theta)`` lies beyond the map by more than its diagonal.

        No controller can mean anything there; the CEC answers such states with its fallback
        without building an NLP (whose solver can fail to return on absurd magnitudes).
        """
        xmin, xmax, ymin, ymax = self.map_bounds
        d = math.hypot(xmax - xmin, ymax - ymin)
        x, y = float(state[0]), float(state[1])
        return not (xmin - d <= x <= xmax + d and ymin - d <= y <= ymax + d and abs(float(state[2])) <= 1e6)

    def replace(self, **changes: Any) -> Problem:
        """Returns a copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)

    def as_attrs(self) -> dict[str, Any]:
        """Flat dict of every numeric parameter, as stored in HDF5 attributes.

        ``cost`` is left out: it is recorded by :func:`gpi_jax.io.tables.cost_record`, which also fingerprints a
        user cost on the grid.
        """
        out: dict[str, Any] = {}
        for f in dataclasses.fields(self):
            if f.name == "cost":
                continue
            if f.name in ("motion", "sigma"):
                rec = self.motion_record if f.name == "motion" else self.sigma_record
                out[f.name] = rec if isinstance(rec, str) else np.asarray(rec, dtype=float)
                continue
            if f.name == "obstacles":  # shape records as JSON text (a map with its bits and digest)
                out[f.name] = json.dumps([ob.record() for ob in self.obstacles], sort_keys=True)
                continue
            if f.name == "horizon":  # an infinite horizon records nothing: older tables read as before
                if self.horizon is not None:
                    out[f.name] = np.asarray(self.horizon, dtype=int)
                continue
            if f.name == "track":  # no track (the Lissajous curve) is stored as no poses
                out[f.name] = np.asarray(self.track if self.track is not None else np.zeros((0, 3)), dtype=float)
                continue
            out[f.name] = np.asarray(getattr(self, f.name), dtype=float if f.name != "ref_period" else int)
        return out

    @property
    def cost_name(self) -> str:
        """``"norm"``, ``"quadratic"``, or ``"user:<function name>"``."""
        if isinstance(self.cost, RecordedCost):
            return self.cost.name
        return f"user:{getattr(self.cost, '__name__', type(self.cost).__name__)}" if callable(self.cost) else self.cost

    @property
    def safe_control(self) -> tuple[float, float]:
        """The control every controller applies to a non-finite state: stop, do not turn (clipped to U).

        It is also the one value of an unused first control (``"dubins"``)."""
        return (min(max(0.0, self.v_bounds[0]), self.v_bounds[1]), min(max(0.0, self.w_bounds[0]), self.w_bounds[1]))

    @property
    def omega(self) -> float:
        """Angular frequency ``a`` of the Lissajous reference's x component [rad/s]."""
        return 2.0 * math.pi / (self.ref_period * self.dt)

    @functools.cached_property
    def _track_array(self) -> np.ndarray:
        return np.asarray(self.track, dtype=float)  # [T, 3]


def _shapes(obstacles: Any) -> tuple[Any, ...]:
    """``obstacles`` as a tuple of shapes (a triple is a disc); ValueError names the bad one."""
    if not isinstance(obstacles, (tuple, list)):
        raise TypeError(f"obstacles must be a tuple of shapes or (cx, cy, radius) triples, got {obstacles!r}")
    shapes = []
    for i, ob in enumerate(obstacles):
        try:
            shapes.append(as_shape(ob))
        except (TypeError, ValueError) as exc:
            raise ValueError(f"obstacles[{i}]: {exc}") from None
    return tuple(shapes)


def _as_motion(sigma: Any) -> Any:
    """A noise function ``sigma(u1, u2, xp)`` with a motion's signature (for the motion's checks)."""
    return lambda _theta, u1, u2, _dt, xp: sigma(u1, u2, xp)
