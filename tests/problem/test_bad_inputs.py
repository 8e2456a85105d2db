"""Bad input gets a clear error naming it, and nothing half-done is left behind."""

from __future__ import annotations

import dataclasses
import math
import os
import re
import subprocess
import sys
import time
import warnings

import numpy as np
import pytest

from gpi_jax import Grid, Problem, SolverSettings, TableError, build_model, run_course, solve_model
from gpi_jax.control.policy import TablePolicy
from gpi_jax.control.simulate import p_controller
from gpi_jax.io.files import owner_tag
from gpi_jax.io.tables import load_table, save_table

NAN, INF = math.nan, math.inf


@pytest.mark.parametrize("kw, field", [
    (dict(obstacles=((NAN, -2.0, 0.5),)), "obstacles"),
    (dict(obstacles=((1.0, 2.0, INF),)), "obstacles"),
    (dict(obstacles=((1.0, 2.0),)), "obstacles"),
    (dict(ref_amplitude=(NAN, 2.0)), "ref_amplitude"),
    (dict(ref_ratio=NAN), "ref_ratio"),
    (dict(ref_phase=INF), "ref_phase"),
    (dict(v_bounds=(0.0, INF)), "v_bounds"),
    (dict(w_bounds=(-INF, 1.0)), "w_bounds"),
    (dict(map_bounds=(-3.0, NAN, -3.0, 3.0)), "map_bounds"),
    (dict(dt=1e6), "dt"),
    (dict(dt=NAN), "dt"),
    (dict(sigma=(1e300, 0.04, 0.004)), "sigma"),
    (dict(sigma=(100.0, 100.0, 100.0)), "sigma"),
    (dict(gamma=NAN), "gamma"),
    (dict(collision_cost=INF), "collision_cost"),
])
def test_problem_refuses_non_finite_or_absurd_values_naming_the_field(kw, field):
    with pytest.raises(ValueError, match=field):
        Problem(**kw)


@pytest.mark.parametrize("kw, field", [(dict(theta_concentration=NAN), "theta_concentration"),
                                       (dict(extent=(INF, 1.0)), "extent"),
                                       (dict(theta_nodes=(0.0, NAN, 1.0), nth=3), "theta_nodes")])
def test_grid_refuses_non_finite_values_naming_the_field(kw, field):
    with pytest.raises(ValueError, match=field):
        Grid(**kw)


def _cli(*args, cwd):
    return subprocess.run([sys.executable, "-m", "gpi_jax.solve", "--nx", "5", "--nth", "6", "--nv", "2", "--nw", "3",
                           "--no-progress", *args], capture_output=True, text=True, cwd=cwd, timeout=300)


@pytest.mark.parametrize("args, message", [
    (["--collision-cost", "1e39"], "overflow float32"),
    (["--cost", "quadratic", "--Q", "1e39"], "overflow float32"),
    (["--sigma", "1e300"], "sigma"),
    (["--out", "."], "is a directory"),
    (["--out", "afile/t.h5"], "is not a directory"),
])
def test_solve_cli_refuses_before_solving_and_writes_nothing(tmp_path, args, message):
    (tmp_path / "afile").write_text("not a folder")
    before = sorted(p.name for p in tmp_path.rglob("*"))
    out = _cli(*args, cwd=tmp_path)
    assert out.returncode == 2, out.stderr
    assert message in out.stderr and "Traceback" not in out.stderr and out.stderr.count("\n") == 1
    assert sorted(p.name for p in tmp_path.rglob("*")) == before


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    problem = Problem(ref_period=4)
    grid = Grid.for_problem(problem, nx=5, ny=5, nth=6, nv=3, nw=3, extent=0.6)
    res = solve_model(build_model(problem, grid), SolverSettings(), progress=False)
    path = save_table(tmp_path_factory.mktemp("t") / "t.h5", problem, grid, res)
    return problem, grid, res, path


def test_stale_temporaries_of_a_killed_write_are_removed_and_the_mode_follows_the_umask(small, tmp_path):
    problem, grid, res, _ = small
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    here = owner_tag().rsplit("-", 1)[0]  # this host and boot
    stale = tmp_path / f".t.h5.{here}-{dead.pid}.x1y2.tmp"
    stale.write_bytes(b"half a table")
    alive = tmp_path / f".t.h5.{owner_tag()}.z3.tmp"  # a write in progress in a live process is left alone
    alive.write_bytes(b"")
    # Another container or host on a shared folder: its PID means nothing here, so its live-looking
    # temporary is left alone, and only a week-old one is taken for a dead writer's.
    elsewhere = tmp_path / f".t.h5.otherhost-abcd1234-{dead.pid}.q.tmp"
    elsewhere.write_bytes(b"")
    old_elsewhere = tmp_path / f".t.h5.otherhost-abcd1234-{dead.pid}.r.tmp"
    old_elsewhere.write_bytes(b"")
    week = time.time() - 8 * 24 * 3600
    os.utime(old_elsewhere, (week, week))
    old = os.umask(0o027)
    try:
        path = save_table(tmp_path / "t.h5", problem, grid, res)
    finally:
        os.umask(old)
    assert not stale.exists() and alive.exists()
    assert elsewhere.exists() and not old_elsewhere.exists()
    assert (path.stat().st_mode & 0o777) == 0o640
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(["t.h5", alive.name, elsewhere.name])


def _controllers(small):
    import cec

    problem, _, _, path = small
    table = load_table(path)
    return {"p": p_controller(problem), "lookup": TablePolicy(table, "lookup"),
            "nearest": TablePolicy(table, "nearest"), "lookahead": TablePolicy(table, "lookahead"),
            "cec": cec.CECController(problem)}


@pytest.mark.parametrize("state", [[1.0, 2.0], [1.0, 2.0, 3.0, 4.0], [[1.0, 2.0, 3.0]], "abc"])
def test_every_controller_refuses_a_state_of_the_wrong_shape(small, state):
    for ctrl in _controllers(small).values():
        with pytest.raises(ValueError, match="state must be"):
            ctrl(0, state)


def test_every_controller_answers_non_finite_states_with_the_safe_control_and_any_integer_k(small):
    problem = small[0]
    for name, ctrl in _controllers(small).items():
        for state in ([NAN, 0.0, 0.0], [0.0, INF, 0.0], [1.5, 0.0, -INF]):
            assert ctrl(3, state) == problem.safe_control, name
        if hasattr(ctrl, "n_bad_states"):
            assert ctrl.n_bad_states == 3, name
        v, w = ctrl(2**40 + 1, [1.5, 0.0, math.pi / 2])  # k beyond int32 and int64-safe
        assert math.isfinite(v) and math.isfinite(w), name


def test_closed_loop_with_non_finite_states_completes_with_finite_controls_inside_U(small):
    # The state each controller sees is NaN at every 7th step: the loop runs to the end, every applied
    # control is finite and inside U, and each table policy and the CEC count those steps.
    problem = small[0]
    for name, ctrl in _controllers(small).items():
        def blind(k, x, ctrl=ctrl):
            return ctrl(k, np.full(3, np.nan) if k % 7 == 3 else x)

        if hasattr(ctrl, "table"):
            blind.table = ctrl.table
        run = run_course(problem, blind, steps=30)
        assert run.error is None and run.controls.shape == (30, 2), name
        assert np.all(np.isfinite(run.controls)), name
        assert np.all((run.controls[:, 0] >= problem.v_bounds[0]) & (run.controls[:, 0] <= problem.v_bounds[1]))
        assert np.all((run.controls[:, 1] >= problem.w_bounds[0]) & (run.controls[:, 1] <= problem.w_bounds[1]))
        if hasattr(ctrl, "n_bad_states"):
            assert ctrl.n_bad_states == 4, name  # steps 3, 10, 17, 24


def test_the_simulator_refuses_a_table_controller_of_another_problem(small):
    problem, _, _, path = small
    pol = TablePolicy(load_table(path), "lookup")
    with pytest.raises(TableError, match="gamma"):
        run_course(problem.replace(gamma=0.5), pol, steps=3)
    assert run_course(problem.replace(gamma=0.5), pol, steps=3, check=False).error is None


@pytest.mark.slow
@pytest.mark.parametrize("nx, nth", [(5, 6), (15, 21), (25, 41), (41, 81)])
def test_the_memory_estimate_is_an_upper_bound_of_the_measured_peak(tmp_path, nx, nth):
    out = subprocess.run([sys.executable, "-m", "gpi_jax.solve", "--nx", str(nx), "--nth", str(nth), "--no-progress",
                          "--out", str(tmp_path / "t.h5")], capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr
    line = next(ln for ln in out.stdout.splitlines() if ln.startswith("peak memory"))
    peak, estimate = (float(tok) for tok in re.findall(r"([0-9.]+) GiB", line))
    assert peak <= estimate, line


def test_the_cec_never_raises_on_finite_states_far_off_the_reference():
    import cec
    from gpi_jax import problem as pb

    problem = Problem()
    ctrl = cec.CECController(problem)
    rng = np.random.default_rng(3)
    for _ in range(12):
        k = int(rng.integers(10**12))  # any integer step
        rx, ry, _ = pb.reference(problem, k)
        d, a = rng.uniform(0.0, 2.5), rng.uniform(-np.pi, np.pi)
        state = np.array([rx + d * np.cos(a), ry + d * np.sin(a), rng.uniform(-20.0, 20.0)])  # unwrapped heading
        ctrl.reset()
        v, w = ctrl(k, state)
        assert problem.v_bounds[0] <= v <= problem.v_bounds[1] and problem.w_bounds[0] <= w <= problem.w_bounds[1]


# --------------------------------------------------------------------------- #
# The new-user report and the probe's inputs
# --------------------------------------------------------------------------- #

@pytest.mark.parametrize("kw, match", [
    (dict(obstacles=((0.0, 0.0, 1e308),)), "obstacle"),
    (dict(obstacles=((1e300, 0.0, 0.5),)), "obstacle"),
    (dict(w_bounds=(-1e8, 1e8)), "w_bounds"),
    (dict(ref_amplitude=(1e308, 2.0)), "ref_amplitude"),
    (dict(map_bounds=(-1e308, 1e308, -3.0, 3.0)), "map_bounds"),
    (dict(safety_margin=1e300), "safety_margin"),
])
def test_absurd_finite_magnitudes_are_refused(kw, match):
    with pytest.raises(ValueError, match=match):
        Problem(**kw)


def test_a_complex_user_cost_is_refused():
    with pytest.raises(ValueError, match="complex"):
        Problem(cost=lambda ex, ey, eth, xp: ex + 1j * ey)


def test_model_building_refuses_bad_widths_and_quadrature_orders():
    problem = Problem()
    grid = Grid.for_problem(problem, nx=5, nth=6, nv=3, nw=3)
    for kw, match in ((dict(max_width=0), "max_width"), (dict(quad_nodes=400), "quad_nodes"),
                      (dict(quad_nodes=0), "quad_nodes")):
        with pytest.raises(ValueError, match=match):
            build_model(problem, grid, **kw)


def test_save_table_refuses_policy_indices_out_of_range(small, tmp_path):
    problem, grid, res, _ = small
    bad = dataclasses.replace(res, policy_index=np.full(grid.shape, -1, np.int32))
    with pytest.raises(ValueError, match="policy holds indices outside"):
        save_table(tmp_path / "t.h5", problem, grid, bad)
    assert not (tmp_path / "t.h5").exists()


def test_grid_ny_defaults_to_nx_in_one_place():
    problem = Problem()
    assert Grid.for_problem(problem, nx=21, nth=21).shape == (100, 21, 21, 21)
    assert Grid(nx=7, ny=9).ny == 9 and Grid().ny == Grid().nx


def test_load_policy_defaults_to_lookup_and_lists_the_modes():
    import inspect

    from gpi_jax import load_policy
    from gpi_jax.control.controller import DEFAULT_POLICY_MODE, POLICY_MODES

    assert inspect.signature(load_policy).parameters["mode"].default == DEFAULT_POLICY_MODE == "lookup"
    assert all(mode in load_policy.__doc__ for mode in POLICY_MODES)


def _circle(n=40, radius=1.5, degrees=False):
    angle = 2 * np.pi * np.arange(n) / n
    heading = angle + np.pi / 2
    return np.stack([radius * np.cos(angle), radius * np.sin(angle), np.degrees(heading) if degrees else heading], -1)


def test_a_track_in_degrees_is_refused_and_one_in_radians_accepted():
    with pytest.raises(ValueError, match="look like degrees"):
        Problem(track=_circle(degrees=True))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        Problem(track=_circle(), obstacles=())  # unwrapped radians beyond 2 pi are fine


def test_a_track_too_fast_or_through_obstacles_is_warned_about_with_counts():
    with pytest.warns(UserWarning, match=r"faster than v_max = 1 m/s at 20 of 20 steps \(up to 1.2"):
        Problem(track=_circle(n=20, radius=2.0), obstacles=())
    # Poses k = 39, 0, 1 lie within 0.35 m of (1.5, 0): 2 * 1.5 * sin(pi k / 40) is 0, 0.235, 0.467.
    with pytest.warns(UserWarning, match="3 of the track's 40 poses lie inside an obstacle"):
        Problem(track=_circle(), obstacles=((1.5, 0.0, 0.35),))


def test_a_track_tighter_than_the_vehicle_turns_is_warned_about_with_counts():
    # A bicycle of wheelbase 0.4 m steering 0.5 rad turns at least 0.73 m round; the track's radius is 0.43 m.
    bike = dict(motion="bicycle", wheelbase=0.4, w_bounds=(-0.5, 0.5), obstacles=())
    with pytest.warns(UserWarning, match=r"turns tighter than the vehicle can at 20 of 20 steps \(down to a 0.42"):
        Problem(track=_circle(n=20, radius=0.43), **bike)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        Problem(track=_circle(n=20, radius=1.5), **bike)  # wide enough: no warning
        Problem(track=_circle(n=20, radius=0.43), obstacles=())  # the unicycle turns on the spot


def test_the_compile_cache_refuses_an_empty_path_and_a_parent_others_may_write(tmp_path):
    from gpi_jax.dp.cache import enable_compile_cache

    with pytest.raises(ValueError, match="empty"):
        enable_compile_cache("")
    shared = tmp_path / "shared"
    shared.mkdir()
    os.chmod(shared, 0o777)
    with pytest.raises(ValueError, match="others may write"):
        enable_compile_cache(shared / "mine")


def test_real_numbers_are_taken_in_every_numeric_form_and_nothing_else():
    from fractions import Fraction

    import jax.numpy as jnp

    from gpi_jax.problem.inputs import real_array, real_number

    for ok in (0.5, 1, np.float32(0.5), np.int64(2), np.array(0.5), jnp.asarray(0.5), Fraction(1, 2), 10**20):
        assert type(real_number("x", ok)) is float
    for bad in (True, np.bool_(False), "0.5", None, 1j, [0.5], np.array([0.5])):
        with pytest.raises(TypeError, match="x must be a real number"):
            real_number("x", bad)
    np.testing.assert_array_equal(real_array("a", np.array([0.0, 1], dtype=object)), [0.0, 1.0])
    for bad in (np.array([0.0, 1j]), np.array([True]), np.array(["1"]), np.array([0.0, True], dtype=object)):
        with pytest.raises(TypeError, match="a must be real numbers"):
            real_array("a", bad)
    assert real_array("a", np.array([True]), bools=True).tolist() == [1.0]


def test_the_tracking_problems_tuples_and_matrices_take_no_bools_or_complex_numbers():
    from gpi_jax.problem.inputs import as_matrix, finite_tuple

    with pytest.raises(TypeError, match="sigma must hold 3 real numbers"):
        finite_tuple("sigma", (True, 0.1, 0.1), 3)
    with pytest.raises(TypeError, match="sigma must hold 3 real numbers"):
        finite_tuple("sigma", (0.1j, 0.1, 0.1), 3)
    with pytest.raises(TypeError, match="Q must be real numbers, got boolean"):
        as_matrix(np.eye(2) > 0, "Q")
    assert finite_tuple("sigma", [1, 2, 3], 3) == (1.0, 2.0, 3.0)
    with pytest.raises(TypeError, match="sigma must hold 3 real numbers"):
        Problem(sigma=(True, 0.1, 0.1))
