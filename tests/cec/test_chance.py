"""The chance-constrained CEC and the hybrid's table guide (cec.chance, cec.guide)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.special import ndtr, ndtri

import cec
from cec.chance import TableChance
from cec.guide import TableGuide
from gpi_jax import Grid, Problem, SolverSettings, build_model, solve_model
from gpi_jax import problem as pb
from gpi_jax.control.lookahead import TrackingLookahead
from gpi_jax.control.policy import TablePolicy
from gpi_jax.dp.collision import collision_probability
from gpi_jax.io.tables import load_table, save_table


@pytest.fixture(scope="module")
def world():
    problem = Problem(gamma=0.8)
    grid = Grid.for_problem(problem, nx=9, nth=9, nv=3, nw=5)
    return problem, grid


@pytest.fixture(scope="module")
def tables(world, tmp_path_factory):
    """``(with a collision probability within 4 steps, without)``."""
    problem, grid = world
    model = build_model(problem, grid)
    res = solve_model(model, SolverSettings(), progress=False)
    folder = tmp_path_factory.mktemp("chance")
    with_p = save_table(folder / "p.h5", problem, grid, res, collision_probability=collision_probability(
        model, res.policy_index, 4), extra_solver_attrs={"probability_horizon": 4})
    without = save_table(folder / "n.h5", problem, grid, res)
    return load_table(with_p, kind="tracking"), load_table(without, kind="tracking")


def test_a_chance_constraint_needs_a_table_with_the_probability_and_a_probability(world, tables):
    problem, _ = world
    with_p, without = tables
    with pytest.raises(ValueError, match="holds no collision probability.*--probability-horizon"):
        cec.CECController(problem, chance=0.01, chance_table=without)
    with pytest.raises(ValueError, match="needs a tracking table"):
        cec.CECController(problem, chance=0.01)
    with pytest.raises(ValueError, match="settings.chance is None"):
        cec.CECController(problem, chance_table=with_p)
    for bad in (0.0, 1.0, 1.5, float("nan")):
        with pytest.raises(ValueError, match="chance"):
            cec.CECSettings(chance=bad)
    with pytest.raises(ValueError, match="delta"):
        TableChance(with_p, 2.0)


def test_the_risk_is_the_tables_probability_far_from_walls_and_one_half_on_a_wall(world, tables):
    problem, _ = world
    chance = TableChance(tables[0], 0.01, problem=problem)
    C = np.full(3, 0.2)
    rx, ry, _ = pb.reference(problem, 0)
    ob = problem.obstacles[0]
    # an error that puts the robot 2 m from every wall, one on the disc's edge, one at its centre
    far = np.array([-rx, -ry, 0.0])  # the map's centre
    edge = np.array([ob.cx + ob.radius - rx, ob.cy - ry, 0.0])
    centre = np.array([ob.cx - rx, ob.cy - ry, 0.0])
    A = chance.risk(np.zeros(3, int), np.stack([far, edge, centre]), C)
    assert A[0] == pytest.approx(0.2, abs=1e-9)
    assert A[1] == pytest.approx(1 - 0.5 * 0.8, abs=1e-6)
    assert A[2] == pytest.approx(1.0, abs=1e-9)


def test_the_fit_recovers_an_affine_probit_field(world, tables):
    # A table whose probability is Phi(affine) at every node: the stencil fit must return that affine map.
    problem, _ = world
    table = tables[0]
    _, x, y, th = (np.asarray(a) for a in table.axes)
    g_true = np.array([0.8, -0.5, 0.3])
    z = -3.0 + g_true[0] * x[:, None, None] + g_true[1] * y[None, :, None] + g_true[2] * np.cos(th)[None, None, :]
    fake = type("T", (), dict(collision_probability=np.broadcast_to(ndtr(z), table.value.shape).copy(),
                              axes=table.axes, solver={"probability_horizon": 4}, kind="tracking", path="fake",
                              problem=problem.replace(obstacles=())))()
    chance = TableChance(fake, 0.05, box=(0.05, 0.05, 0.05))
    guess = np.array([[0.1, -0.2, 0.0]])
    out = chance.fit(np.array([3]), guess)[0]
    assert np.allclose(out[:3], guess[0])
    assert out[3] == pytest.approx(-3.0 + 0.8 * 0.1 + 0.5 * 0.2 + 0.3, abs=0.02)
    assert out[4:6] == pytest.approx(g_true[:2], abs=0.02)
    assert chance.bound == pytest.approx(ndtri(0.05))


def test_every_accepted_plan_keeps_its_risk_near_the_bound(world, tables):
    problem, _ = world
    delta = 0.02
    ctrl = cec.CECController(problem, chance=delta, obstacle_margin=0.0, backoff=0.0, chance_table=tables[0],
                             time_limit=None)
    free = cec.CECController(problem, obstacle_margin=0.0, backoff=0.0, time_limit=None)
    assert ctrl.nlp.n_params == free.nlp.n_params + 7 * ctrl.horizon
    rng = np.random.default_rng(0)
    x = np.array([1.5, 0.0, np.pi / 2])
    worst, n = 0.0, 0
    for k in range(30):
        u = ctrl(k, x)
        if ctrl.log[-1]["fallback"] is None:
            plan = ctrl.last_plan
            # the affine fit is refitted at every solve: the interpolated risk may exceed delta a little
            worst = max(worst, float(np.max(ctrl.chance.probability(k + np.arange(1, ctrl.horizon + 1),
                                                                    plan.errors[1:]))))
            n += 1
        x = np.array(pb.motion(problem, *x, *u)) + rng.normal(0, problem.sigma)
    assert n > 20 and worst < 5 * delta


def test_the_guides_rollout_is_the_table_policy_stepped_by_hand(world, tables):
    problem, _ = world
    table = tables[1]
    guide = TableGuide(table, problem, 5)
    policy = TablePolicy(table, "lookup", problem=problem)
    e0 = np.array([0.1, -0.15, 0.2])
    E, U = guide.rollout(7, e0)
    e = e0.copy()
    for t in range(5):
        r0, r1 = pb.reference(problem, 7 + t), pb.reference(problem, 8 + t)
        u = np.array(policy(7 + t, e + np.array(r0)))
        assert U[t] == pytest.approx(u, abs=1e-5)
        e = e + np.array(pb.error_displacement(problem, e[2], u[0], u[1], r0, r1))
        assert E[t + 1] == pytest.approx(e, abs=1e-4)


def test_q_of_any_controls_matches_the_q_values_of_the_table_controls(world, tables):
    problem, _ = world
    table = tables[1]
    look = TrackingLookahead(table, problem)
    state = np.array([1.4, 0.1, 1.4], np.float32)
    q_all = np.asarray(look.q_values(np.int32(3), state))
    pick = np.array([0, 7, len(table.controls) - 1])
    q_some = np.asarray(look.q_controls(np.int32(3), state, np.asarray(table.controls[pick], np.float32)))
    assert q_some == pytest.approx(q_all[pick], rel=1e-6)


def test_the_guide_prefers_its_rollout_only_over_a_plan_its_value_scores_worse(world, tables):
    problem, _ = world
    table = tables[1]
    guide = TableGuide(table, problem, 5, tolerance=0.0)
    e0 = np.array([0.1, -0.15, 0.2])
    E, U = guide.rollout(3, e0)
    assert guide.check(3, E, U) is None  # the rollout is never worse than itself
    # a plan that stands still (v = 0) while the reference runs away scores worse than the table's
    stand = np.zeros_like(U)
    Es = [e0]
    for t in range(5):
        r0, r1 = pb.reference(problem, 3 + t), pb.reference(problem, 4 + t)
        Es.append(Es[-1] + np.array(pb.error_displacement(problem, Es[-1][2], 0.0, 0.0, r0, r1)))
    better = guide.check(3, np.array(Es), stand)
    assert better is not None and better[1][0] == pytest.approx(U[0])
    # the score is the plan's discounted stage costs plus gamma^N V at its end, written out here
    from gpi_jax.dp.interp import multilinear

    g = problem.gamma
    J = sum(g ** t * pb.stage_cost(problem, *np.array(Es)[t], *stand[t]) for t in range(5))
    J += g ** 5 * multilinear(np.asarray(table.value[8]), [np.asarray(a) for a in table.axes[1:]], (False, False, True),
                              np.array(Es)[-1][None], periods=(None, None, 2 * np.pi))[0]
    j_plan, *_ = guide._check(np.int32(3), np.float32(e0), np.float32(np.array(Es)), np.float32(stand))  # noqa: SLF001
    assert float(j_plan) == pytest.approx(J, rel=1e-4)
    assert TableGuide(table, problem, 5, tolerance=1e9).check(3, np.array(Es), stand) is None


def test_the_hybrid_with_a_probability_table_is_chance_constrained_and_guided(world, tables):
    problem, _ = world
    h = cec.hybrid_controller(tables[0], problem, time_limit=None, chance=0.003, backoff=0.0)
    assert h.settings.chance == 0.003 and h.chance is not None and h.guide is not None
    x = np.array([1.5, 0.0, np.pi / 2])
    for k in range(5):
        u = h(k, x)
        assert np.all(np.isfinite(u)) and "restart" in h.log[-1]
        x = np.array(pb.motion(problem, *x, *u))
    plain = cec.hybrid_controller(tables[1], problem, guide=False)
    assert plain.chance is None and plain.guide is None and plain.settings.backoff == cec.hybrid.HYBRID_BACKOFF
    with pytest.raises(ValueError, match="holds no collision probability"):
        cec.hybrid_controller(tables[1], problem, chance=0.01)


class _StubGuide:
    """A guide whose rollout is a fixed plan and whose check always (or never) prefers it."""

    def __init__(self, horizon: int, prefer: bool) -> None:
        self.horizon, self.prefer, self.calls = horizon, prefer, 0
        self.U = np.tile([0.3, -0.2], (horizon, 1))

    def rollout(self, k, e0):
        return np.tile(np.asarray(e0, float), (self.horizon + 1, 1)), self.U.copy()

    def check(self, k, errors, controls):
        self.calls += 1
        return self.rollout(k, errors[0]) if self.prefer else None


def test_the_controller_applies_the_guides_control_where_its_check_prefers_the_rollout(world):
    problem, _ = world
    x = np.array([1.5, 0.0, np.pi / 2])
    never = _StubGuide(10, prefer=False)
    free = cec.CECController(problem, guide=never, time_limit=None)
    u = free(0, x)
    assert free.log[-1]["fallback"] is None and not free.log[-1]["restart"] and never.calls == 1
    always = _StubGuide(10, prefer=True)
    ctrl = cec.CECController(problem, guide=always, time_limit=None)
    u = ctrl(0, x)
    # the cold solve started from the rollout already: no second solve, the table's control applied
    assert u == pytest.approx((0.3, -0.2)) and ctrl.log[-1]["fallback"] == "table" and ctrl.n_fallbacks == 1
    assert ctrl.last_plan.controls == pytest.approx(always.U)  # the next solve starts from the rollout
    u = ctrl(1, x)  # a warm solve: the check sends it to a solve from the rollout, which fails the check too
    assert ctrl.log[-1]["restart"] and ctrl.log[-1]["fallback"] == "table" and always.calls == 3


def test_the_risk_interpolant_is_the_multilinear_one_of_the_node_values(world, tables):
    from gpi_jax.dp.interp import multilinear

    problem, _ = world
    chance = TableChance(tables[0], 0.01, problem=problem)
    rng = np.random.default_rng(3)
    ks = rng.integers(-50, 50, 200)
    E = rng.uniform([-1.3, -1.3, -7.0], [1.3, 1.3, 7.0], (200, 3))  # past the box, and round the heading
    T = chance._z.shape[0]  # noqa: SLF001 - the node values the fits read
    axes = (np.arange(T, dtype=float), *(np.asarray(a, float) for a in tables[0].axes[1:]))
    pos = np.concatenate([(ks % T)[:, None].astype(float), E], 1)
    ref = multilinear(chance._z, axes, (True, False, False, True), pos, periods=(float(T), None, None, 2 * np.pi))  # noqa: SLF001
    assert chance.probability(ks, E) == pytest.approx(ndtr(ref), abs=1e-12)
