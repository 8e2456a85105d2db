"""Closed loops of any :class:`gpi_jax.GridMDP`: its own ``step`` with Gaussian noise, scored by the user's metric.

``x_{t+1} = step(t mod T, x_t, u_t) + diag(sigma) z_t`` with ``z_t`` standard normal, drawn per seed
from numpy's ``RandomState(seed)`` (so every controller sees the same noise on a seed); periodic axes
are wrapped back into their period. Controllers with a pure-JAX ``batch(k, x)`` (an
:class:`gpi_jax.control.mdp_policy.MDPPolicy`) run all seeds at once (``vmap`` over seeds, ``scan``
over steps).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from gpi_jax.dp.grid_mdp import GridMDP

__all__ = ["MDPRuns", "simulate_mdp"]


@dataclasses.dataclass(frozen=True)
class MDPRuns:
    """Closed-loop runs of a grid MDP over seeds.

    Attributes:
        seeds: ``[S]``.
        states: ``[S, steps + 1, N]``.
        controls: ``[S, steps, m]``.
        metric: ``[S]`` the user's metric of each run (``None`` without one).
    """

    seeds: np.ndarray  # [S]
    states: np.ndarray  # [S, steps + 1, N]
    controls: np.ndarray  # [S, steps, m]
    metric: np.ndarray | None  # [S]


def _wrap(mdp: GridMDP, x):
    """``x [..., N]`` with every periodic axis reduced into ``[lo, lo + n h)``."""
    out = []
    for i, (ax, per) in enumerate(zip(mdp.axes, mdp.periodic, strict=True)):
        if per:
            period = len(ax) * (ax[1] - ax[0])
            out.append(ax[0] + jnp.mod(x[..., i] - ax[0], period))
        else:
            out.append(x[..., i])
    return jnp.stack(out, -1)


def simulate_mdp(mdp: GridMDP, controller, x0, *, steps: int, seeds: Sequence[int],
                 metric: Callable | None = None) -> MDPRuns:
    """Runs ``controller`` from ``x0 [N]`` for ``steps`` steps on each seed's noise.

    Args:
        controller: an object with ``batch(k, x [N]) -> u [m]`` in JAX (all seeds at once), or a
            callable ``controller(k, x) -> u`` (seed by seed, in numpy).
        metric: ``metric(states [steps + 1, N], controls [steps, m]) -> float``, per run.
    """
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    seeds = np.asarray(list(seeds), dtype=int)
    if seeds.size == 0:
        raise ValueError("seeds must not be empty")
    N = len(mdp.axes)
    x0 = np.asarray(x0, dtype=float)
    if x0.shape != (N,):
        raise ValueError(f"x0 must have shape ({N},), got {x0.shape}")
    z = np.stack([np.random.RandomState(int(s)).standard_normal((steps, N)) for s in seeds])  # [S, steps, N]

    def noise_scale(k, x, u):
        sig = mdp.sigma(k, x, u, jnp) if callable(mdp.sigma) else jnp.asarray(mdp.sigma)
        return jnp.broadcast_to(jnp.asarray(sig, jnp.float32), x.shape)

    def one_step(k, x, u, zk):
        mean = jnp.asarray(mdp.step(k, x[None], u[None], jnp), jnp.float32)[0]
        return _wrap(mdp, mean + noise_scale(k, x[None], u[None])[0] * zk)

    if hasattr(controller, "batch"):
        def run(z_seed):
            def body(x, inp):
                t, zk = inp
                u = controller.batch(t % mdp.steps, x)
                return one_step(t % mdp.steps, x, u, zk), (x, u)

            xl, (xs, us) = jax.lax.scan(body, jnp.asarray(x0, jnp.float32), (jnp.arange(steps), z_seed))
            return jnp.concatenate([xs, xl[None]]), us

        xs, us = jax.jit(jax.vmap(run))(jnp.asarray(z, jnp.float32))
        states, controls = np.asarray(xs, float), np.asarray(us, float)
    else:
        step_fn = jax.jit(one_step, static_argnums=0) if mdp.steps == 1 else jax.jit(one_step)
        states, controls = [], []
        for zs in z:
            x, xs, us = x0.astype(np.float32), [x0], []
            for t in range(steps):
                u = np.atleast_1d(np.asarray(controller(t, np.asarray(x, float)), dtype=np.float32))
                x = np.asarray(step_fn(t % mdp.steps, jnp.asarray(x), jnp.asarray(u), jnp.asarray(zs[t])))
                xs.append(x)
                us.append(u)
            states.append(np.array(xs, float))
            controls.append(np.array(us, float))
        states, controls = np.stack(states), np.stack(controls)
    scores = None if metric is None else np.array([float(metric(s, c)) for s, c in zip(states, controls, strict=True)])
    return MDPRuns(seeds=seeds, states=states, controls=controls, metric=scores)
