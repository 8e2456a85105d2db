"""The reference: the Lissajous curve of ``Problem.ref_*``, or a track of poses, periodic in the step."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from gpi_jax.problem.spec import Problem

__all__ = ["wrap_angle", "reference"]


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
