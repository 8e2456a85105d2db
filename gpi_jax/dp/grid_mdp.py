r"""Any MDP on a grid: the user's dynamics ``step(k, x, u, xp)`` on an N-dimensional box (N = 1..4).

The successor of node ``x`` under control ``u`` at step ``k`` is ``step(k, x, u) + diag(sigma) z`` with
``z`` standard normal. Its law is replaced by a discrete one on the nodes, as for the tracking model
(:mod:`gpi_jax.dp.kernels`): each noisy axis takes ``quad_nodes`` Gauss-Hermite points (mean and
variance exact), and each point of the product rule spreads its probability multilinearly over the
``2^N`` nodes around it (clamped at the box's edges, wrapped on periodic axes). The rule factors
over the axes, and so do the entries: per axis, two nodes per point (or, where the noise is constant
and under about a node spacing, a window of consecutive nodes holding the points' summed weights),
and the ``K`` entries of a state-action pair are the tensor product of those per-axis lists
(:func:`entries`). They are recomputed in every backup (matrix-free, :func:`expected`) or computed
once and stored (:func:`stored_model`); both paths accumulate them in the same order.

With the free-space test ``free(k, x, xp)``, a successor node outside the free space pays
``collision_cost`` (as the tracking model's occupancy does):

.. math:: Q_k(x, u) = \ell_k(x, u)
          + \sum_j p_j \big(\lambda\, \mathbb{1}[x_j \notin F_{k+1}] + \gamma V_{k+1}(x_j)\big).

:func:`gpi_jax.io.csr.to_sa_pairs` writes the same MDP in QuantEcon's state-action-pair form ``(R, Q)``.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from gpi_jax.dp import interp
from gpi_jax.dp.kernels import MAX_QUAD_NODES, QUAD_NODES, gauss_hermite, interp_kernel
from gpi_jax.dp.settings import loop_count
from gpi_jax.problem.inputs import discount, integer, real_array, real_number

__all__ = ["GridMDP", "StoredModel", "all_pairs", "chunked_states", "entries", "expected", "node_states",
           "check_horizon", "stored_model", "successors", "wrapped"]


def _axis(a, i: int) -> tuple[float, ...]:
    arr = real_array(f"axes[{i}]", a)
    if arr.ndim != 1 or arr.size < 2 or not np.all(np.isfinite(arr)) or not np.all(np.diff(arr) > 0):
        raise ValueError(f"axes[{i}] must be 1-D, at least 2 finite, strictly increasing nodes, got {arr.size} "
                         f"nodes of shape {arr.shape}")
    return tuple(float(v) for v in arr)


@dataclasses.dataclass(frozen=True, eq=False)
class GridMDP:
    """A discounted MDP on a box grid (compared and hashed by identity: it holds functions and arrays).

    Attributes:
        step: ``step(k, x [..., N], u [..., m], xp) -> x_next [..., N]``, written for ``xp`` numpy and
            jax.numpy (casadi too, for a CEC); ``k`` is the step index (always 0 when ``steps == 1``).
        cost: ``cost(k, x [..., N], u [..., m], xp) -> [...]`` stage cost.
        axes: ``N`` node arrays (N from 1 to 4), each strictly increasing; a periodic axis has uniform
            nodes without a duplicated end (period ``n h``).
        controls: ``[A, m]`` control values.
        sigma: noise standard deviations per axis ``[N]`` (0: noise-free axis), or
            ``sigma(k, x, u, xp) -> [..., N]``.
        gamma: discount in ``(0, 1)``.
        periodic: per axis, whether it wraps (default none).
        steps: ``T``: 1 (stationary) or the period of a time-periodic MDP.
        free: optional ``free(k, x [..., N], xp) -> bool [...]``, True where ``x`` is in the free space.
        collision_cost: paid per unit probability of a successor outside the free space.
        quad_nodes: Gauss-Hermite points per noisy axis.
        safe_control: ``[m]`` what a table policy answers to a non-finite state (default: the control
            of least norm, the first on a tie).
        horizon: ``H`` stages of a finite-horizon MDP (``None``: discounted, infinite). Then ``step``,
            ``cost`` and ``sigma`` see the stage ``k = 0 .. H-1``, ``free`` also ``k = H``, ``steps`` becomes
            ``H`` (a model per stage), ``gamma`` may be 1, and :func:`gpi_jax.solve_mdp` runs backward
            induction (:mod:`gpi_jax.dp.horizon`).
        terminal: with ``horizon``, ``terminal(x [..., N], xp) -> [...]``, the cost of ending at ``x``
            (default 0).
    """

    step: Callable
    cost: Callable
    axes: Sequence
    controls: np.ndarray
    sigma: Sequence[float] | Callable
    gamma: float
    periodic: Sequence[bool] | None = None
    steps: int = 1
    free: Callable | None = None
    collision_cost: float = 0.0
    quad_nodes: int = QUAD_NODES
    safe_control: Sequence[float] | None = None
    horizon: int | None = None
    terminal: Callable | None = None

    def __post_init__(self) -> None:
        set_ = lambda name, val: object.__setattr__(self, name, val)  # noqa: E731 - frozen
        if not callable(self.step) or not callable(self.cost):
            raise TypeError("step and cost must be functions step(k, x, u, xp) and cost(k, x, u, xp)")
        axes = tuple(_axis(a, i) for i, a in enumerate(self.axes))
        if not 1 <= len(axes) <= 4:
            raise ValueError(f"a grid MDP has 1 to 4 axes, got {len(axes)}")
        set_("axes", axes)
        controls = real_array("controls", self.controls)
        controls = controls[:, None] if controls.ndim == 1 else controls
        if controls.ndim != 2 or controls.shape[0] < 1 or not np.all(np.isfinite(controls)):
            raise ValueError(f"controls must be [A >= 1, m] finite values, got shape {controls.shape}")
        set_("controls", controls)
        safe = controls[int(np.argmin(np.linalg.norm(controls, axis=1)))] if self.safe_control is None else \
            np.ravel(real_array("safe_control", self.safe_control))
        if safe.shape != (controls.shape[1],) or not np.all(np.isfinite(safe)):
            raise ValueError(f"safe_control must hold {controls.shape[1]} finite values, got {self.safe_control!r}")
        set_("safe_control", tuple(float(v) for v in safe))
        none = self.periodic is None or (isinstance(self.periodic, (tuple, list)) and not self.periodic)
        flags = np.ravel(np.asarray((False,) * len(axes) if none else self.periodic, dtype=object))
        if isinstance(self.periodic, (bool, np.bool_, str)) or not all(isinstance(p, (bool, np.bool_)) for p in flags):
            raise TypeError(f"periodic must hold one bool per axis (True where it wraps), got {self.periodic!r}")
        periodic = tuple(bool(p) for p in flags)
        if len(periodic) != len(axes):
            raise ValueError(f"periodic holds {len(periodic)} flags for {len(axes)} axes")
        for i, (ax, per) in enumerate(zip(axes, periodic, strict=True)):
            if per and interp.uniform_spacing(ax) is None:
                raise ValueError(f"periodic axis {i} must have uniform nodes")
        set_("periodic", periodic)
        if not callable(self.sigma):
            sigma = tuple(float(s) for s in np.ravel(real_array("sigma", self.sigma)))
            if len(sigma) != len(axes) or not all(math.isfinite(s) and s >= 0 for s in sigma):
                raise ValueError(f"sigma must hold {len(axes)} finite standard deviations >= 0, got {self.sigma}")
            set_("sigma", sigma)
        set_("steps", integer("steps", self.steps, 1))
        check_horizon(self, set_)
        set_("quad_nodes", integer("quad_nodes", self.quad_nodes, 1))
        if self.quad_nodes > MAX_QUAD_NODES:
            raise ValueError(f"quad_nodes must be <= {MAX_QUAD_NODES}, got {self.quad_nodes}")
        lam = real_number("collision_cost", self.collision_cost)
        if not (math.isfinite(lam) and lam >= 0):
            raise ValueError(f"collision_cost must be a finite number >= 0, got {self.collision_cost}")
        set_("collision_cost", lam)

    @property
    def shape(self) -> tuple[int, ...]:
        """``(T, n1, ..., nN)``: the value table's shape."""
        return (self.steps, *(len(a) for a in self.axes))

    @property
    def n_states(self) -> int:
        return int(np.prod(self.shape[1:]))

    @property
    def n_controls(self) -> int:
        return int(self.controls.shape[0])

    def noisy_axes(self) -> tuple[int, ...]:
        """Axes that carry noise (all of them when ``sigma`` is a function)."""
        return tuple(range(len(self.axes))) if callable(self.sigma) else tuple(i for i, s in enumerate(self.sigma)
                                                                               if s > 0)

    @property
    def n_successors(self) -> int:
        """``K``: successor entries per state-action pair (per axis: 2 corners, times the quadrature
        points on a noisy axis, or its window of :func:`_window` nodes)."""
        noisy = self.noisy_axes()
        return math.prod((_window(self, i) or 2 * self.quad_nodes) if i in noisy else 2 for i in range(len(self.axes)))


def check_horizon(mdp, set_) -> None:
    """Checks ``gamma``, ``horizon`` and ``terminal`` (a GridMDP's or an ExplicitMDP's); a horizon sets ``steps``."""
    H = loop_count("horizon", mdp.horizon, 1, none_ok=True)
    if H is None and mdp.terminal is not None:
        raise ValueError("terminal is the cost of a finite horizon's last stage: give horizon=H with it")
    set_("gamma", discount(mdp.gamma, H))
    if H is not None and isinstance(mdp, GridMDP):
        if mdp.steps not in (1, H):
            raise ValueError(f"a finite-horizon MDP's functions see the stage k = 0 .. H-1, so steps is H = {H}; "
                             f"got steps={mdp.steps}")
        if mdp.terminal is not None and not callable(mdp.terminal):
            raise TypeError(f"terminal must be a function terminal(x, xp), got {mdp.terminal!r}")
        set_("steps", H)
    set_("horizon", H)


def wrapped(mdp: GridMDP, x):
    """``x [..., N]`` with every periodic axis reduced into ``[lo, lo + n h)`` (JAX): where a simulated state
    or a quadrature point lies on a periodic axis."""
    out = []
    for i, (ax, per) in enumerate(zip(mdp.axes, mdp.periodic, strict=True)):
        if per:
            period = len(ax) * (ax[1] - ax[0])
            out.append(ax[0] + jnp.mod(x[..., i] - ax[0], period))
        else:
            out.append(x[..., i])
    return jnp.stack(out, -1)


def node_states(mdp: GridMDP, xp=np):
    """``[S, N]`` coordinates of every node, C order over the axes."""
    mesh = xp.meshgrid(*(xp.asarray(a) for a in mdp.axes), indexing="ij")
    return xp.stack([m.reshape(-1) for m in mesh], axis=-1)


def _strides(mdp: GridMDP) -> tuple[int, ...]:
    """Flat-index stride of each axis (C order)."""
    sizes = tuple(len(a) for a in mdp.axes)
    return tuple(int(math.prod(sizes[i + 1:])) for i in range(len(sizes)))


def _axis_corners(mdp: GridMDP, i: int, p) -> list:
    """The two nodes around positions ``p [...]`` on axis ``i`` (:func:`gpi_jax.dp.interp.axis_corners`):
    ``[(flat offset, weight)] * 2``, the offset being the node index times the axis' stride."""
    (i0, i1), (w0, w1) = interp.axis_corners(mdp.axes[i], p, mdp.periodic[i], jnp)
    stride = _strides(mdp)[i]
    return [(i0 * stride, w0), (i1 * stride, w1)]


def _window(mdp: GridMDP, i: int) -> int:
    """Nodes a constant-noise axis' points can reach together (0: the axis takes the per-point form).

    With a constant deviation on a uniform axis, the ``quad_nodes`` points of a pair span a fixed
    ``s (z_max - z_min)`` node units, so their hat weights land on ``W = ceil(span) + 2`` consecutive
    nodes; where ``W < 2 quad_nodes`` (noise under about a node spacing) the window has fewer entries
    than two corners per point. A thousandth of a node is added to the span against rounding.
    """
    h = interp.uniform_spacing(mdp.axes[i])
    if callable(mdp.sigma) or mdp.sigma[i] == 0 or h is None:
        return 0
    z, _ = gauss_hermite(1.0, mdp.quad_nodes)
    with np.errstate(over="ignore"):  # a deviation of many spans (even inf): the per-point form
        span = mdp.sigma[i] / h * (z.max() - z.min()) + 1e-3
    width = np.ceil(span) + 2  # inf for an infinite span
    return int(width) if width < 2 * len(z) else 0


def _axis_entries(mdp: GridMDP, i: int, mean, sig) -> list:
    """Axis ``i``'s ``[(flat offset, probability)]`` of the points ``mean + sig z`` (``[...]`` each)."""
    z, w = gauss_hermite(1.0, mdp.quad_nodes)
    if i not in mdp.noisy_axes():
        return _axis_corners(mdp, i, mean)
    width = _window(mdp, i)
    if not width:
        return [(ix, float(wj) * wc) for zj, wj in zip(z, w, strict=True)
                for ix, wc in _axis_corners(mdp, i, mean + sig * float(zj))]
    ax, n, stride = mdp.axes[i], len(mdp.axes[i]), _strides(mdp)[i]
    h = interp.uniform_spacing(ax)
    pos = ((mean - ax[0]) / h)[..., None] + (sig / h)[..., None] * jnp.asarray(z, mean.dtype)  # [..., P] node units
    pos = pos if mdp.periodic[i] else jnp.clip(pos, 0, n - 1)
    base, wts, _ = interp_kernel(pos, jnp.asarray(w, mean.dtype), xp=jnp, width=width)
    node = base.astype(jnp.int32)[..., None] + jnp.arange(width, dtype=jnp.int32)
    node = jnp.mod(node, n) if mdp.periodic[i] else jnp.minimum(node, n - 1)  # beyond the edge: no mass
    return [(node[..., j] * stride, wts[..., j]) for j in range(width)]


def entries(mdp: GridMDP, k, x, u, dtype=jnp.float32) -> tuple[list, jax.Array]:
    """Successor entries of the pairs ``(x [..., N], u [..., m])`` (one leading shape) at step ``k`` (JAX).

    The product rule factors over the axes: each axis takes its Gauss-Hermite points (one point, the
    mean, on a noise-free axis) times the two nodes around each, summed onto a window of consecutive
    nodes where the noise is constant and narrow (:func:`_window`), and the ``K`` entries are the
    tensor product of those per-axis lists (:attr:`GridMDP.n_successors` of them).

    Returns:
        ``(entries, cost [...])``: ``K`` pairs ``(node index [...] int32, probability [...])``.
    """
    mean = jnp.broadcast_to(jnp.asarray(mdp.step(k, x, u, jnp), dtype), x.shape)
    sig = jnp.broadcast_to(jnp.asarray(mdp.sigma(k, x, u, jnp) if callable(mdp.sigma) else mdp.sigma, dtype),
                           x.shape)
    per_axis = [_axis_entries(mdp, i, mean[..., i], sig[..., i]) for i in range(len(mdp.axes))]
    cost = jnp.broadcast_to(jnp.asarray(mdp.cost(k, x, u, jnp), dtype), x.shape[:-1])
    return interp.tensor_product(per_axis), cost


def expected(pairs: list, c: jax.Array) -> jax.Array:
    """``sum_j p_j c[index_j]`` over the entries of :func:`entries` (``c [S]``), accumulated entry by
    entry: XLA fuses it into one loop, with no ``[..., K]`` temporaries."""
    out = 0.0
    for idx, p in pairs:
        out = out + p * c.at[idx].get(mode="promise_in_bounds", wrap_negative_indices=False)
    return out


def all_pairs(x, u, xp=jnp):
    """Every state with every control, laid out whole (``x [B, N]``, ``u [A, m]`` -> ``[B, A, N]``,
    ``[B, A, m]``), so that the user's functions need not broadcast."""
    B, (A, m), N = x.shape[0], u.shape, x.shape[1]
    return xp.broadcast_to(x[:, None, :], (B, A, N)), xp.broadcast_to(u[None, :, :], (B, A, m))


def successors(mdp: GridMDP, k, x, dtype=jnp.float32):
    """Successor entries of states ``x [B, N]`` under every control, at step ``k`` (JAX, jit-able).

    Returns:
        ``(succ [B, A, K] int32, prob [B, A, K], cost [B, A])``; each row of ``prob`` sums to 1.
    """
    pairs, cost = entries(mdp, k, *all_pairs(x, jnp.asarray(mdp.controls, dtype)), dtype)
    return jnp.stack([e[0] for e in pairs], -1), jnp.stack([e[1] for e in pairs], -1), cost


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class StoredModel:
    """The successor entries of every step, state and control, kept (the stored path).

    Row-major: a pair's ``K`` entries lie together, so that a policy's rows are picked as contiguous
    runs; a grid MDP's backup sums them one after another (:func:`expected`), the same arithmetic as
    the matrix-free path. :meth:`as_bcoo` gives the same entries as JAX's sparse matrix.
    """

    succ: jax.Array  # [T, S, A, K] int32 successor nodes
    prob: jax.Array  # [T, S, A, K] their probabilities (summing to 1 over K)
    cost: jax.Array  # [T, S, A]
    occupied: jax.Array  # [T, S]: 1 where the node is outside the free space

    def as_bcoo(self) -> jax.experimental.sparse.BCOO:
        """``P [T, S A, S]`` as a BCOO matrix, its steps and state-action rows batch dimensions (each
        row ``K`` entries, duplicates not summed): ``jax.vmap(lambda p, v: p @ v)(P, V)`` is the
        expected next value of every pair."""
        from jax.experimental import sparse  # here: only this needs it, and it brings scipy's sparse linalg along

        T, S, A, K = self.succ.shape
        rows = lambda a: a.reshape(T, S * A, K)  # noqa: E731
        return sparse.BCOO((rows(self.prob), rows(self.succ)[..., None]), shape=(T, S * A, S))


def occupied_nodes(mdp: GridMDP, dtype=jnp.float32) -> jax.Array:
    """``[T, S]`` (``[H + 1, S]`` with a horizon: stage ``H`` too): 1.0 where node ``s`` at step ``k`` is
    outside the free space (0 everywhere without ``free``)."""
    stages = mdp.steps + (mdp.horizon is not None)
    if mdp.free is None:
        return jnp.zeros((stages, mdp.n_states), dtype)
    x = node_states(mdp, jnp)
    return jnp.stack([1.0 - jnp.asarray(mdp.free(k, x, jnp), dtype) for k in range(stages)])


def chunked_states(mdp: GridMDP, chunk: int, dtype=jnp.float32, *, multiple: int = 1) -> jax.Array:
    """``[C, chunk, N]``: the nodes' coordinates in ``C`` batches (``ceil(S / chunk)`` rounded up to a
    multiple of ``multiple``), padded with copies of the last node (their results are cut off)."""
    x = node_states(mdp, np)  # numpy: built at once, not op by op on the device
    n = -(-mdp.n_states // chunk)
    n = -(-n // multiple) * multiple
    x = np.concatenate([x, np.repeat(x[-1:], n * chunk - mdp.n_states, 0)]).reshape(n, chunk, -1)
    return jnp.asarray(x, dtype)


def _build_chunks(mdp: GridMDP, chunk: int, dtype) -> tuple[jax.Array, jax.Array]:
    """``(x [C, B, N], start [C])``: the nodes in ``C = ceil(S / B)`` batches of ``B = min(chunk, S)``, the
    last one ending at node ``S - 1`` (it overlaps the one before: those rows are computed twice, alike)."""
    x = node_states(mdp, np)
    B = min(chunk, mdp.n_states)
    start = np.minimum(np.arange(-(-mdp.n_states // B)) * B, mdp.n_states - B)
    return jnp.asarray(x[start[:, None] + np.arange(B)], dtype), jnp.asarray(start, jnp.int32)


@functools.partial(jax.jit, static_argnums=(0, 1, 2), donate_argnums=5)
def _stored_step(mdp: GridMDP, k: int, dtype, x_chunks, start, model: tuple) -> tuple:
    """Step ``k``'s entries written chunk by chunk into ``model = (succ [T, S, A, K], prob [T, S, A, K],
    cost [T, S, A])``, in place (the buffers are donated): the build holds the model once, not a
    stacked copy beside it."""
    u = jnp.asarray(mdp.controls, dtype)

    def per_chunk(c, m):
        pairs, cost = entries(mdp, k, *all_pairs(x_chunks[c], u), dtype)
        at, zero = start[c], jnp.int32(0)
        put = lambda a, b, *pos: lax.dynamic_update_slice(a, b[None], (jnp.int32(k), *pos))  # noqa: E731
        return (put(m[0], jnp.stack([e[0] for e in pairs], -1), at, zero, zero),
                put(m[1], jnp.stack([e[1] for e in pairs], -1), at, zero, zero), put(m[2], cost, at, zero))

    return lax.fori_loop(0, x_chunks.shape[0], per_chunk, model)


@jax.jit
def _all_finite(*arrays) -> jax.Array:
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(a)) for a in arrays]))


def stored_model(mdp: GridMDP, dtype=jnp.float32, chunk: int = 16384) -> StoredModel:
    """Every successor entry computed once, in state chunks of ``chunk``; refuses non-finite ones.

    The build is compiled once per ``mdp`` object and step (JAX's cache), so solving the same MDP again
    reuses it.
    """
    dt = jnp.dtype(dtype)
    x_chunks, start = _build_chunks(mdp, chunk, dt)
    T, K, S, A = mdp.steps, mdp.n_successors, mdp.n_states, mdp.n_controls
    model = (jnp.zeros((T, S, A, K), jnp.int32), jnp.zeros((T, S, A, K), dt), jnp.zeros((T, S, A), dt))
    for k in range(T):
        model = _stored_step(mdp, k, dt, x_chunks, start, model)
    succ, prob, cost = model
    if not bool(_all_finite(prob, cost)):
        raise ValueError("step, sigma or cost returned non-finite values on the grid's nodes (check them)")
    return StoredModel(succ=succ, prob=prob, cost=cost, occupied=occupied_nodes(mdp, dtype))
