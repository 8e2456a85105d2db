"""The improvement step as one fused CPU kernel (numba), and the host loop a CPU solve runs it in.

XLA's CPU backend runs the step's small per-heading convolutions far below the CPU's peak
(:mod:`gpi_jax.bellman`). The fused kernel (:mod:`gpi_jax.fused_kernels`) does the same arithmetic
in one pass per source heading, on one thread per core:

1. the ``Wt`` destination headings of every ``w`` mixed by the heading kernel over the box of
   ``(x, y)`` that any ``v`` reaches, each row laid out as ``W`` segments;
2. per ``v``: the y filter at its true width into a ring of ``Wx`` rows of ``W * Y`` values, then
   the x filter from the ring plus the control cost, folded into the running minimum over ``v``
   (strict ``<``: the first ``v`` keeps a tie), each one contiguous loop over all ``w`` at once;
3. the minimum over ``w`` with the first minimiser of ``v * W + w`` (``argmin``'s rule over the
   flattened controls).

Multiply-adds per backup are ``Wx + Wy`` plus the heading mix shared by all ``v``, whatever the
spread of the offsets. Each heading's new values also give its planes of the next step's
continuation (:func:`gpi_jax.bellman.continuation`, with the edge rule taken from
:func:`gpi_jax.transitions.edge_padded`), and each step's table is written during the next step.
A block of steps is one call on each thread: the threads take headings one at a time from a shared
atomic counter (the host's cores do not always run at one speed) and meet at a spinning barrier
between steps (:mod:`gpi_jax.fused_sync`), so a step costs no thread wake-up and no Python. The
numba functions release the GIL and run on a kept thread pool, which costs far less compile time
than numba's parallel loops.

A solve on one CPU device runs its improvement and evaluation blocks here, outside XLA
(:class:`FusedProgram`, :class:`FusedEvaluateProgram`): XLA's worker threads would otherwise
compete with the kernel's for the cores. :func:`improve_step_fused` calls the same kernel from
inside a jitted function (the :func:`gpi_jax.bellman.improve_step` API) through
``jax.pure_callback``.
"""

from __future__ import annotations

import functools
import threading
from concurrent.futures import ThreadPoolExecutor

import jax
import jax.numpy as jnp
import numpy as np

from gpi_jax.fused_kernels import kernels

__all__ = ["FusedEvaluateProgram", "FusedProgram", "FusedStep", "improve_step_fused"]


def _threads() -> int:
    """Threads a fused step runs on: numba's thread count (``NUMBA_NUM_THREADS``, all cores by default)."""
    import numba

    return max(1, int(numba.config.NUMBA_NUM_THREADS))


@functools.cache
def _pool(workers: int) -> ThreadPoolExecutor:
    return ThreadPoolExecutor(workers, thread_name_prefix="gpi_jax-fused")


def _parallel(fn, P: int, *args) -> None:
    """``fn(p, P, *args)`` for ``p < P``: ``p = 0`` on this thread, the others on a kept pool.

    The kernels release the GIL, so the threads run at once; an exception in any is raised here.
    """
    futures = [_pool(P - 1).submit(fn, p, P, *args) for p in range(1, P)]
    try:
        fn(0, P, *args)
    finally:
        for f in futures:
            f.result()


def _dynamic(fn, P: int, n: int, chunk: int, *args) -> None:
    """``fn(p, i0, i1, *args)`` over ``[0, n)`` in chunks taken by whichever of ``P`` threads is free
    (the host's cores do not always run at one speed). ``p = 0`` is this thread."""
    chunks = iter(range(0, n, chunk))
    lock = threading.Lock()

    def work(p, _):
        while True:
            with lock:
                i0 = next(chunks, None)
            if i0 is None:
                return
            fn(p, i0, min(n, i0 + chunk), *args)

    _parallel(work, P)


def _together(fn, P: int, sync: np.ndarray, *args) -> None:
    """``fn(p, P, sync, *args)`` on ``P`` threads at once (``p = 0`` on this one), threads that meet
    at barriers on ``sync`` (:mod:`gpi_jax.fused_sync`): a thread that fails sets ``sync[8]``, so
    the others stop waiting for it, and its exception is raised here."""

    def work(p, _):
        try:
            fn(p, P, sync, *args)
        except BaseException:
            sync[8] = 1
            raise

    _parallel(work, P)


def _check_reach(cont_shape, sx, sy, st, widths, pad, X, Y) -> None:
    """The kernel reads no index outside the padded continuation (the model's padding covers it)."""
    hp, xp, yp = cont_shape
    px, py, pt = pad
    wx, wy, wt = widths
    if (px + sx.min() < 0 or py + sy.min() < 0 or pt + st.min() < 0 or px + sx.max() + X + wx - 1 > xp
            or py + sy.max() + Y + wy - 1 > yp or pt + sx.shape[-2] - 1 + st.max() + wt > hp):
        raise ValueError(f"the model's offsets reach beyond its padding {pad} (padded shape {cont_shape})")


class _Scratch:
    """Per-thread work arrays for a model's largest box, and one shared plane array, kept between steps."""

    def __init__(self):
        self._key = None
        self.arrays = ()
        self._plane = np.empty(0)

    def plane(self, shape: tuple, dtype) -> np.ndarray:
        if self._plane.shape != shape or self._plane.dtype != dtype:
            self._plane = np.empty(shape, dtype)
        return self._plane

    def get(self, threads: int, shapes: tuple, dtype) -> tuple:
        key = (threads, shapes, np.dtype(dtype).str)
        if key != self._key:
            self.arrays = tuple(np.empty((threads, *s), dtype) for s in shapes)
            self._key = key
        return self.arrays


def _scratch_shapes(sx, sy, widths, X, Y, W) -> tuple:
    wx, wy, _ = widths
    rx = X + wx - 1 + int(np.ptp(sx, axis=-1).max())
    ry = Y + wy - 1 + int(np.ptp(sy, axis=-1).max())
    n = W * Y
    return ((rx, W * ry), (wx, n), (X, n), (X, n), (n,))  # z, ring, best over v, its v, control costs


_NONE = np.zeros((0, 0, 0), np.float32)  # "no next continuation" (nxt with no planes)
_NO_INDEX = np.zeros((1, 1), np.int64)  # its index maps


def _run(cont, sx, kx, sy, ky, st, kt, cu, pad, X, Y, scratch: _Scratch):
    """``(least Q [H, X, Y], first minimiser [H, X, Y] int32)`` of one step from its padded
    continuation ``cont [Hp, Xp, Yp]`` (the jitted API's step: no state cost, no table)."""
    widths = (kx.shape[-1], ky.shape[-1], kt.shape[-1])
    cont = np.ascontiguousarray(cont)
    _check_reach(cont.shape, sx, sy, st, widths, pad, X, Y)
    H, W = sx.shape[0], cu.shape[1]
    best = np.empty((H, X, Y), cont.dtype)
    idx = np.empty((H, X, Y), np.int32)
    zero = cont.dtype.type(0)
    rest = (np.zeros((H, X, Y), cont.dtype), best, idx, _NONE.astype(cont.dtype), _NO_INDEX, _NO_INDEX,
            np.zeros((1, 1), cont.dtype), zero, zero)  # sc, outputs, no next continuation and its maps
    P = min(_threads(), H)
    work = scratch.get(P, _scratch_shapes(sx, sy, widths, X, Y, W), cont.dtype)
    arrays = (np.ascontiguousarray(a) for a in (sx, kx, sy, ky, st, kt, cu))
    _dynamic(kernels(widths[0], widths[1]).kernel, P, H, _chunk(H, P, X * Y * cu.size), cont, *arrays,
             np.arange(cu.shape[0]).astype(cont.dtype), *pad, X, Y, *rest, *work)
    return best, idx


CHUNK_BACKUPS = 1_000_000  # least work of one call (about half a millisecond): each costs tens of microseconds


def _chunk(H: int, P: int, per_heading: int) -> int:
    """Source headings per call: about 8 calls per thread, each at least ``CHUNK_BACKUPS`` backups."""
    return max(1, min(-(-H // P), max(H // (8 * P), -(-CHUNK_BACKUPS // per_heading))))


class FusedStep:
    """The improvement backup of a model at any step, on the host: ``step(v_next, k) -> (value, policy)``.

    Holds the model as numpy arrays, the kernel's work arrays and two steps' outputs. A block of
    steps (:meth:`block`, as a solve runs them) is one call on each thread for all its steps: the
    threads take headings one at a time from a shared counter and meet at a barrier between steps;
    each step's kernel writes the next step's continuation planes from each heading's new values,
    and each step's table is written at the start of the next while its planes are in cache.
    """

    def __init__(self, model):
        from gpi_jax.transitions import edge_padded

        self.model = m = jax.tree.map(np.asarray, model)
        self._scratch = _Scratch()
        X, Y, H = m.state_cost.shape
        dtype = m.state_cost.dtype
        # The edge rule, from its one owner: the padded occupancy of every step, and which node's
        # value each padded node takes (the rule applied to the nodes' own indices).
        occ, _ = edge_padded(m.edge_rule, m.occupancy, None, m.pad[:2], np)  # [T, Xp, Yp]
        self._occ = np.ascontiguousarray(occ, dtype)
        nodes = np.stack(np.meshgrid(np.arange(X), np.arange(Y), indexing="ij"), axis=-1)  # [X, Y, 2]
        _, src = edge_padded(m.edge_rule, np.zeros((X, Y)), nodes, m.pad[:2], np)
        self._ix, self._iy = (np.ascontiguousarray(src[..., a], np.int64) for a in (0, 1))  # [Xp, Yp] node read
        self._consts = tuple(dtype.type(c) for c in (m.gamma, m.collision_cost))
        self._sc = np.ascontiguousarray(np.transpose(m.state_cost, (2, 0, 1)))  # [H, X, Y] heading first
        self._cont = np.empty((2, H + 2 * m.pad[2], *self._ix.shape), dtype)  # two steps' [Hp, Xp, Yp] in turn
        self._out = (np.empty((0, H, X, Y), dtype), np.empty((0, H, X, Y), np.int32))
        self._vnum = np.arange(m.control_cost.shape[0]).astype(dtype)
        self._arrays = tuple(np.ascontiguousarray(a) for a in (m.sx, m.kx, m.sy, m.ky, m.st, m.kt, m.control_cost))
        _check_reach(self._cont.shape[1:], m.sx, m.sy, m.st, m.widths, m.pad, X, Y)  # every step at once
        self._shapes = _scratch_shapes(m.sx, m.sy, m.widths, X, Y, m.control_cost.shape[1])  # every step's box

    def _continuation(self, v_next: np.ndarray, k_next: int) -> np.ndarray:
        """``[Hp, Xp, Yp]``: :func:`gpi_jax.bellman.continuation`, heading first, on the threads."""
        m = self.model
        X, Y, H = m.state_cost.shape
        out = np.empty_like(self._cont[0])
        vt = self._scratch.plane((H, X, Y), out.dtype)
        _parallel(kernels(*m.widths[:2]).continuation, min(_threads(), H), np.ascontiguousarray(v_next, out.dtype),
                  self._ix, self._iy, self._occ[k_next], *self._consts, m.pad[2], vt, out)
        return out

    def _outputs(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        """Step values and policies, heading first, ``[n, H, X, Y]`` each (kept between blocks)."""
        if self._out[0].shape[0] < n:
            shape = (n, *self._sc.shape)
            self._out = (np.empty(shape, self._sc.dtype), np.empty(shape, np.int32))
        return self._out[0][:n], self._out[1][:n]

    def block(self, value: np.ndarray, policy: np.ndarray, old: np.ndarray, k_hi: int, n: int, *, chain: bool,
              write: bool) -> np.ndarray:
        """Steps ``k_hi, k_hi - 1, ...`` (``n``, mod ``T``) into the tables ``value``, ``policy [T, X, Y, H]``.

        Step ``k`` reads ``V_{k+1}`` from ``old [T, X, Y, H]`` or, with ``chain``, from the step just
        computed (the first from ``value``). Values are written only if ``write``, policies always.
        All arrays C-contiguous and writable; tables of ``T' != T`` steps take step ``k`` at ``k mod
        T'``. Returns ``change [n, 2]``: the least and largest ``new - old[k]`` of each step.
        """
        m = self.model
        T = m.occupancy.shape[0]
        X, Y, H = m.state_cost.shape
        dtype = m.state_cost.dtype
        planes, pols = self._outputs(min(n, 2))  # two steps' planes in turn: one written, one computed
        ks = (int(k_hi) - np.arange(n, dtype=np.int64)) % T
        change = np.empty((n, X, 2), value.dtype)
        P = min(_threads(), H)
        sync = np.zeros(16 + 8 * n, np.int64)  # barrier, failure flag, each step's heading counter
        work = self._scratch.get(P, self._shapes, dtype)
        vt = self._scratch.plane((H, X, Y), dtype)
        _together(kernels(*m.widths[:2]).block, P, sync, ks, bool(chain), bool(write), *self._arrays, self._vnum,
                  *m.pad, X, Y, self._sc, planes, pols, self._cont, value, policy, old, change, self._ix, self._iy,
                  self._occ, *self._consts, vt, *work)
        return np.stack([change[:, :, 0].min(axis=1), change[:, :, 1].max(axis=1)], axis=-1)

    def __call__(self, v_next: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """``(value [X, Y, H], policy [X, Y, H] int32)``: ``(T V)_k`` and its first greedy control.

        A block of one step on one-step tables (numba compiles per argument type, so these are
        writable arrays of the solve's types).
        """
        m = self.model
        value = np.zeros((1, *m.state_cost.shape), m.state_cost.dtype)
        policy = np.zeros(value.shape, np.int32)
        src = np.array(v_next, m.state_cost.dtype, order="C")[None]
        self.block(value, policy, src, int(k), 1, chain=False, write=True)
        return value[0], policy[0]

    def evaluate(self, v_next: np.ndarray, k: int, policy: np.ndarray) -> np.ndarray:
        """``[X, Y, H]``: the policy backup ``(T_pi V)_k`` for control indices ``policy [X, Y, H]``."""
        m = self.model
        T = m.occupancy.shape[0]
        cont = self._continuation(v_next, (k + 1) % T)
        out = np.empty((m.state_cost.shape[2], *m.state_cost.shape[:2]), cont.dtype)
        _parallel(kernels(*m.widths[:2]).evaluate, min(_threads(), out.shape[0]), cont, m.sx[k], m.kx[k], m.sy[k],
                  m.ky[k], m.st[k], m.kt[k], m.control_cost, np.ascontiguousarray(policy, np.int32), *m.pad, out)
        return m.state_cost + np.transpose(out, (1, 2, 0))


class FusedProgram:
    """The improvement block of :func:`gpi_jax.sweeps._improve_chunk` on the host, with the fused kernel.

    Called as that compiled program is, ``(model, value, policy, src, k_hi, n, write)``, and returns
    the same ``(value, policy, change [length, 2])`` as numpy arrays (updated in place where the
    inputs are writable numpy arrays).
    """

    def __init__(self, model, *, length: int, gauss_seidel: bool):
        self.step = FusedStep(model)
        self.length = length
        self.gauss_seidel = gauss_seidel
        # Two steps now, as a pass runs them, so that compiling (or loading) the kernels counts as
        # the solve's compile time and a pass compiles nothing.
        m = self.step.model
        T = m.occupancy.shape[0]
        table = np.zeros((T, *m.state_cost.shape), m.state_cost.dtype)
        self.step.block(table, np.zeros(table.shape, np.int32), table, T - 1, min(2, T), chain=gauss_seidel,
                        write=False)

    def __call__(self, model, value, policy, src, k_hi, n, write):  # noqa: ARG002 - the compiled program's signature
        value, policy = _writable(value), _writable(policy)
        # Writable inputs throughout (a copy only if src is not one): numba compiles per argument
        # type, and a read-only array is another type, so it would compile again mid-pass.
        old = value if self.gauss_seidel else _writable(src)
        change = np.zeros((self.length, 2), value.dtype)
        n = int(n)
        change[:n] = self.step.block(value, policy, old, int(k_hi), n, chain=self.gauss_seidel, write=bool(write))
        return value, policy, change


class FusedEvaluateProgram:
    """The evaluation block of :func:`gpi_jax.sweeps._evaluate_chunk` on the host, same call and order."""

    def __init__(self, step: FusedStep, *, length: int, gauss_seidel: bool):
        self.step = step
        self.length = length
        self.gauss_seidel = gauss_seidel
        shape = step.model.state_cost.shape  # one backup now: compiling counts as compile time
        step.evaluate(np.zeros(shape, step.model.state_cost.dtype), 0, np.zeros(shape, np.int32))

    def __call__(self, model, value, policy, src, k_hi):  # noqa: ARG002 - the compiled program's signature
        value, policy = _writable(value), _writable(policy)
        src = None if self.gauss_seidel else _writable(src)  # as in FusedProgram
        T = value.shape[0]
        k_hi = int(k_hi)
        v_next = value[(k_hi + 1) % T]
        for i in range(self.length):
            k = (k_hi - i) % T
            if src is not None:
                v_next = src[(k + 1) % T]
            value[k] = v_next = self.step.evaluate(v_next, k, policy[k])
        return value


def _writable(a) -> np.ndarray:
    """``a`` as a writable C-contiguous numpy array: itself if it is one, else a copy."""
    a = np.asarray(a)
    return a if a.flags.writeable and a.flags.c_contiguous else np.array(a, order="C")


def improve_step_fused(model, cont: jax.Array, k: jax.Array):
    """``(best [H, X, Y], first minimiser [H, X, Y] int32)`` over all controls at step ``k``, from jitted code.

    Args:
        model: the :class:`gpi_jax.transitions.TransitionModel`.
        cont: ``[Hp, Xp, Yp]`` padded continuation (:func:`gpi_jax.bellman.continuation`, heading first).
        k: scalar int step.
    """
    X, Y, H = model.state_cost.shape
    out = (jax.ShapeDtypeStruct((H, X, Y), cont.dtype), jax.ShapeDtypeStruct((H, X, Y), jnp.int32))
    host = functools.partial(_host_callback, pad=tuple(model.pad), X=X, Y=Y)
    step = (model.sx[k], model.kx[k], model.sy[k], model.ky[k], model.st[k], model.kt[k])
    return jax.pure_callback(host, out, cont, *step, model.control_cost, vmap_method="sequential")


_CALLBACK_SCRATCH = _Scratch()


def _host_callback(cont, sx, kx, sy, ky, st, kt, cu, *, pad, X, Y):
    return _run(cont, sx, kx, sy, ky, st, kt, cu, pad, X, Y, _CALLBACK_SCRATCH)
