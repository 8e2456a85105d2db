"""A policy's reach-avoid probability: exact for the model from its table, or Monte Carlo for any controller.

:func:`policy_probability` takes either a table of control indices (evaluated by the reach-avoid
recursion of :mod:`gpi_jax.dp.reach`, exact for the model) or any controller the simulator runs
(:func:`gpi_jax.simulate_mdp`): then the sets are tested on the simulated states at every step and the
answer is an :class:`Estimate` with Wilson's 95% interval. The two, side by side, are the model's
fidelity check (``benchmarks/reach_fidelity.py``).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Any

import numpy as np

from gpi_jax.control.simulate_mdp import simulate_mdp
from gpi_jax.dp.grid_mdp import GridMDP
from gpi_jax.dp.reach import ReachResult, marks, outside_free, reach_policy
from gpi_jax.problem.inputs import integer

__all__ = ["Estimate", "policy_probability", "wilson"]


@dataclasses.dataclass(frozen=True)
class Estimate:
    """A Monte Carlo probability: ``successes`` of ``runs``, with Wilson's 95% interval ``[low, high]``."""

    probability: float
    low: float
    high: float
    runs: int
    successes: int


def wilson(successes: int, runs: int, z: float = 1.959963984540054) -> Estimate:
    """Wilson's score interval (95% by default) of ``successes`` in ``runs`` Bernoulli trials."""
    p = successes / runs
    centre = (p + z * z / (2 * runs)) / (1 + z * z / runs)
    half = z * math.sqrt(p * (1 - p) / runs + z * z / (4 * runs * runs)) / (1 + z * z / runs)
    low = 0.0 if successes == 0 else max(0.0, centre - half)  # exact at the ends, where rounding would miss them
    high = 1.0 if successes == runs else min(1.0, centre + half)
    return Estimate(probability=p, low=low, high=high, runs=runs, successes=successes)


def _is_table(policy) -> bool:
    return isinstance(policy, (np.ndarray, list, tuple)) or hasattr(policy, "__array__")


def policy_probability(mdp, policy: Any, *, target: Callable, avoid: Callable | None = None, horizon: int,
                       dtype: str = "float32", path: str | None = None, x0=None,
                       seeds=None) -> ReachResult | Estimate:
    """The probability that ``policy`` reaches ``target`` before ``avoid`` within ``horizon`` steps.

    Args:
        mdp: a :class:`~gpi_jax.GridMDP` (or, for a table, an :class:`~gpi_jax.ExplicitMDP`).
        policy: a table ``[H, *S]`` of control indices (a :class:`~gpi_jax.dp.reach.ReachResult`'s
            ``policy_index``): the answer is exact for the model, a ``ReachResult``; or a controller
            :func:`gpi_jax.simulate_mdp` runs: the answer is an :class:`Estimate` from ``x0`` over ``seeds``.
        target, avoid: ``fn(k, x, xp) -> bool`` (:func:`gpi_jax.reach_avoid`); ``avoid=None``: outside
            a grid MDP's ``free``.
        dtype, path: the table's solve (:func:`gpi_jax.prepare`).
    """
    if _is_table(policy):
        return reach_policy(mdp, policy, target=target, avoid=avoid, horizon=horizon, dtype=dtype, path=path)
    horizon = integer("horizon", horizon, 1)
    if not isinstance(mdp, GridMDP) or x0 is None or seeds is None:
        raise ValueError("a controller's probability is a Monte Carlo estimate on a GridMDP: give x0 and seeds")
    avoid = avoid if avoid is not None else outside_free(mdp)
    st = simulate_mdp(mdp, policy, x0, steps=horizon, seeds=seeds).states  # [R, H + 1, N]

    def marked(fn, name):
        if fn is None:
            return np.zeros(st.shape[:2], bool)
        return np.stack([marks(fn, k, st[:, k], name) for k in range(horizon + 1)], 1)

    tgt, avd = marked(target, "target"), marked(avoid, "avoid")
    done = tgt | avd
    won = done.any(1) & (tgt & ~avd)[np.arange(len(st)), done.argmax(1)]  # the first stage that decides
    return wilson(int(won.sum()), len(st))
