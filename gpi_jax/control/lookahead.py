"""One-step lookahead on a table's value: the Q-values of every control at an exact, off-node state.

``Q(k, x, u) = cost(k, x, u) + E[lambda 1(x' outside F) + gamma V(k + 1, x')]``, with the same
quadrature and interpolation as the table's own transition model; on grid nodes it reproduces the
solver's Q-values, hence its greedy policy. One class per problem kind, each a pure-JAX
``q_values(k, state) -> [A]``:

* :class:`TrackingLookahead`: the noise is diagonal and the interpolation multilinear, so the
  expectation factors into one 1-D kernel per axis around the noise-free successor
  (:func:`gpi_jax.dp.kernels.kernel_1d`, as in the transition model): ``W_x x W_y x W_t`` nodes per
  control instead of ``8 n^3`` interpolation corners;
* :class:`MDPLookahead`: a grid MDP's successor entries of the state under every control
  (:func:`gpi_jax.dp.grid_mdp.successors`), its own product rule.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from gpi_jax import problem as pb
from gpi_jax.dp.interp import periodic_index
from gpi_jax.dp.kernels import gauss_hermite, interp_kernel, kernel_1d, kernel_width

__all__ = ["MDPLookahead", "TrackingLookahead"]


class TrackingLookahead:
    """Lookahead Q-values of a tracking table (``state`` the world state ``[3]``)."""

    def __init__(self, table, problem) -> None:
        from gpi_jax.dp.transitions import edge_padded, occupancy

        grid = table.grid
        self.problem, self.nt = problem, grid.nt
        self._origin = jnp.asarray([table.axes[1][0], table.axes[2][0]], jnp.float32)
        self._spacing = jnp.asarray(grid.spacing[:2], jnp.float32)
        self._theta = jnp.asarray(table.axes[3], jnp.float32)  # [H], any spacing
        self._controls = jnp.asarray(table.controls, jnp.float32)  # [A, 2]
        # One node of padding past the extent, filled by the edge rule: indices clipped into it
        # follow the rule at any distance.
        occ, val = edge_padded(grid.edge_rule, occupancy(problem, grid), table.value, xp=np)
        self._cont = jnp.asarray(problem.collision_cost * occ[..., None] + problem.gamma * val,
                                 jnp.float32)  # [T, X + 2, Y + 2, H]
        self._quad_nodes = int(table.model["quad_nodes"])
        # Noise standard deviations in node units (x, y; the heading's in units of its narrowest
        # gap, which bounds the width there); each axis' kernel has a static width (for a noise that
        # depends on the control, the widest over the table's controls).
        self._units = (*grid.spacing[:2], float(np.min(grid.theta_spacing())))
        if callable(problem.sigma):
            v, w = table.controls[:, 0], table.controls[:, 1]
            sig = [np.broadcast_to(np.asarray(sg, float), v.shape) for sg in pb.noise_std(problem, v, w)]
            self._sig = None
            self._widths = tuple(kernel_width(float(np.max(sg)) / h, self._quad_nodes)
                                 for sg, h in zip(sig, self._units, strict=True))
        else:
            self._sig = tuple(float(sg) / float(h) for sg, h in zip(problem.sigma, self._units, strict=True))
            self._widths = tuple(kernel_width(sg, self._quad_nodes) for sg in self._sig)

    def _kernel(self, f: jax.Array, axis: int, controls: jax.Array) -> tuple[jax.Array, jax.Array]:
        """Node indices ``[A, W]`` (unclamped) and probabilities ``[A, W]`` around successor ``f [A]``.

        ``f`` is a fractional index for x and y, and the heading [rad] for ``axis == 2``; ``controls
        [A, 2]`` set the noise where it depends on them.
        """
        width, p = self._widths[axis], self.problem
        if callable(p.sigma):  # one deviation per control, in node units (x, y) or radians (heading)
            sd = pb.noise_std(p, controls[:, 0], controls[:, 1], jnp)[axis]
            sd = jnp.broadcast_to(jnp.asarray(sd, jnp.float32), f.shape)[:, None]  # [A, 1]
            scale = sd / self._units[axis] if axis < 2 else sd
            z, wq = gauss_hermite(1.0, self._quad_nodes)
        elif axis < 2:
            base, wts, _ = kernel_1d(f, self._sig[axis], self._quad_nodes, xp=jnp, width=width)
            return base[:, None] + jnp.arange(width), wts
        else:
            scale = p.sigma[2]
            z, wq = gauss_hermite(scale, self._quad_nodes)
        pos = f[:, None] + scale * jnp.asarray(z, jnp.float32)
        if axis == 2:
            pos = periodic_index(pos, self._theta, jnp)
        base, wts, _ = interp_kernel(pos, jnp.asarray(wq, jnp.float32), xp=jnp, width=width)
        return base[:, None] + jnp.arange(width), wts

    def q_values(self, k: jax.Array, state: jax.Array) -> jax.Array:
        """Q-values ``[A]`` of every table control at world ``state [3]``, course step ``k``."""
        return self.q_controls(k, state, self._controls)

    def q_controls(self, k: jax.Array, state: jax.Array, controls: jax.Array) -> jax.Array:
        """Q-values ``[B]`` of any ``controls [B, 2]`` (within the bounds) at world ``state [3]``, step ``k``."""
        p = self.problem
        t = k % self.nt
        rx, ry, alpha = pb.reference(p, t, jnp)
        ex, ey, eth = state[0] - rx, state[1] - ry, pb.wrap_angle(state[2] - alpha, jnp)
        v, w = controls[:, 0], controls[:, 1]  # [B]
        sx_, sy_, sth_ = pb.error_step(p, t, ex, ey, eth, v, w, jnp)  # [A], noise-free successor
        fx, fy = (sx_ - self._origin[0]) / self._spacing[0], (sy_ - self._origin[1]) / self._spacing[1]
        cont = self._cont[(t + 1) % self.nt]  # [X + 2, Y + 2, H], padded by the edge rule
        X, Y, H = cont.shape[0] - 2, cont.shape[1] - 2, cont.shape[2]
        (ix, wx), (iy, wy), (it, wt) = (self._kernel(f, axis, controls) for axis, f in enumerate((fx, fy, sth_)))
        vals = cont[jnp.clip(ix, -1, X)[:, :, None, None] + 1, jnp.clip(iy, -1, Y)[:, None, :, None] + 1,
                    (it % H)[:, None, None, :]]  # [A, Wx, Wy, Wt]
        expect = jnp.einsum("axyt,ax,ay,at->a", vals, wx, wy, wt)
        return pb.stage_cost(p, ex, ey, eth, v, w, jnp) + expect


class MDPLookahead:
    """Lookahead Q-values of a grid-MDP table (``state`` the MDP's state ``[N]``)."""

    def __init__(self, table, mdp) -> None:
        from gpi_jax.dp.grid_mdp import occupied_nodes

        self.mdp = mdp
        occ = np.asarray(occupied_nodes(mdp))  # [T, S] (a finite horizon's [H + 1, S])
        val = np.asarray(table.value, np.float32).reshape(len(occ), -1)
        self._cont = jnp.asarray(mdp.collision_cost * occ + mdp.gamma * val, jnp.float32)  # [T, S]

    def q_values(self, k: jax.Array, state: jax.Array) -> jax.Array:
        """Q-values ``[A]`` of every control at ``state [N]``, step ``k``."""
        from gpi_jax.dp.grid_mdp import successors

        T = self.mdp.steps
        t = jnp.minimum(k, T - 1) if self.mdp.horizon is not None else k % T  # past a horizon: its last stage
        succ, prob, cost = successors(self.mdp, t, state[None])  # [1, A, K], [1, A]
        return cost[0] + (prob[0] * self._cont[(t + 1) % len(self._cont)][succ[0]]).sum(-1)
