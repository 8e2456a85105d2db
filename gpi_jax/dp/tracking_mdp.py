"""The tracking problem written as a generic :class:`gpi_jax.dp.grid_mdp.GridMDP` over ``(k, ex, ey, eth)``.

The structured model (:mod:`gpi_jax.dp.transitions`) and this generic one discretise the same
dynamics the same way (Gauss-Hermite points per noisy axis, multilinear weights on the nodes,
``ex, ey`` clamped at the extent, ``eth`` periodic), so their tables agree up to float32 rounding
and the solvers' tolerances: a check of the generic path on a problem whose answer is known
(``benchmarks/generic_tracking.py``). Only the ``"clamp"`` edge rule and a uniform heading axis
have a generic counterpart.
"""

from __future__ import annotations

from typing import Any

from gpi_jax import problem as pb
from gpi_jax.dp.grid import Grid
from gpi_jax.dp.grid_mdp import GridMDP
from gpi_jax.dp.kernels import QUAD_NODES
from gpi_jax.problem import Problem

__all__ = ["tracking_mdp"]


def tracking_mdp(problem: Problem, grid: Grid, *, quad_nodes: int = QUAD_NODES) -> GridMDP:
    """``problem`` on ``grid`` as a :class:`GridMDP` with state ``x = (ex, ey, eth)`` and control ``(v, w)``.

    Raises:
        ValueError: the grid's heading axis is not uniform, or its edge rule is not ``"clamp"``.
    """
    grid.check(problem)
    if not grid.uniform_theta:
        raise ValueError("a generic grid MDP wraps only a uniform axis: use theta_concentration=0 "
                         f"(got {grid.theta_concentration}, theta_nodes {grid.theta_nodes})")
    if grid.edge_rule != "clamp":
        raise ValueError(f"the generic grid MDP clamps at the box's edges; edge_rule {grid.edge_rule!r} has no "
                         "counterpart there")
    _, x, y, th = grid.axes()

    def split(s):
        return s[..., 0], s[..., 1], s[..., 2]

    def step(k, s, u, xp):
        ex, ey, eth = split(s)
        return xp.stack(pb.error_step(problem, k, ex, ey, eth, u[..., 0], u[..., 1], xp), axis=-1)

    def cost(_k, s, u, xp):
        ex, ey, eth = split(s)
        return pb.stage_cost(problem, ex, ey, eth, u[..., 0], u[..., 1], xp)

    def free(k, s, xp):
        rx, ry, _ = pb.reference(problem, k, xp)
        return ~pb.collides(problem, s[..., 0] + rx, s[..., 1] + ry, margin=problem.safety_margin, xp=xp)

    sigma: Any = problem.sigma
    if callable(problem.sigma):
        def sigma(_k, _s, u, xp):
            parts = pb.noise_std(problem, u[..., 0], u[..., 1], xp)
            return xp.stack([xp.broadcast_to(p, u.shape[:-1]) for p in parts], axis=-1)

    return GridMDP(step=step, cost=cost, axes=[x, y, th], controls=grid.controls(problem), sigma=sigma,
                   gamma=problem.gamma, periodic=[False, False, True], steps=grid.nt, free=free,
                   collision_cost=problem.collision_cost, quad_nodes=quad_nodes)
