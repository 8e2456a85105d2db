"""Grids over the error state ``(k, ex, ey, eth)`` and the control set ``U``.

* ``k``: the reference step, periodic with the reference period ``T``.
* ``ex, ey``: uniform nodes on ``[-extent, extent]`` (both ends included).
* ``eth``: ``nth`` nodes on ``[-pi, pi)``, periodic, no duplicated end: uniform
  (``-pi + 2 pi j / nth``), concentrated near ``eth = 0`` (``theta_concentration``
  ``c > 0``: ``s - c sin s`` of uniform ``s`` centred on 0, so the spacing is
  ``(1 - c)`` times the uniform one at 0 and ``(1 + c)`` times at ``pi``), or given
  by the user (``theta_nodes``).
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
from gpi_jax.problem.inputs import integer

__all__ = ["Grid", "EDGE_RULES"]

#: What happens to successor mass beyond the ``(ex, ey)`` extent:
#: ``"clamp"`` moves it to the nearest edge node (value and occupancy of that node);
#: ``"penalty"`` does the same and also charges the collision cost, as if the
#: robot had left the free space.
EDGE_RULES = ("clamp", "penalty")


@dataclasses.dataclass(frozen=True)
class Grid:
    """Frozen, hashable grid description (safe as a static jit argument).

    Attributes:
        nx, ny, nth: nodes along ``ex``, ``ey``, ``eth``; ``ny=None`` (the default) is ``nx``.
        nv, nw: control nodes along ``v`` and ``w`` (``nv = 1`` for a one-control motion such as ``"dubins"``).
        extent: half-widths ``(Ex, Ey)`` [m] of the ``(ex, ey)`` box.
        nt: nodes along ``k``; must equal the problem's reference period.
        edge_rule: one of :data:`EDGE_RULES`.
        theta_concentration: ``c`` in ``[0, 1)``; 0 is the uniform heading axis.
        theta_nodes: user heading nodes [rad], strictly increasing in ``[-pi, pi)``
            (``nth`` must equal their count); overrides ``theta_concentration``.
    """

    nx: int = 41
    ny: int | None = None
    nth: int = 41
    nv: int = 11
    nw: int = 21
    extent: tuple[float, float] = (1.0, 1.0)
    nt: int = 100
    edge_rule: str = "clamp"
    theta_concentration: float = 0.85
    theta_nodes: tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        if self.ny is None:
            object.__setattr__(self, "ny", self.nx)
        for name, minimum in (("nx", 3), ("ny", 3), ("nth", 3), ("nv", 1), ("nw", 2), ("nt", 2)):
            object.__setattr__(self, name, integer(name, getattr(self, name), minimum))
        ext = np.ravel(np.asarray(self.extent, dtype=float))
        if ext.size == 1:
            ext = np.repeat(ext, 2)
        if ext.size != 2 or not np.all(np.isfinite(ext)) or np.any(ext <= 0):
            raise ValueError(f"extent must be one or two finite half-widths > 0 [m], got {self.extent}")
        object.__setattr__(self, "extent", (float(ext[0]), float(ext[1])))
        if self.edge_rule not in EDGE_RULES:
            raise ValueError(f"edge_rule must be one of {EDGE_RULES}, got {self.edge_rule!r}")
        c = float(self.theta_concentration)
        if not (math.isfinite(c) and 0.0 <= c < 1.0):
            raise ValueError(f"theta_concentration must lie in [0, 1), got {self.theta_concentration}")
        object.__setattr__(self, "theta_concentration", c)
        if self.theta_nodes is not None:
            nodes = np.ravel(np.asarray(self.theta_nodes, dtype=float))
            if nodes.size != self.nth:
                raise ValueError(f"theta_nodes holds {nodes.size} nodes but nth={self.nth}")
            if not (np.all(np.isfinite(nodes)) and np.all(np.diff(nodes) > 0)
                    and nodes[0] >= -math.pi and nodes[-1] < math.pi):
                raise ValueError("theta_nodes must be finite and strictly increasing in [-pi, pi) [rad], "
                                 f"got {nodes.tolist()}")
            object.__setattr__(self, "theta_nodes", tuple(float(t) for t in nodes))

    @classmethod
    def for_problem(cls, problem: Problem, **kwargs) -> Grid:
        """A grid whose ``nt`` matches the problem's reference period."""
        return cls(nt=problem.ref_period, **kwargs)

    def check(self, problem: Problem) -> None:
        """Raises ValueError if this grid cannot discretise ``problem``."""
        if self.nt != problem.ref_period:
            raise ValueError(f"grid nt={self.nt} must equal the reference period {problem.ref_period}")
        if problem.n_controls == 1 and self.nv != 1:
            raise ValueError(f"the {problem.motion_record} motion has one control (w): the grid needs nv=1, "
                             f"got nv={self.nv}")
        if problem.n_controls == 2 and self.nv < 2:
            raise ValueError(f"nv must be >= 2 for a motion of two controls, got nv={self.nv}")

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
    def uniform_theta(self) -> bool:
        """Whether the heading nodes are uniformly spaced."""
        return self.theta_nodes is None and self.theta_concentration == 0.0

    @property
    def spacing(self) -> tuple[float, float, float]:
        """Node spacing ``(hx [m], hy [m], hth [rad])``; ``hth`` is the mean ``2 pi / nth`` (:meth:`theta_spacing`)."""
        return (2 * self.extent[0] / (self.nx - 1), 2 * self.extent[1] / (self.ny - 1), 2 * math.pi / self.nth)

    def theta_axis(self) -> np.ndarray:
        """Heading nodes ``[H]`` [rad], increasing in ``[-pi, pi)``."""
        if self.theta_nodes is not None:
            return np.asarray(self.theta_nodes, dtype=float)
        if self.theta_concentration == 0.0:
            return -math.pi + self.spacing[2] * np.arange(self.nth)
        s = 2 * math.pi * (np.arange(self.nth) - self.nth // 2) / self.nth  # uniform, a node at 0
        return s - self.theta_concentration * np.sin(s)

    def theta_spacing(self) -> np.ndarray:
        """``[H]``: gap from each heading node to the next one (periodically) [rad]."""
        th = self.theta_axis()
        return np.diff(np.append(th, th[0] + 2 * math.pi))

    def axes(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Node coordinates ``(t [T] int, x [X], y [Y], theta [H])``."""
        return (
            np.arange(self.nt),
            np.linspace(-self.extent[0], self.extent[0], self.nx),
            np.linspace(-self.extent[1], self.extent[1], self.ny),
            self.theta_axis(),
        )

    def control_axes(self, problem: Problem) -> tuple[np.ndarray, np.ndarray]:
        """Control node values ``(v [V], w [W])`` (a one-control motion's unused first control: its safe value)."""
        if problem.n_controls == 1:
            return np.full(1, problem.safe_control[0]), np.linspace(*problem.w_bounds, self.nw)
        return np.linspace(*problem.v_bounds, self.nv), np.linspace(*problem.w_bounds, self.nw)

    def controls(self, problem: Problem) -> np.ndarray:
        """All controls, ``[A, 2]`` with ``A = nv * nw``, v-major."""
        v, w = self.control_axes(problem)
        vv, ww = np.meshgrid(v, w, indexing="ij")
        return np.stack([vv.ravel(), ww.ravel()], axis=-1)
