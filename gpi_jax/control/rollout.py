"""The one rollout core under every closed loop: the seeded noise stream, the batch rule, the loop.

A closed loop is ``u_t = controller(t, x_t)``, ``x_{t+1} = step(t, x_t, u_t, z_t)`` from ``x_0``, for
``t = 0 .. n - 1``. The problem's layer gives ``step`` (its motion and how it scales the draws
``z_t``) and scores the runs: the tracking course (:mod:`gpi_jax.control.simulate`) and any grid MDP
(:mod:`gpi_jax.control.simulate_mdp`) sit on this module.

* **Noise**: per seed, numpy's legacy ``RandomState(seed).standard_normal((n, N))``, step-major, so
  every controller sees the same draws on a seed (:func:`noise_draws`).
* **Batch rule**: a controller with a pure-JAX ``batch(t, x)``
  (:class:`gpi_jax.control.controller.BatchController`) runs all seeds at once
  (:func:`scan_rollout`: ``vmap`` over seeds, ``lax.scan`` over steps); any other runs seed by
  seed on the host (:func:`host_rollout`), timed, with its fallbacks counted, and a run whose
  controller raises or returns a non-finite control ends there with the reason.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from gpi_jax.control.controller import BatchController, ReportsFallback
from gpi_jax.dp.memory import require_bytes
from gpi_jax.problem.inputs import integer

__all__ = ["ROLLOUT_COPIES", "HostRun", "host_rollout", "is_batched", "noise_draws", "scan_rollout", "timing"]

#: Arrays of the draws' size a rollout holds at once (the draws, their device copy, the states and the
#: stacked per-seed draws), the factor of its memory check.
ROLLOUT_COPIES = 4


def noise_draws(seeds: Sequence[int], steps: int, n: int) -> np.ndarray:
    """``[S, steps, n]`` standard normal draws, one stream per seed (module docstring)."""
    steps = integer("steps", steps, 1)
    seeds = [integer(f"seeds[{i}]", s, 0) for i, s in enumerate(seeds)]  # 1.5 is no seed (int() truncates)
    if any(s >= 2**32 for s in seeds):
        raise ValueError(f"seeds must lie in [0, 2**32), got {max(seeds)}")
    if not seeds:
        raise ValueError("seeds must not be empty")
    require_bytes(ROLLOUT_COPIES * 8 * len(seeds) * int(steps) * n, f"{len(seeds)} seeds of {steps} steps need about",
                  " for their draws and the runs they drive", "; run fewer seeds or steps at a time")
    return np.stack([np.random.RandomState(s).standard_normal((int(steps), n)) for s in seeds])


def is_batched(controller) -> bool:
    """Whether ``controller`` runs all seeds at once (the batch rule)."""
    return isinstance(controller, BatchController)


def scan_rollout(step: Callable, policy: Callable, x0, draws: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Runs the pure-JAX ``policy(t, x [N]) -> u [m]`` from ``x0 [N]`` over ``draws [S, n, D]`` at once.

    Args:
        step: ``step(t, x [N], u [m], z [D]) -> (x_next [N], u_applied [m])`` in JAX.

    Returns:
        ``(states [S, n + 1, N], controls [S, n, m])`` float64 (the states computed in float32).
    """
    x0 = jnp.asarray(x0, jnp.float32)

    def run(z_seed):
        def body(x, inp):
            t, z = inp
            x1, u = step(t, x, policy(t, x), z)
            return x1, (x1, u)

        _, (xs, us) = jax.lax.scan(body, x0, (jnp.arange(z_seed.shape[0]), z_seed))
        return xs, us

    xs, us = jax.jit(jax.vmap(run))(jnp.asarray(draws, jnp.float32))
    states = np.concatenate([np.broadcast_to(np.asarray(x0, float), (draws.shape[0], 1, x0.shape[0])),
                             np.asarray(xs, float)], axis=1)
    return states, np.asarray(us, float)


@dataclasses.dataclass(frozen=True)
class HostRun:
    """One run on the host.

    Attributes:
        states: ``[n' + 1, N]`` (``n' = n`` unless the run ended early).
        controls: ``[n', m]`` the applied controls.
        step_seconds: ``[n']`` wall time of each controller call.
        fallback: ``[n']`` whether the controller reported a fallback at that step.
        error: why the run ended early, else None.
    """

    states: np.ndarray  # [n' + 1, N]
    controls: np.ndarray  # [n', m]
    step_seconds: np.ndarray  # [n']
    fallback: np.ndarray  # [n']
    error: str | None


def host_rollout(step: Callable, controller: Callable, x0, draws: np.ndarray, *, m: int) -> HostRun:
    """Runs ``controller(t, x) -> u [m]`` from ``x0 [N]`` over one seed's ``draws [n, D]``, step by step.

    Args:
        step: ``step(t, x [N], u [m], z [D]) -> (x_next [N], u_applied [m])`` in numpy.
        m: the number of control values a controller must return.
    """
    x = np.array(x0, dtype=float)
    states, controls, times, falls = [x.copy()], [], [], []
    error = None
    for t in range(draws.shape[0]):
        t0 = time.perf_counter()
        try:
            u = np.atleast_1d(np.asarray(controller(t, x.copy()), dtype=float))
        except Exception as exc:  # noqa: BLE001 - any controller failure ends this run only
            error = f"controller raised {type(exc).__name__} at step {t}: {exc}"
            break
        elapsed = time.perf_counter() - t0
        if u.shape != (m,):
            error = f"controller returned {u.size} values at step {t}, expected {m}"
            break
        if not np.all(np.isfinite(u)):
            error = f"controller returned a non-finite control {tuple(u.tolist())} at step {t}"
            break
        times.append(elapsed)
        falls.append(isinstance(controller, ReportsFallback) and bool(controller.last_fallback))
        x, u = (np.array(a, dtype=float) for a in step(t, x, u, draws[t]))
        states.append(x.copy())
        controls.append(u)
    return HostRun(states=np.array(states), controls=np.array(controls).reshape(len(controls), m),
                   step_seconds=np.array(times), fallback=np.array(falls, bool), error=error)


def timing(step_seconds: np.ndarray) -> dict[str, float]:
    """Per-step controller time in ms: median, p95, p99, max (NaN for no step)."""
    if step_seconds.size == 0:
        return dict(step_ms_median=math.nan, step_ms_p95=math.nan, step_ms_p99=math.nan, step_ms_max=math.nan)
    ms = 1e3 * step_seconds
    return dict(step_ms_median=float(np.median(ms)), step_ms_p95=float(np.percentile(ms, 95)),
                step_ms_p99=float(np.percentile(ms, 99)), step_ms_max=float(ms.max()))
