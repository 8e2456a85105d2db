r"""Any MDP on a grid: the user's dynamics ``step(k, x, u, xp)`` on an N-dimensional box (N = 1..4).

The successor of node ``x`` under control ``u`` at step ``k`` is ``step(k, x, u) + diag(sigma) z`` with
``z`` standard normal. Its law is replaced by a discrete one on the nodes, as for the tracking model
(:mod:`gpi_jax.dp.kernels`): each noisy axis takes ``quad_nodes`` Gauss-Hermite points (mean and
variance exact), and each point of the product rule spreads its probability multilinearly over the
``2^N`` nodes around it (clamped at the box's edges, wrapped on periodic axes). So each state-action
pair has ``K = quad_nodes^d 2^N`` successor entries (``d`` noisy axes): ``succ [.., K]`` node indices
and ``prob [.., K]`` probabilities, computed in JAX by :func:`successors` (matrix-free) or once and
stored (:func:`stored_model`).

With the free-space test ``free(k, x, xp)``, a successor node outside the free space pays
``collision_cost`` (as the tracking model's occupancy does):

.. math:: Q_k(x, u) = \ell_k(x, u)
          + \sum_j p_j \big(\lambda\, \mathbb{1}[x_j \notin F_{k+1}] + \gamma V_{k+1}(x_j)\big).

:func:`to_sa_pairs` writes the same MDP in QuantEcon's state-action-pair form ``(R, Q)``.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from gpi_jax.dp.kernels import MAX_QUAD_NODES, QUAD_NODES, gauss_hermite
from gpi_jax.problem.inputs import integer

__all__ = ["GridMDP", "StoredModel", "node_states", "stored_model", "successors", "to_sa_pairs"]


def _axis(a, i: int) -> tuple[float, ...]:
    arr = np.ravel(np.asarray(a, dtype=float))
    if arr.size < 2 or not np.all(np.isfinite(arr)) or not np.all(np.diff(arr) > 0):
        raise ValueError(f"axes[{i}] must hold at least 2 finite, strictly increasing nodes, got {arr.size} nodes")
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

    def __post_init__(self) -> None:
        set_ = lambda name, val: object.__setattr__(self, name, val)  # noqa: E731 - frozen
        if not callable(self.step) or not callable(self.cost):
            raise TypeError("step and cost must be functions step(k, x, u, xp) and cost(k, x, u, xp)")
        axes = tuple(_axis(a, i) for i, a in enumerate(self.axes))
        if not 1 <= len(axes) <= 4:
            raise ValueError(f"a grid MDP has 1 to 4 axes, got {len(axes)}")
        set_("axes", axes)
        controls = np.asarray(self.controls, dtype=float)
        controls = controls[:, None] if controls.ndim == 1 else controls
        if controls.ndim != 2 or controls.shape[0] < 1 or not np.all(np.isfinite(controls)):
            raise ValueError(f"controls must be [A >= 1, m] finite values, got shape {controls.shape}")
        set_("controls", controls)
        periodic = tuple(bool(p) for p in (self.periodic or (False,) * len(axes)))
        if len(periodic) != len(axes):
            raise ValueError(f"periodic holds {len(periodic)} flags for {len(axes)} axes")
        for i, (ax, per) in enumerate(zip(axes, periodic, strict=True)):
            if per and not np.allclose(np.diff(ax), ax[1] - ax[0], rtol=1e-9, atol=0):
                raise ValueError(f"periodic axis {i} must have uniform nodes")
        set_("periodic", periodic)
        if not callable(self.sigma):
            sigma = tuple(float(s) for s in np.ravel(np.asarray(self.sigma, dtype=float)))
            if len(sigma) != len(axes) or not all(math.isfinite(s) and s >= 0 for s in sigma):
                raise ValueError(f"sigma must hold {len(axes)} finite standard deviations >= 0, got {self.sigma}")
            set_("sigma", sigma)
        if not 0.0 < float(self.gamma) < 1.0:
            raise ValueError(f"gamma must lie in (0, 1), got {self.gamma}")
        set_("gamma", float(self.gamma))
        set_("steps", integer("steps", self.steps, 1))
        set_("quad_nodes", integer("quad_nodes", self.quad_nodes, 1))
        if self.quad_nodes > MAX_QUAD_NODES:
            raise ValueError(f"quad_nodes must be <= {MAX_QUAD_NODES}, got {self.quad_nodes}")
        if not (math.isfinite(float(self.collision_cost)) and self.collision_cost >= 0):
            raise ValueError(f"collision_cost must be a finite number >= 0, got {self.collision_cost}")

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
        """``K``: successor entries per state-action pair."""
        return self.quad_nodes ** len(self.noisy_axes()) * 2 ** len(self.axes)


def node_states(mdp: GridMDP, xp=np):
    """``[S, N]`` coordinates of every node, C order over the axes."""
    mesh = xp.meshgrid(*(xp.asarray(a) for a in mdp.axes), indexing="ij")
    return xp.stack([m.reshape(-1) for m in mesh], axis=-1)


def _quadrature(mdp: GridMDP) -> tuple[np.ndarray, np.ndarray]:
    """``(z [P, N], w [P])``: the product Gauss-Hermite rule over the noisy axes (zeros elsewhere)."""
    noisy = mdp.noisy_axes()
    z1, w1 = gauss_hermite(1.0, mdp.quad_nodes)
    pts, wts = [], []
    for combo in itertools.product(range(len(z1)), repeat=len(noisy)):
        z = np.zeros(len(mdp.axes))
        for axis, j in zip(noisy, combo, strict=True):
            z[axis] = z1[j]
        pts.append(z)
        wts.append(float(np.prod([w1[j] for j in combo])))
    return np.array(pts), np.array(wts)


def _corners(mdp: GridMDP, pos):
    """Multilinear corners of points ``pos [..., N]``: ``(flat node index [..., 2^N], weight [..., 2^N])``."""
    idx_axes, w_axes = [], []
    for i, (ax, per) in enumerate(zip(mdp.axes, mdp.periodic, strict=True)):
        n, lo, h = len(ax), ax[0], (ax[-1] - ax[0]) / (len(ax) - 1)
        p = pos[..., i]
        if per:
            f = (p - lo) / h
            i0 = jnp.floor(f)
            t = f - i0
            i0 = jnp.mod(i0.astype(jnp.int32), n)
            i1 = jnp.mod(i0 + 1, n)
        elif np.allclose(np.diff(ax), h, rtol=1e-9, atol=0):  # uniform: arithmetic, no search
            f = jnp.clip((p - lo) / h, 0, n - 1)
            i0 = jnp.clip(jnp.floor(f), 0, n - 2).astype(jnp.int32)
            t = f - i0
            i1 = i0 + 1
        else:
            nodes = jnp.asarray(ax, dtype=pos.dtype)
            pc = jnp.clip(p, ax[0], ax[-1])
            i0 = jnp.clip(jnp.searchsorted(nodes, pc, side="right") - 1, 0, n - 2).astype(jnp.int32)
            t = (pc - nodes[i0]) / (nodes[i0 + 1] - nodes[i0])
            i1 = i0 + 1
        idx_axes.append((i0, i1))
        w_axes.append((1 - t, t))
    strides = np.cumprod((1,) + tuple(len(a) for a in mdp.axes[::-1]))[:-1][::-1]
    idx, wts = [], []
    for corner in itertools.product((0, 1), repeat=len(mdp.axes)):
        flat = sum(int(strides[i]) * idx_axes[i][c] for i, c in enumerate(corner))
        wt = math.prod(w_axes[i][c] for i, c in enumerate(corner))
        idx.append(flat)
        wts.append(wt)
    return jnp.stack(idx, -1), jnp.stack(wts, -1)


def successors(mdp: GridMDP, k, x, dtype=jnp.float32):
    """Successor entries of states ``x [B, N]`` under every control, at step ``k`` (JAX, jit-able).

    Returns:
        ``(succ [B, A, K] int32, prob [B, A, K], cost [B, A])``; each row of ``prob`` sums to 1.
    """
    u = jnp.asarray(mdp.controls, dtype)  # [A, m]
    B, A, N = x.shape[0], u.shape[0], x.shape[1]
    # Every pair laid out whole, so that the user's functions need not broadcast.
    xb = jnp.broadcast_to(x[:, None, :], (B, A, N))
    ub = jnp.broadcast_to(u[None, :, :], (B, A, u.shape[1]))
    mean = jnp.broadcast_to(jnp.asarray(mdp.step(k, xb, ub, jnp), dtype), (B, A, N))
    sig = jnp.asarray(mdp.sigma(k, xb, ub, jnp) if callable(mdp.sigma) else mdp.sigma, dtype)
    z, wq = (jnp.asarray(a, dtype) for a in _quadrature(mdp))  # [P, N], [P]
    pos = mean[:, :, None, :] + jnp.broadcast_to(sig, mean.shape)[:, :, None, :] * z  # [B, A, P, N]
    idx, wc = _corners(mdp, pos)  # [B, A, P, 2^N]
    succ = idx.reshape(B, A, -1)
    prob = (wq[:, None] * wc).reshape(B, A, -1)
    cost = jnp.broadcast_to(jnp.asarray(mdp.cost(k, xb, ub, jnp), dtype), (B, A))
    return succ, prob, cost


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class StoredModel:
    """The successor entries of every step, state and control, kept (the stored path)."""

    succ: jax.Array  # [T, S, A, K] int32
    prob: jax.Array  # [T, S, A, K]
    cost: jax.Array  # [T, S, A]
    occupied: jax.Array  # [T, S]: 1 where the node is outside the free space


def occupied_nodes(mdp: GridMDP, dtype=jnp.float32) -> jax.Array:
    """``[T, S]``: 1.0 where node ``s`` at step ``k`` is outside the free space (0 everywhere without ``free``)."""
    x = node_states(mdp, jnp)
    if mdp.free is None:
        return jnp.zeros((mdp.steps, mdp.n_states), dtype)
    return jnp.stack([1.0 - jnp.asarray(mdp.free(k, x, jnp), dtype) for k in range(mdp.steps)])


def stored_model(mdp: GridMDP, dtype=jnp.float32, chunk: int = 65536) -> StoredModel:
    """Every successor entry computed once, in state chunks of ``chunk``; refuses non-finite ones."""
    x = node_states(mdp, jnp).astype(dtype)
    fn = jax.jit(successors, static_argnums=(0, 1, 3))
    per_k = []
    for k in range(mdp.steps):
        parts = [fn(mdp, k, x[i:i + chunk], dtype) for i in range(0, mdp.n_states, chunk)]
        per_k.append(tuple(jnp.concatenate(p) for p in zip(*parts, strict=True)))
    succ, prob, cost = (jnp.stack(a) for a in zip(*per_k, strict=True))
    if not (bool(jnp.all(jnp.isfinite(prob))) and bool(jnp.all(jnp.isfinite(cost)))):
        raise ValueError("step, sigma or cost returned non-finite values on the grid's nodes (check them)")
    return StoredModel(succ=succ, prob=prob, cost=cost, occupied=occupied_nodes(mdp, dtype))


def to_sa_pairs(mdp: GridMDP):
    """The stationary MDP in QuantEcon's state-action-pair form.

    Returns:
        ``(R [L], Q [L, S] scipy CSR, s_indices [L], a_indices [L])`` with ``L = S A``, ``R`` the
        stage cost plus the expected collision charge (QuantEcon maximises: pass ``-R``).
    """
    import scipy.sparse as sp

    if mdp.steps != 1:
        raise ValueError(f"the state-action-pair form is for stationary MDPs (steps == 1), got steps={mdp.steps}")
    m = stored_model(mdp, jnp.float64 if jax.config.read("jax_enable_x64") else jnp.float32)
    S, A = mdp.n_states, mdp.n_controls
    succ, prob = np.asarray(m.succ[0]).reshape(S * A, -1), np.asarray(m.prob[0], dtype=float).reshape(S * A, -1)
    rows = np.repeat(np.arange(S * A), succ.shape[1])
    Q = sp.csr_matrix((prob.ravel(), (rows, succ.ravel())), shape=(S * A, S))
    R = np.asarray(m.cost[0], dtype=float).reshape(-1) + mdp.collision_cost * (Q @ np.asarray(m.occupied[0], float))
    return R, Q, np.repeat(np.arange(S), A), np.tile(np.arange(A), S)
