"""Table policies: controllers read from a GPI table.

Every controller follows the shared contract ``controller(k, state) -> (v, w)``
with ``k`` the course step (reference ``r_k``) and ``state`` the world state
``(x, y, theta)`` as numpy (theta need not be wrapped).

Modes:
    ``"lookup"``: the stored greedy ``(v, w)``, multilinearly interpolated over
    ``(ex, ey, eth)`` at step ``k`` (eth periodic, ex/ey clamped to the grid).
    ``"nearest"``: the stored greedy control at the nearest node.
    ``"lookahead"``: one-step lookahead with the table's value: minimise
    ``stage cost + E[lambda 1(outside F) + gamma V(k+1, e')]`` over the table's
    controls, with the same Gauss-Hermite quadrature and multilinear
    interpolation as the transition model, but from the exact (off-node) state.
    On grid nodes it reproduces the solver's Q-values, hence its greedy policy.

The same policy functions are pure JAX (:meth:`TablePolicy.batch`), so many
closed loops run at once under ``vmap`` (:func:`gpi_jax.control.simulate.run_seeds`).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from gpi_jax import problem as pb
from gpi_jax.control.controller import DEFAULT_POLICY_MODE, POLICY_MODES
from gpi_jax.dp.grid import multilinear, periodic_index
from gpi_jax.dp.kernels import gauss_hermite, interp_kernel, kernel_1d, kernel_width
from gpi_jax.io.tables import Table, check_table, load_table
from gpi_jax.problem import Problem

__all__ = ["TablePolicy", "load_policy", "POLICY_MODES"]


_FAR = 1e6  # [m]: positions are clamped to +-_FAR before the float32 lookup


class TablePolicy:
    """A controller from a loaded :class:`gpi_jax.io.tables.Table` (see module docstring for modes).

    Args:
        table: the loaded table.
        mode: one of :data:`POLICY_MODES`.
        problem: the problem the controller is used with; it must be the one the table was solved
            for (checked, :class:`gpi_jax.io.tables.TableError` naming the fields that differ). ``None``
            uses the table's own, which a user cost cannot be rebuilt from: pass it then.
    """

    def __init__(self, table: Table, mode: str = DEFAULT_POLICY_MODE, *, problem: Problem | None = None) -> None:
        if mode not in POLICY_MODES:
            raise ValueError(f"mode must be one of {POLICY_MODES}, got {mode!r}")
        if problem is not None:
            check_table(table, problem)
        self.table, self.mode, self.problem = table, mode, problem or table.problem
        grid = table.grid
        self._origin = jnp.asarray([table.axes[1][0], table.axes[2][0]], jnp.float32)
        self._spacing = jnp.asarray(grid.spacing[:2], jnp.float32)
        self._theta = jnp.asarray(table.axes[3], jnp.float32)  # [H], any spacing
        self._policy = jnp.asarray(table.policy)  # [T, X, Y, H, 2]
        self._controls = jnp.asarray(table.controls, jnp.float32)  # [A, 2]
        if mode == "lookahead":
            from gpi_jax.dp.transitions import edge_padded, occupancy

            # One node of padding past the extent, filled by the edge rule: indices clipped into it
            # follow the rule at any distance.
            occ, val = edge_padded(grid.edge_rule, occupancy(self.problem, grid), table.value, xp=np)
            cont = self.problem.collision_cost * occ[..., None] + self.problem.gamma * val
            self._cont = jnp.asarray(cont, jnp.float32)  # [T, X + 2, Y + 2, H]
            self._quad_nodes = int(table.model["quad_nodes"])
            # Noise standard deviations in node units (x, y; the heading's in units of its narrowest
            # gap, which bounds the width there); each axis' kernel has a static width.
            spacing = (*grid.spacing[:2], float(np.min(grid.theta_spacing())))
            if callable(self.problem.sigma):  # per table control [A], in node units
                v, w = table.controls[:, 0], table.controls[:, 1]
                sig = [np.broadcast_to(np.asarray(sg, float), v.shape) for sg in pb.noise_std(self.problem, v, w)]
                self._sig = tuple(jnp.asarray(sg / h, jnp.float32) for sg, h in zip(sig, spacing, strict=True))
                self._widths = tuple(kernel_width(float(np.max(sg)) / h, self._quad_nodes)
                                     for sg, h in zip(sig, spacing, strict=True))
            else:
                self._sig = tuple(float(sg) / float(h) for sg, h in zip(self.problem.sigma, spacing, strict=True))
                self._widths = tuple(kernel_width(sg, self._quad_nodes) for sg in self._sig)
        self.n_bad_states = 0  # calls with a non-finite state (answered with problem.safe_control)
        self._single = jax.jit(self.batch)
        # Compile now, not in the loop, with the argument types __call__ passes (jnp ones trace again).
        self._single(np.int32(0), np.zeros(3, np.float32)).block_until_ready()

    def _frac(self, ex, ey, eth):
        """Fractional node indices of an error state (the heading's continuous across the seam)."""
        return ((ex - self._origin[0]) / self._spacing[0], (ey - self._origin[1]) / self._spacing[1],
                periodic_index(eth, self._theta, jnp))

    def _kernel(self, f: jax.Array, axis: int) -> tuple[jax.Array, jax.Array]:
        """Node indices ``[A, W]`` (unclamped) and probabilities ``[A, W]`` around successor ``f [A]``.

        ``f`` is a fractional index for x and y, and the heading [rad] for ``axis == 2``.
        """
        width = self._widths[axis]
        sig = self._sig[axis]
        if axis < 2 and not callable(self.problem.sigma):
            base, wts, _ = kernel_1d(f, sig, self._quad_nodes, xp=jnp, width=width)
        elif axis < 2:  # one deviation per control
            z, wq = gauss_hermite(1.0, self._quad_nodes)
            pos = f[:, None] + sig[:, None] * jnp.asarray(z, jnp.float32)
            base, wts, _ = interp_kernel(pos, jnp.asarray(wq, jnp.float32), xp=jnp, width=width)
        else:
            if callable(self.problem.sigma):
                s_th = pb.noise_std(self.problem, self._controls[:, 0], self._controls[:, 1], jnp)[2]
                scale = jnp.broadcast_to(jnp.asarray(s_th, jnp.float32), f.shape)[:, None]  # [A, 1] rad
                z, wq = gauss_hermite(1.0, self._quad_nodes)
            else:
                scale = self.problem.sigma[2]
                z, wq = gauss_hermite(scale, self._quad_nodes)
            pos = periodic_index(f[:, None] + scale * jnp.asarray(z, jnp.float32), self._theta, jnp)
            base, wts, _ = interp_kernel(pos, jnp.asarray(wq, jnp.float32), xp=jnp, width=width)
        return base[:, None] + jnp.arange(width), wts

    def q_values(self, k: jax.Array, state: jax.Array) -> jax.Array:
        """Lookahead Q-values ``[A]`` of every table control at world ``state [3]``, step ``k``.

        The noise is diagonal and the interpolation multilinear, so the expectation over the
        quadrature points factors into one 1-D kernel per axis around the noise-free successor
        (:func:`gpi_jax.dp.kernels.kernel_1d`, as in the transition model): ``W_x x W_y x W_t``
        nodes per control instead of ``8 n^3`` interpolation corners.
        """
        p = self.problem
        t = k % self.table.grid.nt
        rx, ry, alpha = pb.reference(p, t, jnp)
        ex, ey, eth = state[0] - rx, state[1] - ry, pb.wrap_angle(state[2] - alpha, jnp)
        v, w = self._controls[:, 0], self._controls[:, 1]  # [A]
        sx_, sy_, sth_ = pb.error_step(p, t, ex, ey, eth, v, w, jnp)  # [A], noise-free successor
        fx, fy, _ = self._frac(sx_, sy_, sth_)
        cont = self._cont[(t + 1) % self.table.grid.nt]  # [X + 2, Y + 2, H], padded by the edge rule
        X, Y, H = cont.shape[0] - 2, cont.shape[1] - 2, cont.shape[2]
        (ix, wx), (iy, wy), (it, wt) = (self._kernel(f, axis) for axis, f in enumerate((fx, fy, sth_)))
        vals = cont[jnp.clip(ix, -1, X)[:, :, None, None] + 1, jnp.clip(iy, -1, Y)[:, None, :, None] + 1,
                    (it % H)[:, None, None, :]]  # [A, Wx, Wy, Wt]
        expect = jnp.einsum("axyt,ax,ay,at->a", vals, wx, wy, wt)
        return pb.stage_cost(p, ex, ey, eth, v, w, jnp) + expect

    def batch(self, k: jax.Array, state: jax.Array) -> jax.Array:
        """Pure JAX policy: ``(k [], state [3]) -> u [2]`` (vmap it for batches)."""
        p = self.problem
        if self.mode == "lookahead":
            u = self._controls[jnp.argmin(self.q_values(k, state))]
        else:
            t = k % self.table.grid.nt
            rx, ry, alpha = pb.reference(p, t, jnp)
            fx, fy, ft = self._frac(state[0] - rx, state[1] - ry, pb.wrap_angle(state[2] - alpha, jnp))
            pol = self._policy[t]
            if self.mode == "nearest":
                X, Y, H = pol.shape[:3]
                i = jnp.clip(jnp.round(fx), 0, X - 1).astype(jnp.int32)
                j = jnp.clip(jnp.round(fy), 0, Y - 1).astype(jnp.int32)
                u = pol[i, j, jnp.round(ft).astype(jnp.int32) % H]
            else:
                u = multilinear(pol, fx, fy, ft, jnp)
        return jnp.stack([jnp.clip(u[0], *p.v_bounds), jnp.clip(u[1], *p.w_bounds)])

    def __call__(self, k: int, state) -> tuple[float, float]:
        """``(v, w)`` at course step ``k`` (any integer) and world ``state [3]``.

        A non-finite state gives :attr:`gpi_jax.Problem.safe_control` and is counted in
        ``n_bad_states``; a state of another shape raises ``ValueError``.
        """
        x, finite = pb.checked_state(state)
        if not finite:
            self.n_bad_states += 1
            return self.problem.safe_control
        # In float32 a finite state beyond its range would become inf (and the control NaN): the
        # position is clamped far past any grid, which the lookup clamps anyway, and the heading
        # reduced in float64 first (every mode is 2 pi periodic in it).
        x = np.array([*np.clip(x[:2], -_FAR, _FAR), pb.wrap_angle(x[2])])
        # numpy arguments take jit's C++ dispatch path: a jnp.asarray per call cost 0.1-0.15 ms.
        u = np.asarray(self._single(np.int32(int(k) % self.table.grid.nt), x.astype(np.float32)))
        return float(u[0]), float(u[1])


def load_policy(path, mode: str = DEFAULT_POLICY_MODE, *, problem: Problem | None = None) -> TablePolicy:
    """A controller from a GPI table file (see the module docstring and :class:`TablePolicy`).

    Args:
        mode: one of :data:`gpi_jax.control.controller.POLICY_MODES` (``"lookup"``, ``"nearest"``,
            ``"lookahead"``); default ``"lookup"``.
        problem: checked against the table's record (refused on a mismatch); default the table's own.
    """
    return TablePolicy(load_table(path), mode=mode, problem=problem)
