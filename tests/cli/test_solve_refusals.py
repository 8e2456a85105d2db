"""What the solve CLI refuses, in one line and exit code 2, before any solve: the probe's exact inputs."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

import numpy as np
import pytest

from gpi_jax import Grid, Problem, SolverSettings, build_model, solve_model
from gpi_jax.cli.solve import main
from gpi_jax.dp.checkpoint import CheckpointError
from gpi_jax.io.tables import load_table

SMALL = ["--nx", "5", "--nth", "6", "--nv", "3", "--nw", "3", "--no-progress", "--no-compile-cache"]


def cli(*args, cwd=None, timeout=120, solver_entered: bool = True):
    """The solve CLI in a subprocess; ``solver_entered=False`` makes entering the solver end the process
    with ``solver entered`` (exit 1), so that a refusal is seen to come before it."""
    cmd = ["-m", "gpi_jax.solve"] if solver_entered else ["-c", _NO_SOLVE]
    run = subprocess.run([sys.executable, *cmd, *args], capture_output=True, text=True, cwd=cwd, timeout=timeout)
    return run, None


_NO_SOLVE = ("import sys, gpi_jax.dp.solver as s\n"
             "s.solve_model = lambda *a, **k: sys.exit('solver entered')\n"
             "from gpi_jax.cli.solve import main\n"
             "sys.exit(main(sys.argv[1:]))")


def refused(run) -> str:
    assert run.returncode == 2, run.stderr[-2000:]
    assert run.stderr.count("\n") == 1 and "Traceback" not in run.stderr, run.stderr[-2000:]
    return run.stderr


@pytest.mark.slow
@pytest.mark.parametrize("args, what", [
    (["--out", "/proc/x.h5"], "does not take a file"),
    (["--nx", str(10**30)], "host memory"),
    (["--nx", "100", "--nth", "50000"], "host memory"),
    (["--nth", "10000000"], "host memory"),
    (["--nv", "100000", "--nw", "100000"], "host memory"),
    (["--compile-cache", "~nouser/x"], "--compile-cache"),
    (["--obstacles", "0,0,1e308"], "obstacle"),
    (["--Q", "1e39"], "--Q"),
    (["--checkpoint", "/tmp"], "is a directory"),
    (["--out", "a" * 253 + ".h5"], "--out"),
    (["--out", "a" * 235 + ".h5"], "name limit"),
    (["--compile-cache", ""], "empty"),
    (["--quad-nodes", "400"], "must be <= 20"),
    (["--cost", "quadratic", "--Q", "1e39"], "overflow"),
])
def test_bad_runs_are_refused_in_one_line_before_the_solver_is_entered(tmp_path, args, what):
    run, _ = cli("--no-progress", *args, cwd=tmp_path, solver_entered=False)
    assert what in refused(run)
    assert not list(tmp_path.glob("*.h5")) and not (tmp_path / "tables").exists()


@pytest.mark.slow
def test_two_worlds_write_two_tables_and_overwriting_another_problem_needs_force(tmp_path):
    a, _ = cli(*SMALL, cwd=tmp_path)
    b, _ = cli(*SMALL, "--obstacles", "none", cwd=tmp_path)
    assert a.returncode == b.returncode == 0, (a.stderr, b.stderr)
    tables = sorted((tmp_path / "tables").glob("*.h5"))
    assert len(tables) == 2  # the default name carries the problem's digest
    with_discs = next(t for t in tables if load_table(t).problem.obstacles)
    again, _ = cli(*SMALL, "--obstacles", "none", "--out", str(with_discs), cwd=tmp_path)
    assert "another problem" in refused(again)
    forced, _ = cli(*SMALL, "--obstacles", "none", "--out", str(with_discs), "--force", cwd=tmp_path)
    assert forced.returncode == 0 and load_table(with_discs).problem.obstacles == ()
    same, _ = cli(*SMALL, "--obstacles", "none", "--out", str(with_discs), cwd=tmp_path)
    assert same.returncode == 0  # solving the same problem again replaces its own table


@pytest.mark.slow
def test_what_is_not_a_table_is_never_replaced_blindly(tmp_path):
    text = tmp_path / "notes.h5"
    text.write_text("my notes")
    assert "not a gpi_jax table" in refused(cli(*SMALL, "--out", str(text))[0])
    assert text.read_text() == "my notes"
    fifo = tmp_path / "fifo.h5"
    os.mkfifo(fifo)
    link = tmp_path / "link.h5"
    link.symlink_to(text)
    for target in (fifo, link, "/dev/null"):
        assert "not a regular file" in refused(cli(*SMALL, "--out", str(target), "--force")[0])
    assert text.read_text() == "my notes" and os.path.exists("/dev/null")


def test_a_full_disk_is_found_before_the_solve(tmp_path, monkeypatch, capsys):
    import shutil
    from collections import namedtuple

    usage = namedtuple("usage", "total used free")
    monkeypatch.setattr(shutil, "disk_usage", lambda _: usage(10**9, 10**9, 1000))
    with pytest.raises(SystemExit) as exc:
        main([*SMALL, "--out", str(tmp_path / "t.h5")])
    err = capsys.readouterr().err
    assert exc.value.code == 2 and "not enough free space" in err and err.count("\n") == 1
    assert not (tmp_path / "t.h5").exists()


def test_a_checkpoint_on_a_full_disk_is_refused_before_the_solve_in_one_line(tmp_path, monkeypatch, capsys):
    import shutil
    from collections import namedtuple

    usage = namedtuple("usage", "total used free")
    real = shutil.disk_usage
    full = tmp_path / "full"
    full.mkdir()
    monkeypatch.setattr(shutil, "disk_usage", lambda p: usage(10**9, 10**9, 1000) if str(p).startswith(str(full))
                        else real(p))
    with pytest.raises(SystemExit) as exc:
        main([*SMALL, "--out", str(tmp_path / "t.h5"), "--checkpoint", str(full / "c.npz")])
    err = capsys.readouterr().err
    assert exc.value.code == 2 and "--checkpoint" in err and "not enough free space" in err and err.count("\n") == 1
    assert not (tmp_path / "t.h5").exists()


def test_a_checkpoint_write_that_fails_during_the_solve_ends_in_one_line(tmp_path, monkeypatch, capsys):
    import errno

    from gpi_jax.dp import checkpoint

    def no_space(*a, **kw):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(checkpoint, "save_checkpoint", no_space)
    with pytest.raises(SystemExit) as exc:
        main([*SMALL, "--out", str(tmp_path / "t.h5"), "--checkpoint", str(tmp_path / "c.npz")])
    err = capsys.readouterr().err
    assert exc.value.code == 2 and "could not be written: No space left on device" in err and err.count("\n") == 1
    assert not (tmp_path / "t.h5").exists()


@pytest.fixture(scope="module")
def checkpointed(tmp_path_factory):
    problem = Problem(ref_period=6)
    grid = Grid.for_problem(problem, nx=5, nth=6, nv=3, nw=3, extent=0.6)
    model = build_model(problem, grid)
    ckpt = tmp_path_factory.mktemp("c") / "c.npz"
    solve_model(model, SolverSettings(max_iter=1), progress=False, checkpoint=ckpt)
    return model, ckpt


def _crafted(ckpt, tmp_path, *, arrays=None, meta=None):
    with np.load(ckpt) as npz:
        data = {k: npz[k] for k in npz.files}
    m = json.loads(bytes(data["__meta__"]).decode())
    if meta:
        meta(m)
    data["__meta__"] = np.frombuffer(json.dumps(m).encode(), np.uint8)
    if arrays:
        arrays(data)
    out = tmp_path / "crafted.npz"
    np.savez(out, **data)
    return out


@pytest.mark.parametrize("how, match", [
    (dict(arrays=lambda d: d.update(value=d["value"][:, :3])), "value is float32"),
    (dict(arrays=lambda d: d.update(value=d["value"].astype(np.float64))), "value is float64"),
    (dict(arrays=lambda d: d["value"].__setitem__((0, 0, 0, 0), np.nan)), "non-finite"),
    (dict(arrays=lambda d: d["policy"].__setitem__((0, 0, 0, 0), 99)), "control indices"),
    (dict(arrays=lambda d: d.pop("policy")), "lacks the policy"),
    (dict(meta=lambda m: m["counters"].update(iteration="x")), "counter iteration"),
    (dict(meta=lambda m: m["counters"].update(iteration=-7)), "counter iteration"),
    (dict(meta=lambda m: m["counters"].update(iteration=5)), "disagrees with its 1 residuals"),
    (dict(meta=lambda m: m["counters"].update(steps=-1)), "counter steps"),
    (dict(meta=lambda m: m["counters"]["history"].__setitem__(0, float("nan"))), "counter history"),
    (dict(meta=lambda m: m["counters"].pop("sweeps")), "counters"),
    (dict(meta=lambda m: m.update(identity=[1])), "identity"),
])
def test_crafted_checkpoints_are_refused_on_resume(checkpointed, tmp_path, how, match):
    model, ckpt = checkpointed
    bad = _crafted(ckpt, tmp_path, **how)
    with pytest.raises(CheckpointError, match=match):
        solve_model(model, SolverSettings(), progress=False, checkpoint=bad, resume=True)


@pytest.mark.parametrize("member", ["value.npy", "__meta__.npy", "extra.npy"])
def test_a_checkpoint_member_larger_than_the_solve_is_refused_before_it_is_read(checkpointed, tmp_path,
                                                                               monkeypatch, member):
    import zipfile

    model, ckpt = checkpointed
    bad = tmp_path / "bomb.npz"
    with zipfile.ZipFile(ckpt) as src, zipfile.ZipFile(bad, "w", zipfile.ZIP_DEFLATED) as dst:
        for info in src.infolist():
            if info.filename != member:
                dst.writestr(info.filename, src.read(info))
        with dst.open(member, "w", force_zip64=True) as fh:  # 300 MiB of zeros in a file of about 300 KiB
            for _ in range(300):
                fh.write(bytes(2**20))
    assert bad.stat().st_size < 2**20
    monkeypatch.setattr(np, "load", lambda *a, **kw: pytest.fail("the checkpoint was read"))
    with pytest.raises(CheckpointError, match="declares 314572800 bytes|unknown arrays"):
        solve_model(model, SolverSettings(), progress=False, checkpoint=bad, resume=True)


def test_a_checkpoint_temporary_left_by_a_kill_is_removed_by_the_next_write(checkpointed, tmp_path):
    from gpi_jax.io.files import owner_tag

    model, _ = checkpointed
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    ckpt = tmp_path / "c.npz"
    left = tmp_path / f".c.npz.{owner_tag().rsplit('-', 1)[0]}-{dead.pid}.abc.tmp"
    left.write_bytes(b"half")
    solve_model(model, SolverSettings(max_iter=1), progress=False, checkpoint=ckpt)
    assert ckpt.exists() and not left.exists()


@pytest.mark.slow
@pytest.mark.parametrize("sig", ["SIGINT", "SIGTERM"])
def test_an_interrupted_solve_ends_at_once_and_leaves_nothing_behind(tmp_path, sig):
    # Ctrl-C (or SIGTERM) mid-pass: the process ends within seconds, writes no table and no temporary,
    # and leaves no thread spinning (the process is gone).
    import signal

    out = tmp_path / "t.h5"
    # A tolerance float32 cannot reach: the solve is still running whenever the signal lands (at the
    # default tolerance a fast pass could finish the solve between the bar's first line and the signal).
    proc = subprocess.Popen([sys.executable, "-m", "gpi_jax.solve", "--nx", "41", "--nth", "81", "--out", str(out),
                             "--no-compile-cache", "--tol", "1e-12", "--max-iter", "1000"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 120
    while "value_iteration, tracking" not in (line := proc.stderr.read(200) or "") and time.time() < deadline:
        if proc.poll() is not None:
            break
    assert proc.poll() is None, "the solve ended before it could be interrupted"
    time.sleep(0.5)  # inside the first pass (the bar appears once the loop is compiled)
    proc.send_signal(getattr(signal, sig))
    proc.wait(timeout=60)  # a bounded wait: an interrupted solve ends (a hung one fails the test here)
    assert proc.returncode != 0
    assert not out.exists() and not list(tmp_path.glob(".*tmp")), line
