"""Source headings spread over a device mesh.

Every step backup works one source heading at a time and reads only the step's continuation,
so the headings split over devices with nothing to exchange but the continuation itself: each
device maps over its own contiguous block of headings (``jax.shard_map``) and the blocks are
gathered into the step's value (an all-gather, once per step). The heading count need not be a
multiple of the device count: the last block is padded with repeats of the last heading, whose
rows are dropped. Splitting the reference steps ``k`` instead would not pay: a backward sweep is
one chain of steps.

With several CPU devices in one process (``jax.config.update("jax_num_cpu_devices", N)`` before
JAX starts, or ``python -m gpi_jax.solve --cpu-devices N``) the blocks run on separate threads.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
from jax import lax
from jax.sharding import Mesh, PartitionSpec

__all__ = ["AXIS", "default_heading_batch", "heading_mesh", "map_headings"]

AXIS = "heading"


def heading_mesh(devices: int | Sequence[jax.Device] | None = None) -> Mesh | None:
    """A one-axis mesh (:data:`AXIS`) over ``devices``; ``None`` (no sharding) for a single device.

    Args:
        devices: a device count (the first ones of ``jax.devices()``, which spans every process
            under ``jax.distributed``), a sequence of devices, or ``None`` for all of them.

    Raises:
        ValueError: a count below 1 or above the devices available.
    """
    avail = jax.devices()
    if devices is None:
        chosen = list(avail)
    elif isinstance(devices, int) and not isinstance(devices, bool):
        if not 1 <= devices <= len(avail):
            more = (" (on a CPU, more devices come from the solve CLI's --cpu-devices N, or from "
                    "XLA_FLAGS=--xla_force_host_platform_device_count=N set before JAX starts)"
                    if avail[0].platform == "cpu" else "")
            raise ValueError(f"devices must be between 1 and the {len(avail)} available "
                             f"({avail[0].platform}), got {devices}{more}")
        chosen = list(avail[:devices])
    else:
        chosen = list(devices)
        if not chosen:
            raise ValueError("devices must not be empty")
    if len(chosen) == 1:
        return None
    return Mesh(chosen, (AXIS,), axis_types=(jax.sharding.AxisType.Auto,))


def map_headings(fn: Callable, n: int, mesh: Mesh | None, *operands, batch: int = 1):
    """``fn(l, *operands)`` for every heading ``l < n``, stacked along a new leading axis.

    On one device a ``lax.map``; on a mesh each device maps over its block of headings. The
    operands are replicated (every device reads all of them). ``batch > 1`` evaluates that many
    headings at once (``lax.map(batch_size=...)``): on a GPU that fills the device; on a CPU it is
    slower (``benchmarks/grid_sizes.py``).
    """
    batch_size = batch if batch > 1 else None
    if mesh is None:
        return lax.map(lambda l: fn(l, *operands), jnp.arange(n, dtype=jnp.int32), batch_size=batch_size)
    n_dev = mesh.shape[AXIS]
    block = -(-n // n_dev)

    def local(*ops):
        first = lax.axis_index(AXIS).astype(jnp.int32) * block
        ids = jnp.minimum(first + jnp.arange(block, dtype=jnp.int32), n - 1)
        return lax.map(lambda l: fn(l, *ops), ids, batch_size=batch_size)

    out = jax.shard_map(local, mesh=mesh, in_specs=PartitionSpec(), out_specs=PartitionSpec(AXIS))(*operands)
    if block * n_dev == n:
        return out
    return jax.tree_util.tree_map(lambda a: a[:n], out)


def default_heading_batch() -> int:
    """Headings per batch when not given: 1 on a CPU (where batching is slower), 8 on accelerators."""
    return 1 if jax.devices()[0].platform == "cpu" else 8
