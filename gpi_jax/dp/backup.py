r"""The backup protocol: what a problem gives the one GPI loop (:mod:`gpi_jax.dp.gpi`).

A *backup* is a small, frozen, hashable value (it is a static argument of the compiled loop) that
knows one problem's Bellman operators step by step. Its arrays travel separately, as the pytree
``data`` its methods receive, so that a second solve of another problem of the same shapes reuses the
compiled loop. For a value table ``V [T, *state_shape]`` and step ``k`` (``k + 1`` modulo ``T``):

.. math:: (T V)_k = \min_u Q_k[V_{k+1}](\cdot, u), \qquad (T_\pi V)_k = Q_k[V_{k+1}](\cdot, \pi_k),

with ``Q_k[v](x, u) = \ell_k(x, u) + E[\lambda 1[x' \notin F_{k+1}] + \gamma v(x') \mid x, u]``, both
monotone ``gamma``-contractions in the sup norm. Members:

- ``name: str``: what results and checkpoints call it (``"tracking"``, ``"grid/stored"``, ...);
- ``steps: int`` (``T``), ``gamma: float``, ``state_shape: tuple[int, ...]``, ``n_controls: int``;
- ``dtype``: the value table's dtype;
- ``terms: int``: the most products one backup sums (the rounding bound of :mod:`gpi_jax.dp.gpi`);
- ``collision_cost: float``: the largest charge the continuation adds (``lambda``; 0 without one);
- ``defaults: dict``: the settings this problem is solved with where the user leaves them ``None``;
- ``improve(data, v_next [*S], k) -> (v [*S], policy [*S] int32)``: ``(T V)_k`` and its first minimiser;
- ``policy_data(data, policy [T, *S]) -> pdata``: what evaluation sweeps of ``policy`` read (picked once
  per improvement, so that a sweep costs ``1 / A`` of an improvement where the backup can);
- ``evaluate(data, pdata, v_next [*S], k) -> v [*S]``: ``(T_pi V)_k``;
- ``place(tree)``: the loop's state placed where ``data`` lives (devices), or returned as it is;
- ``record() -> dict``: what a checkpoint identifies the problem by (flat, JSON-able values).

Implementations: :class:`gpi_jax.dp.backups.tracking.TrackingBackup` (the structured error-grid
backup), :class:`gpi_jax.dp.backups.grid.GridBackup` (a :class:`~gpi_jax.dp.grid_mdp.GridMDP`, stored or
matrix-free) and the explicit ``(R, Q)`` form through the same stored backup.
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

__all__ = ["Backup"]


@runtime_checkable
class Backup(Protocol):
    """A problem's Bellman operators, step by step (see the module docstring)."""

    name: str
    steps: int
    gamma: float
    state_shape: tuple[int, ...]
    n_controls: int
    terms: int
    collision_cost: float

    @property
    def dtype(self) -> Any: ...

    @property
    def defaults(self) -> dict[str, Any]: ...

    def improve(self, data, v_next, k): ...

    def policy_data(self, data, policy): ...

    def evaluate(self, data, pdata, v_next, k): ...

    def place(self, tree): ...

    def record(self) -> dict[str, Any]: ...
