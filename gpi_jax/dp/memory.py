"""Memory estimates, so that a grid too large for the machine is refused before allocating."""

from __future__ import annotations

import dataclasses
import math
import os
import resource

import numpy as np

from gpi_jax import problem as pb
from gpi_jax.dp.grid import Grid
from gpi_jax.dp.kernels import QUAD_NODES, kernel_width
from gpi_jax.problem import Problem

__all__ = ["MemoryEstimate", "RUNTIME_BYTES", "available_bytes", "device_memory_bytes", "estimate_memory",
           "estimate_solve_bytes", "padding_bound", "peak_rss_bytes", "require_bytes"]

RUNTIME_BYTES = 480 * 2**20  # the JAX/XLA runtime, compiled code, Python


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

    Computed from the shapes alone, nothing allocated: the padding is bounded by the largest step
    and noise spread (:func:`padding_bound`), and building the model's kernels (float64, every
    quadrature point) is counted, so that a grid too large is refused before anything is built.
    """
    q = QUAD_NODES if quad_nodes is None else quad_nodes
    f = 8 if dtype == "float64" else 4  # bytes per working float
    T, X, Y, H = grid.shape
    S = grid.n_states
    A = grid.n_controls
    (px, wx), (py, wy), (pt, wt) = padding_bound(problem, grid, q)
    xp, yp = X + 2 * px, Y + 2 * py
    # A motion other than the unicycle's (or a noise of the control) may couple the kernels: per pair.
    nv, nw = (A, A) if problem.motion not in ("unicycle", "dubins") or callable(problem.sigma) else (grid.nv, grid.nw)
    model = f * T * H * (nv * (wx + wy + 2) + nw * (wt + 1)) + f * T * X * Y + f * (X * Y * H + A)
    build = 8 * T * H * max(nv, nw) * q * (max(wx, wy, wt) + 4) + 8 * (X * Y * H + 2 * A) + 8 * 3 * T * H * A
    tables = S * (f + 4) * (2 if sweep == "synchronous" else 1)  # value + int32 policy index
    step = f * H * grid.nw * xp * yp * 3  # the continuation, its transposed copy, per-heading planes
    per_heading = f * A * X * Y * 3  # one heading's Q-values and reductions
    # gathered neighbours, indices, weights; the heading-filtered planes of every (source heading, w)
    evaluate = f * X * Y * H * 25 * 3 + f * xp * yp * H * grid.nw * 4 if eval_sweeps else 0
    host_copies = S * (f + 4) * 2  # the result as numpy arrays, and the stored dtypes written to HDF5
    per_device = tables + step + per_heading + evaluate + model
    return MemoryEstimate(host=int(host_copies + max(model, build) + RUNTIME_BYTES), per_device=int(per_device),
                          devices=int(devices), on_host=bool(on_host))


def padding_bound(problem: Problem, grid: Grid, quad_nodes: int) -> tuple[tuple[int, int], ...]:
    """``((Px, Wx), (Py, Wy), (Pt, Wt))``: upper bounds of the model's padding and kernel widths per axis.

    From the largest displacement (the fastest control plus the reference's largest step) and the
    quadrature's spread, in units of the node spacing (the narrowest heading gap on that axis);
    nothing of the grid's size is allocated.
    """
    k = np.arange(problem.ref_period)
    r0, r1 = (np.asarray(pb.reference(problem, kk), dtype=float) for kk in (k, k + 1))  # [3, T] each
    step = np.abs(r1 - r0)
    step[2] = np.abs(pb.wrap_angle(r1[2] - r0[2]))
    v, w = grid.control_axes(problem)
    th = np.linspace(-math.pi, math.pi, 64, endpoint=False)
    moves = problem.motion_model(th[:, None, None], v[None, :, None], w[None, None, :], problem.dt, np)
    reach = tuple(float(np.max(np.abs(d))) + st.max() for d, st in zip(moves, step, strict=True))
    hx, hy, _ = grid.spacing
    h_th = 2 * math.pi / grid.nth * (1 - grid.theta_concentration) if grid.theta_nodes is None \
        else float(np.min(np.diff(np.append(grid.theta_nodes, grid.theta_nodes[0] + 2 * math.pi))))
    out = []
    for r, s, h in zip(reach, problem.sigma_bound, (hx, hy, h_th), strict=True):
        width = kernel_width(s / h, quad_nodes)
        out.append((int(math.ceil(r / h)) + width + 1, width))
    return tuple(out)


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


def require_bytes(need: int, what: str, detail: str = "", advice: str = "", available: int | None = None) -> None:
    """Refuses ``need`` bytes the memory cannot hold, before anything is allocated (numpy and XLA fail
    only after taking what they could).

    Args:
        what: the message's subject and verb (``"a horizon of 9 stages over 4 states needs"``).
        detail: what the bytes are, after the size; advice: what to do instead, after the figures.
        available: the memory to fit [bytes] (default :func:`available_bytes`).

    Raises:
        ValueError: ``"{what} X GiB{detail}, more than the Y GiB available{advice}"``.
    """
    avail = available_bytes() if available is None else available
    if need > avail:
        raise ValueError(f"{what} {need / 2**30:.3g} GiB{detail}, more than the {avail / 2**30:.3g} GiB "
                         f"available{advice}")


def peak_rss_bytes() -> int:
    """Peak resident memory of this process so far [bytes].

    Linux's ``VmHWM`` (of this program's own address space) where available: ``ru_maxrss`` also
    counts the parent's memory at fork time, so a CLI started from a large process (a test runner)
    would report the parent's size.
    """
    peak = _proc_bytes("/proc/self/status", "VmHWM")
    return peak if peak is not None else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024  # KiB on Linux
