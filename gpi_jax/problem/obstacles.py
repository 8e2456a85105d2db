"""Obstacles as data: one free-space definition for the DP, the CasADi NLP and the simulator.

Shapes: :class:`Disc`, :class:`Rectangle` (axis-aligned), :class:`RotatedRectangle`, convex :class:`Polygon`
(:mod:`gpi_jax.problem.shapes`) and :class:`OccupancyGrid` (a bool image over a world extent,
:mod:`gpi_jax.problem.occupancy`), frozen hashable dataclasses sharing methods:
``inside(px, py, margin=0.0, xp=numpy)`` (vectorised bool test "signed distance < margin", numpy or jax.numpy;
a disc keeps ``(px - cx)**2 + (py - cy)**2 < (radius + margin)**2`` bit for bit), ``signed_distance(px, py)``
(float64 [m], negative inside; exact but for the grid), ``casadi_clearance(px, py)`` (a smooth CasADi
expression, conservative for the geometric shapes: ``clearance >= m`` implies a true distance >= m),
``bounds()``, ``outline()`` and ``record()`` (a JSON-able dict, inverted by :func:`from_record`).

Conventions: x right, y up, [m]; angles [rad] counter-clockwise from +x; polygon vertices are stored
counter-clockwise. A grid's row 0 is the TOP of the image (largest y) and columns grow with x: cell ``(r, c)``
covers ``x in [xmin + c dx, xmin + (c+1) dx)``, ``y in (ymax - (r+1) dy, ymax - r dy]``; outside the extent is free.
"""

from __future__ import annotations

import dataclasses
import numbers
from typing import Any

import numpy as np

from gpi_jax.problem.occupancy import OccupancyGrid
from gpi_jax.problem.shapes import KAPPA, Disc, Polygon, Rectangle, RotatedRectangle

__all__ = ["KAPPA", "Disc", "Rectangle", "RotatedRectangle", "Polygon", "OccupancyGrid", "Shape", "as_shape",
           "from_record", "parse_polygons"]


Shape = Disc | Rectangle | RotatedRectangle | Polygon | OccupancyGrid
_KINDS = {cls.kind: cls for cls in (Disc, Rectangle, RotatedRectangle, Polygon, OccupancyGrid)}


def as_shape(obj: Any) -> Shape:
    """A shape as is, a ``(cx, cy, radius)`` triple [m] as a :class:`Disc`; TypeError for anything else."""
    if isinstance(obj, tuple(_KINDS.values())):
        return obj
    if (isinstance(obj, (tuple, list, np.ndarray)) and len(obj) == 3
            and all(isinstance(v, numbers.Real) and not isinstance(v, bool) for v in obj)):
        return Disc(*obj)
    raise TypeError(f"obstacle {obj!r} is not a shape: expected a Disc, Rectangle, RotatedRectangle, Polygon, "
                    "OccupancyGrid or a (cx, cy, radius) triple of numbers")


def from_record(record: Any) -> Shape:
    """The shape of a ``record()`` dict; ValueError for an unknown kind, wrong fields or a digest mismatch."""
    kind = record.get("kind") if isinstance(record, dict) else None
    if kind not in _KINDS:
        raise ValueError(f"obstacle record kind {kind!r} is not one of {sorted(_KINDS)} (record {record!r:.200})")
    if kind == "occupancy":
        return OccupancyGrid._from_record(record)
    fields = sorted(k for k in record if k != "kind")
    names = [f.name for f in dataclasses.fields(_KINDS[kind])]
    if fields != sorted(names):
        raise ValueError(f"{kind} record must have the fields {names}, got {fields}")
    return _KINDS[kind](**{k: record[k] for k in names})


def parse_polygons(text: str) -> tuple[Polygon, ...]:
    """Convex polygons from ``"x,y x,y x,y;x,y x,y x,y x,y"`` [m] (``"none"``, ``""``: none); ValueError names parts."""
    if text.strip().lower() in ("", "none"):
        return ()
    out = []
    for part in text.split(";"):
        try:
            vertices = [tuple(float(c) for c in token.split(",")) for token in part.split()]
            if any(len(v) != 2 for v in vertices):
                raise ValueError("a vertex is not two numbers 'x,y'")
            out.append(Polygon(tuple(vertices)))
        except ValueError as exc:
            raise ValueError(f"polygon {part.strip()!r} must be 'x,y x,y x,y ...' [m], >= 3 vertices of a convex "
                             f"polygon (polygons separated by ';'): {exc}") from None
    return tuple(out)
