"""The CEC's NLP, transcribed once: variables, constraints, cost, and the solver built on them.

The problem (``docs/problem.md``) over the error state, with the noise at its mean (zero)::

    min_u  sum_{t<N} gamma^t l(e_t, u_t) + gamma^N terminal(k_N, e_N)
    s.t.   e_{t+1} = e_t + d(k+t, e_t, u_t),  u_t in U,
           e_t + r_{k+t} outside every disc (radius + margin(t)), inside the map (t = 1..N),
           z_t(e_t) <= Phi^{-1}(delta)   (with settings.chance: the table's collision probability, cec.chance),

with ``d`` :func:`gpi_jax.problem.error_displacement` between the reference poses of the window,
which are parameters (so the NLP is built once and re-solved). Inside the NLP the heading error is
not wrapped along the horizon (every use of it is ``2 pi`` periodic), which keeps the dynamics
smooth for multiple shooting; the per-step reference heading difference is wrapped (a
parameter-only operation), so predicted errors equal :func:`gpi_jax.problem.error_step` modulo
``2 pi``.

Parameter vector ``p``: ``[e_0 (3), r_k .. r_{k+N} (3 (N + 1), pose by pose), k_N (1),
terminal parameters, chance parameters (7 per stage t = 1..N, with settings.chance)]``.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import casadi as ca
import numpy as np
from scipy.special import ndtri

from cec.buffer import BufferedCall
from cec.chance import TableChance
from cec.settings import CECSettings, nlpsol_options
from gpi_jax import problem as pb
from gpi_jax.problem import Problem

__all__ = ["NLP", "build_nlp", "check_cost_gradient", "error_step_function", "error_step_sx", "terminal_param_count"]


def error_step_sx(problem: Problem, e: Any, u: Any, r0: Any, r1: Any) -> Any:
    """``e + d(e, u; r0, r1)`` on casadi symbols (heading unwrapped): the NLP's dynamics."""
    d = pb.error_displacement(problem, e[2], u[0], u[1], (r0[0], r0[1], r0[2]), (r1[0], r1[1], r1[2]), ca)
    return ca.vertcat(e[0] + d[0], e[1] + d[1], e[2] + d[2])


def error_step_function(problem: Problem) -> ca.Function:
    """``casadi.Function`` ``(e[3], u[2], r0[3], r1[3]) -> e'[3]``: the NLP's dynamics."""
    e, u, r0, r1 = ca.SX.sym("e", 3), ca.SX.sym("u", 2), ca.SX.sym("r0", 3), ca.SX.sym("r1", 3)
    return ca.Function("error_step", [e, u, r0, r1], [error_step_sx(problem, e, u, r0, r1)],
                       ["e", "u", "r0", "r1"], ["e_next"])


def check_cost_gradient(problem: Problem) -> None:
    """Refuses a stage cost whose value or gradient is not finite where the NLP can step.

    A cost like ``sqrt(ex**2 + ey**2)`` has a NaN gradient at zero error, where a tracking NLP
    starts and ends; CasADi's solvers then never return. Checked on sample errors that put each
    component at 0 and off it, and at the control bounds.

    Raises:
        ValueError: naming the first sample where the value or gradient is not finite.
    """
    e, u = ca.SX.sym("e", 3), ca.SX.sym("u", 2)
    cost = pb.stage_cost(problem, e[0], e[1], e[2], u[0], u[1], ca)
    f = ca.Function("cost_check", [e, u], [cost, ca.gradient(cost, ca.vertcat(e, u))])
    (vlo, vhi), (wlo, whi) = problem.v_bounds, problem.w_bounds
    for ex in (0.0, 0.3, -1.0):
        for ey in (0.0, -0.2, 0.5):
            for eth in (0.0, 1.0, -2.0, math.pi):
                for uu in ((vlo, 0.0), (vhi, whi), (0.5 * (vlo + vhi), wlo)):
                    val, grad = (np.asarray(a, dtype=float) for a in f([ex, ey, eth], uu))
                    if not (np.all(np.isfinite(val)) and np.all(np.isfinite(grad))):
                        raise ValueError(
                            f"the stage cost of {problem.cost_name!r} has a non-finite value or gradient at error "
                            f"(ex, ey, eth) = ({ex}, {ey}, {eth}) and control {uu} (gradient {grad.tolist()}); the "
                            "CEC's NLP solver cannot step there and may never return. Smooth the cost, e.g. "
                            "xp.sqrt(ex**2 + ey**2 + eps**2) instead of xp.sqrt(ex**2 + ey**2)")


def terminal_param_count(terminal: Any) -> int:
    """Parameters a terminal cost takes per solve: ``terminal.n_params`` for a refitted one, else 0."""
    n = getattr(terminal, "n_params", 0) if terminal is not None else 0
    return int(n)


@dataclasses.dataclass(frozen=True)
class NLP:
    """The transcribed NLP and its solver.

    Variables are labelled ``(stage, kind, i)`` with kind ``"e"`` (state, multiple shooting),
    ``"u"`` (control) or ``"s"`` (slack of the soft margin); constraints ``(stage, kind, i)`` with
    kind ``"gap"``, ``"init"`` or ``"path"``.

    Attributes:
        call: the ``nlpsol`` function behind a :class:`cec.buffer.BufferedCall` (bounds written once).
        solver: the ``nlpsol`` function itself.
        cost_and_constraints: ``(x, p) -> (f, g)``.
        predict: ``(x, p) -> E [N + 1, 3]``, the predicted errors.
        lbx, ubx: ``[nx]`` variable bounds; lbg, ubg: ``[ng]`` constraint bounds.
        x_guess: ``[nx]`` the cold start (middle speed, no turn, zero states and slacks).
        x_labels, g_labels: the labels of the variables and constraints.
        u_index: ``[N, 2]`` positions of the controls in ``x``.
        e_index: ``[N + 1, 3]`` positions of the states (``None`` for single shooting).
        s_index: ``[N, n_obstacles (+ 1 with the chance constraint)]`` positions of the slacks (``None``
            without slacks).
        x_shift, g_shift: ``[nx]``, ``[ng]`` index maps of a one-stage shift (warm start).
        n_params: length of ``p``.
    """

    call: BufferedCall
    solver: ca.Function
    cost_and_constraints: ca.Function
    predict: ca.Function
    lbx: np.ndarray  # [nx]
    ubx: np.ndarray  # [nx]
    lbg: np.ndarray  # [ng]
    ubg: np.ndarray  # [ng]
    x_guess: np.ndarray  # [nx]
    x_labels: tuple[tuple[int, str, int], ...]
    g_labels: tuple[tuple[int, str, int], ...]
    u_index: np.ndarray  # [N, 2]
    e_index: np.ndarray | None  # [N + 1, 3]
    s_index: np.ndarray | None  # [N, n_obstacles]
    x_shift: np.ndarray  # [nx]
    g_shift: np.ndarray  # [ng]
    n_params: int

    @property
    def nx(self) -> int:
        return self.lbx.size

    @property
    def ng(self) -> int:
        return self.lbg.size


class _Builder:
    """Collects the NLP's variables, constraints and cost stage by stage."""

    def __init__(self, problem: Problem, settings: CECSettings, chance: Any = None) -> None:
        self.problem, self.settings, self.chance = problem, settings, chance  # chance [7 N] parameters or None
        self.xs, self.x_labels, self.lbx, self.ubx, self.x_guess = [], [], [], [], []
        self.gs, self.g_labels, self.lbg, self.ubg, self.equality = [], [], [], [], []
        (vlo, vhi), (wlo, whi) = problem.v_bounds, problem.w_bounds
        if problem.n_controls == 1:  # the first control is unused: pinned where the grid puts it
            vlo = vhi = problem.safe_control[0]
        self.u_bounds, self.u_guess = ([vlo, wlo], [vhi, whi]), [0.5 * (vlo + vhi), 0.0]

    def add_x(self, sym: Any, stage: int, kind: str, lo: list[float], hi: list[float], guess: list[float]) -> Any:
        self.x_labels += [(stage, kind, i) for i in range(sym.numel())]
        self.xs.append(sym)
        self.lbx += lo
        self.ubx += hi
        self.x_guess += guess
        return sym

    def add_g(self, exprs: list[Any], stage: int, kind: str, lo: list[float], hi: list[float], eq: bool) -> None:
        self.gs += list(exprs)
        self.g_labels += [(stage, kind, i) for i in range(len(exprs))]
        self.lbg += lo
        self.ubg += hi
        self.equality += [eq] * len(lo)

    def control(self, t: int) -> Any:
        return self.add_x(ca.SX.sym(f"u{t}", 2), t, "u", *self.u_bounds, self.u_guess)

    def slack(self, stage: int) -> tuple[Any, Any]:
        """Slack variables of one stage (``None`` without the soft margin) and their penalty."""
        st = self.settings
        if not st.soft:
            return None, 0
        m = st.margin(self.problem.sigma_bound, stage)
        hi = [_bound(ob, m) - _bound(ob, st.hard_margin) for ob in self.problem.obstacles]
        if self.chance is not None:
            hi.append(math.inf)  # the chance constraint's slack, in probit units
        n = len(hi)
        s = self.add_x(ca.SX.sym(f"s{stage}", n), stage, "s", [0.0] * n, hi, [0.0] * n)
        return s, st.soft_penalty * (ca.sum1(s) + 10.0 * ca.sumsqr(s))

    def path(self, e: Any, r: Any, stage: int, s: Any) -> None:
        """Obstacle and map constraints on one predicted state.

        Obstacles: ``g(p) (+ s) >= bound(m)`` with ``m = margin(stage)``: for a disc ``g = |p - c|^2``
        and ``bound = (radius + m)^2``; for any other shape ``g`` its smooth clearance
        (:meth:`gpi_jax.problem.obstacles.Polygon.casadi_clearance`, a map's distance-field interpolant)
        and ``bound = m``. With the soft margin the slack ``s in [0, bound(m) - bound(hard_margin)]``
        (penalised) lets the state enter the margin ring but never the shape grown by ``hard_margin``.
        Map bounds are hard, shrunk by ``hard_margin`` (by ``m`` without the soft margin).
        """
        st = self.settings
        m = st.margin(self.problem.sigma_bound, stage)
        px, py = e[0] + r[0], e[1] + r[1]
        g, lb, ub = [], [], []
        for i, ob in enumerate(self.problem.obstacles):
            d = _constraint(ob, px, py)
            g.append(d if s is None else d + s[i])
            lb.append(_bound(ob, m))
            ub.append(math.inf)
        if self.chance is not None:
            n = TableChance.n_per_stage
            z = TableChance.expr(e, self.chance[n * (stage - 1):n * stage])
            g.append(z if s is None else z - s[len(self.problem.obstacles)])
            lb.append(-math.inf)
            ub.append(float(ndtri(st.chance)))
        xmin, xmax, ymin, ymax = self.problem.map_bounds
        hm = st.hard_margin if st.soft else m
        self.add_g(g + [px, py], stage, "path", lb + [xmin + hm, ymin + hm], ub + [xmax - hm, ymax - hm], False)


def _constraint(ob: Any, px: Any, py: Any) -> Any:
    """Obstacle ``ob``'s constraint expression at ``(px, py)``: ``|p - c|^2`` for a disc, else its smooth clearance."""
    return (px - ob.cx) ** 2 + (py - ob.cy) ** 2 if ob.kind == "disc" else ob.casadi_clearance(px, py)


def _bound(ob: Any, m: float) -> float:
    """The lower bound of obstacle ``ob``'s constraint at clearance ``m``: ``(radius + m)^2`` or ``m``."""
    return (ob.radius + m) ** 2 if ob.kind == "disc" else m


def _single_shooting(b: _Builder, e0: Any, Rw: Any) -> tuple[Any, list[Any]]:
    """States eliminated: ``x = [u0, s1, u1, s2, ...]``. Returns the stage cost sum and ``e_0 .. e_N``."""
    cp, J, E = b.problem, 0, [e0]
    for t in range(b.settings.horizon):
        u = b.control(t)
        J += cp.gamma ** t * pb.stage_cost(cp, E[t][0], E[t][1], E[t][2], u[0], u[1], ca)
        E.append(error_step_sx(cp, E[t], u, Rw[:, t], Rw[:, t + 1]))
        s, pen = b.slack(t + 1)
        b.path(E[t + 1], Rw[:, t + 1], t + 1, s)
        J += pen
    return J, E


def _multiple_shooting(b: _Builder, e0: Any, Rw: Any) -> tuple[Any, list[Any]]:
    """Stage order for fatrop: ``x = [e0, u0, e1, u1, s1, ..., e_N, s_N]``,
    ``g = [gap0, init, gap1, path1, ..., gap_{N-1}, path_{N-1}, path_N]``."""
    cp, N, J = b.problem, b.settings.horizon, 0
    E, U, S = [], [], [None] * (N + 1)
    for t in range(N + 1):
        E.append(b.add_x(ca.SX.sym(f"e{t}", 3), t, "e", [-math.inf] * 3, [math.inf] * 3, [0.0] * 3))
        if t < N:
            U.append(b.control(t))
        if t > 0:
            S[t], pen = b.slack(t)
            J += pen
    for t in range(N):
        u = U[t]
        J += cp.gamma ** t * pb.stage_cost(cp, E[t][0], E[t][1], E[t][2], u[0], u[1], ca)
        gap = E[t + 1] - error_step_sx(cp, E[t], u, Rw[:, t], Rw[:, t + 1])
        b.add_g(ca.vertsplit(gap), t, "gap", [0.0] * 3, [0.0] * 3, True)
        if t == 0:
            b.add_g(ca.vertsplit(E[0] - e0), 0, "init", [0.0] * 3, [0.0] * 3, True)
        else:
            b.path(E[t], Rw[:, t], t, S[t])
    b.path(E[N], Rw[:, N], N, S[N])
    return J, E


def _terminal_expr(problem: Problem, terminal: Any, kN: Any, e: Any, tp: Any) -> Any:
    """The terminal cost at ``e_N``: the state cost, a refitted ``terminal.expr`` or ``terminal(kN, e)``."""
    if terminal is None:
        return pb.state_cost(problem, e[0], e[1], e[2], ca)
    if terminal_param_count(terminal):
        return terminal.expr(e, tp)
    out = terminal(kN, e)
    return out[0] if isinstance(out, (list, tuple)) else out


def _shift_index(labels: list[tuple[int, str, int]]) -> np.ndarray:
    """Index map new -> old for a one-stage shift: (s, kind, i) <- (s + 1, kind, i), else (s, ...)."""
    where = {lab: j for j, lab in enumerate(labels)}
    return np.array([where.get((s + 1, kind, i), j) for j, (s, kind, i) in enumerate(labels)], dtype=int)


def _positions(labels: list[tuple[int, str, int]], kind: str, shape: tuple[int, int]) -> np.ndarray:
    return np.array([j for j, (_, k, _) in enumerate(labels) if k == kind]).reshape(shape)


def build_nlp(problem: Problem, settings: CECSettings, terminal: Any = None, solver_options: dict | None = None) -> NLP:
    """Transcribes the CEC's NLP and builds its ``nlpsol`` (see the module docstring)."""
    check_cost_gradient(problem)
    N = settings.horizon
    n_tp = terminal_param_count(terminal)
    n_cp = TableChance.n_per_stage * N if settings.chance is not None else 0
    P = ca.SX.sym("p", 3 + 3 * (N + 1) + 1 + n_tp + n_cp)
    e0, Rw = P[0:3], ca.reshape(P[3:3 + 3 * (N + 1)], 3, N + 1)
    kN, TP = P[3 + 3 * (N + 1)], P[4 + 3 * (N + 1):4 + 3 * (N + 1) + n_tp]
    b = _Builder(problem, settings, P[P.numel() - n_cp:] if n_cp else None)
    J, E = (_multiple_shooting if settings.shooting == "multiple" else _single_shooting)(b, e0, Rw)
    J += problem.gamma ** N * _terminal_expr(problem, terminal, kN, E[N], TP)
    X, G = ca.vertcat(*b.xs), ca.vertcat(*b.gs)
    solver = ca.nlpsol("cec", settings.solver, {"x": X, "p": P, "f": J, "g": G},
                       nlpsol_options(settings, b.equality, solver_options or {}))
    call = BufferedCall(solver)
    bounds = {name: np.array(val, dtype=float) for name, val in
              (("lbx", b.lbx), ("ubx", b.ubx), ("lbg", b.lbg), ("ubg", b.ubg))}
    for name, val in bounds.items():
        call.inputs[name][:] = val  # constant: written once
    n_obs = len(problem.obstacles)
    return NLP(
        call=call, solver=solver, cost_and_constraints=ca.Function("nlp", [X, P], [J, G], ["x", "p"], ["f", "g"]),
        predict=ca.Function("predict", [X, P], [ca.horzcat(*E).T], ["x", "p"], ["E"]),
        x_guess=np.array(b.x_guess), x_labels=tuple(b.x_labels), g_labels=tuple(b.g_labels),
        u_index=_positions(b.x_labels, "u", (N, 2)),
        e_index=_positions(b.x_labels, "e", (N + 1, 3)) if settings.shooting == "multiple" else None,
        s_index=_positions(b.x_labels, "s", (N, n_obs + (n_cp > 0))) if settings.soft else None,
        x_shift=_shift_index(b.x_labels), g_shift=_shift_index(b.g_labels), n_params=int(P.numel()), **bounds,
    )
