"""Solver settings: a frozen, hashable record of the one GPI loop's knobs, readable without JAX.

The command line builds its parser from these defaults, so this module imports neither JAX nor
the solver. Variants of the algorithm are values here: ``sweep`` is one of :data:`SWEEPS`, and
``improve`` / ``evaluate`` are the tracking backup's step functions (when ``None``, the improvement
step :func:`gpi_jax.dp.box.cheaper_step` picks for the grid, and :func:`gpi_jax.dp.bellman.evaluate_step`).
A field left ``None`` takes the default of the problem being solved (each backup brings its own:
:data:`TRACKING_DEFAULTS`, :data:`MDP_DEFAULTS`), so a user who sets only ``tol`` gets a solve
that is able to reach it.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

from gpi_jax.problem.inputs import integer, real_number

__all__ = ["KRYLOV", "MAX_ITER", "MDP_DEFAULTS", "RESIDUAL", "SPAN", "SWEEPS", "TRACKING_DEFAULTS", "Krylov",
           "SolverSettings", "StoppingRule", "discount_sum", "loop_count", "or_default", "step_name"]

#: Orders of the sweep over ``k``: ``"backward"`` (Gauss-Seidel, the default) or ``"synchronous"`` (Jacobi).
SWEEPS = ("backward", "synchronous")

#: The tracking problem's defaults: backward value iteration (its passes contract by ``gamma^T``).
TRACKING_DEFAULTS = {"max_iter": 50, "eval_sweeps": 0, "sweep": "backward"}
#: The most iterations (sweeps, Krylov steps, stages) a solve may be given: the compiled loop counts in int32.
MAX_ITER = 2**31 - 1


def loop_count(name: str, value, minimum: int, *, none_ok: bool = False) -> int | None:
    """``value`` as an int in ``[minimum, MAX_ITER]`` (:func:`~gpi_jax.problem.inputs.integer`, then the bound
    of a count the compiled loop keeps in int32)."""
    n = integer(name, value, minimum, none_ok=none_ok)
    if n is not None and n > MAX_ITER:
        raise ValueError(f"{name} must be at most {MAX_ITER} (the loop counts in int32), got {value!r}")
    return n


@dataclasses.dataclass(frozen=True)
class StoppingRule:
    """What the loop compares with ``tol``, and what it returns (:mod:`gpi_jax.dp.gpi` states both rules).

    With ``d = T V - V`` (backward: at the seam), ``lo = min d`` and ``hi = max d``:

    * :data:`RESIDUAL`: ``r = max(|lo|, |hi|)``; the value ``V`` is returned as it was measured and
      ``||V - V*|| <= r / (1 - c)``, ``c = gamma`` (synchronous) or ``gamma^T`` (backward);
    * :data:`SPAN` (McQueen-Porteus): ``r = (hi - lo) / 2``; the returned value is ``T V`` moved to the
      midpoint of the bounds, ``T V + gamma (lo + hi) / 2 / (1 - gamma)`` (backward: each step by its
      power of ``gamma``), and ``||V - V*|| <= gamma r / (1 - c)``. The span is never more than the
      residual, and on a chain that mixes it falls long before the residual does.

    Attributes:
        name: what tables and checkpoints record.
        midpoint: measure the span and correct to the midpoint.
    """

    name: str
    midpoint: bool

    def bound(self, r: float, *, gamma: float, contraction: float) -> float:
        """The bound on ``||V - V*||`` that ``r`` gives (before the dtype's rounding)."""
        return (gamma * r if self.midpoint else r) / (1.0 - contraction)


#: Stop on the sup-norm Bellman residual (the tracking problem's default).
RESIDUAL = StoppingRule("residual", midpoint=False)
#: Stop on the span of ``T V - V`` and return the midpoint of the McQueen-Porteus bounds (QuantEcon's rule).
SPAN = StoppingRule("span", midpoint=True)

@dataclasses.dataclass(frozen=True)
class Krylov:
    """Inexact policy iteration: each greedy policy's evaluation ``(I - gamma P_pi) V = c_pi`` solved by a
    Krylov method of ``jax.scipy.sparse.linalg``, matrix-free (the backup's ``T_pi`` as the operator), to
    a tolerance tied to the current measure ``r`` (Gargiani et al.'s inexact policy iteration).

    Attributes:
        solver: ``solver(A, b, x0, *, tol, atol, maxiter) -> (x, info)``, a module-level function (static
            and hashable): ``None`` for ``jax.scipy.sparse.linalg.bicgstab``; ``jax.scipy.sparse.linalg.gmres``
            also fits.
        forcing: the evaluation stops once its linear residual ``||c_pi - (I - gamma P_pi) V||_2`` is at
            most ``forcing r`` (the 2-norm bounds the sup norm: the evaluation is never looser than asked).
        max_iter: the solver's iterations per evaluation at most (GMRES: restarts).
    """

    solver: Callable | None = None
    forcing: float = 0.1
    max_iter: int = 1000

    def __post_init__(self) -> None:
        if self.solver is not None and not callable(self.solver):
            raise TypeError(f"solver must be a Krylov solver function or None, got {self.solver!r}")
        object.__setattr__(self, "forcing", real_number("forcing", self.forcing))  # hashable as the loop's key
        if not 0 < self.forcing < 1:
            raise ValueError(f"forcing must lie in (0, 1), got {self.forcing!r}")
        loop_count("max_iter", self.max_iter, 1)

    @property
    def name(self) -> str:
        return getattr(self.solver, "__name__", "krylov") if self.solver is not None else "bicgstab"


#: Inexact policy iteration with BiCGStab, forcing 0.1.
KRYLOV = Krylov()

#: A generic MDP's defaults: modified policy iteration with 20 evaluation sweeps per improvement, at
#: most 10,000 improvements, stopped on the span; backward passes when it is time-periodic,
#: synchronous when stationary.
MDP_DEFAULTS = {"max_iter": 10_000, "eval_sweeps": 20, "stopping": SPAN}


@dataclasses.dataclass(frozen=True)
class SolverSettings:
    """Frozen solver knobs (see :mod:`gpi_jax.dp.solver` for the stopping rule).

    Attributes:
        tol: stop when the stopping rule's measure is ``<= tol`` [cost units].
        max_iter: most improvement passes (honoured exactly); ``None``: the problem's default.
        eval_sweeps: evaluation sweeps between improvement passes (0: value iteration); ``None``: the
            problem's default.
        policy_iteration: evaluate each greedy policy to ``tol (1 - gamma)`` before the next
            improvement (Howard's policy iteration; ``eval_sweeps`` is then unused).
        sweep: one of :data:`SWEEPS`; ``None``: backward for a time-periodic problem (``T > 1``),
            synchronous for a stationary one.
        chunk: steps of a backward value-iteration pass between the checks that may end it early
            (:mod:`gpi_jax.dp.gpi`); a divisor of T is used.
        devices: devices the source headings of each improvement step are split over
            (:mod:`gpi_jax.dp.sharding`; the table is the same bit for bit); ``None`` uses all.
        heading_batch: source headings evaluated at once per device (``None``: 1 on a CPU, 8 on
            an accelerator, :func:`gpi_jax.dp.sharding.default_heading_batch`).
        improve: the improvement step ``improve(model, v_next, k, *, mesh, heading_batch) -> (value
            [X, Y, H], policy [X, Y, H] int32)``; ``None``: the one :func:`gpi_jax.dp.box.cheaper_step`
            picks for the grid (:func:`gpi_jax.dp.bellman.improve_step` from about 21^3 on).
            A module-level function, so that it is hashable and names itself in checkpoints.
        evaluate: the policy backup ``evaluate(model, v_next, k, policy, *, mesh, heading_batch) ->
            [X, Y, H]``; ``None``: :func:`gpi_jax.dp.bellman.evaluate_step`.
        stopping: a :class:`StoppingRule`, :data:`RESIDUAL` or :data:`SPAN`; ``None``: the problem's
            default (the residual for the tracking problem, the span for a user's MDP).
        krylov: a :class:`Krylov` (:data:`KRYLOV`): inexact policy iteration, each policy evaluated by
            a Krylov solver (``eval_sweeps`` and ``policy_iteration`` are then unused); ``None``: sweeps.
            For ``gamma`` near 1, where sweeps contract slowly.
    """

    tol: float = 1e-3
    max_iter: int | None = None
    eval_sweeps: int | None = None
    policy_iteration: bool = False
    sweep: str | None = None
    chunk: int = 10
    devices: int | None = 1
    heading_batch: int | None = None
    improve: Callable | None = None
    evaluate: Callable | None = None
    stopping: StoppingRule | None = None
    krylov: Krylov | None = None

    def __post_init__(self) -> None:
        tol = real_number("tol", self.tol)  # a bool or a string is no tolerance; a numpy float is one
        if not (math.isfinite(tol) and tol > 0):
            raise ValueError(f"tol must be a finite number > 0, got {self.tol!r}")
        object.__setattr__(self, "tol", tol)
        loop_count("max_iter", self.max_iter, 1, none_ok=True)
        integer("chunk", self.chunk, 1)
        loop_count("eval_sweeps", self.eval_sweeps, 0, none_ok=True)
        if not isinstance(self.policy_iteration, bool):
            raise TypeError(f"policy_iteration must be True or False, got {self.policy_iteration!r}")
        integer("devices", self.devices, 1, none_ok=True)
        integer("heading_batch", self.heading_batch, 1, none_ok=True)
        if self.sweep is not None and self.sweep not in SWEEPS:
            raise ValueError(f"sweep must be one of {SWEEPS} or None, got {self.sweep!r}")
        if self.stopping is not None and not isinstance(self.stopping, StoppingRule):
            raise TypeError(f"stopping must be RESIDUAL, SPAN or None, got {self.stopping!r}")
        if self.krylov is not None and not isinstance(self.krylov, Krylov):
            raise TypeError(f"krylov must be a Krylov (gpi_jax.KRYLOV) or None, got {self.krylov!r}")
        for name in ("improve", "evaluate"):
            fn = getattr(self, name)
            if fn is not None and not callable(fn):
                raise TypeError(f"{name} must be a step function or None, got {fn!r}")

    def resolved(self, defaults: dict, steps: int) -> SolverSettings:
        """These settings with every ``None`` filled from ``defaults`` (a backup's), the sweep by ``steps``."""
        fill = {name: defaults[name] for name in ("max_iter", "eval_sweeps", "sweep", "stopping")
                if getattr(self, name) is None and name in defaults}
        if self.sweep is None and "sweep" not in fill:
            fill["sweep"] = "backward" if steps > 1 else "synchronous"
        if self.stopping is None and "stopping" not in fill:
            fill["stopping"] = RESIDUAL
        return dataclasses.replace(self, **fill)

    @property
    def method(self) -> str:
        """``"value_iteration"``, ``"gpi(m=N)"``, ``"policy_iteration"`` or ``"inexact_pi(bicgstab)"``, as
        tables record it."""
        if self.krylov is not None:
            return f"inexact_pi({self.krylov.name})"
        if self.policy_iteration:
            return "policy_iteration"
        return "value_iteration" if not self.eval_sweeps else f"gpi(m={self.eval_sweeps})"

    def steps(self, model) -> tuple[Callable, Callable]:
        """``(improve, evaluate)`` for ``model``, the defaults filled in (imports the JAX operators)."""
        from gpi_jax.dp import bellman, box

        return self.improve or box.cheaper_step(model), self.evaluate or bellman.evaluate_step


def or_default(settings) -> SolverSettings:
    """``settings``, or ``SolverSettings()`` for ``None``; anything else (a dict, a string) is refused."""
    if settings is not None and not isinstance(settings, SolverSettings):
        raise TypeError(f"settings must be a SolverSettings or None, got {type(settings).__name__}")
    return settings or SolverSettings()


def discount_sum(gamma: float, horizon: int | None = None) -> float:
    """``sum_k gamma^k`` over ``horizon`` stages (``None``: infinitely many): the most a value multiplies a
    per-stage cost by, what overflow checks and rounding bounds scale with."""
    if horizon is None:
        return 1.0 / (1.0 - gamma)
    return float(horizon) if gamma == 1.0 else (1.0 - gamma**horizon) / (1.0 - gamma)


def step_name(fn: Callable) -> str:
    """``module.qualname`` of a step function: what checkpoints and tables record of it."""
    return f"{getattr(fn, '__module__', '?')}.{getattr(fn, '__qualname__', type(fn).__name__)}"
