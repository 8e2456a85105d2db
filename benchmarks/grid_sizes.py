"""Time and memory of the GPI solve against grid size (CPU), and the improvement kernels raced.

Each configuration runs in a fresh process, so peak memory is its own. For each:
model-build, compile and per-pass times, passes, total wall time (build +
compile + passes + HDF5 write), peak memory, CPU time over wall time during the
passes, and state-action backups per second (one backup = one state, one
control, with its whole noise expectation).

Kernel race (same process, same model, same value table): one improvement step
of every kernel in ``gpi_jax.bellman.KERNELS`` timed (median of several steps),
given as backups/s and as the ratio to the windows kernel, and each step output
compared with the windows kernel's (largest difference in float32 ulp, controls that
differ and whether each is a tie) and, on grids of at most 40 M backups per step, with
the same step summed in float64 (how far each kernel's rounding takes it). With
``--equal-up-to N`` the whole solve is also repeated with the windows kernel on grids of
at most N nodes per axis and the tables compared.

    python benchmarks/grid_sizes.py                         # the default sizes
    python benchmarks/grid_sizes.py --sizes 21 41 41x161    # NX or NXxNTH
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
DEFAULT_SIZES = ["11", "21", "31", "41", "61", "81", "21x81", "41x161", "81x161"]


def _ulp_diff(a, b) -> int:
    """Largest distance in float32 ulp between two float32 arrays of the same sign pattern."""
    import numpy as np

    ia, ib = (np.asarray(x, np.float32).view(np.int32).astype(np.int64) for x in (a, b))
    return int(np.abs(ia - ib).max())


def _ties(model, v_next, k, pa, pb, rel=3e-6) -> tuple[int, int]:
    """``(differing controls, of which ties)``: a tie when the two controls' Q differ by rounding only.

    ``rel``: a few float32 roundings of the sums of one backup, relative to the larger Q.
    """
    import jax.numpy as jnp
    import numpy as np

    from gpi_jax.bellman import q_values_step

    diff = np.argwhere(pa != pb)
    if len(diff) == 0:
        return 0, 0
    q = np.asarray(q_values_step(model, jnp.asarray(v_next), jnp.int32(k)))
    q = q.reshape(q.shape[:3] + (-1,))
    i, j, h = diff.T
    qa, qb = q[i, j, h, pa[i, j, h]], q[i, j, h, pb[i, j, h]]
    tie = np.abs(qa - qb) <= rel * np.maximum(np.abs(qa), np.abs(qb))
    return len(diff), int(tie.sum())


def _float64_step(model, cont, k: int):
    """``[X, Y, H]``: the step's value (state cost plus the least Q over controls) at step ``k``.

    Summed in float64 from ``cont [Hp, Xp, Yp]`` (the float32 continuation the kernels read) and
    the model's float32 weights, written here apart from the package's kernels: how far each
    float32 kernel is from the sums it rounds.
    """
    import numpy as np

    m = {f: np.asarray(getattr(model, f), np.float64) for f in ("kx", "ky", "kt", "control_cost")}
    sx, sy, st = (np.asarray(getattr(model, f))[k] for f in ("sx", "sy", "st"))
    kx, ky, kt = (m[f][k] for f in ("kx", "ky", "kt"))
    cont = np.asarray(cont, np.float64)
    X, Y, H = model.state_cost.shape
    (px, py, pt), (wx, wy, wt) = model.pad, model.widths
    best = np.full((X, Y, H), np.inf)
    for l in range(H):
        t = pt + l + st[l][:, None] + np.arange(wt)  # [W, Wt] destination headings of each w
        z = np.einsum("wcxy,wc->wxy", cont[t], kt[l])  # [W, Xp, Yp]
        for v in range(sx.shape[1]):
            x0, y0 = px + sx[l, v], py + sy[l, v]
            e = sum(kx[l, v, a] * z[:, x0 + a:x0 + a + X, :] for a in range(wx))
            e = sum(ky[l, v, b] * e[:, :, y0 + b:y0 + b + Y] for b in range(wy))  # [W, X, Y]
            best[:, :, l] = np.minimum(best[:, :, l], (m["control_cost"][v][:, None, None] + e).min(0))
    return np.asarray(model.state_cost, np.float64) + best


def _ulp_from(a, ref) -> float:
    """Largest distance of float32 ``a`` from float64 ``ref``, in float32 ulp at ``ref``."""
    import numpy as np

    return float((np.abs(np.asarray(a, np.float64) - ref) / np.spacing(np.abs(ref).astype(np.float32))).max())


def race(model, value, table, *, steps: int = 5, burst: int = 3) -> dict:
    """Times one improvement step of each kernel on ``value [X, Y, H]`` and compares each with the windows kernel.

    The kernels take turns, ``steps`` rounds of ``burst`` steps each (the host's speed drifts), and
    each's median step time is kept. The fused kernel is timed as the solver runs it: on the host,
    outside XLA, a burst as one chained block (:meth:`gpi_jax.fused.FusedStep.block`) on ``table
    [T, X, Y, H]`` (a writable copy of the solved table, overwritten).
    """
    import jax
    import jax.numpy as jnp
    import numpy as np

    from gpi_jax.bellman import KERNELS, improve_step

    T = model.occupancy.shape[0]
    X, Y, H = model.state_cost.shape
    n = X * Y * H * model.control_cost.size
    from gpi_jax.fused import FusedStep

    kernels = [k for k in KERNELS if k != "auto"]
    fns = {kern: jax.jit(lambda m, v, k, kern=kern: improve_step(m, v, k, kernel=kern))
           for kern in kernels if kern != "fused"}
    # The fused kernel as the solver runs it: on the host, outside XLA.
    host = FusedStep(model)
    host_value = np.asarray(value)
    fns["fused"] = lambda m, v, k: host(host_value, int(k))
    policy = np.full(table.shape, 0, np.int32)  # pages written now, not faulted in inside the timed bursts
    blocks = {"fused": lambda k_hi, n: host.block(table, policy, table, k_hi, n, chain=True, write=True)}
    for f in fns.values():
        jax.block_until_ready(f(model, value, jnp.int32(0)))
    blocks["fused"](T - 1, burst)
    times = {kern: [] for kern in kernels}
    for r in range(steps):
        ks = [jnp.int32((r * 37 + i) % T) for i in range(burst + 1)]
        for kern, f in fns.items():
            # A burst of steps back to back, as a solve runs them; the untimed first step lets the
            # other kernel's threads go idle (XLA's spin a while after a call) and wakes this one's.
            jax.block_until_ready(f(model, value, ks[0]))
            t = time.perf_counter()
            if kern in blocks:
                blocks[kern](int(ks[-1]), burst)
            else:
                for k in ks[1:]:
                    jax.block_until_ready(f(model, value, k))
            times[kern].append((time.perf_counter() - t) / burst)
    res = {kern: [np.asarray(a) for a in f(model, value, jnp.int32(1))] for kern, f in fns.items()}
    small = n <= 40_000_000
    # The float64 sums at small grids (a Python loop over headings and v): how far each kernel is from them.
    ref = _float64_step(model, host._continuation(host_value, 2 % T), 1) if small else None
    out = {}
    for kern in kernels:
        step = sorted(times[kern])[len(times[kern]) // 2]
        out[kern] = dict(step_s=step, backups_per_s=n / step)
    for kern in kernels:
        out[kern]["ratio_to_windows"] = out[kern]["step_s"] / out["windows"]["step_s"]
        (va, pa), (vb, pb) = res[kern], res["windows"]
        nd, nt = _ties(model, value, 1, pa, pb) if small else (-1, -1)
        out[kern].update(max_ulp=_ulp_diff(va, vb), policy_differs=nd, policy_ties=nt,
                         ulp_from_float64=_ulp_from(va, ref) if small else float("nan"))
    return out


def run_one(cfg: dict, queue) -> None:
    """Builds, solves and writes one configuration; puts a metrics dict on ``queue``."""
    t_all = time.perf_counter()
    import jax

    jax.config.update("jax_num_cpu_devices", cfg.get("devices", 1))  # before JAX starts its backend
    import jax.numpy as jnp
    import numpy as np

    from gpi_jax import Grid, Problem, SolverSettings, build_model, solve_model
    from gpi_jax.bellman import choose_kernel
    from gpi_jax.memory import peak_rss_bytes
    from gpi_jax.tables import save_table

    problem = Problem()
    grid = Grid.for_problem(problem, nx=cfg["nx"], ny=cfg["nx"], nth=cfg["nth"], nv=cfg["nv"], nw=cfg["nw"],
                            extent=cfg["extent"])
    t0 = time.perf_counter()
    model = build_model(problem, grid)
    build_s = time.perf_counter() - t0
    settings = SolverSettings(sweep=cfg["sweep"], max_iter=cfg["max_iter"], eval_sweeps=cfg.get("eval_sweeps", 0),
                              kernel=cfg.get("kernel", "auto"), devices=cfg.get("devices", 1))
    res = solve_model(model, settings, progress=False)
    passes_s = sum(res.pass_seconds)
    cpu_over_wall = res.pass_cpu_seconds / passes_s if passes_s > 0 else float("nan")
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        save_table(Path(tmp) / "t.h5", problem, grid, res)
    write_s = time.perf_counter() - t0
    per_pass = sorted(res.pass_seconds)[len(res.pass_seconds) // 2]
    row = dict(
        cfg, states=grid.n_states, controls=grid.n_controls, build_s=build_s, compile_s=res.compile_seconds,
        pass_s=list(res.pass_seconds), median_pass_s=per_pass, passes=res.passes, converged=res.converged,
        improvement_steps=res.improvement_steps, residual=res.residual, residual_history=list(res.residual_history),
        write_s=write_s, total_s=time.perf_counter() - t_all, peak_gib=peak_rss_bytes() / 2**30,
        cpu_over_wall=cpu_over_wall, kernel=res.kernel, auto_kernel=choose_kernel(model),
        device=str(jax.devices()[0].device_kind), n_devices=len(jax.devices()),
        backups_per_s=grid.n_states * grid.n_controls * res.improvement_steps / grid.nt / passes_s,
    )
    if cfg.get("do_race"):
        row["race"] = race(model, jnp.asarray(res.value[1 % grid.nt]), np.array(res.value))
    if cfg.get("do_equal"):
        ref = solve_model(model, SolverSettings(sweep=cfg["sweep"], max_iter=cfg["max_iter"], kernel="windows"),
                          progress=False)
        ks = np.unique(np.argwhere(ref.policy != res.policy)[:, 0])
        counts = [_ties(model, jnp.asarray(res.value[(k + 1) % grid.nt]), k, ref.policy[k], res.policy[k])
                  for k in ks]
        row["equal"] = dict(ref_kernel="windows", max_ulp=_ulp_diff(ref.value, res.value), passes_ref=ref.passes,
                            policy_differs=sum(c[0] for c in counts), policy_ties=sum(c[1] for c in counts),
                            max_abs=float(np.abs(ref.value - res.value).max()),
                            max_rel=float(np.abs(ref.value - res.value).max() / np.abs(res.value).max()))
    queue.put(row)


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

    main = sorted((r for r in rows if r.get("race")), key=lambda r: r["states"])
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
    for kern, style in (("fused", "^-"), ("windows", "o:"), ("box", "s:")):
        ax.semilogx(s, [r["race"][kern]["backups_per_s"] / 1e9 for r in main], style, label=f"{kern} kernel")
    for r, xi in zip(main, s, strict=True):
        ax.annotate(r["label"], (xi, r["race"]["fused"]["backups_per_s"] / 1e9), textcoords="offset points",
                    xytext=(4, 4), fontsize=8)
    ax.axhline(1.0, color="grey", lw=0.8, ls=":")
    ax.set_title("improvement step throughput [G state-action backups / s]")
    ax.set_xlabel("states (T x X x Y x H)")
    ax.set_ylim(bottom=0)
    ax.legend()
    ax.grid(True, which="both", alpha=0.3)
    fig.suptitle(f"gpi_jax grid sizes on {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def _size(text: str) -> tuple[int, int]:
    nx, _, nth = text.partition("x")
    return int(nx), int(nth or nx)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", nargs="*", default=DEFAULT_SIZES, help="NX (nth = NX) or NXxNTH")
    ap.add_argument("--no-seed", action="store_true", help="skip the seed report's two configurations")
    ap.add_argument("--no-sweeps", action="store_true", help="skip the backward-vs-synchronous comparison")
    ap.add_argument("--equal-up-to", type=int, default=41,
                    help="also solve with the box kernel and compare tables on grids up to this nx")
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
    base = dict(nv=11, nw=21, extent=args.extent, sweep="backward", max_iter=50)
    cfgs = []
    for text in args.sizes:
        nx, nth = _size(text)
        cfgs.append(dict(base, nx=nx, nth=nth, label=f"{nx}x{nth}", do_race=True,
                         do_equal=max(nx, nth) <= args.equal_up_to))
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
    rows = []
    for cfg in cfgs:
        print(f"running {cfg['label']} ...", file=sys.stderr, flush=True)
        r = measure(cfg)
        rows.append(r)
        line = (f"{r['label']:>18}: states {r['states']:>11,}  build {r['build_s']:5.1f}s  compile "
                f"{r['compile_s']:4.1f}s  pass {r['median_pass_s']:6.2f}s x {r['passes']:>3}"
                f"  write {r['write_s']:4.1f}s"
                f"  total {r['total_s']:6.1f}s  peak {r['peak_gib']:5.2f} GiB  cpu/wall {r['cpu_over_wall']:.2f}"
                f"  {r['backups_per_s'] / 1e9:5.3f} G backups/s ({r['kernel']})")
        if "race" in r:
            for kern, rc in r["race"].items():
                line += (f"\n{'':>20}race: {kern:>7} {rc['backups_per_s'] / 1e9:6.3f} G/s, windows / {kern} time "
                         f"{1 / rc['ratio_to_windows']:5.2f}; {rc['max_ulp']} ulp from windows, "
                         f"{rc.get('ulp_from_float64', float('nan')):.2f} from the float64 sums, "
                         f"{rc['policy_differs']} controls differ ({rc['policy_ties']} ties)")
        if "equal" in r:
            e = r["equal"]
            line += (f"\n{'':>20}full solve with the windows kernel: {e['passes_ref']} passes, tables {e['max_ulp']} "
                     f"ulp apart (max |dV| {e['max_abs']:.2g}, {e['max_rel']:.1e} of max |V|), {e['policy_differs']} "
                     f"controls differ ({e['policy_ties']} ties under the {r['kernel']} table's V)")
        one = next((o for o in rows if o.get("do_race") and o["nx"] == r["nx"] and o["nth"] == r["nth"]), None)
        if r.get("devices", 1) != 1 and one is not None:
            line += (f"\n{'':>20}{r['devices']} devices / 1 device: pass time "
                     f"{r['median_pass_s'] / one['median_pass_s']:.2f}")
        print(line, flush=True)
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
