"""A user's MDP with its entries built once and kept: what every later solve of it starts from.

:func:`prepare` checks the MDP's functions, chooses the path, builds the stored entries on the device
(compiled JAX, :func:`gpi_jax.dp.grid_mdp.stored_model` or :meth:`ExplicitMDP.stored_model`) or the
matrix-free path's state chunks, and places them over the devices. :func:`gpi_jax.solve_mdp` given a
:class:`PreparedMDP` starts at the loop: a second solve, a solve at another ``gamma`` or ``tol``, or with
another method, builds nothing again (a new ``gamma`` or method compiles the loop once).
"""

from __future__ import annotations

import dataclasses
import functools
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh

from gpi_jax.dp import grid_mdp
from gpi_jax.dp.explicit_mdp import ExplicitMDP
from gpi_jax.dp.grid_mdp import GridMDP, occupied_nodes, stored_model
from gpi_jax.dp.user_checks import check_functions
from gpi_jax.problem.inputs import integer

__all__ = ["PATHS", "PreparedMDP", "choose_path", "prepare", "stored_bytes"]

PATHS = ("stored", "matrix-free")


@dataclasses.dataclass(frozen=True, eq=False)
class PreparedMDP:
    """An MDP's loop data, built once (compared and hashed by identity).

    Attributes:
        mdp: the :class:`~gpi_jax.dp.grid_mdp.GridMDP` or :class:`~gpi_jax.dp.explicit_mdp.ExplicitMDP`.
        path: ``"stored"`` or ``"matrix-free"``.
        dtype: ``"float32"`` or ``"float64"``.
        data: what the loop reads: the stored entries, or the matrix-free state chunks and occupancy.
        mesh: the devices the states are split over (``None``: one device).
        build_seconds: wall time of the checks and the build [s].
        nbytes: bytes of ``data`` on the devices.
    """

    mdp: Any
    path: str
    dtype: str
    data: Any
    mesh: Mesh | None
    build_seconds: float
    nbytes: int


def stored_bytes(mdp: GridMDP, itemsize: int = 4) -> int:
    """Bytes the stored successor entries take (indices and probabilities, plus the costs)."""
    pairs = mdp.steps * mdp.n_states * mdp.n_controls
    return pairs * (mdp.n_successors * (4 + itemsize) + itemsize)


def choose_path(mdp: GridMDP, *, memory_fraction: float = 0.25, itemsize: int = 4) -> str:
    """``"stored"`` where the successor entries fit ``memory_fraction`` of the memory available, else matrix-free."""
    from gpi_jax.dp.memory import available_bytes

    return "stored" if stored_bytes(mdp, itemsize) <= memory_fraction * available_bytes() else "matrix-free"


def _mesh(devices: int | None) -> Mesh | None:
    """A one-axis mesh over ``devices`` local devices (``None``: all); ``None`` for one device."""
    n = jax.local_device_count() if devices is None else integer("devices", devices, 1)
    if n > jax.local_device_count():
        raise ValueError(f"devices={n} but this process has {jax.local_device_count()} local devices")
    return None if n == 1 else Mesh(np.array(jax.local_devices()[:n]), ("states",))


def _placed(mdp, path: str, jdt, chunk: int, mesh: Mesh | None):
    """The loop's data: the stored entries (split along the states over the mesh: XLA partitions the
    loop), or the matrix-free path's state chunks (their count a multiple of the mesh's devices) and
    the occupancy."""
    from gpi_jax.dp.backups.grid import stored_sharding

    occ = occupied_nodes(mdp, jdt) if not isinstance(mdp, ExplicitMDP) else None
    if path == "matrix-free":
        n = 1 if mesh is None else mesh.size
        x_chunks = grid_mdp.chunked_states(mdp, min(chunk, -(-mdp.n_states // n)), jdt, multiple=n)
        return x_chunks, occ
    model = mdp.stored_model(jdt) if isinstance(mdp, ExplicitMDP) else stored_model(mdp, jdt)
    if mesh is None:
        return model
    pad = -model.cost.shape[1] % mesh.size  # rows of state 0's successors, never read back: the mesh splits evenly
    if pad:
        def padded(a, axis):
            return jnp.pad(a, [(0, pad) if i == axis else (0, 0) for i in range(a.ndim)])

        model = dataclasses.replace(model, succ=padded(model.succ, 1), prob=padded(model.prob, 1),
                                    cost=padded(model.cost, 1))
    return jax.device_put(model, stored_sharding(mesh))


@functools.lru_cache(maxsize=32)
def _checked_functions(mdp: GridMDP, dtype: str) -> None:
    """The user's functions checked on every node once per MDP object and dtype."""
    check_functions(mdp, jnp.dtype(dtype))


def _checked_path(mdp, path: str | None, dtype: str) -> str:
    """The path the solve takes (by memory when ``None``), after refusing what cannot be solved so."""
    if not isinstance(mdp, (GridMDP, ExplicitMDP)):
        raise TypeError(f"mdp must be a GridMDP or an ExplicitMDP, got {type(mdp).__name__}")
    if dtype not in ("float32", "float64"):
        raise ValueError(f"dtype must be 'float32' or 'float64', got {dtype!r}")
    explicit = isinstance(mdp, ExplicitMDP)
    path = path or ("stored" if explicit else choose_path(mdp, itemsize=np.dtype(dtype).itemsize))
    if path not in PATHS:
        raise ValueError(f"path must be one of {PATHS} or None, got {path!r}")
    if explicit and path != "stored":
        raise ValueError("an ExplicitMDP is solved on the stored path without checkpoints (it has no step to "
                         f"recompute), got path={path!r}")
    if dtype == "float64" and not jax.config.read("jax_enable_x64"):
        raise ValueError("dtype='float64' needs JAX's x64 mode (jax.config.update('jax_enable_x64', True))")
    return path


def prepare(mdp: GridMDP | ExplicitMDP, *, path: str | None = None, dtype: str = "float32", chunk: int = 16384,
            devices: int | None = 1) -> PreparedMDP:
    """Checks ``mdp`` and builds its loop data once (see the module docstring).

    Args:
        path: ``"stored"``, ``"matrix-free"`` or ``None`` (:func:`gpi_jax.dp.solve_mdp.choose_path` by memory).
        dtype: ``"float32"`` or ``"float64"`` (x64 mode needed).
        chunk: states per batch of the build and of a matrix-free backup (bounds its peak memory).
        devices: local devices the states are split over (``None``: all).

    Raises:
        ValueError, TypeError: an unknown path or dtype, entries that do not fit the memory available,
            or user functions that fail :func:`gpi_jax.dp.user_checks.check_functions` on the nodes.
    """
    t0 = time.perf_counter()
    path = _checked_path(mdp, path, dtype)
    integer("chunk", chunk, 1)
    mesh = _mesh(devices)
    jdt = jnp.dtype(dtype)
    if not isinstance(mdp, ExplicitMDP):
        _checked_functions(mdp, jdt.name)
    data = jax.block_until_ready(_placed(mdp, path, jdt, chunk, mesh))
    nbytes = sum(int(a.nbytes) for a in jax.tree_util.tree_leaves(data))
    return PreparedMDP(mdp=mdp, path=path, dtype=jdt.name, data=data, mesh=mesh,
                       build_seconds=time.perf_counter() - t0, nbytes=nbytes)
