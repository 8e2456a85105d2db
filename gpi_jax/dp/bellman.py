r"""Bellman operators on the factored grid model, one reference step at a time.

For the discounted problem with stage cost :math:`\ell(e, u)`, collision cost
:math:`\lambda` and the transition kernel :math:`p(\cdot \mid k, e, u)` of
:mod:`gpi_jax.dp.transitions`,

.. math::

    Q_k[V](e, u) = \ell(e, u) + \sum_{e'} p(e' \mid k, e, u)\,
                   \big(\lambda\, \mathbb{1}[e' + r_{k+1} \notin F] + \gamma V_{k+1}(e')\big),

    (T V)_k(e) = \min_{u \in U_h} Q_k[V](e, u), \qquad
    (T_\pi V)_k(e) = Q_k[V](e, \pi_k(e)).

Both operators are monotone and :math:`\gamma`-contractions in the sup norm.
Step ``k`` reads only :math:`V_{k+1}` (``k + 1`` modulo ``T``), which the solver
exploits with backward sweeps (see :mod:`gpi_jax.dp.solver`).

Evaluation per step. The displacement depends on ``(k, eth, u)`` only, so the
kernel is the same over the whole ``(ex, ey)`` plane, and it factors: x and y
kernels depend on ``(eth, v)``, the ``eth`` kernel on ``w``. :func:`improve_step`
works one source heading at a time on the box of destinations any control can
reach: it first mixes the ``Wt`` destination headings of each ``w``, then cuts each
``v``'s own window out of the mixed planes and filters it in x and y at the kernels'
true widths, then takes the minimum over controls. Its work per backup,
``Wt + Wx + Wy`` multiply-adds and a copy, does not grow with the spread of the
controls' offsets (which grows with resolution). It is written once, in JAX, and
runs on every backend; :class:`gpi_jax.dp.settings.SolverSettings` takes another
step function of the same signature (``improve=``), such as the box order of
:mod:`gpi_jax.dp.box` (faster on coarse grids) or :func:`improve_step_direct`.
:func:`q_values_step` and :func:`evaluate_step` filter ``eth`` first and then
sum shifted planes directly; they are the independent reference for the tests.
The order of the filters does not change the operator, only the rounding.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax import lax
from jax.sharding import Mesh

from gpi_jax.dp.pairs import evaluate_pairs_one_heading, q_pairs, q_values_pairs
from gpi_jax.dp.sharding import map_headings
from gpi_jax.dp.transitions import TransitionModel, continuation

__all__ = ["HIGHEST", "box_start", "evaluate_step", "improve_step", "improve_step_direct",
           "improve_with", "q_values_step"]


def _theta_filtered(model: TransitionModel, cont: jax.Array, k: jax.Array, l) -> jax.Array:
    """The continuation filtered along eth for source heading ``l`` and every ``w``: ``[W, Xp, Yp]``.

    ``Xp = X + 2 Px``, ``Yp = Y + 2 Py``; source heading ``l`` reads destination headings
    ``l + st[k, l, w] + c`` of the periodically padded ``cont [Xp, Yp, Hp]``.
    """
    Wt = model.kt.shape[-1]
    idx = model.pad[2] + l + model.st[k, l][:, None] + jnp.arange(Wt, dtype=jnp.int32)  # [W, Wt]
    planes = jnp.take(cont, idx.reshape(-1), axis=2).reshape(cont.shape[:2] + idx.shape)  # [Xp, Yp, W, Wt]
    return jnp.einsum("xywc,wc->wxy", planes, model.kt[k, l], precision=lax.Precision.HIGHEST)


def _plane_expectation(model: TransitionModel, z: jax.Array, l, sx, kx, sy, ky) -> jax.Array:
    """``[W, X, Y]`` expected continuation for source heading node ``l`` and one ``v``."""
    X, Y, _ = model.state_cost.shape
    px, py, _ = model.pad
    Wx, Wy = kx.shape[0], ky.shape[0]
    nw = z.shape[1]
    win = lax.dynamic_slice(z, (l, jnp.int32(0), px + sx, py + sy), (1, nw, X + Wx - 1, Y + Wy - 1))[0]
    e1 = sum(kx[a] * win[:, a:a + X, :] for a in range(Wx))
    return sum(ky[b] * e1[:, :, b:b + Y] for b in range(Wy))


def _strict_min(best, idx, val, arg):
    """Folds ``(val, arg)`` into the running ``(best, idx)`` (``best is None`` starts it).

    Strict: on ties the earlier fold wins, so folding in ascending index order keeps argmin's
    first-minimiser rule.
    """
    if best is None:
        return val, arg
    better = val < best
    return jnp.where(better, val, best), jnp.where(better, arg, idx)


def _q_per_heading(model: TransitionModel, z: jax.Array, k: jax.Array) -> jax.Array:
    """All expected continuations plus control costs, ``[H, V, W, X, Y]``, by direct shifted sums.

    ``z`` is the eth-filtered continuation ``[H, W, Xp, Yp]`` (:func:`_theta_filtered` per heading).
    """
    H = model.state_cost.shape[2]
    cu = model.control_cost  # [V, W]

    def per_l(l):
        def one(sx, kx, sy, ky, cu_v):
            return cu_v[:, None, None] + _plane_expectation(model, z, l, sx, kx, sy, ky)  # [W, X, Y]

        return jax.vmap(one)(model.sx[k, l], model.kx[k, l], model.sy[k, l], model.ky[k, l], cu)

    return lax.map(per_l, jnp.arange(H, dtype=jnp.int32))


HIGHEST = lax.Precision.HIGHEST  # no reduced-precision products on accelerators


def _heading_kernels(model: TransitionModel, k, l) -> tuple:
    """Step ``k``'s kernels from source heading ``l``: ``(sx [V], kx [V, Wx], sy [V], ky [V, Wy], st [W],
    kt [W, Wt])``.

    ``k`` and ``l`` are in range, so the reads skip ``table[k, l]``'s handling of negative indices:
    a few operations per read that every program would trace, lower and compile.
    """
    k, l = jnp.asarray(k, jnp.int32), jnp.asarray(l, jnp.int32)

    def at(table):
        start = (k, l) + (jnp.int32(0),) * (table.ndim - 2)
        return lax.dynamic_slice(table, start, (1, 1) + table.shape[2:],
                                 allow_negative_indices=False).reshape(table.shape[2:])

    return tuple(at(t) for t in (model.sx, model.kx, model.sy, model.ky, model.st, model.kt))


def box_start(model: TransitionModel, shape, l, kern):
    """Start ``(x0, t0, y0)`` of the box of destinations source heading ``l`` reaches.

    ``shape`` is the padded continuation's ``(Xp, Hp, Yp)``, ``kern`` the heading's kernels
    (:func:`_heading_kernels`). The box is clamped to it; kernel offsets are taken from the clamped
    start.
    """
    X, Y, _ = model.state_cost.shape
    px, py, pt = model.pad
    Wx, Wy, Wt = model.widths
    xp, hp, yp = shape
    sx, _, sy, _, st, _ = kern
    x0 = jnp.minimum(px + sx.min(), xp - (X + Wx - 1 + model.span[0]))
    y0 = jnp.minimum(py + sy.min(), yp - (Y + Wy - 1 + model.span[1]))
    t0 = jnp.minimum(pt + l + st.min(), hp - (Wt + model.span[2]))
    return x0, t0, y0


def _q_windows(model: TransitionModel, cont: jax.Array, l, kern) -> jax.Array:
    """``[W, V, X, Y]`` expected continuations from heading ``l``; ``cont`` is ``[Hp, Xp, Yp]``."""
    X, Y, _ = model.state_cost.shape
    nv, nw = model.control_cost.shape
    px, py, pt = model.pad
    Wx, Wy, Wt = model.widths
    rx, ry = X + Wx - 1 + model.span[0], Y + Wy - 1 + model.span[1]
    sx, kx, sy, ky, st, kt = kern
    x0, _, y0 = box_start(model, (cont.shape[1], cont.shape[0], cont.shape[2]), l, kern)
    # Each w's Wt consecutive destination planes, cut to the box in x and y (one block per w is
    # faster than one slice per plane), mixed by its heading kernel.
    planes = jax.vmap(lambda t: lax.dynamic_slice(cont, (t, x0, y0), (Wt, rx, ry)))(pt + l + st)  # [W, Wt, rx, ry]
    z = sum(planes[:, c] * kt[:, c, None, None] for c in range(Wt))  # [W, rx, ry]
    # Each v's own window of the mixed planes, filtered at the kernels' true widths.
    cut = lambda a, b: lax.dynamic_slice(z, (jnp.int32(0), a, b), (nw, X + Wx - 1, Y + Wy - 1))  # noqa: E731
    win = jax.vmap(cut, out_axes=1)(px + sx - x0, py + sy - y0)  # [W, V, X+Wx-1, Y+Wy-1]
    e1 = lax.conv_general_dilated(win, kx[:, None, :, None], (1, 1), "VALID",
                                  feature_group_count=nv, precision=HIGHEST)  # [W, V, X, Y + Wy - 1]
    return lax.conv_general_dilated(e1, ky[:, None, None, :], (1, 1), "VALID",
                                    feature_group_count=nv, precision=HIGHEST)  # [W, V, X, Y]


def _min_per_heading(model: TransitionModel, v_next: jax.Array, k: jax.Array, mesh, batch: int, q_fn, axes):
    """Minimum over controls and its first minimiser, ``([H, X, Y], [H, X, Y] int32)``.

    One source heading at a time (:func:`gpi_jax.dp.sharding.map_headings`, over the devices of
    ``mesh`` when one is given): the destinations its controls reach form one box, whose
    expectation ``q_fn(model, cont, l, kern) -> [W, V, X, Y]`` takes from the continuation laid out
    as ``axes`` (a permutation of ``(x, y, eth)``).
    """
    T = model.occupancy.shape[0]
    H = model.state_cost.shape[2]
    cont = jnp.transpose(continuation(model, v_next, (k + 1) % T), axes)
    return map_headings(functools.partial(_min_one_heading, q_fn=q_fn), H, mesh, model, cont, k, batch=batch)


def _min_one_heading(l, model: TransitionModel, cont: jax.Array, k, *, q_fn):
    """``(best [X, Y], first minimiser [X, Y] int32)`` over all controls from source heading ``l``."""
    nv, nw = model.control_cost.shape
    kern = _heading_kernels(model, k, l)
    # The control cost is laid out here, inside the loop body: a transposed copy made outside and
    # captured by the loop makes XLA's CPU backend run this step far slower.
    q = q_fn(model, cont, l, kern) + model.control_cost.T[:, :, None, None]  # [W, V, X, Y]
    # XLA's CPU argmin over more than about 21 values is several times slower per element, so w
    # is reduced in balanced chunks of at most 21.
    n_chunks = -(-nw // 21)
    w_chunk = -(-nw // n_chunks)
    qm = qa = None
    for w0 in range(0, nw, w_chunk):
        part = q[w0:min(w0 + w_chunk, nw)]
        qm, qa = _strict_min(qm, qa, part.min(0), part.argmin(0).astype(jnp.int32) + w0)  # [V, X, Y]
    # Then over v (faster than an argmin and a gather): the first minimiser of v * W + w.
    best = idx = None
    for v in range(nv):
        best, idx = _strict_min(best, idx, qm[v], qa[v] + v * nw)
    return best, idx


def improve_with(model: TransitionModel, v_next: jax.Array, k: jax.Array, q_fn, axes, *, mesh: Mesh | None = None,
                 heading_batch: int = 1):
    """``(T V)_k`` and its greedy control, with the per-heading expectation ``q_fn`` (see :func:`improve_step`)."""
    best, arg = _min_per_heading(model, v_next, k, mesh, heading_batch, q_fn, axes)
    value = model.state_cost + jnp.transpose(best, (1, 2, 0))
    return value, jnp.transpose(arg, (1, 2, 0))


def improve_step(model: TransitionModel, v_next: jax.Array, k: jax.Array, *, mesh: Mesh | None = None,
                 heading_batch: int = 1):
    """Bellman optimality backup at step ``k``: the solver's improvement step.

    Args:
        v_next: ``[X, Y, H]`` value at step ``k + 1``.
        k: scalar int step.
        mesh: source headings are split over its devices (:func:`gpi_jax.dp.sharding.heading_mesh`);
            the result is the same bit for bit.
        heading_batch: source headings evaluated at once (see :func:`gpi_jax.dp.sharding.map_headings`).

    Returns:
        ``(value [X, Y, H], policy [X, Y, H] int32)``: ``(T V)_k`` in the model's dtype and its
        greedy control index (first minimiser).

    A coupled model (kernels per control pair) is read pair by pair (:func:`gpi_jax.dp.pairs.q_pairs`).
    """
    q_fn = q_pairs if model.coupled else _q_windows
    return improve_with(model, v_next, k, q_fn, (2, 0, 1), mesh=mesh, heading_batch=heading_batch)


def improve_step_direct(model: TransitionModel, v_next: jax.Array, k: jax.Array, *, mesh: Mesh | None = None,
                        heading_batch: int = 1):
    """The same backup as :func:`improve_step` from :func:`q_values_step`'s direct sums (small grids).

    An improvement step of the same signature, to pass as ``SolverSettings(improve=...)``: slower and
    memory-hungry, but written independently of the convolutions, so a solve with it checks them.
    ``mesh`` and ``heading_batch`` are accepted and ignored.
    """
    del mesh, heading_batch
    q = q_values_step(model, v_next, k)  # [X, Y, H, V, W]
    flat = q.reshape(q.shape[:3] + (-1,))
    return flat.min(-1), flat.argmin(-1).astype(jnp.int32)


def q_values_step(model: TransitionModel, v_next: jax.Array, k: jax.Array) -> jax.Array:
    """All state-action values at step ``k``: ``[X, Y, H, V, W]`` (small grids)."""
    if model.coupled:
        return q_values_pairs(model, v_next, k)
    T = model.occupancy.shape[0]
    cont = continuation(model, v_next, (k + 1) % T)
    H = model.state_cost.shape[2]
    z = jax.vmap(lambda l: _theta_filtered(model, cont, k, l))(jnp.arange(H, dtype=jnp.int32))  # [H, W, Xp, Yp]
    q = _q_per_heading(model, z, k)  # [H, V, W, X, Y]
    return model.state_cost[..., None, None] + jnp.transpose(q, (3, 4, 0, 1, 2))


def evaluate_step(model: TransitionModel, v_next: jax.Array, k: jax.Array, policy: jax.Array, *,
                  mesh: Mesh | None = None, heading_batch: int = 1) -> jax.Array:
    """Policy backup ``(T_pi V)_k``: ``[X, Y, H]`` for control indices ``policy [X, Y, H]``.

    One source heading at a time (over the devices of ``mesh`` when one is given): the heading's
    ``W`` eth-filtered planes, then each state's own control gathered from them.
    """
    T = model.occupancy.shape[0]
    H = model.state_cost.shape[2]
    cont = continuation(model, v_next, (k + 1) % T)  # [Xp, Yp, Hp]
    one = evaluate_pairs_one_heading if model.coupled else _evaluate_one_heading
    out = map_headings(one, H, mesh, model, cont, k, policy, batch=heading_batch)  # [H, X, Y]
    return jnp.transpose(out, (1, 2, 0))


def _evaluate_one_heading(l, model: TransitionModel, cont: jax.Array, k, policy: jax.Array) -> jax.Array:
    """``[X, Y]``: the policy backup of the states with source heading ``l``."""
    X, Y, _ = model.state_cost.shape
    nw = model.control_cost.shape[1]
    px, py, _ = model.pad
    Wx, Wy, _ = model.widths
    z = _theta_filtered(model, cont, k, l)  # [W, Xp, Yp]
    pol = policy[:, :, l]
    iv, iw = pol // nw, pol % nw  # [X, Y]
    sx, kx = model.sx[k, l][iv], model.kx[k, l][iv]  # [X, Y], [X, Y, Wx]
    sy, ky = model.sy[k, l][iv], model.ky[k, l][iv]
    xa = (jnp.arange(X)[:, None] + px + sx)[..., None, None] + jnp.arange(Wx)[:, None]  # [X, Y, Wx, 1]
    yb = (jnp.arange(Y)[None, :] + py + sy)[..., None, None] + jnp.arange(Wy)[None, :]  # [X, Y, 1, Wy]
    vals = z[iw[..., None, None], xa, yb]  # [X, Y, Wx, Wy]
    expect = jnp.einsum("xyab,xya,xyb->xy", vals, kx, ky, precision=HIGHEST)
    return model.state_cost[:, :, l] + model.control_cost[iv, iw] + expect
