"""Terminal costs for the CEC controller.

A terminal cost is any callable ``terminal(k_N, e_N) -> scalar`` that accepts a
CasADi scalar ``k_N`` (the reference index of the last predicted state, a
numeric parameter reduced modulo the reference period at solve time) and a
CasADi ``3 x 1`` error state ``e_N = (ex, ey, eth)`` (``eth`` not wrapped:
terminal costs must be ``2 pi`` periodic in it). A ``casadi.Function`` with two
inputs ``(1 x 1, 3 x 1)`` qualifies as well.

:class:`QuadraticTableTerminal` fits such a cost to a GPI value table at every solve (the
hybrid's terminal; an exact multilinear interpolant of the table was tried and dropped: its kinks
and the collision walls it copies misled the NLP).
"""

from __future__ import annotations

import math
from typing import Any

import casadi as ca
import numpy as np

from gpi_jax.dp.interp import multilinear, periodic_index

__all__ = ["QuadraticTableTerminal"]


class QuadraticTableTerminal:
    """Smooth terminal cost from a value table: a local quadratic fit, refitted at every solve.

    A multilinear interpolant of ``V`` has kinks at every node, which stalls Newton-type NLP
    solvers. Instead, at each solve the table's ``V(k_N, .)`` is fitted by least squares on the
    ``(2 radius + 1)^3`` nodes around the predicted terminal error with a quadratic in the
    periodic features ``f(e) = (ex, ey, sin eth, 1 - cos eth)``; the Hessian is projected onto
    the positive semi-definite cone, so the terminal cost is smooth and convex in ``f``. The fit
    enters the NLP as parameters (``f0``, gradient, Hessian), so the NLP is still built once.
    With ``box = (bx [m], by [m], bth [rad])`` the fit instead samples the table's multilinear
    interpolant at ``points^3`` points spread over ``e_guess +- box``: a neighbourhood of a fixed
    physical size, whatever the node spacing (on a heading axis concentrated near 0, three nodes
    span only a few hundredths of a radian, and a fit over them extrapolates wildly).
    With ``split_state_cost``, the quadratic is fitted to ``V - state_cost`` and the problem's exact
    state cost is added back in the NLP: ``V = l + gamma E[V']`` inherits the kink of a norm-shaped
    ``l`` at ``e = 0``, which no quadratic follows, while the expectation is smooth.
    With ``clearance`` [m], samples whose world position is within that distance of a disc are left
    out of the fit (and the fit is zero when most are): V's collision wall is the NLP constraints' job.
    Other shapes (walls, shelves, maps) are not: between two walls closer than the fit's box the
    filter leaves one side or nothing, and the hybrid then stalls at an aisle's mouth (the warehouse
    of ``notebooks/own_vehicle.ipynb``: seeds 0-49, mean C 48.5 with the filter on every shape).
    With ``problem`` given, the table must have been solved for it (``gpi_jax.io.tables.check_table``).
    ``benchmarks/tune_hybrid.py`` chooses the neighbourhood (README).

    Attributes:
        n_params: parameters appended to the NLP's parameter vector (4 + 4 + 16).
    """

    n_params = 24

    def __init__(self, table: Any, *, radius: int = 1, scale: float = 1.0, problem: Any = None,
                 box: tuple[float, float, float] | None = None, points: int = 5,
                 split_state_cost: bool = False, clearance: float | None = None) -> None:
        if problem is not None:
            from gpi_jax.io.tables import check_table

            check_table(table, problem)  # the terminal must be the value of the problem the NLP solves
        if split_state_cost and problem is None:
            raise ValueError("split_state_cost needs the problem (its state cost is added exactly)")
        if clearance is not None and (problem is None or not (math.isfinite(clearance) and clearance >= 0)):
            raise ValueError(f"clearance needs the problem and a finite value >= 0 [m], got {clearance}")
        self.problem, self.split, self.clearance = problem, bool(split_state_cost), clearance
        value = np.asarray(table.value, dtype=float)
        t_ax, x_ax, y_ax, th_ax = (np.asarray(a, dtype=float).ravel() for a in table.axes)
        if value.shape != (t_ax.size, x_ax.size, y_ax.size, th_ax.size):
            raise ValueError(f"table value shape {value.shape} does not match its axes")
        if int(radius) != radius or radius < 1 or 2 * radius + 1 > min(x_ax.size, y_ax.size, th_ax.size):
            raise ValueError(f"radius must be an integer >= 1 that fits the grid, got {radius}")
        self.value, self.radius, self.scale = value, int(radius), float(scale)
        self.axes = (x_ax, y_ax, th_ax)
        off = np.arange(-self.radius, self.radius + 1)
        self._off = np.stack(np.meshgrid(off, off, off, indexing="ij"), -1).reshape(-1, 3)  # [M, 3]
        self.box = None
        if box is not None:
            b = np.asarray(box, dtype=float).ravel()
            if b.shape != (3,) or not np.all(np.isfinite(b)) or np.any(b <= 0):
                raise ValueError(f"box must be three half-widths > 0 (m, m, rad), got {box}")
            if int(points) != points or points < 3:
                raise ValueError(f"points must be an integer >= 3, got {points}")
            self.box = tuple(float(v) for v in b)
            lin = np.linspace(-1.0, 1.0, int(points))
            self._stencil = np.stack(np.meshgrid(lin, lin, lin, indexing="ij"), -1).reshape(-1, 3) * b  # [M, 3]

    @staticmethod
    def features(ex: Any, ey: Any, eth: Any, xp: Any = np) -> list[Any]:
        return [ex, ey, xp.sin(eth), 1.0 - xp.cos(eth)]

    def expr(self, e: Any, tp: Any) -> Any:
        """CasADi terminal cost of ``e [3]`` given fitted parameters ``tp [24]``."""
        f = ca.vertcat(*self.features(e[0], e[1], e[2], ca)) - tp[0:4]
        H = ca.reshape(tp[8:24], 4, 4)
        out = ca.dot(tp[4:8], f) + 0.5 * ca.bilin(H, f, f)
        if self.split:
            from gpi_jax.problem import state_cost

            out = out + self.scale * state_cost(self.problem, e[0], e[1], e[2], ca)
        return out

    def _samples(self, k: int, e_guess: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Points ``[M, 3]`` around ``e_guess`` and ``V(k, .)`` there ``[M]`` (nodes, or the box's stencil)."""
        x_ax, y_ax, th_ax = self.axes
        X, Y, H = x_ax.size, y_ax.size, th_ax.size
        vk = self.value[int(k) % self.value.shape[0]]
        if self.box is not None:
            pts = np.asarray(e_guess[:3], dtype=float) + self._stencil
            return pts, multilinear(vk, self.axes, (False, False, True), pts, periods=(None, None, 2 * np.pi))
        r = self.radius
        i0 = int(np.clip(np.rint((e_guess[0] - x_ax[0]) / (x_ax[1] - x_ax[0])), r, X - 1 - r))
        j0 = int(np.clip(np.rint((e_guess[1] - y_ax[0]) / (y_ax[1] - y_ax[0])), r, Y - 1 - r))
        l0 = int(np.rint(periodic_index(float(e_guess[2]), th_ax)))  # nearest node, any spacing
        ii, jj, ll = i0 + self._off[:, 0], j0 + self._off[:, 1], (l0 + self._off[:, 2]) % H
        return np.stack([x_ax[ii], y_ax[jj], th_ax[ll]], -1), vk[ii, jj, ll]

    def parameters(self, k: int, e_guess: np.ndarray) -> np.ndarray:
        """Least-squares fit of ``scale * V(k, .)`` around ``e_guess``; returns ``(f0, g, H)`` flattened."""
        pts, vals = self._samples(k, e_guess)
        f0 = np.array(self.features(*e_guess[:3]))
        if self.clearance is not None:
            # Near a disc V rises steeply (the collision cost): a quadratic through that wall has
            # gradients the NLP's own obstacle constraints should not be given. Fit only the samples
            # whose world position keeps the clearance, and none at all if most do not.
            from gpi_jax.problem import reference

            rx, ry, _ = reference(self.problem, int(k))
            px, py = pts[:, 0] + rx, pts[:, 1] + ry
            free = np.ones(px.shape, bool)
            for ob in self.problem.obstacles:
                if ob.kind == "disc":  # walls of aisles narrower than the fit's box would leave one side only
                    free &= ob.signed_distance(px, py) > self.clearance
            if free.sum() < 0.5 * free.size:
                return np.concatenate([f0, np.zeros(4 + 16)])
            pts, vals = pts[free], vals[free]
        if self.split:  # fit only the smooth rest V - state cost; the kinked state cost is added exactly
            from gpi_jax.problem import state_cost

            vals = vals - state_cost(self.problem, pts[:, 0], pts[:, 1], pts[:, 2])
        vals = self.scale * vals
        F = np.stack(self.features(pts[:, 0], pts[:, 1], pts[:, 2]), -1) - f0  # [M, 4]
        iu = np.triu_indices(4)
        quad = F[:, iu[0]] * F[:, iu[1]]  # [M, 10]
        A = np.concatenate([np.ones((F.shape[0], 1)), F, quad], axis=1)
        coef, *_ = np.linalg.lstsq(A, vals, rcond=None)
        g = coef[1:5]
        Hm = np.zeros((4, 4))
        Hm[iu] = coef[5:]
        Hm = Hm + Hm.T  # off-diagonal monomials carry H_ij + H_ji; diagonal ones carry H_ii / 2
        w, v = np.linalg.eigh(Hm)
        Hm = (v * np.maximum(w, 0.0)) @ v.T
        return np.concatenate([f0, g, Hm.ravel(order="F")])

