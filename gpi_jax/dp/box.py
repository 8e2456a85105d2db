"""The box formulation of the improvement step, for coarse grids, and the rule that picks a step for a grid.

:func:`improve_step_box` computes the same operator as :func:`gpi_jax.dp.bellman.improve_step` in
another order: it filters x (one output channel per ``v``, each ``v``'s kernel placed at its offset
in a window ``Wx + span_x`` wide) and y on all ``Wt + span_t`` destination headings any ``w``
reaches, then mixes those per ``w``, with three dense convolutions. Its work per backup grows with
the spans (which grow with resolution); the windows order's does not. On coarse grids the dense
convolutions win, and there a solve is mostly compilation, which the box's program needs less of.
:func:`cheaper_step` is the one rule that chooses between them (``SolverSettings(improve=None)``).
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
from jax import lax
from jax.sharding import Mesh

from gpi_jax.dp.bellman import HIGHEST, box_start, improve_step, improve_with
from gpi_jax.dp.transitions import TransitionModel

__all__ = ["cheaper_step", "improve_step_box", "work_per_heading"]

# A unit of the windows order's counted work takes about twice as long as one of the box's on XLA's
# CPU backend (its slices and grouped convolutions run below the box's dense ones), so the windows
# order is chosen where it does less than half the box's work (`benchmarks/grid_sizes.py` times a step).
_WINDOWS_WORK_FACTOR = 2.0


def work_per_heading(model: TransitionModel) -> dict[str, int]:
    """Multiply-adds plus values copied per source heading of the two orders: ``{"box", "windows"}``."""
    X, Y, _ = model.state_cost.shape
    nv, nw = model.control_cost.shape
    Wx, Wy, Wt = model.widths
    fx, fy, nt = Wx + model.span[0], Wy + model.span[1], Wt + model.span[2]
    rx, ry = X + fx - 1, Y + fy - 1
    box = nv * X * nt * (fx * ry + fy * Y + nw * Y)
    windows = nw * (Wt * rx * ry + nv * ((X + Wx - 1) * (Y + Wy - 1) * (1 + Wx) + X * Y * Wy))
    return {"box": box, "windows": windows}


def cheaper_step(model: TransitionModel) -> Callable:
    """The improvement step that counts less work for this grid: the windows order (the default from
    about 21^3 on) or the box (coarse grids)."""
    if model.coupled:
        return improve_step  # the box order needs the factored kernels
    work = work_per_heading(model)
    return improve_step if _WINDOWS_WORK_FACTOR * work["windows"] < work["box"] else improve_step_box


def _placed(kern: jax.Array, offset: jax.Array, width: int) -> jax.Array:
    """``[V, width]`` rows with ``kern[v]`` (``[V, K]``) starting at column ``offset[v]``, zero elsewhere."""
    d = jnp.arange(width)[None, :] - offset[:, None]  # [V, width]
    # One select per kernel column rather than a gather: the same values, and far fewer operations
    # to trace and compile.
    out = jnp.zeros(d.shape, kern.dtype)
    for c in range(kern.shape[-1]):
        out = jnp.where(d == c, kern[:, c:c + 1], out)
    return out


def _q_box(model: TransitionModel, cont: jax.Array, l, kern) -> jax.Array:
    """``[W, V, X, Y]`` expected continuations from heading ``l``; ``cont`` is ``[Xp, Hp, Yp]``."""
    X, Y, _ = model.state_cost.shape
    nv, nw = model.control_cost.shape
    px, py, pt = model.pad
    Wx, Wy, Wt = model.widths
    fx_w, fy_w, nt = Wx + model.span[0], Wy + model.span[1], Wt + model.span[2]
    rx, ry = X + fx_w - 1, Y + fy_w - 1
    sx, kx, sy, ky, st, kt = kern
    x0, t0, y0 = box_start(model, cont.shape, l, kern)
    win = lax.dynamic_slice(cont, (x0, t0, y0), (rx, nt, ry))
    fx = _placed(kx, px + sx - x0, fx_w)  # [V, fx_w]
    fy = _placed(ky, py + sy - y0, fy_w)  # [V, fy_w]
    ft = _placed(kt, pt + l + st - t0, nt)  # [W, nt]
    e1 = lax.conv_general_dilated(win.reshape(1, 1, rx, nt * ry), fx[:, None, :, None], (1, 1), "VALID",
                                  precision=HIGHEST)  # [1, V, X, nt * ry]
    e2 = lax.conv_general_dilated(e1.reshape(1, nv, X * nt, ry), fy[:, None, None, :], (1, 1), "VALID",
                                  feature_group_count=nv, precision=HIGHEST)  # [1, V, X * nt, Y]
    q = lax.conv_general_dilated(e2.reshape(nv * X, nt, Y), ft[:, :, None], (1,), "VALID",
                                 precision=HIGHEST)  # [V * X, W, Y]
    return jnp.transpose(q.reshape(nv, X, nw, Y), (2, 0, 1, 3))


def improve_step_box(model: TransitionModel, v_next: jax.Array, k: jax.Array, *, mesh: Mesh | None = None,
                     heading_batch: int = 1):
    """:func:`gpi_jax.dp.bellman.improve_step` in the box order (same signature, same operator, other rounding).

    Raises:
        ValueError: the model is coupled (kernels per control pair), which the box order cannot read.
    """
    if model.coupled:
        raise ValueError("the box order needs x/y kernels independent of the second control and a heading kernel "
                         "independent of the first; this motion's model is coupled: use improve=None or improve_step")
    return improve_with(model, v_next, k, _q_box, (0, 2, 1), mesh=mesh, heading_batch=heading_batch)
