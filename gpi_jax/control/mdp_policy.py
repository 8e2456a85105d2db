"""The greedy policy of a solved :class:`gpi_jax.GridMDP`, straight from its result: a table policy with no file.

:class:`MDPPolicy` is :class:`gpi_jax.control.policy.TablePolicy` on the table the result would be
saved as, so it has the same modes (lookup, nearest, lookahead with ``value``) and the same contract
for a bad state (counted, answered with ``mdp.safe_control``).
"""

from __future__ import annotations

import numpy as np

from gpi_jax.control.controller import POLICY_MODES
from gpi_jax.control.policy import TablePolicy
from gpi_jax.dp.backups.grid import mdp_record
from gpi_jax.dp.grid_mdp import GridMDP
from gpi_jax.io.format import Table, stage_policy

__all__ = ["MDP_POLICY_MODES", "MDPPolicy"]

#: How :class:`MDPPolicy` reads its table (the table policy's modes).
MDP_POLICY_MODES = POLICY_MODES


class MDPPolicy(TablePolicy):
    """A controller from ``mdp`` and its solved ``policy_index [T, n1, ..., nN]`` (e.g. ``solve_mdp(mdp)``).

    Args:
        mdp: the solved :class:`GridMDP`.
        policy_index: ``[T, n1, ..., nN]`` control indices (``result.policy_index``; a finite horizon's
            ``[H, ...]``: past stage ``H - 1`` the controller holds the last stage's controls).
        mode: one of :data:`MDP_POLICY_MODES`.
        value: ``[T, n1, ..., nN]`` the solved value (``result.value``; a horizon's ``[H + 1, ...]``), needed
            for ``"lookahead"``.
    """

    def __init__(self, mdp: GridMDP, policy_index, mode: str = "lookup", *, value=None) -> None:
        if not isinstance(mdp, GridMDP):
            raise TypeError(f"mdp must be a GridMDP, got {type(mdp).__name__}")
        if hasattr(policy_index, "policy_index"):  # the solve's result itself
            raise TypeError(f"policy_index must be an array, got a {type(policy_index).__name__}: pass "
                            "MDPPolicy(mdp, result.policy_index, value=result.value)")
        shape = (mdp.steps + (mdp.horizon is not None), *mdp.shape[1:])  # a horizon's value: H + 1 stages
        idx = stage_policy(policy_index, mdp.horizon)
        if idx.shape != shape:
            raise ValueError(f"policy_index has shape {np.shape(policy_index)}, expected {mdp.shape} for this MDP")
        if not np.issubdtype(idx.dtype, np.integer) or idx.min() < 0 or idx.max() >= mdp.n_controls:
            raise ValueError(f"policy_index must hold integers in [0, {mdp.n_controls})")
        if value is None and mode == "lookahead":
            raise ValueError("mode 'lookahead' needs the solved value: pass value=result.value")
        value = np.zeros(shape, np.float32) if value is None else np.asarray(value, np.float32)
        if value.shape != shape:
            raise ValueError(f"value has shape {value.shape}, expected {shape} for this MDP")
        if not np.all(np.isfinite(value)):
            raise ValueError("value must be finite in float32 (the solved result.value); it holds NaN or inf, "
                             "or values beyond float32's range")
        table = Table(value=value, policy_index=idx, controls=mdp.controls, residual_history=np.zeros(0),
                      axes=(np.arange(shape[0], dtype=float), *(np.asarray(a) for a in mdp.axes)), kind="grid_mdp",
                      records={"mdp": mdp_record(mdp)}, solver={}, versions={}, created="", digest="",
                      path="<in memory>")
        super().__init__(table, mode, problem=mdp)
        self.mdp = mdp
