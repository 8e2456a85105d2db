"""The shared simulator: runs any controller in closed loop and scores it the same way.

Course loop (``docs/problem.md``): start ``x_0 = (1.5, 0, pi/2)`` (a track's first pose on a
track, :func:`course_start`); at step
``k`` the controller sees ``(k, x_k)``, its control is clipped to ``U``, and
``x_{k+1}`` follows the motion model with the step's noise. The noise stream is
``numpy.random.seed(seed)`` followed, at every step, by ``normal(0, sx, 2)``
then ``normal(0, sth, 1)``; it is drawn also when noise is off, so the stream
is the same either way. The robot's angle is never wrapped by the loop.

Metrics (per run):
    ``C``: ``sum_k ||p_{k+1} - r_{k+1}|| + |wrap(theta_{k+1} - alpha_{k+1})|`` (0 for perfect tracking);
    ``PA``: the seed report's ``sum_k ||p_{k+1} - r_k|| + |wrap(theta_{k+1} - alpha_k)|``;
    ``collisions``: steps whose ``x_{k+1}`` is inside an obstacle or outside the map;
    RMS and max position error, mean |heading error| (both against ``r_{k+1}``),
    control effort ``sum_k |u_k|^2``, per-step controller time (median, p95, max) and fallbacks.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from gpi_jax import problem as pb
from gpi_jax.control.controller import BatchController, Controller, ReportsFallback, TableController
from gpi_jax.control.course import (
    COURSE_SEED,
    COURSE_START,
    COURSE_STEPS,
    course_noise,
    course_start,
    scaled_noise,
)
from gpi_jax.problem import Problem

__all__ = ["Rollout", "SeedRuns", "run_course", "run_seeds", "course_noise", "score", "p_controller",
           "course_start", "COURSE_START", "COURSE_STEPS", "COURSE_SEED"]

def score(problem: Problem, states: np.ndarray, controls: np.ndarray) -> dict[str, np.ndarray]:
    """Tracking metrics of ``states [..., N + 1, 3]`` under ``controls [..., N, 2]`` (course references)."""
    n = states.shape[-2] - 1
    refs = np.stack(pb.reference(problem, np.arange(n + 1)), axis=-1)  # [N + 1, 3]
    nxt = states[..., 1:, :]
    pos = np.hypot(nxt[..., 0] - refs[1:, 0], nxt[..., 1] - refs[1:, 1])
    ang = np.abs(pb.wrap_angle(nxt[..., 2] - refs[1:, 2]))
    pa = np.hypot(nxt[..., 0] - refs[:-1, 0], nxt[..., 1] - refs[:-1, 1]) \
        + np.abs(pb.wrap_angle(nxt[..., 2] - refs[:-1, 2]))
    hits = pb.collides(problem, nxt[..., 0], nxt[..., 1])
    return dict(C=(pos + ang).sum(-1), PA=pa.sum(-1), collisions=hits.sum(-1),
                rms_pos_error=np.sqrt((pos**2).mean(-1)), max_pos_error=pos.max(-1),
                mean_abs_heading_error=ang.mean(-1), control_effort=(controls**2).sum((-1, -2)))


@dataclasses.dataclass(frozen=True)
class Rollout:
    """One closed-loop run.

    Attributes:
        states: ``[n + 1, 3]`` world states ``x_0 .. x_n`` (``n = steps`` unless the run was cut short).
        references: ``[n + 1, 3]`` reference poses ``r_0 .. r_n``.
        controls: ``[n, 2]`` applied (clipped) controls.
        step_seconds: ``[n]`` wall time of each controller call.
        fallback: ``[n]`` whether the controller reported using a fallback at that step.
        metrics: see the module docstring; ``step_ms_*`` and ``fallbacks`` included.
        error: why the run ended early (the controller raised or returned a non-finite control), else None.
    """

    states: np.ndarray  # [n + 1, 3]
    references: np.ndarray  # [n + 1, 3]
    controls: np.ndarray  # [n, 2]
    step_seconds: np.ndarray  # [n]
    fallback: np.ndarray  # [n]
    metrics: dict
    error: str | None = None

    @property
    def C(self) -> float:
        """The scored tracking cost (``metrics["C"]``; NaN for a run with no step)."""
        return self.metrics.get("C", math.nan)

    @property
    def PA(self) -> float:
        """The seed report's tracking cost (``metrics["PA"]``)."""
        return self.metrics.get("PA", math.nan)

    @property
    def collisions(self) -> int:
        """Steps that ended outside the free space (``metrics["collisions"]``)."""
        return self.metrics["collisions"]


def _timing(step_seconds: np.ndarray) -> dict[str, float]:
    if step_seconds.size == 0:
        return dict(step_ms_median=math.nan, step_ms_p95=math.nan, step_ms_p99=math.nan, step_ms_max=math.nan)
    ms = 1e3 * step_seconds
    return dict(step_ms_median=float(np.median(ms)), step_ms_p95=float(np.percentile(ms, 95)),
                step_ms_p99=float(np.percentile(ms, 99)), step_ms_max=float(ms.max()))


def _check_controller(problem: Problem, controller: Controller) -> None:
    """A table controller must have been solved for the simulated problem (TableError naming the fields)."""
    if isinstance(controller, TableController) and controller.table is not None:
        from gpi_jax.io.tables import check_table

        check_table(controller.table, problem)


def run_course(problem: Problem, controller: Controller, *, steps: int = COURSE_STEPS, seed: int = COURSE_SEED,
               noise: bool = True, start=None, check: bool = True) -> Rollout:
    """Runs ``controller`` on the course loop and scores it.

    A controller that raises or returns a non-finite control ends the run; the
    rollout keeps the steps done so far and says why in ``error``. A controller
    may expose ``last_fallback`` (bool) to report fallback use per call. A table
    controller (one with a ``table``) is first checked against ``problem``
    (``check=False`` skips that, for a deliberate mismatch).
    """
    if isinstance(steps, bool) or int(steps) != steps or steps < 1:
        raise ValueError(f"steps must be an integer >= 1, got {steps!r}")
    if check:
        _check_controller(problem, controller)
    start = course_start(problem) if start is None else start
    w = course_noise(problem, seed, steps)
    if not noise:
        w = np.zeros_like(w)
    x = np.array(start, dtype=float)
    states, controls, times, falls = [x.copy()], [], [], []
    error = None
    for k in range(steps):
        t0 = time.perf_counter()
        try:
            u = controller(k, x.copy())
            v, om = float(u[0]), float(u[1])
        except Exception as exc:  # noqa: BLE001 - any controller failure ends this run only
            error = f"controller raised {type(exc).__name__} at step {k}: {exc}"
            break
        times.append(time.perf_counter() - t0)
        if not (math.isfinite(v) and math.isfinite(om)):
            error = f"controller returned a non-finite control ({v}, {om}) at step {k}"
            times.pop()
            break
        falls.append(isinstance(controller, ReportsFallback) and bool(controller.last_fallback))
        v = float(np.clip(v, *problem.v_bounds))
        om = float(np.clip(om, *problem.w_bounds))
        x = np.array(pb.motion(problem, x[0], x[1], x[2], v, om, np, scaled_noise(problem, w[k], v, om)), dtype=float)
        states.append(x.copy())
        controls.append((v, om))
    states = np.array(states)
    controls = np.array(controls).reshape(-1, 2)
    times, falls = np.array(times), np.array(falls, bool)
    refs = np.stack(pb.reference(problem, np.arange(len(states))), axis=-1)
    metrics = {key: float(val) for key, val in score(problem, states, controls).items()} if len(controls) else {}
    metrics["collisions"] = int(metrics.get("collisions", 0))
    metrics.update(_timing(times), fallbacks=int(falls.sum()), steps=len(controls))
    return Rollout(states=states, references=refs, controls=controls, step_seconds=times, fallback=falls,
                   metrics=metrics, error=error)


@dataclasses.dataclass(frozen=True)
class SeedRuns:
    """Closed-loop runs over several seeds.

    Attributes:
        seeds: ``[S]``.
        states: ``[S, N + 1, 3]``.
        controls: ``[S, N, 2]``.
        metrics: each metric as ``[S]``.
        errors: per seed, why the run ended early, else None (those seeds are left out of ``metrics``).
    """

    seeds: np.ndarray  # [S]
    states: np.ndarray  # [S, N + 1, 3]
    controls: np.ndarray  # [S, N, 2]
    metrics: dict
    errors: tuple


def _batched_table_states(problem: Problem, policy, noise: np.ndarray, start) -> tuple[np.ndarray, np.ndarray]:
    """Runs a pure-JAX policy over ``noise [S, N, 3]`` at once (vmap over seeds, scan over steps)."""
    f = jax.vmap(policy.batch, in_axes=(None, 0))

    @jax.jit
    def run(noise_t):
        x0 = jnp.broadcast_to(jnp.asarray(start, jnp.float32), (noise_t.shape[1], 3))

        def step(x, inp):
            k, n = inp
            u = f(k, x)
            x1 = jnp.stack(pb.motion(problem, x[:, 0], x[:, 1], x[:, 2], u[:, 0], u[:, 1], jnp,
                                     scaled_noise(problem, n, u[:, 0], u[:, 1], jnp)), -1)
            return x1, (x1, u)

        _, (xs, us) = jax.lax.scan(step, x0, (jnp.arange(noise_t.shape[0]), noise_t))
        return xs, us

    xs, us = run(jnp.asarray(np.swapaxes(noise, 0, 1), jnp.float32))
    states = np.concatenate([np.broadcast_to(np.asarray(start, float), (noise.shape[0], 1, 3)),
                             np.swapaxes(np.asarray(xs, float), 0, 1)], axis=1)
    return states, np.swapaxes(np.asarray(us, float), 0, 1)


def run_seeds(problem: Problem, controller: Controller, seeds: Sequence[int], *, steps: int = COURSE_STEPS,
              start=None, check: bool = True) -> SeedRuns:
    """Runs ``controller`` once per seed (noise on) and scores every run.

    Controllers with a pure-JAX ``batch(k, state)`` method (:class:`gpi_jax.control.controller.BatchController`,
    e.g. table policies) run all seeds at once under ``vmap``; others run seed by seed through :func:`run_course`.
    """
    seeds = np.asarray(list(seeds), dtype=int)
    if seeds.size == 0:
        raise ValueError("seeds must not be empty")
    if check:
        _check_controller(problem, controller)
    start = course_start(problem) if start is None else start
    noise = np.stack([course_noise(problem, int(s), steps) for s in seeds])
    if isinstance(controller, BatchController):
        states, controls = _batched_table_states(problem, controller, noise, start)
        errors = tuple(None for _ in seeds)
    else:
        runs = [run_course(problem, controller, steps=steps, seed=int(s), start=start, check=False) for s in seeds]
        errors = tuple(r.error for r in runs)
        states = np.stack([r.states if r.error is None else np.full((steps + 1, 3), np.nan) for r in runs])
        controls = np.stack([r.controls if r.error is None else np.full((steps, 2), np.nan) for r in runs])
    ok = np.array([e is None for e in errors])
    metrics = score(problem, states[ok], controls[ok])
    return SeedRuns(seeds=seeds, states=states, controls=controls, metrics=metrics, errors=errors)


def p_controller(problem: Problem) -> Controller:
    """The course's proportional baseline: ``v = 0.55 |p - r|``, ``w = wrap(alpha - theta)`` (clipped by the loop)."""

    def control(k: int, state: np.ndarray) -> tuple[float, float]:
        state, finite = pb.checked_state(state)
        if not finite:
            return problem.safe_control
        rx, ry, alpha = pb.reference(problem, k)
        v = 0.55 * float(np.hypot(state[0] - rx, state[1] - ry))
        w = float(pb.wrap_angle(alpha - state[2]))
        return v, w

    return control
