"""The course loop, checked against an independent loop written here."""

import numpy as np
import pytest

from gpi_jax import Grid, Problem, SolverSettings, build_model, solve_model
from gpi_jax.control.policy import TablePolicy
from gpi_jax.control.simulate import course_noise, p_controller, run_course, run_seeds
from gpi_jax.io.tables import load_table, save_table


def independent_course(steps=240):
    """The course loop of docs/problem.md with its P controller, written from the spec alone."""
    def ref(k):
        k = k % 100
        a = 2 * np.pi / 50
        b = 3 * a
        t = k * 0.5
        return np.array([2 * np.sin(a * t + np.pi / 2), 2 * np.sin(b * t),
                         np.arctan2(2 * b * np.cos(b * t), 2 * a * np.cos(a * t + np.pi / 2))])

    def wrap(a):
        return (a + np.pi) % (2 * np.pi) - np.pi

    np.random.seed(10)
    x = np.array([1.5, 0.0, np.pi / 2])
    c = pa = 0.0
    coll = 0
    for k in range(steps):
        r = ref(k)
        v = np.clip(0.55 * np.linalg.norm(x[:2] - r[:2]), 0, 1)
        w = np.clip(wrap(r[2] - x[2]), -1, 1)
        noise = np.concatenate([np.random.normal(0, 0.04, 2), np.random.normal(0, 0.004, 1)])
        x = x + 0.5 * np.array([v * np.cos(x[2]), v * np.sin(x[2]), w]) + noise
        r1 = ref(k + 1)
        c += np.linalg.norm(x[:2] - r1[:2]) + abs(wrap(x[2] - r1[2]))
        pa += np.linalg.norm(x[:2] - r[:2]) + abs(wrap(x[2] - r[2]))
        inside = np.hypot(x[0] + 2, x[1] + 2) < 0.5 or np.hypot(x[0] - 1, x[1] - 2) < 0.5
        coll += inside or abs(x[0]) > 3 or abs(x[1]) > 3
    return c, pa, coll


def test_course_loop_reproduces_the_p_controller_figures():
    c, pa, coll = independent_course()
    assert round(c, 1) == 277.2 and round(pa, 1) == 189.6 and coll == 7  # docs/problem.md's figures
    problem = Problem()
    run = run_course(problem, p_controller(problem))
    assert run.C == np.float64(c) or abs(run.C - c) < 1e-9
    assert abs(run.PA - pa) < 1e-9
    assert run.collisions == coll
    assert run.states.shape == (241, 3) and run.controls.shape == (240, 2)


def test_course_noise_is_the_legacy_global_stream():
    problem = Problem()
    np.random.seed(10)
    want = np.array([np.concatenate([np.random.normal(0, 0.04, 2), np.random.normal(0, 0.004, 1)])
                     for _ in range(240)])
    np.testing.assert_array_equal(course_noise(problem), want)


def test_noise_off_runs_the_deterministic_loop():
    problem = Problem()
    quiet = run_course(problem, p_controller(problem), noise=False, steps=20)
    x = np.array([1.5, 0.0, np.pi / 2])
    ctrl = p_controller(problem)
    for k in range(20):
        v, w = ctrl(k, x)
        v, w = np.clip(v, 0, 1), np.clip(w, -1, 1)
        x = x + 0.5 * np.array([v * np.cos(x[2]), v * np.sin(x[2]), w])
    np.testing.assert_allclose(quiet.states[-1], x, atol=1e-12)


class _Bad:
    def __init__(self, kind):
        self.kind = kind

    def __call__(self, k, state):
        if k == 5:
            if self.kind == "nan":
                return float("nan"), 0.0
            raise RuntimeError("solver exploded")
        return 0.5, 0.0


def test_a_failing_controller_ends_its_run_with_a_message():
    problem = Problem()
    for kind, words in (("nan", "non-finite"), ("raise", "RuntimeError")):
        run = run_course(problem, _Bad(kind))
        assert run.error is not None and words in run.error and "step 5" in run.error
        assert run.controls.shape == (5, 2) and run.states.shape == (6, 3)


def test_table_policy_lookup_returns_stored_control_on_nodes(tmp_path):
    problem = Problem(gamma=0.5)
    grid = Grid.for_problem(problem, nx=5, ny=5, nth=8, nv=3, nw=3, extent=(1.0, 1.0))
    res = solve_model(build_model(problem, grid), SolverSettings(), progress=False)
    table = load_table(save_table(tmp_path / "t.h5", problem, grid, res))
    _, xs, ys, ths = grid.axes()
    rng = np.random.default_rng(0)
    for mode in ("nearest", "lookup"):
        pol = TablePolicy(table, mode)
        for _ in range(20):
            k, i, j, l = rng.integers(100), rng.integers(5), rng.integers(5), rng.integers(8)
            from gpi_jax.problem import reference
            rx, ry, al = reference(problem, k)
            state = np.array([xs[i] + rx, ys[j] + ry, ths[l] + al + 2 * np.pi])  # unwrapped angle
            # float32 policy arithmetic: a node lands within ~1e-6 of itself in index units
            np.testing.assert_allclose(pol(k, state), table.policy[k, i, j, l], atol=1e-5)


@pytest.mark.parametrize("state", [[1e39, 0.0, 0.0], [3.3e38, 0.0, 0.0], [0.0, 0.0, 1e39], [-1e300, 1e300, 1e300]])
def test_every_mode_answers_finite_states_beyond_float32_range_with_a_finite_control(tmp_path, state):
    problem = Problem(gamma=0.5)
    grid = Grid.for_problem(problem, nx=5, ny=5, nth=8, nv=3, nw=3)
    table = load_table(save_table(tmp_path / "t.h5", problem, grid,
                                  solve_model(build_model(problem, grid), progress=False)))
    for mode in ("lookup", "nearest", "lookahead"):
        v, w = TablePolicy(table, mode)(3, np.array(state))
        assert np.isfinite(v) and np.isfinite(w), (mode, state)
    assert all(np.isfinite(TablePolicy(table)(2**63, np.array([1.5, 0.0, 1.0]))))


@pytest.mark.slow
def test_lookahead_agrees_with_the_solver_on_nodes(tmp_path):
    """On grid nodes the lookahead reproduces the solver's Q-values, so its choice is greedy (ties aside)."""
    import jax.numpy as jnp

    from gpi_jax.dp.bellman import q_values_step
    from gpi_jax.problem import reference

    problem = Problem(gamma=0.6)
    grid = Grid.for_problem(problem, nx=7, ny=7, nth=8, nv=3, nw=5, extent=(0.9, 0.9))
    model = build_model(problem, grid)
    res = solve_model(model, SolverSettings(tol=1e-5), progress=False)
    table = load_table(save_table(tmp_path / "t.h5", problem, grid, res))
    pol = TablePolicy(table, "lookahead")
    _, xs, ys, ths = grid.axes()
    rng = np.random.default_rng(1)
    for _ in range(15):
        k, i, j, l = rng.integers(100), rng.integers(7), rng.integers(7), rng.integers(8)
        q_solver = np.asarray(q_values_step(model, jnp.asarray(res.value[(k + 1) % 100]), k))[i, j, l].reshape(-1)
        rx, ry, al = reference(problem, k)
        state = jnp.asarray([xs[i] + rx, ys[j] + ry, ths[l] + al], jnp.float32)
        q_look = np.asarray(pol.q_values(jnp.int32(k), state))
        np.testing.assert_allclose(q_look, q_solver, rtol=2e-4, atol=2e-3)
        u = pol(k, np.asarray(state, float))
        a = int(np.argmin(np.linalg.norm(table.controls - np.array(u), axis=1)))
        assert q_solver[a] <= q_solver.min() + 1e-3


def test_lookahead_applies_the_edge_rule_as_the_solver_does(tmp_path):
    """Under "penalty", a successor beyond the extent next to an occupied edge node pays the collision once.

    A still reference at the origin and a disc over the box's right edge: the edge nodes there are
    occupied, and controls from them push mass beyond the extent.
    """
    import jax.numpy as jnp

    from gpi_jax.dp.bellman import q_values_step

    problem = Problem(gamma=0.6, track=[(0.0, 0.0, 0.0)] * 4, obstacles=((0.9, 0.0, 0.35),))
    grid = Grid.for_problem(problem, nx=7, ny=7, nth=8, nv=3, nw=5, extent=(0.9, 0.9), edge_rule="penalty")
    model = build_model(problem, grid)
    assert float(np.asarray(model.occupancy)[0, -1].max()) == 1.0  # occupied edge nodes
    res = solve_model(model, SolverSettings(tol=1e-5), progress=False)
    pol = TablePolicy(load_table(save_table(tmp_path / "t.h5", problem, grid, res)), "lookahead")
    _, xs, ys, ths = grid.axes()
    for j, l in ((3, 0), (2, 1), (4, 7), (3, 4)):
        q_solver = np.asarray(q_values_step(model, jnp.asarray(res.value[1]), 0))[-1, j, l].reshape(-1)
        state = jnp.asarray([xs[-1], ys[j], ths[l]], jnp.float32)
        np.testing.assert_allclose(np.asarray(pol.q_values(jnp.int32(0), state)), q_solver, rtol=2e-4, atol=2e-3)


def _heading_index(angle, nodes):
    """Fractional index of ``angle`` between the bracketing periodic heading nodes (any spacing), by search."""
    a = nodes[0] + (angle - nodes[0]) % (2 * np.pi)
    ext = list(nodes) + [nodes[0] + 2 * np.pi]
    m = max(i for i in range(len(nodes)) if ext[i] <= a)
    return m + (a - ext[m]) / (ext[m + 1] - ext[m])


@pytest.mark.slow
@pytest.mark.parametrize("edge_rule", ["clamp", "penalty"])
@pytest.mark.parametrize("concentration", [0.0, 0.6])
def test_lookahead_equals_brute_force_quadrature_off_nodes(tmp_path, edge_rule, concentration):
    """Q-values off the nodes against a sum over every quadrature point of an 8-corner interpolation."""
    import jax.numpy as jnp

    from gpi_jax import problem as pb
    from gpi_jax.dp.transitions import occupancy

    problem = Problem(gamma=0.6, sigma=(0.15, 0.1, 0.2))  # wide noise: kernels of 4-5 nodes, edges reached
    grid = Grid.for_problem(problem, nx=6, ny=5, nth=7, nv=2, nw=3, extent=(0.5, 0.4), edge_rule=edge_rule,
                            theta_concentration=concentration)
    res = solve_model(build_model(problem, grid), SolverSettings(tol=1e-4), progress=False)
    table = load_table(save_table(tmp_path / "t.h5", problem, grid, res))
    pol = TablePolicy(table, "lookahead")
    _, xs, ys, ths = grid.axes()
    hx, hy, _ = grid.spacing
    occ = occupancy(problem, grid)  # [T, X, Y]
    z, wq = np.polynomial.hermite_e.hermegauss(3)
    wq = wq / wq.sum()
    penalty = edge_rule == "penalty"
    rng = np.random.default_rng(4)
    for _ in range(6):
        k = int(rng.integers(100))
        e = np.array([rng.uniform(-0.6, 0.6), rng.uniform(-0.5, 0.5), rng.uniform(-np.pi, np.pi)])
        rx, ry, al = pb.reference(problem, k)
        q_ref = []
        for v, w in table.controls:
            total = 0.0
            for a, za in enumerate(z):
                for b, zb in enumerate(z):
                    for c, zc in enumerate(z):
                        noise = (za * problem.sigma[0], zb * problem.sigma[1], zc * problem.sigma[2])
                        nx_, ny_, nt_ = pb.error_step(problem, k, e[0], e[1], e[2], v, w, noise=noise)
                        fx, fy, ft = (nx_ - xs[0]) / hx, (ny_ - ys[0]) / hy, _heading_index(nt_, ths)
                        val = 0.0
                        for i in (int(np.floor(fx)), int(np.floor(fx)) + 1):
                            for j in (int(np.floor(fy)), int(np.floor(fy)) + 1):
                                for m in (int(np.floor(ft)), int(np.floor(ft)) + 1):
                                    wgt = (1 - abs(fx - i)) * (1 - abs(fy - j)) * (1 - abs(ft - m))
                                    # Beyond the extent: the edge node's value; under "penalty" a
                                    # collision (once), else the edge node's occupancy.
                                    out = not (0 <= i < grid.nx and 0 <= j < grid.ny)
                                    ic, jc = min(max(i, 0), grid.nx - 1), min(max(j, 0), grid.ny - 1)
                                    hit = 1.0 if (out and penalty) else occ[(k + 1) % 100, ic, jc]
                                    node = problem.gamma * table.value[(k + 1) % 100, ic, jc, m % grid.nth]
                                    val += wgt * (node + problem.collision_cost * hit)
                        total += wq[a] * wq[b] * wq[c] * val
            q_ref.append(pb.stage_cost(problem, e[0], e[1], e[2], v, w) + total)
        state = jnp.asarray([e[0] + rx, e[1] + ry, e[2] + al], jnp.float32)
        np.testing.assert_allclose(np.asarray(pol.q_values(jnp.int32(k), state)), q_ref, rtol=1e-4, atol=1e-2)


@pytest.mark.parametrize("mode", ["lookup", "lookahead"])
def test_policy_calls_reuse_the_warm_up_compilation(tmp_path, mode):
    problem = Problem(gamma=0.5)
    grid = Grid.for_problem(problem, nx=5, ny=5, nth=6, nv=2, nw=3, extent=(1.0, 1.0))
    res = solve_model(build_model(problem, grid), SolverSettings(), progress=False)
    pol = TablePolicy(load_table(save_table(tmp_path / "t.h5", problem, grid, res)), mode)
    assert pol._single._cache_size() == 1
    pol(3, np.array([1.5, 0.0, 1.57]))
    pol(4, [1.4, 0.1, 1.5])
    assert pol._single._cache_size() == 1  # no second trace inside the control loop


def test_seeds_run_vectorised_and_match_the_course_loop(tmp_path):
    problem = Problem(gamma=0.5)
    grid = Grid.for_problem(problem, nx=9, ny=9, nth=9, nv=3, nw=5, extent=(1.0, 1.0))
    res = solve_model(build_model(problem, grid), SolverSettings(), progress=False)
    pol = TablePolicy(load_table(save_table(tmp_path / "t.h5", problem, grid, res)), "lookup")
    seeds = run_seeds(problem, pol, [10, 3], steps=60)
    for idx, seed in enumerate((10, 3)):
        one = run_course(problem, pol, seed=seed, steps=60)
        np.testing.assert_allclose(seeds.states[idx], one.states, atol=2e-3)  # float32 loop vs float64 loop
        assert abs(seeds.metrics["C"][idx] - one.C) < 0.05
    slow = run_seeds(problem, p_controller(problem), [10], steps=240)
    assert round(float(slow.metrics["C"][0]), 1) == 277.2 and int(slow.metrics["collisions"][0]) == 7


def test_seed_runs_print_short_and_summarise_their_metrics():
    problem = Problem()
    runs = run_seeds(problem, p_controller(problem), [10, 11], steps=240)
    text = repr(runs)
    assert len(text) < 200 and "2 seeds, 240 steps" in text and ".metrics['C']" in text
    summary = runs.summary()
    assert summary["runs"] == 2 and summary["failed"] == 0
    assert summary["C"] == pytest.approx(float(np.mean(runs.metrics["C"])))
