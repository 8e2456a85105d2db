r"""Bellman operators on the factored grid model, one reference step at a time.

For the discounted problem with stage cost :math:`\ell(e, u)`, collision cost
:math:`\lambda` and the transition kernel :math:`p(\cdot \mid k, e, u)` of
:mod:`gpi_jax.transitions`,

.. math::

    Q_k[V](e, u) = \ell(e, u) + \sum_{e'} p(e' \mid k, e, u)\,
                   \big(\lambda\, \mathbb{1}[e' + r_{k+1} \notin F] + \gamma V_{k+1}(e')\big),

    (T V)_k(e) = \min_{u \in U_h} Q_k[V](e, u), \qquad
    (T_\pi V)_k(e) = Q_k[V](e, \pi_k(e)).

Both operators are monotone and :math:`\gamma`-contractions in the sup norm.
Step ``k`` reads only :math:`V_{k+1}` (``k + 1`` modulo ``T``), which the solver
exploits with backward sweeps (see :mod:`gpi_jax.solver`).

Evaluation order per step: the ``eth`` kernel depends on ``w`` only and the
``(ex, ey)`` kernels on ``(eth, v)`` only, so the continuation is first
filtered along ``eth`` for every ``w``, then, for each ``(eth, v)``, a window of
the ``(ex, ey)`` plane is filtered with the separable x and y kernels for all
``w`` at once, and the minimum over controls is taken on the fly. Where a heading
holds at least ``MATMUL_MIN_WORK`` state-control pairs, the two 1-D filters run
as banded matrix products (one x product per heading for all ``v``, one y
product per ``v``).
There, when fewer destination headings than ``w`` values are reachable from a
source heading (nx = 41: 10 against 21), the eth filter moves last: the x product
and shifted y sums run on those destination planes, and a ``[W, window]`` product
mixes them per ``w``. Filter order does not change the operator, only the rounding.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax

from gpi_jax.transitions import TransitionModel

__all__ = ["continuation", "improve_step", "evaluate_step", "q_values_step"]


def continuation(model: TransitionModel, v_next: jax.Array, k_next: jax.Array) -> jax.Array:
    """Padded continuation ``lambda * occupancy + gamma * V_{k+1}``.

    Args:
        v_next: ``[X, Y, H]`` value at step ``k + 1``.
        k_next: scalar int, the step ``k + 1`` (mod T).

    Returns:
        ``[X + 2 Px, Y + 2 Py, H + 2 Pt]``: edge-padded in x, y (the edge rule),
        periodically padded in eth.
    """
    px, py, pt = model.pad
    occ = model.occupancy[k_next]
    val = jnp.pad(v_next, ((px, px), (py, py), (0, 0)), mode="edge")
    if model.edge_rule == "penalty":
        occ = jnp.pad(occ, ((px, px), (py, py)), constant_values=1.0)
    else:
        occ = jnp.pad(occ, ((px, px), (py, py)), mode="edge")
    cont = model.gamma * val + model.collision_cost * occ[:, :, None]
    return jnp.pad(cont, ((0, 0), (0, 0), (pt, pt)), mode="wrap")


def _theta_filtered(model: TransitionModel, cont: jax.Array, k: jax.Array, order=(3, 0, 1, 2)) -> jax.Array:
    """The continuation filtered along eth for every w.

    Returns the ``[W, Xp, Yp, H]`` result transposed by ``order`` (default ``[H, W, Xp, Yp]``),
    with ``Xp = X + 2 Px`` and ``Yp = Y + 2 Py``.
    """
    H = model.state_cost.shape[2]
    pt = model.pad[2]
    st, kt = model.st[k], model.kt[k]

    def one_w(s, kern):
        return sum(kern[c] * lax.dynamic_slice_in_dim(cont, pt + s + c, H, axis=2) for c in range(kern.shape[0]))

    z = jax.vmap(one_w)(st, kt)  # [W, Xp, Yp, H]
    return jnp.transpose(z, order)


def _plane_expectation(model: TransitionModel, z: jax.Array, l, sx, kx, sy, ky) -> jax.Array:
    """``[W, X, Y]`` expected continuation for source heading node ``l`` and one ``v``."""
    X, Y, _ = model.state_cost.shape
    px, py, _ = model.pad
    Wx, Wy = kx.shape[0], ky.shape[0]
    nw = z.shape[1]
    win = lax.dynamic_slice(z, (l, jnp.int32(0), px + sx, py + sy), (1, nw, X + Wx - 1, Y + Wy - 1))[0]
    e1 = sum(kx[a] * win[:, a:a + X, :] for a in range(Wx))
    return sum(ky[b] * e1[:, :, b:b + Y] for b in range(Wy))


def _banded(n: int, width: int, kern: jax.Array, offset: jax.Array) -> jax.Array:
    """``[V, n, width]`` matrices ``B[v, i, i + offset[v] + a] = kern[v, a]`` (zero elsewhere)."""
    wk = kern.shape[-1]
    d = jnp.arange(width)[None, None, :] - jnp.arange(n)[None, :, None] - offset[:, None, None]  # [V, n, width]
    vals = jax.vmap(lambda kv, dv: kv[jnp.clip(dv, 0, wk - 1)])(kern, d)
    return jnp.where((d >= 0) & (d < wk), vals, 0)


def _running_min(best, idx, qm, qa):
    """Folds one v's ``(minimum, index)`` into the running pair (``best is None`` starts it)."""
    if best is None:
        return qm, qa
    better = qm < best  # strict: ties keep the lower index, as argmin does
    return jnp.where(better, qm, best), jnp.where(better, qa, idx)


#: Steps with at least this many state-control pairs per heading (``X * Y * V * W``) take a
#: matrix-product path (see ``_improve_path``): nx >= 31 with 11 x 21 controls, and the seed
#: report's 26^3 grid with 22 x 42 (63-67 against 99-107 ms per step). At nx = 21 (102k pairs)
#: eth-last steps are 1.5-1.7x faster too, but compile 2.8 s longer than a solve's passes save.
MATMUL_MIN_WORK = 200_000


def _per_heading(model: TransitionModel, z: jax.Array, k: jax.Array, reduce: bool):
    """Minimum over controls (``reduce``) or all Q values, one source heading at a time.

    ``z`` is ``[H, W, Xp, Yp]`` on the vmapped path and ``[H, Xp, W, Yp]`` on the matrix-product path.
    """
    H = model.state_cost.shape[2]
    X, Y = model.state_cost.shape[:2]
    cu = model.control_cost  # [V, W]
    nv, nw = cu.shape
    px, py, _ = model.pad

    def per_l_vmap(l):
        def one(sx, kx, sy, ky, cu_v):
            q = cu_v[:, None, None] + _plane_expectation(model, z, l, sx, kx, sy, ky)  # [W, X, Y]
            return (q.min(0), q.argmin(0)) if reduce else q

        out = jax.vmap(one)(model.sx[k, l], model.kx[k, l], model.sy[k, l], model.ky[k, l], cu)
        if not reduce:
            return out  # [V, W, X, Y]
        qmin, warg = out  # [V, X, Y]
        varg = qmin.argmin(0)
        best = jnp.take_along_axis(qmin, varg[None], 0)[0]
        warg = jnp.take_along_axis(warg, varg[None], 0)[0]
        return best, (varg * nw + warg).astype(jnp.int32)

    def per_l_matmul(l):
        # On large planes the shifted 1-D filters run as dense banded matrix products: several times
        # the multiply-adds of the direct sums, but XLA's CPU matmul runs them faster than the fused
        # shifted-slice sums (measured per pass: 1.19x at nx = 41, 1.47x at nx = 61; no gain at
        # nx <= 21). One x product serves every v: the window spans all of this heading's x offsets.
        sx, kx, sy, ky = model.sx[k, l], model.kx[k, l], model.sy[k, l], model.ky[k, l]
        Wx, Wy = kx.shape[-1], ky.shape[-1]
        xp, yp = z.shape[1], z.shape[3]
        rx, ry = X + Wx - 1 + model.span[0], Y + Wy - 1 + model.span[1]
        # Every v's window lies inside the padded plane, and their union is at most rx x ry wide.
        x0 = jnp.minimum(px + sx.min(), xp - rx)
        y0 = jnp.minimum(py + sy.min(), yp - ry)
        win = lax.dynamic_slice(z, (l, x0, jnp.int32(0), y0), (1, rx, nw, ry))[0]  # [rx, W, ry]
        bx = _banded(X, rx, kx, px + sx - x0).reshape(nv * X, rx)
        by = _banded(Y, ry, ky, py + sy - y0)  # [V, Y, ry]
        hi = lax.Precision.HIGHEST  # no reduced-precision matmul on accelerators
        e1 = jnp.matmul(bx, win.reshape(rx, nw * ry), precision=hi).reshape(nv, X * nw, ry)
        best = idx = None
        for v in range(nv):  # unrolled: a running minimum keeps one [X, W, Y] block live
            q = jnp.matmul(e1[v], by[v].T, precision=hi).reshape(X, nw, Y) + cu[v][None, :, None]
            qm, qa = q.min(1), q.argmin(1).astype(jnp.int32) + v * nw
            best, idx = _running_min(best, idx, qm, qa)
        return best, idx

    per_l = per_l_matmul if reduce and _improve_path(model) == "matmul" else per_l_vmap
    # lax.map keeps one heading's working set in cache.
    return lax.map(per_l, jnp.arange(H, dtype=jnp.int32))


def _per_heading_theta_last(model: TransitionModel, cont: jax.Array, k: jax.Array):
    """Minimum over controls with the eth filter applied last; ``cont`` is ``[Xp, Hp, Yp]``.

    From source heading ``l`` every ``w`` lands in one window of ``span_t + Wt`` destination
    headings (10 at nx = 41, against 21 values of ``w``), so the x and y filters run on that
    window's planes once, and a small ``[W, window]`` product then forms each ``w``'s eth mixture.
    """
    H = model.state_cost.shape[2]
    X, Y = model.state_cost.shape[:2]
    cu = model.control_cost  # [V, W]
    nv, nw = cu.shape
    px, py, pt = model.pad
    Wx, Wy, Wt = model.widths
    xp, hp, yp = cont.shape
    rx, ry = X + Wx - 1 + model.span[0], Y + Wy - 1 + model.span[1]
    nt = Wt + model.span[2]
    st, kt = model.st[k], model.kt[k]  # [W], [W, Wt]
    hi = lax.Precision.HIGHEST  # no reduced-precision matmul on accelerators

    def per_l(l):
        sx, kx, sy, ky = model.sx[k, l], model.kx[k, l], model.sy[k, l], model.ky[k, l]
        # Windows are clamped to the padded arrays; the kernel offsets follow the clamped starts.
        x0 = jnp.minimum(px + sx.min(), xp - rx)
        y0 = jnp.minimum(py + sy.min(), yp - ry)
        t0 = jnp.minimum(pt + l + st.min(), hp - nt)
        win = lax.dynamic_slice(cont, (x0, t0, y0), (rx, nt, ry))  # [rx, nt, ry]
        bx = _banded(X, rx, kx, px + sx - x0).reshape(nv * X, rx)
        bt = _banded(1, nt, kt, pt + l + st - t0)[:, 0]  # [W, nt]
        # x: one banded product for every v. y: shifted sums, which beat a per-v banded product
        # here (per step at nx = 41, two alternating runs in one process: 44 and 61 ms against 61 and 81).
        e1 = jnp.matmul(bx, win.reshape(rx, nt * ry), precision=hi).reshape(nv, X, nt, ry)
        best = idx = None
        for v in range(nv):  # unrolled: a running minimum keeps one [W, X, Y] block live
            y1 = py + sy[v] - y0
            e2 = sum(ky[v, b] * lax.dynamic_slice_in_dim(e1[v], y1 + b, Y, axis=2) for b in range(Wy))
            q = jnp.einsum("wt,xty->wxy", bt, e2, precision=hi) + cu[v][:, None, None]
            qm, qa = q.min(0), q.argmin(0).astype(jnp.int32) + v * nw
            best, idx = _running_min(best, idx, qm, qa)
        return best, idx

    return lax.map(per_l, jnp.arange(H, dtype=jnp.int32))


def _improve_path(model: TransitionModel) -> str:
    """The evaluation order of :func:`improve_step`: ``"vmap"``, ``"matmul"`` or ``"theta_last"``."""
    X, Y = model.state_cost.shape[:2]
    nv, nw = model.control_cost.shape
    if X * Y * nv * nw < MATMUL_MIN_WORK:
        return "vmap"
    # eth last pays off while the destination window is narrower than the number of w values.
    return "theta_last" if model.widths[2] + model.span[2] < nw else "matmul"


def improve_step(model: TransitionModel, v_next: jax.Array, k: jax.Array):
    """Bellman optimality backup at step ``k``.

    Args:
        v_next: ``[X, Y, H]`` value at step ``k + 1``.
        k: scalar int step.

    Returns:
        ``(value [X, Y, H] float32, policy [X, Y, H] int32)``: ``(T V)_k`` and its
        greedy control index (first minimiser).
    """
    T = model.occupancy.shape[0]
    cont = continuation(model, v_next, (k + 1) % T)
    path = _improve_path(model)
    if path == "theta_last":
        best, arg = _per_heading_theta_last(model, jnp.transpose(cont, (0, 2, 1)), k)  # [H, X, Y]
    else:
        order = (3, 1, 0, 2) if path == "matmul" else (3, 0, 1, 2)
        best, arg = _per_heading(model, _theta_filtered(model, cont, k, order), k, reduce=True)
    value = model.state_cost + jnp.transpose(best, (1, 2, 0))
    return value, jnp.transpose(arg, (1, 2, 0))


def q_values_step(model: TransitionModel, v_next: jax.Array, k: jax.Array) -> jax.Array:
    """All state-action values at step ``k``: ``[X, Y, H, V, W]`` (small grids)."""
    T = model.occupancy.shape[0]
    z = _theta_filtered(model, continuation(model, v_next, (k + 1) % T), k)
    q = _per_heading(model, z, k, reduce=False)  # [H, V, W, X, Y]
    return model.state_cost[..., None, None] + jnp.transpose(q, (3, 4, 0, 1, 2))


def evaluate_step(model: TransitionModel, v_next: jax.Array, k: jax.Array, policy: jax.Array) -> jax.Array:
    """Policy backup ``(T_pi V)_k``: ``[X, Y, H]`` for control indices ``policy [X, Y, H]``."""
    T = model.occupancy.shape[0]
    X, Y, H = model.state_cost.shape
    nw = model.control_cost.shape[1]
    px, py, _ = model.pad
    z = _theta_filtered(model, continuation(model, v_next, (k + 1) % T), k)  # [H, W, Xp, Yp]
    iv, iw = policy // nw, policy % nw
    ll = jnp.arange(H)[None, None, :]
    sx, kx = model.sx[k][ll, iv], model.kx[k][ll, iv]  # [X, Y, H], [X, Y, H, Wx]
    sy, ky = model.sy[k][ll, iv], model.ky[k][ll, iv]
    xi = jnp.arange(X)[:, None, None] + px + sx  # [X, Y, H]
    yj = jnp.arange(Y)[None, :, None] + py + sy
    Wx, Wy = kx.shape[-1], ky.shape[-1]
    xa = xi[..., None, None] + jnp.arange(Wx)[:, None]  # [X, Y, H, Wx, 1]
    yb = yj[..., None, None] + jnp.arange(Wy)[None, :]  # [X, Y, H, 1, Wy]
    vals = z[ll[..., None, None], iw[..., None, None], xa, yb]  # [X, Y, H, Wx, Wy]
    expect = jnp.einsum("xyhab,xyha,xyhb->xyh", vals, kx, ky)
    return model.state_cost + model.control_cost[iv, iw] + expect
