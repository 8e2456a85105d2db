"""Table policies: controllers read from a GPI table.

Every controller here follows the shared contract ``controller(k, state) -> (v, w)``
with ``k`` the course step (reference ``r_k``) and ``state`` the world state
``(x, y, theta)`` as numpy.
"""

from __future__ import annotations

import math

import numpy as np

from gpi_jax import problem as pb
from gpi_jax.tables import Table, load_table

__all__ = ["TablePolicy", "load_policy", "POLICY_MODES"]

POLICY_MODES = ("nearest", "interp")


class TablePolicy:
    """Looks the control up in a table's stored greedy policy.

    Modes:
        ``"nearest"``: the policy at the nearest node (eth periodic).
        ``"interp"``: multilinear interpolation of the stored ``(v, w)`` over
        ``(ex, ey, eth)`` at step ``k`` (eth periodic), clipped to ``U``.
    """

    def __init__(self, table: Table, mode: str = "interp") -> None:
        if mode not in POLICY_MODES:
            raise ValueError(f"mode must be one of {POLICY_MODES}, got {mode!r}")
        self.table, self.mode, self.problem = table, mode, table.problem
        _, self._x, self._y, self._th = table.axes
        self._policy = table.policy  # [T, X, Y, H, 2]

    def error(self, k: int, state) -> tuple[float, float, float]:
        """Error state ``(ex, ey, eth)`` of a world state at step ``k``."""
        rx, ry, alpha = pb.reference(self.problem, k)
        return float(state[0] - rx), float(state[1] - ry), float(pb.wrap_angle(state[2] - alpha))

    def __call__(self, k: int, state) -> tuple[float, float]:
        ex, ey, eth = self.error(k, state)
        t = int(k) % self.table.grid.nt
        g = self.table.grid
        hx, hy, hth = g.spacing
        fx = np.clip((ex - self._x[0]) / hx, 0, g.nx - 1)
        fy = np.clip((ey - self._y[0]) / hy, 0, g.ny - 1)
        ft = ((eth - self._th[0]) / hth) % g.nth
        pol = self._policy[t]
        if self.mode == "nearest":
            u = pol[int(round(fx)), int(round(fy)), int(round(ft)) % g.nth]
        else:
            i0, j0, l0 = min(int(fx), g.nx - 2), min(int(fy), g.ny - 2), int(math.floor(ft))
            ax, ay, at = fx - i0, fy - j0, ft - l0
            l1 = (l0 + 1) % g.nth
            l0 %= g.nth
            u = np.zeros(2)
            for di, wx in ((0, 1 - ax), (1, ax)):
                for dj, wy in ((0, 1 - ay), (1, ay)):
                    for l, wt in ((l0, 1 - at), (l1, at)):
                        u = u + wx * wy * wt * pol[i0 + di, j0 + dj, l]
        v = float(np.clip(u[0], *self.problem.v_bounds))
        w = float(np.clip(u[1], *self.problem.w_bounds))
        return v, w


def load_policy(path, mode: str = "interp") -> TablePolicy:
    """A controller from a GPI table file (see :class:`TablePolicy` for the modes)."""
    return TablePolicy(load_table(path), mode=mode)
