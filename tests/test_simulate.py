"""The course loop, checked against an independent loop written here."""

import numpy as np

from gpi_jax import Grid, Problem, SolverSettings, build_model, solve_model
from gpi_jax.policy import TablePolicy
from gpi_jax.simulate import p_controller, run_course
from gpi_jax.tables import load_table, save_table


def independent_course(steps=240):
    """The course loop of PROBLEM.md with its P controller, written from the spec alone."""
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
    assert round(c, 1) == 277.2 and round(pa, 1) == 189.6 and coll == 7  # PROBLEM.md's figures
    problem = Problem()
    run = run_course(problem, p_controller(problem))
    assert run.C == np.float64(c) or abs(run.C - c) < 1e-9
    assert abs(run.PA - pa) < 1e-9
    assert run.collisions == coll
    assert run.states.shape == (241, 3) and run.controls.shape == (240, 2)


def test_noise_off_keeps_the_same_stream():
    problem = Problem()
    quiet = run_course(problem, p_controller(problem), noise=False, steps=5)
    assert np.random.normal() == np.random.RandomState(10).normal(size=16)[15]  # 5 steps x 3 draws consumed
    assert quiet.C > 0


def test_table_policy_lookup_returns_stored_control_on_nodes(tmp_path):
    problem = Problem(gamma=0.5)
    grid = Grid.for_problem(problem, nx=5, ny=5, nth=8, nv=3, nw=3, extent=(1.0, 1.0))
    res = solve_model(build_model(problem, grid), SolverSettings(), progress=False)
    table = load_table(save_table(tmp_path / "t.h5", problem, grid, res))
    _, xs, ys, ths = grid.axes()
    rng = np.random.default_rng(0)
    for mode in ("nearest", "interp"):
        pol = TablePolicy(table, mode)
        for _ in range(20):
            k, i, j, l = rng.integers(100), rng.integers(5), rng.integers(5), rng.integers(8)
            from gpi_jax.problem import reference
            rx, ry, al = reference(problem, k)
            state = np.array([xs[i] + rx, ys[j] + ry, ths[l] + al + 2 * np.pi])  # unwrapped angle
            np.testing.assert_allclose(pol(k, state), table.policy[k, i, j, l], atol=1e-6)
