"""The transition model as explicit sparse matrices (state-action pairs), for other MDP solvers:
the tracking model's (:func:`to_csr`) and a grid MDP's (:func:`to_sa_pairs`).

QuantEcon's ``DiscreteDP``, pymdptoolbox and the tests' brute-force references read the model in
this form; the solver never builds it.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from gpi_jax.dp.grid import Grid
from gpi_jax.dp.grid_mdp import GridMDP, stored_model
from gpi_jax.dp.transitions import TransitionModel, edge_padded

__all__ = ["MDPMatrices", "csr_blocks", "to_csr", "to_sa_pairs"]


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
    occ, _ = edge_padded(model.edge_rule, occ, pad=(1, 1), xp=np)  # [T, X + 2, Y + 2]: the edge rule
    for k0 in range(0, T, k_block):
        ks = np.arange(k0, min(T, k0 + k_block))
        k, i, j, l, iv, iw = np.meshgrid(ks, *(np.arange(n) for n in (X, Y, H, V, W)), indexing="ij")
        k, i, j, l, iv, iw = (a.ravel() for a in (k, i, j, l, iv, iw))  # state-major, then v, w
        # A coupled model keeps every kernel per control pair.
        ixy, ith = (iv * W + iw, iv * W + iw) if model.coupled else (iv, iw)
        xi = i[:, None] + sx[k, l, ixy][:, None] + a_  # [P, Wx] unclamped
        yj = j[:, None] + sy[k, l, ixy][:, None] + b_
        tl = (l[:, None] + st[k, l, ith][:, None] + c_) % H
        px, py, pt = kx[k, l, ixy], ky[k, l, ixy], kt[k, l, ith]
        kn = (k + 1) % T
        hit = occ[kn[:, None, None], np.clip(xi, -1, X)[:, :, None] + 1, np.clip(yj, -1, Y)[:, None, :] + 1]
        xi, yj = np.clip(xi, 0, X - 1), np.clip(yj, 0, Y - 1)  # successors beyond the extent: the edge node's value
        prob = px[:, :, None, None] * py[:, None, :, None] * pt[:, None, None, :]  # [P, Wx, Wy, Wt]
        cols = ((kn[:, None, None, None] * X + xi[:, :, None, None]) * Y + yj[:, None, :, None]) * H \
            + tl[:, None, None, :]
        p_hit = (prob.sum(-1) * hit).sum((1, 2))
        n_pairs = k.size
        rows = np.repeat(np.arange(n_pairs), Wx * Wy * Wt)
        P = sp.csr_matrix((prob.ravel(), (rows, cols.ravel())), shape=(n_pairs, S))
        P.sum_duplicates()
        yield P, (cs[i, j, l] + cu[iv, iw] + model.collision_cost * p_hit).astype(np.float64)


def to_csr(grid: Grid, model: TransitionModel, *, max_states: int = 2_000_000) -> MDPMatrices:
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


def to_sa_pairs(mdp: GridMDP):
    """A stationary :class:`~gpi_jax.dp.grid_mdp.GridMDP` in QuantEcon's state-action-pair form.

    Returns:
        ``(R [L], Q [L, S] scipy CSR, s_indices [L], a_indices [L])`` with ``L = S A``, ``R`` the
        stage cost plus the expected collision charge (QuantEcon maximises: pass ``-R``).
    """
    import scipy.sparse as sp

    if not isinstance(mdp, GridMDP):
        raise TypeError(f"mdp must be a GridMDP (an ExplicitMDP is in this form already), got {type(mdp).__name__}")
    if mdp.steps != 1:
        raise ValueError(f"the state-action-pair form is for stationary MDPs (steps == 1), got steps={mdp.steps}")
    m = stored_model(mdp, jnp.float64 if jax.config.read("jax_enable_x64") else jnp.float32)
    S, A = mdp.n_states, mdp.n_controls
    P = m.as_bcoo()
    succ, prob = np.asarray(P.indices[0, ..., 0]), np.asarray(P.data[0], dtype=float)  # [S A, K]
    rows = np.repeat(np.arange(S * A), succ.shape[1])
    Q = sp.csr_matrix((prob.ravel(), (rows, succ.ravel())), shape=(S * A, S))
    R = np.asarray(m.cost[0], dtype=float).reshape(-1) + mdp.collision_cost * (Q @ np.asarray(m.occupied[0], float))
    return R, Q, np.repeat(np.arange(S), A), np.tile(np.arange(A), S)
