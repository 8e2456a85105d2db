"""HDF5 round trip and refusal of bad files."""

import dataclasses

import h5py
import numpy as np
import pytest

from gpi_jax import Grid, Problem, SolverSettings, build_model, solve_model
from gpi_jax.control.policy import TablePolicy
from gpi_jax.io.seal import seal as _seal
from gpi_jax.io.tables import FORMAT_VERSION, TableError, check_table, load_table, save_table, table_mismatch


@pytest.fixture(scope="module")
def solved():
    problem = Problem(ref_period=4, gamma=0.7, Q=(3.0, 2.0), sigma=(0.05, 0.03, 0.01))
    grid = Grid.for_problem(problem, nx=5, ny=6, nth=7, nv=3, nw=3, extent=(0.6, 0.8), edge_rule="penalty")
    result = solve_model(build_model(problem, grid), SolverSettings(tol=1e-4), progress=False)
    return problem, grid, result


def test_round_trip_preserves_every_dataset_and_attribute(solved, tmp_path):
    problem, grid, result = solved
    path = save_table(tmp_path / "sub" / "t.h5", problem, grid, result)
    table = load_table(path)
    assert table.problem == problem and hash(table.problem) == hash(problem)
    assert table.grid == grid
    np.testing.assert_array_equal(table.value, result.value)
    np.testing.assert_array_equal(table.policy_index, result.policy_index)
    np.testing.assert_array_equal(table.controls, grid.controls(problem))
    np.testing.assert_array_equal(table.policy, grid.controls(problem)[result.policy_index].astype(np.float32))
    np.testing.assert_array_equal(table.residual_history, np.asarray(result.residual_history))
    for got, want in zip(table.axes, grid.axes(), strict=True):
        np.testing.assert_array_equal(got, want)
    assert table.solver["iterations"] == result.iterations and table.kind == "tracking"
    assert table.solver["converged"] == result.converged
    assert table.solver["residual"] == pytest.approx(result.residual)
    assert table.solver["method"] == "value_iteration"
    assert set(table.versions) == {"gpi_jax", "jax", "numpy", "h5py"}
    assert table.created
    with h5py.File(path) as f:  # plain h5py sees the contract
        assert f["value"].dtype == np.float32 and f["value"].shape == grid.shape
        assert "policy" not in f  # stored once, as policy_index
        assert f["policy_index"].dtype == np.uint8  # the smallest type for the grid's controls
        assert int(f.attrs["format_version"]) == FORMAT_VERSION
        for field in dataclasses.fields(Problem):  # records are groups with attributes
            assert field.name in f["problem"].attrs or field.name in ("cost", "horizon")  # no horizon: none
        assert f["cost"].attrs["kind"] == "norm" and len(f["cost"].attrs["digest"]) == 64
        assert set(f["grid"].attrs) >= {"nx", "ny", "nth"} and "quad_nodes" in f["model"].attrs
        assert len(f.attrs["digest"]) == 64  # the problem and grid's digest
    assert not [p for p in path.parent.iterdir() if p.name != "t.h5"], "temporary file left behind"


def test_a_collision_probability_round_trips_and_one_outside_0_1_is_refused(solved, tmp_path):
    problem, grid, result = solved
    prob = np.linspace(0, 1, result.value.size, dtype=np.float32).reshape(result.value.shape)
    horizon = {"probability_horizon": 3}
    table = load_table(save_table(tmp_path / "p.h5", problem, grid, result, collision_probability=prob,
                                  extra_solver_attrs=horizon))
    np.testing.assert_array_equal(table.collision_probability, prob)
    assert load_table(save_table(tmp_path / "q.h5", problem, grid, result)).collision_probability is None
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        save_table(tmp_path / "r.h5", problem, grid, result, collision_probability=prob + 0.5,
                   extra_solver_attrs=horizon)
    with pytest.raises(ValueError, match="probability_horizon"):
        save_table(tmp_path / "r.h5", problem, grid, result, collision_probability=prob)
    with pytest.raises(ValueError, match="collision_probability"):
        save_table(tmp_path / "r.h5", problem, grid, result, collision_probability=prob[:1])
    assert not (tmp_path / "r.h5").exists()


def test_missing_file_is_refused(tmp_path):
    with pytest.raises(TableError, match="does not exist"):
        load_table(tmp_path / "nope.h5")


def test_truncated_file_is_refused(solved, tmp_path):
    path = save_table(tmp_path / "t.h5", *solved)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(TableError, match="truncated|readable"):
        load_table(path)


def test_other_format_version_is_refused(solved, tmp_path):
    path = save_table(tmp_path / "t.h5", *solved)
    with h5py.File(path, "a") as f:
        f.attrs["format_version"] = FORMAT_VERSION + 1
    _seal(path)  # as a writer of another version would
    with pytest.raises(TableError, match="format version"):
        load_table(path)


@pytest.mark.parametrize("drop, match", [("value", "value is missing"), ("policy_index", "policy_index is missing"),
                                         ("axes/3", r"value has shape \(4, 5, 6, 7\), expected \(4, 5, 6\)")])
def test_missing_dataset_is_refused(solved, tmp_path, drop, match):
    path = save_table(tmp_path / "t.h5", *solved)
    with h5py.File(path, "a") as f:
        del f[drop]
    _seal(path)
    with pytest.raises(TableError, match=match):
        load_table(path)


@pytest.mark.parametrize("drop", ["problem/sigma", "grid/extent", "solver/residual"])
def test_missing_attribute_is_refused(solved, tmp_path, drop):
    path = save_table(tmp_path / "t.h5", *solved)
    group, name = drop.split("/")
    with h5py.File(path, "a") as f:
        del f[group].attrs[name]
    _seal(path)
    with pytest.raises(TableError, match=name):
        load_table(path)


def test_failed_write_leaves_no_file(solved, tmp_path):
    problem, grid, result = solved
    for bad, match in ((dataclasses.replace(result, value=None), "shape"),
                       (dataclasses.replace(result, value=np.full(grid.shape, np.nan, np.float32)), "non-finite")):
        with pytest.raises(ValueError, match=match):
            save_table(tmp_path / "t.h5", problem, grid, bad)
        assert list(tmp_path.iterdir()) == []


def _far_cost(ex, ey, eth, xp):
    """A user cost: squared distance plus a heading term, written once for every namespace."""
    return ex * ex + 2.0 * ey * ey + (1.0 - xp.cos(eth))


def test_the_cost_and_a_non_uniform_heading_axis_round_trip(tmp_path):
    problem = Problem(ref_period=4, cost=_far_cost, R=0.2)
    grid = Grid.for_problem(problem, nx=5, ny=5, nth=7, nv=3, nw=3, extent=0.6, theta_concentration=0.6)
    path = save_table(tmp_path / "u.h5", problem, grid,
                      solve_model(build_model(problem, grid), SolverSettings(tol=1e-3), progress=False))
    table = load_table(path)
    assert table.grid == grid and not table.grid.uniform_theta
    np.testing.assert_array_equal(table.axes[3], grid.theta_axis())
    assert table.problem.cost_name == "user:_far_cost" and table.cost["kind"] == "user:_far_cost"
    with pytest.raises(ValueError, match="pass the Problem"):  # the function itself is not in the file
        table.problem.cost(0.0, 0.0, 0.0, np)
    check_table(table, problem)  # the same function matches by its values on the grid

    def other(ex, ey, eth, xp):
        return ex * ex + ey * ey

    other.__name__ = "_far_cost"  # same name, other values: refused by the fingerprint
    with pytest.raises(TableError, match="digest"):
        check_table(table, problem.replace(cost=other))


@pytest.mark.parametrize("change, field", [(dict(R=0.3), "cost R"), (dict(w_head=2.0), "cost w_head"),
                                           (dict(cost="quadratic"), "cost kind"), (dict(gamma=0.8), "gamma"),
                                           (dict(sigma=(0.05, 0.03, 0.02)), "sigma"),
                                           (dict(obstacles=((0.0, 0.0, 0.3),)), "obstacles")])
def test_a_table_used_with_another_problem_is_refused_naming_the_field(solved, tmp_path, change, field):
    problem, grid, result = solved
    table = load_table(save_table(tmp_path / "t.h5", problem, grid, result))
    assert table_mismatch(table, problem) == []
    with pytest.raises(TableError, match=field):
        check_table(table, problem.replace(**change))
    with pytest.raises(TableError, match=field):
        TablePolicy(table, "lookup", problem=problem.replace(**change))


def test_tables_are_chunked_per_step_and_may_be_compressed(solved, tmp_path):
    plain = save_table(tmp_path / "plain.h5", *solved)
    packed = save_table(tmp_path / "packed.h5", *solved, compression="gzip")
    for path in (plain, packed):
        with h5py.File(path) as f:
            assert f["value"].chunks == (1,) + f["value"].shape[1:]
            assert f["policy_index"].compression == ("gzip" if path == packed else None)
    a, b = load_table(plain), load_table(packed)
    np.testing.assert_array_equal(a.value, b.value)
    np.testing.assert_array_equal(a.policy_index, b.policy_index)
    with pytest.raises(ValueError, match="compression"):
        save_table(tmp_path / "bad.h5", *solved, compression="zip")
