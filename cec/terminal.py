"""Terminal costs for the CEC controller.

A terminal cost is any callable ``terminal(k_N, e_N) -> scalar`` that accepts a
CasADi scalar ``k_N`` (the reference index of the last predicted state, a
numeric parameter reduced modulo the reference period at solve time) and a
CasADi ``3 x 1`` error state ``e_N = (ex, ey, eth)`` (``eth`` not wrapped:
terminal costs must be ``2 pi`` periodic in it). A ``casadi.Function`` with two
inputs ``(1 x 1, 3 x 1)`` qualifies as well.

:func:`terminal_from_table` turns a GPI value table ``V[T, X, Y, H]`` into such a
cost with ``casadi.interpolant`` (the hook for the hybrid CEC/GPI controller).
"""

from __future__ import annotations

import math
from typing import Any

import casadi as ca
import numpy as np

__all__ = ["terminal_from_table"]


def _strictly_increasing(ax: np.ndarray, name: str) -> None:
    if ax.ndim != 1 or ax.size < 2 or not np.all(np.diff(ax) > 0):
        raise ValueError(f"table axis {name} must be 1-D, strictly increasing and hold >= 2 nodes")


def terminal_from_table(table: Any, *, scale: float = 1.0, method: str = "linear") -> ca.Function:
    """Terminal cost ``scale * V(k_N, e_N)`` interpolated from a value table.

    Args:
        table: object with ``.value`` ``[T, X, Y, H]`` and ``.axes = (t [T], x [X], y [Y], theta [H])``
            (e.g. :class:`gpi_jax.tables.Table`). ``t`` must be ``0 .. T-1``; ``theta`` must be uniform
            and span less than ``2 pi`` (the last node is *not* the first plus ``2 pi``).
        scale: multiplies the interpolated value.
        method: ``casadi.interpolant`` method (``"linear"``).

    Returns:
        ``casadi.Function`` ``V(k, e) -> scalar``: multilinear in ``(x, y, theta)`` and periodic in
        ``theta`` (period ``2 pi``) and in ``k`` (period ``T``); ``x, y`` are clamped to the grid, so the
        value is constant beyond the extent. ``k`` is expected to be an integer (the CEC passes
        ``(k + N) mod T``); between integers it interpolates linearly, wrapping from ``T-1`` to ``0``.
    """
    value = np.asarray(table.value, dtype=float)
    t_ax, x_ax, y_ax, th_ax = (np.asarray(a, dtype=float).ravel() for a in table.axes)
    if value.ndim != 4 or value.shape != (t_ax.size, x_ax.size, y_ax.size, th_ax.size):
        raise ValueError(f"table value shape {value.shape} does not match its axes "
                         f"{(t_ax.size, x_ax.size, y_ax.size, th_ax.size)}")
    if not np.all(np.isfinite(value)):
        raise ValueError("table value must be finite (replace inf by a large penalty first)")
    T = t_ax.size
    if not np.array_equal(t_ax, np.arange(T, dtype=float)):
        raise ValueError("table axis t must be 0 .. T-1")
    for name, ax in (("x", x_ax), ("y", y_ax), ("theta", th_ax)):
        _strictly_increasing(ax, name)
    two_pi = 2.0 * math.pi
    if th_ax[-1] - th_ax[0] >= two_pi - 1e-12:
        raise ValueError("table axis theta must span less than 2 pi (periodic grid without duplicate node)")
    th0 = float(th_ax[0])
    # Periodic closure: append k = T (copy of k = 0) and theta_0 + 2 pi (copy of theta_0).
    v_ext = np.concatenate([value, value[:1]], axis=0)
    v_ext = np.concatenate([v_ext, v_ext[..., :1]], axis=3)
    t_ext = np.append(t_ax, float(T))
    th_ext = np.append(th_ax, th0 + two_pi)
    interp = ca.interpolant("V_table", method, [t_ext, x_ax, y_ax, th_ext], v_ext.ravel(order="F"))

    k = ca.SX.sym("k")
    e = ca.SX.sym("e", 3)
    kk = k - T * ca.floor(k / T)
    xx = ca.fmin(ca.fmax(e[0], x_ax[0]), x_ax[-1])
    yy = ca.fmin(ca.fmax(e[1], y_ax[0]), y_ax[-1])
    tt = e[2] - two_pi * ca.floor((e[2] - th0) / two_pi)
    val = scale * interp(ca.vertcat(kk, xx, yy, tt))
    return ca.Function("terminal_table", [k, e], [val], ["k", "e"], ["V"])
