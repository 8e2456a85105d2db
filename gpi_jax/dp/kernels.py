"""One-dimensional transition kernels: Gaussian quadrature, then linear interpolation on nodes.

The noise ``s z`` (``z`` standard normal) takes ``quad_nodes`` Gauss-Hermite values with their
probabilities (exact for polynomials of degree ``< 2 * quad_nodes``: mean and variance are
reproduced exactly), and each such point splits its probability linearly between the two nodes
around it, which keeps the mean and adds at most ``h^2 / 4`` of variance (``h`` the node spacing).
The transition model (:mod:`gpi_jax.dp.transitions`) and the table policy's lookahead
(:mod:`gpi_jax.control.policy`) are built from these functions.
"""

from __future__ import annotations

import numpy as np

__all__ = ["MAX_QUAD_NODES", "QUAD_NODES", "gauss_hermite", "kernel_width", "kernel_1d", "interp_kernel",
           "quadrature_points"]

#: Gauss-Hermite nodes per noise dimension (the default of :func:`gpi_jax.dp.transitions.build_model`).
QUAD_NODES = 3
#: The most nodes accepted: the rule is exact to degree ``2 n - 1`` already, and far more nodes only
#: widen every kernel (and numpy's Hermite nodes lose accuracy past about a hundred).
MAX_QUAD_NODES = 20


def gauss_hermite(s: float, quad_nodes: int) -> tuple[np.ndarray, np.ndarray]:
    """Gauss-Hermite nodes ``z`` and probabilities of a standard normal (one node at 0 if ``s == 0``)."""
    if s == 0:
        return np.zeros(1), np.ones(1)
    z, wq = np.polynomial.hermite_e.hermegauss(quad_nodes)
    return z, wq / wq.sum()


def quadrature_points(mu, s, quad_nodes: int):
    """``(mu + s z [..., n], probabilities [n])`` at the Gauss-Hermite nodes ``z`` of a standard normal.

    ``s`` is one deviation (one node at 0 when it is 0), or a numpy array broadcasting against ``mu``
    (a deviation per row: a noise of the control).
    """
    if np.ndim(s) == 0:
        z, wq = gauss_hermite(float(s), quad_nodes)
        return mu[..., None] + float(s) * z, wq
    z, wq = gauss_hermite(1.0 if np.any(s) else 0.0, quad_nodes)
    return mu[..., None] + np.asarray(s)[..., None] * z, wq


def kernel_width(s: float, quad_nodes: int) -> int:
    """Columns that any row of :func:`kernel_1d` can need for standard deviation ``s`` (node units)."""
    z, _ = gauss_hermite(s, quad_nodes)
    # rel = pos - floor(min pos) < 1 + span, so i0 <= ceil(span) and i0 + 1 <= ceil(span) + 1.
    return int(np.ceil(s * (z.max() - z.min()))) + 2


def kernel_1d(mu, s: float, quad_nodes: int, max_width: int | None = None, *, xp=np, width: int | None = None):
    """1-D kernel of ``mu + s * z`` (``z`` standard normal) linearly interpolated on integer nodes.

    Args:
        mu: [...] mean positions, in units of node spacing.
        s: standard deviation, in units of node spacing (>= 0).
        quad_nodes: Gauss-Hermite nodes (>= 1); with 1 node the noise collapses to
            its mean and only the interpolation spread remains.
        max_width: optional cap on the kernel width (numpy only, not with ``width``).
        xp: array namespace; ``jax.numpy`` (under ``jit``) needs a static ``width``.
        width: fixed column count, at least :func:`kernel_width` ``(s, quad_nodes)``; trailing
            columns are then kept even where they carry no mass, and nothing is truncated.

    Returns:
        ``(base [...] int, weights [..., W] float, truncated [...] float)``: the
        probability of node ``base + a`` is ``weights[..., a]``; rows sum to 1.
    """
    return interp_kernel(*quadrature_points(mu, s, quad_nodes), max_width, xp=xp, width=width)


def interp_kernel(pos, wq, max_width: int | None = None, *, xp=np, width: int | None = None):
    """Kernel of points at fractional node indices ``pos [..., n]`` with probabilities ``wq [n]``.

    Each point splits its probability linearly between the two nodes around it. Arguments and
    return value as :func:`kernel_1d` (which calls this with ``pos = mu + s z``).
    """
    if width is not None and max_width is not None:
        raise ValueError(f"give width or max_width, not both (got {width} and {max_width})")
    base = xp.floor(pos.min(-1)).astype(int)
    rel = pos - base[..., None]
    i0 = xp.floor(rel).astype(int)
    f = rel - i0
    fixed = width is not None
    if not fixed:
        width = int(i0.max()) + 2
    cols = xp.arange(width)
    weights = ((wq * (1 - f))[..., None] * (i0[..., None] == cols)).sum(-2) + (
        (wq * f)[..., None] * (i0[..., None] + 1 == cols)
    ).sum(-2)
    truncated = xp.zeros(pos.shape[:-1])
    if fixed:
        return base, weights, truncated
    # Trailing columns that carry no mass in any row (f == 0 there) are dropped.
    while weights.shape[-1] > 1 and not np.any(weights[..., -1] > 0):
        weights = weights[..., :-1]
    if max_width is not None and weights.shape[-1] > max_width:
        # Keep the most massive contiguous window of max_width nodes per row.
        win = np.stack([weights[..., a:a + max_width].sum(-1)
                        for a in range(weights.shape[-1] - max_width + 1)], -1)
        start = win.argmax(-1)
        idx = start[..., None] + np.arange(max_width)
        kept = np.take_along_axis(weights, idx, -1)
        truncated = 1.0 - kept.sum(-1)
        weights = kept / kept.sum(-1, keepdims=True)
        base = base + start
    return base, weights, truncated
