"""Grids over the error state ``(k, ex, ey, eth)`` and the control set ``U``.

* ``k``: the reference step, periodic with the reference period ``T``.
* ``ex, ey``: uniform nodes on ``[-extent, extent]`` (both ends included).
* ``eth``: ``nth`` uniform nodes on ``[-pi, pi)``, periodic, no duplicated end.
* controls: an ``nv x nw`` tensor grid over ``U``, flattened v-major:
  ``index = iv * nw + iw``.

Values live on the nodes; between nodes they are multilinearly interpolated
(periodically in ``eth``).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from gpi_jax.problem import Problem

__all__ = ["Grid", "EDGE_RULES"]

#: What happens to successor mass beyond the ``(ex, ey)`` extent:
#: ``"clamp"`` moves it to the nearest edge node (value and occupancy of that node);
#: ``"penalty"`` does the same and also charges the collision cost, as if the
#: robot had left the free space.
EDGE_RULES = ("clamp", "penalty")


def _check_count(name: str, value: int, minimum: int) -> int:
    if isinstance(value, bool) or int(value) != value:
        raise TypeError(f"{name} must be an integer, got {value!r}")
    if value < minimum:
        raise ValueError(f"{name} must be >= {minimum}, got {value}")
    return int(value)


@dataclasses.dataclass(frozen=True)
class Grid:
    """Frozen, hashable grid description (safe as a static jit argument).

    Attributes:
        nx, ny, nth: nodes along ``ex``, ``ey``, ``eth``.
        nv, nw: control nodes along ``v`` and ``w``.
        extent: half-widths ``(Ex, Ey)`` [m] of the ``(ex, ey)`` box.
        nt: nodes along ``k``; must equal the problem's reference period.
        edge_rule: one of :data:`EDGE_RULES`.
    """

    nx: int = 41
    ny: int = 41
    nth: int = 41
    nv: int = 11
    nw: int = 21
    extent: tuple[float, float] = (1.0, 1.0)
    nt: int = 100
    edge_rule: str = "clamp"

    def __post_init__(self) -> None:
        for name, minimum in (("nx", 3), ("ny", 3), ("nth", 3), ("nv", 2), ("nw", 2), ("nt", 2)):
            object.__setattr__(self, name, _check_count(name, getattr(self, name), minimum))
        ext = np.ravel(np.asarray(self.extent, dtype=float))
        if ext.size == 1:
            ext = np.repeat(ext, 2)
        if ext.size != 2 or not np.all(np.isfinite(ext)) or np.any(ext <= 0):
            raise ValueError(f"extent must be one or two finite half-widths > 0 [m], got {self.extent}")
        object.__setattr__(self, "extent", (float(ext[0]), float(ext[1])))
        if self.edge_rule not in EDGE_RULES:
            raise ValueError(f"edge_rule must be one of {EDGE_RULES}, got {self.edge_rule!r}")

    @classmethod
    def for_problem(cls, problem: Problem, **kwargs) -> Grid:
        """A grid whose ``nt`` matches the problem's reference period."""
        return cls(nt=problem.ref_period, **kwargs)

    def check(self, problem: Problem) -> None:
        """Raises ValueError if this grid cannot discretise ``problem``."""
        if self.nt != problem.ref_period:
            raise ValueError(f"grid nt={self.nt} must equal the reference period {problem.ref_period}")

    @property
    def shape(self) -> tuple[int, int, int, int]:
        """``(T, X, Y, H)``."""
        return (self.nt, self.nx, self.ny, self.nth)

    @property
    def n_states(self) -> int:
        return self.nt * self.nx * self.ny * self.nth

    @property
    def n_controls(self) -> int:
        return self.nv * self.nw

    @property
    def spacing(self) -> tuple[float, float, float]:
        """Node spacing ``(hx [m], hy [m], hth [rad])``."""
        return (2 * self.extent[0] / (self.nx - 1), 2 * self.extent[1] / (self.ny - 1), 2 * math.pi / self.nth)

    def axes(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Node coordinates ``(t [T] int, x [X], y [Y], theta [H])``."""
        return (
            np.arange(self.nt),
            np.linspace(-self.extent[0], self.extent[0], self.nx),
            np.linspace(-self.extent[1], self.extent[1], self.ny),
            -math.pi + self.spacing[2] * np.arange(self.nth),
        )

    def control_axes(self, problem: Problem) -> tuple[np.ndarray, np.ndarray]:
        """Control node values ``(v [V], w [W])``."""
        return np.linspace(*problem.v_bounds, self.nv), np.linspace(*problem.w_bounds, self.nw)

    def controls(self, problem: Problem) -> np.ndarray:
        """All controls, ``[A, 2]`` with ``A = nv * nw``, v-major."""
        v, w = self.control_axes(problem)
        vv, ww = np.meshgrid(v, w, indexing="ij")
        return np.stack([vv.ravel(), ww.ravel()], axis=-1)
