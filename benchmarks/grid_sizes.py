"""Time and memory of the GPI solve against grid size (CPU).

Each configuration runs in a fresh process, so peak memory is its own. For each:
model-build, compile and per-pass times, passes, total wall time (build +
compile + passes + HDF5 write), peak memory, and state-action backups per second
(one backup = one state, one control, with its whole noise expectation).
Also compares backward (Gauss-Seidel over k) and synchronous sweeps by passes
needed, on a small grid.

    python benchmarks/grid_sizes.py                  # 11, 21, 31, 41, 61, 81 and the seed configurations
    python benchmarks/grid_sizes.py --sizes 11 21    # a subset
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent


def run_one(cfg: dict, queue) -> None:
    """Builds, solves and writes one configuration; puts a metrics dict on ``queue``."""
    t_all = time.perf_counter()
    from gpi_jax import Grid, Problem, SolverSettings, build_model, solve_model
    from gpi_jax.memory import peak_rss_bytes
    from gpi_jax.tables import save_table

    problem = Problem()
    grid = Grid.for_problem(problem, nx=cfg["nx"], ny=cfg["nx"], nth=cfg["nx"], nv=cfg["nv"], nw=cfg["nw"],
                            extent=cfg["extent"])
    t0 = time.perf_counter()
    model = build_model(problem, grid)
    build_s = time.perf_counter() - t0
    settings = SolverSettings(sweep=cfg["sweep"], max_iter=cfg["max_iter"], eval_sweeps=cfg.get("eval_sweeps", 0))
    res = solve_model(model, settings, progress=False)
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        save_table(Path(tmp) / "t.h5", problem, grid, res)
    write_s = time.perf_counter() - t0
    per_pass = sorted(res.pass_seconds)[len(res.pass_seconds) // 2]
    queue.put(dict(
        cfg, states=grid.n_states, controls=grid.n_controls, build_s=build_s, compile_s=res.compile_seconds,
        pass_s=list(res.pass_seconds), median_pass_s=per_pass, passes=res.passes, converged=res.converged,
        residual=res.residual, residual_history=list(res.residual_history), write_s=write_s,
        total_s=time.perf_counter() - t_all, peak_gib=peak_rss_bytes() / 2**30,
        backups_per_s=grid.n_states * grid.n_controls / per_pass,
    ))


def measure(cfg: dict) -> dict:
    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    proc = ctx.Process(target=run_one, args=(cfg, queue))
    proc.start()
    out = queue.get()
    proc.join()
    return out


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    main = [r for r in rows if r["label"] == f"nx={r['nx']}"]
    s = np.array([r["states"] for r in main], float)
    fig, axes = plt.subplots(1, 3, figsize=(14, 4))
    for ax, key, label in ((axes[0], "total_s", "total wall time [s]"), (axes[1], "peak_gib", "peak memory [GiB]"),
                           (axes[2], "backups_per_s", "state-action backups / s")):
        y = np.array([r[key] for r in main], float)
        ax.loglog(s, y, "o-")
        for r, xi, yi in zip(main, s, y, strict=True):
            ax.annotate(r["label"], (xi, yi), textcoords="offset points", xytext=(4, 4), fontsize=8)
        if len(s) >= 2 and key != "backups_per_s":
            big = s >= 1e6 if (s >= 1e6).sum() >= 2 else np.ones_like(s, bool)
            slope = np.polyfit(np.log(s[big]), np.log(y[big]), 1)[0]
            ax.set_title(f"{label}\nscaling exponent {slope:.2f} (states >= 1e6)" if big.sum() < len(s)
                         else f"{label}\nscaling exponent {slope:.2f}")
        else:
            ax.set_title(label)
        ax.set_xlabel("states (T x X x Y x H)")
        ax.grid(True, which="both", alpha=0.3)
    fig.suptitle(f"gpi_jax grid sizes on {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", type=int, nargs="*", default=[11, 21, 31, 41, 61, 81])
    ap.add_argument("--no-seed", action="store_true", help="skip the seed report's two configurations")
    ap.add_argument("--no-sweeps", action="store_true", help="skip the backward-vs-synchronous comparison")
    ap.add_argument("--extent", type=float, default=1.5)
    ap.add_argument("--out", type=Path, default=HERE / "out")
    ap.add_argument("--replot", action="store_true", help="only redraw the PNG from an existing JSON")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    if args.replot:
        plot(json.loads((args.out / "grid_sizes.json").read_text())["rows"], args.out / "grid_sizes.png")
        return 0
    base = dict(nv=11, nw=21, extent=args.extent, sweep="backward", max_iter=50)
    cfgs = [dict(base, nx=n, label=f"nx={n}") for n in args.sizes]
    if not args.no_seed:
        # The seed report's GPI grids: 13^3 cells with 11 x 21 controls, 26^3 with 22 x 42, over the whole map.
        cfgs += [dict(base, nx=13, label="seed 13^3, 11x21"), dict(base, nx=26, nv=22, nw=42, label="seed 26^3, 22x42")]
    if not args.no_sweeps:
        cfgs += [dict(base, nx=11, sweep="synchronous", max_iter=500, label="nx=11 synchronous"),
                 dict(base, nx=11, sweep="backward", label="nx=11 backward"),
                 dict(base, nx=11, sweep="backward", eval_sweeps=2, label="nx=11 backward gpi m=2")]
    rows = []
    for cfg in cfgs:
        print(f"running {cfg['label']} ...", file=sys.stderr, flush=True)
        r = measure(cfg)
        rows.append(r)
        print(f"{r['label']:>22}: states {r['states']:>11,}  build {r['build_s']:5.1f}s  compile {r['compile_s']:4.1f}s"
              f"  pass {r['median_pass_s']:6.2f}s x {r['passes']:>3}  write {r['write_s']:4.1f}s"
              f"  total {r['total_s']:6.1f}s  peak {r['peak_gib']:5.2f} GiB"
              f"  {r['backups_per_s'] / 1e9:5.3f} G backups/s"
              f"  residual {r['residual']:.2g}", flush=True)
    meta = dict(machine=platform.platform(), processor=platform.processor(), cpus=os.cpu_count(),
                python=sys.version.split()[0], time=time.strftime("%Y-%m-%d %H:%M:%S"))
    try:
        import jax

        meta["jax"] = jax.__version__
        meta["devices"] = [str(d) for d in jax.devices()]
    except Exception:  # noqa: BLE001 - metadata only
        pass
    (args.out / "grid_sizes.json").write_text(json.dumps(dict(meta=meta, rows=rows), indent=1))
    plot(rows, args.out / "grid_sizes.png")
    print(f"wrote {args.out / 'grid_sizes.json'} and {args.out / 'grid_sizes.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
