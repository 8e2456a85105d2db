"""The course loop's conventions (``docs/problem.md``): where it starts, how long it runs, its noise stream.

numpy only, so that the command lines read these defaults without JAX.
"""

from __future__ import annotations

import math

import numpy as np

from gpi_jax import problem as pb
from gpi_jax.problem import Problem

__all__ = ["COURSE_SEED", "COURSE_START", "COURSE_STEPS", "course_noise", "course_start", "scaled_noise"]

#: Start pose ``(x [m], y [m], theta [rad])`` on the Lissajous curve.
COURSE_START = (1.5, 0.0, math.pi / 2)
#: Steps per run (``sim_time = 120`` s at ``dt = 0.5`` s).
COURSE_STEPS = 240
#: The seed of the course stream (``numpy.random.seed(10)``).
COURSE_SEED = 10


def course_start(problem: Problem) -> tuple[float, float, float]:
    """Where the course starts: ``COURSE_START`` (docs/problem.md) on the Lissajous curve, a track's first pose."""
    return COURSE_START if problem.track is None else problem.track[0]


def course_noise(problem: Problem, seed: int = COURSE_SEED, steps: int = COURSE_STEPS) -> np.ndarray:
    """``[steps, 3]`` noise of the course stream for ``seed`` (numpy's legacy generator, course order).

    With a noise function (``Problem.sigma`` callable) these are the standard normal draws, which the
    simulator scales by the deviations of each step's control (:func:`scaled_noise`).
    """
    from gpi_jax.control.rollout import noise_draws

    scale = (1.0, 1.0, 1.0) if callable(problem.sigma) else problem.sigma
    return noise_draws([seed], steps, 3)[0] * np.asarray(scale, dtype=float)


def scaled_noise(problem: Problem, draw, v, w, xp=np) -> tuple:
    """The noise of one step: ``draw`` (a row of :func:`course_noise`, ``[..., 3]``) under control ``(v, w)``."""
    parts = tuple(draw[..., i] for i in range(3))
    if not callable(problem.sigma):
        return parts  # course_noise scaled them already
    return tuple(d * s for d, s in zip(parts, pb.noise_std(problem, v, w, xp), strict=True))
