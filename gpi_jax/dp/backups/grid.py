r"""The backup of a :class:`~gpi_jax.dp.grid_mdp.GridMDP` (stored or matrix-free) or an explicit ``(R, Q)``.

Step ``k``'s state-action values against the continuation ``C = lambda occ_{k+1} + gamma V_{k+1}``
are ``Q_k = cost_k + sum_j p_j C[x_j]`` over the successor entries of :mod:`gpi_jax.dp.grid_mdp`,
accumulated entry by entry (:func:`gpi_jax.dp.grid_mdp.expected`) on both paths, so that they agree
bit for bit: **stored** (every entry computed once, :func:`gpi_jax.dp.grid_mdp.stored_model`; the
loop's ``data`` is the :class:`~gpi_jax.dp.grid_mdp.StoredModel`) or **matrix-free** (recomputed in
every backup, in state chunks; ``data`` is the chunked node coordinates and the occupancy). An
:class:`~gpi_jax.dp.explicit_mdp.ExplicitMDP` is a stored model given whole.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from gpi_jax.dp import grid_mdp
from gpi_jax.dp.grid_mdp import StoredModel, expected
from gpi_jax.dp.settings import MDP_DEFAULTS

__all__ = ["GridBackup", "mdp_record", "stored_sharding"]

_SAMPLE = 512  # nodes the fingerprints evaluate the user's functions on (evenly spread)


def _row(a, k):
    """``a[k]`` for a static (int) or traced step index."""
    return a[k] if isinstance(k, int) else lax.dynamic_index_in_dim(a, k, 0, keepdims=False)


def _q_rows(succ, prob, cost, c):
    """``cost + sum_j prob[..., j] c[succ[..., j]]`` over row-major entries ``[..., K]`` (a step's pairs
    ``[S, A, K]``, a chunk's ``[B, A, K]``, a policy's ``[S, K]``), summed entry by entry in one fused
    loop: the one sum every backup of both paths makes, so that they round alike, and faster than a
    reduction over ``K`` in chunks of states on the grid MDPs and the explicit ones measured
    (``docs/performance.md``)."""
    # unstack: one split, where K indexings trace more slowly to the same program
    return cost + expected(list(zip(jnp.unstack(succ, axis=-1), jnp.unstack(prob, axis=-1), strict=True)), c)


def _pick(a, pol):
    """A policy's entries ``[T, S(, K)]`` from ``[T, S, A(, K)]`` (``pol [T, S]``): whole rows gathered,
    with no bounds handling (``take_along_axis``'s fill laid its output out twice); the indices are
    clipped to the controls instead, which costs ``[T, S]`` integers."""
    T, S, A = a.shape[:3]
    rows = (jnp.arange(T, dtype=jnp.int32)[:, None] * S + jnp.arange(S, dtype=jnp.int32)) * A \
        + jnp.clip(pol, 0, A - 1).astype(jnp.int32)
    flat = a.reshape((T * S * A,) + a.shape[3:])
    return flat.at[rows].get(mode="promise_in_bounds", wrap_negative_indices=False)


@dataclasses.dataclass(frozen=True)
class GridBackup:
    """A grid or explicit MDP's backup (static part; hashed by the MDP's identity and the settings).

    Attributes:
        mdp: the :class:`~gpi_jax.dp.grid_mdp.GridMDP` or :class:`~gpi_jax.dp.explicit_mdp.ExplicitMDP`.
        path: ``"stored"`` or ``"matrix-free"``.
        dtype_name: ``"float32"`` or ``"float64"``.
        mesh: matrix-free: the devices the state chunks are split over (``None``: one device).
        explicit: ``mdp`` is an :class:`~gpi_jax.dp.explicit_mdp.ExplicitMDP` (stored, no matrix-free twin).
        discount: a ``gamma`` in place of the MDP's (``None``: its own).
        entries, stages: a stored model's entries per pair and steps where they are not the MDP's (the
            reach-avoid model of :mod:`gpi_jax.dp.reach_model`); ``None``: the MDP's.
    """

    mdp: Any
    path: str
    dtype_name: str
    mesh: Mesh | None = None
    explicit: bool = False
    discount: float | None = None  # a gamma in place of the MDP's
    entries: int | None = None
    stages: int | None = None

    @property
    def name(self) -> str:
        return "explicit/rows" if self.explicit else f"grid/{self.path}"

    @property
    def steps(self) -> int:
        return int(self.mdp.steps if self.stages is None else self.stages)

    @property
    def gamma(self) -> float:
        return float(self.mdp.gamma if self.discount is None else self.discount)

    @property
    def state_shape(self) -> tuple[int, ...]:
        return tuple(self.mdp.shape[1:])

    @property
    def n_controls(self) -> int:
        return int(self.mdp.n_controls)

    @property
    def terms(self) -> int:
        return int(self.mdp.n_successors if self.entries is None else self.entries) + 1

    @property
    def collision_cost(self) -> float:
        return float(self.mdp.collision_cost)

    @property
    def dtype(self):
        return self.dtype_name

    @property
    def defaults(self) -> dict[str, Any]:
        return MDP_DEFAULTS

    def place(self, tree):
        return tree

    def _continuation(self, occ, v_next, k):
        """``[S]``: ``lambda occ_{k+1} + gamma V_{k+1}`` (``occ [T, S]``, or a horizon's ``[H + 1, S]``)."""
        k1 = (k + 1) % occ.shape[0]
        return self.collision_cost * _row(occ, k1) + self.gamma * v_next.reshape(-1)

    def _out(self, a):
        """``a [S', ...]`` as the state shape: a stored model padded for a mesh (``S' > S``) cut to ``S``."""
        return (a if a.shape[0] == self.mdp.n_states else a[: self.mdp.n_states]).reshape(self.state_shape)

    # -- the stored path: data is a StoredModel -------------------------------------------------------
    def _stored_q(self, m: StoredModel, v_next, k):
        c = self._continuation(m.occupied, v_next, k)
        return _q_rows(_row(m.succ, k), _row(m.prob, k), _row(m.cost, k), c)

    # -- the matrix-free path: data is (x_chunks [C, B, N], occupied [T, S]) --------------------------
    def _chunk_entries(self, k: int, xc):
        """``(succ [B, A, K], prob [B, A, K], cost [B, A])`` of the states ``xc [B, N]`` under every control.

        The probabilities and costs are laid out whole (as the stored build lays its ``[S, A, K]``)
        before anything sums them: computed inside the sum (or for one control per state), XLA rounds
        some of them otherwise (it contracts products into sums as its fusion allows), and the paths
        would part. That costs the matrix-free path about half its fused throughput
        (``docs/performance.md``); the indices are integers, exact in any fusion.
        """
        succ, prob, cost = grid_mdp.successors(self.mdp, k, xc, jnp.dtype(self.dtype_name))
        return (succ, *lax.optimization_barrier((prob, cost)))

    def _chunked(self, per_chunk, x_chunks, mapped=None, shared=None):
        """``per_chunk(xc, mapped_c, shared)`` over the state chunks (each device of the mesh its share of
        them; ``shared`` whole on each), cut to the ``S`` states."""
        def local(xs, ms, sh):
            return lax.map(lambda a: per_chunk(*a, sh), (xs, ms))

        if self.mesh is not None:
            split = PartitionSpec("states")
            local = jax.shard_map(local, mesh=self.mesh, in_specs=(split, split, PartitionSpec()), out_specs=split)
        out = local(x_chunks, mapped, shared)
        return jax.tree_util.tree_map(lambda q: q.reshape((-1,) + q.shape[2:])[: self.mdp.n_states], out)

    def _free_q(self, data, v_next, k):
        """``[S, A]``: step ``k``'s state-action values, the entries recomputed chunk by chunk."""
        x_chunks, occ = data
        c = self._continuation(occ, v_next, k)

        def at(kk: int, c):
            def per_chunk(xc, _, c):
                return _q_rows(*self._chunk_entries(kk, xc), c)

            return self._chunked(per_chunk, x_chunks, shared=c)

        if isinstance(k, int) or self.steps == 1:
            return at(0 if self.steps == 1 else k, c)
        # The user's functions see a plain int step: one branch per step.
        return lax.switch(k, [functools.partial(at, kk) for kk in range(self.steps)], c)

    def _free_policy(self, data, pol) -> StoredModel:
        """The policy's entries ``[T, S, K]`` (and costs ``[T, S]``), computed as an improvement computes them."""
        x_chunks, occ = data
        C, B = x_chunks.shape[:2]
        pol_chunks = jnp.pad(pol, ((0, 0), (0, C * B - pol.shape[1])), mode="edge").reshape(self.steps, C, B)

        parts = [self._chunked(lambda xc, pc, _, kk=kk: self._picked(kk, xc, pc), x_chunks, pol_chunks[kk])
                 for kk in range(self.steps)]
        succ, prob, cost = (jnp.stack(a) for a in zip(*parts, strict=True))
        return StoredModel(succ=succ, prob=prob, cost=cost, occupied=occ)

    def _picked(self, k: int, xc, pc):
        """``(succ [B, K], prob [B, K], cost [B])`` of the states ``xc`` under their controls ``pc [B]``."""
        succ, prob, cost = self._chunk_entries(k, xc)
        idx = pc[:, None, None]
        return (jnp.take_along_axis(succ, idx, 1)[:, 0], jnp.take_along_axis(prob, idx, 1)[:, 0],
                jnp.take_along_axis(cost, pc[:, None], 1)[:, 0])

    # -- the protocol ---------------------------------------------------------------------------------
    def improve(self, data, v_next, k):
        q = self._stored_q(data, v_next, k) if self.path == "stored" else self._free_q(data, v_next, k)
        return self._out(q.min(-1)), self._out(q.argmin(-1).astype(jnp.int32))

    def policy_data(self, data, policy):
        """The policy's entries picked once per improvement (a sweep then costs ``1 / A`` of an
        improvement): from the stored ones, or (matrix-free) computed as an improvement computes them,
        so that both paths evaluate the same numbers; ``[T, S, K]`` fits where ``[T, S, A, K]`` did not."""
        pol = policy.reshape(self.steps, -1)  # [T, S]
        if self.path != "stored":
            return self._free_policy(data, pol)
        if data.cost.shape[1] != pol.shape[1]:  # a model padded for a mesh: its extra rows take control 0
            pol = jnp.pad(pol, ((0, 0), (0, data.cost.shape[1] - pol.shape[1])))

        return StoredModel(succ=_pick(data.succ, pol), prob=_pick(data.prob, pol), cost=_pick(data.cost, pol),
                           occupied=data.occupied)

    def evaluate(self, data, pdata, v_next, k):  # noqa: ARG002 - the protocol's signature
        c = self._continuation(pdata.occupied, v_next, k)
        return self._out(_q_rows(_row(pdata.succ, k), _row(pdata.prob, k), _row(pdata.cost, k), c))

    def record(self) -> dict[str, Any]:
        if self.explicit:
            horizon = {} if self.mdp.horizon is None else {"horizon": self.mdp.horizon}
            return {"explicit": f"{self.mdp.n_states} states, {self.n_controls} actions", "gamma": self.gamma,
                    **horizon}
        return {**mdp_record(self.mdp), "gamma": self.gamma}


def stored_sharding(mesh: Mesh) -> StoredModel:
    """The stored entries split along the states (axis 1 of each) over ``mesh`` (XLA partitions the loop)."""
    split = NamedSharding(mesh, PartitionSpec(None, "states"))
    return StoredModel(succ=split, prob=split, cost=split, occupied=NamedSharding(mesh, PartitionSpec()))


def _digest(*arrays) -> str:
    h = hashlib.sha256()
    for a in arrays:
        h.update(np.ascontiguousarray(np.asarray(a, dtype=np.float64)).tobytes())
    return h.hexdigest()[:16]


def mdp_record(mdp: grid_mdp.GridMDP) -> dict[str, Any]:
    """What a table and a checkpoint record of ``mdp``: its parameters, and fingerprints of its functions
    (numpy evaluations on a fixed sample of nodes and every control), computed once per MDP object (it is
    frozen; each solve asks again)."""
    return dict(_record(mdp))


@functools.lru_cache(maxsize=32)
def _record(mdp: grid_mdp.GridMDP) -> dict[str, Any]:
    x = grid_mdp.node_states(mdp)
    x = x[np.linspace(0, len(x) - 1, min(_SAMPLE, len(x))).astype(int)]  # [B, N]
    u = mdp.controls
    xb, ub = grid_mdp.all_pairs(x, u, np)
    steps, costs, frees, sigmas = [], [], [], []
    with np.errstate(all="ignore"):
        for k in range(mdp.steps):
            steps.append(np.broadcast_to(mdp.step(k, xb, ub, np), xb.shape))
            costs.append(np.broadcast_to(mdp.cost(k, xb, ub, np), xb.shape[:2]))
            frees.append(np.zeros(len(x)) if mdp.free is None else mdp.free(k, x, np))
            if callable(mdp.sigma):
                sigmas.append(np.broadcast_to(mdp.sigma(k, xb, ub, np), xb.shape))
    return {"gamma": mdp.gamma, "steps": mdp.steps, "periodic": np.asarray(mdp.periodic, dtype=np.int8),
            "quad_nodes": mdp.quad_nodes, "collision_cost": float(mdp.collision_cost),
            "safe_control": np.asarray(mdp.safe_control),
            "sigma": f"function#{_digest(*sigmas)}" if callable(mdp.sigma) else np.asarray(mdp.sigma),
            "step": _digest(*steps), "cost": _digest(*costs), "free": "none" if mdp.free is None else _digest(*frees),
            **_horizon_record(mdp, x)}


def _horizon_record(mdp: grid_mdp.GridMDP, x) -> dict[str, Any]:
    """A finite horizon's ``H``, and fingerprints of the terminal cost and of ``free`` at stage ``H``
    (nothing for an infinite one: its records stay as they were)."""
    if mdp.horizon is None:
        return {}
    with np.errstate(all="ignore"):
        term = np.zeros(len(x)) if mdp.terminal is None else np.broadcast_to(mdp.terminal(x, np), x.shape[:1])
        last = np.zeros(len(x)) if mdp.free is None else mdp.free(mdp.horizon, x, np)
    return {"horizon": mdp.horizon, "terminal": _digest(term, last)}
