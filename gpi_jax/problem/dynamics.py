"""The dynamics: the world motion, the noise, the error-state step and the free-space test.

Written once against an array namespace ``xp`` (numpy, jax.numpy, casadi) and shared by the GPI
model, the CEC's NLP and the simulator.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from gpi_jax.problem.reference import reference, wrap_angle

if TYPE_CHECKING:
    from gpi_jax.problem.spec import Problem

__all__ = ["motion", "noise_std", "error_displacement", "error_step", "collides"]


def motion(problem: Problem, px: Any, py: Any, th: Any, v: Any, w: Any, xp: Any = np,
           noise: tuple[Any, Any, Any] = (0.0, 0.0, 0.0)) -> tuple[Any, Any, Any]:
    """World motion ``x' = x + m(th, u, dt) + noise`` with the problem's motion ``m``; angle not wrapped.

    ``noise`` is added as given (already scaled: see :func:`noise_std`).
    """
    dx, dy, dth = problem.motion_model(th, v, w, problem.dt, xp)
    return px + dx + noise[0], py + dy + noise[1], th + dth + noise[2]


def noise_std(problem: Problem, v: Any, w: Any, xp: Any = np) -> tuple[Any, Any, Any]:
    """The noise's standard deviations ``(x [m], y [m], theta [rad])`` under control ``(v, w)`` (broadcast)."""
    if callable(problem.sigma):
        return tuple(problem.sigma(v, w, xp))
    return problem.sigma


def error_displacement(problem: Problem, eth: Any, v: Any, w: Any, r0: tuple[Any, Any, Any],
                       r1: tuple[Any, Any, Any], xp: Any = np) -> tuple[Any, Any, Any]:
    """Mean move ``d`` of the error state between reference poses ``r0 = r_k`` and ``r1 = r_{k+1}``.

    ``d = m(eth + alpha_k, u, dt) + (r_k - r_{k+1})`` with the problem's motion ``m`` (the unicycle's
    ``dt [v cos, v sin](eth + alpha_k)``), the heading part ``m_th + wrap(alpha_k - alpha_{k+1})``
    (not wrapped further, so it stays smooth in ``u``). It
    depends on ``(k, eth, u)`` only, not on ``(ex, ey)``: the transition model, the CEC's NLP and
    :func:`error_step` all compose the error dynamics from this one function. Any broadcastable
    shapes; the pose components may be symbols (casadi).
    """
    rx0, ry0, a0 = r0
    rx1, ry1, a1 = r1
    px, py, turn = problem.motion_model(eth + a0, v, w, problem.dt, xp)
    return px + (rx0 - rx1), py + (ry0 - ry1), turn + wrap_angle(a0 - a1, xp)


def error_step(problem: Problem, k: Any, ex: Any, ey: Any, eth: Any, v: Any, w: Any, xp: Any = np,
               noise: tuple[Any, Any, Any] = (0.0, 0.0, 0.0)) -> tuple[Any, Any, Any]:
    """Error dynamics from step ``k`` to ``k + 1``: ``e' = e + d(k, eth, u) + noise``, angle wrapped.

    ``d`` is :func:`error_displacement` between the reference poses of steps ``k`` and ``k + 1``.
    """
    dx, dy, dth = error_displacement(problem, eth, v, w, reference(problem, k, xp), reference(problem, k + 1, xp), xp)
    return ex + dx + noise[0], ey + dy + noise[1], wrap_angle(eth + dth + noise[2], xp)


def collides(problem: Problem, px: Any, py: Any, margin: float = 0.0, xp: Any = np) -> Any:
    """True where a world position is outside the free space ``F`` (numpy/jax arrays).

    Outside the map, or inside an obstacle (each shape's exact test,
    :meth:`gpi_jax.problem.obstacles.Disc.inside` and its siblings).

    Args:
        px, py: world positions [m], any broadcastable shapes.
        margin: extra clearance [m] added to obstacles and map borders.
        xp: ``numpy`` or ``jax.numpy``.
    """
    xmin, xmax, ymin, ymax = problem.map_bounds
    hit = (px < xmin + margin) | (px > xmax - margin) | (py < ymin + margin) | (py > ymax - margin)
    for ob in problem.obstacles:
        hit = hit | ob.inside(px, py, margin, xp)
    return hit
