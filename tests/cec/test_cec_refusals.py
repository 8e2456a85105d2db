"""CEC calls always return within their bound: non-smooth costs refused, absurd states and steps handled."""

from __future__ import annotations

import pathlib

import numpy as np
import pytest

from cec import CECController, hybrid_controller
from gpi_jax import Grid, Problem, build_model, load_table, p_controller, save_table, solve_model

START = np.array([1.5, 0.0, np.pi / 2])


def test_a_cost_with_a_nan_gradient_at_zero_error_is_refused_before_any_nlp_is_built(monkeypatch):
    # The exact user cost of the new-user report: CasADi's solver never returned on it.
    import casadi

    built = []
    real = casadi.nlpsol
    monkeypatch.setattr(casadi, "nlpsol", lambda *a, **kw: built.append(a[0]) or real(*a, **kw))
    with pytest.raises(ValueError, match="non-finite value or gradient at error .* Smooth the cost"):
        CECController(Problem(cost=lambda ex, ey, eth, xp: xp.sqrt(ex**2 + ey**2) + (1 - xp.cos(eth))))(0, START)
    assert built == []


def test_the_smoothed_version_of_that_cost_is_accepted_and_solves():
    problem = Problem(cost=lambda ex, ey, eth, xp: xp.sqrt(ex**2 + ey**2 + 1e-4) + (1 - xp.cos(eth)))
    v, w = CECController(problem)(0, START)
    assert np.isfinite(v) and np.isfinite(w)


@pytest.mark.parametrize("state", [[0.0, -1e39, 0.0], [1e300, 0.0, 0.0]])
def test_states_far_off_the_map_fall_back_at_once(state):
    ctrl = CECController(Problem())  # fatrop, the default, ran for minutes on these
    entered, real = [], ctrl._solve_now
    ctrl._solve_now = lambda *a: entered.append(a) or real(*a)
    u = ctrl(0, np.array(state))
    assert entered == []  # answered without entering the NLP solver
    assert u == (0.0, 0.0) and ctrl.log[-1]["status"] == "state far off the map"
    assert ctrl.last_fallback
    assert ctrl(1, START) != (0.0, 0.0) or ctrl.log[-1]["success"]  # and the next call solves again


@pytest.fixture(scope="module")
def tiny_table(tmp_path_factory):
    problem = Problem()
    grid = Grid.for_problem(problem, nx=5, nth=6, nv=3, nw=4)
    path = save_table(tmp_path_factory.mktemp("t") / "t.h5", problem, grid,
                      solve_model(build_model(problem, grid), progress=False))
    return load_table(path), problem


def test_huge_steps_and_time_limits_do_not_overflow(tiny_table):
    k = 2**63
    for ctrl in (CECController(Problem()), p_controller(Problem()), CECController(Problem(), time_limit=1e10)):
        v, w = ctrl(k, START)
        assert np.isfinite(v) and np.isfinite(w)
    table, problem = tiny_table
    v, w = hybrid_controller(table, problem)(k, START)
    assert np.isfinite(v) and np.isfinite(w)


def test_the_hybrid_takes_a_table_file_as_load_policy_does(tiny_table, tmp_path):
    table, problem = tiny_table
    for given in (table.path, pathlib.Path(table.path)):
        ctrl = hybrid_controller(given, problem)
        assert ctrl.fallback.table.path == table.path and np.all(np.isfinite(ctrl(0, START)))
    with pytest.raises(TypeError, match="table must be a loaded Table or the path of a table file, got int"):
        hybrid_controller(3, problem)
    from gpi_jax.io.tables import TableError

    with pytest.raises(TableError, match="does not exist"):
        hybrid_controller(tmp_path / "missing.h5", problem)
