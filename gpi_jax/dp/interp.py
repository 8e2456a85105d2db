"""Multilinear interpolation on box grids: the one owner of "which nodes, what weights" for every kind.

A point's position on an axis of nodes gives two nodes and their hat weights; a point in ``N``
dimensions gets the tensor product, ``2^N`` nodes and weights that sum to 1. The same corners serve
the grid MDP's transition model (each quadrature point's mass spread over its corners), the table
policies (controls interpolated between nodes) and the hybrid's terminal fit.

Axis rules:
    * a non-periodic axis clamps a point to its first and last node (mass beyond the box lands on
      the edge node);
    * a periodic axis wraps: uniform nodes have period ``n h``; non-uniform ones (the tracking
      heading, concentrated near 0) the ``period`` given, through :func:`periodic_index`, which is
      piecewise linear between nodes and continuous across the seam.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence

import numpy as np

__all__ = ["axis_corners", "corners", "multilinear", "periodic_index", "tensor_product", "uniform_spacing"]


def uniform_spacing(nodes) -> float | None:
    """The node spacing of a uniform axis (to 1e-9 relative), or None for a non-uniform one."""
    nodes = np.asarray(nodes, dtype=float)
    h = (nodes[-1] - nodes[0]) / (len(nodes) - 1)
    return float(h) if np.allclose(np.diff(nodes), h, rtol=1e-9, atol=0) else None


def periodic_index(angle, nodes, xp=np, period: float = 2.0 * np.pi):
    """Fractional node index of ``angle`` on the periodic axis ``nodes [H]`` (increasing, within one period).

    The map is piecewise linear between nodes, so linear interpolation in index space is linear
    interpolation in angle. It is continuous across the seam: ``angle + period`` maps to index ``+ H``,
    so a row of nearby points keeps nearby indices (take them modulo ``H`` to address nodes).
    """
    H = nodes.shape[0]
    turns = xp.floor((angle - nodes[0]) / period)
    a = angle - period * turns  # in [nodes[0], nodes[0] + period)
    ext = xp.concatenate([nodes, nodes[:1] + period])
    return xp.interp(a, ext, xp.arange(H + 1, dtype=ext.dtype)) + H * turns


def axis_corners(nodes, p, periodic: bool, xp=np, period: float | None = None):
    """The two nodes around positions ``p [...]`` on one axis and their weights.

    Args:
        nodes: ``[n]`` the axis' nodes (a numpy array: its spacing decides the arithmetic).
        p: ``[...]`` positions, in the axis' units.
        periodic: whether the axis wraps (module docstring).
        period: a non-uniform periodic axis' period (a uniform one's is ``n h``).

    Returns:
        ``((i0, i1), (w0, w1))``: node indices ``[...]`` (int32 in JAX) and weights ``[...]``.
    """
    nodes_np = np.asarray(nodes)
    n, lo, h = len(nodes_np), float(nodes_np[0]), uniform_spacing(nodes_np)
    int_t = np.int32 if xp is not np else int
    if periodic:
        if h is not None:
            f = (p - lo) / h
        else:
            if period is None:
                raise ValueError("a non-uniform periodic axis needs its period")
            f = periodic_index(p, xp.asarray(nodes_np, dtype=getattr(p, "dtype", float)), xp, period)
        i0 = xp.floor(f)
        t = f - i0
        i0 = xp.mod(i0.astype(int_t), n)
        return (i0, xp.mod(i0 + 1, n)), (1 - t, t)
    if h is not None:  # uniform: arithmetic, no search
        f = xp.clip((p - lo) / h, 0, n - 1)
        i0 = xp.clip(xp.floor(f), 0, n - 2).astype(int_t)
        t = f - i0
        return (i0, i0 + 1), (1 - t, t)
    grid = xp.asarray(nodes_np, dtype=getattr(p, "dtype", float))
    pc = xp.clip(p, float(nodes_np[0]), float(nodes_np[-1]))
    i0 = xp.clip(xp.searchsorted(grid, pc, side="right") - 1, 0, n - 2).astype(int_t)
    t = (pc - grid[i0]) / (grid[i0 + 1] - grid[i0])
    return (i0, i0 + 1), (1 - t, t)


def tensor_product(per_axis: Sequence[Sequence]) -> list:
    """Tensor product of per-axis ``[(flat offset, weight)]`` lists: ``[(flat index, weight)]``, last axis fastest."""
    return [(sum(ix for ix, _ in combo), math.prod(wt for _, wt in combo)) for combo in itertools.product(*per_axis)]


def corners(axes: Sequence, periodic: Sequence[bool], pos, xp=np, periods: Sequence | None = None):
    """Multilinear corners of points ``pos [..., N]`` on the grid ``axes`` (C order, the last axis fastest).

    Returns:
        ``(flat node index [..., 2^N], weight [..., 2^N])``.
    """
    sizes = [len(a) for a in axes]
    strides = [math.prod(sizes[i + 1:]) for i in range(len(sizes))]
    per_axis = []
    for i, ax in enumerate(axes):
        (i0, i1), (w0, w1) = axis_corners(ax, pos[..., i], periodic[i], xp, None if periods is None else periods[i])
        per_axis.append([(i0 * strides[i], w0), (i1 * strides[i], w1)])
    entries = tensor_product(per_axis)
    return xp.stack([e[0] for e in entries], -1), xp.stack([e[1] for e in entries], -1)


def multilinear(values, axes: Sequence, periodic: Sequence[bool], pos, xp=np, periods: Sequence | None = None):
    """Multilinear interpolation of ``values [n1, ..., nN, ...]`` at points ``pos [..., N]``.

    Returns:
        ``[..., *values.shape[N:]]``.
    """
    N = len(axes)
    idx, wts = corners(axes, periodic, pos, xp, periods)  # [..., 2^N]
    flat = values.reshape((-1,) + tuple(values.shape[N:]))
    gathered = flat[idx]  # [..., 2^N, ...]
    w = wts.reshape(wts.shape + (1,) * (gathered.ndim - wts.ndim))
    return (w * gathered).sum(axis=wts.ndim - 1)
