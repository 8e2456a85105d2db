r"""The chance constraint: each predicted state's collision probability, read from a GPI table, at most ``delta``.

A tracking table solved with ``--probability-horizon h`` stores ``C_k(e)``: the probability, under
the model the table was solved for, that its own policy collides within ``h`` steps from error state
``e`` at step ``k`` (:mod:`gpi_jax.dp.collision`). That is the risk *after* a state, were the table
to act; the CEC acts itself, and the step that brings it to a state is its own. So the risk of a
predicted state ``e_t`` (``t = 1 .. N``) also counts that step's noise:

.. math:: A_{k+t}(e_t) = 1 - \big(1 - P_1(e_t + r_{k+t})\big)\big(1 - C_{k+t}(e_t)\big),
          \qquad P_1(p) = \max_i \Phi\big(-d_i(p) / \sigma\big),

``d_i`` the signed distance to obstacle ``i`` or to the map's border, ``sigma`` the largest position
noise of one step: the probability that the noise of the arriving step puts the robot inside (exact
for a straight wall), or that the table's policy collides within ``h`` steps after it. The CEC
keeps ``\Phi^{-1}(A_{k+t}(e_t)) <= \Phi^{-1}(\delta)``, ``\Phi^{-1}`` the standard normal quantile.
The probit scale is the natural one: for a position spread by Gaussian noise, ``\Phi^{-1}`` of the
probability of crossing a wall is affine in the distance to it, so a local affine fit of it is
accurate where the constraint binds. At every solve, around the guess of each stage (the shifted
previous plan, or the cold start), ``A`` (the table's multilinear interpolant of ``C``) is sampled on
a stencil of ``points^3`` points over ``guess +- box`` and fitted by least squares with
``z_0 + g . (e - guess)``: a smooth (affine) function that CasADi differentiates, refitted as the
plan moves, like the hybrid's terminal (:mod:`cec.terminal`). ``A`` is clipped to
``[floor, 1 - floor]`` before the quantile, so far from danger the fit is flat at
``\Phi^{-1}(floor)`` and the constraint is inactive.

What the constraint means: "the step into ``e_t`` collides, or the table's policy taking over there
would collide within ``h`` steps, with probability at most ``delta``": a closed-loop measure of how
close to danger a predicted state is (the noise the plan will meet, and the feedback that will answer
it), where a back-off is the open-loop spread. It is checked against the simulator in ``docs/tuning.md``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from scipy.special import ndtr, ndtri

from gpi_jax.dp.interp import periodic_index
from gpi_jax.problem.reference import reference

__all__ = ["CEC_CHANCE", "CHANCE_BOX", "CHANCE_FLOOR", "TableChance", "chance_of"]

#: The chance bound that won the tuning on seeds 0-49 (no back-off, no margin; ``benchmarks/tune_cec.py
#: --chance ...``). Not a default: it collided on held-out seeds where the back-off did not (``docs/tuning.md``).
CEC_CHANCE = 0.003
#: Half-widths (m, m, rad) of the stencil the per-stage affine fit samples.
CHANCE_BOX = (0.06, 0.06, 0.15)
#: Probabilities are clipped to ``[CHANCE_FLOOR, 1 - CHANCE_FLOOR]`` before the quantile.
CHANCE_FLOOR = 1e-6


class TableChance:
    """Per-stage chance constraints ``C_{k+t}(e_t) <= delta`` from a table's ``collision_probability``.

    Args:
        table: a loaded tracking :class:`gpi_jax.io.format.Table` holding ``collision_probability``.
        delta: the bound, in ``(0, 1)``.
        problem: the problem the CEC controls (obstacles, map, noise, reference; default the table's).
        box: half-widths (m, m, rad) of the fit's stencil around each stage's guess.
        points: stencil points per axis (>= 2; 2: the box's corners).
        floor: probabilities are clipped to ``[floor, 1 - floor]`` before the quantile.

    Attributes:
        n_per_stage: parameters per stage: ``guess (3), z_0, g (3)``.
        bound: ``Phi^{-1}(delta)``, the constraint's upper bound.
        horizon: the steps ``h`` the table's probability counts (its ``probability_horizon``).
    """

    n_per_stage = 7

    def __init__(self, table: Any, delta: float, *, problem: Any = None, box: tuple[float, float, float] = CHANCE_BOX,
                 points: int = 2, floor: float = CHANCE_FLOOR) -> None:
        prob = getattr(table, "collision_probability", None)
        if prob is None:
            raise ValueError(f"table {getattr(table, 'path', table)!r} holds no collision probability; solve it with "
                             "--probability-horizon H for a chance-constrained CEC")
        if getattr(table, "kind", "tracking") != "tracking":
            raise ValueError(f"a chance constraint reads a tracking table, got kind {table.kind!r}")
        if isinstance(delta, bool) or not isinstance(delta, (int, float)) or not 0.0 < float(delta) < 1.0:
            raise ValueError(f"delta must be a probability in (0, 1), got {delta!r}")
        b = np.asarray(box, dtype=float).ravel()
        if b.shape != (3,) or not np.all(np.isfinite(b)) or np.any(b <= 0):
            raise ValueError(f"box must be three half-widths > 0 (m, m, rad), got {box!r}")
        if isinstance(points, bool) or int(points) != points or points < 2:
            raise ValueError(f"points must be an integer >= 2, got {points!r}")
        if not (isinstance(floor, (int, float)) and 0.0 < floor < min(delta, 1 - delta)):
            raise ValueError(f"floor must lie in (0, min(delta, 1 - delta)), got {floor!r}")
        self.delta, self.floor = float(delta), float(floor)
        self.bound = float(ndtri(self.delta))
        self.horizon = int(table.solver.get("probability_horizon", 0))
        self.problem = problem if problem is not None else table.problem
        self._sigma = float(max(self.problem.sigma_bound[:2]))
        if self._sigma <= 0:
            raise ValueError("a chance constraint needs position noise (sigma > 0)")
        self._T = prob.shape[0]
        t_ax = np.arange(self._T, dtype=float)
        self._axes = (t_ax, *(np.asarray(a, dtype=float).ravel() for a in table.axes[1:]))
        # A and its quantile on the table's nodes, once: a solve only interpolates (multilinear in z).
        x_ax, y_ax = self._axes[1:3]
        nodes = np.stack(np.broadcast_arrays(x_ax[:, None, None], y_ax[None, :, None], 0.0), -1)  # [X, Y, 1, 3]
        self._z = ndtri(np.clip(self.risk(t_ax[:, None, None, None], nodes[None], prob), floor, 1.0 - floor))
        lin = np.linspace(-1.0, 1.0, int(points))
        st = np.stack(np.meshgrid(lin, lin, lin, indexing="ij"), -1).reshape(-1, 3) * b  # [M, 3]
        self._stencil = st
        # Least squares of an affine model on a symmetric stencil: z_0 the mean, g_i = sum(z d_i) / sum(d_i^2).
        self._norm = (st ** 2).sum(0)  # [3]

    def risk(self, ks: np.ndarray, errors: np.ndarray, C: np.ndarray) -> np.ndarray:
        """``A`` ``[...]`` at steps ``ks [...]`` and errors ``errors [..., 3]`` given ``C [...]`` there (broadcast;
        ``A`` does not depend on the heading error beyond ``C``'s)."""
        errors = np.asarray(errors, dtype=float)
        rx, ry, _ = reference(self.problem, np.asarray(ks).astype(int) % self._T)
        px, py = errors[..., 0] + rx, errors[..., 1] + ry
        xmin, xmax, ymin, ymax = self.problem.map_bounds
        d = np.minimum.reduce([px - xmin, xmax - px, py - ymin, ymax - py]
                              + [ob.signed_distance(px, py) for ob in self.problem.obstacles])
        return 1.0 - (1.0 - ndtr(-d / self._sigma)) * (1.0 - np.clip(C, 0.0, 1.0))

    def _z_at(self, ks: np.ndarray, errors: np.ndarray) -> np.ndarray:
        """``z [...]`` interpolated at integer steps ``ks [...]`` and errors ``errors [..., 3]``: multilinear over
        the error axes (clamped at the box, periodic in the heading), exact in the step."""
        k = np.asarray(ks).astype(int) % self._T
        errors = np.asarray(errors, dtype=float)
        x_ax, y_ax, th_ax = self._axes[1:]
        # On a CPU, numpy's own interp and eight gathers beat a compiled call's dispatch for a few dozen points.
        fx, fy = (np.interp(errors[..., i], ax, np.arange(ax.size, dtype=float)) for i, ax in ((0, x_ax), (1, y_ax)))
        ix, iy = np.minimum(fx.astype(int), x_ax.size - 2), np.minimum(fy.astype(int), y_ax.size - 2)
        ft = periodic_index(errors[..., 2], th_ax)
        it = np.floor(ft).astype(int)
        wx, wy, wt = fx - ix, fy - iy, ft - it
        out = np.zeros(errors.shape[:-1])
        for a, wa in ((ix, 1.0 - wx), (ix + 1, wx)):
            for b, wb in ((iy, 1.0 - wy), (iy + 1, wy)):
                for c, wc in ((it % th_ax.size, 1.0 - wt), ((it + 1) % th_ax.size, wt)):
                    out += wa * wb * wc * self._z[k, a, b, c]
        return out

    def fit(self, ks: np.ndarray, guess: np.ndarray) -> np.ndarray:
        """``[N, 7]`` per stage ``(guess, z_0, g)`` for steps ``ks [N]`` around errors ``guess [N, 3]``."""
        guess = np.asarray(guess, dtype=float)
        z = self._z_at(np.asarray(ks)[:, None], guess[:, None, :] + self._stencil[None])  # [N, M]
        z0 = z.mean(1)
        g = (z - z0[:, None]) @ self._stencil / self._norm
        return np.concatenate([guess, z0[:, None], g], 1)

    def probability(self, ks: np.ndarray, errors: np.ndarray) -> np.ndarray:
        """``[...]`` ``A`` interpolated at steps ``ks`` and errors ``errors [..., 3]`` (as the fits see it)."""
        return ndtr(self._z_at(ks, errors))

    @staticmethod
    def expr(e: Any, tp: Any) -> Any:
        """The fitted ``z`` at CasADi error ``e [3]`` from one stage's parameters ``tp [7]``."""
        return tp[3] + tp[4] * (e[0] - tp[0]) + tp[5] * (e[1] - tp[1]) + tp[6] * (e[2] - tp[2])


def chance_of(chance: Any, delta: float | None, problem: Any) -> TableChance | None:
    """The :class:`TableChance` of bound ``delta`` from ``chance`` (a table solved for ``problem``, checked).

    ``None`` where ``delta`` is ``None``. Raises ``ValueError`` on a table without ``delta`` or ``delta``
    without a table (one line each, saying what to do).
    """
    if delta is None:
        if chance is not None:
            raise ValueError("a chance table was given but settings.chance is None; set chance=delta")
        return None
    if chance is None:
        raise ValueError(f"settings.chance = {delta:g} needs a tracking table holding a collision probability "
                         "(chance_table=T; solve it with --probability-horizon H)")
    if isinstance(chance, TableChance):
        if chance.delta != delta:
            raise ValueError(f"the TableChance's delta {chance.delta:g} differs from settings.chance {delta:g}")
        return chance
    from gpi_jax.io.tables import check_table

    check_table(chance, problem)  # the probability must be of the problem the NLP solves
    return TableChance(chance, delta, problem=problem)
