"""Receding-horizon certainty-equivalent control (CEC) with CasADi.

At each call the controller re-solves the NLP of :mod:`cec.nlp` (built once, with the current
error and the numeric reference window ``r_k .. r_{k+N}`` as parameters), warm started from the
shifted previous solution (primal, and dual where the solver takes a dual start: ipopt and
sqpmethod; casadi's fatrop interface does not). How it transcribes and solves is set by a
:class:`cec.settings.CECSettings`; the physics comes from :mod:`gpi_jax.problem`.

When a solve fails, the controller retries from cold guesses, then follows the rest of its last
plan, then asks the user's fallback controller, then applies ``settings.default_control``; every
call is logged with what it did.
"""

from __future__ import annotations

import dataclasses
import math
import time
from typing import Any

import numpy as np

from cec.chance import chance_of
from cec.deadline import Deadline
from cec.nlp import NLP, build_nlp, terminal_param_count
from cec.settings import CECSettings
from gpi_jax import problem as pb
from gpi_jax.control.controller import Controller
from gpi_jax.problem import Problem

__all__ = ["CECController", "Plan"]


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
    errors: np.ndarray  # [N + 1, 3]
    states: np.ndarray  # [N + 1, 3]
    controls: np.ndarray  # [N, 2]
    references: np.ndarray  # [N + 1, 3]
    success: bool


# (status, success, iterations, cost, x [nx] or None, (lam_x, lam_g) or None)
_Solve = tuple[str, bool, int, float, "np.ndarray | None", "tuple[np.ndarray, np.ndarray] | None"]


class CECController:
    """Receding-horizon CEC; ``controller(k, state) -> (v, w)``.

    Args:
        problem: the shared problem (dynamics, bounds, obstacles, reference, costs).
        settings: how the NLP is transcribed and solved (default ``CECSettings()``).
        terminal: terminal cost ``terminal(k_N, e_N)`` (see :mod:`cec.terminal`), weighted by
            ``gamma^N``; ``None`` is the problem's state cost at ``e_N``. An object with
            ``n_params``, ``parameters(k_N, e_guess)`` and ``expr(e, params)``
            (:class:`cec.terminal.QuadraticTableTerminal`) is refitted at every solve.
        fallback: controller used when the solve fails and no previous plan is left.
        chance_table: with ``settings.chance``, the tracking table whose ``collision_probability`` bounds each
            predicted state (or a :class:`cec.chance.TableChance` of it); refused without one.
        guide: a :class:`cec.guide.TableGuide`: cold solves start from its table's rollout, and a plan its
            table's value scores worse than that rollout is re-solved from the rollout or replaced by the
            table's control (logged with fallback ``"table"``).
        solver_options: extra options merged into the nlpsol options (nested per plugin).
        **changes: :class:`cec.settings.CECSettings` fields, shorthand for ``settings.replace(...)``
            (``CECController(problem, horizon=8)``).

    Attributes:
        settings: the settings in force.
        nlp: the transcribed NLP and its solver (:class:`cec.nlp.NLP`).
        log: one dict per call: ``k, solve_s, iter, status, success, fallback`` (``None``,
            ``"plan"``, ``"user"``, ``"default"``, ``"table"`` or ``"bad state"``), ``cost``, ``restart``
            (whether the guide's check sent the call to a solve from the table's rollout), ``limit``
            (whether a solve of the call ran past the time limit; it is left running, see ``time_limit``).
        n_fallbacks: number of calls that did not apply a fresh successful solution.
        n_bad_states: calls with a non-finite state (answered with ``problem.safe_control``).
        last_plan: :class:`Plan` of the last call (computed on access).
    """

    def __init__(self, problem: Problem, settings: CECSettings | None = None, *, terminal: Any = None,
                 fallback: Controller | None = None, chance_table: Any = None, guide: Any = None,
                 solver_options: dict | None = None, **changes: Any) -> None:
        settings = settings if settings is not None else CECSettings()
        if not isinstance(settings, CECSettings):
            raise TypeError(f"settings must be a CECSettings, got {type(settings).__name__}")
        unknown = sorted(set(changes) - {f.name for f in dataclasses.fields(CECSettings)})
        if unknown:
            raise TypeError(f"CECController got unknown setting(s) {', '.join(unknown)}; "
                            f"CECSettings has {', '.join(f.name for f in dataclasses.fields(CECSettings))}")
        self.settings = settings.replace(**changes) if changes else settings
        self.problem, self.terminal, self.fallback, self.guide = problem, terminal, fallback, guide
        self.chance = chance_of(chance_table, self.settings.chance, problem)
        self._n_tp = terminal_param_count(terminal)
        self._deadline = Deadline() if self.settings.time_limit is not None else None
        self._solver_options = solver_options
        self._call_end = math.inf  # wall-clock time by which the current call must return
        self._past_limit = False  # whether a solve of the current call ran past it
        self.log: list[dict[str, Any]] = []
        self.n_fallbacks = 0
        self.n_bad_states = 0
        self._period = problem.ref_period
        self._ref_table = np.stack(pb.reference(problem, np.arange(self._period)), axis=0)  # [3, T]
        (vlo, vhi), (wlo, whi) = problem.v_bounds, problem.w_bounds
        vm = 0.5 * (vlo + vhi)
        self._turn_guesses = ((vm, 0.5 * whi), (vm, 0.5 * wlo), (vlo, whi), (vlo, wlo))  # cold retries
        self.nlp: NLP = build_nlp(problem, self.settings, terminal, solver_options)
        self.reset()

    @property
    def horizon(self) -> int:
        """``N``."""
        return self.settings.horizon

    @property
    def gamma(self) -> float:
        return self.problem.gamma

    def margin(self, stage: int) -> float:
        """Obstacle clearance at ``stage`` [m] (:meth:`cec.settings.CECSettings.margin`)."""
        return self.settings.margin(self.problem.sigma_bound, stage)

    # ------------------------------------------------------------------ state
    def reset(self) -> None:
        """Forgets the previous solution (the next solve starts cold); keeps the log."""
        self._warm_x = None
        self._warm_lam_x = None
        self._warm_lam_g = None
        self._plan_age = self.horizon  # stages since the last successful plan
        self._last = None
        self._prev_k: int | None = None
        self._table_plan = None  # the guide's rollout at this call: (errors [N + 1, 3], controls [N, 2])

    def _window(self, k: int) -> np.ndarray:
        """``[3, N + 1]`` reference poses ``r_k .. r_{k+N}`` (one period tabulated at build time)."""
        return self._ref_table[:, (k % self._period + np.arange(self.horizon + 1)) % self._period]

    def parameters(self, k: int, state: np.ndarray) -> np.ndarray:
        """The NLP parameter vector for course step ``k`` and world state ``state``."""
        Rw = self._window(k)
        # Scalar wraps with math (numpy's costs about 20 us on a scalar); the NLP needs no exact
        # [-pi, pi) here, as every use of the heading error is 2 pi periodic.
        e = np.array([state[0] - Rw[0, 0], state[1] - Rw[1, 0], pb.wrap_angle(float(state[2] - Rw[2, 0]), math)])
        if self._warm_x is not None and self.nlp.e_index is not None:
            # Keep the heading error continuous with the shifted plan (no 2 pi jump in the NLP).
            ref = float(self._warm_x[self.nlp.e_index[0, 2]])
            e[2] = ref + pb.wrap_angle(e[2] - ref, math)
        kN = (k % self._period + self.horizon) % self._period
        n_cp = self.chance.n_per_stage * self.horizon if self.chance is not None else 0
        p = np.concatenate([e, Rw.ravel(order="F"), [float(kN)], np.zeros(self._n_tp + n_cp)])
        warm = self._warm_x is not None
        if not warm and self.guide is not None:  # the cold start: the guide's rollout
            self._table_plan = self.guide.rollout(k, e)
        if not (self._n_tp or n_cp):
            return p
        E = self._guess_errors(p)  # [N + 1, 3]: the shifted plan, or the cold start
        if self._n_tp:  # around the plan's terminal error (the straight-ahead cold start's: the current one)
            guess = E[-1] if (warm or self.guide is not None) else e
            p[p.size - n_cp - self._n_tp:p.size - n_cp] = self.terminal.parameters(kN, guess)
        if n_cp:
            p[p.size - n_cp:] = self.chance.fit(k + np.arange(1, self.horizon + 1), E[1:]).ravel()
        return p

    def _guess_errors(self, p: np.ndarray) -> np.ndarray:
        """``[N + 1, 3]`` the errors the solve will start from (the shifted plan's, or the cold start's)."""
        x = self._warm_x if self._warm_x is not None else self._initial_guess(p)
        if self.nlp.e_index is not None:  # multiple shooting: the states are variables
            E = x[self.nlp.e_index].copy()
        else:
            E = np.array(self.nlp.predict(x, p)).reshape(self.horizon + 1, 3)
        E[0] = p[:3]
        return E

    def _initial_guess(self, p: np.ndarray, u: tuple[float, float] | None = None) -> np.ndarray:
        """The cold start: a constant control (``u``, default the middle of ``v``, no turn), rolled out."""
        x = self.nlp.x_guess.copy()
        if u is None and self._table_plan is not None:  # the guide's rollout of its table's policy
            E, U = self._table_plan
            x[self.nlp.u_index] = U
            if self.nlp.e_index is not None:
                x[self.nlp.e_index] = E
            return x
        if u is not None:
            x[self.nlp.u_index] = u
        if self.nlp.e_index is not None:  # roll the constant control guess out
            E = np.array(self.nlp.predict(x, p))
            x[self.nlp.e_index.ravel()] = E.ravel()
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
                             "fallback": "bad state", "cost": math.nan, "restart": False, "limit": False})
            return self.problem.safe_control
        if self.problem.far_off_map(state):  # no NLP for absurd magnitudes: its solver may not return
            self.n_fallbacks += 1
            self.reset()  # also drops the plan, so the fallback is the user's or the default
            u, fb = self._fall_back(k, state, None)
            self.log.append({"k": k, "solve_s": 0.0, "iter": 0, "status": "state far off the map", "success": False,
                             "fallback": fb, "cost": math.nan, "restart": False, "limit": False})
            return self._clipped(u)
        if self._prev_k is not None and k != self._prev_k + 1:
            self.reset()  # a new run (or a jump in k): the shifted plan belongs to another time
        self._prev_k = k
        self._table_plan = None
        p = self.parameters(k, state)
        t0 = time.perf_counter()
        self._call_end = t0 + self.settings.time_limit if self.settings.time_limit is not None else math.inf
        self._past_limit = False
        status, success, iters, cost, x, lam = self._solve_with_retries(p)
        restart = False
        if success and self.guide is not None:
            u, fb, restart = self._guided(k, x, p, lam)
        elif success:
            u, fb = self._accept(k, x, p, lam), None
        else:
            u, fb = self._fall_back(k, state, p)
        self.n_fallbacks += fb is not None
        self.log.append({"k": k, "solve_s": time.perf_counter() - t0, "iter": iters, "status": status,
                         "success": success, "fallback": fb, "cost": cost, "restart": restart,
                         "limit": self._past_limit})
        return self._clipped(u)

    def _clipped(self, u) -> tuple[float, float]:
        (vlo, vhi), (wlo, whi) = self.problem.v_bounds, self.problem.w_bounds
        return float(min(max(u[0], vlo), vhi)), float(min(max(u[1], wlo), whi))

    def _solve_with_retries(self, p: np.ndarray) -> _Solve:
        """The warm-started solve (or the cold one); on failure, cold retries until one succeeds.

        A noise kick can leave the shifted plan a poor start, and a start far off the reference can
        leave the straight-ahead guess in a poor basin: before falling back, retry from the cold
        guess (after a warm start) and from turning guesses.
        """
        warm = self.settings.warm_start and self._warm_x is not None
        x0 = self._warm_x if warm else self._initial_guess(p)
        if warm and self.nlp.e_index is not None:
            x0 = x0.copy()
            x0[self.nlp.e_index[0]] = p[:3]
        lam0 = (self._warm_lam_x, self._warm_lam_g) if warm and self.settings.dual_start else (None, None)
        out = self._solve(x0, p, *lam0)
        if out[1]:
            return out
        for guess in ([None] if warm else []) + list(self._turn_guesses):
            retry = self._solve(self._initial_guess(p, guess), p, None, None)
            if retry[1]:
                return (retry[0] + " (cold retry)",) + retry[1:]
        return out

    def _guided(self, k: int, x: np.ndarray, p: np.ndarray, lam: Any):
        """``(u, fallback, restart)`` of a successful solve under the guide's check (module :mod:`cec.guide`)."""
        nlp, guide = self.nlp, self.guide
        better = guide.check(k, np.array(nlp.predict(x, p)), x[nlp.u_index])
        if better is None:
            return self._accept(k, x, p, lam), None, False
        fresh = self._table_plan is None  # this solve did not start from the rollout: try it
        self._table_plan = better
        if fresh:
            out = self._solve(self._initial_guess(p), p, None, None)
            if out[1] and guide.check(k, np.array(nlp.predict(out[4], p)), out[4][nlp.u_index]) is None:
                return self._accept(k, out[4], p, out[5]), None, True
        x_tab = self._initial_guess(p)  # the table's rollout: the next solve starts in its basin
        self._last = (k, x_tab, p, False)
        self._warm_x, self._plan_age = x_tab[nlp.x_shift], 0
        if self.settings.dual_start:
            self._warm_lam_x = self._warm_lam_g = None
        return better[1][0], "table", fresh

    def _accept(self, k: int, x: np.ndarray, p: np.ndarray, lam: Any) -> np.ndarray:
        """Keeps a successful solution (shifted, for the next warm start); returns its first control."""
        nlp = self.nlp
        self._last = (k, x, p, True)
        self._warm_x = x[nlp.x_shift]
        if self.settings.dual_start:
            self._warm_lam_x, self._warm_lam_g = lam[0][nlp.x_shift], lam[1][nlp.g_shift]
        self._plan_age = 0
        return x[nlp.u_index[0]]

    def _fall_back(self, k: int, state: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, str]:
        """The control of a failed call: the last plan's next one, the user's fallback, or the default."""
        nlp = self.nlp
        if self._warm_x is not None and self._plan_age < self.horizon - 1:
            u = self._warm_x[nlp.u_index[0]]
            self._last = (k, self._warm_x, p, False)
            self._warm_x = self._warm_x[nlp.x_shift]
            if self.settings.dual_start:
                self._warm_lam_x, self._warm_lam_g = self._warm_lam_x[nlp.x_shift], self._warm_lam_g[nlp.g_shift]
            self._plan_age += 1
            return u, "plan"
        self._warm_x = None
        self._last = None
        if self.fallback is not None:
            try:
                u = np.asarray(self.fallback(k, np.asarray(state, dtype=float)), dtype=float).ravel()
                if u.size == 2 and np.all(np.isfinite(u)):
                    return u, "user"
            except Exception:  # noqa: BLE001 - a failing fallback must not end the loop
                pass
        return np.array(self.settings.default_control), "default"

    def _solve(self, x0: np.ndarray, p: np.ndarray, lam_x0: np.ndarray | None, lam_g0: np.ndarray | None):
        """:meth:`_solve_now`, within the call's time limit when there is one."""
        if self._deadline is None:
            return self._solve_now(x0, p, lam_x0, lam_g0)
        busy, call = self._deadline.busy, self.nlp.call  # bound here: a stray keeps its solver
        done, out = self._deadline.run(lambda: self._solve_now(x0, p, lam_x0, lam_g0, call),
                                       self._call_end - time.perf_counter())
        if done:
            return out
        stray = not busy and self._deadline.busy  # it ran, and still runs
        self._past_limit |= stray
        if stray and self._deadline.leave_stray():  # the stray keeps its solver: the next call gets a new one
            self.nlp = build_nlp(self.problem, self.settings, self.terminal, self._solver_options)
        why = "solver busy (an earlier solve ran past the time limit)" if busy else \
            f"time limit {self.settings.time_limit:g} s"
        return why, False, -1, math.nan, None, None

    def _solve_now(self, x0: np.ndarray, p: np.ndarray, lam_x0: np.ndarray | None, lam_g0: np.ndarray | None,
                   call: Any = None):
        """One NLP solve: ``(status, success, iterations, cost, x, (lam_x, lam_g) or None)``; never raises.

        ``None`` duals start from zero. The duals are returned (copied) only where the solver takes a
        dual start. ``call``: the solver (default ``nlp.call``).
        """
        status, success, iters, cost, x, lam = "", False, -1, math.nan, None, None
        call = call if call is not None else self.nlp.call
        try:
            out = call(x0=x0, p=p, lam_x0=lam_x0, lam_g0=lam_g0)
            try:
                st = call.stats()
            except Exception:  # noqa: BLE001 - sqpmethod can fail to report a null return status
                st = {"return_status": "unknown (stats unavailable)", "success": False}
            status = str(st.get("unified_return_status", "")) if self.settings.solver == "fatrop" else ""
            status = status or str(st.get("return_status", ""))
            success = bool(st.get("success", False))
            iters = int(st.get("iter_count", -1))
            x = out["x"].copy()
            cost = float(out["f"][0])
            if self.settings.dual_start:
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
        E = np.array(self.nlp.predict(x, p))
        Rw = p[3:3 + 3 * (self.horizon + 1)].reshape(self.horizon + 1, 3)
        E[:, 2] = pb.wrap_angle(E[:, 2])
        W = E + Rw
        W[:, 2] = pb.wrap_angle(W[:, 2])
        U = x[self.nlp.u_index]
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
