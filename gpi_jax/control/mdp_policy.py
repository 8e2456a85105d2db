"""The greedy policy of a solved :class:`gpi_jax.GridMDP` as a controller, in any dimension.

``policy(k, x) -> u``: the control of the policy table at state ``x [N]`` and step ``k`` (taken
modulo ``T``), by multilinear interpolation of the stored controls' values (``"lookup"``) or the
nearest node's control (``"nearest"``). Periodic axes wrap. A state outside the box on a
non-periodic axis is clamped to it and counted in ``n_clamped`` (the controllers' contract); a
non-finite state gets the first control and is counted in ``n_bad_states``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from gpi_jax.dp.grid_mdp import GridMDP, corners

__all__ = ["MDP_POLICY_MODES", "MDPPolicy"]

#: How :class:`MDPPolicy` reads its table.
MDP_POLICY_MODES = ("lookup", "nearest")


class MDPPolicy:
    """A controller from ``mdp`` and its solved ``policy_index [T, n1, ..., nN]`` (e.g. ``MDPResult``).

    Args:
        mdp: the solved :class:`GridMDP`.
        policy_index: ``[T, n1, ..., nN]`` control indices (``solve_mdp(mdp).policy_index``).
        mode: one of :data:`MDP_POLICY_MODES`.
    """

    def __init__(self, mdp: GridMDP, policy_index, mode: str = "lookup") -> None:
        if not isinstance(mdp, GridMDP):
            raise TypeError(f"mdp must be a GridMDP, got {type(mdp).__name__}")
        if mode not in MDP_POLICY_MODES:
            raise ValueError(f"mode must be one of {MDP_POLICY_MODES}, got {mode!r}")
        idx = np.asarray(policy_index)
        if idx.shape != mdp.shape:
            raise ValueError(f"policy_index has shape {idx.shape}, expected {mdp.shape} for this MDP")
        if idx.min() < 0 or idx.max() >= mdp.n_controls:
            raise ValueError(f"policy_index holds indices outside [0, {mdp.n_controls})")
        self.mdp, self.mode = mdp, mode
        self._controls = jnp.asarray(mdp.controls[idx.reshape(mdp.steps, -1)], jnp.float32)  # [T, S, m]
        self._lo = np.array([a[0] for a in mdp.axes])
        self._hi = np.array([a[-1] for a in mdp.axes])
        self._open = ~np.asarray(mdp.periodic)
        self.n_clamped = 0
        self.n_bad_states = 0
        self._single = jax.jit(self.batch)

    def batch(self, k, x) -> jax.Array:
        """Pure JAX: ``(k [], x [N]) -> u [m]`` (vmap it for batches)."""
        table = self._controls[jnp.mod(k, self.mdp.steps)]  # [S, m]
        x = jnp.asarray(x, jnp.float32)
        idx, wts = corners(self.mdp, x[None, :])  # [1, 2^N]
        if self.mode == "nearest":
            return table[idx[0, jnp.argmax(wts[0])]]
        return (wts[0][:, None] * table[idx[0]]).sum(0)

    def __call__(self, k: int, x) -> np.ndarray:
        """The control ``u [m]`` at step ``k`` and state ``x [N]`` (numpy)."""
        x = np.asarray(x, dtype=float)
        if x.shape != (len(self.mdp.axes),):
            raise ValueError(f"state must have shape ({len(self.mdp.axes)},), got {x.shape}")
        if not np.all(np.isfinite(x)):
            self.n_bad_states += 1
            return np.asarray(self.mdp.controls[0], dtype=float)
        outside = self._open & ((x < self._lo) | (x > self._hi))
        if outside.any():
            self.n_clamped += 1
            x = np.where(self._open, np.clip(x, self._lo, self._hi), x)
        return np.asarray(self._single(np.int32(int(k) % self.mdp.steps), x.astype(np.float32)), dtype=float)
