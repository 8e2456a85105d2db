"""The Bellman steps of a coupled model, one control pair at a time.

A coupled model (:class:`gpi_jax.dp.transitions.TransitionModel` with ``coupled=True``: a bicycle,
whose heading move depends on its speed, or an exact unicycle, whose position move depends on its
turn rate) stores each kernel per control pair ``a``. The windows order of
:func:`gpi_jax.dp.bellman.improve_step` shares each ``w``'s heading mix across every ``v``; here each
pair cuts its own window of ``Wt`` destination planes, ``(X + Wx - 1) x (Y + Wy - 1)`` wide, mixes
it by its heading kernel and filters it in x and y. The work per backup, ``Wt`` windows' worth of
multiply-adds plus ``Wx + Wy``, does not grow with the spread of the controls' offsets (the step-kernel
criterion). :func:`q_values_pairs` sums the shifted planes directly: the independent reference for
the tests.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax

from gpi_jax.dp.transitions import TransitionModel

__all__ = ["q_pairs", "evaluate_pairs_one_heading", "q_values_pairs"]

_HI = lax.Precision.HIGHEST


def q_pairs(model: TransitionModel, cont: jax.Array, l, kern) -> jax.Array:
    """``[W, V, X, Y]`` expected continuations from heading ``l``; ``cont`` is ``[Hp, Xp, Yp]``.

    ``kern`` is ``(sx [A], kx [A, Wx], sy [A], ky [A, Wy], st [A], kt [A, Wt])``, the heading's kernels.
    """
    X, Y, _ = model.state_cost.shape
    nv, nw = model.control_cost.shape
    px, py, pt = model.pad
    Wx, Wy, Wt = model.widths
    sx, kx, sy, ky, st, kt = kern
    A = nv * nw
    cut = lambda t, a, b: lax.dynamic_slice(cont, (t, a, b), (Wt, X + Wx - 1, Y + Wy - 1))  # noqa: E731
    win = jax.vmap(cut)(pt + l + st, px + sx, py + sy)  # [A, Wt, X + Wx - 1, Y + Wy - 1]
    z = sum(win[:, c] * kt[:, c, None, None] for c in range(Wt))[None]  # [1, A, X + Wx - 1, Y + Wy - 1]
    e1 = lax.conv_general_dilated(z, kx[:, None, :, None], (1, 1), "VALID", feature_group_count=A, precision=_HI)
    e2 = lax.conv_general_dilated(e1, ky[:, None, None, :], (1, 1), "VALID", feature_group_count=A, precision=_HI)
    return jnp.transpose(e2[0].reshape(nv, nw, X, Y), (1, 0, 2, 3))


def _gathered(model: TransitionModel, cont: jax.Array, l, k, pair: jax.Array) -> jax.Array:
    """``[X, Y]`` expected continuations of the control pairs ``pair [X, Y]`` from source heading ``l``
    (one pair per position), by gathering every successor node.

    ``cont`` is ``[Xp, Yp, Hp]`` (:func:`gpi_jax.dp.transitions.continuation`).
    """
    X, Y = pair.shape
    px, py, pt = model.pad
    Wx, Wy, Wt = model.widths
    sx, kx = model.sx[k, l][pair], model.kx[k, l][pair]  # [X, Y], [X, Y, Wx]
    sy, ky = model.sy[k, l][pair], model.ky[k, l][pair]
    st, kt = model.st[k, l][pair], model.kt[k, l][pair]
    xa = (jnp.arange(X)[:, None] + px + sx)[..., None, None, None] + jnp.arange(Wx)[:, None, None]
    yb = (jnp.arange(Y)[None, :] + py + sy)[..., None, None, None] + jnp.arange(Wy)[None, :, None]
    tc = (pt + l + st)[..., None, None, None] + jnp.arange(Wt)[None, None, :]
    vals = cont[xa, yb, tc]  # [X, Y, Wx, Wy, Wt]
    return jnp.einsum("xyabc,xya,xyb,xyc->xy", vals, kx, ky, kt, precision=_HI)


def evaluate_pairs_one_heading(l, model: TransitionModel, cont: jax.Array, k, policy: jax.Array) -> jax.Array:
    """``[X, Y]``: the policy backup of the states with source heading ``l`` (``policy [X, Y, H]`` pair indices)."""
    nw = model.control_cost.shape[1]
    pol = policy[:, :, l]
    expect = _gathered(model, cont, l, k, pol)
    return model.state_cost[:, :, l] + model.control_cost[pol // nw, pol % nw] + expect


def q_values_pairs(model: TransitionModel, v_next: jax.Array, k: jax.Array) -> jax.Array:
    """All state-action values at step ``k``, ``[X, Y, H, V, W]``, by gathering each pair's successors (small grids)."""
    from gpi_jax.dp.transitions import continuation

    T = model.occupancy.shape[0]
    X, Y, H = model.state_cost.shape
    nv, nw = model.control_cost.shape
    cont = continuation(model, v_next, (k + 1) % T)  # [Xp, Yp, Hp]

    def per_l(l):
        def per_pair(a):
            return _gathered(model, cont, l, k, jnp.full((X, Y), a, jnp.int32))

        return jax.vmap(per_pair)(jnp.arange(nv * nw, dtype=jnp.int32))  # [A, X, Y]

    q = lax.map(per_l, jnp.arange(H, dtype=jnp.int32))  # [H, A, X, Y]
    q = jnp.transpose(q, (2, 3, 0, 1)).reshape(X, Y, H, nv, nw)
    return model.state_cost[..., None, None] + model.control_cost + q


