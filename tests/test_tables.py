"""HDF5 round trip and refusal of bad files."""

import dataclasses

import h5py
import numpy as np
import pytest

from gpi_jax import Grid, Problem, SolverSettings, build_model, solve_model
from gpi_jax.tables import FORMAT_VERSION, TableError, load_table, save_table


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
    np.testing.assert_array_equal(table.policy_index, result.policy)
    np.testing.assert_array_equal(table.controls, grid.controls(problem))
    np.testing.assert_array_equal(table.policy, grid.controls(problem)[result.policy].astype(np.float32))
    np.testing.assert_array_equal(table.residual_history, np.asarray(result.residual_history))
    for got, want in zip(table.axes, grid.axes(), strict=True):
        np.testing.assert_array_equal(got, want)
    assert table.solver["passes"] == result.passes
    assert table.solver["converged"] == result.converged
    assert table.solver["residual"] == pytest.approx(result.residual)
    assert table.solver["method"] == "value_iteration"
    assert set(table.versions) == {"gpi_jax", "jax", "numpy", "h5py"}
    assert table.created
    with h5py.File(path) as f:  # plain h5py sees the contract
        assert f["value"].dtype == np.float32 and f["value"].shape == grid.shape
        assert f["policy"].shape == grid.shape + (2,)
        assert f["policy_index"].dtype == np.int32
        assert int(f.attrs["format_version"]) == FORMAT_VERSION
        for field in dataclasses.fields(Problem):
            assert f"problem/{field.name}" in f.attrs
    assert not [p for p in path.parent.iterdir() if p.name != "t.h5"], "temporary file left behind"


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
    with pytest.raises(TableError, match="format version"):
        load_table(path)


@pytest.mark.parametrize("drop", ["value", "axes/theta", "policy_index"])
def test_missing_dataset_is_refused(solved, tmp_path, drop):
    path = save_table(tmp_path / "t.h5", *solved)
    with h5py.File(path, "a") as f:
        del f[drop]
    with pytest.raises(TableError, match=drop):
        load_table(path)


@pytest.mark.parametrize("drop", ["problem/sigma", "grid/extent", "solver/residual"])
def test_missing_attribute_is_refused(solved, tmp_path, drop):
    path = save_table(tmp_path / "t.h5", *solved)
    with h5py.File(path, "a") as f:
        del f.attrs[drop]
    with pytest.raises(TableError, match=drop.split("/")[1]):
        load_table(path)


def test_failed_write_leaves_no_file(solved, tmp_path):
    problem, grid, result = solved
    bad = dataclasses.replace(result, value=None)
    with pytest.raises(AttributeError):
        save_table(tmp_path / "t.h5", problem, grid, bad)
    assert list(tmp_path.iterdir()) == []
