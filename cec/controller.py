"""Receding-horizon certainty-equivalent control (CEC) with CasADi.

At each call the controller solves the discounted finite-horizon deterministic
problem of ``shared/PROBLEM.md`` over the error state, with the noise at its
mean (zero)::

    min_u  sum_{t<N} gamma^t l(e_t, u_t) + gamma^N terminal(k_N, e_N)
    s.t.   e_{t+1} = g(k+t, e_t, u_t, 0),  u_t in U,
           e_t + r_{k+t} outside every disc (radius + margin(t)), inside the map (t = 1..N),

with ``margin(t) = safety_margin + backoff * sigma_xy * sqrt(t)`` a soft constraint
down to ``hard_margin`` (see :class:`CECController`).

The physics comes from :mod:`gpi_jax.problem` (``motion``, ``stage_cost``,
``state_cost``, ``wrap_angle``, ``reference``) evaluated on CasADi SX symbols;
the NLP is built once (``casadi.nlpsol``) and re-solved with parameters (the
current error and the numeric reference window ``r_k .. r_{k+N}``), warm
started from the shifted previous solution (primal, and dual where the solver takes a dual
start: ipopt and sqpmethod; casadi's fatrop interface does not).

Inside the NLP the heading error is not wrapped along the horizon (every use of
it, ``cos``/``sin`` in the dynamics and ``(1 - cos eth)^2`` in the cost, is
``2 pi`` periodic), which keeps the dynamics smooth for multiple shooting; the
per-step reference heading difference is wrapped (a parameter-only operation),
so predicted errors equal :func:`gpi_jax.problem.error_step` modulo ``2 pi``.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from typing import Any

import casadi as ca
import numpy as np

from cec.deadline import Deadline
from gpi_jax import problem as pb
from gpi_jax.problem import Problem

__all__ = ["CECController", "Plan", "SOLVERS", "error_step_function"]

SOLVERS = ("ipopt", "fatrop", "sqpmethod")

Controller = Callable[[int, np.ndarray], tuple[float, float]]


@dataclasses.dataclass(frozen=True)
class Plan:
    """The last solved (or fallback) plan.

    Attributes:
        k: course step the plan was made at (reference index of ``errors[0]``).
        errors: ``[N + 1, 3]`` predicted error states ``e_0 .. e_N`` (angle wrapped).
        states: ``[N + 1, 3]`` predicted world states ``e_t + r_{k+t}`` (angle wrapped).
        controls: ``[N, 2]``.
        references: ``[N + 1, 3]`` reference window ``r_k .. r_{k+N}``.
        success: whether the solver reported success for this plan.
    """

    k: int
    errors: np.ndarray
    states: np.ndarray
    controls: np.ndarray
    references: np.ndarray
    success: bool


def _error_step_sx(problem: Problem, e: Any, u: Any, r0: Any, r1: Any) -> Any:
    """``error_step`` with the reference poses as (symbolic) inputs, built on ``pb.motion``.

    The angle is left unwrapped (the reference heading difference is wrapped instead), so the
    result equals :func:`gpi_jax.problem.error_step` modulo ``2 pi`` in the last component.
    """
    px, py, th = pb.motion(problem, e[0], e[1], e[2] + r0[2], u[0], u[1], ca)
    return ca.vertcat(px + r0[0] - r1[0], py + r0[1] - r1[1],
                      (th - r0[2]) + pb.wrap_angle(r0[2] - r1[2], ca))


def error_step_function(problem: Problem) -> ca.Function:
    """``casadi.Function`` ``(e[3], u[2], r0[3], r1[3]) -> e'[3]``: the NLP's dynamics."""
    e, u, r0, r1 = ca.SX.sym("e", 3), ca.SX.sym("u", 2), ca.SX.sym("r0", 3), ca.SX.sym("r1", 3)
    return ca.Function("error_step", [e, u, r0, r1], [_error_step_sx(problem, e, u, r0, r1)],
                       ["e", "u", "r0", "r1"], ["e_next"])


class _BufferedCall:
    """Calls a ``casadi.Function`` through its ``FunctionBuffer``, on numpy arrays bound once.

    A plain call converts every input and output between numpy and ``DM`` (about 40 us for a small
    function, 0.27 ms a CEC solve); the buffer reads and writes the bound arrays in place.

    Attributes:
        inputs: input name -> float array of its nonzeros (column-major), kept between calls. The
            buffer holds these very arrays: write into them (``a[:] = ...``), never rebind them.
        outputs: output name -> float array, overwritten by each call (copy what must persist).
    """

    def __init__(self, f: ca.Function) -> None:
        self.function = f
        self.buffer, self._eval = f.buffer()
        self.inputs = {f.name_in(i): np.zeros(f.nnz_in(i)) for i in range(f.n_in())}
        self.outputs = {f.name_out(i): np.zeros(f.nnz_out(i)) for i in range(f.n_out())}
        for i, a in enumerate(self.inputs.values()):
            self.buffer.set_arg(i, memoryview(a))
        for i, a in enumerate(self.outputs.values()):
            self.buffer.set_res(i, memoryview(a))

    def __call__(self, **args: np.ndarray | None) -> dict[str, np.ndarray]:
        """Writes the named inputs (``None``: zeros; unnamed ones keep their values), evaluates."""
        for name, arg in args.items():
            if arg is None:
                self.inputs[name].fill(0.0)
            else:
                self.inputs[name][:] = arg
        self._eval()
        return self.outputs

    def stats(self) -> dict[str, Any]:
        """``Function.stats`` of the buffer's memory (the last call)."""
        return self.buffer.stats()

    # The buffer cannot be pickled: pickle the function and the inputs, and bind a new buffer on
    # load (deepcopy goes the same way; the copy's buffer has its own working memory).
    def __getstate__(self) -> dict[str, Any]:
        return {"function": self.function, "inputs": {k: v.copy() for k, v in self.inputs.items()}}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__init__(state["function"])
        for name, val in state["inputs"].items():
            self.inputs[name][:] = val


class CECController:
    """Receding-horizon CEC; ``controller(k, state) -> (v, w)``.

    Args:
        problem: the shared problem (dynamics, bounds, obstacles, reference).
        horizon: ``N``.
        solver: ``"fatrop"`` (default, fastest), ``"ipopt"`` or ``"sqpmethod"`` (with ``qrqp``,
            exact Hessian convexified by eigenvalue clipping).
        safety_margin: clearance added to obstacle radii in the NLP at stage 0 [m]; at stage ``t`` it
            is :meth:`margin` ``(t) = safety_margin + backoff * sigma_xy * sqrt(t)``. With
            ``soft_penalty`` set, the ring between ``radius + hard_margin`` and ``radius + margin(t)``
            is a soft constraint (slack penalised by ``soft_penalty * (s + 10 s^2)``, ``s`` in squared
            metres), so the NLP stays feasible when noise pushes the robot into the ring.
        hard_margin: hard clearance to obstacle radii and map borders [m].
        backoff: growth of the margin with the stage, in noise standard deviations (``sigma_xy``, the
            problem's position noise) times ``sqrt(t)``: the open-loop spread of the position after
            ``t`` noisy steps. It keeps plans that stop next to a disc (to turn in place) out of the
            noise's reach; 0 gives a constant margin. Defaults (0.05 m, 2.75) from
            ``benchmarks/tune_cec.py``.
        soft_penalty: slack penalty; ``None`` makes the whole ``safety_margin`` hard (map borders
            then shrink by ``safety_margin`` too).
        terminal: terminal cost ``terminal(k_N, e_N)`` (see :mod:`cec.terminal`), weighted by
            ``gamma^N``; ``None`` is the problem's state cost at ``e_N``.
            An object with ``n_params``, ``parameters(k_N, e_guess)`` and ``expr(e, params)``
            (:class:`cec.terminal.QuadraticTableTerminal`) is refitted at every solve.
        fallback: controller used when the solve fails and no previous plan is left.
        warm_start: start each solve from the shifted previous solution (primal and, where the
            solver takes them, dual). ``False`` starts every solve from a fixed guess. A call whose
            ``k`` does not follow the previous call's (a new run) starts cold, as after :meth:`reset`.
        shooting: ``"single"`` (states eliminated) or ``"multiple"`` (``None``, the default: fatrop
            needs the stage structure, qrqp cycles on the dense single-shooting QPs, and ipopt is
            faster on the sparse form too).
        max_iter: solver iteration limit.
        solver_options: extra options merged into the nlpsol options (nested per plugin).
        default_control: control applied when everything else fails.
        time_limit: wall-clock limit per call [s] (the solve and its retries). A solve still running
            then is left to finish in the background (:mod:`cec.deadline`) and the call falls back;
            later calls fall back at once until it has finished. ``None``: no limit (each solver's
            iteration cap still bounds a solve).

    Attributes:
        log: one dict per call: ``k, solve_s, iter, status, success, fallback`` (``None``,
            ``"plan"``, ``"user"`` or ``"default"``), ``cost``.
        n_fallbacks: number of calls that did not apply a fresh successful solution.
        last_plan: :class:`Plan` of the last call (computed on access).
    """

    def __init__(self, problem: Problem, *, horizon: int = 10, solver: str = "fatrop",
                 safety_margin: float = 0.05, hard_margin: float = 0.0, soft_penalty: float | None = 1e3,
                 backoff: float = 2.75, terminal: Any = None,
                 fallback: Controller | None = None, warm_start: bool = True, shooting: str | None = None,
                 max_iter: int | None = None, solver_options: dict | None = None,
                 default_control: tuple[float, float] = (0.0, 0.0), time_limit: float | None = None) -> None:
        if solver not in SOLVERS:
            raise ValueError(f"solver must be one of {SOLVERS}, got {solver!r}")
        if int(horizon) != horizon or horizon < 1:
            raise ValueError(f"horizon must be an integer >= 1, got {horizon}")
        if shooting is None:
            shooting = "multiple"
        if shooting not in ("single", "multiple"):
            raise ValueError(f"shooting must be 'single' or 'multiple', got {shooting!r}")
        if solver == "fatrop" and shooting != "multiple":
            raise ValueError("fatrop needs shooting='multiple'")
        self.problem = problem
        self.horizon = int(horizon)
        self.solver_name = solver
        self.safety_margin = float(safety_margin)
        self.hard_margin = float(hard_margin)
        if not 0.0 <= self.hard_margin <= self.safety_margin:
            raise ValueError(f"need 0 <= hard_margin <= safety_margin, got {hard_margin}, {safety_margin}")
        self.soft_penalty = None if soft_penalty is None else float(soft_penalty)
        if not (math.isfinite(backoff) and backoff >= 0.0):
            raise ValueError(f"backoff must be a finite number >= 0, got {backoff!r}")
        self.backoff = float(backoff)
        self.soft = self.soft_penalty is not None and (self.hard_margin < self.safety_margin or self.backoff > 0)
        self.warm_start = bool(warm_start)
        self.shooting = shooting
        self.fallback = fallback
        self.default_control = (float(default_control[0]), float(default_control[1]))
        self.max_iter = int(max_iter) if max_iter is not None else {"ipopt": 100, "fatrop": 100,
                                                                   "sqpmethod": 30}[solver]
        self.terminal = terminal
        if time_limit is not None and not (math.isfinite(time_limit) and time_limit > 0):
            raise ValueError(f"time_limit must be a finite number > 0 or None, got {time_limit!r}")
        self.time_limit = None if time_limit is None else float(time_limit)
        self._deadline = Deadline() if self.time_limit is not None else None
        self._call_end = math.inf  # wall-clock time by which the current call must return
        self.log: list[dict[str, Any]] = []
        self.n_fallbacks = 0
        self.n_bad_states = 0
        self._period = problem.ref_period
        self._ref_table = np.stack(pb.reference(problem, np.arange(self._period)), axis=0)  # [3, T]
        (vlo, vhi), (wlo, whi) = problem.v_bounds, problem.w_bounds
        vm = 0.5 * (vlo + vhi)
        self._turn_guesses = ((vm, 0.5 * whi), (vm, 0.5 * wlo), (vlo, whi), (vlo, wlo))  # cold retries
        self._build(solver_options or {})
        self.reset()

    # ------------------------------------------------------------------ build
    @property
    def gamma(self) -> float:
        return self.problem.gamma

    def _terminal_expr(self, kN: Any, e: Any, tp: Any) -> Any:
        if self.terminal is None:
            return pb.state_cost(self.problem, e[0], e[1], e[2], ca)
        if self._n_tp:
            return self.terminal.expr(e, tp)
        out = self.terminal(kN, e)
        if isinstance(out, (list, tuple)):
            out = out[0]
        return out

    def margin(self, stage: int) -> float:
        """Soft obstacle clearance at ``stage`` [m]: ``safety_margin + backoff * sigma_xy * sqrt(stage)``."""
        sxy = math.hypot(*self.problem.sigma[:2]) / math.sqrt(2.0)
        return self.safety_margin + self.backoff * sxy * math.sqrt(stage)

    def _path_constraints(self, e: Any, r: Any, stage: int, s: Any = None
                          ) -> tuple[list[Any], list[float], list[float]]:
        """Constraints on one predicted state: obstacles and map bounds.

        Obstacles: ``|p - c|^2 (+ s) >= (radius + m)^2`` with ``m = margin(stage)``; with the soft
        margin the slack ``s in [0, (radius + m)^2 - (radius + hard_margin)^2]`` (penalised) lets the
        state enter the margin ring but never the disc grown by ``hard_margin``. Map bounds are hard,
        shrunk by ``hard_margin``.
        """
        m = self.margin(stage)
        px, py = e[0] + r[0], e[1] + r[1]
        g, lb, ub = [], [], []
        for i, (cx, cy, rad) in enumerate(self.problem.obstacles):
            d2 = (px - cx) ** 2 + (py - cy) ** 2
            g.append(d2 if s is None else d2 + s[i])
            lb.append((rad + m) ** 2)
            ub.append(math.inf)
        xmin, xmax, ymin, ymax = self.problem.map_bounds
        hm = self.hard_margin if self.soft else m
        g += [px, py]
        lb += [xmin + hm, ymin + hm]
        ub += [xmax - hm, ymax - hm]
        return g, lb, ub

    def _slack(self, stage: int, add_x: Callable) -> tuple[Any, Any]:
        """Slack variables of one stage (``None`` without the soft margin) and their penalty."""
        if not self.soft:
            return None, 0
        n = len(self.problem.obstacles)
        s = ca.SX.sym(f"s{stage}", n)
        m = self.margin(stage)
        hi = [(rad + m) ** 2 - (rad + self.hard_margin) ** 2 for _, _, rad in self.problem.obstacles]
        add_x(s, stage, "s", [0.0] * n, hi, [0.0] * n)
        return s, self.soft_penalty * (ca.sum1(s) + 10.0 * ca.sumsqr(s))

    def _build(self, extra: dict) -> None:
        N, cp = self.horizon, self.problem
        gamma = cp.gamma
        self._n_tp = int(getattr(self.terminal, "n_params", 0))  # parametric terminal (refitted per solve)
        P = ca.SX.sym("p", 3 + 3 * (N + 1) + 1 + self._n_tp)  # e0, reference window (N+1 poses), k_N, terminal
        e0 = P[0:3]
        Rw = ca.reshape(P[3:3 + 3 * (N + 1)], 3, N + 1)
        kN = P[3 + 3 * (N + 1)]
        TP = P[4 + 3 * (N + 1):]
        xs, xlab, lbx, ubx, x_guess = [], [], [], [], []
        gs, glab, lbg, ubg, geq = [], [], [], [], []
        (vlo, vhi), (wlo, whi) = self.problem.v_bounds, self.problem.w_bounds
        u_guess = (0.5 * (vlo + vhi), 0.0)

        def add_x(sym, stage, kind, lo, hi, guess):
            for i in range(sym.numel()):
                xlab.append((stage, kind, i))
            xs.append(sym)
            lbx.extend(lo)
            ubx.extend(hi)
            x_guess.extend(guess)

        def add_g(expr, stage, kind, lo, hi, eq):
            for i, ex in enumerate(expr):
                gs.append(ex)
                glab.append((stage, kind, i))
            lbg.extend(lo)
            ubg.extend(hi)
            geq.extend([eq] * len(lo))

        J = 0
        E_pred = [e0]
        U_cols = []
        if self.shooting == "single":
            e = e0
            for t in range(N):
                u = ca.SX.sym(f"u{t}", 2)
                add_x(u, t, "u", [vlo, wlo], [vhi, whi], u_guess)
                U_cols.append(u)
                J += gamma ** t * pb.stage_cost(cp, e[0], e[1], e[2], u[0], u[1], ca)
                e = _error_step_sx(self.problem, e, u, Rw[:, t], Rw[:, t + 1])
                E_pred.append(e)
                s, pen = self._slack(t + 1, add_x)
                J += pen
                g, lo, hi = self._path_constraints(e, Rw[:, t + 1], t + 1, s)
                add_g(g, t + 1, "path", lo, hi, False)
            J += gamma ** N * self._terminal_expr(kN, e, TP)
        else:
            # Stage order for fatrop: x = [e0, u0, e1, u1, s1, ..., e_N, s_N],
            # g = [gap0, init, gap1, path1, ..., gap_{N-1}, path_{N-1}, path_N].
            E = [ca.SX.sym(f"e{t}", 3) for t in range(N + 1)]
            S = [None] * (N + 1)
            for t in range(N + 1):
                add_x(E[t], t, "e", [-math.inf] * 3, [math.inf] * 3, [0.0] * 3)
                if t < N:
                    u = ca.SX.sym(f"u{t}", 2)
                    add_x(u, t, "u", [vlo, wlo], [vhi, whi], u_guess)
                    U_cols.append(u)
                if t > 0:
                    S[t], pen = self._slack(t, add_x)
                    J += pen
            for t in range(N):
                u = U_cols[t]
                J += gamma ** t * pb.stage_cost(cp, E[t][0], E[t][1], E[t][2], u[0], u[1], ca)
                gap = E[t + 1] - _error_step_sx(self.problem, E[t], u, Rw[:, t], Rw[:, t + 1])
                add_g(ca.vertsplit(gap), t, "gap", [0.0] * 3, [0.0] * 3, True)
                if t == 0:
                    add_g(ca.vertsplit(E[0] - e0), 0, "init", [0.0] * 3, [0.0] * 3, True)
                else:
                    g, lo, hi = self._path_constraints(E[t], Rw[:, t], t, S[t])
                    add_g(g, t, "path", lo, hi, False)
            g, lo, hi = self._path_constraints(E[N], Rw[:, N], N, S[N])
            add_g(g, N, "path", lo, hi, False)
            J += gamma ** N * self._terminal_expr(kN, E[N], TP)
            E_pred = E

        X = ca.vertcat(*xs)
        G = ca.vertcat(*gs)
        self._nx, self._ng = X.numel(), G.numel()
        self._lbx, self._ubx = np.array(lbx), np.array(ubx)
        self._lbg, self._ubg = np.array(lbg), np.array(ubg)
        self._x_guess = np.array(x_guess)
        self._xlab, self._glab = xlab, glab
        self._x_shift = self._shift_index(xlab)
        self._g_shift = self._shift_index(glab)
        self._u_index = np.array([i for i, (_, kind, _) in enumerate(xlab) if kind == "u"]).reshape(N, 2)
        self._e_index = (np.array([i for i, (_, kind, _) in enumerate(xlab) if kind == "e"]).reshape(N + 1, 3)
                         if self.shooting == "multiple" else None)
        self._nlp_funcs = ca.Function("nlp", [X, P], [J, G], ["x", "p"], ["f", "g"])
        self._predict = ca.Function("predict", [X, P], [ca.horzcat(*E_pred).T], ["x", "p"], ["E"])
        self._s_index = (np.array([i for i, (_, kind, _) in enumerate(xlab) if kind == "s"]).reshape(N, -1)
                         if self.soft else None)
        opts = self._solver_options(geq, extra)
        self._solver = ca.nlpsol("cec", self.solver_name, {"x": X, "p": P, "f": J, "g": G}, opts)
        self._call = _BufferedCall(self._solver)  # every solve goes through it (stats: self._call.stats())
        for name, val in (("lbx", self._lbx), ("ubx", self._ubx), ("lbg", self._lbg), ("ubg", self._ubg)):
            self._call.inputs[name][:] = val  # constant: written once
        # casadi's fatrop interface takes no dual start (the same iterates with or without one).
        self._dual_start = self.warm_start and self.solver_name != "fatrop"

    @staticmethod
    def _shift_index(labels: list[tuple[int, str, int]]) -> np.ndarray:
        """Index map new -> old for a one-stage shift: (s, kind, i) <- (s + 1, kind, i), else (s, ...)."""
        where = {lab: j for j, lab in enumerate(labels)}
        out = np.empty(len(labels), dtype=int)
        for j, (s, kind, i) in enumerate(labels):
            out[j] = where.get((s + 1, kind, i), j)
        return out

    def _solver_options(self, geq: list[bool], extra: dict) -> dict:
        name, mi = self.solver_name, self.max_iter
        if name == "ipopt":
            ip = {"print_level": 0, "sb": "yes", "max_iter": mi, "tol": 1e-6, "acceptable_tol": 1e-4,
                  "acceptable_iter": 5, "hessian_approximation": "exact", "linear_solver": "mumps"}
            if self.warm_start:
                ip.update({"warm_start_init_point": "yes", "mu_init": 1e-3, "warm_start_bound_push": 1e-6,
                           "warm_start_slack_bound_push": 1e-6, "warm_start_mult_bound_push": 1e-6})
            ip.update(extra.get("ipopt", {}))
            opts = {"ipopt": ip, "print_time": False}
        elif name == "fatrop":
            # KKT tolerance 1e-4, not 1e-6: 1.3 fewer iterations a call (6.5 against 7.8) and course C
            # 47.5710 against 47.5705; the noise moves the robot 4 cm a step.
            fo = {"print_level": 0, "max_iter": mi, "tolerance": 1e-4, "tol_acceptable": 1e-3}
            if self.warm_start:
                fo.update({"mu_init": 1e-3, "bound_push": 1e-6})
            fo.update(extra.get("fatrop", {}))
            opts = {"fatrop": fo, "print_time": False, "structure_detection": "auto", "equality": geq,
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

    # ------------------------------------------------------------------ state
    def reset(self) -> None:
        """Forgets the previous solution (the next solve starts cold); keeps the log."""
        self._warm_x = None
        self._warm_lam_x = None
        self._warm_lam_g = None
        self._plan_age = self.horizon  # stages since the last successful plan
        self._last = None
        self._prev_k: int | None = None

    def _window(self, k: int) -> np.ndarray:
        """``[3, N + 1]`` reference poses ``r_k .. r_{k+N}`` (one period tabulated at build time)."""
        return self._ref_table[:, (k + np.arange(self.horizon + 1)) % self._period]

    def parameters(self, k: int, state: np.ndarray) -> np.ndarray:
        """The NLP parameter vector for course step ``k`` and world state ``state``."""
        Rw = self._window(k)
        # Scalar wraps with math (numpy's costs about 20 us on a scalar); the NLP needs no exact
        # [-pi, pi) here, as every use of the heading error is 2 pi periodic.
        e = np.array([state[0] - Rw[0, 0], state[1] - Rw[1, 0], pb.wrap_angle(float(state[2] - Rw[2, 0]), math)])
        if self._warm_x is not None and self._e_index is not None:
            # Keep the heading error continuous with the shifted plan (no 2 pi jump in the NLP).
            ref = float(self._warm_x[self._e_index[0, 2]])
            e[2] = ref + pb.wrap_angle(e[2] - ref, math)
        kN = (k + self.horizon) % self._period
        p = np.concatenate([e, Rw.ravel(order="F"), [float(kN)]])
        if self._n_tp:
            if self._warm_x is not None and self._e_index is not None:
                guess = self._warm_x[self._e_index[-1]]  # the shifted plan's terminal error
            else:
                guess = e
            p = np.concatenate([p, self.terminal.parameters(kN, guess)])
        return p

    def _initial_guess(self, p: np.ndarray, u: tuple[float, float] | None = None) -> np.ndarray:
        """The cold start: a constant control (``u``, default the middle of ``v``, no turn), rolled out."""
        x = self._x_guess.copy()
        if u is not None:
            x[self._u_index] = u
        if self._e_index is not None:  # roll the constant control guess out
            E = np.array(self._predict(x, p))
            x[self._e_index.ravel()] = E.ravel()
        return x

    # ------------------------------------------------------------------ call
    def __call__(self, k: int, state: np.ndarray) -> tuple[float, float]:
        """``(v, w)`` at course step ``k`` (any integer) and world ``state [3]``.

        A non-finite state gives ``problem.safe_control`` (logged with fallback ``"bad state"``,
        counted in ``n_bad_states``); a state of another shape raises ``ValueError``.
        """
        k = int(k)
        state, finite = pb.checked_state(state)
        if not finite:
            self.n_bad_states += 1
            self.reset()  # the shifted plan no longer describes where the robot is
            self.log.append({"k": k, "solve_s": 0.0, "iter": 0, "status": "non-finite state", "success": False,
                             "fallback": "bad state", "cost": math.nan})
            return self.problem.safe_control
        if self._prev_k is not None and k != self._prev_k + 1:
            self.reset()  # a new run (or a jump in k): the shifted plan belongs to another time
        self._prev_k = k
        p = self.parameters(k, np.asarray(state, dtype=float))
        warm = self.warm_start and self._warm_x is not None
        x0 = self._warm_x if warm else self._initial_guess(p)
        if warm and self._e_index is not None:
            x0 = x0.copy()
            x0[self._e_index[0]] = p[:3]
        lam0 = (self._warm_lam_x, self._warm_lam_g) if warm and self._dual_start else (None, None)
        t0 = time.perf_counter()
        self._call_end = t0 + self.time_limit if self.time_limit is not None else math.inf
        status, success, iters, cost, x, lam = self._solve(x0, p, *lam0)
        # A noise kick can leave the shifted plan a poor start, and a start far off the reference can
        # leave the straight-ahead guess in a poor basin: before falling back, retry from the cold
        # guess (after a warm start) and from turning guesses.
        retries = [] if success else ([None] if warm else []) + list(self._turn_guesses)
        for guess in retries:
            retry = self._solve(self._initial_guess(p, guess), p, None, None)
            if retry[1]:
                status, success, iters, cost, x, lam = retry
                status += " (cold retry)"
                break
        solve_s = time.perf_counter() - t0

        fb = None
        if success:
            u = x[self._u_index[0]]
            self._last = (k, x, p, True)
            self._warm_x = x[self._x_shift]
            if self._dual_start:
                self._warm_lam_x = lam[0][self._x_shift]
                self._warm_lam_g = lam[1][self._g_shift]
            self._plan_age = 0
        else:
            self.n_fallbacks += 1
            if self._warm_x is not None and self._plan_age < self.horizon - 1:
                fb = "plan"
                u = self._warm_x[self._u_index[0]]
                self._last = (k, self._warm_x, p, False)
                self._warm_x = self._warm_x[self._x_shift]
                if self._dual_start:
                    self._warm_lam_x = self._warm_lam_x[self._x_shift]
                    self._warm_lam_g = self._warm_lam_g[self._g_shift]
                self._plan_age += 1
            else:
                self._warm_x = None
                self._last = None
                u = None
                if self.fallback is not None:
                    try:
                        u = np.asarray(self.fallback(k, np.asarray(state, dtype=float)), dtype=float).ravel()
                        fb = "user"
                        if u.size != 2 or not np.all(np.isfinite(u)):
                            u = None
                    except Exception:  # noqa: BLE001
                        u = None
                if u is None:
                    fb = "default"
                    u = np.array(self.default_control)
        v = float(min(max(u[0], self.problem.v_bounds[0]), self.problem.v_bounds[1]))
        w = float(min(max(u[1], self.problem.w_bounds[0]), self.problem.w_bounds[1]))
        self.log.append({"k": k, "solve_s": solve_s, "iter": iters, "status": status, "success": success,
                         "fallback": fb, "cost": cost})
        return v, w

    def _solve(self, x0: np.ndarray, p: np.ndarray, lam_x0: np.ndarray | None, lam_g0: np.ndarray | None):
        """:meth:`_solve_now`, within the call's time limit when there is one."""
        if self._deadline is None:
            return self._solve_now(x0, p, lam_x0, lam_g0)
        busy = self._deadline.busy
        done, out = self._deadline.run(lambda: self._solve_now(x0, p, lam_x0, lam_g0),
                                       self._call_end - time.perf_counter())
        if done:
            return out
        why = "solver busy (an earlier solve ran past the time limit)" if busy else \
            f"time limit {self.time_limit:g} s"
        return why, False, -1, math.nan, None, None

    def _solve_now(self, x0: np.ndarray, p: np.ndarray, lam_x0: np.ndarray | None, lam_g0: np.ndarray | None):
        """One NLP solve: ``(status, success, iterations, cost, x, (lam_x, lam_g) or None)``; never raises.

        ``None`` duals start from zero. The duals are returned (copied) only where the solver takes a
        dual start.
        """
        status, success, iters, cost, x, lam = "", False, -1, math.nan, None, None
        try:
            out = self._call(x0=x0, p=p, lam_x0=lam_x0, lam_g0=lam_g0)
            try:
                st = self._call.stats()
            except Exception:  # noqa: BLE001 - sqpmethod can fail to report a null return status
                st = {"return_status": "unknown (stats unavailable)", "success": False}
            status = str(st.get("unified_return_status", "")) if self.solver_name == "fatrop" else ""
            status = status or str(st.get("return_status", ""))
            success = bool(st.get("success", False))
            iters = int(st.get("iter_count", -1))
            x = out["x"].copy()
            cost = float(out["f"][0])
            if self._dual_start:
                lam = (out["lam_x"].copy(), out["lam_g"].copy())
            if not np.all(np.isfinite(x)):
                success, status = False, status + " (non-finite)"
        except Exception as exc:  # noqa: BLE001 - the loop must never crash
            status, success = f"exception: {type(exc).__name__}: {exc}"[:200], False
        return status, success, iters, cost, x, lam

    # ------------------------------------------------------------------ inspection
    @property
    def last_fallback(self) -> bool:
        """Whether the last call applied a fallback instead of a fresh solution (read by the simulator)."""
        return bool(self.log) and self.log[-1]["fallback"] is not None

    @property
    def last_plan(self) -> Plan | None:
        """The plan behind the last returned control (``None`` after a default/user fallback)."""
        if self._last is None:
            return None
        k, x, p, ok = self._last
        E = np.array(self._predict(x, p))
        Rw = p[3:3 + 3 * (self.horizon + 1)].reshape(self.horizon + 1, 3)
        E[:, 2] = pb.wrap_angle(E[:, 2])
        W = E + Rw
        W[:, 2] = pb.wrap_angle(W[:, 2])
        U = x[self._u_index]
        return Plan(k=k, errors=E, states=W, controls=U, references=Rw, success=ok)

    def stats(self) -> dict[str, Any]:
        """Summary of the log: call count, fallbacks, solve-time percentiles [ms], iterations."""
        if not self.log:
            return {"calls": 0, "fallbacks": 0}
        t = np.array([r["solve_s"] for r in self.log]) * 1e3
        it = np.array([r["iter"] for r in self.log])
        return {"calls": len(self.log), "fallbacks": self.n_fallbacks,
                "solve_ms_median": float(np.median(t)), "solve_ms_p95": float(np.percentile(t, 95)),
                "solve_ms_p99": float(np.percentile(t, 99)), "solve_ms_max": float(t.max()),
                "iter_mean": float(it.mean()), "iter_max": int(it.max())}
