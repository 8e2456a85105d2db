"""A box on the track: a bicycle on a figure-eight, the table policy, the hybrid and the CEC over seeds.

The world (the chance-constraints issue): the figure-eight ``x = 2.2 sin s``, ``y = 1.4 sin 2s`` in 80
poses with headings along the tangent; a bicycle of wheelbase 0.4 m, steering within +-0.5 rad and
speed in [0, 1] m/s; two boxes, one on the track; runs of 160 steps. ``--world mirrored`` puts the
boxes at the mirror image through the origin (the box on the track then sits on the other lobe).
For each grid the table is solved with its collision probability (``--probability-horizon``), then
every controller runs the course stream and ``--seeds`` seeds (``table u``: the hybrid's guide kept the
table's control; ``limit``: calls past the CEC's time limit, or that met a solver still busy with one)::

    python benchmarks/box_on_track.py --nx 21 31 --seeds 10 --out docs/data/box_on_track.json
    python benchmarks/box_on_track.py --world mirrored --nx 21 31 --seeds 10 --out docs/data/box_mirrored.json
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np
from tune_cec import save_rows  # same directory: this file runs as a script

HERE = Path(__file__).resolve().parent
WORLDS = {"issue": ((-1.6, -1.0, -0.35, 0.35), (1.35, 1.75, 1.15, 1.65)),
          "mirrored": ((1.0, 1.6, -0.35, 0.35), (-1.75, -1.35, -1.65, -1.15))}


def figure_eight(n: int = 80) -> np.ndarray:
    """``[n, 3]`` poses of the figure-eight, headings along its tangent (unwrapped)."""
    s = 2 * np.pi * np.arange(n) / n
    return np.stack([2.2 * np.sin(s), 1.4 * np.sin(2 * s), np.unwrap(np.arctan2(2.8 * np.cos(2 * s), 2.2 * np.cos(s)))],
                    -1)


def box_problem(world: str = "issue"):
    """The :class:`gpi_jax.Problem` of ``world`` (see the module docstring)."""
    from gpi_jax import Problem
    from gpi_jax.problem.obstacles import Rectangle

    boxes = tuple(Rectangle(*b) for b in WORLDS[world])
    with warnings.catch_warnings():  # poses inside the box and turns tighter than the bicycle's are the point
        warnings.simplefilter("ignore")
        return Problem(track=figure_eight(), motion="bicycle", wheelbase=0.4, w_bounds=(-0.5, 0.5),
                       obstacles=boxes)


def solved_table(problem, nx: int, horizon: int, folder: Path):
    """The table of ``problem`` on an ``nx`` grid with its collision probability within ``horizon`` steps."""
    from gpi_jax import Grid, SolverSettings, build_model, solve_model
    from gpi_jax.dp.collision import collision_probability
    from gpi_jax.io.tables import load_table, save_table

    grid = Grid.for_problem(problem, nx=nx)
    model = build_model(problem, grid)
    res = solve_model(model, SolverSettings(), progress=False)
    prob = collision_probability(model, res.policy_index, horizon)
    path = save_table(folder / f"box_{nx}.h5", problem, grid, res, collision_probability=prob,
                      extra_solver_attrs={"probability_horizon": horizon}, force=True)
    return load_table(path, kind="tracking")


def row(problem, name: str, ctrl, seeds: int, steps: int) -> dict:
    from gpi_jax.control.simulate import run_course, run_seeds

    t0 = time.perf_counter()
    course = run_course(problem, ctrl, steps=steps)
    if hasattr(ctrl, "reset"):
        ctrl.reset()
    runs = run_seeds(problem, ctrl, range(seeds), steps=steps).metrics
    log = getattr(ctrl, "log", [])
    return dict(controller=name, course_C=float(course.C), course_collisions=int(course.collisions),
                seeds_C=[float(c) for c in runs["C"]], seeds_C_mean=float(np.mean(runs["C"])),
                seeds_collision_steps=int(np.sum(runs["collisions"])),
                table_controls=sum(r.get("fallback") == "table" for r in log),
                restarts=sum(bool(r.get("restart")) for r in log), calls=len(log),
                past_limit=sum(bool(r.get("limit")) or str(r.get("status")).startswith("solver busy") for r in log),
                seconds=time.perf_counter() - t0)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--world", choices=sorted(WORLDS), default="issue")
    ap.add_argument("--nx", type=int, nargs="+", default=[21, 31])
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--steps", type=int, default=160)
    ap.add_argument("--probability-horizon", type=int, default=10)
    ap.add_argument("--controllers", default="gpi,hybrid,cec")
    ap.add_argument("--tolerance", type=float, default=None,
                    help="the hybrid guide's Q tolerance (default cec.guide.GUIDE_TOLERANCE; negative: no guide)")
    ap.add_argument("--out", type=Path, default=HERE / "out" / "box_on_track.json")
    args = ap.parse_args(argv)
    import cec
    from gpi_jax.control.policy import TablePolicy

    problem = box_problem(args.world)
    rows = []
    print(f"{'nx':>3} {'controller':>10} {'course C':>9} {'coll':>5} {'seeds mean C':>13} {'coll steps':>10} "
          f"{'table u':>7} {'restarts':>8} {'limit':>5} {'s':>5}")
    with tempfile.TemporaryDirectory() as tmp:
        for nx in args.nx:
            table = solved_table(problem, nx, args.probability_horizon, Path(tmp))
            makers = {"gpi": lambda t=table: TablePolicy(t, "lookup", problem=problem),
                      "hybrid": lambda t=table: cec.hybrid_controller(
                          t, problem, guide=args.tolerance is None or args.tolerance >= 0, tolerance=args.tolerance),
                      "cec": lambda t=table: cec.CECController(problem, fallback=TablePolicy(t, "lookup",
                                                                                             problem=problem))}
            for name in args.controllers.split(","):
                r = dict(nx=nx, world=args.world, **row(problem, name, makers[name](), args.seeds, args.steps))
                rows.append(r)
                print(f"{nx:3d} {name:>10} {r['course_C']:9.2f} {r['course_collisions']:5d} {r['seeds_C_mean']:13.2f} "
                      f"{r['seeds_collision_steps']:10d} {r['table_controls']:7d} {r['restarts']:8d} "
                      f"{r['past_limit']:5d} {r['seconds']:5.0f}", flush=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    save_rows(args.out, rows, "box_on_track.py", argv)
    return 0


if __name__ == "__main__":
    sys.exit(main())
