"""Command line: compare controllers in closed loop on equal terms.

    gpi-compare --table tables/T.h5 --controllers p,cec,gpi,hybrid --seeds 50

Every controller runs the course stream (seed 10, noise on, 240 steps) and
``--seeds`` further seeds (``--first-seed`` on); the table shows the course row
and, over the seeds, the mean of ``C`` with its 95% t-interval. All controllers
see the same noise on a seed, so when ``cec`` runs, every other controller's C
minus the CEC's is also given paired over the seeds (and the hybrid's minus the table
policy's). Writes ``compare.csv``,
``compare.json``, ``paths.png`` (map, obstacles, reference, every path) and, with
``--gif``, ``course.gif`` (animation of the course-stream runs) under ``--out``.
A controller that fails (cannot be built, raises, or returns NaN) is reported
with its message; the others are still run and reported (exit code 1 then).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
from pathlib import Path

from gpi_jax.cli.args import Formatter, Parser, count, number, path, program, writable_file_problem
from gpi_jax.control.controller import DEFAULT_POLICY_MODE, POLICY_MODES
from gpi_jax.control.course import COURSE_STEPS

CONTROLLERS = ("p", "cec", "gpi", "hybrid")
_MAX_RUNS, _MAX_STEPS = 100_000, 100_000  # seeds per comparison, steps per run: beyond is a typo


def build_parser() -> Parser:
    ap = Parser(prog=program("gpi-compare", "cec.compare"), description=__doc__.split("\n\n")[0],
                formatter_class=Formatter)
    ap.add_argument("--table", type=path, default=None, help="GPI table (HDF5); needed by gpi and hybrid")
    ap.add_argument("--controllers", default="p,cec,gpi,hybrid", help=f"comma-separated, from {','.join(CONTROLLERS)}")
    ap.add_argument("--seeds", type=count(0, _MAX_RUNS), default=50, help="how many extra seeds, noise on")
    ap.add_argument("--first-seed", type=count(0, 2**32 - 1 - _MAX_RUNS), default=0,
                    help="the extra seeds are first-seed, ..., first-seed + seeds - 1 (e.g. held out from tuning)")
    ap.add_argument("--steps", type=count(1, _MAX_STEPS), default=COURSE_STEPS, help="steps per run")
    ap.add_argument("--gpi-mode", default=DEFAULT_POLICY_MODE, choices=POLICY_MODES,
                    help="how the table policy acts")
    ap.add_argument("--horizon", type=count(1), default=None,
                    help="horizon of cec and hybrid (default: each controller's own, cec.CECSettings and "
                         "cec.HYBRID_HORIZON)")
    ap.add_argument("--solver", default=None, help="CEC NLP solver (default: the controller's)")
    ap.add_argument("--time-limit", type=number(lambda v: v > 0, "> 0"), default=None,
                    help="wall-clock limit per cec and hybrid call [s], with their fallback (default: "
                         "cec.TIME_LIMIT, 0.25 s; the limit's worker thread adds about 0.5 ms per call)")
    ap.add_argument("--chance", type=number(lambda v: 0 < v < 1, "in (0, 1)"), default=None,
                    help="cec and hybrid bound each predicted state's collision probability read from --table by "
                         "DELTA instead of the back-off (cec.chance; the table needs --probability-horizon)")
    ap.add_argument("--track", type=path, default=None,
                    help="reference as a CSV file of 'x,y,theta' per step (default: docs/problem.md's Lissajous curve)")
    ap.add_argument("--obstacles", default=None,
                    help="obstacle discs 'CX,CY,R;CX,CY,R' [m], or 'none' (default: docs/problem.md's two)")
    ap.add_argument("--sigma", default=None, help="simulate with other noise 'SX,SY,STH' (a table then mismatches)")
    ap.add_argument("--allow-mismatch", action="store_true",
                    help="use a table solved for another sigma, dt, obstacles or reference anyway")
    ap.add_argument("--out", type=path, default=Path("results"), help="output folder")
    ap.add_argument("--gif", action="store_true",
                    help="also write course.gif, an animation of the course runs (slow: about a minute)")
    ap.add_argument("--no-gif", action="store_true", help=argparse.SUPPRESS)  # the old opt-out, now the default
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    return ap


def make_controller(name: str, problem, table, args):
    """Builds controller ``name``; raises ValueError with a message when it cannot be built."""
    from gpi_jax.control.simulate import p_controller

    if name == "p":
        return p_controller(problem)
    if name in ("gpi", "hybrid") and table is None:
        raise ValueError(f"controller {name!r} needs --table")
    from gpi_jax.control.policy import TablePolicy

    # With --allow-mismatch the table policy keeps the table's own problem; otherwise it is checked.
    checked = None if args.allow_mismatch else problem
    if name == "gpi":
        return TablePolicy(table, args.gpi_mode, problem=checked)
    import cec

    kwargs = {}
    if args.horizon is not None:
        kwargs["horizon"] = args.horizon
    if args.solver is not None:
        kwargs["solver"] = args.solver
    if args.time_limit is not None:
        kwargs["time_limit"] = args.time_limit
    if args.chance is not None:  # the chance family of docs/tuning.md: the bound instead of the back-off
        if table is None or table.collision_probability is None:
            raise ValueError("--chance needs a --table solved with --probability-horizon H")
        kwargs.update(chance=args.chance, obstacle_margin=0.0, backoff=0.0)
    if name == "cec":  # where a table is given, its policy is the CEC's fallback (the hybrid's too)
        fallback = TablePolicy(table, "lookup", problem=checked) if table is not None else None
        if args.chance is not None:
            kwargs["chance_table"] = table
        return cec.CECController(problem, fallback=fallback, **kwargs)
    # Hybrid: the CEC with the table's value as terminal cost, in the same cost as its stages.
    return cec.hybrid_controller(table, checked, **kwargs)


def _interval(values):
    import numpy as np
    from scipy import stats

    v = np.asarray(values, float)
    if v.size == 0:
        return math.nan, math.nan, math.nan
    mean = float(v.mean())
    if v.size < 2:
        return mean, math.nan, math.nan
    half = float(stats.t.ppf(0.975, v.size - 1) * v.std(ddof=1) / math.sqrt(v.size))
    return mean, mean - half, mean + half


def _problem_and_table(ap, args, names):
    """The world (docs/problem.md, or ``--track``, ``--obstacles``, ``--sigma``) with the table cost; the table."""
    from gpi_jax.problem import Problem, parse_obstacles, read_track

    table = None
    if args.table is not None:
        from gpi_jax.io.tables import TableError, load_table

        try:
            table = load_table(args.table, kind="tracking")
        except TableError as exc:
            ap.fail(str(exc))
        if table.problem.cost_name.startswith("user:"):
            ap.fail(f"table {args.table} was solved with the user cost {table.problem.cost_name!r}; "
                    "compare it from Python with the Problem that holds it")
    # With a table, the world and the cost are the table's; flags override the world (and are then
    # checked against the table below). Without one, the course world with the flags.
    world = {}
    try:
        if args.track is not None:
            world["track"] = read_track(args.track)
        if args.obstacles is not None:
            world["obstacles"] = parse_obstacles(args.obstacles)
        if args.sigma is not None:
            try:
                world["sigma"] = [float(s) for s in args.sigma.split(",")]
            except ValueError:
                raise ValueError(f"--sigma must be 'SX,SY,STH' numbers, got {args.sigma!r}") from None
        problem = table.problem.replace(**world) if table is not None else Problem(**world)
    except ValueError as exc:
        ap.error(str(exc))
    if table is not None:
        from gpi_jax.io.tables import table_mismatch

        diff = table_mismatch(table, problem)
        if diff and not args.allow_mismatch:
            ap.fail(f"table {args.table} was solved for another problem ({'; '.join(diff)}); "
                    "pass --allow-mismatch to use it anyway")
    elif any(n in ("gpi", "hybrid") for n in names):
        ap.error("controllers gpi and hybrid need --table (solve one with python -m gpi_jax.solve)")
    return problem, table


def _run_all(args, names, problem, table, seed_list):
    """Runs every controller on the course stream and the seeds; ``(course, seeds, failures)``."""
    from tqdm.auto import tqdm

    from gpi_jax.control.simulate import run_course, run_seeds

    course, seeds, failures = {}, {}, {}
    bar = tqdm(total=len(names) * 2, disable=args.no_progress, desc="compare", leave=False)
    for name in names:
        bar.set_description(f"{name}: course stream")
        try:
            ctrl = make_controller(name, problem, table, args)
        except Exception as exc:  # noqa: BLE001 - report and go on with the others
            failures[name] = f"could not be built: {type(exc).__name__}: {exc}"
            bar.update(2)
            continue
        run = run_course(problem, ctrl, steps=args.steps, check=not args.allow_mismatch)
        bar.update(1)
        if run.error:
            failures[name] = run.error
            bar.update(1)
            continue
        course[name] = run
        if args.seeds:
            bar.set_description(f"{name}: {args.seeds} seeds")
            seeds[name] = run_seeds(problem, ctrl, seed_list, steps=args.steps, check=not args.allow_mismatch)
            errs = [e for e in seeds[name].errors if e]
            if errs:
                failures[name] = f"{len(errs)} of {args.seeds} seed runs failed, first: {errs[0]}"
        bar.update(1)
        if hasattr(ctrl, "n_fallbacks"):  # every call, the course's and the seeds'
            course[name].metrics["fallbacks_all"] = int(ctrl.n_fallbacks)
            course[name].metrics["calls_all"] = args.steps * (1 + (args.seeds if name in seeds else 0))
            log = getattr(ctrl, "log", [])
            course[name].metrics["table_controls"] = sum(r.get("fallback") == "table" for r in log)
            course[name].metrics["restarts"] = sum(bool(r.get("restart")) for r in log)
            course[name].metrics["past_limit"] = sum(bool(r.get("limit")) for r in log)
    bar.close()
    return course, seeds, failures


def _rows(args, course, seeds, problem=None, table=None) -> list[dict]:
    """One row per controller: course metrics, the seeds' C with its interval, the paired differences, and
    (a table with a collision probability) its windows' predicted and observed collisions."""
    from gpi_jax.control.collisions import collision_windows

    rows = []
    for name, run in course.items():
        row = dict(controller=name, stream="course", **dict(run.metrics))
        if name in seeds:
            sm = seeds[name].metrics
            mean, lo, hi = _interval(sm["C"])
            row.update(seeds=args.seeds, seeds_C_mean=mean, seeds_C_lo=lo, seeds_C_hi=hi,
                       seeds_collision_steps=int(sm["collisions"].sum()),
                       seeds_runs_with_collision=int((sm["collisions"] > 0).sum()),
                       seeds_PA_mean=float(sm["PA"].mean()))
            row.update(collision_windows(problem, table, seeds[name].states) or {})
            # Paired against the CEC (every controller) and, for the hybrid, against the table policy too.
            for other in [o for o in ("cec", "gpi") if o in seeds and o != name and (o == "cec" or name == "hybrid")]:
                diff = sm["C"] - seeds[other].metrics["C"]
                mean, lo, hi = _interval(diff)
                row.update({f"paired_vs_{other}_C_mean": mean, f"paired_vs_{other}_C_lo": lo,
                            f"paired_vs_{other}_C_hi": hi, f"seeds_better_than_{other}": int((diff < 0).sum())})
        rows.append(row)
    return rows


def _print_rows(args, rows, failures) -> None:
    head = f"{'controller':>10} {'C':>7} {'PA':>7} {'coll':>4} {'rms':>6} {'max':>6} {'|eth|':>6} " \
           f"{'effort':>7} {'ms med':>7} {'p95':>6} {'max':>7} {'fallb':>5}"
    if args.seeds:
        head += f" | {'C over seeds (95% CI)':>26} {'coll':>5}"
    print(head)
    for row in rows:
        line = (f"{row['controller']:>10} {row['C']:7.1f} {row['PA']:7.1f} {row['collisions']:4d} "
                f"{row['rms_pos_error']:6.3f} {row['max_pos_error']:6.3f} {row['mean_abs_heading_error']:6.3f} "
                f"{row['control_effort']:7.1f} {row['step_ms_median']:7.3f} {row['step_ms_p95']:6.2f} "
                f"{row['step_ms_max']:7.2f} {row['fallbacks']:5d}")
        if "seeds_C_mean" in row:
            line += (f" | {row['seeds_C_mean']:7.1f} [{row['seeds_C_lo']:6.1f}, {row['seeds_C_hi']:6.1f}]"
                     f" {row['seeds_collision_steps']:8d}")
        print(line)
    for row in rows:
        for other in ("cec", "gpi"):
            if f"paired_vs_{other}_C_mean" in row:
                print(f"{row['controller']} C minus {other} C, paired over the seeds: "
                      f"{row[f'paired_vs_{other}_C_mean']:+.3f} [{row[f'paired_vs_{other}_C_lo']:+.3f}, "
                      f"{row[f'paired_vs_{other}_C_hi']:+.3f}] (95% CI), "
                      f"lower on {row[f'seeds_better_than_{other}']} of {args.seeds} seeds")
    for row in rows:
        if "collision_windows" in row:
            print(f"{row['controller']} runs in {row['collision_windows']} windows of {row['collision_horizon']}"
                  f" steps: "
                  f"{row['observed_collision_windows']} with a collision; the table policy's DP predicts "
                  f"{row['predicted_collision_windows']:.2f} [{row['predicted_lo']:.2f}, {row['predicted_hi']:.2f}] "
                  "(95%) from the same states" + (" (the check of its model)" if row["controller"] == "gpi" else ""))
    for row in rows:
        if "fallbacks_all" in row:
            share = row["fallbacks_all"] / max(row["calls_all"], 1)
            detail = (f" ({row['table_controls']} kept the table's control, {row['restarts']} re-solved from its "
                      "rollout)") if row.get("restarts") or row.get("table_controls") else ""
            detail += f"; {row['past_limit']} ran past the time limit" if row.get("past_limit") else ""
            print(f"{row['controller']} fell back on {row['fallbacks_all']} of {row['calls_all']} calls" + detail
                  + (": MOST of them (time limit, failed solves); its C is mostly its fallback's" if share > 0.5
                     else ""))
    for name, msg in failures.items():
        print(f"{name}: FAILED: {msg}")


def _write(args, problem, rows, failures, course, seeds, seed_list) -> None:
    from gpi_jax.control.plots import animate_runs, plot_paths

    if rows:
        keys = sorted({k for r in rows for k in r}, key=lambda k: (k != "controller", k != "stream", k))
        with open(args.out / "compare.csv", "w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=keys)
            writer.writeheader()
            writer.writerows(rows)
    per_seed = {n: {k: [float(x) for x in v] for k, v in s.metrics.items()} for n, s in seeds.items()}
    (args.out / "compare.json").write_text(json.dumps(
        dict(rows=rows, failures=failures, per_seed=per_seed, table=str(args.table) if args.table else None,
             steps=args.steps, seeds=seed_list), indent=1, default=float))
    if course:
        plot_paths(problem, course, args.out / "paths.png")
        if args.gif:
            print("rendering course.gif ...", flush=True)
            animate_runs(problem, course, args.out / "course.gif")
    written = (["compare.csv"] if rows else []) + ["compare.json"] + (["paths.png"] if course else []) \
        + (["course.gif"] if course and args.gif else [])
    print(f"wrote {', '.join(f'{args.out}/{name}' for name in written)}")


_OUTPUTS = ("compare.csv", "compare.json", "paths.png", "course.gif")


def _check_outputs(ap, args) -> None:
    """The output folder and its files, checked (and the folder made) before any run."""
    if args.out.exists() and not args.out.is_dir():
        ap.fail(f"--out {args.out} exists and is not a folder")
    for name in _OUTPUTS:
        why = writable_file_problem(args.out / name)
        if why:
            ap.fail(f"--out {args.out}: {name} {why}")
    try:
        args.out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        ap.fail(f"--out {args.out}: {exc.strerror or exc}")


def main(argv: list[str] | None = None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    names = [n.strip() for n in args.controllers.split(",") if n.strip()]
    unknown = [n for n in names if n not in CONTROLLERS]
    if unknown or not names:
        ap.error(f"unknown controller(s) {unknown or names}; choose from {','.join(CONTROLLERS)}")
    _check_outputs(ap, args)
    problem, table = _problem_and_table(ap, args, names)
    seed_list = list(range(args.first_seed, args.first_seed + args.seeds))
    course, seeds, failures = _run_all(args, names, problem, table, seed_list)
    rows = _rows(args, course, seeds, problem, table)
    _print_rows(args, rows, failures)
    _write(args, problem, rows, failures, course, seeds, seed_list)
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
