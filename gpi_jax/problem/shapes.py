"""The geometric obstacle shapes: :class:`Disc`, :class:`Rectangle`, :class:`RotatedRectangle`, convex :class:`Polygon`.

:mod:`gpi_jax.problem.obstacles` is their face: it states the methods every shape shares and the
conventions (x right, y up, [m]; angles [rad] counter-clockwise from +x; polygon vertices stored
counter-clockwise).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import numbers
from typing import Any, ClassVar

import numpy as np

__all__ = ["Disc", "FAR", "KAPPA", "Polygon", "Rectangle", "RotatedRectangle", "Shape", "check_extent",
           "finite_number"]

#: Sharpness [1/m] of the log-sum-exp smooth max in the polygons' ``casadi_clearance``: the clearance is at
#: most ``log(n_edges) / KAPPA`` below the largest half-plane distance (2.8 cm for a rectangle, about the
#: default safety margin), and corners are rounded over about ``1 / KAPPA`` = 2 cm, a curvature IPOPT
#: handles on a map measured in metres.
KAPPA = 50.0
_DISC_EPS = 1e-6  # [m] smoothing of the disc's clearance at its centre; the clearance is at most this low
FAR = 1e6  # [m] signed distance of a grid with no occupied cell


def finite_number(owner: str, name: str, value: Any, positive: bool = False) -> float:
    """``value`` as a float; ValueError naming ``owner name`` unless a finite (positive) real number."""
    ok = isinstance(value, numbers.Real) and not isinstance(value, bool) and math.isfinite(value)
    if not ok or (positive and value <= 0):
        raise ValueError(f"{owner} {name} must be a finite{' positive' if positive else ''} number, got {value!r}")
    return float(value)


def _check_fields(obj: Any, positive: tuple[str, ...] = ()) -> None:
    """Replaces each field of a frozen dataclass by its value as a finite float (ValueError naming it)."""
    for f in dataclasses.fields(obj):
        value = finite_number(type(obj).__name__, f.name, getattr(obj, f.name), f.name in positive)
        object.__setattr__(obj, f.name, value)


def check_extent(owner: str, extent: Any) -> tuple[float, float, float, float]:
    vals = tuple(extent) if isinstance(extent, (tuple, list, np.ndarray)) else ()
    ok = len(vals) == 4 and all(isinstance(v, numbers.Real) and math.isfinite(v) for v in vals)
    if not (ok and vals[0] < vals[1] and vals[2] < vals[3]):
        raise ValueError(f"{owner} extent must be (xmin, xmax, ymin, ymax) [m], finite, xmin < xmax, ymin < ymax; "
                         f"got {extent!r}")
    return tuple(float(v) for v in vals)


def _box_sd(dx: Any, dy: Any, xp: Any) -> Any:
    """Signed distance of a box from the per-axis excesses ``dx = |u| - half_width`` (same for ``dy``)."""
    return xp.sqrt(xp.maximum(dx, 0.0) ** 2 + xp.maximum(dy, 0.0) ** 2) + xp.minimum(xp.maximum(dx, dy), 0.0)


class Shape:
    """Base of every shape: a dataclass's ``record()`` is its kind and fields."""

    kind: ClassVar[str]

    def record(self) -> dict:
        """JSON-able ``{"kind": ..., <fields>}``; :func:`from_record` inverts it."""
        return {"kind": self.kind, **dataclasses.asdict(self)}


class _Convex(Shape):
    """Methods shared by the convex shapes; each defines ``_sd(px, py, xp)`` and ``polygon()``."""

    def inside(self, px: Any, py: Any, margin: float = 0.0, xp: Any = np) -> Any:
        """True where ``(px, py)`` [m] (broadcastable arrays) is within the shape grown by ``margin`` [m]."""
        return self._sd(xp.asarray(px), xp.asarray(py), xp) < margin

    def signed_distance(self, px: Any, py: Any) -> np.ndarray:
        """Exact Euclidean signed distance [m] (float64, negative inside)."""
        return self._sd(np.asarray(px, dtype=np.float64), np.asarray(py, dtype=np.float64), np)

    def casadi_clearance(self, px: Any, py: Any) -> Any:
        """``LSE_kappa(d_i) - log(n)/kappa`` of the half-plane distances ``d_i``: C-infinity and conservative.

        ``max d - log(n)/KAPPA <= clearance <= max d <= signed distance``; ``max d`` is the signed distance
        inside and where the nearest boundary point is on an edge, and ``>= cos(phi/2)`` times it near a
        vertex whose edge normals differ by ``phi`` (so up to 29 % low near a rectangle's corner).
        """
        import casadi
        v = self.outline()
        e = np.roll(v, -1, axis=0) - v
        normal = np.stack([e[:, 1], -e[:, 0]], axis=1) / np.hypot(*e.T)[:, None]  # outward: the interior is left
        d = casadi.vertcat(*[float(nx) * px + float(ny) * py - float(nx * x + ny * y) for (nx, ny), (x, y) in
                             zip(normal, v, strict=True)])
        return casadi.logsumexp(KAPPA * d) / KAPPA - math.log(len(v)) / KAPPA

    def bounds(self) -> tuple[float, float, float, float]:
        """Bounding box ``(xmin, xmax, ymin, ymax)`` [m]."""
        v = self.outline()
        return (float(v[:, 0].min()), float(v[:, 0].max()), float(v[:, 1].min()), float(v[:, 1].max()))

    def outline(self) -> np.ndarray:
        """``[n, 2]`` float vertices, counter-clockwise."""
        return np.asarray(self.polygon().vertices, dtype=float)


@dataclasses.dataclass(frozen=True)
class Disc(Shape):
    """A disc of centre ``(cx, cy)`` [m] and ``radius`` [m] > 0."""

    cx: float  # [m]
    cy: float  # [m]
    radius: float  # [m], > 0
    kind: ClassVar[str] = "disc"

    def __post_init__(self):
        _check_fields(self, positive=("radius",))

    def __iter__(self):
        """``cx, cy, radius = disc``, as the ``(cx, cy, radius)`` triple it replaces."""
        return iter((self.cx, self.cy, self.radius))

    def inside(self, px: Any, py: Any, margin: float = 0.0, xp: Any = np) -> Any:
        """``(px - cx)**2 + (py - cy)**2 < (radius + margin)**2`` [m]; arrays (numpy, jax) pass untouched."""
        px, py = (v if hasattr(v, "shape") else xp.asarray(v) for v in (px, py))
        return (px - self.cx) ** 2 + (py - self.cy) ** 2 < (self.radius + margin) ** 2

    def signed_distance(self, px: Any, py: Any) -> np.ndarray:
        """Exact signed distance [m] (float64, negative inside)."""
        px, py = np.asarray(px, dtype=np.float64), np.asarray(py, dtype=np.float64)
        return np.hypot(px - self.cx, py - self.cy) - self.radius

    def casadi_clearance(self, px: Any, py: Any) -> Any:
        """``sqrt(|p - c|^2 + eps^2) - eps - radius``: smooth everywhere, at most ``eps = 1e-6`` m low."""
        import casadi
        return casadi.sqrt((px - self.cx) ** 2 + (py - self.cy) ** 2 + _DISC_EPS**2) - _DISC_EPS - self.radius

    def bounds(self) -> tuple[float, float, float, float]:
        """Bounding box ``(xmin, xmax, ymin, ymax)`` [m]."""
        return (self.cx - self.radius, self.cx + self.radius, self.cy - self.radius, self.cy + self.radius)

    def outline(self) -> np.ndarray:
        """``[64, 2]`` vertices of the inscribed 64-gon, counter-clockwise."""
        t = np.linspace(0.0, 2.0 * np.pi, 64, endpoint=False)
        return np.stack([self.cx + self.radius * np.cos(t), self.cy + self.radius * np.sin(t)], axis=1)


@dataclasses.dataclass(frozen=True)
class Rectangle(_Convex):
    """An axis-aligned rectangle ``[xmin, xmax] x [ymin, ymax]`` [m]."""

    xmin: float  # [m]
    xmax: float  # [m], > xmin
    ymin: float  # [m]
    ymax: float  # [m], > ymin
    kind: ClassVar[str] = "rectangle"

    def __post_init__(self):
        _check_fields(self)
        if not (self.xmin < self.xmax and self.ymin < self.ymax):
            raise ValueError(f"Rectangle needs xmin < xmax and ymin < ymax, got x [{self.xmin}, {self.xmax}], "
                             f"y [{self.ymin}, {self.ymax}]")

    def _sd(self, px: Any, py: Any, xp: Any) -> Any:
        hx, hy = 0.5 * (self.xmax - self.xmin), 0.5 * (self.ymax - self.ymin)
        return _box_sd(xp.abs(px - (self.xmin + hx)) - hx, xp.abs(py - (self.ymin + hy)) - hy, xp)

    def polygon(self) -> Polygon:
        """The same rectangle as a :class:`Polygon`."""
        return Polygon(((self.xmin, self.ymin), (self.xmax, self.ymin), (self.xmax, self.ymax), (self.xmin, self.ymax)))


@dataclasses.dataclass(frozen=True)
class RotatedRectangle(_Convex):
    """A ``width`` x ``height`` [m] rectangle centred at ``(cx, cy)``, its width axis at ``angle`` [rad] from +x."""

    cx: float  # [m]
    cy: float  # [m]
    width: float  # [m], > 0, along the rotated x axis
    height: float  # [m], > 0
    angle: float  # [rad], counter-clockwise
    kind: ClassVar[str] = "rotated_rectangle"

    def __post_init__(self):
        _check_fields(self, positive=("width", "height"))

    def _sd(self, px: Any, py: Any, xp: Any) -> Any:
        c, s = math.cos(self.angle), math.sin(self.angle)
        u, v = c * (px - self.cx) + s * (py - self.cy), c * (py - self.cy) - s * (px - self.cx)
        return _box_sd(xp.abs(u) - 0.5 * self.width, xp.abs(v) - 0.5 * self.height, xp)

    def polygon(self) -> Polygon:
        """The same rectangle as a :class:`Polygon`."""
        c, s = math.cos(self.angle), math.sin(self.angle)
        hw, hh = 0.5 * self.width, 0.5 * self.height
        return Polygon(tuple((self.cx + c * a * hw - s * b * hh, self.cy + s * a * hw + c * b * hh)
                             for a, b in ((-1, -1), (1, -1), (1, 1), (-1, 1))))


@dataclasses.dataclass(frozen=True)
class Polygon(_Convex):
    """A convex polygon of >= 3 vertices [m] given in either orientation, stored counter-clockwise."""

    vertices: tuple[tuple[float, float], ...]  # [n, 2] (x, y) [m], counter-clockwise
    kind: ClassVar[str] = "polygon"

    def __post_init__(self):
        try:
            v = np.asarray(self.vertices, dtype=float)
        except (TypeError, ValueError):
            v = np.zeros((0,))
        if v.ndim != 2 or v.shape[1] != 2 or v.shape[0] < 3 or not np.all(np.isfinite(v)):
            raise ValueError(f"Polygon vertices must be [n >= 3, 2] finite (x, y) numbers, got {self.vertices!r}")
        e = np.roll(v, -1, axis=0) - v
        e_next = np.roll(e, -1, axis=0)
        cross = e[:, 0] * e_next[:, 1] - e[:, 1] * e_next[:, 0]
        if np.any(np.abs(cross) <= 1e-12 * np.hypot(*e.T) * np.hypot(*e_next.T)):
            raise ValueError(f"Polygon has a repeated or collinear vertex (zero area or straight angle): {v.tolist()}")
        turning = np.sum(np.arctan2(cross, np.sum(e * e_next, axis=1)))
        if not (np.all(cross > 0) or np.all(cross < 0)) or abs(abs(turning) - 2 * np.pi) > 1e-6:
            raise ValueError(f"Polygon must be convex and simple, got vertices {v.tolist()}")
        object.__setattr__(self, "vertices", tuple((float(x), float(y)) for x, y in (v if cross[0] > 0 else v[::-1])))

    def _sd(self, px: Any, py: Any, xp: Any) -> Any:
        seg, side = [], []
        for (ax, ay), (bx, by) in zip(self.vertices, self.vertices[1:] + self.vertices[:1], strict=True):
            ex, ey = bx - ax, by - ay
            t = xp.clip(((px - ax) * ex + (py - ay) * ey) / (ex * ex + ey * ey), 0.0, 1.0)
            seg.append(xp.sqrt((px - ax - t * ex) ** 2 + (py - ay - t * ey) ** 2))
            side.append((px - ax) * ey - (py - ay) * ex)  # > 0: outside this edge's line
        dist = functools.reduce(xp.minimum, seg)
        return xp.where(functools.reduce(xp.maximum, side) < 0, -dist, dist)

    def polygon(self) -> Polygon:
        return self

    def record(self) -> dict:
        """JSON-able ``{"kind": "polygon", "vertices": [[x, y], ...]}``."""
        return {"kind": self.kind, "vertices": [list(p) for p in self.vertices]}
