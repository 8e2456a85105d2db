"""Sparse Gaussian transition model between grid nodes.

The successor of error ``e`` under control ``u`` at step ``k`` is
``e' = e + d(k, eth, u) + n`` with ``n ~ N(0, diag(sigma)^2)`` and ``d`` the problem's
:func:`gpi_jax.problem.error_displacement`. Its law is replaced by a discrete one on the grid,
per dimension, by the 1-D kernels of :mod:`gpi_jax.dp.kernels` (Gauss-Hermite quadrature of the
noise, then linear interpolation on the nodes, ``eth`` periodically).

Because the noise is diagonal and the interpolation multilinear, the result is
a product of three 1-D kernels. The displacement does not depend on
``(ex, ey)``, so the x and y kernels depend on ``(k, eth, v)`` only and the
``eth`` kernel on ``(k, w)`` only: the model is stored per ``(k, eth, u)`` and
applied across the whole ``(ex, ey)`` plane as a shift-invariant filter, in
``O(T H V W_x)`` memory instead of ``O(states x controls x width^3)``.

Each 1-D kernel has a fixed width (the widest support any row needs, so no mass
is dropped unless the caller caps it with ``max_width``; dropped mass is
renormalised away and recorded in ``truncated_mass``). Successors beyond the x/y
extent follow the grid's edge rule, applied by :func:`edge_padded` alone. The
explicit sparse-matrix form is in :mod:`gpi_jax.io.csr`.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from gpi_jax import problem as pb
from gpi_jax.dp.grid import Grid
from gpi_jax.dp.interp import periodic_index
from gpi_jax.dp.kernels import MAX_QUAD_NODES, QUAD_NODES, interp_kernel, quadrature_points
from gpi_jax.dp.settings import discount_sum
from gpi_jax.problem import Problem
from gpi_jax.problem.inputs import integer

__all__ = ["QUAD_NODES", "TransitionModel", "build_model", "control_noise", "displacements", "edge_padded",
           "heading_kernel", "occupancy", "widths_and_padding"]


def heading_kernel(problem: Problem, grid: Grid, dth: np.ndarray, quad_nodes: int, max_width: int | None = None,
                   sigma_th=None):
    """Heading kernel from every source node: ``eth_l + dth[k, l, c] + sigma_th z`` interpolated on the heading axis.

    Exact for any node spacing (uniform, concentrated or the user's): each quadrature point splits its
    probability between its two neighbouring nodes in proportion to the distances.

    Args:
        dth: ``[T, H, C]`` mean heading moves [rad] per step, source heading and control column ``c``
            (the ``w`` nodes, or every control pair of a coupled model); ``[T, C]`` is the same move
            from every source heading.
        sigma_th: ``[C]`` heading-noise deviations [rad]; default the problem's constant one.

    Returns:
        ``(offset [T, H, C] int, weights [T, H, C, Wt], truncated [T, H, C])``: the probability of
        destination node ``(l + offset[k, l, c] + j) mod H`` is ``weights[k, l, c, j]``.
    """
    th = grid.theta_axis()
    dth = dth[:, None, :] if np.ndim(dth) == 2 else dth
    s = problem.sigma_bound[2] if sigma_th is None else sigma_th
    pos, wq = quadrature_points(th[None, :, None] + dth, s, quad_nodes)  # [T, H, C, n] rad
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

    A motion whose position move depends on the second control, or whose heading move (or noise)
    on the first, gives a *coupled* model: every kernel is then stored per control pair
    ``a = iv * W + iw`` (``sx, kx, sy, ky, st, kt`` of shapes ``[T, H, A(, width)]``) and the
    Bellman steps read them pair by pair (:mod:`gpi_jax.dp.pairs`).
    """

    sx: jax.Array  # [T, H, V] int32, base x offset in nodes ([T, H, A] when coupled)
    kx: jax.Array  # [T, H, V, Wx] float32 (or float64, see build_model; [T, H, A, Wx] when coupled)
    sy: jax.Array  # [T, H, V] int32 ([T, H, A] when coupled)
    ky: jax.Array  # [T, H, V, Wy] float32 ([T, H, A, Wy] when coupled)
    st: jax.Array  # [T, H, W] int32, base eth offset in nodes from the source heading ([T, H, A] when coupled)
    kt: jax.Array  # [T, H, W, Wt] float32 ([T, H, A, Wt] when coupled)
    occupancy: jax.Array  # [T, X, Y] float32, 1 where the node's world position is outside F
    state_cost: jax.Array  # [X, Y, H] float32
    control_cost: jax.Array  # [V, W] float32
    pad: tuple[int, int, int] = dataclasses.field(metadata=dict(static=True))  # (Px, Py, Pt)
    span: tuple[int, int, int] = dataclasses.field(metadata=dict(static=True))  # spread of sx, sy over v; of st over w
    gamma: float = dataclasses.field(metadata=dict(static=True))
    collision_cost: float = dataclasses.field(metadata=dict(static=True))
    edge_rule: str = dataclasses.field(metadata=dict(static=True))
    truncated_mass: float = dataclasses.field(metadata=dict(static=True))  # largest mass dropped by a row
    quad_nodes: int = dataclasses.field(metadata=dict(static=True))  # Gauss-Hermite nodes per noise dimension
    coupled: bool = dataclasses.field(default=False, metadata=dict(static=True))  # kernels per control pair

    @property
    def widths(self) -> tuple[int, int, int]:
        """``(Wx, Wy, Wt)``: the 1-D kernels' widths."""
        return (self.kx.shape[-1], self.ky.shape[-1], self.kt.shape[-1])

    @property
    def dtype(self) -> str:
        """``"float32"`` or ``"float64"``: the working precision."""
        return str(self.kx.dtype)

    def attrs(self) -> dict[str, Any]:
        """The model's parameters as a table stores them (``solver/<name>``)."""
        return {"quad_nodes": self.quad_nodes, "dtype": self.dtype, "truncated_mass": self.truncated_mass,
                "widths": np.asarray(self.widths), "pad": np.asarray(self.pad), "coupled": self.coupled}


def continuation(model: TransitionModel, v_next: jax.Array, k_next: jax.Array) -> jax.Array:
    """Padded continuation ``lambda * occupancy + gamma * V_{k+1}``.

    Args:
        v_next: ``[X, Y, H]`` value at step ``k + 1``.
        k_next: scalar int, the step ``k + 1`` (mod T).

    Returns:
        ``[X + 2 Px, Y + 2 Py, H + 2 Pt]``: padded in x, y by the edge rule
        (:func:`edge_padded`), periodically in eth.
    """
    occ, val = edge_padded(model.edge_rule, model.occupancy[k_next], v_next, model.pad[:2])
    cont = model.gamma * val + model.collision_cost * occ[:, :, None]
    return jnp.pad(cont, ((0, 0), (0, 0), (model.pad[2], model.pad[2])), mode="wrap")


def displacements(problem: Problem, grid: Grid):
    """Mean displacement of the error state on the grid (:func:`gpi_jax.problem.error_displacement`).

    Returns:
        ``(dx, dy, dth)``, each ``[T, H, V, W]``, in metres and radians.
    """
    t, _, _, th = grid.axes()
    v, w = grid.control_axes(problem)
    r0, r1 = pb.reference(problem, t), pb.reference(problem, t + 1)
    shape = (grid.nt, grid.nth, v.size, w.size)
    out = pb.error_displacement(problem, th[None, :, None, None], v[None, None, :, None], w[None, None, None, :],
                                *(tuple(c[:, None, None, None] for c in r) for r in (r0, r1)))
    return tuple(np.broadcast_to(np.asarray(d, dtype=float), shape) for d in out)


def control_noise(problem: Problem, grid: Grid) -> np.ndarray:
    """``[V, W, 3]`` noise deviations ``(x [m], y [m], theta [rad])`` at every control node."""
    v, w = grid.control_axes(problem)
    sig = pb.noise_std(problem, v[:, None], w[None, :])
    return np.stack([np.broadcast_to(np.asarray(s, dtype=float), (v.size, w.size)) for s in sig], -1)


def _varies(a: np.ndarray, axis: int) -> bool:
    return bool(np.any(np.ptp(a, axis=axis) > 0))


def _dependence(moves, sig: np.ndarray) -> tuple[bool, bool]:
    """``(x/y kernels depend on w, heading kernel on v)`` from the moves ``[T, H, V, W]`` and noise ``[V, W, 3]``."""
    dx, dy, dth = moves
    return (_varies(dx, 3) or _varies(dy, 3) or _varies(sig[..., 0], 1) or _varies(sig[..., 1], 1),
            _varies(dth, 2) or _varies(sig[..., 2], 0))


def _check_moves(moves) -> None:
    for name, d in zip(("dx", "dy", "dth"), moves, strict=True):
        if not np.all(np.isfinite(d)):
            bad = np.argwhere(~np.isfinite(d))[0]
            raise ValueError(f"the motion gives a non-finite {name} on the grid (step {bad[0]}, heading node "
                             f"{bad[1]}, control node ({bad[2]}, {bad[3]})); every control must give a finite move")


def _pairs_last(a: np.ndarray) -> np.ndarray:
    """``[T, H, V, W]`` as ``[T, H, V * W]`` (pair ``a = iv * W + iw``)."""
    return a.reshape(a.shape[:2] + (-1,))


def _pairs(kernel, dep: str, V: int, W: int):
    """A 1-D kernel ``(base, weights, truncated)`` over ``[T, H, C(, width)]`` spread to every pair ``[T, H, V * W]``.

    ``dep`` says what ``C`` is: ``"v"`` (the V speeds), ``"w"`` (the W turn rates) or ``"vw"`` (pairs already).
    """
    if dep == "vw":
        return kernel
    out = []
    for arr in kernel:
        spread = arr[:, :, :, None] if dep == "v" else arr[:, :, None, :]
        spread = np.broadcast_to(spread, arr.shape[:2] + (V, W) + arr.shape[3:])
        out.append(np.ascontiguousarray(spread.reshape(arr.shape[:2] + (V * W,) + arr.shape[3:])))
    return tuple(out)


def _axis_kernel(mu: np.ndarray, s, quad_nodes: int, max_width: int | None):
    """:func:`gpi_jax.dp.kernels.kernel_1d` for a scalar ``s``, or per row for ``s`` broadcasting against ``mu``."""
    return interp_kernel(*quadrature_points(mu, s, quad_nodes), max_width)


def edge_padded(edge_rule: str, occupancy, value=None, pad: tuple[int, int] = (1, 1), xp=jnp):
    """The grid's edge rule, in one place: occupancy (and value) extended by ``pad`` nodes beyond the extent.

    A successor beyond the x/y extent takes the value of the nearest edge node under both rules;
    its occupancy is the edge node's under ``"clamp"`` and 1 under ``"penalty"`` (it pays the
    collision cost). Indices clipped into the padded arrays follow the rule at any distance.

    Args:
        edge_rule: one of :data:`gpi_jax.dp.grid.EDGE_RULES`.
        occupancy: ``[..., X, Y]``.
        value: ``[..., X, Y, H]`` or ``None``.
        pad: ``(Px, Py)`` nodes added on each side.
        xp: ``numpy`` or ``jax.numpy``.

    Returns:
        ``(occupancy [..., X + 2 Px, Y + 2 Py], value [..., X + 2 Px, Y + 2 Py, H] or None)``.
    """
    px, py = pad
    lead = [(0, 0)] * (occupancy.ndim - 2)
    xy = lead + [(px, px), (py, py)]
    occ = xp.pad(occupancy, xy, constant_values=1.0) if edge_rule == "penalty" else xp.pad(occupancy, xy, mode="edge")
    val = None if value is None else xp.pad(value, xy + [(0, 0)], mode="edge")
    return occ, val


def occupancy(problem: Problem, grid: Grid) -> np.ndarray:
    """``[T, X, Y]``: 1.0 where node ``(ex, ey)`` at step ``k`` has its world position outside F.

    F is shrunk by ``problem.safety_margin`` (obstacles and map border inflated).
    """
    t, x, y, _ = grid.axes()
    rx, ry, _ = pb.reference(problem, t)
    px = x[None, :, None] + rx[:, None, None]
    py = y[None, None, :] + ry[:, None, None]
    return pb.collides(problem, px, py, margin=problem.safety_margin).astype(np.float32)




def _kernels(problem: Problem, grid: Grid, quad_nodes: int, max_width: int | None):
    """The three 1-D kernels ``(sx, kx, tx), (sy, ky, ty), (st, kt, tt)`` of the model (numpy; read only).

    The solve CLI asks for the padding (its memory estimate) and then builds the model, so the last
    kernels are kept and computed once; a problem that cannot be hashed (a user cost object without
    ``__hash__``) is computed afresh.
    """
    try:
        hash((problem, grid, quad_nodes, max_width))
    except TypeError:
        return _compute_kernels(problem, grid, quad_nodes, max_width)
    return _last_kernels(problem, grid, quad_nodes, max_width)


def _compute_kernels(problem: Problem, grid: Grid, quad_nodes: int, max_width: int | None):
    integer("quad_nodes", quad_nodes, 1)
    if quad_nodes > MAX_QUAD_NODES:
        raise ValueError(f"quad_nodes must be <= {MAX_QUAD_NODES}, got {quad_nodes}")
    integer("max_width", max_width, 1, none_ok=True)
    hx, hy, _ = grid.spacing
    with np.errstate(all="ignore"):  # a non-finite move is refused below, by name
        moves = displacements(problem, grid)
    _check_moves(moves)
    dx, dy, dth = moves
    sig = control_noise(problem, grid)  # [V, W, 3]
    # A constant noise keeps the scalar path of kernel_1d's points (and its float64 values, bit for bit).
    one = lambda s: float(s.flat[0]) if np.ptp(s) == 0 else s  # noqa: E731
    # Each kernel is computed on the controls it depends on: x and y per v (or per pair where they
    # depend on w too), the heading per w (or per pair); a coupled model then spreads them to pairs.
    xy_w, th_v = _dependence(moves, sig)
    pick = lambda a, s, w_dep: (_pairs_last(a), s.reshape(-1)) if w_dep else (a[..., 0], s[:, 0])  # noqa: E731
    (mx, sxx), (my, syy) = pick(dx, sig[..., 0], xy_w), pick(dy, sig[..., 1], xy_w)
    mt, stt = (dth, sig[..., 2]) if th_v else (dth[:, :, 0, :], sig[0, :, 2])
    kernels = [_axis_kernel(mx / hx, one(sxx) / hx, quad_nodes, max_width),
               _axis_kernel(my / hy, one(syy) / hy, quad_nodes, max_width),
               heading_kernel(problem, grid, _pairs_last(mt) if th_v else mt, quad_nodes, max_width,
                              one(stt.reshape(-1)))]
    if xy_w or th_v:  # coupled: every kernel per control pair a = iv * W + iw
        V, W = sig.shape[:2]
        kernels = [_pairs(kern, dep, V, W) for kern, dep in
                   ((kernels[0], "vw" if xy_w else "v"), (kernels[1], "vw" if xy_w else "v"),
                    (kernels[2], "vw" if th_v else "w"))]
    for arr in (a for kernel in kernels for a in kernel):
        arr.setflags(write=False)  # kept for the next caller (_last_kernels)
    return kernels


_last_kernels = functools.lru_cache(maxsize=1)(_compute_kernels)


def _padding(kernels) -> tuple[int, int, int]:
    """Nodes the continuation is padded by on each side: every offset plus its kernel's width."""
    return tuple(max(0, -int(base.min()), int(base.max()) + weights.shape[-1] - 1) for base, weights, _ in kernels)


def widths_and_padding(problem: Problem, grid: Grid, quad_nodes: int) -> tuple[list[int], tuple[int, int, int]]:
    """``([Wx, Wy, Wt], (Px, Py, Pt))``: the kernel widths and padding a model of ``quad_nodes`` has (what a
    table's model record must say)."""
    kernels = _kernels(problem, grid, quad_nodes, None)
    return [int(w.shape[-1]) for _, w, _ in kernels], _padding(kernels)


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
    kernels = _kernels(problem, grid, quad_nodes, max_width)
    (sx, kx, tx), (sy, ky, ty), (st, kt, tt) = kernels
    coupled = sx.shape[-1] != grid.nv  # [.., A] per pair, [.., V] factored (W >= 2)
    # A row whose three kernels drop m1, m2, m3 keeps (1-m1)(1-m2)(1-m3).
    truncated = float(1 - (1 - tx.max()) * (1 - ty.max()) * (1 - tt.max()))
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
        pad=_padding(kernels), span=span, gamma=float(problem.gamma), collision_cost=float(problem.collision_cost),
        edge_rule=grid.edge_rule, truncated_mass=truncated, quad_nodes=int(quad_nodes), coupled=coupled,
    )


def _check_cost_range(problem: Problem, cs: np.ndarray, cu: np.ndarray, dtype: str) -> None:
    """Refuses costs whose values overflow the working precision (or are not finite) before any solve.

    Values are bounded by ``max stage cost sum_k gamma^k``; that bound must stay a factor 1e3 below
    the dtype's largest number, so sums of weighted successors cannot overflow either.
    """
    if not (np.all(np.isfinite(cs)) and np.all(np.isfinite(cu))):
        raise ValueError("the stage cost is not finite on every grid node and control (check the cost and weights)")
    bound = (float(np.max(cs)) + float(np.max(cu)) + problem.collision_cost) * discount_sum(problem.gamma,
                                                                                           problem.horizon)
    limit = float(np.finfo(dtype).max) / 1e3
    if bound > limit:
        raise ValueError(f"values up to {bound:.3g} (max stage cost + collision_cost, over 1 - gamma) overflow "
                         f"{dtype}: lower the weights or collision_cost, or use dtype='float64'")


