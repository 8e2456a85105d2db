"""Observed collisions against the DP's prediction: the check of a table's ``collision_probability``.

A table solved with ``--probability-horizon H`` holds ``C[k, e]``, the table policy's probability of a
collision within ``H`` steps from error state ``e`` at step ``k`` (:mod:`gpi_jax.dp.collision`). Each
run is cut into windows of ``H`` steps, ``t = 0, H, 2H, ...``; a window's prediction is ``C`` at
``(t mod T, e_t)`` (multilinear on the nodes, the heading periodic) and its outcome whether any of
``x_{t+1} .. x_{t+H}`` collides. Given the window starts, the outcomes are independent Bernoulli
trials of those probabilities, so the observed count should lie in ``sum p +- 1.96 sqrt(sum p (1 - p))``
(normal approximation) when the model holds.
"""

from __future__ import annotations

import math

import numpy as np

from gpi_jax import problem as pb
from gpi_jax.dp.interp import multilinear

__all__ = ["collision_windows"]


def collision_windows(problem, table, states: np.ndarray) -> dict[str, float] | None:
    """The windows' predicted and observed collisions for runs ``states [S, N + 1, 3]`` (``None``: the table
    holds no probability, or the runs are shorter than its horizon)."""
    prob = getattr(table, "collision_probability", None)
    if prob is None:
        return None
    H, T = int(table.solver["probability_horizon"]), prob.shape[0]
    states = states[np.all(np.isfinite(states), axis=(1, 2))]
    n = states.shape[1] - 1
    starts = np.arange(0, n - H + 1, H)
    if starts.size == 0 or len(states) == 0:
        return None
    hits = pb.collides(problem, states[:, 1:, 0], states[:, 1:, 1])  # [S, N]: step j ends at x_{j+1}
    p, won = [], []
    for t in starts:
        rx, ry, alpha = pb.reference(problem, int(t), np)
        e = np.stack([states[:, t, 0] - rx, states[:, t, 1] - ry, pb.wrap_angle(states[:, t, 2] - alpha)], -1)
        p.append(multilinear(prob[t % T], table.state_axes, (False, False, True), e, periods=(None, None, 2 * np.pi)))
        won.append(hits[:, t:t + H].any(1))
    p, won = np.concatenate(p).astype(float), np.concatenate(won)
    mean, half = float(p.sum()), 1.96 * math.sqrt(float((p * (1 - p)).sum()))
    return {"collision_windows": int(p.size), "collision_horizon": H, "observed_collision_windows": int(won.sum()),
            "predicted_collision_windows": mean, "predicted_lo": max(0.0, mean - half), "predicted_hi": mean + half}
