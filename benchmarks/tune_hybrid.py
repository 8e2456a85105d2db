"""Sweep of the hybrid controller's terminal cost: the CEC with a local quadratic fit of a GPI table's V.

At every solve :class:`cec.QuadraticTableTerminal` fits ``V(k_N, .)`` on the
``(2 radius + 1)^3`` table nodes around the predicted terminal error. A wide fit
smooths V over obstacles and heading error; a narrow one follows it but sees
fewer nodes. This script runs each ``(table, radius, scale, backoff, margin)`` on the
course stream and on seeds ``0 .. seeds - 1`` beside the plain CEC (same horizon and
solver, default margins), so that the hybrid's default radius, horizon (``--horizon``),
obstacle margins and table come from a measurement (README).

    python benchmarks/tune_hybrid.py --table tables/gpi_t100_x41_y41_th41_v11_w21.h5
    python benchmarks/tune_hybrid.py --table A.h5 B.h5 --radius 1 2 3 --scale 1 0.5
    python benchmarks/tune_hybrid.py --table T.h5 --radius 1 --backoff 2 2.25 2.5 --margin 0.05 0.075
"""

from __future__ import annotations

import argparse
import itertools
import sys
from pathlib import Path

from tune_cec import closed_loop_row, save_rows  # same directory: this file runs as a script

from cec import HYBRID_HORIZON, CECController, CECSettings, hybrid_controller
from cec.guide import GUIDE_TOLERANCE
from cec.hybrid import HYBRID_BOX, HYBRID_CLEARANCE
from gpi_jax.io.tables import TableError, load_table

HERE = Path(__file__).resolve().parent
CEC_DEFAULTS = CECSettings()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--table", type=Path, nargs="+", required=True, help="GPI tables (HDF5) to try")
    ap.add_argument("--radius", type=int, nargs="*", default=[1], help="node fit (--box 0 0 0): half-width in nodes")
    ap.add_argument("--scale", type=float, nargs="*", default=[1.0], help="terminal-cost multiplier")
    ap.add_argument("--box", type=float, nargs="*", default=None,
                    help="fit neighbourhoods: triples bx by bth (m, m, rad), e.g. 0.1 0.1 0.2 0.2 0.2 0.4; "
                         "0 0 0 fits the (2 radius + 1)^3 nodes instead")
    ap.add_argument("--backoff", type=float, nargs="*", default=[CEC_DEFAULTS.backoff],
                    help="obstacle-margin growth (CECController's backoff)")
    ap.add_argument("--margin", type=float, nargs="*", default=[CEC_DEFAULTS.obstacle_margin],
                    help="obstacle margin at stage 0 [m] (CECSettings.obstacle_margin)")
    ap.add_argument("--chance", type=float, nargs="*", default=[0.0],
                    help="CECSettings.chance of the hybrid (0: none; needs tables with a collision probability)")
    ap.add_argument("--tolerance", type=float, nargs="*", default=[GUIDE_TOLERANCE],
                    help="the table guide's Q tolerance (cec.guide; negative: no guide)")
    ap.add_argument("--no-split", action="store_true", help="fit V itself, not V - state cost")
    ap.add_argument("--hard-margin", type=float, default=0.0, help="CECSettings.hard_margin [m] (both)")
    ap.add_argument("--clearance", type=float, nargs="*", default=[HYBRID_CLEARANCE],
                    help="leave fit samples this close to a disc out [m]; -1: keep all")
    ap.add_argument("--horizon", type=int, default=HYBRID_HORIZON, help="of the hybrid and of the plain CEC beside it")
    ap.add_argument("--seeds", type=int, default=50, help="extra seeds (besides the course stream)")
    ap.add_argument("--first-seed", type=int, default=0, help="seeds first-seed .. first-seed + seeds - 1")
    ap.add_argument("--out", type=Path, default=HERE / "out" / "tune_hybrid.json")
    args = ap.parse_args(argv)
    try:
        tables = [(path, load_table(path)) for path in args.table]
    except TableError as exc:
        ap.error(str(exc))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    head = (f"{'table':>28} {'radius':>6} {'scale':>5} {'backoff':>7} {'margin':>6} {'course C':>9} {'coll':>5} "
            f"{'seeds mean C':>13} {'coll steps':>10} {'fallbacks':>9} {'ms median':>9}")
    print(head)
    rows = []

    def show(name, radius, scale, backoff, margin, row):
        print(f"{name:>28} {radius:>18} {scale:>5} {backoff:>7} {margin:>6} {row['C']:9.2f} {row['collisions']:5d} "
              f"{row['seeds_C_mean'] if row['seeds'] else float('nan'):13.2f} {row['seeds_collision_steps']:10d} "
              f"{row['seeds_fallbacks']:9d} {row['step_ms_median']:9.2f}", flush=True)

    # The plain CEC on the first table's problem: the bar the hybrid has to clear.
    problem = tables[0][1].problem
    plain = CECController(problem, horizon=args.horizon, backoff=args.backoff[0], obstacle_margin=args.margin[0],
                          hard_margin=args.hard_margin)
    row = dict(table=None, radius=None, scale=None, backoff=plain.settings.backoff,
               obstacle_margin=plain.settings.obstacle_margin,
               **closed_loop_row(problem, plain, args.seeds, args.first_seed))
    rows.append(row)
    show("plain CEC", "-", "-", plain.settings.backoff, plain.settings.obstacle_margin, row)
    vals = args.box if args.box is not None else list(HYBRID_BOX)
    if len(vals) % 3:
        ap.error(f"--box takes triples, got {len(vals)} numbers")
    boxes = [tuple(vals[i:i + 3]) for i in range(0, len(vals), 3)]
    # A box fits over a fixed physical neighbourhood; 0 0 0 over the (2 radius + 1)^3 nodes.
    fits = [(r, None) for b in boxes if not any(b) for r in args.radius] + [(None, b) for b in boxes if any(b)]
    grid = itertools.product(tables, fits, args.scale, args.backoff, args.margin, args.clearance, args.chance,
                             args.tolerance)
    for (path, table), (radius, box), scale, backoff, margin, clear, chance, tol in grid:
        try:
            ctrl = hybrid_controller(table, settings=CECSettings(horizon=args.horizon), radius=radius or 1, box=box,
                                     scale=scale, backoff=backoff, obstacle_margin=margin,
                                     split_state_cost=not args.no_split, clearance=None if clear < 0 else clear,
                                     hard_margin=args.hard_margin, chance=chance or None, guide=tol >= 0,
                                     tolerance=max(tol, 0.0))
        except ValueError as exc:
            print(f"{path.name:>28} {radius!s:>14} {scale:>5} {backoff:>7} {margin:>6} skipped: {exc}")
            continue
        radius = (str(radius) if box is None else "box " + ",".join(f"{b:g}" for b in box)) + f" c{clear:g}"
        row = dict(table=str(path), grid=list(table.value.shape), radius=radius, scale=scale, backoff=backoff,
                   obstacle_margin=margin, chance=chance or None, tolerance=tol if tol >= 0 else None,
                   **closed_loop_row(table.problem, ctrl, args.seeds, args.first_seed))
        rows.append(row)
        show(path.name, radius, scale, backoff, margin, row)
    save_rows(args.out, rows, "tune_hybrid.py", argv)
    return 0


if __name__ == "__main__":
    sys.exit(main())
