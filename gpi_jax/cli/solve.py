"""Command line: solve the tracking problem on a grid and write an HDF5 table.

    python -m gpi_jax.solve --nx 41
"""

from __future__ import annotations

import argparse
import dataclasses
import signal
import sys
import time
from pathlib import Path

from gpi_jax.cli.args import (
    Formatter,
    Parser,
    count,
    join_negative_lists,
    number,
    numbers,
    path,
    program,
    writable_file_problem,
)
from gpi_jax.cli.processes import start_jax
from gpi_jax.cli.world import add_world_arguments, world_kwargs


def _grid_arguments(ap, g0) -> None:
    from gpi_jax.dp.grid import EDGE_RULES
    from gpi_jax.dp.kernels import MAX_QUAD_NODES, QUAD_NODES

    g = ap.add_argument_group("grid")
    g.add_argument("--nx", type=count(3), default=g0.nx, help="nodes along ex (>= 3)")
    g.add_argument("--ny", type=count(3), default=None, help="nodes along ey (default: same as --nx)")
    g.add_argument("--nth", type=count(3), default=g0.nth, help="nodes along eth (independent of --nx)")
    g.add_argument("--theta-concentration", type=number(lambda v: 0 <= v < 1, "in [0, 1)"),
                   default=g0.theta_concentration,
                   help="heading nodes concentrated near eth = 0: spacing (1 - c) x uniform there; 0 = uniform")
    g.add_argument("--theta-nodes", type=numbers(0, lambda v: abs(v) <= 4, "an angle [rad]"), default=None,
                   help="explicit heading nodes 'T1,T2,...' [rad], increasing in [-pi, pi) (sets --nth)")
    g.add_argument("--nv", type=count(1), default=g0.nv, help="control nodes along v (1 for --motion dubins)")
    g.add_argument("--nw", type=count(2), default=g0.nw, help="control nodes along w")
    g.add_argument("--extent", type=numbers(2, lambda v: v > 0, "> 0"), default=g0.extent,
                   help="half-width of the (ex, ey) box [m]; one value or 'EX,EY'")
    g.add_argument("--edge-rule", choices=EDGE_RULES, default=g0.edge_rule,
                   help="successors beyond the extent: clamp to the edge node, or also pay the collision cost")
    g.add_argument("--quad-nodes", type=count(1, MAX_QUAD_NODES), default=QUAD_NODES,
                   help="Gauss-Hermite nodes per noise dimension")


def _problem_arguments(ap, p0) -> None:
    from gpi_jax.problem import COST_KINDS

    c = ap.add_argument_group("problem")
    c.add_argument("--gamma", type=number(lambda v: 0 < v <= 1, "in (0, 1]"), default=p0.gamma,
                   help="discount (1 only with --horizon)")
    c.add_argument("--horizon", type=count(1), default=None, help="steps of a finite horizon (backward induction)")
    c.add_argument("--cost", choices=COST_KINDS, default=p0.cost,
                   help="state cost: smoothed w_pos |e_p| + w_head |eth| (norm) or ep'Q ep + q (1 - cos eth)^2")
    c.add_argument("--w-pos", type=number(lambda v: v >= 0, ">= 0"), default=p0.w_pos,
                   help="norm cost: position weight [1/m]")
    c.add_argument("--w-head", type=number(lambda v: v >= 0, ">= 0"), default=p0.w_head,
                   help="norm cost: heading weight [1/rad]")
    c.add_argument("--smoothing", type=number(lambda v: v > 0, "> 0"), default=p0.smoothing,
                   help="norm cost: eps of the smoothed absolute value sqrt(a^2 + eps^2) - eps")
    c.add_argument("--Q", type=numbers(2, lambda v: v >= 0, ">= 0"), default=(p0.Q[0][0], p0.Q[1][1]),
                   metavar="QX[,QY]", help="quadratic cost: position weight, scalar (times I) or 'QX,QY' diagonal")
    c.add_argument("--R", type=numbers(2, lambda v: v >= 0, ">= 0"), default=(p0.R[0][0], p0.R[1][1]),
                   metavar="RV[,RW]", help="control weight: scalar (times I) or 'RV,RW' diagonal")
    c.add_argument("--q", type=number(lambda v: v >= 0, ">= 0"), default=p0.q, metavar="QH",
                   help="quadratic cost: heading weight")
    c.add_argument("--sigma", type=numbers(3, lambda v: v >= 0, ">= 0"), default=p0.sigma,
                   metavar="SX[,SY,STH]", help="noise standard deviations 'SX,SY,STH' (one value applies to all three)")
    c.add_argument("--collision-cost", type=number(lambda v: v >= 0, ">= 0"), default=p0.collision_cost,
                   help="cost per unit probability of a successor outside the free space")
    c.add_argument("--track", type=path, default=None,
                   help="reference as a CSV file of 'x,y,theta' per step (default: the Lissajous curve)")
    add_world_arguments(c, p0)
    c.add_argument("--safety-margin", type=number(lambda v: v >= 0, ">= 0"), default=p0.safety_margin,
                   help="clearance [m] added to obstacles and map border in the planner's collision test")


def _solver_arguments(ap, s0) -> None:
    from gpi_jax.dp.settings import SWEEPS, TRACKING_DEFAULTS

    s = ap.add_argument_group("solver")
    s.add_argument("--tol", type=number(lambda v: v > 0, "> 0"), default=s0.tol,
                   help="stop when the stopping rule's measure is <= tol")
    s.add_argument("--stopping", choices=("residual", "span"), default="residual",
                   help="residual: the sup-norm Bellman residual; span: half the span of T V - V, the value "
                        "returned at the midpoint of the McQueen-Porteus bounds (docs/method.md)")
    s.add_argument("--max-iter", type=count(1), default=TRACKING_DEFAULTS["max_iter"], help="most improvement passes")
    s.add_argument("--eval-sweeps", type=count(0), default=TRACKING_DEFAULTS["eval_sweeps"],
                   help="policy-evaluation sweeps between improvements (0: value iteration)")
    s.add_argument("--sweep", choices=SWEEPS, default=TRACKING_DEFAULTS["sweep"], help="order of the k sweep")
    s.add_argument("--dtype", choices=("float32", "float64"), default="float32",
                   help="working precision (float64 turns on JAX's x64 mode; about half as fast; "
                        "tables are stored as float32 either way)")
    s.add_argument("--compile-cache", type=path, default=None,
                   help="private directory for JAX's compilation cache (default: $XDG_CACHE_HOME/gpi_jax/xla)")
    s.add_argument("--no-compile-cache", action="store_true", help="compile afresh; write no cache")


def _scale_arguments(ap) -> None:
    s = ap.add_argument_group("devices, processes, checkpoints")
    s.add_argument("--devices", type=count(1), default=None,
                   help="devices the source headings are split over (default: all local devices)")
    s.add_argument("--cpu-devices", type=count(1), default=None,
                   help="on a CPU, run as this many JAX devices (one thread each) before JAX starts")
    s.add_argument("--distributed", action="store_true",
                   help="one solve over several processes: jax.distributed.initialize() from the cluster's "
                        "environment (SLURM, Open MPI, ...)")
    s.add_argument("--coordinator", default=None, help="HOST:PORT of process 0, for other launchers")
    s.add_argument("--num-processes", type=count(1), default=None, help="with --coordinator")
    s.add_argument("--process-id", type=count(0), default=None, help="with --coordinator")
    s.add_argument("--checkpoint", type=path, default=None,
                   help="write the solve state here after the first pass, then every --checkpoint-every "
                        "seconds, and when the solve ends unconverged")
    s.add_argument("--checkpoint-every", type=number(lambda v: v >= 0, ">= 0"), default=600.0,
                   help="seconds between checkpoints (written between passes)")
    s.add_argument("--resume", action="store_true", help="continue the solve saved in --checkpoint")
    s.add_argument("--max-memory-gb", type=number(lambda v: v > 0, "> 0"), default=None,
                   help="refuse grids whose estimated peak memory exceeds this (default: memory available now)")


def build_parser() -> argparse.ArgumentParser:
    from gpi_jax.dp.grid import Grid
    from gpi_jax.dp.settings import SolverSettings
    from gpi_jax.problem import Problem

    ap = Parser(prog=program("gpi-solve", "gpi_jax.solve"),
                 description="Solve the stochastic tracking problem by GPI on a dense error grid; write an HDF5 table.",
                 epilog="Compiled code is cached on disk (--compile-cache) so that the next run of the same shapes "
                        "starts at once; JAX trusts that directory's contents, so it must stay private.",
                 formatter_class=Formatter)
    _grid_arguments(ap, Grid())
    _problem_arguments(ap, Problem())
    _solver_arguments(ap, SolverSettings())
    _scale_arguments(ap)
    o = ap.add_argument_group("output")
    o.add_argument("--out", type=path, default=None, help="output file (default: tables/gpi_<grid>_<digest>.h5)")
    o.add_argument("--force", action="store_true",
                   help="replace an existing --out that is not a table, or a table of another problem")
    o.add_argument("--compress", action="store_true", help="gzip the table's per-step chunks (smaller, slower)")
    o.add_argument("--probability-horizon", type=count(1), default=None, metavar="H",
                   help="store the table policy's collision probability within H steps (dataset collision_probability)")
    o.add_argument("--no-progress", action="store_true", help="no progress bar")
    return ap


_LIST_OPTIONS = ("--sigma", "--extent", "--Q", "--R", "--theta-nodes", "--map-extent", "--polygons", "--obstacles")


#: The weights each built-in state cost reads; setting another cost's weights does nothing.
_COST_FLAGS = {"norm": ("w_pos", "w_head", "smoothing"), "quadratic": ("Q", "q")}


def _unused_cost_flags(ap, args) -> list[str]:
    """The flags given a value other than their default that the chosen ``--cost`` does not read."""
    unused = [name for kind, names in _COST_FLAGS.items() if kind != args.cost for name in names]
    return [f"--{name.replace('_', '-')}" for name in unused if getattr(args, name) != ap.get_default(name)]


def _problem_and_grid(ap, args):
    from gpi_jax.dp.grid import Grid
    from gpi_jax.problem import Problem, read_track

    unused = _unused_cost_flags(ap, args)
    if unused:
        ap.error(f"{', '.join(unused)} set weights of another cost than --cost {args.cost}, so they would do "
                 f"nothing; drop them or choose the cost they belong to")
    try:
        world = {} if args.track is None else {"track": read_track(args.track)}
        world.update(world_kwargs(args, Problem()))
        problem = Problem(gamma=args.gamma, cost=args.cost, w_pos=args.w_pos, w_head=args.w_head,
                          smoothing=args.smoothing, Q=args.Q, R=args.R, q=args.q, sigma=args.sigma,
                          collision_cost=args.collision_cost, safety_margin=args.safety_margin, horizon=args.horizon,
                          **world)
        nth = len(args.theta_nodes) if args.theta_nodes else args.nth
        # A one-control motion (dubins) takes one node of its unused first control unless --nv says otherwise.
        nv = 1 if problem.n_controls == 1 and args.nv == ap.get_default("nv") else args.nv
        grid = Grid.for_problem(problem, nx=args.nx, ny=args.ny, nth=nth, nv=nv, nw=args.nw,
                                extent=args.extent, edge_rule=args.edge_rule,
                                theta_concentration=args.theta_concentration, theta_nodes=args.theta_nodes)
    except (ValueError, TypeError) as exc:
        ap.error(str(exc))
    return problem, grid


def _check_memory(ap, args, problem, grid, n_devices: int):
    """Refuses (exit 2) a grid whose estimated peak memory exceeds the host's or a device's."""
    import jax

    from gpi_jax.dp.memory import available_bytes, device_memory_bytes, estimate_memory

    dev = jax.local_devices()[0]
    est = estimate_memory(problem, grid, eval_sweeps=args.eval_sweeps, sweep=args.sweep, dtype=args.dtype,
                          devices=min(n_devices, jax.local_device_count()), on_host=dev.platform == "cpu",
                          quad_nodes=args.quad_nodes)
    limit = args.max_memory_gb * 2**30 if args.max_memory_gb else available_bytes()
    what = f"grid {grid.shape} x {grid.n_controls} controls"
    if est.total_host > limit:
        ap.fail(f"{what} needs about {est.total_host / 2**30:.1f} GiB of host memory, more "
                f"than the {limit / 2**30:.1f} GiB allowed; use a smaller grid")
    dev_limit = device_memory_bytes(dev)
    if dev_limit is not None and est.per_device > dev_limit:
        ap.fail(f"{what} needs about {est.per_device / 2**30:.1f} GiB on each device, more "
                f"than the {dev_limit / 2**30:.1f} GiB of {dev.device_kind}; use a smaller grid")
    return est


def _settings(ap, args):
    import jax

    from gpi_jax.dp.settings import RESIDUAL, SPAN, SolverSettings
    from gpi_jax.dp.sharding import heading_mesh

    try:
        settings = SolverSettings(tol=args.tol, max_iter=args.max_iter, eval_sweeps=args.eval_sweeps,
                                  sweep=args.sweep, devices=args.devices,
                                  stopping={"residual": RESIDUAL, "span": SPAN}[args.stopping])
        heading_mesh(args.devices)
    except ValueError as exc:
        ap.error(str(exc))
    return settings, len(jax.devices()) if args.devices is None else args.devices


def _solve(ap, args, problem, grid, settings):
    from gpi_jax.dp.checkpoint import CheckpointError
    from gpi_jax.dp.solver import solve_model
    from gpi_jax.dp.transitions import build_model

    t0 = time.perf_counter()
    try:
        model = build_model(problem, grid, quad_nodes=args.quad_nodes, dtype=args.dtype)
    except ValueError as exc:  # e.g. costs that overflow the working precision
        ap.fail(f"{exc}")
    build_s = time.perf_counter() - t0
    identity = {f"problem/{k}": v for k, v in problem.as_attrs().items()}
    identity.update({f"grid/{f.name}": getattr(grid, f.name) for f in dataclasses.fields(grid)})
    identity.update({"quad_nodes": args.quad_nodes, "dtype": args.dtype})
    # SIGTERM ends the solve as Ctrl-C does: no table, no temporary file left behind.
    signal.signal(signal.SIGTERM, signal.default_int_handler)
    try:
        result = solve_model(model, settings, progress=not args.no_progress, checkpoint=args.checkpoint,
                             checkpoint_every=args.checkpoint_every, resume=args.resume, identity=identity,
                             horizon=problem.horizon)
    except FloatingPointError as exc:
        ap.fail(f"{exc}; nothing was written")
    except CheckpointError as exc:
        ap.fail(f"--resume: {exc}")
    except OSError as exc:  # a checkpoint write failed during the solve (the disk filled up, say)
        if args.checkpoint is None:
            raise
        ap.fail(f"--checkpoint {args.checkpoint}: could not be written: {exc.strerror or exc}; nothing was written")
    return model, result, build_s


def _report(args, grid, settings, result, n_devices, est, times, path) -> None:
    from gpi_jax.dp.memory import peak_rss_bytes

    build_s, write_s, total = times
    settings = result.settings
    status = "converged" if result.converged else f"NOT converged after max_iter={settings.max_iter}"
    print(f"states      {grid.n_states:,} ({grid.nt} x {grid.nx} x {grid.ny} x {grid.nth})")
    print(f"controls    {grid.n_controls} ({grid.nv} x {grid.nw})")
    print(f"solver      {result.method}, {result.sweep} sweeps, {result.iterations} improvement passes "
          f"({result.improvement_steps / grid.nt:.2f} periods of step backups), "
          f"{result.evaluation_sweeps} evaluation sweeps, on {n_devices} "
          f"device{'s' if n_devices > 1 else ''}: {status}")
    print(f"{result.stopping:<11} {result.residual:.3g} (tol {settings.tol:g}; ||V - V*|| <= {result.error_bound:.3g}, "
          f"{args.dtype} rounding included)")
    print(f"time        {total:.1f} s total: build {build_s:.1f} s, compile {result.compile_seconds:.1f} s, "
          f"passes {result.solve_seconds:.1f} s, write {write_s:.1f} s")
    print(f"peak memory {peak_rss_bytes() / 2**30:.2f} GiB (estimate was {est.total_host / 2**30:.2f} GiB)")
    print(f"table       {path}" if path else "table       written by process 0")


def _output_path(ap, args, problem, grid) -> Path:
    """The table's path (default: named by the grid and the problem's digest), checked before any solve.

    An existing table of another problem, or a file that is not a table, is replaced only with
    ``--force``; a non-regular file never. The folder must take a file and have room for the table.
    """
    from gpi_jax.io.files import check_free_space, check_target
    from gpi_jax.io.records import problem_digest
    from gpi_jax.io.tables import default_table_path, stored_digest

    digest = problem_digest(problem, grid)
    out = args.out or default_table_path(grid, digest)
    for label, target in (("--out", out), ("--checkpoint", args.checkpoint)):
        why = writable_file_problem(target) if target is not None else ""
        if why:  # found before the solve, so that no result is lost after it
            ap.fail(f"{label} {target}: {why}")
    try:
        check_target(out, force=args.force)
        check_free_space(out, grid)
    except (OSError, ValueError) as exc:
        ap.fail(f"--out {out}: {exc.strerror if isinstance(exc, OSError) and exc.strerror else exc}")
    if out.is_file() and not args.force and stored_digest(out) not in (None, digest):
        ap.fail(f"--out {out} holds a table of another problem or grid; pass --force to replace it")
    if args.checkpoint is not None:  # the value in the working dtype and the int32 policy, and the counters
        need = grid.n_states * ((8 if args.dtype == "float64" else 4) + 4) + 8 * args.max_iter + 2**20
        try:
            check_free_space(Path(args.checkpoint), need)
        except OSError as exc:
            ap.fail(f"--checkpoint {args.checkpoint}: {exc.strerror or exc}")
    return out


def _enable_cache(ap, args) -> None:
    if args.no_compile_cache:
        return
    from gpi_jax.dp.cache import enable_compile_cache

    try:
        enable_compile_cache(args.compile_cache)
    except (OSError, ValueError, RuntimeError) as exc:  # RuntimeError: ~user/ of no such user
        ap.fail(f"--compile-cache: {exc} (or pass --no-compile-cache)")


def _write(ap, args, out, problem, grid, result, n_devices, build_s, prob) -> Path:
    import jax

    from gpi_jax.io.tables import save_table

    horizon = {} if prob is None else {"probability_horizon": args.probability_horizon}
    try:
        return save_table(out, problem, grid, result, force=True,  # --out was checked before the solve
                          extra_solver_attrs={"devices": n_devices, "processes": jax.process_count(),
                                              "improvement_steps": result.improvement_steps,
                                              "model_build_seconds": build_s, **horizon},
                          compression="gzip" if args.compress else None, collision_probability=prob)
    except (OSError, ValueError) as exc:
        ap.fail(f"--out {out}: the table could not be written: {exc}")


def _probability(args, model, result):
    """The table policy's collision probability within ``--probability-horizon`` steps (``None`` without it)."""
    if not args.probability_horizon:
        return None
    from gpi_jax.dp.collision import collision_probability

    t0 = time.perf_counter()
    prob = collision_probability(model, result.policy_index, args.probability_horizon, result.settings)
    print(f"collisions  P(within {args.probability_horizon} steps) of the table policy: max {prob.max():.3g}, "
          f"mean {prob.mean():.3g} over the states ({time.perf_counter() - t0:.1f} s)")
    return prob


def main(argv: list[str] | None = None) -> int:
    ap = build_parser()
    args = ap.parse_args(join_negative_lists(sys.argv[1:] if argv is None else list(argv), _LIST_OPTIONS))
    t_start = time.perf_counter()
    if args.resume and args.checkpoint is None:
        ap.error("--resume needs --checkpoint PATH")
    if args.gamma == 1 and not args.horizon:
        ap.error("--gamma 1 needs --horizon (an infinite horizon needs gamma < 1)")
    if args.horizon and (args.checkpoint or args.probability_horizon):
        ap.error("--horizon is solved in one pass: no --checkpoint, and no --probability-horizon (a period's)")
    start_jax(ap, args)
    problem, grid = _problem_and_grid(ap, args)
    settings, n_devices = _settings(ap, args)
    est = _check_memory(ap, args, problem, grid, n_devices)
    out = _output_path(ap, args, problem, grid)
    _enable_cache(ap, args)
    if args.dtype == "float64":
        import jax

        jax.config.update("jax_enable_x64", True)
    model, result, build_s = _solve(ap, args, problem, grid, settings)
    import jax

    prob = _probability(args, model, result)
    t0 = time.perf_counter()
    path = _write(ap, args, out, problem, grid, result, n_devices, build_s, prob) if jax.process_index() == 0 else None
    _report(args, grid, settings, result, n_devices, est, (build_s, time.perf_counter() - t0,
                                                            time.perf_counter() - t_start), path)
    return 0 if result.converged else 1


if __name__ == "__main__":
    sys.exit(main())
