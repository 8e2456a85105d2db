"""Sparse Gaussian transition model between grid nodes.

The successor of error ``e`` under control ``u`` at step ``k`` is
``e' = e + d(k, eth, u) + n`` with ``n ~ N(0, diag(sigma)^2)``. Its law is
replaced by a discrete one on the grid in two steps, per dimension:

1. Gauss-Hermite quadrature: ``n`` takes ``quad_nodes`` values
   ``sigma * z_i`` with probabilities ``w_i`` (exact for polynomials of degree
   ``< 2 * quad_nodes``; mean and variance are reproduced exactly).
2. Linear interpolation: each quadrature point splits its probability between
   the two neighbouring nodes (``eth`` periodically), which keeps the mean and
   adds at most ``h^2 / 4`` of variance per dimension (``h`` the node spacing).

Because the noise is diagonal and the interpolation multilinear, the result is
a product of three 1-D kernels. The displacement does not depend on
``(ex, ey)``, so the x and y kernels depend on ``(k, eth, v)`` only and the
``eth`` kernel on ``(k, w)`` only: the model is stored per ``(k, eth, u)`` and
applied across the whole ``(ex, ey)`` plane as a shift-invariant filter, in
``O(T H V W_x)`` memory instead of ``O(states x controls x width^3)``.

Each 1-D kernel has a fixed width (the widest support any row needs, so no mass
is dropped unless the caller caps it with ``max_width``; dropped mass is
renormalised away and recorded in ``truncated_mass``).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from gpi_jax import problem as pb
from gpi_jax.grid import Grid, periodic_index
from gpi_jax.problem import Problem

__all__ = ["TransitionModel", "build_model", "gauss_hermite", "kernel_1d", "interp_kernel", "heading_kernel",
           "kernel_width", "to_csr", "csr_blocks", "MDPMatrices"]


def gauss_hermite(s: float, quad_nodes: int) -> tuple[np.ndarray, np.ndarray]:
    """Gauss-Hermite nodes ``z`` and probabilities of a standard normal (one node at 0 if ``s == 0``)."""
    if s == 0:
        return np.zeros(1), np.ones(1)
    z, wq = np.polynomial.hermite_e.hermegauss(quad_nodes)
    return z, wq / wq.sum()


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
    z, wq = gauss_hermite(s, quad_nodes)
    return interp_kernel(mu[..., None] + s * z, wq, max_width, xp=xp, width=width)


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


def heading_kernel(problem: Problem, grid: Grid, dth: np.ndarray, quad_nodes: int, max_width: int | None = None):
    """Heading kernel from every source node: ``eth_l + dth[k, w] + sigma_th z`` interpolated on the heading axis.

    Exact for any node spacing (uniform, concentrated or the user's): each quadrature point splits its
    probability between its two neighbouring nodes in proportion to the distances.

    Returns:
        ``(offset [T, H, W] int, weights [T, H, W, Wt], truncated [T, H, W])``: the probability of
        destination node ``(l + offset[k, l, w] + c) mod H`` is ``weights[k, l, w, c]``.
    """
    th = grid.theta_axis()
    z, wq = gauss_hermite(problem.sigma[2], quad_nodes)
    pos = th[None, :, None, None] + dth[:, None, :, None] + problem.sigma[2] * z  # [T, H, W, n] rad
    base, weights, truncated = interp_kernel(periodic_index(pos, th), wq, max_width)
    return base - np.arange(grid.nth)[None, :, None], weights, truncated


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class TransitionModel:
    """Factored transition model and costs on a grid (a JAX pytree).

    Successor probability of node ``(i + sx + a, j + sy + b, l + st + c)`` from
    node ``(i, j, l)`` under control ``(iv, iw)`` at step ``k`` is
    ``kx[k, l, iv, a] * ky[k, l, iv, b] * kt[k, l, iw, c]`` (x, y indices clamped
    to the grid, heading indices modulo ``H``; ``sx, sy`` at ``[k, l, iv]``, ``st`` at
    ``[k, l, iw]``). On a uniform heading axis ``st`` and ``kt`` are the same for every
    source heading ``l``; on a non-uniform one they are not.
    """

    sx: jax.Array  # [T, H, V] int32, base x offset in nodes
    kx: jax.Array  # [T, H, V, Wx] float32 (or float64, see build_model)
    sy: jax.Array  # [T, H, V] int32
    ky: jax.Array  # [T, H, V, Wy] float32
    st: jax.Array  # [T, H, W] int32, base eth offset in nodes from the source heading
    kt: jax.Array  # [T, H, W, Wt] float32
    occupancy: jax.Array  # [T, X, Y] float32, 1 where the node's world position is outside F
    state_cost: jax.Array  # [X, Y, H] float32
    control_cost: jax.Array  # [V, W] float32
    pad: tuple[int, int, int] = dataclasses.field(metadata=dict(static=True))  # (Px, Py, Pt)
    span: tuple[int, int, int] = dataclasses.field(metadata=dict(static=True))  # spread of sx, sy over v; of st over w
    gamma: float = dataclasses.field(metadata=dict(static=True))
    collision_cost: float = dataclasses.field(metadata=dict(static=True))
    edge_rule: str = dataclasses.field(metadata=dict(static=True))
    truncated_mass: float = dataclasses.field(metadata=dict(static=True))  # largest mass dropped by a row

    @property
    def widths(self) -> tuple[int, int, int]:
        return (self.kx.shape[-1], self.ky.shape[-1], self.kt.shape[-1])


def displacements(problem: Problem, grid: Grid):
    """Mean displacement of the error state.

    Returns:
        ``(dx [T, H, V], dy [T, H, V], dth [T, W])`` in metres and radians.
    """
    t, _, _, th = grid.axes()
    v, w = grid.control_axes(problem)
    rx0, ry0, a0 = pb.reference(problem, t)
    rx1, ry1, a1 = pb.reference(problem, t + 1)
    heading = th[None, :, None] + a0[:, None, None]  # [T, H, 1]
    px, py, _ = pb.motion(problem, 0.0, 0.0, heading, v[None, None, :], 0.0)
    dx = px + (rx0 - rx1)[:, None, None]
    dy = py + (ry0 - ry1)[:, None, None]
    dth = problem.dt * w[None, :] + pb.wrap_angle(a0 - a1)[:, None]
    return dx, dy, dth


def occupancy(problem: Problem, grid: Grid) -> np.ndarray:
    """``[T, X, Y]``: 1.0 where node ``(ex, ey)`` at step ``k`` has its world position outside F.

    F is shrunk by ``problem.safety_margin`` (obstacles and map border inflated).
    """
    t, x, y, _ = grid.axes()
    rx, ry, _ = pb.reference(problem, t)
    px = x[None, :, None] + rx[:, None, None]
    py = y[None, None, :] + ry[:, None, None]
    return pb.collides(problem, px, py, margin=problem.safety_margin).astype(np.float32)


#: Gauss-Hermite nodes per noise dimension (the default of :func:`build_model`).
QUAD_NODES = 3


def build_model(problem: Problem, grid: Grid, *, quad_nodes: int = QUAD_NODES,
                max_width: int | None = None, dtype: str = "float32") -> TransitionModel:
    """Builds the factored transition model (computed in NumPy float64, stored as ``dtype``).

    Args:
        quad_nodes: Gauss-Hermite nodes per noise dimension.
        max_width: cap on each 1-D kernel's width (the dropped mass is ``truncated_mass``).
        dtype: ``"float32"`` (default) or ``"float64"``; the solver computes in the model's dtype.
            float64 needs JAX's x64 mode (``jax.config.update("jax_enable_x64", True)``); it is
            about half as fast and removes float32 rounding (~1e-7 of max |V| per backup).
    """
    grid.check(problem)
    if dtype not in ("float32", "float64"):
        raise ValueError(f"dtype must be 'float32' or 'float64', got {dtype!r}")
    if dtype == "float64" and not jax.config.read("jax_enable_x64"):
        raise ValueError("dtype='float64' needs JAX's x64 mode: call "
                         "jax.config.update('jax_enable_x64', True) before building the model")
    if int(quad_nodes) != quad_nodes or quad_nodes < 1:
        raise ValueError(f"quad_nodes must be an integer >= 1, got {quad_nodes}")
    hx, hy, _ = grid.spacing
    dx, dy, dth = displacements(problem, grid)
    sx, kx, tx = kernel_1d(dx / hx, problem.sigma[0] / hx, quad_nodes, max_width)
    sy, ky, ty = kernel_1d(dy / hy, problem.sigma[1] / hy, quad_nodes, max_width)
    st, kt, tt = heading_kernel(problem, grid, dth, quad_nodes, max_width)
    # A row whose three kernels drop m1, m2, m3 keeps (1-m1)(1-m2)(1-m3).
    truncated = float(1 - (1 - tx.max()) * (1 - ty.max()) * (1 - tt.max()))
    px = max(0, -int(sx.min()), int(sx.max()) + kx.shape[-1] - 1)
    py = max(0, -int(sy.min()), int(sy.max()) + ky.shape[-1] - 1)
    pt = max(0, -int(st.min()), int(st.max()) + kt.shape[-1] - 1)
    span = (int(np.ptp(sx, axis=-1).max()), int(np.ptp(sy, axis=-1).max()), int(np.ptp(st, axis=-1).max()))
    _, x, y, th = grid.axes()
    v, w = grid.control_axes(problem)
    cs = np.broadcast_to(pb.state_cost(problem, x[:, None, None], y[None, :, None], th[None, None, :]),
                         (grid.nx, grid.ny, grid.nth))
    cu = pb.control_cost(problem, v[:, None], w[None, :])
    _check_cost_range(problem, cs, cu, dtype)
    f32 = lambda a: jnp.asarray(a, dtype)  # noqa: E731
    i32 = lambda a: jnp.asarray(a, jnp.int32)  # noqa: E731
    return TransitionModel(
        sx=i32(sx), kx=f32(kx), sy=i32(sy), ky=f32(ky), st=i32(st), kt=f32(kt),
        occupancy=f32(occupancy(problem, grid)), state_cost=f32(cs), control_cost=f32(cu),
        pad=(px, py, pt), span=span, gamma=float(problem.gamma), collision_cost=float(problem.collision_cost),
        edge_rule=grid.edge_rule, truncated_mass=truncated,
    )


def _check_cost_range(problem: Problem, cs: np.ndarray, cu: np.ndarray, dtype: str) -> None:
    """Refuses costs whose values overflow the working precision (or are not finite) before any solve.

    Values are bounded by ``max stage cost / (1 - gamma)``; that bound must stay a factor 1e3 below
    the dtype's largest number, so sums of weighted successors cannot overflow either.
    """
    if not (np.all(np.isfinite(cs)) and np.all(np.isfinite(cu))):
        raise ValueError("the stage cost is not finite on every grid node and control (check the cost and weights)")
    bound = (float(np.max(cs)) + float(np.max(cu)) + problem.collision_cost) / (1.0 - problem.gamma)
    limit = float(np.finfo(dtype).max) / 1e3
    if bound > limit:
        raise ValueError(f"values up to {bound:.3g} (max stage cost + collision_cost, over 1 - gamma) overflow "
                         f"{dtype}: lower the weights or collision_cost, or use dtype='float64'")


@dataclasses.dataclass(frozen=True)
class MDPMatrices:
    """The same MDP in state-action-pair form (for QuantEcon, pymdptoolbox, ...).

    States are flattened C-order over ``[T, X, Y, H]``; controls as in
    :meth:`Grid.controls`. Pair ``p`` is ``(s_indices[p], a_indices[p])``.
    """

    P: object  # scipy.sparse.csr_matrix [S*A, S], rows sum to 1
    cost: np.ndarray  # [S*A] expected one-step cost, collision cost included
    s_indices: np.ndarray  # [S*A]
    a_indices: np.ndarray  # [S*A]
    gamma: float


def csr_blocks(grid: Grid, model: TransitionModel, *, k_block: int = 1):
    """The pairs of :func:`to_csr`, ``k_block`` reference steps at a time (bounded memory).

    Pairs are state-major, so the blocks stacked in order are ``to_csr``'s matrix.
    Yields ``(P_block csr [pairs, S], cost [pairs])``.
    """
    import scipy.sparse as sp

    T, X, Y, H = grid.shape
    V, W = grid.nv, grid.nw
    S = grid.n_states
    sx, kx, sy, ky = (np.asarray(a) for a in (model.sx, model.kx, model.sy, model.ky))
    st, kt, occ = np.asarray(model.st), np.asarray(model.kt), np.asarray(model.occupancy)
    cs, cu = np.asarray(model.state_cost), np.asarray(model.control_cost)
    Wx, Wy, Wt = model.widths
    a_, b_, c_ = (np.arange(n) for n in (Wx, Wy, Wt))
    for k0 in range(0, T, k_block):
        ks = np.arange(k0, min(T, k0 + k_block))
        k, i, j, l, iv, iw = np.meshgrid(ks, *(np.arange(n) for n in (X, Y, H, V, W)), indexing="ij")
        k, i, j, l, iv, iw = (a.ravel() for a in (k, i, j, l, iv, iw))  # state-major, then v, w
        xi = i[:, None] + sx[k, l, iv][:, None] + a_  # [P, Wx] unclamped
        yj = j[:, None] + sy[k, l, iv][:, None] + b_
        tl = (l[:, None] + st[k, l, iw][:, None] + c_) % H
        px, py, pt = kx[k, l, iv], ky[k, l, iv], kt[k, l, iw]
        out_x = (xi < 0) | (xi >= X)
        out_y = (yj < 0) | (yj >= Y)
        xi, yj = np.clip(xi, 0, X - 1), np.clip(yj, 0, Y - 1)
        kn = (k + 1) % T
        prob = px[:, :, None, None] * py[:, None, :, None] * pt[:, None, None, :]  # [P, Wx, Wy, Wt]
        cols = ((kn[:, None, None, None] * X + xi[:, :, None, None]) * Y + yj[:, None, :, None]) * H \
            + tl[:, None, None, :]
        hit = occ[kn[:, None, None], xi[:, :, None], yj[:, None, :]]  # [P, Wx, Wy]
        if model.edge_rule == "penalty":
            hit = np.maximum(hit, out_x[:, :, None] | out_y[:, None, :])
        p_hit = (prob.sum(-1) * hit).sum((1, 2))
        n_pairs = k.size
        rows = np.repeat(np.arange(n_pairs), Wx * Wy * Wt)
        P = sp.csr_matrix((prob.ravel(), (rows, cols.ravel())), shape=(n_pairs, S))
        P.sum_duplicates()
        yield P, (cs[i, j, l] + cu[iv, iw] + model.collision_cost * p_hit).astype(np.float64)


def to_csr(problem: Problem, grid: Grid, model: TransitionModel, *, max_states: int = 2_000_000) -> MDPMatrices:
    """Exports the model as an explicit sparse matrix (small grids only; :func:`csr_blocks` for larger).

    Edge-rule semantics are kept: clamped successors merge into edge nodes and,
    under ``"penalty"``, mass beyond the extent adds the collision cost.
    """
    T, X, Y, H = grid.shape
    S, A = grid.n_states, grid.n_controls
    if S * A > max_states:
        raise ValueError(f"grid has {S} states x {A} controls = {S * A} pairs; to_csr allows at most {max_states}")
    ((P, cost),) = csr_blocks(grid, model, k_block=T)
    pair = np.arange(S * A)
    return MDPMatrices(P=P, cost=cost, s_indices=pair // A, a_indices=pair % A, gamma=model.gamma)
