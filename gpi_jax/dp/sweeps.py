"""The compiled programs of a solve: blocks of step backups swept over ``k`` (the seam check is one).

A block is ``length`` consecutive steps in one compiled call (a ``lax.fori_loop`` for improvement,
a ``lax.scan`` for evaluation), the unit of progress and of checkpoints. Programs are compiled ahead
of time for the solve's shapes and kept per process (:func:`compiled`), so a second solve of a grid
of the same shape compiles nothing.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax.sharding import NamedSharding, PartitionSpec

from gpi_jax.dp.transitions import TransitionModel

__all__ = ["QUICK_COMPILE_MAX_BACKUPS", "Programs", "chunk_length", "compile_programs", "quick_compile"]


def _replicated_out(tree, mesh):
    """Outputs kept whole on every device of ``mesh``, as the programs' inputs are: the sharded
    heading maps would otherwise leave tables split over the heading axis, which the next call
    (a synchronous pass reads the last one as its source) does not accept."""
    return tree if mesh is None else lax.with_sharding_constraint(tree, NamedSharding(mesh, PartitionSpec()))


@functools.partial(jax.jit, static_argnames=("length", "gauss_seidel", "improve", "mesh", "batch"),
                   donate_argnames=("value", "policy"))
def _improve_chunk(model, value, policy, src, k_hi, n, write, *, length, gauss_seidel, improve, mesh, batch):
    """Improvement backups for ``k = k_hi, k_hi - 1, ..., k_hi - n + 1`` (mod ``T``), ``n <= length``.

    Gauss-Seidel reads ``V_{k+1}`` from what it just wrote; Jacobi reads it from ``src``. The
    greedy policy of every computed step is written, its value only if ``write``: with ``n = 1``
    and ``write = False`` this is the seam check (the Bellman residual at one step, and the greedy
    policy there for the table as it is), so one compiled program serves both.
    Returns the updated ``(value, policy)`` and ``change [length, 2]``: the smallest and largest
    ``new - old`` of each computed step (0 for the others), in the order computed.
    """
    T = value.shape[0]
    ks = (k_hi - jnp.arange(length, dtype=jnp.int32)) % T
    # The rows as called, gathered before the loop: what Gauss-Seidel's change is against and what
    # `write = False` keeps. Reading them from the tables inside the loop, which updates the
    # tables in place, would make XLA copy whole tables.
    kept = value[ks]  # [length, X, Y, H]
    old = kept if gauss_seidel else src[ks]

    # A loop of n trips writing each step into the tables, rather than a scan of `length` steps
    # with a branch for the skipped ones and the tables scattered after it: the same backups in
    # a program XLA compiles in less time (most of a small grid's solve).
    def body(i, carry):
        v_next, value, policy, change = carry
        k = ks[i]
        if not gauss_seidel:
            v_next = src[(k + 1) % T]
        vk, pk = improve(model, v_next, k, mesh=mesh, heading_batch=batch)
        d = vk - old[i]
        change = change.at[i].set(jnp.stack([d.min(), d.max()]))
        value = lax.dynamic_update_index_in_dim(value, jnp.where(write, vk, kept[i]), k, 0)
        policy = lax.dynamic_update_index_in_dim(policy, pk, k, 0)
        return vk, value, policy, change

    init = value[(k_hi + 1) % T] if gauss_seidel else value[0]
    change = jnp.zeros((length, 2), value.dtype)
    _, value, policy, change = lax.fori_loop(0, n, body, (init, value, policy, change))
    return _replicated_out((value, policy, change), mesh)


@functools.partial(jax.jit, static_argnames=("mesh",), donate_argnames=("value",))
def _shift(value, shifts, *, mesh):
    """``value [T, X, Y, H]`` plus one constant per step, ``shifts [T]``."""
    return _replicated_out(value + shifts[:, None, None, None].astype(value.dtype), mesh)


@functools.partial(jax.jit, static_argnames=("length", "gauss_seidel", "evaluate", "mesh", "batch"),
                   donate_argnames=("value",))
def _evaluate_chunk(model, value, policy, src, k_hi, *, length, gauss_seidel, evaluate, mesh, batch):
    """Policy-evaluation backups, same order and reading rule as :func:`_improve_chunk`."""
    T = value.shape[0]
    k_lo = k_hi - length + 1

    def body(v_next, k):
        if not gauss_seidel:
            v_next = src[(k + 1) % T]
        vk = evaluate(model, v_next, k, policy[k], mesh=mesh, heading_batch=batch)
        return vk, vk

    init = value[(k_hi + 1) % T] if gauss_seidel else value[0]
    _, vs = lax.scan(body, init, k_hi - jnp.arange(length, dtype=jnp.int32))
    return _replicated_out(lax.dynamic_update_slice_in_dim(value, vs[::-1], k_lo, axis=0), mesh)


_COMPILED: dict = {}
_COMPILED_MAX = 16


#: Below this many state-action backups per step a CPU solve is mostly compilation, so its programs
#: are compiled with :data:`_QUICK_COMPILE` (``benchmarks/compile_options.py`` measures the trade).
QUICK_COMPILE_MAX_BACKUPS = 2_000_000

# XLA's older elemental emitter compiles small steps' programs in well under the time of its MLIR
# fusion emitters, and with 512-bit vectors preferred (a hint, ignored where the CPU has none) their
# steps run about as fast; on larger steps it slows them down, so those keep XLA's defaults.
_QUICK_COMPILE = (("xla_cpu_use_fusion_emitters", False), ("xla_cpu_prefer_vector_width", 512))


def step_backups(model: TransitionModel) -> int:
    """State-action backups of one step: ``X * Y * H`` states times the controls."""
    X, Y, H = model.state_cost.shape
    return X * Y * H * model.control_cost.size


def quick_compile(model: TransitionModel, mesh=None) -> bool:
    """Whether the programs of a solve of ``model`` on ``mesh`` (the default device when ``None``)
    are compiled with :data:`_QUICK_COMPILE`: on a CPU, for steps of fewer than
    :data:`QUICK_COMPILE_MAX_BACKUPS` backups."""
    platform = mesh.devices.flat[0].platform if mesh is not None else jax.default_backend()
    return platform == "cpu" and step_backups(model) < QUICK_COMPILE_MAX_BACKUPS


def compiled(fn, *args, options: tuple = (), **static):
    """``fn`` compiled ahead of time for these argument shapes; reused by later solves in this process.

    Solving the same grid again (other ``Q``, ``R``, ``q``: they are arrays of the model) costs no
    compilation; ``gamma``, the collision cost, the edge rule and the shapes are part of the key.

    Args:
        options: XLA compiler options, ``(name, value)`` pairs.
    """
    leaves, treedef = jax.tree_util.tree_flatten(args)
    avals = tuple((np.shape(x), str(getattr(x, "dtype", type(x).__name__))) for x in leaves)
    key = (fn, treedef, avals, tuple(sorted(static.items())), options)
    exe = _COMPILED.get(key)
    if exe is None:
        exe = fn.lower(*args, **static).compile(compiler_options=dict(options) or None)
        if len(_COMPILED) >= _COMPILED_MAX:
            _COMPILED.pop(next(iter(_COMPILED)))
        _COMPILED[key] = exe
    return exe


def _shift_copy(value, shifts) -> jax.Array:
    """:func:`_shift` in numpy, for small CPU solves: no program to compile for a step rarely taken."""
    host = np.asarray(value) + np.asarray(shifts, value.dtype)[:, None, None, None]
    return jnp.asarray(host)


def chunk_length(T: int, chunk: int) -> int:
    return max(d for d in range(1, min(T, chunk) + 1) if T % d == 0)


@dataclasses.dataclass(frozen=True)
class Programs:
    """The compiled step programs of one solve and the block layout they run over."""

    improve: Any
    evaluate: Any
    shift: Any
    length: int
    his: tuple[int, ...]  # top step of each block, backward order


def compile_programs(model: TransitionModel, settings, mesh, batch: int = 1) -> Programs:
    """The improvement (which also runs the seam check), evaluation and shift programs of a solve, compiled."""
    T = model.occupancy.shape[0]
    X, Y, H = model.state_cost.shape
    gs = settings.sweep == "backward"
    length = chunk_length(T, settings.chunk)
    his = tuple(range(T - 1, -1, -length))
    improve_fn, evaluate_fn = settings.steps(model)
    # Shapes, dtypes and placement only: nothing is allocated to compile.
    where = None if mesh is None else NamedSharding(mesh, PartitionSpec())
    value = jax.ShapeDtypeStruct((T, X, Y, H), model.state_cost.dtype, sharding=where)
    policy = jax.ShapeDtypeStruct((T, X, Y, H), jnp.int32, sharding=where)
    src = None if gs else value
    k0 = jax.ShapeDtypeStruct((), jnp.int32, sharding=where)
    flag = jax.ShapeDtypeStruct((), jnp.bool_, sharding=where)
    quick = quick_compile(model, mesh)
    options = _QUICK_COMPILE if quick else ()
    improve = compiled(_improve_chunk, model, value, policy, src, k0, k0, flag, length=length, gauss_seidel=gs,
                       improve=improve_fn, mesh=mesh, batch=batch, options=options)
    evaluate = None
    if settings.eval_sweeps:
        evaluate = compiled(_evaluate_chunk, model, value, policy, src, k0, length=length, gauss_seidel=gs,
                            evaluate=evaluate_fn, mesh=mesh, batch=batch, options=options)
    shift = None
    if gs and quick and mesh is None:
        shift = _shift_copy
    elif gs:
        shifts = jax.ShapeDtypeStruct((T,), model.state_cost.dtype, sharding=where)
        shift = compiled(_shift, value, shifts, mesh=mesh)
    return Programs(improve, evaluate, shift, length, his)
