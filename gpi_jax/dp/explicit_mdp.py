"""A finite MDP given by its arrays, in QuantEcon's forms: for users who already have ``(P, R)``.

Two forms, as ``quantecon.markov.DiscreteDP`` takes them:

- **product**: ``R [S, A]`` and ``Q [S, A, S]`` (dense); a reward of ``-inf`` marks an infeasible
  action (with ``maximize=True``; ``+inf`` cost with ``maximize=False``);
- **state-action pairs**: ``R [L]``, ``Q [L, S]`` (dense or any scipy sparse matrix),
  ``s_indices [L]`` and ``a_indices [L]``; pairs that are not listed are infeasible.

:func:`gpi_jax.solve_mdp` solves it on the stored path with the same operators, stopping rule and
guarantees as a :class:`gpi_jax.GridMDP` (it has no ``step`` to recompute, so no matrix-free path).
The value it returns is in the form's own sense: rewards maximised by default, as QuantEcon does.

The solver's layout is dense, ``[S, A, K]`` with ``A`` one more than the largest action index; its
bytes are estimated before it is built, and it is refused where it exceeds the memory available, or
where the action indices are labels so sparse that numbering each state's actions 0, 1, ... would
make it 64 times smaller (``a_indices=[0, 10**9]``).
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from gpi_jax.dp.grid_mdp import StoredModel, check_horizon
from gpi_jax.dp.settings import discount_sum
from gpi_jax.problem.inputs import real_array

__all__ = ["ExplicitMDP"]

_ROW_SUM_TOL = 1e-6
# The dense layout [S, A, K] pads the pairs not listed. Past this many slots, it is refused when a per-state
# numbering of the actions would make it this many times smaller (action labels, not indices).
_PADDED_SLOTS = 2**24
_MAX_PADDING = 64


def _pair_form(R, Q, s_indices, a_indices, maximize: bool):
    """``(R [L], Q [L, S] scipy CSR, s [L], a [L])`` from either form, infeasible product pairs dropped."""
    import scipy.sparse as sp

    R = real_array("R", R)
    if sp.issparse(Q) and Q.dtype.kind not in ("b", "i", "u", "f"):
        raise TypeError(f"Q must hold real probabilities, got {Q.dtype} values")
    if R.ndim == 2:
        if s_indices is not None or a_indices is not None:
            raise ValueError("s_indices and a_indices belong to the state-action-pair form (R [L]), not R [S, A]")
        if sp.issparse(Q):
            raise ValueError("with R [S, A], Q is a dense [S, A, S] array; a sparse Q [L, S] goes with the "
                             "state-action-pair form (R [L], s_indices, a_indices)")
        S, A = R.shape
        Q = real_array("Q", Q, bools=True)
        if Q.shape != (S, A, S):
            raise ValueError(f"Q must have shape (S, A, S) = {(S, A, S)} for R of shape {R.shape}, got {Q.shape}")
        wrong = np.flatnonzero(R.ravel() == (np.inf if maximize else -np.inf))
        if wrong.size:  # QuantEcon marks an infeasible action by the reward -inf (here also the cost +inf)
            s0, a0 = divmod(int(wrong[0]), A)
            raise ValueError(f"R[{s0}, {a0}] is {R.ravel()[wrong[0]]}: an infeasible action is marked by "
                             f"{'-inf (a reward to maximise)' if maximize else '+inf (a cost to minimise)'}")
        keep = ~np.isinf(R.ravel())
        s, a = np.repeat(np.arange(S), A)[keep], np.tile(np.arange(A), S)[keep]
        return R.ravel()[keep], sp.csr_matrix(Q.reshape(S * A, S)[keep]), s, a
    if R.ndim != 1:
        raise ValueError(f"R must be [S, A] (product form) or [L] (state-action pairs), got shape {R.shape}")
    if s_indices is None or a_indices is None:
        raise ValueError("the state-action-pair form (R [L]) needs s_indices and a_indices")
    s, a = (np.asarray(v) for v in (s_indices, a_indices))
    if s.shape != R.shape or a.shape != R.shape or not (np.issubdtype(s.dtype, np.integer)
                                                        and np.issubdtype(a.dtype, np.integer)):
        raise ValueError(f"s_indices and a_indices must be integer arrays of R's length {R.size}, "
                         f"got shapes {s.shape} and {a.shape}")
    if not sp.issparse(Q) and np.ndim(Q) != 2:
        raise ValueError(f"Q must be [L, S] (one row per pair) in the state-action-pair form, got shape {np.shape(Q)}")
    Q = sp.csr_matrix(Q if sp.issparse(Q) else real_array("Q", Q, bools=True), dtype=float)
    if Q.shape[0] != R.size:
        raise ValueError(f"Q must have one row per pair: {R.size} rows, got {Q.shape[0]}")
    return R, Q, s, a


def _check(R, Q, s, a, S: int, in_order: bool) -> None:
    """Refuses bad probabilities, rewards or indices, naming the first bad pair."""
    if R.size == 0:
        raise ValueError("the MDP has no state-action pair")
    if (s < 0).any() or (s >= S).any() or (a < 0).any():
        raise ValueError(f"s_indices must lie in [0, {S}) and a_indices be >= 0")
    bad = np.flatnonzero(~np.isfinite(R))
    if bad.size:
        raise ValueError(f"R is not finite at pair {bad[0]} (state {s[bad[0]]}, action {a[bad[0]]}): {R[bad[0]]}")
    if Q.nnz and (not np.all(np.isfinite(Q.data)) or Q.data.min() < 0):
        raise ValueError("Q holds negative or non-finite probabilities")
    sums = np.asarray(Q.sum(axis=1)).ravel()
    bad = np.flatnonzero(np.abs(sums - 1.0) > _ROW_SUM_TOL)
    if bad.size:
        raise ValueError(f"Q's row for state {s[bad[0]]}, action {a[bad[0]]} sums to {sums[bad[0]]:.9g}, not 1")
    order = None if in_order else np.lexsort((a, s))  # not s (max a + 1) + a: that overflows int64
    if order is not None and np.any((np.diff(s[order]) == 0) & (np.diff(a[order]) == 0)):
        raise ValueError("a state-action pair is listed twice in s_indices / a_indices")
    listed = np.unique(s)
    if listed.size != S:  # the first state missing, found without an [S] array (S may be huge)
        gap = np.flatnonzero(listed != np.arange(listed.size, dtype=listed.dtype))
        raise ValueError(f"state {int(gap[0]) if gap.size else listed.size} has no feasible action")


def _in_order(s, a, S: int) -> bool:
    """Whether the pairs are every state's actions ``0 .. A-1``, state by state (no duplicate possible)."""
    A = s.size // S if S else 0
    return bool(A * S == s.size and A and np.array_equal(s, np.repeat(np.arange(S), A))
                and np.array_equal(a, np.tile(np.arange(A), S)))


@dataclasses.dataclass(frozen=True, eq=False)
class ExplicitMDP:
    """A stationary finite MDP from ``(R, Q)`` (compared and hashed by identity).

    Attributes:
        R: rewards (``maximize``) or costs: ``[S, A]``, or ``[L]`` with ``s_indices``/``a_indices``.
        Q: transition probabilities: ``[S, A, S]``, or ``[L, S]`` dense or scipy sparse.
        gamma: discount in ``(0, 1)`` (QuantEcon's ``beta``).
        s_indices, a_indices: ``[L]`` state and action of each pair (the pair form only).
        maximize: ``R`` is a reward to maximise (QuantEcon's convention), else a cost to minimise.
        horizon: ``H`` stages of a finite-horizon MDP (``None``: discounted, infinite); ``gamma`` may then
            be 1, and :func:`gpi_jax.solve_mdp` runs backward induction (QuantEcon's ``backward_induction``).
        terminal: with ``horizon``, ``[S]`` the reward (or cost) of ending in each state (default 0).
    """

    R: np.ndarray
    Q: object
    gamma: float
    s_indices: np.ndarray | None = None
    a_indices: np.ndarray | None = None
    maximize: bool = True
    horizon: int | None = None
    terminal: np.ndarray | None = None

    def __post_init__(self) -> None:
        set_ = lambda name, val: object.__setattr__(self, name, val)  # noqa: E731 - frozen
        check_horizon(self, set_)
        if not isinstance(self.maximize, (bool, np.bool_)):
            raise TypeError(f"maximize must be True or False, got {self.maximize!r}")
        set_("maximize", bool(self.maximize))
        R, Q, s, a = _pair_form(self.R, self.Q, self.s_indices, self.a_indices, self.maximize)
        in_order = _in_order(s, a, Q.shape[1])
        _check(R, Q, s, a, Q.shape[1], in_order)
        if self.terminal is not None:
            term = real_array("terminal", self.terminal)
            if term.shape != (Q.shape[1],) or not np.all(np.isfinite(term)):
                raise ValueError(f"terminal must hold {Q.shape[1]} finite values (one per state), "
                                 f"got shape {term.shape}")
            set_("terminal", term)
        set_("_pairs", (R, Q, s, a))
        set_("_regular", in_order and bool(np.all(np.diff(Q.indptr) == self.n_successors)))
        self._check_layout()

    steps = 1
    free = None
    collision_cost = 0.0

    @property
    def n_states(self) -> int:
        return int(self._pairs[1].shape[1])

    @property
    def n_controls(self) -> int:
        """``A``: one more than the largest action index."""
        return int(self._pairs[3].max()) + 1

    @property
    def shape(self) -> tuple[int, int]:
        """``(1, S)``: the value table's shape."""
        return (1, self.n_states)

    @property
    def n_successors(self) -> int:
        """``K``: the most nonzero entries of one row of ``Q`` (every row is padded to it)."""
        return max(int(np.diff(self._pairs[1].indptr).max()), 1)

    def model_bytes(self, itemsize: int = 4) -> int:
        """Bytes of the dense entries ``[S, A, K]`` (int32 successors and probabilities), the costs
        ``[S, A]`` and the occupancy ``[S]``, in ``itemsize``-byte floats."""
        S, A, K = self.n_states, self.n_controls, self.n_successors
        return K * S * A * (4 + itemsize) + S * A * itemsize + S * itemsize

    def _check_layout(self, itemsize: int = 4, copies: int = 1) -> None:
        """Refuses a dense layout that pads far more than it must, or whose ``copies`` exceed the memory available.

        Raises:
            ValueError: naming ``S``, ``A``, ``K``, the listed pairs and the bytes.
        """
        from gpi_jax.dp.memory import require_bytes

        _, _, s, _ = self._pairs
        S, A, K, L = self.n_states, self.n_controls, self.n_successors, s.size
        most = int(np.bincount(s, minlength=S).max())  # A with each state's actions numbered 0, 1, ...
        if S * A > _PADDED_SLOTS and A > _MAX_PADDING * most:
            raise ValueError(f"a_indices reach {A - 1}: the dense layout [S, A] = [{S}, {A}] would hold {S * A} slots "
                             f"for {L} listed pairs; number each state's actions 0, 1, ... (then A = {most}, the "
                             "most actions of one state) and map the policy's indices back")
        require_bytes(copies * self.model_bytes(itemsize), f"the dense entries [S, A, K] = [{S}, {A}, {K}] take",
                      f" ({copies} cop{'y' if copies == 1 else 'ies'}, {itemsize}-byte floats)")

    def stored_model(self, dtype=jnp.float32) -> StoredModel:
        """The entries in the solver's layout ``[1, S, A, K]``, built on the device; infeasible pairs cost ``+inf``.

        Where every pair is listed once in order (``s = 0, 0, ..., a = 0, 1, ...``) with ``K`` entries,
        the CSR arrays are that layout already and each is copied once, converted as it is copied
        (on a CPU the device array then shares the copy's buffer: no second copy); otherwise a
        compiled scatter places each entry.

        Raises:
            ValueError: the host copy and the device entries would not fit the memory available
                (checked before allocating), or ``R`` would overflow ``dtype`` once discounted.
        """
        dt = np.dtype(jax.dtypes.canonicalize_dtype(jnp.dtype(dtype)))  # what jnp.asarray(., dtype) makes
        self._check_layout(dt.itemsize, copies=2)
        self.check_overflow(dt, self.gamma)
        R, Q, s, a = self._pairs
        S, A, K = self.n_states, self.n_controls, self.n_successors
        cost = -R if self.maximize else R
        if self._regular:  # the CSR arrays are the layout: one copy each, no temporary
            succ = _placed(Q.indices.reshape(S, A, K), np.int32)
            prob, cost = _placed(Q.data.reshape(S, A, K), dt), _placed(cost.reshape(S, A), dt)
        else:
            succ, prob, cost = _scatter(
                jnp.asarray(Q.data, dt), jnp.asarray(Q.indices, jnp.int32), jnp.asarray(Q.indptr, jnp.int32),
                jnp.asarray(s, jnp.int32), jnp.asarray(a, jnp.int32), jnp.asarray(cost, dt), S=S, A=A, K=K)
        return StoredModel(succ=succ, prob=prob, cost=cost, occupied=jnp.zeros((1, S), dt))

    def terminal_values(self, dtype) -> jax.Array:
        """``[S]``: the terminal cost (the negated reward when ``maximize``), 0 without ``terminal``."""
        term = np.zeros(self.n_states) if self.terminal is None else self.terminal
        return jnp.asarray(-term if self.maximize else term, dtype)

    def check_overflow(self, dtype, gamma: float) -> None:
        """Refuses rewards whose discounted values (and their differences) would overflow ``dtype``."""
        big, limit = float(np.abs(self._pairs[0]).max()), float(jnp.finfo(dtype).max)
        if self.terminal is not None:
            big = max(big, float(np.abs(self.terminal).max()))
        most = big * discount_sum(gamma, self.horizon) + (big if self.horizon else 0.0)
        if not 2 * most < limit:  # a value, and a residual (twice one), must stay finite
            raise ValueError(f"R reaches |R| = {big:.3g}: with gamma={gamma} the values reach "
                             f"{most:.3g} and their differences twice that, beyond "
                             f"{np.dtype(dtype).name}'s largest {limit:.3g}; scale R down or solve in float64")


def _placed(a: np.ndarray, dtype) -> jax.Array:
    """``a`` as a ``[1, ...]`` device array of ``dtype``: converted into one 64-byte-aligned host buffer, which a
    CPU device takes without a copy (an unaligned one it copies)."""
    n = a.size * np.dtype(dtype).itemsize
    raw = np.empty(n + 64, np.uint8)
    off = -raw.ctypes.data % 64
    buf = raw[off:off + n].view(dtype).reshape(a.shape)
    np.copyto(buf, a, casting="unsafe")
    return jax.device_put(buf[None])  # the step axis, as a view: x[None] on the device would copy


@functools.partial(jax.jit, static_argnames=("S", "A", "K"))
def _scatter(data, indices, indptr, s, a, cost, *, S: int, A: int, K: int):
    """``(succ, prob [1, S, A, K], cost [1, S, A])`` from CSR entries: entry ``e`` of row ``r`` goes to slot
    ``e - indptr[r]`` of pair ``(s[r], a[r])``; unlisted slots hold probability 0, unlisted pairs cost inf."""
    e = jnp.arange(data.shape[0], dtype=jnp.int32)
    row = jnp.searchsorted(indptr, e, side="right").astype(jnp.int32) - 1
    at = (s[row], a[row], e - indptr[row])
    succ = jnp.zeros((S, A, K), jnp.int32).at[at].set(indices, unique_indices=True)
    prob = jnp.zeros((S, A, K), data.dtype).at[at].set(data, unique_indices=True)
    cost = jnp.full((S, A), jnp.inf, cost.dtype).at[s, a].set(cost, unique_indices=True)
    return succ[None], prob[None], cost[None]
