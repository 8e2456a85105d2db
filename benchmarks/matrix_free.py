"""Matrix-free throughput of ``solve_mdp``: state-action backups per second at about 10^6 states.

    python benchmarks/matrix_free.py --out docs/data/matrix_free.json

The pendulum of ``benchmarks/pendulum.py`` on an ``n x n`` grid (default 1000 x 1000 = 10^6 states),
11 torques, 3-point Gauss-Hermite quadrature on the noisy velocity axis (12 successor entries per
pair), ``--iterations`` value-iteration sweeps on the matrix-free path, its state chunks split over
``--devices`` CPU devices; throughput is
``iterations x states x controls / solve seconds`` (compilation apart). Peak RSS is the process's,
against :func:`gpi_jax.dp.solve_mdp.peak_bytes`. ``--no-gather`` is a ceiling, not a solve: every
gather of the value is replaced by its index, leaving the arithmetic of the backups alone.
"""

from __future__ import annotations

import argparse
import resource
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from report import write_report  # noqa: E402


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=1000)
    ap.add_argument("--iterations", type=int, default=3)
    ap.add_argument("--chunk", type=int, default=16384)
    ap.add_argument("--devices", type=int, default=1, help="CPU devices the state chunks are split over")
    ap.add_argument("--no-gather", action="store_true", help="the arithmetic alone: a ceiling, not a solve")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args(argv)
    import jax

    jax.config.update("jax_num_cpu_devices", args.devices)  # before JAX starts its backend
    from pendulum import pendulum

    from gpi_jax import SolverSettings, solve_mdp
    from gpi_jax.dp.solve_mdp import peak_bytes

    if args.no_gather:
        from gpi_jax.dp.backups import grid as core

        core.expected = lambda pairs, c: sum(p * idx.astype(c.dtype) for idx, p in pairs)
    mdp = pendulum(n=args.n)
    t0 = time.perf_counter()
    res = solve_mdp(mdp, SolverSettings(tol=1e-12, max_iter=args.iterations, eval_sweeps=0, devices=args.devices),
                    path="matrix-free", chunk=args.chunk)
    wall = time.perf_counter() - t0
    backups = res.iterations * mdp.n_states * mdp.n_controls
    out = dict(states=mdp.n_states, controls=mdp.n_controls, successors_per_pair=mdp.n_successors,
               iterations=res.iterations, chunk=args.chunk, devices=args.devices, no_gather=args.no_gather,
               compile_s=res.compile_seconds,
               solve_s=res.solve_seconds,
               wall_s=wall, backups_per_s=backups / res.solve_seconds,
               peak_rss_gib=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20,
               estimate_gib=peak_bytes(mdp, "matrix-free", chunk=args.chunk) / 2**30)
    write_report(out, args.out)


if __name__ == "__main__":
    main()
