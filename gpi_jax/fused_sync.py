"""Atomic counters for the fused kernel's threads, as numba intrinsics (numba has no atomics of its own).

A block of steps runs as one call per thread (:mod:`gpi_jax.fused_kernels`): the threads take a
step's headings one at a time from a shared counter and meet at a barrier between steps, both on
an ``int64`` array. The barrier spins (a step is milliseconds, so waking a sleeping thread would cost
a measurable part of it) and yields the core to the OS scheduler when a wait grows long, so that
more threads than cores still make progress.
"""

from __future__ import annotations

import platform
import sys

from llvmlite import ir
from numba import types
from numba.core import cgutils
from numba.core.extending import intrinsic

__all__ = ["atomic_add", "atomic_load", "relax", "yield_core"]


def _pointer(context, builder, aryty, ary, idx):
    return cgutils.get_item_pointer(context, builder, aryty, context.make_array(aryty)(context, builder, ary), [idx])


def _check(arr):
    if not (isinstance(arr, types.Array) and arr.dtype == types.int64 and arr.ndim == 1):
        raise TypeError(f"expected a 1-D int64 array, got {arr}")


@intrinsic
def atomic_add(typingctx, arr, idx, val):  # noqa: ARG001 - numba's intrinsic signature
    """``arr[idx] += val`` as one atomic operation (sequentially consistent); returns the old value."""
    _check(arr)

    def codegen(context, builder, sig, args):
        ptr = _pointer(context, builder, sig.args[0], args[0], args[1])
        val = context.cast(builder, args[2], sig.args[2], types.int64)
        return builder.atomic_rmw("add", ptr, val, "seq_cst")

    return types.int64(arr, types.intp, types.int64), codegen


@intrinsic
def atomic_load(typingctx, arr, idx):  # noqa: ARG001
    """``arr[idx]`` read atomically (acquire: what its writer wrote before its release is seen)."""
    _check(arr)

    def codegen(context, builder, sig, args):
        ptr = _pointer(context, builder, sig.args[0], args[0], args[1])
        return builder.load_atomic(ptr, "acquire", 8)

    return types.int64(arr, types.intp), codegen


def _pause_call(builder):
    """The spin-wait hint as an LLVM intrinsic (numba's JIT has no inline-assembly parser)."""
    machine = platform.machine().lower()
    if machine in ("x86_64", "amd64", "i686", "x86"):
        fn = cgutils.get_or_insert_function(builder.module, ir.FunctionType(ir.VoidType(), []), "llvm.x86.sse2.pause")
        builder.call(fn, [])
    elif machine in ("aarch64", "arm64"):
        fn = cgutils.get_or_insert_function(builder.module, ir.FunctionType(ir.VoidType(), [ir.IntType(32)]),
                                            "llvm.aarch64.hint")
        builder.call(fn, [ir.Constant(ir.IntType(32), 1)])  # hint 1: yield


@intrinsic
def relax(typingctx):  # noqa: ARG001
    """The CPU's spin-wait hint (``pause`` on x86, ``yield`` on ARM; nothing elsewhere)."""

    def codegen(context, builder, sig, args):  # noqa: ARG001
        _pause_call(builder)
        return context.get_dummy_value()

    return types.none(), codegen


@intrinsic
def yield_core(typingctx):  # noqa: ARG001
    """``sched_yield()``: lets the OS run another thread on this core (nothing on Windows)."""

    def codegen(context, builder, sig, args):  # noqa: ARG001
        if sys.platform != "win32":
            fn = cgutils.get_or_insert_function(builder.module, ir.FunctionType(ir.IntType(32), []), "sched_yield")
            builder.call(fn, [])
        return context.get_dummy_value()

    return types.none(), codegen
