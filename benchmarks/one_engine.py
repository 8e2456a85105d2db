"""The one engine against the code before it, taking turns, and backward passes on a time-periodic grid MDP.

Three measurements, each printed and kept (``--out``):

1. **The solve command** (``python -m gpi_jax.solve GRID --no-progress``) in fresh processes, this
   checkout and ``--old`` (a worktree of the earlier commit) taking turns, each with its own warm
   compile cache: process wall time and the command's own "passes" time.
2. **The pendulum** of ``pendulum.py`` (101 x 101, stored path, tol 1e-4), warm (the second and later
   solves of the same MDP object in one process), by method, in a fresh process of each checkout
   taking turns; and the largest difference of the two values relative to max |V|.
3. **A time-periodic grid MDP** (the pendulum with a disturbance torque of period ``--period`` steps):
   backward against synchronous sweeps, value iteration and modified policy iteration, at the same tol.

    git worktree add /tmp/old 5135dea
    python benchmarks/one_engine.py --old /tmp/old --out docs/data/one_engine.json
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from report import write_report  # noqa: E402

HERE = Path(__file__).resolve().parents[1]
GRIDS = ("--nx 41", "--nx 41 --nth 161", "--nx 81 --nth 161")
_PASSES = re.compile(r"passes ([0-9.]+) s")
_METHODS = {"value_iteration": dict(eval_sweeps=0), "modified_policy_iteration": dict(eval_sweeps=20),
            "policy_iteration": dict(eval_sweeps=0, policy_iteration=True)}


def _env(root: Path, cache: str) -> dict:
    return dict(os.environ, PYTHONPATH=str(root), XDG_CACHE_HOME=cache)


def _cli(root: Path, grid: str, cache: str, table: str) -> dict:
    t0 = time.perf_counter()
    out = subprocess.run([sys.executable, "-m", "gpi_jax.solve", *grid.split(), "--no-progress", "--out", table],
                         capture_output=True, text=True, env=_env(root, cache), cwd=root, check=True).stdout
    m = _PASSES.search(out)
    return dict(wall_s=round(time.perf_counter() - t0, 3), passes_s=float(m.group(1)) if m else None)


def _pendulum_worker(out: str) -> None:
    """Warm solves of the pendulum by method in this process (``--pendulum-worker``); prints a row."""
    import numpy as np
    from pendulum import pendulum

    from gpi_jax import SolverSettings, solve_mdp

    mdp, row, values = pendulum(101), {}, {}
    for name, kw in _METHODS.items():
        pi = kw.pop("policy_iteration", False) if "policy_iteration" in kw else False
        try:
            settings, extra = SolverSettings(tol=1e-4, max_iter=10_000, policy_iteration=pi, **kw), {}
        except TypeError:  # the earlier code took policy iteration as a keyword of solve_mdp
            settings, extra = SolverSettings(tol=1e-4, max_iter=10_000, **kw), dict(policy_iteration=pi)
        res = solve_mdp(mdp, settings, path="stored", **extra)
        times = []
        for _ in range(3):
            t = time.perf_counter()
            res = solve_mdp(mdp, settings, path="stored", **extra)
            times.append(time.perf_counter() - t)
        row[name] = dict(warm_s=min(times), iterations=res.iterations, residual=res.residual)
        values[name] = res.value
    np.savez(out, **values)
    print(json.dumps(row))


def _pendulum(root: Path, out: str) -> dict:
    run = subprocess.run([sys.executable, __file__, "--pendulum-worker", out], capture_output=True, text=True,
                         env=_env(root, tempfile.mkdtemp()), cwd=root, check=True)
    return json.loads(run.stdout.splitlines()[-1])


def _periodic(period: int) -> list[dict]:
    """Backward against synchronous on the pendulum driven by a periodic torque (this checkout)."""
    import numpy as np
    from pendulum import DT, W_MAX, G, pendulum

    from gpi_jax import GridMDP, SolverSettings, solve_mdp

    base = pendulum(101)

    def step(k, x, u, xp):
        torque = 1.5 * np.sin(2 * np.pi * k / period)
        w = xp.clip(x[..., 1] + DT * (G * xp.sin(x[..., 0]) + u[..., 0] + torque), -W_MAX, W_MAX)
        return xp.stack([x[..., 0] + DT * w, w], -1)

    mdp = GridMDP(step=step, cost=base.cost, axes=base.axes, controls=base.controls, sigma=base.sigma,
                  gamma=base.gamma, periodic=base.periodic, steps=period)
    rows = []
    for method, sweeps in (("value_iteration", 0), ("modified_policy_iteration", 20)):
        for sweep in ("backward", "synchronous"):
            settings = SolverSettings(tol=1e-3, max_iter=10_000, eval_sweeps=sweeps, sweep=sweep)
            solve_mdp(mdp, settings, path="stored")  # compile and build once
            res = solve_mdp(mdp, settings, path="stored")
            rows.append(dict(method=method, sweep=sweep, iterations=res.iterations, solve_s=res.solve_seconds,
                             residual=res.residual, error_bound=res.error_bound, converged=res.converged))
        b, s = rows[-2], rows[-1]
        b["speedup_over_synchronous"] = s["solve_s"] / b["solve_s"]
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--old", type=Path, help="a checkout of the earlier code (parts 1 and 2 need it)")
    ap.add_argument("--rounds", type=int, default=2, help="fresh processes per checkout and grid")
    ap.add_argument("--grids", nargs="*", default=list(GRIDS))
    ap.add_argument("--period", type=int, default=20)
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--pendulum-worker", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.pendulum_worker:
        return _pendulum_worker(args.pendulum_worker)
    report: dict = {"periodic": _periodic(args.period)}
    if args.old is not None:
        import numpy as np

        roots = {"new": HERE, "old": args.old.resolve()}
        caches = {k: tempfile.mkdtemp() for k in roots}
        folder = tempfile.mkdtemp()
        cli = {}
        for g, grid in enumerate(args.grids):
            runs = {k: [] for k in roots}
            for k in roots:  # a first run of each fills its compile cache
                _cli(roots[k], grid, caches[k], f"{folder}/{k}{g}.h5")
            for _ in range(args.rounds):
                for k in roots:
                    runs[k].append(_cli(roots[k], grid, caches[k], f"{folder}/{k}{g}.h5"))
            best = {k: min(r["wall_s"] for r in v) for k, v in runs.items()}
            cli[grid] = dict(runs=runs, wall_ratio_new_over_old=best["new"] / best["old"])
        report["cli"] = cli
        pend = {k: _pendulum(roots[k], f"{folder}/{k}_pendulum.npz") for k in roots}
        a, b = np.load(f"{folder}/old_pendulum.npz"), np.load(f"{folder}/new_pendulum.npz")
        report["pendulum"] = dict(runs=pend, ratio_new_over_old={m: pend["new"][m]["warm_s"] / pend["old"][m]["warm_s"]
                                                                 for m in _METHODS},
                                  value_diff_rel={m: float(np.abs(a[m] - b[m]).max() / np.abs(a[m]).max())
                                                  for m in _METHODS})
    write_report(report, args.out)


if __name__ == "__main__":
    main()
