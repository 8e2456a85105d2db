r"""Reach-avoid probabilities on the one engine: the best policy's, and a given policy's, exact for the model.

With ``target_k`` and ``avoid_k`` the sets ``target(k, x, xp)`` and ``avoid(k, x, xp)`` mark at stage
``k``, the probability of reaching the target before the avoid set within ``H`` steps is the value of
a finite horizon (:mod:`gpi_jax.dp.horizon`) with no cost, ``gamma = 1`` and the sets absorbing:

.. math:: P_H = 1[\text{target}_H \setminus \text{avoid}_H], \qquad
          P_k = \begin{cases} 1 & x \in \text{target}_k \setminus \text{avoid}_k \\
                              0 & x \in \text{avoid}_k \\
                              \max_u \sum_j p_j P_{k+1}(x_j) & \text{else.} \end{cases}

(the avoid set wins a tie). The backup minimises ``-P``; the probability is exact for the model: the
grid's successor entries (its Gauss-Hermite points spread over the nodes) and the sets tested on the
nodes. How far that model lies from the continuous world depends on the grid and on ``quad_nodes``:
raise them until the probability stops moving (``docs/method.md``, ``benchmarks/reach_fidelity.py``).

``horizon=None`` is the unbounded probability: stages are added until one more changes no
probability by more than ``tol``. The probabilities only grow with the horizon, so the answer is a
lower bound, and the rule bounds the last step's change, not the distance to the limit (a slow chain
may creep on): ``converged`` says whether the rule was met within ``max_stages``.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from gpi_jax.dp.backups.grid import GridBackup
from gpi_jax.dp.explicit_mdp import ExplicitMDP
from gpi_jax.dp.grid_mdp import GridMDP, node_states
from gpi_jax.dp.horizon import induction
from gpi_jax.dp.loop import rounding
from gpi_jax.dp.prepared import prepare
from gpi_jax.problem.inputs import integer

__all__ = ["ReachResult", "marks", "outside_free", "reach_avoid", "reach_policy"]


@dataclasses.dataclass(frozen=True)
class ReachResult:
    """Reach-avoid probabilities per stage and state, and the policy they belong to.

    Attributes:
        probability: ``[H + 1, *S]`` the probability, from state ``x`` at stage ``k``, of reaching the
            target before the avoid set by stage ``H``.
        policy_index: ``[H, *S]`` int32 the maximising policy (or the one evaluated).
        horizon: ``H`` (for ``horizon=None``, the stages it took; ``probability`` and ``policy_index``
            are then ``[1, *S]``, the stationary answer).
        converged: the finite horizon's are exact (True); ``horizon=None``: whether the rule was met.
        residual: the last stage's largest change (0 for a finite horizon).
        error_bound: the rounding bound on ``probability`` (``H`` backups of :func:`gpi_jax.dp.loop.rounding`).
        value: ``[H + 1, *S]`` the recursion's own value: a grid MDP's probability on every node as if the
            node were free (what :class:`gpi_jax.control.reach_policy.ReachPolicy` interpolates), an
            explicit MDP's ``probability``.
    """

    probability: np.ndarray  # [H + 1, *S]
    policy_index: np.ndarray  # [H, *S] int32
    horizon: int
    converged: bool
    residual: float
    error_bound: float
    value: np.ndarray  # [H + 1, *S]


def _sets(mdp, fn: Callable | None, stages: int, name: str) -> np.ndarray:
    """``[stages, S]`` bool: ``fn(k, x, np)`` on every node (an explicit MDP's states: their indices)."""
    x = np.arange(mdp.n_states) if isinstance(mdp, ExplicitMDP) else node_states(mdp, np)
    if fn is None and name == "target":
        raise TypeError("target must be a function target(k, x, xp) -> bool, got None")
    if fn is None:
        return np.zeros((stages, len(x)), bool)
    if not callable(fn):
        raise TypeError(f"{name} must be a function {name}(k, x, xp) -> bool, got {fn!r}")
    return np.stack([marks(fn, k, x, name) for k in range(stages)])


def marks(fn: Callable, k: int, x: np.ndarray, name: str) -> np.ndarray:
    """``[...]`` bool: the set ``fn(k, x [..., N], np)`` on the points ``x``, refused unless boolean (or 0 and 1)."""
    try:
        v = np.broadcast_to(np.asarray(fn(k, x, np)), x.shape[:-1] if x.ndim > 1 else x.shape)
    except Exception as exc:  # noqa: BLE001 - any failure (or a wrong shape) is the user's function's
        raise ValueError(f"{name}(k={k}, x, xp) failed on x {x.shape}: {type(exc).__name__}: {exc}") from None
    if v.dtype != bool and not np.all((v == 0) | (v == 1)):
        raise ValueError(f"{name}(k={k}, ...) must return booleans (or 0 and 1), got values like "
                         f"{v[(v != 0) & (v != 1)][:3].tolist()}")
    return v.astype(bool)


def outside_free(mdp: GridMDP) -> Callable | None:
    """``avoid(k, x, xp)``: True outside ``mdp.free`` (``None`` without one)."""
    if mdp.free is None:
        return None
    return lambda k, x, xp: ~np.asarray(mdp.free(k, x, xp), bool)


def _zero_cost(k, x, u, xp):  # noqa: ARG001 - the cost's signature
    return xp.zeros(x.shape[:-1])


def _setup(mdp, target, avoid, horizon: int, dtype: str, path):
    """``(backup, data, terminal [*S], absorb, shown)`` of the reach-avoid recursion over ``horizon`` stages;
    ``shown(V)`` is the probability table a result reports."""
    if isinstance(mdp, GridMDP):
        if path not in (None, "stored"):
            raise ValueError(f"a grid MDP's reach-avoid model is stored (the points' tests kept), got path={path!r}")
        return _grid_setup(mdp, target, avoid, horizon, dtype)
    if not isinstance(mdp, ExplicitMDP):
        raise TypeError(f"mdp must be a GridMDP or an ExplicitMDP, got {type(mdp).__name__}")
    prepared = prepare(mdp, path=path, dtype=dtype)
    data = prepared.data  # no cost: infeasible pairs keep theirs (inf)
    data = dataclasses.replace(data, cost=jnp.where(jnp.isfinite(data.cost), 0.0, data.cost).astype(data.cost.dtype))
    backup = GridBackup(mdp=mdp, path="stored", dtype_name=prepared.dtype, explicit=True, discount=1.0)
    tgt, avd = _sets(mdp, target, horizon + 1, "target"), _sets(mdp, avoid, horizon + 1, "avoid")
    shape, jdt = (horizon + 1, *backup.state_shape), jnp.dtype(prepared.dtype)
    won = -jnp.asarray((tgt & ~avd).reshape(shape), jdt)  # the backup minimises -P
    absorb = (jnp.asarray((tgt | avd).reshape(shape)[:-1]), won[:-1])
    return backup, data, won[-1], absorb, lambda V: -np.asarray(V)


def _grid_setup(mdp: GridMDP, target, avoid, horizon: int, dtype: str):
    """A grid MDP's: the sets tested at the quadrature points (:mod:`gpi_jax.dp.reach_model`); the nodes'
    own membership only in the table shown (1 on the target, 0 on the avoid set)."""
    from gpi_jax.dp.reach_model import point_model
    from gpi_jax.dp.user_checks import check_functions

    avoid = avoid if avoid is not None else outside_free(mdp)
    if mdp.horizon is not None and horizon > mdp.horizon:
        raise ValueError(f"horizon={horizon} is longer than the MDP's own horizon {mdp.horizon}")
    if dtype not in ("float32", "float64"):
        raise ValueError(f"dtype must be 'float32' or 'float64', got {dtype!r}")
    if dtype == "float64" and not jax.config.read("jax_enable_x64"):
        raise ValueError("dtype='float64' needs JAX's x64 mode (jax.config.update('jax_enable_x64', True))")
    tgt, avd = _sets(mdp, target, horizon + 1, "target"), _sets(mdp, avoid, horizon + 1, "avoid")
    check_functions(dataclasses.replace(mdp, cost=_zero_cost, free=None, collision_cost=0.0), jnp.dtype(dtype))
    data = point_model(mdp, target, avoid, horizon, jnp.dtype(dtype))
    backup = GridBackup(mdp=mdp, path="stored", dtype_name=jnp.dtype(dtype).name, discount=1.0,
                        entries=int(data.succ.shape[-1]), stages=int(data.succ.shape[0]))
    shape = (horizon + 1, *backup.state_shape)
    tgt, avd = tgt.reshape(shape), avd.reshape(shape)

    def shown(V):
        return np.where(avd, 0.0, np.where(tgt, 1.0, -np.asarray(V)))

    return backup, data, jnp.zeros(backup.state_shape, jnp.dtype(dtype)), None, shown


def reach_avoid(mdp: GridMDP | ExplicitMDP, *, target: Callable, avoid: Callable | None = None,
                horizon: int | None, dtype: str = "float32", path: str | None = None, tol: float = 1e-6,
                max_stages: int = 10_000) -> ReachResult:
    """The greatest probability, under the model, of reaching ``target`` before ``avoid`` within ``horizon`` steps.

    Args:
        mdp: a :class:`GridMDP` (its ``step`` and ``sigma``; ``cost`` and ``collision_cost`` unused) or an
            :class:`ExplicitMDP` (its ``Q``; ``x`` is then the state index).
        target, avoid: ``fn(k, x [..., N], xp) -> bool [...]`` at stage ``k``; ``avoid=None``: outside a
            grid MDP's ``free`` (nothing without one).
        horizon: ``H`` steps, or ``None``: unbounded, by the rule of the module docstring.
        dtype, path: as :func:`gpi_jax.prepare`.
        tol, max_stages: ``horizon=None``'s rule.
    """
    if horizon is None:
        return _unbounded(mdp, target, avoid, dtype, path, float(tol), integer("max_stages", max_stages, 1))
    horizon = integer("horizon", horizon, 1)
    backup, data, terminal, absorb, shown = _setup(mdp, target, avoid, horizon, dtype, path)
    V, P = induction(backup, horizon, data, terminal, absorb=absorb)
    return _result(backup, shown(V), V, P, horizon, True, 0.0)


def _result(backup, prob, V, P, horizon: int, converged: bool, residual: float) -> ReachResult:
    delta = rounding(terms=backup.terms, dtype=backup.dtype, scale=1.0, collision_cost=0.0, gamma=1.0)
    return ReachResult(probability=np.clip(prob, 0.0, 1.0), policy_index=np.asarray(P), horizon=horizon,
                       converged=converged, residual=residual, error_bound=delta * horizon,
                       value=np.clip(-np.asarray(V), 0.0, 1.0))


def _unbounded(mdp, target, avoid, dtype, path, tol: float, max_stages: int) -> ReachResult:
    """``horizon=None``: blocks of stages, doubling, until the last stage changes nothing by more than ``tol``."""
    if not (math.isfinite(tol) and tol > 0):
        raise ValueError(f"tol must be a finite number > 0, got {tol}")
    if getattr(mdp, "steps", 1) != 1 or getattr(mdp, "horizon", None) is not None:
        raise ValueError("horizon=None needs a stationary MDP (steps == 1, no horizon of its own)")
    n, total = 16, 0
    backup, data, terminal, absorb, shown = _setup(mdp, target, avoid, 1, dtype, path)
    v = terminal
    while True:
        n = min(n, max_stages - total)
        stages = None if absorb is None else tuple(jnp.broadcast_to(a[0], (n, *a.shape[1:])) for a in absorb)
        V, P = induction(backup, n, data, v, absorb=stages)
        total += n
        change = float(jnp.abs(V[0] - V[1]).max())
        if change <= tol or total >= max_stages:
            return _result(backup, shown(V[:2])[:1], V[:1], P[:1], total, change <= tol, change)
        v, n = V[0], 2 * n


def _policy_array(mdp, policy, horizon: int) -> np.ndarray:
    idx = np.asarray(policy)
    want = (horizon, *(mdp.shape[1:]))
    if idx.shape != want or not np.issubdtype(idx.dtype, np.integer):
        raise ValueError(f"policy must be an integer array of shape {want} (a stage per step), got {idx.shape}")
    if idx.min() < 0 or idx.max() >= mdp.n_controls:
        raise ValueError(f"policy's control indices must lie in [0, {mdp.n_controls})")
    return idx.astype(np.int32)


def reach_policy(mdp: GridMDP | ExplicitMDP, policy, *, target: Callable, avoid: Callable | None = None,
                 horizon: int, dtype: str = "float32", path: str | None = None) -> ReachResult:
    """The probability, exact for the model, that the table ``policy [H, *S]`` of control indices reaches
    ``target`` before ``avoid`` within ``horizon`` steps (``T_pi`` in place of the maximum)."""
    horizon = integer("horizon", horizon, 1)
    pol = _policy_array(mdp, policy, horizon)
    backup, data, terminal, absorb, shown = _setup(mdp, target, avoid, horizon, dtype, path)
    V, P = induction(backup, horizon, data, terminal, jnp.asarray(pol.reshape(horizon, *backup.state_shape)),
                     absorb=absorb)
    return _result(backup, shown(V), V, P, horizon, True, 0.0)
