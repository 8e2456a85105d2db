"""The stage cost: a state part chosen by ``Problem.cost`` plus ``u' R u`` (see :class:`gpi_jax.problem.Problem`)."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from gpi_jax.problem.reference import wrap_angle

if TYPE_CHECKING:
    from gpi_jax.problem.spec import Problem

__all__ = ["smooth_abs", "state_cost", "control_cost", "stage_cost"]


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
