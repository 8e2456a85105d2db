"""Memory estimates, so that a grid too large for the machine is refused before allocating."""

from __future__ import annotations

import os
import resource

from gpi_jax.grid import Grid
from gpi_jax.problem import Problem

__all__ = ["estimate_solve_bytes", "available_bytes", "peak_rss_bytes"]

_RUNTIME_BYTES = 400 * 2**20  # JAX/XLA runtime, compiled code, Python


def estimate_solve_bytes(problem: Problem, grid: Grid, *, eval_sweeps: int = 0, sweep: str = "backward",
                         dtype: str = "float32") -> int:
    """Rough upper estimate of the peak memory of building, solving and saving a table [bytes]."""
    f = 8 if dtype == "float64" else 4  # bytes per working float
    T, X, Y, H = grid.shape
    S = grid.n_states
    A = grid.n_controls
    hx, hy, _ = grid.spacing
    # Padding reaches the largest displacement plus the kernel support.
    step_m = problem.dt * max(abs(b) for b in problem.v_bounds) + 0.8
    xp, yp = (n + 2 * ((step_m + 6 * sig) / h + 4)
              for n, sig, h in ((X, problem.sigma[0], hx), (Y, problem.sigma[1], hy)))
    tables = S * (f + 4) * (2 if sweep == "synchronous" else 1)  # value + policy index on the device
    step = f * H * grid.nw * xp * yp * 3  # eth-filtered continuation and its transposed copy
    per_heading = f * A * X * Y * 3  # one heading's Q-values and reductions
    # gathered neighbours, indices, weights; the heading-filtered planes of every (source heading, w)
    evaluate = f * X * Y * H * 25 * 3 + f * xp * yp * H * grid.nw * 4 if eval_sweeps else 0
    host = S * (4 + 8 + 4) + S * (f + 4)  # numpy copies written to HDF5 (value, policy, index) + result copies
    model = f * T * H * grid.nv * 16 + f * T * H * grid.nw * 8 + f * T * X * Y
    return int(tables + step + per_heading + evaluate + host + model + _RUNTIME_BYTES)


def _proc_bytes(path: str, key: str) -> int | None:
    """The ``key:`` line of a Linux ``/proc`` file (given in KiB) in bytes; None where there is none."""
    try:
        with open(path) as f:
            for line in f:
                if line.startswith(key + ":"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return None


def available_bytes() -> int:
    """Memory available to this process now (MemAvailable, else physical memory) [bytes]."""
    avail = _proc_bytes("/proc/meminfo", "MemAvailable")
    return avail if avail is not None else os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")


def peak_rss_bytes() -> int:
    """Peak resident memory of this process so far [bytes].

    Linux's ``VmHWM`` (of this program's own address space) where available: ``ru_maxrss`` also
    counts the parent's memory at fork time, so a CLI started from a large process (a test runner)
    would report the parent's size.
    """
    peak = _proc_bytes("/proc/self/status", "VmHWM")
    return peak if peak is not None else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024  # KiB on Linux
