"""The table policy: one controller read from a table of any kind (tracking, grid MDP).

``policy(k, state) -> u``: ``k`` the step (taken modulo the table's ``T``), ``state`` the
controller's state as numpy: the tracking problem's world state ``(x, y, theta)`` (the policy
looks up the error state against the reference ``r_k``), a grid MDP's state ``[N]``.

Modes (:data:`gpi_jax.control.controller.POLICY_MODES`):
    ``"lookup"``: the stored greedy control, multilinearly interpolated between the table's nodes
    (:func:`gpi_jax.dp.interp.corners`: periodic axes wrap, the others clamp to the box);
    ``"nearest"``: the stored greedy control at the nearest node;
    ``"lookahead"``: one-step lookahead on the table's value from the exact, off-node state
    (:mod:`gpi_jax.control.lookahead`); on grid nodes it reproduces the solver's greedy policy.

The contract for a bad state is the same for every kind: a state of another shape raises
``ValueError``; a non-finite one is counted in ``n_bad_states`` and answered with the problem's
``safe_control``; one outside the table's box is clamped to it and counted in ``n_clamped``. The
policy is pure JAX too (:meth:`TablePolicy.batch`), so many closed loops run at once under
``vmap`` (:mod:`gpi_jax.control.rollout`).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from gpi_jax import problem as pb
from gpi_jax.control.controller import DEFAULT_POLICY_MODE, POLICY_MODES
from gpi_jax.control.lookahead import MDPLookahead, TrackingLookahead
from gpi_jax.dp.interp import corners
from gpi_jax.io.format import Table, TableError
from gpi_jax.io.tables import check_table, load_table
from gpi_jax.problem.inputs import integer

__all__ = ["TablePolicy", "load_policy", "POLICY_MODES"]


_FAR = 1e6  # state coordinates are clamped to +-_FAR before the float32 lookup


class _Tracking:
    """The tracking kind: world state to error state against the reference; controls clipped to ``U``."""

    periodic, periods, n_state = (False, False, True), (None, None, 2 * np.pi), 3

    def __init__(self, table: Table, problem, mode: str) -> None:
        if problem is not None:
            check_table(table, problem)
        self.problem = problem or table.problem
        self.safe_control = tuple(self.problem.safe_control)
        self.lookahead = TrackingLookahead(table, self.problem) if mode == "lookahead" else None

    def observe(self, k, state):
        p = self.problem
        rx, ry, alpha = pb.reference(p, k, jnp)
        return jnp.stack([state[0] - rx, state[1] - ry, pb.wrap_angle(state[2] - alpha, jnp)])

    def clip(self, u):
        p = self.problem
        return jnp.stack([jnp.clip(u[0], *p.v_bounds), jnp.clip(u[1], *p.w_bounds)])

    def prepare(self, x: np.ndarray) -> np.ndarray:
        # In float32 a finite state beyond its range would become inf (and the control NaN): the
        # position is clamped far past any grid, and the heading reduced in float64 first.
        x, finite = pb.checked_state(x)
        return np.array([*np.clip(x[:2], -_FAR, _FAR), pb.wrap_angle(x[2])]) if finite else None


class _GridMDP:
    """The grid-MDP kind: the state is the table's own; periodic axes from its record."""

    periods = None

    def __init__(self, table: Table, mdp, mode: str) -> None:
        if mdp is not None:
            from gpi_jax.io.mdp_tables import check_mdp

            check_mdp(table, mdp)
        elif mode == "lookahead":
            raise ValueError("mode 'lookahead' needs the GridMDP (its step and cost): pass problem=mdp")
        self.problem = mdp
        self.periodic = tuple(bool(p) for p in table.mdp["periodic"])
        self.n_state = len(self.periodic)
        self.safe_control = tuple(float(v) for v in np.ravel(table.mdp["safe_control"]))
        self.lookahead = MDPLookahead(table, mdp) if mode == "lookahead" else None

    def observe(self, _k, state):
        return state

    def clip(self, u):
        return u

    def prepare(self, x: np.ndarray) -> np.ndarray:
        try:
            x = np.asarray(x, dtype=float)
        except (TypeError, ValueError):
            raise ValueError(f"state must be {self.n_state} numbers, got {x!r}") from None
        if x.shape != (self.n_state,):
            raise ValueError(f"state must have shape ({self.n_state},), got {x.shape}")
        return np.clip(x, -_FAR, _FAR) if np.all(np.isfinite(x)) else None


_KINDS = {"tracking": _Tracking, "grid_mdp": _GridMDP}


class TablePolicy:
    """A controller from a loaded :class:`gpi_jax.io.format.Table` of any kind (see the module docstring).

    Args:
        table: the loaded table.
        mode: one of :data:`POLICY_MODES`.
        problem: what the controller is used with, checked against the table's record
            (:class:`TableError` naming the fields that differ): a tracking table's
            :class:`gpi_jax.Problem` (``None``: the table's own, which a user cost cannot be rebuilt
            from), a grid-MDP table's :class:`gpi_jax.GridMDP` (needed for ``"lookahead"``).
    """

    def __init__(self, table: Table, mode: str = DEFAULT_POLICY_MODE, *, problem=None) -> None:
        if mode not in POLICY_MODES:
            raise ValueError(f"mode must be one of {POLICY_MODES}, got {mode!r}")
        if table.kind not in _KINDS:
            raise TableError(f"table {table.path!r} is of kind {table.kind!r}; a TablePolicy reads "
                             f"{sorted(_KINDS)}")
        self.table, self.mode = table, mode
        self._kind = _KINDS[table.kind](table, problem, mode)
        self.problem = self._kind.problem
        T = table.value.shape[0]
        self._T = T
        # a finite horizon: stages past H hold its last one
        self._hold = bool(table.mdp.get("horizon")) or getattr(table.problem, "horizon", None) is not None
        self._axes = tuple(np.asarray(a) for a in table.state_axes)
        self._lo = jnp.asarray([a[0] for a in self._axes], jnp.float32)
        self._hi = jnp.asarray([a[-1] for a in self._axes], jnp.float32)
        self._open = jnp.asarray([not p for p in self._kind.periodic])
        self._policy = jnp.asarray(table.policy.reshape(T, -1, table.controls.shape[1]))  # [T, S, m]
        self._controls = jnp.asarray(table.controls, jnp.float32)  # [A, m]
        self.n_bad_states = 0  # calls with a non-finite state (answered with safe_control)
        self.n_clamped = 0  # calls with a state outside the table's box (clamped to it)
        self._single = jax.jit(self._flagged)
        # Compile now, not in the loop, with the argument types __call__ passes (jnp ones trace again).
        self._single(np.int32(0), np.zeros(self._kind.n_state, np.float32)).block_until_ready()

    @property
    def safe_control(self) -> tuple[float, ...]:
        """What a non-finite state is answered with."""
        return self._kind.safe_control

    def q_values(self, k: jax.Array, state: jax.Array) -> jax.Array:
        """Lookahead Q-values ``[A]`` of every table control at ``state``, step ``k`` (mode ``"lookahead"``)."""
        if self._kind.lookahead is None:
            raise ValueError(f"q_values needs mode 'lookahead', this policy's is {self.mode!r}")
        return self._kind.lookahead.q_values(self._stage(k), state)

    def batch(self, k: jax.Array, state: jax.Array) -> jax.Array:
        """Pure JAX policy: ``(k [], state [n]) -> u [m]`` (vmap it for batches)."""
        t = self._stage(k)
        return self._control(t, state, None if self.mode == "lookahead" else self._kind.observe(t, state))

    def _stage(self, k):
        """The table stage of step ``k``: modulo the period, or (a finite horizon) at most the last."""
        return jnp.minimum(k, self._T - 1) if self._hold else k % self._T

    def _control(self, t, state, x):
        """The control at stage ``t`` of ``state``, whose table coordinates are ``x [N]`` (lookup and nearest)."""
        if self.mode == "lookahead":
            return self._kind.clip(self._controls[jnp.argmin(self.q_values(t, state))])
        idx, wts = corners(self._axes, self._kind.periodic, x[None], jnp, self._kind.periods)  # [1, 2^N]
        table = self._policy[t]  # [S, m]
        if self.mode == "nearest":
            return self._kind.clip(table[idx[0, jnp.argmax(wts[0])]])
        return self._kind.clip((wts[0][:, None] * table[idx[0]]).sum(0))

    def _flagged(self, t, state):
        """``[m + 1]``: the control, then 1.0 where the state lies outside the box (one array: one transfer)."""
        x = self._kind.observe(t, state)
        outside = jnp.any(self._open & ((x < self._lo) | (x > self._hi)))
        u = self._control(t, state, x)
        return jnp.concatenate([u, outside[None].astype(u.dtype)])

    def __call__(self, k: int, state) -> tuple[float, ...]:
        """The control at step ``k`` (any integer) and ``state`` (module docstring for the contract)."""
        x = self._kind.prepare(state)
        if x is None:
            self.n_bad_states += 1
            return self.safe_control
        step = integer("k", k, 0 if self._hold else -math.inf)  # 1.5 is no step (int() truncated it)
        # numpy arguments take jit's C++ dispatch path: a jnp.asarray per call cost 0.1-0.15 ms.
        t = min(step, self._T - 1) if self._hold else step % self._T
        out = np.asarray(self._single(np.int32(t), x.astype(np.float32))).tolist()
        self.n_clamped += out[-1] > 0
        return tuple(out[:-1])


def load_policy(path, mode: str = DEFAULT_POLICY_MODE, *, problem=None) -> TablePolicy:
    """A controller from a table file of any kind (see the module docstring and :class:`TablePolicy`).

    Args:
        mode: one of :data:`gpi_jax.control.controller.POLICY_MODES` (``"lookup"``, ``"nearest"``,
            ``"lookahead"``); default ``"lookup"``.
        problem: checked against the table's record (refused on a mismatch); default the table's own.
    """
    return TablePolicy(load_table(path), mode=mode, problem=problem)
