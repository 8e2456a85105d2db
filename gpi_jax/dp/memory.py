"""Memory estimates, so that a grid too large for the machine is refused before allocating."""

from __future__ import annotations

import dataclasses
import os
import resource

from gpi_jax.dp.grid import Grid
from gpi_jax.problem import Problem

__all__ = ["MemoryEstimate", "available_bytes", "device_memory_bytes", "estimate_memory", "estimate_solve_bytes",
           "peak_rss_bytes"]

_RUNTIME_BYTES = 480 * 2**20  # the JAX/XLA runtime, compiled code, Python


@dataclasses.dataclass(frozen=True)
class MemoryEstimate:
    """Upper estimate of a solve's peak memory.

    Attributes:
        host: bytes in host memory outside the devices (model build, result copies, HDF5 write,
            the runtime).
        per_device: bytes on each device: the value and policy tables (replicated: sharding splits
            the work over headings, not the tables), the model, one step's workspace.
        devices: device count the solve is split over.
        on_host: whether the devices live in host memory (CPU devices), so that the total host
            memory is ``host + devices * per_device``.
    """

    host: int
    per_device: int
    devices: int
    on_host: bool

    @property
    def total_host(self) -> int:
        return self.host + (self.devices * self.per_device if self.on_host else 0)


def estimate_memory(problem: Problem, grid: Grid, *, eval_sweeps: int = 0, sweep: str = "backward",
                    dtype: str = "float32", devices: int = 1, on_host: bool = True,
                    quad_nodes: int | None = None) -> MemoryEstimate:
    """Upper estimate of the memory of building, solving and saving a table, split by where it lives.

    The padded planes' size is the model's own padding (:func:`gpi_jax.dp.transitions.padding` with
    ``quad_nodes``, default :data:`gpi_jax.dp.transitions.QUAD_NODES`), computed without building the model.
    """
    from gpi_jax.dp.transitions import QUAD_NODES, padding

    f = 8 if dtype == "float64" else 4  # bytes per working float
    T, X, Y, H = grid.shape
    S = grid.n_states
    A = grid.n_controls
    px, py, pt = padding(problem, grid, quad_nodes=QUAD_NODES if quad_nodes is None else quad_nodes)
    xp, yp = X + 2 * px, Y + 2 * py
    model = f * T * H * grid.nv * 16 + f * T * H * grid.nw * 8 + f * T * X * Y
    tables = S * (f + 4) * (2 if sweep == "synchronous" else 1)  # value + int32 policy index
    step = f * H * grid.nw * xp * yp * 3  # the continuation, its transposed copy, per-heading planes
    per_heading = f * A * X * Y * 3  # one heading's Q-values and reductions
    # gathered neighbours, indices, weights; the heading-filtered planes of every (source heading, w)
    evaluate = f * X * Y * H * 25 * 3 + f * xp * yp * H * grid.nw * 4 if eval_sweeps else 0
    host_copies = S * (f + 4) * 2  # the result as numpy arrays, and the stored dtypes written to HDF5
    per_device = tables + step + per_heading + evaluate + model
    return MemoryEstimate(host=int(host_copies + model + _RUNTIME_BYTES), per_device=int(per_device),
                          devices=int(devices), on_host=bool(on_host))


def estimate_solve_bytes(problem: Problem, grid: Grid, *, eval_sweeps: int = 0, sweep: str = "backward",
                         dtype: str = "float32", devices: int = 1) -> int:
    """Upper estimate of the host memory of a solve on ``devices`` CPU devices [bytes]."""
    return estimate_memory(problem, grid, eval_sweeps=eval_sweeps, sweep=sweep, dtype=dtype,
                           devices=devices).total_host


def device_memory_bytes(device) -> int | None:
    """Memory the device reports (``bytes_limit``), or ``None`` (CPU devices report none)."""
    try:
        stats = device.memory_stats()
    except Exception:  # noqa: BLE001 - backends without the query
        return None
    return int(stats["bytes_limit"]) if stats and "bytes_limit" in stats else None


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
