"""The course loop's conventions (``docs/problem.md``): where it starts, how long it runs, its noise stream.

numpy only, so that the command lines read these defaults without JAX.
"""

from __future__ import annotations

import math

import numpy as np

from gpi_jax.problem import Problem

__all__ = ["COURSE_SEED", "COURSE_START", "COURSE_STEPS", "course_noise", "course_start"]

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
    """``[steps, 3]`` noise of the course stream for ``seed`` (numpy's legacy generator, course order)."""
    rs = np.random.RandomState(seed)
    sx, sy, sth = problem.sigma
    out = np.empty((steps, 3))
    for k in range(steps):
        out[k, :2] = rs.normal(0.0, 1.0, 2) * (sx, sy)
        out[k, 2] = rs.normal(0.0, 1.0, 1)[0] * sth
    return out
