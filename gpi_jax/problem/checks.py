"""Checks of a Problem's magnitudes and of a track, run when the Problem is made.

A value that no map can mean is refused (it overflows or hangs later); a track that can be meant but
will score badly (faster than the robot, through an obstacle) is warned about with counts.
"""

from __future__ import annotations

import math
import warnings

import numpy as np

__all__ = ["check_scales", "check_track"]


def _wrap(a):
    return (a + math.pi) % (2 * math.pi) - math.pi

_MAX_MAP = 1e6  # [m]: map coordinates beyond this are refused (squares of them overflow nowhere)


def check_track(problem, raw_headings) -> None:
    """Refuses ``problem.track``'s headings in degrees; warns about a track too fast or through obstacles."""
    track = problem._track_array
    raw = np.asarray(raw_headings, dtype=float)  # [T] as given, before the Problem wrapped them
    step = np.roll(track[:, :2], -1, axis=0) - track[:, :2]
    dist = np.hypot(step[:, 0], step[:, 1])
    moving = dist > 1e-9
    if np.abs(raw).max() > 2 * math.pi and moving.sum() >= 3:
        travel = np.arctan2(step[moving, 1], step[moving, 0])
        agree = lambda th: np.mean(np.abs(_wrap(th[moving] - travel)) < math.pi / 4)  # noqa: E731
        if agree(np.radians(raw)) > 0.8 > agree(raw):
            raise ValueError(f"the track's headings look like degrees (up to {np.abs(raw).max():.4g}; read as "
                             "radians they disagree with the direction of travel): give radians, "
                             "numpy.radians(theta)")
    fast = int((dist / problem.dt > problem.v_bounds[1] * (1 + 1e-9)).sum())
    if fast:
        warnings.warn(f"the track moves faster than v_max = {problem.v_bounds[1]:g} m/s at {fast} of {len(track)} "
                      f"steps (up to {dist.max() / problem.dt:.3g} m/s): no controller can keep up there",
                      UserWarning, stacklevel=4)
    _check_turns(problem, track, dist)
    from gpi_jax.problem.spec import collides  # the spec imports this module

    inside = int(np.sum(collides(problem, track[:, 0], track[:, 1])))
    if inside:
        warnings.warn(f"{inside} of the track's {len(track)} poses lie inside an obstacle or outside the map: "
                      "a safe tracker must leave the track there", UserWarning, stacklevel=4)


def _check_turns(problem, track: np.ndarray, dist: np.ndarray) -> None:
    """Warns where the track turns more in a step than the vehicle can at the track's speed (its motion model,
    the extreme second controls)."""
    need = np.abs(_wrap(np.roll(track[:, 2], -1) - track[:, 2]))  # [T] heading change per step [rad]
    v = np.clip(dist / problem.dt, *problem.v_bounds)
    with np.errstate(all="ignore"):
        can = np.max([np.abs(np.broadcast_to(np.asarray(problem.motion_model(0.0 * v, v, w + 0.0 * v, problem.dt,
                                                                             np)[2], dtype=float), v.shape))
                      for w in problem.w_bounds], axis=0)
    tight = np.isfinite(can) & (need > can * (1 + 1e-6) + 1e-9)
    if tight.any():
        radius = dist[tight] / np.maximum(need[tight], 1e-12)
        warnings.warn(f"the track turns tighter than the vehicle can at {int(tight.sum())} of {len(track)} steps "
                      f"(down to a {radius.min():.3g} m radius; at most {can[tight].min():.3g} of the "
                      f"{need[tight].max():.3g} rad a step needs): every controller swings wide there",
                      UserWarning, stacklevel=5)


def check_scales(problem, size: float) -> None:
    """Refuses magnitudes of ``problem`` no map of diagonal ``size`` [m] can mean (they overflow or hang later)."""
    xmin, xmax, ymin, ymax = problem.map_bounds
    if max(map(abs, problem.map_bounds)) > _MAX_MAP or size > _MAX_MAP:
        raise ValueError(f"map_bounds {problem.map_bounds} reach beyond {_MAX_MAP:g} m; use a smaller unit of length")
    for ob in problem.obstacles:
        bx0, bx1, by0, by1 = ob.bounds()
        if not (xmin - size <= bx0 and bx1 <= xmax + size and ymin - size <= by0 and by1 <= ymax + size):
            what = f"({ob.cx}, {ob.cy}, {ob.radius})" if ob.kind == "disc" else f"{ob.kind} with bounds {ob.bounds()}"
            raise ValueError(f"obstacle {what} lies beyond the map by more than its diagonal {size:.3g} m, "
                             "or is wider than it")
    if max(map(abs, problem.ref_amplitude)) > size:
        raise ValueError(f"ref_amplitude {problem.ref_amplitude} is larger than the map's diagonal {size:.3g} m")
    if problem.dt * max(map(abs, problem.w_bounds)) > 2 * math.pi:
        raise ValueError(f"w_bounds {problem.w_bounds} turn the robot more than a full turn a step "
                         f"(dt = {problem.dt} s)")
    if problem.safety_margin > size:
        raise ValueError(f"safety_margin {problem.safety_margin} m is larger than the map's diagonal {size:.3g} m")
