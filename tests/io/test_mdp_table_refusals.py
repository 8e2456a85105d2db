"""Grid-MDP tables refuse bad files with a TableError, before reading what they declare.

Each bad file is a copy of a good one changed with h5py and sealed again (as a buggy writer would), so
that the checks behind the seal are reached.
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

from gpi_jax import GridMDP, SolverSettings, load_mdp_table, save_mdp_table, solve_mdp
from gpi_jax.io import files
from gpi_jax.io.seal import seal
from gpi_jax.io.tables import TableError

SETTINGS = SolverSettings(tol=1e-5, max_iter=500)
SHAPE = (2, 5, 4)  # steps, axis 0, axis 1
METHOD = "value_iteration"


def _mdp() -> GridMDP:
    def step(k, x, u, xp):
        return xp.stack([x[..., 0] + 0.2 * x[..., 1], 0.9 * x[..., 1] + 0.2 * u[..., 0]], -1)

    def cost(k, x, u, xp):
        return x[..., 0] ** 2 + 0.1 * x[..., 1] ** 2 + 0.01 * u[..., 0] ** 2

    return GridMDP(step=step, cost=cost, axes=[np.linspace(-1, 1, 5), np.linspace(-1, 1, 4)],
                   controls=np.array([[-1.0], [0.0], [1.0]]), sigma=(0.0, 0.05), gamma=0.9, steps=2)


@pytest.fixture(scope="module")
def solved(tmp_path_factory):
    """``(mdp, result, table, None)``: one solve and its table (with its tol)."""
    folder = tmp_path_factory.mktemp("mdp")
    mdp = _mdp()
    res = solve_mdp(mdp, SETTINGS)
    assert res.converged and 0 < res.iterations < SETTINGS.max_iter
    return mdp, res, save_mdp_table(folder / "t.h5", mdp, res, tol=SETTINGS.tol), None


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


def _outside(tmp_path):
    """A file beside the table whose ``data`` is the shape of a table's value."""
    other = tmp_path / "outside.h5"
    with h5py.File(other, "w") as g:
        g["data"] = np.full(SHAPE, 7.0, np.float32)
    return other


def _virtual(other):
    def edit(f):
        layout = h5py.VirtualLayout(SHAPE, np.float32)
        layout[...] = h5py.VirtualSource(str(other), "data", SHAPE)
        del f["value"]
        f.create_virtual_dataset("value", layout)
    return edit


def _external_raw(raw):
    def edit(f):
        np.full(SHAPE, 7.0, np.float32).tofile(raw)
        del f["value"]
        f.create_dataset("value", SHAPE, np.float32, external=[(str(raw), 0, 4 * int(np.prod(SHAPE)))])
    return edit


@pytest.mark.parametrize("kind, match", [("external link", "value is a ExternalLink"),
                                         ("soft link", "value is a SoftLink"),
                                         ("virtual", "dataset value is stored outside the file"),
                                         ("external storage", "dataset value is stored outside the file")])
def test_a_table_holding_outside_data_is_refused(solved, tmp_path, kind, match):
    _, _, table, _ = solved
    other = _outside(tmp_path)
    edit = {"external link": _link(h5py.ExternalLink(str(other), "data")),
            "soft link": lambda f: (f.move("value", "hidden"), f.__setitem__("value", h5py.SoftLink("/hidden"))),
            "virtual": _virtual(other), "external storage": _external_raw(tmp_path / "raw.bin")}[kind]
    with pytest.raises(TableError, match=match):
        load_mdp_table(_tampered(table, tmp_path, edit))


def test_a_link_to_a_fifo_is_refused_without_opening_it(solved, tmp_path):
    _, _, table, _ = solved
    fifo = tmp_path / "fifo.h5"
    os.mkfifo(fifo)
    bad = _tampered(table, tmp_path, _link(h5py.ExternalLink(str(fifo), "data")))

    def read():
        return load_mdp_table(bad)
    raised = []

    def run():
        try:
            read()
        except Exception as exc:  # noqa: BLE001 - the test inspects what came out
            raised.append(exc)

    reader = threading.Thread(target=run, daemon=True)
    reader.start()
    reader.join(30)
    if reader.is_alive():  # it opened the FIFO: a writer's end releases it, so that the suite goes on
        os.close(os.open(fifo, os.O_WRONLY | os.O_NONBLOCK))
        pytest.fail("the reader blocked on a FIFO behind an external link")
    assert len(raised) == 1 and isinstance(raised[0], TableError) and "ExternalLink" in str(raised[0])


@pytest.mark.parametrize("edit, match", [
    (_replace("value", shape=(1, 2 * 10**9), dtype=np.float32),
     r"value has shape \(1, 2000000000\), expected \(2, 5, 4\)"),
    (_replace("axes/0", shape=(2 * 10**9,), dtype=np.float64), r"axes/0 has shape \(2000000000,\)"),
    (_replace("axes/1", shape=(4, 2), dtype=np.float64), r"axes/1 has shape \(4, 2\), expected 1-D"),
    (_replace("controls", shape=(10**9, 1), dtype=np.float64), r"controls has shape \(1000000000, 1\)"),
    (_replace("residual_history", shape=(10**9,), dtype=np.float64), r"residual_history has shape \(1000000000,\)"),
    # consistent with each other, but more bytes than the file holds
    (lambda f: [_attr("mdp", "steps", 10**6)(f), _replace("value", shape=(10**6, 5, 4), dtype=np.float32)(f)],
     r"dataset value \(1000000, 5, 4\) declares 80000000 bytes, more than the file's"),
    (_replace("axes/0", shape=(10**6,), dtype=np.float64), "axes/0 .* declares 8000000 bytes"),
    (_attr("mdp", "steps", 10**9), r"steps is 1000000000, expected an integer in \[1, 1e6\]"),
])
def test_a_huge_declared_dataset_is_refused_before_it_is_read(solved, tmp_path, edit, match):
    with pytest.raises(TableError, match=match):
        load_mdp_table(_tampered(solved[2], tmp_path, edit))


@pytest.mark.parametrize("edit, match", [
    (_replace("value", lambda v: v.astype(np.float64)), "dataset value is float64, expected float32"),
    (_replace("policy_index", lambda p: p.astype(np.int32)), "policy_index is int32, expected unsigned integer"),
    (_replace("axes/0", lambda a: a.astype(np.int64)), "axes/0 is int64, expected float"),
    (_replace("residual_history", lambda h: h.astype("S8")), "residual_history is .S8, expected float"),
    (_replace("value", _first_nan), "value holds 1 non-finite entries"),
    (_replace("policy_index", lambda p: np.full_like(p, 3)), r"indices up to 3, outside \[0, 3\)"),
    (_replace("axes/0", lambda a: a[::-1].copy()), "axes/0 is not finite and strictly increasing"),
    (_replace("residual_history", lambda h: -h), "residual_history holds non-finite or negative"),
    (_attr("solver", "residual", np.nan), "solver residual is nan"),
    (_attr("solver", "converged", 2), "solver converged is 2, expected True or False"),
    (_attr("solver", "converged", False), r"converged=False contradicts residual .* vs tol 1e-05"),
    (_attr("solver", "tol", -1.0), "solver tol is -1.0"),
])
def test_a_table_of_bad_dtypes_or_values_is_refused(solved, tmp_path, edit, match):
    with pytest.raises(TableError, match=match):
        load_mdp_table(_tampered(solved[2], tmp_path, edit), allow_unconverged=True)


@pytest.mark.parametrize("edit, match", [
    (lambda f: f.__delitem__("policy_index"), "policy_index is missing, expected a dataset"),
    (lambda f: f.__delitem__("axes/1"), "axes/1 is missing"),
    (lambda f: f.__delitem__("solver"), "lacks the solver record"),
    (_attr("mdp", "steps"), "steps is None"),
    (_attr("mdp", "periodic"), "periodic is None"),
    (_attr("solver", "residual"), r"solver record lacks attribute\(s\) residual"),
    (lambda f: f.attrs.__delitem__("format"), "is not a grid-MDP table"),
    (_attr("mdp", "steps", "two"), "steps is 'two'"),
    (lambda f: [f.__delitem__("value"), f.create_group("value")], "value is a Group, expected a dataset"),
    (lambda f: f.__setitem__("axes/kind", np.dtype("f8")), "axes/kind is a Datatype"),
])
def test_a_missing_or_misplaced_part_is_a_table_error(solved, tmp_path, edit, match):
    with pytest.raises(TableError, match=match):
        load_mdp_table(_tampered(solved[2], tmp_path, edit))


def _damaged(good, tmp_path):
    """A copy whose HDF5 superblock is overwritten, sealed again: h5py itself fails to open it."""
    path = tmp_path / f"damaged{good.suffix}"
    data = bytearray(good.read_bytes())
    data[512:520] = b"\0" * 8
    path.write_bytes(bytes(data))
    seal(path)
    return path


def test_a_file_h5py_cannot_open_is_a_one_line_table_error(solved, tmp_path):
    _, _, table, _ = solved
    with pytest.raises(TableError, match="is not a readable HDF5 file") as exc:
        load_mdp_table(_damaged(table, tmp_path))
    assert "damaged" in str(exc.value) and "\n" not in str(exc.value)


def test_tol_is_recorded_checked_on_save_and_optional_on_load(solved, tmp_path):
    mdp, res, table, _ = solved
    assert load_mdp_table(table, mdp).solver["tol"] == SETTINGS.tol
    old = save_mdp_table(tmp_path / "old.h5", mdp, res, tol=None)
    with h5py.File(old, "r+") as f:  # as tables written before tol was recorded
        f["solver"].attrs.pop("tol", None)
    seal(old)
    assert "tol" not in load_mdp_table(old, mdp).solver
    with pytest.raises(ValueError, match="converged=True contradicts residual 0.5 vs tol 1e-05"):
        save_mdp_table(tmp_path / "x.h5", mdp, dataclasses.replace(res, residual=0.5), tol=SETTINGS.tol)
    with pytest.raises(ValueError, match="tol must be a finite number > 0, got nan"):
        save_mdp_table(tmp_path / "x.h5", mdp, res, tol=float("nan"))
    assert not (tmp_path / "x.h5").exists()


@pytest.fixture
def full_disk(monkeypatch):
    usage = namedtuple("usage", "total used free")
    monkeypatch.setattr(files.shutil, "disk_usage", lambda _: usage(10**9, 10**9, 1000))


def test_a_full_disk_is_refused_before_any_file_is_created(solved, tmp_path, full_disk):
    mdp, res, _, _ = solved
    with pytest.raises(OSError, match="not enough free space") as exc:
        save_mdp_table(tmp_path / "new" / "t.h5", mdp, res)
    assert exc.value.errno == 28
    assert list(tmp_path.iterdir()) == []  # not even the folder or a temporary


def test_the_free_space_check_takes_bytes_or_a_tracking_grid(tmp_path, full_disk):
    from gpi_jax import Grid, Problem

    grid = Grid.for_problem(Problem(ref_period=4), nx=5, ny=5, nth=6, nv=3, nw=3, extent=0.6)
    with pytest.raises(OSError, match=r"a table of \(4, 5, 5, 6\) needs about"):
        files.check_free_space(tmp_path / "t.h5", grid)
    files.check_free_space(tmp_path / "t.h5", 999)
    with pytest.raises(OSError, match="'t.h5' needs about"):
        files.check_free_space(tmp_path / "t.h5", 1001)
    with pytest.raises(TypeError, match="need must be a byte count"):
        files.check_free_space(tmp_path / "t.h5", -1)


def test_an_unconverged_table_still_loads_when_allowed(solved, tmp_path):
    mdp, res, _, _ = solved
    loose = dataclasses.replace(res, converged=False, residual=1.0)
    path = save_mdp_table(tmp_path / "loose.h5", mdp, loose, tol=SETTINGS.tol)
    with pytest.raises(TableError, match="did not converge"):
        load_mdp_table(path)
    assert load_mdp_table(path, mdp, allow_unconverged=True).solver["converged"] is False
