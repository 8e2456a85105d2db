"""A probe: the CEC's back-off from the spread of a closed loop, not an open one (zoRO-like); not in the product.

The CEC's clearance at stage ``t`` is ``obstacle_margin + backoff * sigma_xy * sqrt(t)``: the spread of
the position after ``t`` noisy steps with no feedback. The CEC re-plans at every step, so the spread
it meets is a closed loop's. This probe takes, at every call, the linearisation of the motion along
the guess (the shifted plan), an LQR feedback on it (weights ``diag(1, 1, 0.3)`` on the error,
``r I`` on the control; none on a speed at its lower bound, which cannot go below it), and the
covariance that feedback leaves at each stage (``Sigma_1 = W``, ``Sigma_{t+1} = (A + B K) Sigma_t
(A + B K)' + W``); each disc's clearance at stage ``t`` is ``obstacle_margin + backoff * sqrt(n'
Sigma_t n)``, ``n`` the direction from the disc to the guessed position. With ``r`` huge there is no
feedback and the clearance is the CEC's own (the first row checks it). Mean C and collision steps::

    python benchmarks/feedback_backoff.py --seeds 50                        # tuning seeds 0-49
    python benchmarks/feedback_backoff.py --backoff 2.75 --r 1e9 0.05 --seeds 200 --first-seed 50
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np
from tune_cec import save_rows  # same directory: this file runs as a script

from cec import CECController, CECSettings

HERE = Path(__file__).resolve().parent


class FeedbackBackoffCEC(CECController):
    """The CEC with each stage's disc clearances set from a closed-loop covariance before every solve."""

    def __init__(self, problem, settings, *, backoff: float, r: float) -> None:
        super().__init__(problem, settings)
        self.b, self.Qw, self.Rw = backoff, np.diag([1.0, 1.0, 0.3]), r * np.eye(2)
        if any(ob.kind != "disc" for ob in problem.obstacles):
            raise SystemExit("the probe handles discs only")
        N, n_obs = self.horizon, len(problem.obstacles)
        self.g_at, self.s_at = np.zeros((N + 1, n_obs), int), np.zeros((N + 1, n_obs), int)
        for j, (t, kind, i) in enumerate(self.nlp.g_labels):
            if kind == "path" and i < n_obs:
                self.g_at[t, i] = j
        for j, (t, kind, i) in enumerate(self.nlp.x_labels):
            if kind == "s" and i < n_obs:
                self.s_at[t, i] = j
        self.W = np.diag(np.square(problem.sigma_bound))
        self.clearances: list[list[float]] = []  # per call, the first disc's clearance at each stage

    def _gains(self, U: np.ndarray, th: np.ndarray):
        dt, N = self.problem.dt, self.horizon
        A, B = np.tile(np.eye(3), (N, 1, 1)), np.zeros((N, 3, 2))
        for t in range(N):
            v, c, s = max(U[t, 0], 0.0), math.cos(th[t]), math.sin(th[t])
            A[t, 0, 2], A[t, 1, 2] = -dt * v * s, dt * v * c
            B[t, :, 0] = (dt * c, dt * s, 0.0) if v > 0.05 else 0.0
            B[t, 2, 1] = dt
        P, K = self.Qw.copy(), np.zeros((N, 2, 3))
        for t in range(N - 1, 0, -1):
            BtP = B[t].T @ P
            K[t] = -np.linalg.solve(self.Rw + BtP @ B[t], BtP @ A[t])
            P = self.Qw + A[t].T @ P @ (A[t] + B[t] @ K[t])
        return A, B, K

    def parameters(self, k, state):
        p = super().parameters(k, state)
        nlp, st = self.nlp, self.settings
        x = self._warm_x if self._warm_x is not None else self._initial_guess(p)
        E, U = x[nlp.e_index].copy(), x[nlp.u_index]
        E[0] = p[:3]
        Rw = self._window(k)
        pos, th = E[:, :2] + Rw[:2].T, E[:, 2] + Rw[2]
        A, B, K = self._gains(U, th)
        lbg, ubx = nlp.call.inputs["lbg"], nlp.call.inputs["ubx"]
        S, row = self.W.copy(), []
        for t in range(1, self.horizon + 1):
            for i, ob in enumerate(self.problem.obstacles):
                n = pos[t] - (ob.cx, ob.cy)
                n = n / max(float(np.linalg.norm(n)), 1e-9)
                m = st.obstacle_margin + self.b * math.sqrt(max(float(n @ S[:2, :2] @ n), 0.0))
                lbg[self.g_at[t, i]] = (ob.radius + m) ** 2
                ubx[self.s_at[t, i]] = (ob.radius + m) ** 2 - (ob.radius + st.hard_margin) ** 2
                row += [m] if i == 0 else []
            if t < self.horizon:
                F = A[t] + B[t] @ K[t]
                S = F @ S @ F.T + self.W
        self.clearances.append(row)
        return p


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--backoff", type=float, nargs="+", default=[2.5, 2.6, 2.75])
    ap.add_argument("--r", type=float, nargs="+", default=[1e9, 0.05], help="LQR control weight (1e9: none)")
    ap.add_argument("--seeds", type=int, default=50)
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=HERE / "out" / "feedback_backoff.json")
    args = ap.parse_args(argv)
    from gpi_jax import Problem
    from gpi_jax.control.simulate import run_seeds

    problem, rows = Problem(), []
    print(f"seeds {args.first_seed}-{args.first_seed + args.seeds - 1}")
    print(f"{'backoff':>7} {'r':>8} {'mean C':>8} {'coll steps':>10} {'runs':>5}  clearance at stages 1, 5, 10 [m]")
    for b in args.backoff:
        for r in args.r:
            ctrl = FeedbackBackoffCEC(problem, CECSettings(), backoff=b, r=r)
            t0 = time.perf_counter()
            m = run_seeds(problem, ctrl, range(args.first_seed, args.first_seed + args.seeds)).metrics
            clear = np.mean(ctrl.clearances, axis=0)
            rows.append(dict(backoff=b, r=r, seeds=args.seeds, first_seed=args.first_seed,
                             seeds_C_mean=float(np.mean(m["C"])), seeds_C_per_seed=[float(c) for c in m["C"]],
                             seeds_collision_steps=int(np.sum(m["collisions"])),
                             seeds_runs_with_collision=int(np.sum(m["collisions"] > 0)),
                             clearance_per_stage=[float(c) for c in clear], seconds=time.perf_counter() - t0))
            print(f"{b:7.2f} {r:8.3g} {rows[-1]['seeds_C_mean']:8.2f} {rows[-1]['seeds_collision_steps']:10d} "
                  f"{rows[-1]['seeds_runs_with_collision']:5d}  {clear[0]:.3f}, {clear[4]:.3f}, {clear[-1]:.3f}",
                  flush=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    save_rows(args.out, rows, "feedback_backoff.py", argv)
    return 0


if __name__ == "__main__":
    sys.exit(main())
