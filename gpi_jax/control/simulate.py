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
from collections.abc import Sequence

import jax.numpy as jnp
import numpy as np

from gpi_jax import problem as pb
from gpi_jax.control.controller import Controller, TableController
from gpi_jax.control.course import (
    COURSE_SEED,
    COURSE_START,
    COURSE_STEPS,
    course_noise,
    course_start,
    scaled_noise,
)
from gpi_jax.control.rollout import host_rollout, is_batched, scan_rollout, timing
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

    def step(_k, x, u, z):
        v, om = float(np.clip(u[0], *problem.v_bounds)), float(np.clip(u[1], *problem.w_bounds))
        return pb.motion(problem, x[0], x[1], x[2], v, om, np, scaled_noise(problem, z, v, om)), (v, om)

    run = host_rollout(step, controller, start, w, m=2)
    states, controls, times, falls, error = run.states, run.controls.reshape(-1, 2), run.step_seconds, \
        run.fallback, run.error
    refs = np.stack(pb.reference(problem, np.arange(len(states))), axis=-1)
    metrics = {key: float(val) for key, val in score(problem, states, controls).items()} if len(controls) else {}
    metrics["collisions"] = int(metrics.get("collisions", 0))
    metrics.update(timing(times), fallbacks=int(falls.sum()), steps=len(controls))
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

    def summary(self) -> dict[str, float]:
        """Each metric's mean over the seeds that ran to the end, with ``runs`` and ``failed`` counts."""
        out = {key: float(np.mean(val)) if np.size(val) else math.nan for key, val in self.metrics.items()}
        return {"runs": int(len(self.seeds)), "failed": sum(e is not None for e in self.errors), **out}

    def __repr__(self) -> str:
        s = self.summary()
        return (f"SeedRuns({s['runs']} seeds, {self.controls.shape[1]} steps, mean C {s.get('C', math.nan):.2f}, "
                f"collision steps {int(np.sum(self.metrics.get('collisions', 0)))}, failed {s['failed']}; "
                "per seed: .metrics['C'], .summary())")


def _batched_states(problem: Problem, policy, noise: np.ndarray, start) -> tuple[np.ndarray, np.ndarray]:
    """Runs a pure-JAX policy over ``noise [S, N, 3]`` at once (:func:`gpi_jax.control.rollout.scan_rollout`)."""
    def step(_k, x, u, z):
        v, om = jnp.clip(u[0], *problem.v_bounds), jnp.clip(u[1], *problem.w_bounds)
        x1 = jnp.stack(pb.motion(problem, x[0], x[1], x[2], v, om, jnp, scaled_noise(problem, z, v, om, jnp)))
        return x1, jnp.stack([v, om])

    return scan_rollout(step, policy.batch, start, noise)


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
    if is_batched(controller):
        states, controls = _batched_states(problem, controller, noise, start)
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
