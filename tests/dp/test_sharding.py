"""Sharded solves, checkpoints and resume.

A process's device count is fixed when JAX starts, so the sharded solves run in subprocesses
with two forced CPU devices; each writes its table and the test compares them with one written
on one device.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from gpi_jax import Grid, Problem, SolverSettings, build_model, load_table, solve_model
from gpi_jax.dp.bellman import improve_step
from gpi_jax.dp.box import improve_step_box
from gpi_jax.dp.checkpoint import CheckpointError

pytestmark = pytest.mark.slow  # see pyproject's markers: left out by -m 'not slow'

# 7 headings over 2 devices: the last block is padded.
GRID = ["--nx", "7", "--nth", "7", "--nv", "3", "--nw", "4", "--extent", "0.6", "--no-progress",
        "--no-compile-cache"]


def _cli(*args, timeout=300):
    return subprocess.run([sys.executable, "-m", "gpi_jax.solve", *GRID, *args], capture_output=True, text=True,
                          timeout=timeout)


@pytest.fixture(scope="module")
def one_device(tmp_path_factory):
    path = tmp_path_factory.mktemp("one") / "t.h5"
    run = _cli("--out", str(path))
    assert run.returncode == 0, run.stderr
    return load_table(path)


def test_two_devices_give_the_same_table(one_device, tmp_path):
    ref = one_device
    path = tmp_path / "two.h5"
    run = _cli("--cpu-devices", "2", "--out", str(path))
    assert run.returncode == 0, run.stderr
    assert "2 devices" in run.stdout
    got = load_table(path)
    np.testing.assert_array_equal(got.value, ref.value)
    np.testing.assert_array_equal(got.policy_index, ref.policy_index)


def test_more_devices_than_there_are_is_refused_in_one_line():
    run = _cli("--devices", "3")
    assert run.returncode == 2
    assert run.stderr.count("\n") == 1 and "devices must be between 1 and the 1 available" in run.stderr
    assert "--cpu-devices N" in run.stderr and "xla_force_host_platform_device_count" in run.stderr


@pytest.fixture(scope="module")
def small():
    problem = Problem(ref_period=6)
    grid = Grid.for_problem(problem, nx=5, ny=5, nth=6, nv=3, nw=3, extent=0.6)
    return problem, grid, build_model(problem, grid)


def test_resume_after_every_pass_equals_an_uninterrupted_solve(small, tmp_path):
    _, _, model = small
    settings = SolverSettings(tol=1e-4, max_iter=40, chunk=2)
    full = solve_model(model, settings, progress=False)
    assert full.converged and full.iterations >= 3
    ckpt = tmp_path / "c.npz"
    # One pass at a time: each solve stops after max_iter passes, the next resumes from the checkpoint.
    part = solve_model(model, SolverSettings(tol=1e-4, max_iter=1, chunk=2), progress=False, checkpoint=ckpt)
    assert not part.converged and ckpt.exists()
    for n in range(2, full.iterations + 1):
        part = solve_model(model, SolverSettings(tol=1e-4, max_iter=n, chunk=2), progress=False, checkpoint=ckpt,
                           resume=True)
    assert part.converged and part.iterations == full.iterations
    np.testing.assert_array_equal(part.value, full.value)
    np.testing.assert_array_equal(part.policy_index, full.policy_index)
    assert part.residual_history == full.residual_history


@pytest.mark.parametrize("sweep", ["backward", "synchronous"])
def test_resume_from_any_checkpoint_equals_an_uninterrupted_solve(small, tmp_path, monkeypatch, sweep):
    # checkpoint_every=0 writes after every block (one iteration, then blocks that double); each
    # snapshot resumes to the uninterrupted table.
    import shutil

    from gpi_jax.dp import checkpoint as ck

    _, _, model = small
    settings = SolverSettings(tol=1e-4, max_iter=400, chunk=2, sweep=sweep, eval_sweeps=1)
    full = solve_model(model, settings, progress=False)
    ckpt, snaps = tmp_path / "c.npz", []
    save = ck.save_checkpoint

    def keep(path, arrays, counters, identity):
        save(path, arrays, counters, identity)
        snaps.append(shutil.copy(path, tmp_path / f"snap{len(snaps)}.npz"))

    monkeypatch.setattr(ck, "save_checkpoint", keep)
    solve_model(model, settings, progress=False, checkpoint=ckpt, checkpoint_every=0.0)
    monkeypatch.undo()
    assert len(snaps) >= 2
    for snap in snaps:
        got = solve_model(model, settings, progress=False, checkpoint=snap, resume=True)
        np.testing.assert_array_equal(got.value, full.value)
        np.testing.assert_array_equal(got.policy_index, full.policy_index)
        assert got.residual_history == full.residual_history


def test_a_checkpoint_of_another_grid_or_problem_is_refused_naming_it(small, tmp_path):
    problem, grid, model = small
    ckpt = tmp_path / "c.npz"
    solve_model(model, SolverSettings(max_iter=1), progress=False, checkpoint=ckpt, identity={"nx": 5})
    other = build_model(problem, Grid.for_problem(problem, nx=7, ny=5, nth=6, nv=3, nw=3, extent=0.6))
    with pytest.raises(CheckpointError, match="nx: checkpoint 5 vs 7"):
        solve_model(other, SolverSettings(), progress=False, checkpoint=ckpt, resume=True, identity={"nx": 7})
    warm = build_model(Problem(ref_period=6, gamma=0.9), grid)
    with pytest.raises(CheckpointError, match="model: checkpoint"):
        solve_model(warm, SolverSettings(), progress=False, checkpoint=ckpt, resume=True, identity={"nx": 5})
    with pytest.raises(CheckpointError, match="does not exist"):
        solve_model(model, SolverSettings(), progress=False, checkpoint=tmp_path / "none.npz", resume=True)


def test_cli_killed_after_its_first_pass_resumes_to_the_same_table(tmp_path):
    grid = ["--nx", "21", "--nth", "41", "--nv", "11", "--nw", "21", "--tol", "1e-5"]
    full = tmp_path / "full.h5"
    assert _cli(*grid, "--out", str(full), timeout=600).returncode == 0
    ckpt, out = tmp_path / "c.npz", tmp_path / "resumed.h5"
    proc = subprocess.Popen([sys.executable, "-m", "gpi_jax.solve", *GRID, *grid, "--checkpoint", str(ckpt),
                             "--out", str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    deadline = time.time() + 300
    while not ckpt.exists() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.02)
    assert proc.poll() is None, "the solve finished before its first checkpoint; use a larger grid"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert not out.exists()
    run = _cli(*grid, "--checkpoint", str(ckpt), "--resume", "--out", str(out), timeout=600)
    assert run.returncode == 0, run.stderr
    a, b = load_table(full), load_table(out)
    np.testing.assert_array_equal(a.value, b.value)
    np.testing.assert_array_equal(a.policy_index, b.policy_index)


def test_cli_resume_of_another_grid_is_refused_in_one_line(tmp_path):
    ckpt = tmp_path / "c.npz"
    assert _cli("--max-iter", "1", "--checkpoint", str(ckpt), "--out", str(tmp_path / "a.h5")).returncode == 1
    run = _cli("--nx", "9", "--checkpoint", str(ckpt), "--resume", "--out", str(tmp_path / "b.h5"))
    assert run.returncode == 2
    assert run.stderr.count("\n") == 1 and "grid/nx: checkpoint 7 vs 9" in run.stderr


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_two_processes_under_jax_distributed_write_the_one_process_table(one_device, tmp_path):
    port, out = _free_port(), tmp_path / "two.h5"
    procs = [subprocess.Popen([sys.executable, "-m", "gpi_jax.solve", *GRID,
                               "--coordinator", f"127.0.0.1:{port}", "--num-processes", "2", "--process-id", str(i),
                               "--out", str(out)],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for i in range(2)]
    runs = [p.communicate(timeout=600) for p in procs]
    for p, (_, err) in zip(procs, runs, strict=True):
        assert p.returncode == 0, err
    assert "on 2 devices" in runs[0][0] and "written by process 0" in runs[1][0]
    got = load_table(out)
    assert got.solver["processes"] == 2
    np.testing.assert_array_equal(got.value, one_device.value)
    np.testing.assert_array_equal(got.policy_index, one_device.policy_index)


def test_half_of_the_multi_process_flags_is_refused():
    run = _cli("--coordinator", "127.0.0.1:1234")
    assert run.returncode == 2 and "go together" in run.stderr


@pytest.mark.parametrize("order", ["windows", "box"])
def test_batched_headings_give_the_same_table(small, order):
    # How accelerators run the step (several source headings per call), checked on the CPU.
    _, _, model = small
    step = improve_step if order == "windows" else improve_step_box
    one = solve_model(model, SolverSettings(heading_batch=1, improve=step), progress=False)
    four = solve_model(model, SolverSettings(heading_batch=4, improve=step), progress=False)
    np.testing.assert_allclose(four.value, one.value, rtol=1e-6, atol=1e-5)
    np.testing.assert_array_equal(four.policy_index, one.policy_index)
    with pytest.raises(ValueError, match="heading_batch"):
        SolverSettings(heading_batch=0)


# 6 headings split evenly: the heading maps' outputs then come back split over the devices, which
# the next pass must accept.
@pytest.mark.parametrize("mode", [["--eval-sweeps", "2"], ["--nth", "6", "--eval-sweeps", "2"],
                                  ["--nth", "6", "--sweep", "synchronous", "--max-iter", "200"],
                                  ["--nth", "6", "--sweep", "synchronous", "--eval-sweeps", "1", "--max-iter", "200"]])
def test_evaluation_sweeps_and_synchronous_passes_on_two_devices_give_the_same_table(tmp_path, mode):
    paths = [tmp_path / "one.h5", tmp_path / "two.h5"]
    for extra, path in zip(([], ["--cpu-devices", "2"]), paths, strict=True):
        run = _cli(*mode, *extra, "--out", str(path))
        assert run.returncode == 0, run.stderr
    one, two = (load_table(p) for p in paths)
    np.testing.assert_array_equal(two.value, one.value)
    np.testing.assert_array_equal(two.policy_index, one.policy_index)
