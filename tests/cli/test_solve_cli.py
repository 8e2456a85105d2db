"""The solve command line: a real run on a tiny grid and the refusals."""

import subprocess
import sys

import numpy as np
import pytest

from gpi_jax.cli.solve import main
from gpi_jax.io.tables import load_table


def run_cli(*args):
    return subprocess.run([sys.executable, "-m", "gpi_jax.solve", *args], capture_output=True, text=True, timeout=300)


#: A tiny grid for the real runs below.
TINY = ["--nx", "5", "--nth", "6", "--nv", "3", "--nw", "3", "--extent", "0.5", "--no-progress"]


def test_small_solve_writes_a_table_and_summary(tmp_path, capsys):
    out = tmp_path / "t.h5"
    code = main(["--nx", "5", "--nth", "6", "--nv", "3", "--nw", "3", "--extent", "0.5", "--gamma", "0.5",
                 "--out", str(out), "--no-progress"])
    text = capsys.readouterr().out
    assert code == 0
    for word in ("states", "controls", "passes", "residual", "time", "peak memory", str(out)):
        assert word in text
    table = load_table(out)
    assert table.grid.shape == (100, 5, 5, 6)
    assert table.problem.gamma == 0.5
    assert table.solver["converged"]


def test_the_span_rule_is_recorded_and_its_midpoint_stays_within_both_bounds(tmp_path, capsys):
    common = ["--nx", "5", "--nth", "6", "--nv", "3", "--nw", "3", "--extent", "0.5", "--gamma", "0.5",
              "--no-progress", "--tol", "1e-4"]
    assert main([*common, "--stopping", "span", "--out", str(tmp_path / "s.h5")]) == 0
    assert capsys.readouterr().out.count("span ") >= 1
    assert main([*common, "--out", str(tmp_path / "r.h5")]) == 0
    span, res = load_table(tmp_path / "s.h5"), load_table(tmp_path / "r.h5")
    assert (span.solver["stopping"], res.solver["stopping"]) == ("span", "residual")
    gap = abs(span.value - res.value).max()
    assert gap <= span.solver["error_bound"] + res.solver["error_bound"]


def test_the_probability_horizon_stores_the_table_policys_collision_probability(tmp_path, capsys):
    from gpi_jax.dp.collision import collision_probability
    from gpi_jax.dp.transitions import build_model

    out = tmp_path / "p.h5"
    assert main([*TINY, "--gamma", "0.5", "--probability-horizon", "4", "--out", str(out)]) == 0
    assert "P(within 4 steps)" in capsys.readouterr().out
    table = load_table(out)
    assert table.solver["probability_horizon"] == 4
    want = collision_probability(build_model(table.problem, table.grid), table.policy_index, 4)
    assert table.collision_probability.shape == table.value.shape
    np.testing.assert_allclose(table.collision_probability, want, atol=1e-6)


def test_a_finite_horizon_table_holds_its_stages_and_its_policy_looks_them_up(tmp_path, capsys):
    from gpi_jax import load_policy, run_course

    out = tmp_path / "h.h5"
    assert main([*TINY, "--gamma", "1", "--horizon", "12", "--out", str(out)]) == 0
    assert "backward_induction" in capsys.readouterr().out
    table = load_table(out)
    assert table.problem.horizon == 12 and table.value.shape == (13, 5, 5, 6)
    np.testing.assert_array_equal(table.value[-1], 0)  # the terminal stage
    np.testing.assert_array_equal(table.policy_index[-1], table.policy_index[-2])
    policy = load_policy(out)
    assert policy(40, (1.5, 0.0, 1.5)) == policy(11, (1.5, 0.0, 1.5))  # past the horizon: its last stage
    assert run_course(table.problem, policy, steps=12).error is None


def test_float64_solve_agrees_with_float32(tmp_path):
    # A subprocess: --dtype float64 switches JAX's x64 mode on for the whole process.
    common = ["--nx", "5", "--nth", "6", "--nv", "3", "--nw", "3", "--extent", "0.5", "--gamma", "0.5", "--no-progress"]
    r64 = run_cli(*common, "--dtype", "float64", "--tol", "1e-6", "--out", str(tmp_path / "t64.h5"))
    assert r64.returncode == 0, r64.stderr
    assert main([*common, "--tol", "1e-4", "--out", str(tmp_path / "t32.h5")]) == 0
    t64, t32 = load_table(tmp_path / "t64.h5"), load_table(tmp_path / "t32.h5")
    assert t64.model["dtype"] == "float64" and t32.model["dtype"] == "float32"
    assert abs(t64.value - t32.value).max() <= 1e-4 * (1 + abs(t64.value).max()) + 2e-4


def test_max_iter_one_reports_not_converged(tmp_path, capsys):
    code = main(["--nx", "5", "--nv", "2", "--nw", "2", "--max-iter", "1", "--out", str(tmp_path / "t.h5"),
                 "--no-progress"])
    assert code == 1
    assert "NOT converged" in capsys.readouterr().out


@pytest.mark.parametrize("args, word", [
    (["--nx", "2"], "--nx"),
    (["--gamma", "1"], "--gamma"),
    (["--gamma", "0"], "--gamma"),
    (["--sigma", "-0.1"], "--sigma"),
    (["--extent", "0"], "--extent"),
    (["--extent", "-1"], "--extent"),
    (["--bogus"], "--bogus"),
    (["--horizon", "0"], "--horizon"),
    (["--horizon", "5", "--checkpoint", "c.ckpt"], "--horizon"),
    (["--nx", "many"], "--nx"),
])
def test_bad_arguments_exit_2_with_one_line(args, word):
    proc = run_cli(*args)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and word in lines[0] and "Traceback" not in proc.stderr


def test_grid_too_large_is_refused_before_allocating():
    proc = run_cli("--nx", "101", "--max-memory-gb", "1")
    assert proc.returncode == 2
    assert "GiB" in proc.stderr and "Traceback" not in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1


def test_help_lists_every_flag_with_default():
    proc = run_cli("--help")
    assert proc.returncode == 0
    for flag in ("--nx", "--ny", "--nth", "--nv", "--nw", "--extent", "--gamma", "--Q", "--R", "--q", "--tol",
                 "--max-iter", "--out"):
        assert flag in proc.stdout
    assert proc.stdout.count("default") >= 13


def test_help_texts_read_well():
    solve = run_cli("--help").stdout
    assert "--Q QX[,QY]" in solve and "--q QH" in solve  # two weights, two names
    compare = subprocess.run([sys.executable, "-m", "cec.compare", "--help"], capture_output=True, text=True).stdout
    assert "(default: None)" not in compare and "(default: None)" not in solve
    assert "--gif" in compare


def test_the_progress_bar_names_the_method_and_counts_passes_of_at_most_max_iter(tmp_path):
    run = run_cli("--nx", "5", "--nth", "6", "--nv", "3", "--nw", "3", "--max-iter", "7",
                  "--out", str(tmp_path / "t.h5"), "--no-compile-cache")
    assert run.returncode == 0, run.stderr
    assert "value_iteration, tracking" in run.stderr and "/7 " in run.stderr and ": :" not in run.stderr
