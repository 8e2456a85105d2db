"""The one table format: every kind's table refuses a bad file with a TableError, before reading what it declares.

Each refusal runs on a grid-MDP table and on a tracking table, through the one loader
(:func:`gpi_jax.load_table`). Each bad file is a copy of a good one changed with h5py and sealed
again (as a buggy writer would), so that the checks behind the seal are reached.
"""

from __future__ import annotations

import dataclasses
import os
import shutil
import threading
from collections import namedtuple

import h5py
import numpy as np
import pytest

from gpi_jax import (
    Grid,
    GridMDP,
    Problem,
    SolverSettings,
    build_model,
    load_mdp_table,
    load_table,
    save_mdp_table,
    save_table,
    solve_mdp,
    solve_model,
)
from gpi_jax.io import files
from gpi_jax.io.seal import seal
from gpi_jax.io.tables import TableError

SettingsOf = SolverSettings

SETTINGS = SolverSettings(tol=1e-5, max_iter=500)
METHOD = "value_iteration"
Saved = namedtuple("Saved", "path shape n_controls save")


def _mdp() -> GridMDP:
    def step(k, x, u, xp):
        return xp.stack([x[..., 0] + 0.2 * x[..., 1], 0.9 * x[..., 1] + 0.2 * u[..., 0]], -1)

    def cost(k, x, u, xp):
        return x[..., 0] ** 2 + 0.1 * x[..., 1] ** 2 + 0.01 * u[..., 0] ** 2

    return GridMDP(step=step, cost=cost, axes=[np.linspace(-1, 1, 5), np.linspace(-1, 1, 4)],
                   controls=np.array([[-1.0], [0.0], [1.0]]), sigma=(0.0, 0.05), gamma=0.9, steps=2)


@pytest.fixture(scope="module", params=["grid_mdp", "tracking"])
def solved(request, tmp_path_factory):
    """A solved table of each kind, with the shape of its value, its controls and a save of the same result."""
    folder = tmp_path_factory.mktemp(request.param)
    if request.param == "grid_mdp":
        mdp = _mdp()
        res = solve_mdp(mdp, SETTINGS)
        assert res.converged and 0 < res.iterations < SETTINGS.max_iter

        def save(path, result=res):
            return save_mdp_table(path, mdp, result)
        return Saved(save(folder / "t.h5"), (2, 5, 4), 3, save)
    problem = Problem(ref_period=3)
    grid = Grid.for_problem(problem, nx=5, ny=4, nth=6, nv=3, nw=3, extent=0.6)
    res = solve_model(build_model(problem, grid), SettingsOf(tol=1e-4, max_iter=500), progress=False)

    def save(path, result=res):
        return save_table(path, problem, grid, result)
    return Saved(save(folder / "t.h5"), grid.shape, grid.n_controls, save)


@pytest.fixture(scope="module")
def mdp_solved(tmp_path_factory):
    mdp = _mdp()
    res = solve_mdp(mdp, SETTINGS)
    return mdp, res, save_mdp_table(tmp_path_factory.mktemp("mdp") / "t.h5", mdp, res)


def _tampered(good, tmp_path, edit):
    path = tmp_path / f"bad{good.suffix}"
    shutil.copy(good, path)
    with h5py.File(path, "r+") as f:
        edit(f)
    seal(path)
    return path


def _replace(name, data=None, **create):
    """An edit that puts ``data`` (or a declared, unwritten dataset ``create``) in place of ``name``."""
    def edit(f):
        old = f[name][()] if name in f else None
        del f[name]
        f.create_dataset(name, data=data(old) if callable(data) else data, **create)
    return edit


def _attr(group, key, val=None):
    def edit(f):
        if val is None:
            del f[group].attrs[key]
        else:
            f[group].attrs[key] = val
    return edit


def _first_nan(v):
    v = v.copy()
    v.flat[0] = np.nan
    return v


def _link(target, name="value"):
    def edit(f):
        del f[name]
        f[name] = target
    return edit


def _outside(tmp_path, shape):
    """A file beside the table whose ``data`` is the shape of a table's value."""
    other = tmp_path / "outside.h5"
    with h5py.File(other, "w") as g:
        g["data"] = np.full(shape, 7.0, np.float32)
    return other


def _virtual(other, shape):
    def edit(f):
        layout = h5py.VirtualLayout(shape, np.float32)
        layout[...] = h5py.VirtualSource(str(other), "data", shape)
        del f["value"]
        f.create_virtual_dataset("value", layout)
    return edit


def _external_raw(raw, shape):
    def edit(f):
        np.full(shape, 7.0, np.float32).tofile(raw)
        del f["value"]
        f.create_dataset("value", shape, np.float32, external=[(str(raw), 0, 4 * int(np.prod(shape)))])
    return edit


@pytest.mark.parametrize("kind, match", [("external link", "value is a ExternalLink"),
                                         ("soft link", "value is a SoftLink"),
                                         ("virtual", "dataset value is stored outside the file"),
                                         ("external storage", "dataset value is stored outside the file")])
def test_a_table_holding_outside_data_is_refused(solved, tmp_path, kind, match):
    other = _outside(tmp_path, solved.shape)
    edit = {"external link": _link(h5py.ExternalLink(str(other), "data")),
            "soft link": lambda f: (f.move("value", "hidden"), f.__setitem__("value", h5py.SoftLink("/hidden"))),
            "virtual": _virtual(other, solved.shape),
            "external storage": _external_raw(tmp_path / "raw.bin", solved.shape)}[kind]
    with pytest.raises(TableError, match=match):
        load_table(_tampered(solved.path, tmp_path, edit))


def test_a_link_to_a_fifo_is_refused_without_opening_it(solved, tmp_path):
    fifo = tmp_path / "fifo.h5"
    os.mkfifo(fifo)
    bad = _tampered(solved.path, tmp_path, _link(h5py.ExternalLink(str(fifo), "data")))
    raised = []

    def run():
        try:
            load_table(bad)
        except Exception as exc:  # noqa: BLE001 - the test inspects what came out
            raised.append(exc)

    reader = threading.Thread(target=run, daemon=True)
    reader.start()
    reader.join(30)
    if reader.is_alive():  # it opened the FIFO: a writer's end releases it, so that the suite goes on
        os.close(os.open(fifo, os.O_WRONLY | os.O_NONBLOCK))
        pytest.fail("the reader blocked on a FIFO behind an external link")
    assert len(raised) == 1 and isinstance(raised[0], TableError) and "ExternalLink" in str(raised[0])


def _huge_value(f):
    shape = f["value"].shape
    _replace("value", shape=(10**6, *shape[1:]), dtype=np.float32)(f)
    _replace("axes/0", data=np.arange(10**6, dtype=np.float64))(f)


@pytest.mark.parametrize("edit, match", [
    (_replace("value", shape=(1, 2 * 10**9), dtype=np.float32), r"value has shape \(1, 2000000000\), expected \("),
    (_replace("axes/0", shape=(2 * 10**9,), dtype=np.float64), r"axes/0 has shape \(2000000000,\)"),
    (_replace("axes/1", shape=(4, 2), dtype=np.float64), r"axes/1 has shape \(4, 2\), expected 1-D"),
    (_replace("controls", shape=(10**9, 1), dtype=np.float64), r"controls has shape \(1000000000, 1\)"),
    (_replace("residual_history", shape=(10**9,), dtype=np.float64), r"residual_history has shape \(1000000000,\)"),
    (_replace("axes/1", shape=(10**6,), dtype=np.float64), "axes/1 .* declares 8000000 bytes"),
    # consistent with each other, but more bytes than the file holds
    (_huge_value, r"dataset (axes/0 .1000000,. declares 8000000|value .1000000, .* declares .*) bytes, more than"),
    (lambda f: f.create_dataset("axes/9", data=np.zeros(3)), r"the axes group holds .*'9'.*expected axes 0 .. N"),
])
def test_a_huge_declared_dataset_is_refused_before_it_is_read(solved, tmp_path, edit, match, monkeypatch):
    bad = _tampered(solved.path, tmp_path, edit)
    read = []
    real = h5py.Dataset.__getitem__
    monkeypatch.setattr(h5py.Dataset, "__getitem__", lambda ds, key: read.append(ds.name) or real(ds, key))
    with pytest.raises(TableError, match=match):
        load_table(bad)
    assert read == []  # refused from the declarations alone


def _first_nan(v):
    v = v.copy()
    v.flat[0] = np.nan
    return v


@pytest.mark.parametrize("edit, match", [
    (_replace("value", lambda v: v.astype(np.float64)), "dataset value is float64, expected float32"),
    (_replace("policy_index", lambda p: p.astype(np.int32)), "policy_index is int32, expected unsigned integer"),
    (_replace("axes/1", lambda a: a.astype(np.int64)), "axes/1 is int64, expected float"),
    (_replace("residual_history", lambda h: h.astype("S8")), "residual_history is .S8, expected float"),
    (_replace("value", _first_nan), "value holds 1 non-finite entries"),
    (_replace("policy_index", lambda p: np.full_like(p, 200)), r"indices up to 200, outside \[0, "),
    (_replace("axes/1", lambda a: a[::-1].copy()), "axes/1 is not finite and strictly increasing"),
    (_replace("residual_history", lambda h: -h - 1), "residual_history holds non-finite or negative"),
    (_replace("controls", lambda c: np.where(c == c.max(), np.inf, c)), "controls hold non-finite"),
    (_attr("solver", "residual", np.nan), "solver residual is nan"),
    (_attr("solver", "converged", 2), "solver converged is 2, expected True or False"),
    (_attr("solver", "converged", False), r"converged=False contradicts residual .* vs tol"),
    (_attr("solver", "tol", -1.0), "solver tol is -1.0"),
    (_attr("solver", "iterations", -7), "solver iterations is -7"),
    (_attr("solver", "error_bound", np.nan), "solver error_bound is nan"),
])
def test_a_table_of_bad_dtypes_or_values_is_refused(solved, tmp_path, edit, match):
    with pytest.raises(TableError, match=match):
        load_table(_tampered(solved.path, tmp_path, edit), allow_unconverged=True)


@pytest.mark.parametrize("edit, match", [
    (lambda f: f.__delitem__("policy_index"), "policy_index is missing, expected a dataset"),
    (lambda f: f.__delitem__("axes"), "lacks the axes group"),
    (lambda f: f.__delitem__("solver"), "lacks the solver record"),
    (lambda f: f.__delitem__("versions"), "lacks the versions record"),
    (_attr("solver", "residual"), r"solver record lacks attribute\(s\) residual"),
    (lambda f: f.attrs.__delitem__("format_version"), "no format_version attribute; not a gpi_jax table"),
    (lambda f: f.attrs.__delitem__("kind"), "kind None, expected one of"),
    (lambda f: [f.__delitem__("value"), f.create_group("value")], "value is a Group, expected a dataset"),
    (lambda f: f.__setitem__("axes/kind", np.dtype("f8")), "axes/kind is a Datatype"),
])
def test_a_missing_or_misplaced_part_is_a_table_error(solved, tmp_path, edit, match):
    with pytest.raises(TableError, match=match):
        load_table(_tampered(solved.path, tmp_path, edit))


@pytest.mark.parametrize("edit, match", [
    (_attr("mdp", "steps", 10**9), r"steps is 1000000000, expected an integer in \[1, 1e6\]"),
    (_attr("mdp", "steps", 3), r"value \(2, 5, 4\) disagrees with the mdp record's 3 stages"),
    (_attr("mdp", "steps"), "steps is None"),
    (_attr("mdp", "periodic"), "periodic is None"),
    (_attr("mdp", "steps", "two"), "steps is 'two'"),
    (lambda f: f.__delitem__("mdp"), "lacks the mdp record"),
    (_replace("axes/0", lambda a: a + 1), "axes/0 holds .*expected the stages 0 .. T-1"),
])
def test_a_grid_mdp_record_that_disagrees_is_refused(mdp_solved, tmp_path, edit, match):
    with pytest.raises(TableError, match=match):
        load_mdp_table(_tampered(mdp_solved[2], tmp_path, edit))


def test_a_loader_of_one_kind_refuses_the_other(solved, mdp_solved, tmp_path):
    with pytest.raises(TableError, match="kind 'grid_mdp', expected one of \\['tracking'\\]"):
        load_table(mdp_solved[2], kind="tracking")
    with pytest.raises(ValueError, match="kind must be one of"):
        load_table(mdp_solved[2], kind="maze")
    assert load_table(solved.path).kind == ("grid_mdp" if len(solved.shape) == 3 else "tracking")


def _damaged(good, tmp_path):
    """A copy whose HDF5 superblock is overwritten, sealed again: h5py itself fails to open it."""
    path = tmp_path / f"damaged{good.suffix}"
    data = bytearray(good.read_bytes())
    data[512:520] = b"\0" * 8
    path.write_bytes(bytes(data))
    seal(path)
    return path


def test_a_file_h5py_cannot_open_is_a_one_line_table_error(solved, tmp_path):
    with pytest.raises(TableError, match="is not a readable HDF5 file") as exc:
        load_table(_damaged(solved.path, tmp_path))
    assert "damaged" in str(exc.value) and "\n" not in str(exc.value)


def test_converged_is_checked_against_tol_on_save(mdp_solved, tmp_path):
    mdp, res, table = mdp_solved
    assert load_mdp_table(table, mdp).solver["tol"] == SETTINGS.tol
    with pytest.raises(ValueError, match="converged=True contradicts residual 0.5 vs tol 1e-05"):
        save_mdp_table(tmp_path / "x.h5", mdp, dataclasses.replace(res, residual=0.5))
    with pytest.raises(ValueError, match="solver residual is nan"):
        save_mdp_table(tmp_path / "x.h5", mdp, dataclasses.replace(res, residual=float("nan")))
    assert not (tmp_path / "x.h5").exists()


@pytest.fixture
def full_disk(monkeypatch):
    usage = namedtuple("usage", "total used free")
    monkeypatch.setattr(files.shutil, "disk_usage", lambda _: usage(10**9, 10**9, 1000))


def test_a_full_disk_is_refused_before_any_file_is_created(solved, tmp_path, full_disk):
    with pytest.raises(OSError, match="not enough free space") as exc:
        solved.save(tmp_path / "new" / "t.h5")
    assert exc.value.errno == 28
    assert list(tmp_path.iterdir()) == []  # not even the folder or a temporary


def test_the_free_space_check_takes_bytes_or_a_tracking_grid(tmp_path, full_disk):
    grid = Grid.for_problem(Problem(ref_period=4), nx=5, ny=5, nth=6, nv=3, nw=3, extent=0.6)
    with pytest.raises(OSError, match=r"a table of \(4, 5, 5, 6\) needs about"):
        files.check_free_space(tmp_path / "t.h5", grid)
    files.check_free_space(tmp_path / "t.h5", 999)
    with pytest.raises(OSError, match="'t.h5' needs about"):
        files.check_free_space(tmp_path / "t.h5", 1001)
    with pytest.raises(TypeError, match="need must be a byte count"):
        files.check_free_space(tmp_path / "t.h5", -1)


def test_an_unconverged_table_still_loads_when_allowed(solved, tmp_path):
    res = solved.save.__defaults__[0]
    loose = dataclasses.replace(res, converged=False, residual=1.0)
    path = solved.save(tmp_path / "loose.h5", loose)
    with pytest.raises(TableError, match="did not converge"):
        load_table(path)
    assert load_table(path, allow_unconverged=True).solver["converged"] is False
