"""CEC solver benchmark on the course loop (noise on, seed 10).

For ipopt cold (no warm start), ipopt warm, fatrop and sqpmethod+qrqp at horizons
N = 5, 10, 20: per-call controller time (median, p95, p99, max; the wall time
``run_course`` measures around each call), solve time, iterations, fallbacks,
and closed-loop C, PA and collisions. Writes ``benchmarks/out/cec_solvers.json``
and ``.png``, prints a table.

    python benchmarks/cec_solvers.py                 # solver x horizon sweep
    python benchmarks/cec_solvers.py --horizons 10   # one horizon
    python benchmarks/cec_solvers.py --table1        # the seed report's Table 1 rows beside ours
    python benchmarks/cec_solvers.py --seeds 20      # collisions / C of the default CEC on seeds 0..19

Timings depend on the machine and on its load (this is a 2-core CPU shared with
other work): rerun the sweep on an idle machine before quoting absolute numbers.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

from cec import CECController  # noqa: E402
from gpi_jax.control.simulate import run_course  # noqa: E402
from gpi_jax.problem import Problem  # noqa: E402

CONFIGS = {
    "ipopt-cold": dict(solver="ipopt", warm_start=False),
    "ipopt-warm": dict(solver="ipopt", warm_start=True),
    "fatrop": dict(solver="fatrop", warm_start=True),
    "sqpmethod-qrqp": dict(solver="sqpmethod", warm_start=True),
}

# Seed report, Table 1: (Q, R, q, gamma) -> (total time [s], ms per iteration, error (= PA)).
TABLE1 = [
    ((1, 1, 1, 0.5), (23.9, 97.57, 455.82)),
    ((1, 1, 1, 0.9), (16.07, 66.97, 155.56)),
    ((5, 1, 1, 0.9), (16.54, 68.93, 273.0)),
    ((1, 5, 1, 0.9), (19.3, 80.41, 275.5)),
    ((1, 1, 5, 0.9), (15.5, 64.66, 328.6)),
    ((15, 15, 40, 0.9), (12.27, 47.44, 109.3)),
    ((10, 15, 10, 0.9), (13.3, 49.5, 120.2)),
]


def _pct(a: np.ndarray, p: float) -> float:
    return float(np.percentile(a, p)) if a.size else float("nan")


def measure(problem: Problem, *, steps: int = 240, seed: int = 10, **kw) -> dict:
    """One closed-loop run; returns timing and score metrics (times in ms)."""
    t0 = time.perf_counter()
    ctrl = CECController(problem, **kw)
    build_s = time.perf_counter() - t0
    roll = run_course(problem, ctrl, steps=steps, seed=seed, noise=True)
    call = roll.step_seconds * 1e3
    solve = np.array([r["solve_s"] for r in ctrl.log]) * 1e3
    iters = np.array([r["iter"] for r in ctrl.log])
    fb = [r["fallback"] for r in ctrl.log]
    return {
        "build_s": build_s,
        "call_ms_median": float(np.median(call)), "call_ms_p95": _pct(call, 95), "call_ms_p99": _pct(call, 99),
        "call_ms_max": float(call.max()), "call_ms_mean": float(call.mean()), "total_s": float(call.sum() / 1e3),
        "solve_ms_median": float(np.median(solve)), "solve_ms_p95": _pct(solve, 95), "solve_ms_max": float(solve.max()),
        "iter_mean": float(iters.mean()), "iter_median": float(np.median(iters)), "iter_max": int(iters.max()),
        "fallbacks": int(ctrl.n_fallbacks), "fallback_kinds": {k: fb.count(k) for k in set(fb) if k is not None},
        "C": roll.C, "PA": roll.PA, "collisions": roll.collisions,
        "call_ms": call.tolist(),
    }


def sweep(horizons: list[int], steps: int) -> list[dict]:
    problem = Problem()
    rows = []
    for N in horizons:
        for name, kw in CONFIGS.items():
            m = measure(problem, steps=steps, horizon=N, **kw)
            m.update(config=name, horizon=N)
            rows.append(m)
            print(f"{name:15s} N={N:2d}  call ms median {m['call_ms_median']:6.2f}  p95 {m['call_ms_p95']:6.2f}  "
                  f"p99 {m['call_ms_p99']:6.2f}  max {m['call_ms_max']:7.2f}  iter {m['iter_mean']:5.1f}  "
                  f"fallbacks {m['fallbacks']:3d}  C {m['C']:6.1f}  PA {m['PA']:6.1f}  coll {m['collisions']}",
                  flush=True)
    return rows


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    horizons = sorted({r["horizon"] for r in rows})
    names = list(CONFIGS)
    fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(12, 4.5))
    width = 0.8 / len(names)
    for j, name in enumerate(names):
        data = [next(r for r in rows if r["config"] == name and r["horizon"] == N) for N in horizons]
        pos = np.arange(len(horizons)) + (j - (len(names) - 1) / 2) * width
        ax0.boxplot([d["call_ms"] for d in data], positions=pos, widths=width * 0.9, whis=(5, 95),
                    showfliers=False, patch_artist=True, boxprops=dict(facecolor=f"C{j}", alpha=0.6),
                    medianprops=dict(color="k"))
        ax0.plot([], [], color=f"C{j}", lw=6, alpha=0.6, label=name)
        ax1.bar(pos, [d["C"] for d in data], width * 0.9, color=f"C{j}", alpha=0.8, label=name)
        for x, d in zip(pos, data, strict=True):
            if d["collisions"]:
                ax1.text(x, d["C"], f"{d['collisions']}x", ha="center", va="bottom", fontsize=7, color="r")
    for ax in (ax0, ax1):
        ax.set_xticks(np.arange(len(horizons)), [f"N={N}" for N in horizons])
    ax0.set_yscale("log")
    ax0.set_ylabel("controller call [ms] (box 25-75%, whiskers 5-95%)")
    ax0.axhline(1.0, color="gray", ls=":", lw=1)
    ax0.legend(fontsize=8)
    ax1.set_ylabel("closed-loop C (course, noise on, seed 10)")
    ax1.axhline(50.0, color="gray", ls=":", lw=1)
    ax1.legend(fontsize=8)
    fig.suptitle("CEC solvers on the course loop")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def table1(solver: str, steps: int) -> list[dict]:
    """The seed report's Table 1 weight sets, run with our CEC (N = 10), printed beside the report's."""
    rows = []
    print(f"Seed report Table 1 vs ours (solver {solver}, N=10, noise on, seed 10; report 'error' = our PA)")
    print(f"{'Q':>4} {'R':>4} {'q':>4} {'gam':>4} | {'rep s':>6} {'rep ms':>7} {'rep err':>8} | "
          f"{'our s':>6} {'our ms':>7} {'our PA':>8} {'C':>7} {'coll':>4} {'fb':>3}")
    for (Q, R, q, g), (rs, rms, rerr) in TABLE1:
        # The report's weights are those of the quadratic cost (the Problem's, not the controller's).
        problem = Problem(cost="quadratic", Q=float(Q), R=float(R), q=float(q), gamma=g)
        m = measure(problem, steps=steps, solver=solver, horizon=10)
        print(f"{Q:>4} {R:>4} {q:>4} {g:>4} | {rs:6.2f} {rms:7.2f} {rerr:8.2f} | {m['total_s']:6.2f} "
              f"{m['call_ms_mean']:7.2f} {m['PA']:8.2f} {m['C']:7.1f} {m['collisions']:4d} {m['fallbacks']:3d}",
              flush=True)
        m.pop("call_ms")
        m.update(Q=Q, R=R, q=q, gamma=g, solver=solver, report=dict(total_s=rs, ms_per_iter=rms, error=rerr))
        rows.append(m)
    return rows


def seeds_check(n: int, steps: int) -> dict:
    problem = Problem()
    ctrl = CECController(problem)
    out = []
    for seed in range(n):
        ctrl.reset()
        roll = run_course(problem, ctrl, steps=steps, seed=seed)
        out.append(dict(seed=seed, C=roll.C, PA=roll.PA, collisions=roll.collisions))
        print(f"seed {seed:3d}  C {roll.C:6.1f}  PA {roll.PA:6.1f}  collisions {roll.collisions}", flush=True)
    C = np.array([o["C"] for o in out])
    summary = dict(runs=out, C_mean=float(C.mean()), C_max=float(C.max()),
                   collision_steps=int(sum(o["collisions"] for o in out)), fallbacks=ctrl.n_fallbacks)
    print(f"{n} seeds: C mean {C.mean():.1f} max {C.max():.1f}; collision steps {summary['collision_steps']}; "
          f"fallbacks {ctrl.n_fallbacks}")
    return summary


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--horizons", type=int, nargs="+", default=[5, 10, 20])
    ap.add_argument("--steps", type=int, default=240)
    ap.add_argument("--table1", action="store_true", help="reproduce the seed report's Table 1 rows")
    ap.add_argument("--table1-solver", default="ipopt")
    ap.add_argument("--seeds", type=int, default=0, help="also check the default CEC on seeds 0..n-1")
    ap.add_argument("--out", type=Path, default=HERE / "out")
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    meta = dict(platform=platform.platform(), python=sys.version.split()[0], cpus=os.cpu_count(),
                load_avg=os.getloadavg() if hasattr(os, "getloadavg") else None)
    if args.table1:
        rows = table1(args.table1_solver, args.steps)
        (args.out / "cec_table1.json").write_text(json.dumps(dict(meta=meta, rows=rows), indent=1))
        print(f"wrote {args.out / 'cec_table1.json'}")
    if args.seeds:
        summary = seeds_check(args.seeds, args.steps)
        (args.out / "cec_seeds.json").write_text(json.dumps(dict(meta=meta, **summary), indent=1))
        print(f"wrote {args.out / 'cec_seeds.json'}")
    if args.table1 or args.seeds:
        return
    rows = sweep(args.horizons, args.steps)
    plot(rows, args.out / "cec_solvers.png")
    (args.out / "cec_solvers.json").write_text(json.dumps(dict(meta=meta, rows=rows), indent=1))
    print(f"wrote {args.out / 'cec_solvers.json'} and {args.out / 'cec_solvers.png'}")


if __name__ == "__main__":
    main()
