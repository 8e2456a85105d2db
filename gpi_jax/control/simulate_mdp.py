"""Closed loops of any :class:`gpi_jax.GridMDP`: its own ``step`` with Gaussian noise, scored by the user's metric.

``x_{t+1} = step(t mod T, x_t, u_t) + diag(sigma) z_t`` with ``z_t`` the rollout core's draws
(:mod:`gpi_jax.control.rollout`: per seed, numpy's ``RandomState(seed)``, so every controller sees
the same noise on a seed); periodic axes are wrapped back into their period. The core's batch rule
decides how it runs: a controller with a pure-JAX ``batch(t, x)`` (a table policy) runs all seeds at
once, any other seed by seed, and a run whose controller raises or returns a non-finite control
ends there, its reason in ``errors`` (its states and controls NaN from there on).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from gpi_jax.control.rollout import host_rollout, is_batched, noise_draws, scan_rollout
from gpi_jax.dp.grid_mdp import GridMDP, wrapped
from gpi_jax.problem.inputs import integer, real_array

__all__ = ["MDPRuns", "simulate_mdp"]


@dataclasses.dataclass(frozen=True)
class MDPRuns:
    """Closed-loop runs of a grid MDP over seeds.

    Attributes:
        seeds: ``[S]``.
        states: ``[S, steps + 1, N]``.
        controls: ``[S, steps, m]``.
        metric: ``[S]`` the user's metric of each run (``None`` without one; NaN for a run cut short).
        errors: per seed, why the run ended early, else None.
    """

    seeds: np.ndarray  # [S]
    states: np.ndarray  # [S, steps + 1, N]
    controls: np.ndarray  # [S, steps, m]
    metric: np.ndarray | None  # [S]
    errors: tuple = ()


def simulate_mdp(mdp: GridMDP, controller, x0, *, steps: int, seeds: Sequence[int],
                 metric: Callable | None = None) -> MDPRuns:
    """Runs ``controller`` from ``x0 [N]`` for ``steps`` steps on each seed's noise.

    Args:
        controller: an object with ``batch(k, x [N]) -> u [m]`` in JAX (all seeds at once), or a
            callable ``controller(k, x) -> u`` (seed by seed, in numpy).
        metric: ``metric(states [steps + 1, N], controls [steps, m]) -> float``, per run.
    """
    N, m = len(mdp.axes), mdp.controls.shape[1]
    steps = integer("steps", steps, 1)
    if mdp.horizon is not None and steps > mdp.horizon:
        raise ValueError(f"a finite-horizon MDP's dynamics end at stage {mdp.horizon}: steps must be at most "
                         f"{mdp.horizon}, got {steps}")
    if not (callable(controller) or is_batched(controller)):
        raise TypeError(f"controller must be callable controller(k, x) or have batch(k, x), got {controller!r}")
    seeds = list(seeds)  # once: a generator is read once
    z = noise_draws(seeds, steps, N)  # [S, steps, N]; checks steps and seeds
    seeds = np.asarray(seeds, dtype=int)
    x0 = real_array("x0", x0)
    if x0.shape != (N,) or not np.all(np.isfinite(x0)):
        raise ValueError(f"x0 must have shape ({N},) and be finite, got shape {x0.shape}: {x0.tolist()}")

    def one_step(t, x, u, zt):
        k = t % mdp.steps
        sig = mdp.sigma(k, x[None], u[None], jnp) if callable(mdp.sigma) else mdp.sigma
        sig = jnp.broadcast_to(jnp.asarray(sig, jnp.float32), (1, *x.shape))[0]  # any shape that broadcasts
        mean = jnp.asarray(mdp.step(k, x[None], u[None], jnp), jnp.float32)[0]
        return wrapped(mdp, mean + sig * zt), u

    errors = tuple(None for _ in seeds)
    if is_batched(controller):
        states, controls = scan_rollout(one_step, controller.batch, x0, z)
    else:
        jitted = jax.jit(one_step)

        def host_step(t, x, u, zt):
            x1, _ = jitted(np.int32(t), *(np.asarray(a, np.float32) for a in (x, u, zt)))
            return np.asarray(x1, float), u

        runs = [host_rollout(host_step, controller, x0, zs, m=m) for zs in z]
        errors = tuple(r.error for r in runs)
        states = np.full((len(seeds), steps + 1, N), np.nan)
        controls = np.full((len(seeds), steps, m), np.nan)
        for i, r in enumerate(runs):
            states[i, :len(r.states)], controls[i, :len(r.controls)] = r.states, r.controls
    scores = None if metric is None else _scores(metric, states, controls, errors)
    return MDPRuns(seeds=seeds, states=states, controls=controls, metric=scores, errors=errors)


def _scores(metric: Callable, states, controls, errors) -> np.ndarray:
    """``[S]``: the user's metric of each run (NaN for a run cut short); its failure is named."""
    try:
        return np.array([float(metric(s, c)) if e is None else math.nan
                         for s, c, e in zip(states, controls, errors, strict=True)])
    except Exception as exc:  # noqa: BLE001 - any failure is the user's function's
        raise ValueError(f"metric(states, controls) failed: {type(exc).__name__}: {exc}") from None
