"""The own-vehicle example: a kinematic bicycle looping through the aisles of a warehouse of shelves.

One definition of the world, read by ``notebooks/own_vehicle.ipynb`` and by this script, which runs it
through the two command lines a user would type::

    python benchmarks/warehouse.py --out docs/data/warehouse

writes the track (``track.csv``), solves ``python -m gpi_jax.solve --motion bicycle ... --nx 41`` and
compares ``python -m cec.compare --table T --controllers cec,gpi,hybrid --seeds 50 --first-seed 50``
(held-out seeds; 0-49 were used to place the shelves), keeping the comparison's ``compare.csv``,
``compare.json``, ``paths.png`` and both commands' output in ``--out``.
"""

from __future__ import annotations

import argparse
import math
import subprocess
import sys
from pathlib import Path

import numpy as np

from gpi_jax import Problem
from gpi_jax.problem.obstacles import Polygon, Rectangle, RotatedRectangle

#: The bicycle: wheelbase [m] and steering bound [rad] (its tightest turn has radius 0.44 m).
WHEELBASE, STEER_MAX = 0.3, 0.6
#: Shelves: two racks either side of the middle aisle (0.9 m wide), two outer rows and a pallet.
SHELVES = (Rectangle(-1.3, 1.3, 0.45, 0.95), Rectangle(-1.3, 1.3, -0.95, -0.45),
           Rectangle(-2.6, 2.6, 1.6, 2.1), Rectangle(-2.6, 2.6, -2.6, -2.1),
           RotatedRectangle(2.75, -0.8, 0.4, 1.0, 0.2))


def loop_track(*, half_width: float = 2.0, half_height: float = 0.8, corner: float = 0.5, centre_y: float = -0.8,
               steps: int = 100) -> np.ndarray:
    """``[steps, 3]`` poses of a counter-clockwise rounded rectangle, equally spaced along it.

    It starts at the middle of the right side heading up, runs left along the middle aisle (``y = 0``)
    and back right along ``y = -1.6``, around the lower rack.
    """
    a, b, r = half_width, half_height, corner
    straight = (2 * (b - r), 2 * (a - r))  # vertical, horizontal straight lengths
    length = 2 * sum(straight) + 2 * math.pi * r
    out = []
    for s in np.arange(steps) * length / steps:
        s = (s + straight[0] / 2) % length  # from the bottom of the right side
        for side in range(4):  # right, top, left, bottom: a straight, then a quarter turn
            run = straight[side % 2]
            heading = math.pi / 2 * (side + 1)
            if s < run:
                sx, sy = ((a, -b + r), (a - r, b), (-a, b - r), (-a + r, -b))[side]
                out.append((sx + s * math.cos(heading), sy + s * math.sin(heading) + centre_y, heading))
                break
            s -= run
            if s < math.pi / 2 * r:
                cx, cy = ((a - r, b - r), (-a + r, b - r), (-a + r, -b + r), (a - r, -b + r))[side]
                ang = heading - math.pi / 2 + s / r
                out.append((cx + r * math.cos(ang), cy + r * math.sin(ang) + centre_y, ang + math.pi / 2))
                break
            s -= math.pi / 2 * r
    return np.array(out)


def warehouse_problem(**changes) -> Problem:
    """The warehouse :class:`gpi_jax.Problem` (a bicycle, the loop, the shelves); ``changes`` override fields."""
    world = dict(motion="bicycle", wheelbase=WHEELBASE, w_bounds=(-STEER_MAX, STEER_MAX), track=loop_track(),
                 obstacles=SHELVES)
    return Problem(**{**world, **changes})


def polygons_text(shapes=SHELVES) -> str:
    """The shelves as the ``--polygons`` flag takes them."""
    polys = [s.polygon() if not isinstance(s, Polygon) else s for s in shapes]
    return ";".join(" ".join(f"{x:.12g},{y:.12g}" for x, y in p.vertices) for p in polys)


def _run(cmd: list[str], log: Path) -> None:
    print("$", " ".join(cmd), flush=True)
    run = subprocess.run(cmd, capture_output=True, text=True)
    log.write_text("$ " + " ".join(cmd) + "\n" + run.stdout)  # stdout: the figures (stderr: progress bars)
    print(run.stdout[-3000:])
    if run.returncode != 0:
        sys.exit(f"failed ({run.returncode}): {run.stderr[-2000:]}")


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=Path("docs/data/warehouse"))
    ap.add_argument("--nx", type=int, default=41)
    ap.add_argument("--seeds", type=int, default=50)
    ap.add_argument("--first-seed", type=int, default=50)
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    track = args.out / "track.csv"
    np.savetxt(track, loop_track(), delimiter=",", header="x,y,theta", comments="", fmt="%.17g")
    table = args.out / "warehouse.h5"
    _run([sys.executable, "-m", "gpi_jax.solve", "--nx", str(args.nx), "--motion", "bicycle", "--wheelbase",
          str(WHEELBASE), "--steer-max", str(STEER_MAX), "--track", str(track), f"--polygons={polygons_text()}",
          "--out", str(table), "--force", "--no-progress"], args.out / "solve.txt")
    _run([sys.executable, "-m", "cec.compare", "--table", str(table), "--controllers", "cec,gpi,hybrid",
          "--seeds", str(args.seeds), "--first-seed", str(args.first_seed), "--out", str(args.out)],
         args.out / "compare.txt")
    table.unlink()  # a generated table is not kept beside the figures


if __name__ == "__main__":
    main()
