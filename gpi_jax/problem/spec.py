"""The tracking problem: one definition of world, reference, dynamics and cost.

Everything physical lives here and is shared by the GPI core, the CasADi CEC
controller and the simulator. Functions are written once against an array
namespace ``xp`` (``numpy``, ``jax.numpy`` or ``casadi``), so the same formula
serves numeric arrays and symbolic expressions. States and controls are passed
as separate components (``ex, ey, eth``), which works for all three namespaces.

Conventions (see ``docs/problem.md``):
    world state ``x = (px, py, theta)``, control ``u = (v, w)``,
    error state ``e = (ex, ey, eth)`` with ``eth = wrap(theta - alpha_k)``,
    motion ``x' = x + dt [v cos theta, v sin theta, w] + noise``,
    noise ``~ N(0, diag(sigma)^2)`` (``sigma`` are standard deviations).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any

import numpy as np

from gpi_jax.problem.checks import check_scales, check_track
from gpi_jax.problem.inputs import (
    as_matrix,
    check_user_cost,
    checked_state,
    checked_track,
    finite_number,
    finite_tuple,
    parse_obstacles,
    read_track,
)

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
    "checked_state",
]

#: Built-in state costs: ``"norm"``, the scored metric's own shape (smoothed
#: ``w_pos ||e_p|| + w_head |wrap(eth)|``), and ``"quadratic"``
#: (``ep' Q ep + q (1 - cos eth)^2``). A callable ``cost(ex, ey, eth, xp)`` is a user state cost.
COST_KINDS = ("norm", "quadratic")

Pair = tuple[float, float]

_LISSAJOUS_PERIOD = 100  # the default ref_period (a track replaces it by its own length)


@dataclasses.dataclass(frozen=True)
class RecordedCost:
    """A user state cost known only by its record in a table (name and fingerprint on the grid).

    A loaded table cannot rebuild the user's function: its ``problem.cost`` is this stand-in,
    which refuses to be evaluated. Pass the :class:`Problem` that holds the function to the
    table's consumers instead (they check it against this record).
    """

    name: str  # "user:<function name>"
    digest: str  # SHA-256 of the state cost on the table's grid

    def __call__(self, *_args: Any) -> Any:
        raise ValueError(f"this table was solved with the user cost {self.name!r}; pass the Problem that holds "
                         "that function (e.g. load_policy(path, problem=...))")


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
        sigma: motion-noise standard deviations ``(x [m], y [m], theta [rad])``.
        cost: ``"norm"``, ``"quadratic"`` or a user state-cost callable (see above).
        w_pos: ``"norm"`` cost: weight of the position error [1/m].
        w_head: ``"norm"`` cost: weight of the heading error [1/rad].
        smoothing: ``"norm"`` cost: ``eps`` of the smoothed absolute value [m and rad].
        Q: ``"quadratic"`` cost: position-error weight, 2x2.
        R: control weight, 2x2 (every cost kind).
        q: ``"quadratic"`` cost: heading-error weight on ``(1 - cos eth)^2``.
        gamma: discount factor in (0, 1).
        v_bounds: ``(v_min, v_max)`` [m/s].
        w_bounds: ``(w_min, w_max)`` [rad/s].
        map_bounds: ``(x_min, x_max, y_min, y_max)`` [m].
        obstacles: discs ``((cx, cy, radius), ...)`` [m].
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
    obstacles: tuple[tuple[float, float, float], ...] = ((-2.0, -2.0, 0.5), (1.0, 2.0, 0.5))
    ref_amplitude: Pair = (2.0, 2.0)
    ref_period: int = 100
    ref_ratio: float = 3.0
    ref_phase: float = math.pi / 2
    track: tuple[tuple[float, float, float], ...] | None = None
    collision_cost: float = 100.0
    safety_margin: float = 0.05

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        set_(self, "Q", as_matrix(self.Q, "Q"))
        set_(self, "R", as_matrix(self.R, "R"))
        for name, positive in (("dt", True), ("q", False), ("w_pos", False), ("w_head", False),
                               ("smoothing", True), ("safety_margin", False), ("collision_cost", False),
                               ("ref_ratio", False), ("ref_phase", None)):
            set_(self, name, finite_number(name, getattr(self, name), positive))
        if not (0.0 < self.gamma < 1.0):
            raise ValueError(f"gamma must lie in (0, 1), got {self.gamma}")
        set_(self, "gamma", float(self.gamma))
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
        obstacles = tuple(finite_tuple("obstacles", ob, 3) for ob in self.obstacles)
        if any(ob[2] <= 0 for ob in obstacles):
            raise ValueError(f"obstacles must be (cx, cy, radius > 0) triples, got {self.obstacles}")
        set_(self, "obstacles", obstacles)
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
        sigma = finite_tuple("sigma", self.sigma, 3)
        if min(sigma) < 0:
            raise ValueError(f"sigma must be three finite standard deviations >= 0, got {self.sigma}")
        set_(self, "sigma", sigma)
        # Absurd scales: a step or a noise draw larger than the map makes every grid meaningless
        # (and the transition kernels as wide as memory allows).
        size = math.hypot(xmax - xmin, ymax - ymin)
        if self.dt * max(abs(v) for v in self.v_bounds) > size:
            raise ValueError(f"dt = {self.dt} s moves the robot up to {self.dt * max(map(abs, self.v_bounds)):.3g} m "
                             f"a step, more than the map's diagonal {size:.3g} m")
        if max(sigma[:2]) > size / 4 or sigma[2] > math.pi:
            raise ValueError(f"sigma {sigma} is absurd for a {size:.3g} m map: position noise must be <= "
                             f"{size / 4:.3g} m, heading noise <= pi rad")
        check_scales(self, size)
        if raw_headings is not None:
            check_track(self, raw_headings)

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
        """The control every controller applies to a non-finite state: stop, do not turn (clipped to U)."""
        return (min(max(0.0, self.v_bounds[0]), self.v_bounds[1]), min(max(0.0, self.w_bounds[0]), self.w_bounds[1]))

    @property
    def omega(self) -> float:
        """Angular frequency ``a`` of the Lissajous reference's x component [rad/s]."""
        return 2.0 * math.pi / (self.ref_period * self.dt)

    @functools.cached_property
    def _track_array(self) -> np.ndarray:
        return np.asarray(self.track, dtype=float)  # [T, 3]


def wrap_angle(a: Any, xp: Any = np) -> Any:
    """Wraps angles to ``[-pi, pi)``; works for numpy, jax.numpy and casadi."""
    two_pi = 2.0 * math.pi
    r = a - two_pi * xp.floor((a + math.pi) / two_pi)
    if hasattr(xp, "where"):
        # (a + pi) / 2pi can round up to the next integer just below pi, which
        # would land one ulp under -pi; fold that back (symbolic casadi skips it).
        r = xp.where(r < -math.pi, r + two_pi, r)
        r = xp.where(r >= math.pi, r - two_pi, r)
    return r


def reference(problem: Problem, k: Any, xp: Any = np) -> tuple[Any, Any, Any]:
    """Reference pose ``(rx, ry, alpha)`` at step ``k`` (any integer, periodic).

    The problem's ``track`` where it has one (``k`` numeric then: numpy or jax.numpy integers);
    else the Lissajous curve, whose ``alpha`` is the heading of the reference velocity, in
    ``(-pi, pi]``.
    """
    if isinstance(k, (int, np.integer)):
        k = int(k) % problem.ref_period  # Python's int: no overflow for any integer step
    if problem.track is not None:
        if not hasattr(xp, "mod"):
            raise TypeError("a track reference is a table of poses: evaluate it at numeric steps k "
                            "(numpy or jax.numpy), not with casadi symbols")
        poses = xp.asarray(problem._track_array)  # [T, 3]
        idx = xp.mod(xp.asarray(k), problem.ref_period)
        return poses[idx, 0], poses[idx, 1], poses[idx, 2]
    a = problem.omega
    b = problem.ref_ratio * a
    # The reference is periodic in k, so reducing k first keeps tau small (and
    # float32-accurate) for arbitrarily long runs; casadi has no mod, and CEC
    # passes numeric k anyway.
    if hasattr(xp, "mod"):
        k = xp.mod(k, problem.ref_period)
    tau = k * problem.dt
    ax, ay = problem.ref_amplitude
    rx = ax * xp.sin(a * tau + problem.ref_phase)
    ry = ay * xp.sin(b * tau)
    alpha = xp.arctan2(ay * b * xp.cos(b * tau), ax * a * xp.cos(a * tau + problem.ref_phase))
    return rx, ry, alpha


def motion(problem: Problem, px: Any, py: Any, th: Any, v: Any, w: Any, xp: Any = np,
           noise: tuple[Any, Any, Any] = (0.0, 0.0, 0.0)) -> tuple[Any, Any, Any]:
    """World motion model ``x' = x + dt [v cos th, v sin th, w] + noise``; angle not wrapped."""
    dt = problem.dt
    return (px + dt * v * xp.cos(th) + noise[0],
            py + dt * v * xp.sin(th) + noise[1],
            th + dt * w + noise[2])


def error_displacement(problem: Problem, eth: Any, v: Any, w: Any, r0: tuple[Any, Any, Any],
                       r1: tuple[Any, Any, Any], xp: Any = np) -> tuple[Any, Any, Any]:
    """Mean move ``d`` of the error state between reference poses ``r0 = r_k`` and ``r1 = r_{k+1}``.

    ``d = dt [v cos(eth + alpha_k), v sin(eth + alpha_k), w] + (r_k - r_{k+1})``, the heading part
    ``dt w + wrap(alpha_k - alpha_{k+1})`` (not wrapped further, so it stays smooth in ``w``). It
    depends on ``(k, eth, u)`` only, not on ``(ex, ey)``: the transition model, the CEC's NLP and
    :func:`error_step` all compose the error dynamics from this one function. Any broadcastable
    shapes; the pose components may be symbols (casadi).
    """
    rx0, ry0, a0 = r0
    rx1, ry1, a1 = r1
    px, py, _ = motion(problem, 0.0, 0.0, eth + a0, v, w, xp)
    _, _, turn = motion(problem, 0.0, 0.0, 0.0, v, w, xp)  # dt w, exactly
    return px + (rx0 - rx1), py + (ry0 - ry1), turn + wrap_angle(a0 - a1, xp)


def error_step(problem: Problem, k: Any, ex: Any, ey: Any, eth: Any, v: Any, w: Any, xp: Any = np,
               noise: tuple[Any, Any, Any] = (0.0, 0.0, 0.0)) -> tuple[Any, Any, Any]:
    """Error dynamics from step ``k`` to ``k + 1``: ``e' = e + d(k, eth, u) + noise``, angle wrapped.

    ``d`` is :func:`error_displacement` between the reference poses of steps ``k`` and ``k + 1``.
    """
    dx, dy, dth = error_displacement(problem, eth, v, w, reference(problem, k, xp), reference(problem, k + 1, xp), xp)
    return ex + dx + noise[0], ey + dy + noise[1], wrap_angle(eth + dth + noise[2], xp)


def smooth_abs(a: Any, eps: float, xp: Any = np) -> Any:
    """``sqrt(a^2 + eps^2) - eps``: ``|a|`` rounded off within ``eps`` of 0 (never above ``|a|``)."""
    return xp.sqrt(a * a + eps * eps) - eps


def state_cost(problem: Problem, ex: Any, ey: Any, eth: Any, xp: Any = np) -> Any:
    """The state part of the stage cost (``problem.cost``, see :class:`Problem`)."""
    if callable(problem.cost):
        return problem.cost(ex, ey, eth, xp)
    if problem.cost == "norm":
        eps = problem.smoothing
        pos = xp.sqrt(ex * ex + ey * ey + eps * eps) - eps
        return problem.w_pos * pos + problem.w_head * smooth_abs(wrap_angle(eth, xp), eps, xp)
    (q00, q01), (_, q11) = problem.Q
    return q00 * ex * ex + 2.0 * q01 * ex * ey + q11 * ey * ey + problem.q * (1.0 - xp.cos(eth)) ** 2


def control_cost(problem: Problem, v: Any, w: Any) -> Any:
    """``u' R u``."""
    (r00, r01), (_, r11) = problem.R
    return r00 * v * v + 2.0 * r01 * v * w + r11 * w * w


def stage_cost(problem: Problem, ex: Any, ey: Any, eth: Any, v: Any, w: Any, xp: Any = np) -> Any:
    """Stage cost ``ep' Q ep + q (1 - cos eth)^2 + u' R u``."""
    return state_cost(problem, ex, ey, eth, xp) + control_cost(problem, v, w)


def collides(problem: Problem, px: Any, py: Any, margin: float = 0.0) -> Any:
    """True where a world position is outside the free space ``F`` (numpy/jax arrays).

    Args:
        px, py: world positions [m], any broadcastable shapes.
        margin: extra clearance [m] added to obstacle radii and map borders.
    """
    xmin, xmax, ymin, ymax = problem.map_bounds
    hit = (px < xmin + margin) | (px > xmax - margin) | (py < ymin + margin) | (py > ymax - margin)
    for cx, cy, r in problem.obstacles:
        hit = hit | ((px - cx) ** 2 + (py - cy) ** 2 < (r + margin) ** 2)
    return hit
