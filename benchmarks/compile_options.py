"""XLA's CPU compiler options for the solver's programs: compile time against step time.

For each grid and dtype it compiles the one loop (:mod:`gpi_jax.dp.gpi`, the tracking backup with
the windows step) in a fresh process with XLA's defaults and with the small-step options
(:data:`gpi_jax.dp.backups.tracking.QUICK_COMPILE`), taking turns, and reports per run: the lowering
(JAX's tracing and MLIR), XLA's compile, the first pass (a call of one iteration) and the median of the
next two. The solver uses the small-step options on a CPU for steps of fewer than
``QUICK_COMPILE_MAX_BACKUPS`` backups (:func:`gpi_jax.dp.backups.tracking.quick_compile`); this script
shows the trade on both sides of that line.

    python benchmarks/compile_options.py                        # the default cases, 3 rounds
    python benchmarks/compile_options.py --cases 13:float64 21:float32 --rounds 5

Writes ``compile_options.json`` under ``--out`` (``benchmarks/out`` by default).
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
from pathlib import Path

DEFAULT_CASES = ("9:float64", "13:float64", "13:float32", "17:float64", "21:float32", "41:float32")


def _worker(n: int, dtype: str, quick: bool, chunk: int) -> dict:
    """One fresh process's measurement (run as ``--worker``)."""
    import time

    import jax

    if dtype == "float64":
        jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp

    from gpi_jax import Grid, Problem, SolverSettings, build_model
    from gpi_jax.dp import loop
    from gpi_jax.dp.backups.tracking import QUICK_COMPILE, TrackingBackup, step_backups
    from gpi_jax.dp.bellman import improve_step

    problem = Problem()
    grid = Grid.for_problem(problem, nx=n, ny=n, nth=n, nv=11, nw=21, extent=(1.5, 1.5))
    model = build_model(problem, grid, dtype=dtype)
    backup = TrackingBackup.of(model, SolverSettings(improve=improve_step))
    settings = SolverSettings(chunk=chunk).resolved(backup.defaults, backup.steps)
    cfg = loop.config(backup, settings)
    state = loop.start_state(backup, cfg.max_iter)
    t0 = time.perf_counter()
    lowered = jax.jit(loop._run_impl, static_argnums=0).lower(cfg, state, jnp.int32(1), model, cfg.tolerances())
    t1 = time.perf_counter()
    exe = lowered.compile(compiler_options=dict(QUICK_COMPILE) if quick else None)
    t2 = time.perf_counter()
    calls = []
    for stop in range(1, 4):  # the first pass, then two more (a block of one pass each)
        t = time.perf_counter()
        state = jax.block_until_ready(exe(state, jnp.int32(stop), model, cfg.tolerances()))
        calls.append(time.perf_counter() - t)
    return dict(lower_s=t1 - t0, compile_s=t2 - t1, first_call_s=calls[0],
                block_s=statistics.median(calls[1:]), steps_per_block=backup.steps,
                backups_per_step=step_backups(model))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cases", nargs="+", default=list(DEFAULT_CASES), metavar="N:DTYPE",
                    help="grid n (n x n x n) and dtype (float32 or float64)")
    ap.add_argument("--rounds", type=int, default=3, help="fresh processes per case and option set")
    ap.add_argument("--chunk", type=int, default=10, help="steps between early-end checks (the solver's default)")
    ap.add_argument("--out", type=Path, default=Path(__file__).resolve().parent / "out")
    ap.add_argument("--worker", nargs=4, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        n, dtype, quick, chunk = args.worker
        print(json.dumps(_worker(int(n), dtype, quick == "1", int(chunk))))
        return 0
    cases = []
    for text in args.cases:
        parts = text.split(":")
        if len(parts) != 2 or not parts[0].isdigit() or parts[1] not in ("float32", "float64"):
            ap.error(f"--cases: expected N:DTYPE (e.g. 13:float64), got {text!r}")
        cases.append((int(parts[0]), parts[1]))
    if args.rounds < 1:
        ap.error(f"--rounds must be at least 1, got {args.rounds}")
    rows = []
    for n, dtype in cases:
        runs = {"default": [], "quick": []}
        for _ in range(args.rounds):
            for name in runs:  # taking turns, so drifts of the host's speed fall on both
                cmd = [sys.executable, __file__, "--worker", str(n), dtype, str(int(name == "quick")),
                       str(args.chunk)]
                out = subprocess.run(cmd, capture_output=True, text=True, check=True)
                runs[name].append(json.loads(out.stdout.strip().splitlines()[-1]))
        row = dict(n=n, dtype=dtype, backups_per_step=runs["default"][0]["backups_per_step"],
                   runs=runs)
        for name, rs in runs.items():
            for key in ("lower_s", "compile_s", "first_call_s", "block_s"):
                row[f"{name}_{key}"] = statistics.median(r[key] for r in rs)
        row["block_ratio"] = row["quick_block_s"] / row["default_block_s"]
        rows.append(row)
        print(f"{n:>3}^3 {dtype}: compile {row['default_compile_s']:.3f} -> "
              f"{row['quick_compile_s']:.3f} s, "
              f"block of {runs['default'][0]['steps_per_block']} steps {1e3 * row['default_block_s']:.1f} -> "
              f"{1e3 * row['quick_block_s']:.1f} ms (x{row['block_ratio']:.2f}), "
              f"{row['backups_per_step']:,} backups per step", flush=True)
    args.out.mkdir(parents=True, exist_ok=True)
    path = args.out / "compile_options.json"
    path.write_text(json.dumps(dict(rows=rows, rounds=args.rounds, chunk=args.chunk), indent=1))
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
