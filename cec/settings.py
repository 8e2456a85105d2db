"""The CEC's settings: one frozen, validated, hashable dataclass, and the solver options they imply."""

from __future__ import annotations

import dataclasses
import math
from typing import Any

from gpi_jax.problem.inputs import finite_number

__all__ = ["CECSettings", "SOLVERS", "TIME_LIMIT", "nlpsol_options"]

#: The default wall-clock limit of one CEC call [s]: far above a normal solve (milliseconds), far
#: below a stuck one.
TIME_LIMIT = 0.25

SOLVERS = ("ipopt", "fatrop", "sqpmethod")

#: Iteration limits per solver where ``max_iter`` is ``None``.
_MAX_ITER = {"ipopt": 100, "fatrop": 100, "sqpmethod": 30}


@dataclasses.dataclass(frozen=True)
class CECSettings:
    """How the CEC transcribes and solves its NLP (the problem itself is a :class:`gpi_jax.Problem`).

    Attributes:
        horizon: ``N`` stages.
        solver: ``"fatrop"`` (default, fastest), ``"ipopt"`` or ``"sqpmethod"`` (with ``qrqp``,
            exact Hessian convexified by eigenvalue clipping).
        shooting: ``"multiple"`` (default: fatrop needs the stage structure, qrqp cycles on the dense
            single-shooting QPs, and ipopt is faster on the sparse form too) or ``"single"`` (states
            eliminated).
        obstacle_margin: clearance added to obstacle radii in the NLP at stage 0 [m]; at stage ``t``
            it is :meth:`margin` ``(t) = obstacle_margin + backoff * sigma_xy * sqrt(t)``. With
            ``soft_penalty`` set, the ring between ``radius + hard_margin`` and ``radius + margin(t)``
            is a soft constraint (slack penalised by ``soft_penalty * (s + 10 s^2)``, ``s`` in squared
            metres), so the NLP stays feasible when noise pushes the robot into the ring. (The GPI
            model's own clearance is :attr:`gpi_jax.Problem.safety_margin`.)
        hard_margin: hard clearance to obstacle radii and map borders [m].
        backoff: growth of the margin with the stage, in noise standard deviations (``sigma_xy``, the
            problem's position noise) times ``sqrt(t)``: the open-loop spread of the position after
            ``t`` noisy steps. It keeps plans that stop next to a disc (to turn in place) out of the
            noise's reach; 0 gives a constant margin. Defaults (0.05 m, 2.75) from
            ``benchmarks/tune_cec.py``.
        soft_penalty: slack penalty; ``None`` makes the whole ``obstacle_margin`` hard (map borders
            then shrink by it too), and the chance constraint hard.
        chance: ``delta``, the bound on each predicted state's collision probability read from a table
            (:mod:`cec.chance`; the controller then needs a table holding ``collision_probability``), or
            ``None`` (no chance constraint). Combined with the margin above, which may then be smaller;
            its slack (in probit units) is penalised like the margin's.
        warm_start: start each solve from the shifted previous solution (primal and, where the
            solver takes them, dual). ``False`` starts every solve from a fixed guess. A call whose
            ``k`` does not follow the previous call's (a new run) starts cold.
        max_iter: solver iteration limit (``None``: 100 for ipopt and fatrop, 30 for sqpmethod).
        default_control: control applied when everything else fails.
        time_limit: wall-clock limit per call [s] (the solve and its retries), default
            :data:`TIME_LIMIT`. A solve still running then is left to finish in the background with
            its solver (:mod:`cec.deadline`), the call falls back and the next call solves with a new
            solver; with :data:`cec.deadline.MAX_STRAYS` such solves still running, calls fall back at
            once until one has finished. ``None``: no limit (each solver's iteration cap bounds its
            iterations, but fatrop's restoration phase near a box on the track ran over a minute inside one).
    """

    horizon: int = 10
    solver: str = "fatrop"
    shooting: str = "multiple"
    obstacle_margin: float = 0.05
    hard_margin: float = 0.0
    backoff: float = 2.75
    soft_penalty: float | None = 1e3
    warm_start: bool = True
    max_iter: int | None = None
    default_control: tuple[float, float] = (0.0, 0.0)
    time_limit: float | None = TIME_LIMIT
    chance: float | None = None

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        if self.solver not in SOLVERS:
            raise ValueError(f"solver must be one of {SOLVERS}, got {self.solver!r}")
        for name in ("horizon", "max_iter"):
            val = getattr(self, name)
            if val is None and name == "max_iter":
                continue
            if isinstance(val, bool) or not isinstance(val, (int, float)) or int(val) != val or val < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {val!r}")
            set_(self, name, int(val))
        if self.shooting not in ("single", "multiple"):
            raise ValueError(f"shooting must be 'single' or 'multiple', got {self.shooting!r}")
        if self.solver == "fatrop" and self.shooting != "multiple":
            raise ValueError("fatrop needs shooting='multiple'")
        for name in ("obstacle_margin", "hard_margin", "backoff"):
            set_(self, name, finite_number(name, getattr(self, name), False))
        if self.hard_margin > self.obstacle_margin:
            raise ValueError(f"need 0 <= hard_margin <= obstacle_margin, got {self.hard_margin}, "
                             f"{self.obstacle_margin}")
        if self.soft_penalty is not None:
            set_(self, "soft_penalty", finite_number("soft_penalty", self.soft_penalty, False))
        if self.time_limit is not None:
            set_(self, "time_limit", finite_number("time_limit", self.time_limit, True))
        if self.chance is not None:
            c = finite_number("chance", self.chance, True)
            if c >= 1.0:
                raise ValueError(f"chance must be a probability in (0, 1), got {self.chance!r}")
            set_(self, "chance", c)
        u = tuple(finite_number("default_control", c, None) for c in self.default_control)
        if len(u) != 2:
            raise ValueError(f"default_control must be (v, w), got {self.default_control!r}")
        set_(self, "default_control", u)
        set_(self, "warm_start", bool(self.warm_start))

    def replace(self, **changes: Any) -> CECSettings:
        """A copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)

    @property
    def iterations(self) -> int:
        """The iteration limit in force (``max_iter`` or the solver's default)."""
        return self.max_iter if self.max_iter is not None else _MAX_ITER[self.solver]

    @property
    def soft(self) -> bool:
        """Whether the NLP has slack variables (a soft margin ring, or a soft chance constraint)."""
        return self.soft_penalty is not None and (self.hard_margin < self.obstacle_margin or self.backoff > 0
                                                  or self.chance is not None)

    @property
    def dual_start(self) -> bool:
        """Whether solves start from the shifted duals (casadi's fatrop interface takes no dual start)."""
        return self.warm_start and self.solver != "fatrop"

    def margin(self, sigma: tuple[float, float, float], stage: int) -> float:
        """Obstacle clearance at ``stage`` [m]: ``obstacle_margin + backoff * sigma_xy * sqrt(stage)``.

        ``sigma`` is the problem's noise; ``sigma_xy`` the RMS of its two position deviations [m].
        """
        sigma_xy = math.hypot(sigma[0], sigma[1]) / math.sqrt(2.0)
        return self.obstacle_margin + self.backoff * sigma_xy * math.sqrt(stage)


def nlpsol_options(settings: CECSettings, equality: list[bool], extra: dict) -> dict:
    """``casadi.nlpsol`` options of ``settings.solver``; ``extra`` is merged in (nested per plugin).

    Args:
        settings: the CEC's settings.
        equality: per constraint, whether it is an equality (fatrop's structure detection).
        extra: the user's options, e.g. ``{"ipopt": {"tol": 1e-8}}``.
    """
    name, mi, warm = settings.solver, settings.iterations, settings.warm_start
    if name == "ipopt":
        ip = {"print_level": 0, "sb": "yes", "max_iter": mi, "tol": 1e-6, "acceptable_tol": 1e-4,
              "acceptable_iter": 5, "hessian_approximation": "exact", "linear_solver": "mumps"}
        if warm:
            ip.update({"warm_start_init_point": "yes", "mu_init": 1e-3, "warm_start_bound_push": 1e-6,
                       "warm_start_slack_bound_push": 1e-6, "warm_start_mult_bound_push": 1e-6})
        ip.update(extra.get("ipopt", {}))
        opts = {"ipopt": ip, "print_time": False}
    elif name == "fatrop":
        # KKT tolerance 1e-4, not 1e-6: about one iteration fewer a call, and the closed loop's C
        # moves in its fourth digit only; the noise moves the robot 4 cm a step.
        fo = {"print_level": 0, "max_iter": mi, "tolerance": 1e-4, "tol_acceptable": 1e-3}
        if warm:
            fo.update({"mu_init": 1e-3, "bound_push": 1e-6})
        fo.update(extra.get("fatrop", {}))
        opts = {"fatrop": fo, "print_time": False, "structure_detection": "auto", "equality": equality,
                "expand": True}
    else:
        qp = extra.get("qpsol", "qrqp")
        qo = ({"print_iter": False, "print_header": False, "print_info": False, "error_on_fail": False,
               "max_iter": 50}
              if qp == "qrqp" else {"error_on_fail": False})
        qo.update(extra.get("qpsol_options", {}))
        opts = {"qpsol": qp, "qpsol_options": qo, "max_iter": mi, "print_header": False,
                "print_iteration": False, "print_status": False, "print_time": False,
                "tol_pr": 1e-6, "tol_du": 1e-6, "convexify_strategy": "eigen-clip",
                "error_on_fail": False}
    for key, val in extra.items():
        if key not in ("ipopt", "fatrop", "qpsol_options"):
            opts[key] = val
    return opts
