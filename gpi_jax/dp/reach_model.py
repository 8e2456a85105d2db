r"""A grid MDP's reach-avoid model with the sets tested at the quadrature points, not at the nodes.

Each state-action pair's successor law is the product Gauss-Hermite rule of :mod:`gpi_jax.dp.grid_mdp`:
points ``y_p = step(k, x, u) + sigma z_p`` of probabilities ``w_p``. Here each point is tested against
the sets of stage ``k + 1`` where it lies, in the continuous space:

.. math:: Q_k(x, u) = \sum_p w_p \Big(1[y_p \in \text{target} \setminus \text{avoid}]
          + 1[y_p \notin \text{target} \cup \text{avoid}] \sum_c \lambda_c(y_p)\, P_{k+1}(x_c)\Big),

the points outside both sets spread over their ``2^N`` corner nodes ``x_c`` (multilinear weights
``lambda_c``). ``P`` on the nodes is the probability *as if the node were free* (a node inside a set is
never absorbing in the recursion: it only carries the interpolant), with ``P_H = 0``. Testing points,
not nodes, removes the bias of a spread: a point just outside the avoid set no longer puts part of its
mass on a node inside it. It converges as ``quad_nodes`` grows (the sets' membership is integrated over
the Gaussian by the rule).

The model is a :class:`~gpi_jax.dp.grid_mdp.StoredModel` for the grid backup: entries ``[T, S, A, K]``
(``K = P 2^N``), the cost ``-won`` (the backup minimises ``-P``), no occupancy. Its stages: one where the
sets' point tests and the dynamics are the same at every stage, else one per stage.
"""

from __future__ import annotations

import itertools

import jax.numpy as jnp
import numpy as np

from gpi_jax.dp import interp
from gpi_jax.dp.grid_mdp import GridMDP, StoredModel, all_pairs, node_states, wrapped
from gpi_jax.dp.kernels import gauss_hermite

__all__ = ["point_model", "point_terms", "quadrature_rule"]


def quadrature_rule(mdp: GridMDP) -> tuple[np.ndarray, np.ndarray]:
    """``(z [P, N], w [P])``: the product Gauss-Hermite rule over the noisy axes (0 on the others)."""
    N, noisy = len(mdp.axes), mdp.noisy_axes()
    z1, w1 = gauss_hermite(1.0, mdp.quad_nodes)
    points = list(itertools.product(range(len(z1)), repeat=len(noisy)))
    z = np.zeros((len(points), N))
    w = np.ones(len(points))
    for p, combo in enumerate(points):
        for axis, j in zip(noisy, combo, strict=True):
            z[p, axis], w[p] = z1[j], w[p] * w1[j]
    return z, w


def _marked(fn, k, y):
    if fn is None:
        return jnp.zeros(y.shape[:-1], bool)
    return jnp.broadcast_to(jnp.asarray(fn(k, y, jnp)).astype(bool), y.shape[:-1])


def point_terms(mdp: GridMDP, k, x, u, target, avoid, dtype=jnp.float32):
    """The terms of ``Q_k`` at states ``x [B, N]`` under controls ``u [A, m]`` (module docstring).

    Args:
        k: the stage (an int, or traced where the MDP's functions take one); the sets are tested at ``k + 1``.

    Returns:
        ``(node index [B, A, K] int32, probability [B, A, K], won [B, A])``, ``K = P 2^N``: ``Q_k = won +
        sum prob P_{k+1}[index]``.
    """
    z, w = quadrature_rule(mdp)
    xb, ub = all_pairs(x.astype(dtype), jnp.asarray(u, dtype))
    kd = k % mdp.steps if mdp.horizon is None else k
    mean = jnp.broadcast_to(jnp.asarray(mdp.step(kd, xb, ub, jnp), dtype), xb.shape)
    sig = jnp.broadcast_to(jnp.asarray(mdp.sigma(kd, xb, ub, jnp) if callable(mdp.sigma) else mdp.sigma, dtype),
                           xb.shape)
    y = wrapped(mdp, mean[..., None, :] + sig[..., None, :] * jnp.asarray(z, dtype))  # [B, A, P, N]
    tgt, avd = _marked(target, k + 1, y), _marked(avoid, k + 1, y)
    wp = jnp.asarray(w, dtype)
    idx, wc = interp.corners(mdp.axes, mdp.periodic, y, jnp)  # [B, A, P, 2^N]
    prob = (wp * ~(tgt | avd))[..., None] * wc
    B, A = xb.shape[:2]
    return idx.reshape(B, A, -1).astype(jnp.int32), prob.reshape(B, A, -1).astype(dtype), (wp * (tgt & ~avd)).sum(-1)


def _stage(mdp: GridMDP, k: int, target, avoid, dtype):
    """Stage ``k``'s ``(succ [S, A, K], prob [S, A, K], won [S, A])``."""
    return point_terms(mdp, k, node_states(mdp, jnp), mdp.controls, target, avoid, dtype)


def point_model(mdp: GridMDP, target, avoid, horizon: int, dtype=jnp.float32) -> StoredModel:
    """The reach-avoid model of ``mdp`` over ``horizon`` stages (module docstring).

    Raises:
        ValueError: the step, the noise or the sets are not finite booleans on the points.
    """
    first = _stage(mdp, 0, target, avoid, dtype)
    stages, alike = [first], True
    for k in range(1, horizon):
        nxt = _stage(mdp, k, target, avoid, dtype)
        if alike and all(bool(jnp.array_equal(a, b)) for a, b in zip(first, nxt, strict=True)):
            continue  # one model serves every stage so far
        if alike:
            stages, alike = [first] * k, False
        stages.append(nxt)
    succ, prob, won = (jnp.stack(a) for a in zip(*stages, strict=True))
    if not (bool(jnp.all(jnp.isfinite(prob))) and bool(jnp.all(jnp.isfinite(won)))):
        raise ValueError("step or sigma returned non-finite values on the grid's nodes (check them)")
    return StoredModel(succ=succ, prob=prob, cost=-won, occupied=jnp.zeros((len(stages), mdp.n_states), dtype))
