"""Time and memory of the GPI solve against grid size (CPU), and one improvement step timed.

Each configuration runs in a fresh process, so peak memory is its own. For each:
model-build, compile and per-pass times, passes, total wall time (build +
compile + passes + HDF5 write), peak memory, CPU time over wall time during the
passes, and state-action backups per second (one backup = one state, one
control, with its whole noise expectation).

Step timing (same process, same model, on the solved table): one jitted
:func:`gpi_jax.dp.bellman.improve_step`, compiled with the XLA options the solver uses on that
grid, timed alone (the median of several bursts of steps back to back), given as backups/s.

    python benchmarks/grid_sizes.py                         # the default sizes
    python benchmarks/grid_sizes.py --sizes 21 41 41x161    # NX or NXxNTH
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import platform
import queue as queue_mod
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
DEFAULT_SIZES = ["11", "21", "31", "41", "61", "81", "21x81", "41x161", "81x161"]


def time_step(model, value, *, heading_batch: int, steps: int = 5, burst: int = 3) -> dict:
    """Median time of one jitted improvement step on ``value [X, Y, H]``: ``steps`` bursts of ``burst`` steps.

    Compiled with the options the solver's loop gets (:func:`gpi_jax.dp.backups.tracking.quick_compile`).
    """
    import jax
    import jax.numpy as jnp

    from gpi_jax.dp.backups.tracking import QUICK_COMPILE, quick_compile, step_backups
    from gpi_jax.dp.bellman import improve_step

    T = model.occupancy.shape[0]
    # Compiled with the XLA options the solver's own programs get on this grid.
    quick = quick_compile(model)
    options = dict(QUICK_COMPILE) if quick else None
    fn = jax.jit(lambda m, v, k: improve_step(m, v, k, heading_batch=heading_batch))
    fn = fn.lower(model, value, jnp.int32(0)).compile(compiler_options=options)
    jax.block_until_ready(fn(model, value, jnp.int32(0)))
    times = []
    for r in range(steps):
        ks = [jnp.int32((r * 37 + i) % T) for i in range(burst)]
        t = time.perf_counter()
        for k in ks:
            jax.block_until_ready(fn(model, value, k))
        times.append((time.perf_counter() - t) / burst)
    step = sorted(times)[len(times) // 2]
    return dict(step_s=step, backups_per_s=step_backups(model) / step, heading_batch=heading_batch,
                quick_compile=quick)


def run_one(cfg: dict, queue) -> None:
    """Builds, solves and writes one configuration; puts a metrics dict on ``queue``."""
    t_all = time.perf_counter()
    import jax

    jax.config.update("jax_num_cpu_devices", cfg.get("devices", 1))  # before JAX starts its backend
    import jax.numpy as jnp

    from gpi_jax import Grid, Problem, SolverSettings, build_model, solve_model
    from gpi_jax.dp.memory import peak_rss_bytes
    from gpi_jax.dp.sharding import default_heading_batch
    from gpi_jax.io.tables import save_table

    problem = Problem()
    grid = Grid.for_problem(problem, nx=cfg["nx"], ny=cfg["nx"], nth=cfg["nth"], nv=cfg["nv"], nw=cfg["nw"],
                            extent=cfg["extent"])
    t0 = time.perf_counter()
    model = build_model(problem, grid)
    build_s = time.perf_counter() - t0
    settings = SolverSettings(sweep=cfg["sweep"], max_iter=cfg["max_iter"], eval_sweeps=cfg.get("eval_sweeps", 0),
                              devices=cfg.get("devices", 1))
    res = solve_model(model, settings, progress=False)
    passes_s = res.solve_seconds
    cpu_over_wall = res.cpu_seconds / passes_s if passes_s > 0 else float("nan")
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        save_table(Path(tmp) / "t.h5", problem, grid, res)
    write_s = time.perf_counter() - t0
    per_pass = res.solve_seconds / max(res.iterations, 1)
    row = dict(
        cfg, states=grid.n_states, controls=grid.n_controls, build_s=build_s, compile_s=res.compile_seconds,
        mean_pass_s=per_pass, passes=res.iterations, converged=res.converged,
        improvement_steps=res.improvement_steps, residual=res.residual, residual_history=list(res.residual_history),
        write_s=write_s, total_s=time.perf_counter() - t_all, peak_gib=peak_rss_bytes() / 2**30,
        cpu_over_wall=cpu_over_wall, improve=res.improve,
        device=str(jax.devices()[0].device_kind), n_devices=len(jax.devices()),
        backups_per_s=grid.n_states * grid.n_controls * res.improvement_steps / grid.nt / passes_s,
    )
    if cfg.get("do_step"):
        batch = settings.heading_batch or default_heading_batch()
        row["step"] = time_step(model, jnp.asarray(res.value[1 % grid.nt]), heading_batch=batch)
    queue.put(row)


def measure(cfg: dict) -> dict:
    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    proc = ctx.Process(target=run_one, args=(cfg, queue))
    proc.start()
    while True:  # a worker that dies puts nothing: do not wait for it forever
        try:
            out = queue.get(timeout=5)
            break
        except queue_mod.Empty:
            if not proc.is_alive():
                raise RuntimeError(f"{cfg['label']}: the worker exited with code {proc.exitcode}") from None
    proc.join()
    return out


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    main = sorted((r for r in rows if r.get("step")), key=lambda r: r["states"])
    s = np.array([r["states"] for r in main], float)
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    for ax, key, label in ((axes[0], "total_s", "total wall time [s]"), (axes[1], "peak_gib", "peak memory [GiB]")):
        y = np.array([r[key] for r in main], float)
        ax.loglog(s, y, "o:")
        for r, xi, yi in zip(main, s, y, strict=True):
            ax.annotate(r["label"], (xi, yi), textcoords="offset points", xytext=(4, 4), fontsize=8)
        ax.set_title(label)
        ax.set_xlabel("states (T x X x Y x H)")
        ax.grid(True, which="both", alpha=0.3)
    ax = axes[2]
    step = [r["step"]["backups_per_s"] / 1e9 for r in main]
    ax.semilogx(s, step, "^-", label="one jitted improve_step")
    ax.semilogx(s, [r["backups_per_s"] / 1e9 for r in main], "o:", label="whole solve (passes)")
    for r, xi, yi in zip(main, s, step, strict=True):
        ax.annotate(r["label"], (xi, yi), textcoords="offset points", xytext=(4, 4), fontsize=8)
    ax.set_title("improvement throughput [G state-action backups/s]", fontsize=10)
    ax.set_xlabel("states (T x X x Y x H)")
    ax.set_ylim(bottom=0)
    ax.legend()
    ax.grid(True, which="both", alpha=0.3)
    fig.suptitle(f"gpi_jax grid sizes on {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _size(text: str) -> tuple[int, int]:
    nx, _, nth = text.partition("x")
    return int(nx), int(nth or nx)


def _configs(args) -> list[dict]:
    base = dict(nv=11, nw=21, extent=args.extent, sweep="backward", max_iter=50)
    cfgs = []
    for text in args.sizes:
        nx, nth = _size(text)
        cfgs.append(dict(base, nx=nx, nth=nth, label=f"{nx}x{nth}", do_step=True))
        cfgs += [dict(base, nx=nx, nth=nth, devices=d, label=f"{nx}x{nth} on {d} devices")
                 for d in args.devices if d != 1]
    if not args.no_seed:
        # The seed report's GPI grids: 13^3 cells with 11 x 21 controls, 26^3 with 22 x 42.
        cfgs += [dict(base, nx=13, nth=13, label="seed 13^3, 11x21"),
                 dict(base, nx=26, nth=26, nv=22, nw=42, label="seed 26^3, 22x42")]
    if not args.no_sweeps:
        cfgs += [dict(base, nx=11, nth=11, sweep="synchronous", max_iter=500, label="11 synchronous"),
                 dict(base, nx=41, nth=41, label="41 backward vi"),
                 dict(base, nx=41, nth=41, eval_sweeps=1, label="41 backward gpi m=1"),
                 dict(base, nx=41, nth=41, eval_sweeps=3, label="41 backward gpi m=3")]
    return cfgs


def _report(r: dict, rows: list[dict]) -> str:
    line = (f"{r['label']:>18}: states {r['states']:>11,}  build {r['build_s']:5.1f}s  compile "
            f"{r['compile_s']:4.1f}s  pass {r['median_pass_s']:6.2f}s x {r['passes']:>3}"
            f"  write {r['write_s']:4.1f}s"
            f"  total {r['total_s']:6.1f}s  peak {r['peak_gib']:5.2f} GiB  cpu/wall {r['cpu_over_wall']:.2f}"
            f"  {r['backups_per_s'] / 1e9:5.3f} G backups/s")
    if "step" in r:
        st = r["step"]
        line += (f"\n{'':>20}one jitted improve_step: {st['step_s'] * 1e3:8.2f} ms, "
                 f"{st['backups_per_s'] / 1e9:6.3f} G backups/s (heading batch {st['heading_batch']}"
                 f"{', quick compile' if st.get('quick_compile') else ''})")
    one = next((o for o in rows if o.get("do_step") and o["nx"] == r["nx"] and o["nth"] == r["nth"]), None)
    if r.get("devices", 1) != 1 and one is not None:
        line += (f"\n{'':>20}{r['devices']} devices / 1 device: pass time "
                 f"{r['median_pass_s'] / one['median_pass_s']:.2f}")
    return line


def _meta() -> dict:
    meta = dict(machine=platform.platform(), processor=platform.processor(), cpus=os.cpu_count(),
                python=sys.version.split()[0], time=time.strftime("%Y-%m-%d %H:%M:%S"))
    try:
        import jax

        meta["jax"] = jax.__version__
        meta["devices"] = [str(d) for d in jax.devices()]
    except Exception:  # noqa: BLE001 - metadata only
        pass
    return meta


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", nargs="*", default=DEFAULT_SIZES, help="NX (nth = NX) or NXxNTH")
    ap.add_argument("--no-seed", action="store_true", help="skip the seed report's two configurations")
    ap.add_argument("--no-sweeps", action="store_true", help="skip the backward-vs-synchronous comparison")
    ap.add_argument("--devices", type=int, nargs="*", default=[1],
                    help="also solve each size sharded over this many devices (forced CPU devices on a CPU)")
    ap.add_argument("--extent", type=float, default=1.0)
    ap.add_argument("--out", type=Path, default=HERE / "out")
    ap.add_argument("--replot", action="store_true", help="only redraw the PNG from an existing JSON")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    if args.replot:
        plot(json.loads((args.out / "grid_sizes.json").read_text())["rows"], args.out / "grid_sizes.png")
        return 0
    rows = []
    for cfg in _configs(args):
        print(f"running {cfg['label']} ...", file=sys.stderr, flush=True)
        rows.append(measure(cfg))
        print(_report(rows[-1], rows), flush=True)
    (args.out / "grid_sizes.json").write_text(json.dumps(dict(meta=_meta(), rows=rows), indent=1))
    plot(rows, args.out / "grid_sizes.png")
    print(f"wrote {args.out / 'grid_sizes.json'} and {args.out / 'grid_sizes.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
