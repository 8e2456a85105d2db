"""The course loop: runs any controller in closed loop and scores it.

Loop (``shared/PROBLEM.md``): ``numpy.random.seed(seed)`` once; at step ``k``
the controller sees ``(k, x_k)``, its control is clipped to ``U``, then the step
draws ``normal(0, sx, 2)`` and ``normal(0, sth, 1)`` in that order (also when
noise is off, so the stream is the same) and ``x_{k+1}`` follows the motion
model. The robot's angle is never wrapped by the loop.

Metrics:
    ``C``: ``sum_k ||p_{k+1} - r_{k+1}|| + |wrap(theta_{k+1} - alpha_{k+1})|`` (0 for perfect tracking);
    ``PA``: the seed report's ``sum_k ||p_{k+1} - r_k|| + |wrap(theta_{k+1} - alpha_k)|``;
    ``collisions``: steps whose ``x_{k+1}`` is inside an obstacle or outside the map.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable

import numpy as np

from gpi_jax import problem as pb
from gpi_jax.problem import Problem

__all__ = ["Rollout", "run_course", "p_controller", "COURSE_START"]

COURSE_START = (1.5, 0.0, np.pi / 2)

Controller = Callable[[int, np.ndarray], tuple[float, float]]


@dataclasses.dataclass(frozen=True)
class Rollout:
    """A closed-loop run.

    Attributes:
        states: ``[N + 1, 3]`` world states ``x_0 .. x_N``.
        references: ``[N + 1, 3]`` reference poses ``r_0 .. r_N``.
        controls: ``[N, 2]`` applied (clipped) controls.
        step_seconds: ``[N]`` wall time of each controller call.
        C, PA: tracking scores (see module docstring).
        collisions: number of steps ending outside the free space.
    """

    states: np.ndarray  # [N + 1, 3]
    references: np.ndarray  # [N + 1, 3]
    controls: np.ndarray  # [N, 2]
    step_seconds: np.ndarray  # [N]
    C: float
    PA: float
    collisions: int


def p_controller(problem: Problem) -> Controller:
    """The course's proportional baseline: ``v = 0.55 |p - r|``, ``w = wrap(alpha - theta)``."""

    def control(k: int, state: np.ndarray) -> tuple[float, float]:
        rx, ry, alpha = pb.reference(problem, k)
        v = 0.55 * float(np.hypot(state[0] - rx, state[1] - ry))
        w = float(pb.wrap_angle(alpha - state[2]))
        return v, w

    return control


def run_course(problem: Problem, controller: Controller, *, steps: int = 240, seed: int = 10,
               noise: bool = True, start=COURSE_START) -> Rollout:
    """Runs ``controller`` on the course loop and scores it."""
    np.random.seed(seed)
    sx, sy, sth = problem.sigma
    x = np.array(start, dtype=float)
    states, controls, times = [x.copy()], [], []
    for k in range(steps):
        t0 = time.perf_counter()
        v, w = controller(k, x.copy())
        times.append(time.perf_counter() - t0)
        v = float(np.clip(v, *problem.v_bounds))
        w = float(np.clip(w, *problem.w_bounds))
        nxy = np.random.normal(0, 1, 2) * (sx, sy)
        nth = np.random.normal(0, 1, 1)[0] * sth
        n = (nxy[0], nxy[1], nth) if noise else (0.0, 0.0, 0.0)
        x = np.array(pb.motion(problem, x[0], x[1], x[2], v, w, np, n), dtype=float)
        states.append(x.copy())
        controls.append((v, w))
    states = np.array(states)
    ks = np.arange(steps + 1)
    refs = np.stack(pb.reference(problem, ks), axis=-1)
    pos_err = np.hypot(states[1:, 0] - refs[1:, 0], states[1:, 1] - refs[1:, 1])
    ang_err = np.abs(pb.wrap_angle(states[1:, 2] - refs[1:, 2]))
    pa_pos = np.hypot(states[1:, 0] - refs[:-1, 0], states[1:, 1] - refs[:-1, 1])
    pa_ang = np.abs(pb.wrap_angle(states[1:, 2] - refs[:-1, 2]))
    hits = pb.collides(problem, states[1:, 0], states[1:, 1])
    return Rollout(states=states, references=refs, controls=np.array(controls), step_seconds=np.array(times),
                   C=float((pos_err + ang_err).sum()), PA=float((pa_pos + pa_ang).sum()), collisions=int(hits.sum()))
