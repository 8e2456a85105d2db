"""The tracking problem's backup: the structured step of :mod:`gpi_jax.dp.bellman` over the error grid.

The displacement depends on ``(k, eth, u)`` only, so one step's kernels serve the whole ``(ex, ey)``
plane; the improvement step (a value of :class:`~gpi_jax.dp.settings.SolverSettings`, chosen by
:func:`gpi_jax.dp.box.cheaper_step` when ``None``) and the policy step read them from the
:class:`~gpi_jax.dp.transitions.TransitionModel`, which is the loop's ``data``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import jax
from jax import lax
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from gpi_jax.dp.settings import TRACKING_DEFAULTS, SolverSettings, step_name
from gpi_jax.dp.sharding import default_heading_batch, heading_mesh
from gpi_jax.dp.transitions import TransitionModel

__all__ = ["QUICK_COMPILE", "QUICK_COMPILE_MAX_BACKUPS", "TrackingBackup", "quick_compile", "step_backups"]

#: Below this many state-action backups per step a CPU solve is mostly compilation, so its loop is
#: compiled with :data:`QUICK_COMPILE` (``benchmarks/compile_options.py`` measures the trade).
QUICK_COMPILE_MAX_BACKUPS = 2_000_000

#: XLA's older elemental emitter compiles small steps' programs in well under the time of its MLIR
#: fusion emitters, and with 512-bit vectors preferred (a hint, ignored where the CPU has none) their
#: steps run about as fast; on larger steps it slows them down, so those keep XLA's defaults.
QUICK_COMPILE = (("xla_cpu_use_fusion_emitters", False), ("xla_cpu_prefer_vector_width", 512))


def step_backups(model: TransitionModel) -> int:
    """State-action backups of one step: ``X * Y * H`` states times the controls."""
    X, Y, H = model.state_cost.shape
    return X * Y * H * model.control_cost.size


def quick_compile(model: TransitionModel, mesh=None) -> bool:
    """Whether a solve of ``model`` on ``mesh`` (the default device when ``None``) is compiled with
    :data:`QUICK_COMPILE`: on a CPU, for steps of fewer than :data:`QUICK_COMPILE_MAX_BACKUPS` backups."""
    platform = mesh.devices.flat[0].platform if mesh is not None else jax.default_backend()
    return platform == "cpu" and step_backups(model) < QUICK_COMPILE_MAX_BACKUPS


@dataclasses.dataclass(frozen=True)
class TrackingBackup:
    """The structured backup of a tracking :class:`~gpi_jax.dp.transitions.TransitionModel` (static part).

    Hashable by value, so that a second solve of a grid of the same shapes (other ``Q``, ``R``, ``q``:
    arrays of the model) reuses the compiled loop.
    """

    improve_step: Callable  # improve(model, v_next, k, *, mesh, heading_batch) -> (value, policy)
    evaluate_step: Callable  # evaluate(model, v_next, k, policy, *, mesh, heading_batch) -> value
    mesh: Mesh | None
    batch: int
    steps: int
    gamma: float
    state_shape: tuple[int, int, int]  # (X, Y, H)
    n_controls: int
    terms: int
    collision_cost: float
    dtype_name: str
    compiler_options: tuple = ()
    name: str = "tracking"

    @classmethod
    def of(cls, model: TransitionModel, settings: SolverSettings) -> TrackingBackup:
        """The backup of ``model`` with the settings' step functions, devices and heading batch."""
        mesh = heading_mesh(settings.devices)
        improve, evaluate = settings.steps(model)
        return cls(improve_step=improve, evaluate_step=evaluate, mesh=mesh,
                   batch=settings.heading_batch or default_heading_batch(), steps=int(model.occupancy.shape[0]),
                   gamma=float(model.gamma), state_shape=tuple(model.state_cost.shape),
                   n_controls=int(model.control_cost.size), terms=int(sum(model.widths)) + 1,
                   collision_cost=float(model.collision_cost), dtype_name=str(model.state_cost.dtype),
                   compiler_options=QUICK_COMPILE if quick_compile(model, mesh) else ())

    @property
    def dtype(self):
        return self.dtype_name

    @property
    def defaults(self) -> dict[str, Any]:
        return TRACKING_DEFAULTS

    def place(self, tree):
        """``tree`` whole on every device of the mesh (as every process must hold it for a global mesh)."""
        if self.mesh is None:
            return tree
        return jax.device_put(tree, NamedSharding(self.mesh, PartitionSpec()))

    def _replicated(self, tree):
        return tree if self.mesh is None else lax.with_sharding_constraint(
            tree, NamedSharding(self.mesh, PartitionSpec()))

    def improve(self, model, v_next, k):
        return self._replicated(self.improve_step(model, v_next, k, mesh=self.mesh, heading_batch=self.batch))

    def policy_data(self, model, policy):  # noqa: ARG002 - the protocol's signature
        return policy

    def evaluate(self, model, policy, v_next, k):
        pk = lax.dynamic_index_in_dim(policy, k, 0, keepdims=False)
        return self._replicated(self.evaluate_step(model, v_next, k, pk, mesh=self.mesh, heading_batch=self.batch))

    def record(self) -> dict[str, Any]:
        return {"improve": step_name(self.improve_step), "evaluate": step_name(self.evaluate_step)}
