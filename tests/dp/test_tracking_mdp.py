"""The tracking problem as a generic GridMDP agrees with the structured model (a known answer for the generic path)."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

from gpi_jax import RESIDUAL, Grid, Problem, SolverSettings, build_model, solve_mdp, solve_model
from gpi_jax.dp.bellman import q_values_step
from gpi_jax.dp.tracking_mdp import tracking_mdp


def test_the_generic_tracking_table_agrees_with_the_structured_one():
    angle = 2 * np.pi * np.arange(8) / 8
    track = np.stack([0.6 * np.cos(angle), 0.6 * np.sin(angle), angle + np.pi / 2], axis=-1)
    p = Problem(track=track, obstacles=((0.0, 0.0, 0.3),))
    g = Grid.for_problem(p, nx=7, nth=8, nv=3, nw=3, theta_concentration=0.0)
    settings = SolverSettings(tol=1e-5, max_iter=5000, stopping=RESIDUAL)  # the same rule on both engines
    model = build_model(p, g)
    structured = solve_model(model, settings, progress=False)
    generic = solve_mdp(tracking_mdp(p, g), settings)
    assert structured.converged and generic.converged
    scale = np.abs(structured.value).max()
    dv = np.abs(np.asarray(structured.value) - generic.value).max()
    assert dv <= 1e-4 * scale
    # The same greedy controls up to ties, as benchmarks/table_diff.py counts them: where the generic
    # control differs, it is greedy for the structured value to within what the values' difference
    # allows (|Q_a - Q_b| moves by at most gamma dv per control) and float32's rounding of Q.
    ours, theirs = np.asarray(structured.policy_index), np.asarray(generic.policy_index)
    T = ours.shape[0]
    for k in range(T):
        q = np.asarray(q_values_step(model, jnp.asarray(structured.value[(k + 1) % T]), jnp.int32(k)))
        q = q.reshape(q.shape[:3] + (-1,))
        gap = [np.take_along_axis(q, pol[k][..., None], -1)[..., 0] - q.min(-1) for pol in (ours, theirs)]
        assert np.all(gap[0] <= 1e-6 * scale)  # the structured control is its own value's argmin
        assert np.all(gap[1] <= 2 * p.gamma * dv + 1e-6 * scale)


def test_only_a_uniform_heading_axis_and_clamped_edges_have_a_generic_counterpart():
    p = Problem()
    with pytest.raises(ValueError, match="uniform"):
        tracking_mdp(p, Grid.for_problem(p, nx=5, nth=6))
    with pytest.raises(ValueError, match="clamps"):
        tracking_mdp(p, Grid.for_problem(p, nx=5, nth=6, theta_concentration=0.0, edge_rule="penalty"))
