"""The improvement step as one fused CPU kernel (numba), and the host loop a CPU solve runs it in.

XLA's CPU backend runs the step's small per-heading convolutions far below the CPU's peak
(:mod:`gpi_jax.bellman`). The fused kernel (:mod:`gpi_jax.fused_kernels`) does the same arithmetic
in one pass per source heading, with the source headings dealt out to numba's threads (one per
core by default):

1. the ``Wt`` destination headings of every ``w`` mixed by the heading kernel over the box of
   ``(x, y)`` that any ``v`` reaches, each row laid out as ``W`` segments;
2. per ``v``: the y filter at its true width into a ring of ``Wx`` rows of ``W * Y`` values, then
   the x filter from the ring plus the control cost, folded into the running minimum over ``v``
   (strict ``<``: the first ``v`` keeps a tie), each one contiguous loop over all ``w`` at once;
3. the minimum over ``w`` with the first minimiser of ``v * W + w`` (``argmin``'s rule over the
   flattened controls).

Multiply-adds per backup are ``Wx + Wy`` plus the heading mix shared by all ``v``, whatever the
spread of the offsets. The continuation (:func:`gpi_jax.bellman.continuation`, with the edge rule
taken from :func:`gpi_jax.transitions.edge_padded`) and the step's table are built by parallel
passes too.

A solve on one CPU device runs its improvement and evaluation blocks here, outside XLA
(:class:`FusedProgram`, :class:`FusedEvaluateProgram`): XLA's worker threads would otherwise
compete with the kernel's for the cores. :func:`improve_step_fused` calls the same kernel from
inside a jitted function (the :func:`gpi_jax.bellman.improve_step` API) through
``jax.pure_callback``.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from gpi_jax.fused_kernels import kernels

__all__ = ["FusedEvaluateProgram", "FusedProgram", "FusedStep", "improve_step_fused"]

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


def _run(cont, sx, kx, sy, ky, st, kt, cu, pad, X, Y, scratch: _Scratch):
    """``(best [H, X, Y], first minimiser [H, X, Y] int32)`` of one step; ``cont [Hp, Xp, Yp]``."""
    import numba

    widths = (kx.shape[-1], ky.shape[-1], kt.shape[-1])
    cont = np.ascontiguousarray(cont)
    _check_reach(cont.shape, sx, sy, st, widths, pad, X, Y)
    H, W = sx.shape[0], cu.shape[1]
    best = np.empty((H, X, Y), cont.dtype)
    idx = np.empty((H, X, Y), np.int32)
    shapes = _scratch_shapes(sx, sy, widths, X, Y, W)
    work = scratch.get(min(numba.get_num_threads(), H), shapes, cont.dtype)
    arrays = (np.ascontiguousarray(a) for a in (sx, kx, sy, ky, st, kt, cu))
    kernels(widths[0], widths[1]).kernel(cont, *arrays, np.arange(cu.shape[0]).astype(cont.dtype), *pad, X, Y,
                                         best, idx, *work)
    return best, idx


class FusedStep:
    """The improvement backup of a model at any step, on the host: ``step(v_next, k) -> (value, policy)``.

    Holds the model as numpy arrays and the kernel's work arrays.
    """

    def __init__(self, model):
        from gpi_jax.transitions import edge_padded

        self.model = m = jax.tree.map(np.asarray, model)
        self._scratch = _Scratch()
        X, Y, _ = m.state_cost.shape
        # The edge rule, from its one owner: the padded occupancy of every step, and which node's
        # value each padded node takes (the rule applied to the nodes' own indices).
        self._occ, _ = edge_padded(m.edge_rule, m.occupancy, None, m.pad[:2], np)  # [T, Xp, Yp]
        nodes = np.stack(np.meshgrid(np.arange(X), np.arange(Y), indexing="ij"), axis=-1)  # [X, Y, 2]
        _, src = edge_padded(m.edge_rule, np.zeros((X, Y)), nodes, m.pad[:2], np)
        self._ix, self._iy = (np.ascontiguousarray(src[..., a], np.int64) for a in (0, 1))  # [Xp, Yp] node read
        self._consts = tuple(m.state_cost.dtype.type(c) for c in (m.gamma, m.collision_cost))

    def _continuation(self, v_next: np.ndarray, k_next: int) -> np.ndarray:
        """``[Hp, Xp, Yp]``: :func:`gpi_jax.bellman.continuation`, heading first, in parallel passes."""
        m = self.model
        X, Y, H = m.state_cost.shape
        out = np.empty((H + 2 * m.pad[2], *self._ix.shape), m.state_cost.dtype)
        vt = self._scratch.plane((H, X, Y), out.dtype)
        kernels(*m.widths[:2]).continuation(np.ascontiguousarray(v_next, out.dtype), self._ix, self._iy,
                                            self._occ[k_next], *self._consts, m.pad[2], vt, out)
        return out

    def into(self, v_next: np.ndarray, k: int, old: np.ndarray, value: np.ndarray,
             policy: np.ndarray) -> tuple[float, float]:
        """Writes ``(T V)_k`` into ``value [X, Y, H]`` and its first greedy control into ``policy``
        (C-contiguous, value's dtype and int32); returns the least and largest ``value - old``
        (``old [X, Y, H]``, which may be ``value`` itself: each element is read before it is written)."""
        m = self.model
        T = m.occupancy.shape[0]
        X, Y, _ = m.state_cost.shape
        cont = self._continuation(v_next, (k + 1) % T)  # [Hp, Xp, Yp]
        best, idx = _run(cont, m.sx[k], m.kx[k], m.sy[k], m.ky[k], m.st[k], m.kt[k], m.control_cost, m.pad, X, Y,
                         self._scratch)
        change = np.empty((X, 2), value.dtype)
        kernels(*m.widths[:2]).finish(best, idx, m.state_cost, np.ascontiguousarray(old, value.dtype), value, policy,
                                      change)
        return change[:, 0].min(), change[:, 1].max()

    def __call__(self, v_next: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """``(value [X, Y, H], policy [X, Y, H] int32)``: ``(T V)_k`` and its first greedy control."""
        m = self.model
        value, policy = np.zeros(m.state_cost.shape, m.state_cost.dtype), np.empty(m.state_cost.shape, np.int32)
        # old = value: writable like a solve's table, so the pass reuses this call's compiled finish
        # (numba compiles once per argument type, and a read-only array is another type).
        self.into(v_next, k, value, value, policy)
        return value, policy

    def evaluate(self, v_next: np.ndarray, k: int, policy: np.ndarray) -> np.ndarray:
        """``[X, Y, H]``: the policy backup ``(T_pi V)_k`` for control indices ``policy [X, Y, H]``."""
        m = self.model
        T = m.occupancy.shape[0]
        cont = self._continuation(v_next, (k + 1) % T)
        out = np.empty((m.state_cost.shape[2], *m.state_cost.shape[:2]), cont.dtype)
        _check_reach(cont.shape, m.sx[k], m.sy[k], m.st[k], m.widths, m.pad, *m.state_cost.shape[:2])
        kernels(*m.widths[:2]).evaluate(cont, m.sx[k], m.kx[k], m.sy[k], m.ky[k], m.st[k], m.kt[k], m.control_cost,
                                        np.ascontiguousarray(policy, np.int32), *m.pad, out)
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
        # One step now, so that compiling (or loading) the kernel counts as the solve's compile time.
        self.step(np.zeros(self.step.model.state_cost.shape, self.step.model.state_cost.dtype), 0)

    def __call__(self, model, value, policy, src, k_hi, n, write):  # noqa: ARG002 - the compiled program's signature
        value, policy = _writable(value, contiguous=True), _writable(policy, contiguous=True)
        T = value.shape[0]
        k_hi, n, write = int(k_hi), int(n), bool(write)
        # Writable inputs throughout (a copy only if src is not one): numba compiles per argument
        # type, and a read-only array is another type, so it would compile again mid-pass.
        old = value if self.gauss_seidel else _writable(src, contiguous=True)
        change = np.zeros((self.length, 2), value.dtype)
        spare = None if write else np.empty(value.shape[1:], value.dtype)
        v_next = value[(k_hi + 1) % T]
        for i in range(n):
            k = (k_hi - i) % T
            if not self.gauss_seidel:
                v_next = old[(k + 1) % T]
            out = value[k] if write else spare  # the continuation has read v_next before out is written
            change[i] = self.step.into(v_next, k, old[k], out, policy[k])
            v_next = out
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
        value, policy = _writable(value, contiguous=True), _writable(policy, contiguous=True)
        src = None if self.gauss_seidel else _writable(src, contiguous=True)  # as in FusedProgram
        T = value.shape[0]
        k_hi = int(k_hi)
        v_next = value[(k_hi + 1) % T]
        for i in range(self.length):
            k = (k_hi - i) % T
            if src is not None:
                v_next = src[(k + 1) % T]
            value[k] = v_next = self.step.evaluate(v_next, k, policy[k])
        return value


def _writable(a, *, contiguous: bool = False) -> np.ndarray:
    a = np.asarray(a)
    ok = a.flags.writeable and (a.flags.c_contiguous or not contiguous)
    return a if ok else np.array(a, order="C")


def shift_host(value, shifts):
    """``value [T, X, Y, H]`` plus one constant per step (the host twin of :func:`gpi_jax.sweeps._shift`)."""
    value = _writable(value)
    value += np.asarray(shifts, value.dtype)[:, None, None, None]
    return value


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
