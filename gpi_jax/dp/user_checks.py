"""Checks of a :class:`gpi_jax.dp.grid_mdp.GridMDP` before a solve: its functions on every node, its sizes.

A solve takes whatever the user's ``step``, ``cost``, ``sigma`` and ``free`` return: a complex result
loses its imaginary part in the cast to the working dtype, a NaN or an overflowing cost spreads through
the value, a ``free`` of 0.5 charges half a collision. :func:`check_functions` evaluates every function
on every node (and, but for ``free``, under every control) at every step, as the solver lays them out,
and refuses the first bad result with the function, the step ``k``, the node and the control named.
:func:`check_sizes` refuses, from the shapes alone, an MDP whose smallest working set cannot fit.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from gpi_jax.dp.grid_mdp import GridMDP, all_pairs, chunked_states
from gpi_jax.dp.horizon import terminal_values
from gpi_jax.dp.memory import require_bytes
from gpi_jax.dp.settings import discount_sum
from gpi_jax.problem.inputs import integer

__all__ = ["MAX_STEPS", "check_functions", "check_sizes", "min_working_bytes"]

#: The largest ``steps`` :func:`check_sizes` takes by default: the solver traces and compiles the user's
#: functions once per step (``k`` is a Python int for them), so its compile time grows with ``steps``.
MAX_STEPS = 10_000
_INDEX_LIMIT = 2**31  # node indices are int32
# Steps compiled together: a program per step pays a whole compile each (100 steps of a 101^2 grid: 25 s on
# a 2-core CPU, against 3 s in one program), and one program for 1000 steps compiled slower than 16 of 64.
_STEPS_PER_PROGRAM = 64
_PROBE = 3  # leading size of the per-state layout a policy evaluation calls the functions on
_WHAT = {"step": "a non-finite successor", "sigma": "a non-finite or negative deviation",
         "cost": "a non-finite cost", "free": "a value other than 0 or 1 (True or False)"}


def _working_dtype(dtype) -> np.dtype:
    """``dtype`` as JAX computes in it (float64 is float32 without x64 mode)."""
    return np.dtype(jax.dtypes.canonicalize_dtype(jnp.dtype(dtype)))


def min_working_bytes(mdp: GridMDP, itemsize: int = 4, chunk: int = 16384) -> int:
    """A floor of any solve's memory [bytes]: the tables ``[T, S]`` (value, its backup, the continuation,
    the int32 policy) and one chunk of ``min(chunk, S)`` states under every control (``K`` successor
    indices and probabilities, the mean successor, the cost and the Q-value of each pair).

    The solver's peak is higher (``gpi_jax.dp.solve_mdp.peak_bytes``); what exceeds this floor cannot work.
    """
    T, S, A, K, N = mdp.steps, mdp.n_states, mdp.n_controls, mdp.n_successors, len(mdp.axes)
    tables = T * S * (3 * itemsize + 4)
    pairs = min(chunk, S) * A * (K * (4 + itemsize) + (N + 2) * itemsize)
    return tables + pairs


def check_sizes(mdp: GridMDP, itemsize: int = 4, available: int | None = None, *, chunk: int = 16384,
                max_steps: int = MAX_STEPS) -> int:
    """Refuses, from the shapes alone (nothing allocated), a grid MDP no solve can hold.

    Args:
        mdp: the MDP.
        itemsize: bytes per working float (4: float32, 8: float64).
        available: memory to fit [bytes]; default :func:`gpi_jax.dp.memory.available_bytes`, or the
            default device's memory where it reports less (a GPU's).
        chunk: states per chunk of the solve.
        max_steps: the largest ``steps`` taken.

    Returns:
        :func:`min_working_bytes`.

    Raises:
        TypeError: ``mdp`` is not a ``GridMDP``.
        ValueError: ``steps`` above ``max_steps``, ``2^31`` states or more (int32 node indices), or a
            floor of the working set above ``available``.
    """
    if not isinstance(mdp, GridMDP):
        raise TypeError(f"mdp must be a GridMDP, got {type(mdp).__name__}")
    chunk = integer("chunk", chunk, 1)
    if mdp.steps > max_steps:
        raise ValueError(f"steps={mdp.steps} is more than {max_steps}: the solver compiles every step's functions "
                         "separately (pass max_steps to allow more)")
    if mdp.n_states >= _INDEX_LIMIT:
        raise ValueError(f"the grid has {mdp.n_states} states; node indices are int32, so at most {_INDEX_LIMIT - 1}")
    if available is None:
        from gpi_jax.dp.memory import available_bytes, device_memory_bytes  # looked up now: tests patch them

        available = min(available_bytes(), device_memory_bytes(jax.devices()[0]) or math.inf)
    need = min_working_bytes(mdp, itemsize, chunk)
    T, S, A, K = mdp.steps, mdp.n_states, mdp.n_controls, mdp.n_successors
    hint = "; a smaller chunk would fit" if min_working_bytes(mdp, itemsize, 0) < available else ""
    require_bytes(need, "a solve needs at least", f" (tables [T, S] = [{T}, {S}] and a chunk of {min(chunk, S)} "
                  f"states x {A} controls x {K} successors, {itemsize}-byte floats)", hint, available)
    return need


def _raw(name: str, k: int, call, want: tuple, x_shape: tuple) -> jax.Array:
    """What ``call()`` (the user's ``name`` at step ``k``, on states ``x_shape``) returns, uncast: real,
    broadcasting to ``want``."""
    try:
        raw = jnp.asarray(call())
    except Exception as exc:  # noqa: BLE001 - any failure is the user's function's
        kind = TypeError if isinstance(exc, TypeError) else ValueError
        first_line = (str(exc).splitlines() or [""])[0]  # JAX appends pages of advice; the cause keeps them
        raise kind(f"{name} raised {type(exc).__name__} at step k={k} on x of shape {x_shape} with xp=jax.numpy: "
                   f"{first_line}") from exc
    if jnp.iscomplexobj(raw):  # before any cast: a cast to float drops the imaginary part silently
        raise TypeError(f"{name} returned complex values ({raw.dtype}) at step k={k}; it must return real ones")
    try:
        ok = np.broadcast_shapes(raw.shape, want) == want
    except ValueError:
        ok = False
    if not ok:
        raise ValueError(f"{name} returned shape {raw.shape} at step k={k} on x of shape {x_shape}; "
                         f"it must broadcast to {want}")
    return raw


def _evaluated(mdp: GridMDP, k: int, x, u, dtype, zero=0.0) -> dict:
    """``{name: (values [..., d], bad [...])}`` of step, cost and a callable sigma on pairs ``x [..., N]``,
    ``u [..., m]``, cast to ``dtype`` as the solver casts them; shapes and dtypes refused while tracing.

    ``zero`` (0, passed at run time) is added to every value: for a function returning a constant, XLA
    would otherwise fold the masks and their reductions over the whole chunk while compiling (minutes).
    """
    lead = x.shape[:-1]
    cast = lambda raw, shape: jnp.broadcast_to(raw.astype(dtype) + zero, shape)  # noqa: E731
    mean = cast(_raw("step", k, lambda: mdp.step(k, x, u, jnp), x.shape, x.shape), x.shape)
    cost = cast(_raw("cost", k, lambda: mdp.cost(k, x, u, jnp), lead, x.shape), lead)
    out = {"step": (mean, ~jnp.all(jnp.isfinite(mean), -1)), "cost": (cost[..., None], ~jnp.isfinite(cost))}
    if callable(mdp.sigma):
        sig = cast(_raw("sigma", k, lambda: mdp.sigma(k, x, u, jnp), x.shape, x.shape), x.shape)
        out["sigma"] = (sig, ~jnp.all(jnp.isfinite(sig) & (sig >= 0), -1))
    return out


def _free(mdp: GridMDP, k: int, x, dtype, zero=0.0) -> tuple:
    """``(values [...], bad [...])`` of ``free`` on states ``x [..., N]`` cast to ``dtype``: bad where not 0
    or 1 (``(None, None)`` for booleans, which cannot be; ``zero`` as for :func:`_evaluated`)."""
    lead = x.shape[:-1]
    raw = _raw("free", k, lambda: mdp.free(k, x, jnp), lead, x.shape)
    if raw.dtype == bool:
        return None, None
    val = jnp.broadcast_to(raw.astype(dtype) + zero, lead)
    return val, ~((val == 0) | (val == 1))  # NaN is neither


def _first(bad, values, valid) -> tuple:
    """``(count, first flat index, its values)`` of the bad entries among the valid ones."""
    bad = (bad & valid).reshape(-1)
    i = jnp.argmax(bad)
    return jnp.sum(bad, dtype=jnp.int32), i, values.reshape(bad.size, -1)[i]


@functools.partial(jax.jit, static_argnums=(0, 1, 2))
def _report(mdp: GridMDP, steps: tuple, dtype, x_chunks, valid, zero) -> list:
    """Per step of ``steps``, per chunk: ``{name: (count, first, values)}`` of the bad results and the
    largest finite ``|cost|`` with its place."""
    u = jnp.asarray(mdp.controls, dtype)

    def one_step(k, xc, ok):
        got = _evaluated(mdp, k, *all_pairs(xc, u), dtype, zero)
        out = {name: _first(bad, val, ok[:, None]) for name, (val, bad) in got.items()}
        if mdp.free is not None:
            val, bad = _free(mdp, k, xc, dtype, zero)
            if bad is not None:
                out["free"] = _first(bad, val[:, None], ok)
        cost = got["cost"][0][..., 0]
        size = jnp.where(jnp.isfinite(cost) & ok[:, None], jnp.abs(cost), 0).reshape(-1)
        return out, (jnp.max(size), jnp.argmax(size))

    return lax.map(lambda args: [one_step(k, *args) for k in steps], (x_chunks, valid))


def _reports(mdp: GridMDP, dtype, x_chunks, valid):
    """``(k, report)`` of every step, from programs of ``_STEPS_PER_PROGRAM`` steps each."""
    zero = jnp.zeros((), dtype)
    for start in range(0, mdp.steps, _STEPS_PER_PROGRAM):
        steps = tuple(range(start, min(start + _STEPS_PER_PROGRAM, mdp.steps)))
        yield from zip(steps, jax.device_get(_report(mdp, steps, dtype, x_chunks, valid, zero)), strict=True)


def _probe(mdp: GridMDP, k: int, dtype) -> None:
    """Traces the functions on the per-state layout ``x [3, N]``, ``u [3, m]`` (a policy's evaluation), so
    that a shape right only for every-control pairs is refused too."""
    x = jax.ShapeDtypeStruct((_PROBE, len(mdp.axes)), dtype)
    u = jax.ShapeDtypeStruct((_PROBE, mdp.controls.shape[1]), dtype)
    jax.eval_shape(lambda x, u: _evaluated(mdp, k, x, u, dtype), x, u)
    if mdp.free is not None:
        jax.eval_shape(lambda x: _free(mdp, k, x, dtype), x)


def _where(mdp: GridMDP, flat: int, per_state: bool) -> str:
    """``node s x=(...) under control a u=(...)`` of a flat state(-control) index."""
    s, a = (flat, None) if per_state else divmod(flat, mdp.n_controls)
    coords = np.unravel_index(s, mdp.shape[1:])
    x = tuple(round(mdp.axes[i][j], 6) for i, j in enumerate(coords))
    return f"node {s} x={x}" + ("" if a is None else f" under control {a} u={tuple(mdp.controls[a].tolist())}")


def _refuse_bad(mdp: GridMDP, k: int, name: str, found, chunk: int) -> None:
    """Raises ValueError naming the first bad node (and control) of one function's ``(count, first, values)``."""
    count, first, values = (np.asarray(a) for a in found)
    if not count.any():
        return
    c = int(np.flatnonzero(count)[0])
    per_state = name == "free"
    flat = c * chunk * (1 if per_state else mdp.n_controls) + int(first[c])
    got = ", ".join(f"{v:.6g}" for v in values[c].tolist())
    unit = "nodes" if per_state else "node-control pairs"
    raise ValueError(f"{name} returned {_WHAT[name]} at step k={k} on {int(count.sum())} {unit}; the first, "
                     f"{_where(mdp, flat, per_state)}, gives {got if values.shape[-1] == 1 else f'({got})'}")


def _refuse_overflow(mdp: GridMDP, k: int, dtype: np.dtype, sizes, at, chunk: int, terminal: float) -> None:
    """Raises ValueError where the largest ``|cost|`` at step ``k`` could overflow ``dtype`` once discounted.

    A value is at most ``(max |cost| + collision_cost) sum_k gamma^k + max |terminal|`` in magnitude (the
    collision cost only with ``free``, the terminal only with a horizon), and a residual, the difference
    of two values, twice that: both must stay finite.
    """
    sizes, at = np.asarray(sizes), np.asarray(at)
    c = int(np.argmax(sizes))
    big = float(sizes[c])
    lam = mdp.collision_cost if mdp.free is not None else 0.0
    bound = (big + lam) * discount_sum(mdp.gamma, mdp.horizon) + terminal
    limit = float(jnp.finfo(dtype).max)
    if 2.0 * bound < limit:
        return
    where = _where(mdp, c * chunk * mdp.n_controls + int(at[c]), False)
    also = f", terminal up to {terminal:.3g}" if terminal else ""
    raise ValueError(f"cost reaches |cost| = {big:.3g} at step k={k} ({where}): with gamma={mdp.gamma} and "
                     f"collision_cost={lam}{also} the values reach {bound:.3g} and their differences twice "
                     f"that, beyond {dtype.name}'s largest {limit:.3g}; scale the cost down or solve in float64")


def check_functions(mdp: GridMDP, dtype=jnp.float32, chunk: int = 16384) -> None:
    """Evaluates the MDP's functions as a solve would, on every node at every step, and refuses bad ones.

    Checks, for each step ``k`` in ``range(mdp.steps)``, with ``xp=jax.numpy`` under ``jax.jit``:

    - ``step(k, x, u, xp)`` on every node ``x`` under every control ``u``: real, broadcasting to
      ``x.shape`` ``[..., N]``, finite once cast to ``dtype``;
    - ``cost(k, x, u, xp)``: real, broadcasting to ``x.shape[:-1]``, finite, and small enough that the
      discounted values and residuals stay finite in ``dtype`` (``2 (max |cost| + collision_cost) /
      (1 - gamma)`` below its largest value);
    - ``sigma(k, x, u, xp)``, where a function: real, broadcasting to ``x.shape``, finite, ``>= 0``;
    - ``free(k, x, xp)``, where given, on every node: boolean, or numbers 0 and 1 only, broadcasting
      to ``x.shape[:-1]``.

    Shapes are checked on the every-control layout ``[B, A, N]`` and on a per-state one ``[3, N]`` (a
    policy's evaluation). Complex results are refused before any cast (a cast drops the imaginary part).

    Cost: :func:`check_sizes` first, then one compiled program per 64 steps and ``T S A`` evaluations
    of each function (``T S`` for ``free``), ``chunk`` states at a time: about one matrix-free backup
    per step, in one chunk's memory per step (a 101^2 grid, 11 controls, 100 steps: 3 s on 2 CPU cores).

    Args:
        mdp: the MDP.
        dtype: the solve's working dtype (float64 needs JAX's x64 mode, else float32 is used).
        chunk: states evaluated at a time.

    Raises:
        TypeError: ``mdp`` is not a ``GridMDP``, ``dtype`` not a floating type, a function returned
            complex values or raised a TypeError (named, with ``k``).
        ValueError: a function returned a wrong shape, non-finite (or, for ``sigma``, negative; for
            ``free``, other than 0 or 1) values, naming it, ``k``, the count and the first node and
            control; a cost that overflows ``dtype`` once discounted; what :func:`check_sizes` refuses.
    """
    if not isinstance(mdp, GridMDP):
        raise TypeError(f"mdp must be a GridMDP, got {type(mdp).__name__}")
    dtype = _working_dtype(dtype)
    if not jnp.issubdtype(dtype, jnp.floating):
        raise TypeError(f"dtype must be a floating type, got {dtype}")
    check_sizes(mdp, dtype.itemsize, chunk=chunk)
    if not (math.isfinite(mdp.collision_cost) and mdp.collision_cost >= 0):  # GridMDP refuses it; kept cheap
        raise ValueError(f"collision_cost must be a finite number >= 0, got {mdp.collision_cost}")
    B = min(chunk, mdp.n_states)
    x_chunks = chunked_states(mdp, B, dtype)
    valid = jnp.asarray((np.arange(x_chunks.shape[0] * B) < mdp.n_states).reshape(-1, B))
    for k in range(mdp.steps):
        _probe(mdp, k, dtype)
    # a horizon's last cost joins the overflow bound (terminal_values refuses a bad one by name first)
    terminal = float(jnp.abs(terminal_values(mdp, dtype)).max()) if mdp.terminal is not None else 0.0
    for k, (found, (sizes, at)) in _reports(mdp, dtype, x_chunks, valid):
        for name in ("step", "sigma", "cost", "free"):
            if name in found:
                _refuse_bad(mdp, k, name, found[name], B)
        _refuse_overflow(mdp, k, dtype, sizes, at, B, terminal)
