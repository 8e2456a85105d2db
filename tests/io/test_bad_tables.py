"""Tables are checked for their contents on load: every refusal is a TableError naming the problem."""

from __future__ import annotations

import shutil

import h5py
import numpy as np
import pytest
from hypothesis import given
from hypothesis import settings as hsettings
from hypothesis import strategies as st

from gpi_jax import Grid, Problem, SolverSettings, build_model, solve_model
from gpi_jax.io.seal import seal as _seal
from gpi_jax.io.tables import TableError, load_table, save_table


@pytest.fixture(scope="module")
def good(tmp_path_factory):
    problem = Problem(ref_period=4)
    grid = Grid.for_problem(problem, nx=5, ny=5, nth=6, nv=3, nw=3, extent=0.6)
    res = solve_model(build_model(problem, grid), SolverSettings(), progress=False)
    return save_table(tmp_path_factory.mktemp("good") / "t.h5", problem, grid, res)


def _tampered(good, tmp_path, edit, *, reseal=True):
    """A copy of the good table changed by ``edit(h5py.File)``; ``reseal`` writes a matching seal,
    as a buggy writer would, so that the content checks behind the seal are reached."""
    path = tmp_path / "bad.h5"
    shutil.copy(good, path)
    with h5py.File(path, "r+") as f:
        edit(f)
    if reseal:
        _seal(path)
    return path


def _replace(name, fn):
    def edit(f):
        data = fn(f[name][()])
        del f[name]
        f.create_dataset(name, data=data)
    return edit


def _set_attr(key, val):
    """Sets ``group/name`` in that record group's attributes, a plain ``name`` at the root."""
    group, _, name = key.rpartition("/")
    def edit(f):
        (f[group] if group else f).attrs[name] = val
    return edit


def _edits(*edits):
    def edit(f):
        for e in edits:
            e(f)
    return edit


def _value_nan(v):
    v = v.copy()
    v[0, 1, 2, 3] = np.nan
    return v


def _value_inf(v):
    v = v.copy()
    v[1, 0, 0, 0] = np.inf
    return v


def _index_out(p):
    p = p.copy()
    p[0, 0, 0, 0] = 250  # past the 9 controls, inside uint8
    return p


CASES = {
    "value holds NaN": (_replace("value", _value_nan), "non-finite"),
    "value holds inf": (_replace("value", _value_inf), "non-finite"),
    "value of the wrong dtype": (_replace("value", lambda v: v.astype(np.float64)), "dataset value is float64"),
    "policy_index out of range": (_replace("policy_index", _index_out), r"indices up to 250, outside \[0, 9\)"),
    "axes disagree with the grid": (_replace("axes/1", lambda a: a * 1.1), "axes of x do not match"),
    "controls of the wrong shape": (_replace("controls", lambda c: c[:-1]), r"controls \(8, 2\) do not match"),
    "ref_period unequal to the steps": (_set_attr("problem/ref_period", 5), "reference period"),
    "format version 1.7": (_set_attr("format_version", 1.7), "format version 1.7"),
    "unknown problem attribute": (_set_attr("problem/colour", 3.0), "invalid problem or grid"),
    "invalid problem attribute": (_set_attr("problem/gamma", 2.0), "gamma"),
    "invalid grid attribute": (_set_attr("grid/theta_concentration", 1.5), "theta_concentration"),
    "not converged": (_edits(_set_attr("solver/converged", False), _set_attr("solver/residual", 1.0)),
                      "did not converge"),
    "converged against its residual": (_set_attr("solver/residual", 1.0), "converged=True contradicts residual"),
    "format of grid-MDP tables before 7": (lambda f: [f.attrs.__delitem__("format_version"),
                                                    f.attrs.__setitem__("format", "gpi_jax.mdp/1")],
                                           "older format 'gpi_jax.mdp/1'.*solve again"),
    "format version 6": (_set_attr("format_version", 6), "format version 6; .* reads version 7 .solve again"),
    "a kind no loader knows": (_set_attr("kind", "maze"), "kind 'maze', expected one of"),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_bad_contents_are_refused_naming_the_problem(good, tmp_path, case):
    edit, match = CASES[case]
    path = _tampered(good, tmp_path, edit)
    with pytest.raises(TableError, match=match):
        load_table(path)


def test_any_change_after_writing_breaks_the_seal(good, tmp_path):
    path = _tampered(good, tmp_path, _set_attr("problem/gamma", 0.9), reseal=False)
    with pytest.raises(TableError, match="seal mismatch"):
        load_table(path)


def test_a_table_without_a_seal_is_refused_before_hdf5_reads_it(good, tmp_path):
    # An HDF5 file of the right layout, but written without the seal (an older gpi_jax, or h5py).
    plain = tmp_path / "plain.h5"
    with h5py.File(good, "r") as src, h5py.File(plain, "w") as dst:
        for key, val in src.attrs.items():
            dst.attrs[key] = val
        for name in ("value", "policy_index", "controls", "residual_history"):
            dst.create_dataset(name, data=src[name][()])
    with pytest.raises(TableError, match="has no seal"):
        load_table(plain)
    junk = tmp_path / "junk.h5"
    junk.write_bytes(b"not a table at all")
    with pytest.raises(TableError, match="not a gpi_jax table"):
        load_table(junk)


def test_policy_index_is_stored_in_the_smallest_type(good):
    from gpi_jax.io.tables import policy_index_dtype

    assert load_table(good).policy_index.dtype == np.uint8  # 9 controls
    assert policy_index_dtype(256) == np.uint8 and policy_index_dtype(257) == np.uint16
    assert policy_index_dtype(70_000) == np.uint32


def test_an_unconverged_table_loads_when_asked_for(good, tmp_path):
    path = _tampered(good, tmp_path, _edits(_set_attr("solver/converged", False), _set_attr("solver/residual", 1.0)))
    assert load_table(path, allow_unconverged=True).solver["converged"] is False


@hsettings(max_examples=30)
@given(st.lists(st.tuples(st.floats(0.0, 1.0, exclude_max=True), st.integers(0, 255)), min_size=1, max_size=40))
def test_corrupted_bytes_are_refused_or_change_nothing(good, tmp_path_factory, hits):
    # Random bytes anywhere in the file: the seal refuses them with TableError before HDF5 parses
    # the file (some corruptions crash the HDF5 library), unless the bytes written were the ones there.
    raw = bytearray(good.read_bytes())
    for pos, byte in hits:
        raw[int(pos * len(raw))] = byte
    path = tmp_path_factory.mktemp("fuzz") / "t.h5"
    path.write_bytes(bytes(raw))
    want = load_table(good)
    try:
        got = load_table(path)
    except TableError:
        return
    for name in ("value", "policy_index", "controls", "residual_history"):
        a, b = getattr(got, name), getattr(want, name)
        assert a.dtype == b.dtype and a.tobytes() == b.tobytes()
    assert got.problem == want.problem and got.grid == want.grid and got.solver == want.solver


@pytest.mark.parametrize("quad_nodes", [1, 0, -3, 5000, 2.5])
def test_a_crafted_quadrature_order_is_refused(good, tmp_path, quad_nodes):
    with pytest.raises(TableError, match="quad_nodes|model/widths|model/pad"):
        load_table(_tampered(good, tmp_path, _set_attr("model/quad_nodes", quad_nodes)))


@pytest.mark.parametrize("key, val, match", [("cost/w_pos", 7.0, "cost/w_pos"), ("model/dtype", "float16", "dtype"),
                                             ("model/pad", np.array([1, 1, 1]), "model/pad")])
def test_records_that_disagree_with_each_other_are_refused(good, tmp_path, key, val, match):
    with pytest.raises(TableError, match=match):
        load_table(_tampered(good, tmp_path, _set_attr(key, val)))


def test_a_table_is_read_only_where_it_is_a_regular_file(tmp_path):
    with pytest.raises(TableError, match="not a regular file"):
        load_table(tmp_path)
