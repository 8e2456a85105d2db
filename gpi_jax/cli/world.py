"""The command line's vehicle and map: ``--motion`` and its parameters, ``--map``, ``--polygons``, ``--obstacles``.

Parsers only (no JAX): :func:`add_world_arguments` adds the flags, :func:`world_kwargs` turns them
into :class:`gpi_jax.problem.Problem` keyword arguments.
"""

from __future__ import annotations

import math
from typing import Any

from gpi_jax.cli.args import number, numbers, path

__all__ = ["add_world_arguments", "world_kwargs"]

#: The flags each built-in motion reads beyond the default unicycle's.
_MOTION_FLAGS = {"bicycle": ("wheelbase", "steer_max"), "dubins": ("speed",)}


def add_world_arguments(group, p0) -> None:
    """The vehicle and map flags, in ``group`` (defaults from ``p0``, a default Problem)."""
    from gpi_jax.problem.motion import MOTIONS

    group.add_argument("--motion", choices=MOTIONS, default=p0.motion,
                       help="vehicle: unicycle (v, w), unicycle_exact (along its arc), bicycle (v, steering angle), "
                            "dubins (constant --speed, w only)")
    group.add_argument("--wheelbase", type=number(lambda v: v > 0, "> 0"), default=None,
                       help=f"bicycle: distance between the axles [m] (default {p0.wheelbase})")
    group.add_argument("--steer-max", type=number(lambda v: 0 < v < math.pi / 2, "in (0, pi/2)"), default=None,
                       help="bicycle: steering angle bound [rad], the second control in [-S, S] "
                            f"(default {p0.w_bounds[1]})")
    group.add_argument("--speed", type=number(lambda v: v > 0, "> 0"), default=None,
                       help=f"dubins: the constant speed [m/s] (default {p0.speed})")
    group.add_argument("--obstacles", default=None,
                       help="obstacle discs 'CX,CY,R;CX,CY,R' [m], or 'none' (default: docs/problem.md's two, "
                            "none with --map or --polygons)")
    group.add_argument("--polygons", default=None,
                       help="convex polygon obstacles 'x,y x,y x,y;x,y x,y x,y x,y' [m]")
    group.add_argument("--map", type=path, default=None,
                       help="occupancy map: a PNG whose dark pixels are occupied (row 0 at the top)")
    group.add_argument("--map-extent", type=numbers(4, math.isfinite, "finite"), default=None,
                       metavar="XMIN,XMAX,YMIN,YMAX", help="the PNG's world extent [m] (default: the map bounds)")


def world_kwargs(args: Any, p0) -> dict[str, Any]:
    """:class:`gpi_jax.problem.Problem` keyword arguments of the vehicle and map flags.

    Raises:
        ValueError: a motion parameter given for another motion, ``--map-extent`` without ``--map``,
            or a bad obstacle, polygon or map (naming it).
    """
    from gpi_jax.problem import parse_obstacles
    from gpi_jax.problem.obstacles import OccupancyGrid, parse_polygons

    for motion in _MOTION_FLAGS:
        for name in _MOTION_FLAGS[motion]:
            if getattr(args, name) is not None and args.motion != motion:
                raise ValueError(f"--{name.replace('_', '-')} is a {motion} parameter, but --motion is {args.motion}")
    out: dict[str, Any] = {"motion": args.motion}
    if args.wheelbase is not None:
        out["wheelbase"] = args.wheelbase
    if args.speed is not None:
        out["speed"] = args.speed
    if args.steer_max is not None:
        out["w_bounds"] = (-args.steer_max, args.steer_max)
    if args.map_extent is not None and args.map is None:
        raise ValueError("--map-extent gives the extent of a --map; pass --map too")
    shapes: list[Any] = []
    if args.obstacles is not None:
        shapes += parse_obstacles(args.obstacles)
    elif args.map is None and args.polygons is None:
        shapes += p0.obstacles
    if args.polygons is not None:
        shapes += parse_polygons(args.polygons)
    if args.map is not None:
        shapes.append(OccupancyGrid.from_png(args.map, args.map_extent or p0.map_bounds))
    out["obstacles"] = tuple(shapes)
    return out
