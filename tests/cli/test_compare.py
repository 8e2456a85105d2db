"""The comparison command line: outputs, table mismatch, failing controllers."""

import json

import pytest

from gpi_jax import Grid, Problem, SolverSettings, build_model, solve_model
from gpi_jax.cli import compare
from gpi_jax.io.tables import save_table


@pytest.fixture(scope="module")
def table_path(tmp_path_factory):
    problem = Problem(gamma=0.5)
    grid = Grid.for_problem(problem, nx=7, ny=7, nth=8, nv=3, nw=5, extent=(1.0, 1.0))
    res = solve_model(build_model(problem, grid), SolverSettings(), progress=False)
    return save_table(tmp_path_factory.mktemp("t") / "t.h5", problem, grid, res)


@pytest.fixture(scope="module")
def noisy_table_path(tmp_path_factory):
    problem = Problem(gamma=0.5, sigma=(0.08, 0.08, 0.01))
    grid = Grid.for_problem(problem, nx=5, ny=5, nth=6, nv=2, nw=3, extent=(1.0, 1.0))
    res = solve_model(build_model(problem, grid), SolverSettings(), progress=False)
    return save_table(tmp_path_factory.mktemp("t") / "t.h5", problem, grid, res)


@pytest.mark.slow
def test_writes_table_csv_json_png_gif(table_path, tmp_path, capsys):
    code = compare.main(["--table", str(table_path), "--controllers", "p,gpi", "--seeds", "3", "--steps", "30",
                         "--gpi-mode", "lookup", "--out", str(tmp_path), "--no-progress", "--gif"])
    out = capsys.readouterr().out
    assert code == 0
    assert "C over seeds" in out and out.count("\n") >= 3
    for name in ("compare.csv", "compare.json", "paths.png", "course.gif"):
        assert (tmp_path / name).stat().st_size > 0
    data = json.loads((tmp_path / "compare.json").read_text())
    rows = {r["controller"]: r for r in data["rows"]}
    assert set(rows) == {"p", "gpi"}
    assert rows["gpi"]["seeds_C_lo"] <= rows["gpi"]["seeds_C_mean"] <= rows["gpi"]["seeds_C_hi"]
    assert len(data["per_seed"]["gpi"]["C"]) == 3


def test_the_gif_is_opt_in(table_path, tmp_path, capsys):
    assert compare.main(["--table", str(table_path), "--controllers", "p", "--seeds", "0", "--steps", "5",
                         "--out", str(tmp_path), "--no-progress"]) == 0
    assert (tmp_path / "paths.png").exists() and not (tmp_path / "course.gif").exists()


def test_the_world_comes_from_the_table_and_overrides_are_checked(noisy_table_path, tmp_path, capsys):
    # The table's own (noisier) world runs without repeating its flags ...
    base = ["--table", str(noisy_table_path), "--controllers", "gpi", "--seeds", "0", "--steps", "5",
            "--out", str(tmp_path), "--no-progress"]
    assert compare.main(base) == 0
    # ... and a flag that changes it is checked against the table: refused unless --allow-mismatch.
    with pytest.raises(SystemExit) as exc:
        compare.main([*base, "--sigma", "0.04,0.04,0.004"])
    assert exc.value.code == 2
    assert "sigma" in capsys.readouterr().err
    assert compare.main([*base, "--sigma", "0.04,0.04,0.004", "--allow-mismatch"]) == 0


@pytest.mark.parametrize("make_bad, what", [(lambda p: p.write_text("x"), "is not a folder"),
                                            (lambda p: (p.mkdir(), (p / "compare.csv").mkdir()), "compare.csv")])
def test_bad_output_folders_are_refused_before_any_run(table_path, tmp_path, capsys, make_bad, what):
    out = tmp_path / "out"
    make_bad(out)
    with pytest.raises(SystemExit) as exc:
        compare.main(["--table", str(table_path), "--controllers", "p", "--seeds", "1", "--out", str(out),
                      "--no-progress"])
    err = capsys.readouterr().err
    assert exc.value.code == 2 and what in err and err.count("\n") == 1


@pytest.mark.parametrize("flag", [["--seeds", "1e9"], ["--seeds", "1000000000"], ["--steps", "1e9"],
                                  ["--steps", "1000000000"]])
def test_absurd_counts_are_refused_in_one_line(flag, capsys):
    with pytest.raises(SystemExit) as exc:
        compare.main(["--controllers", "p", *flag])
    err = capsys.readouterr().err
    assert exc.value.code == 2 and err.count("\n") == 1 and flag[0] in err


def test_table_needed_for_gpi(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        compare.main(["--controllers", "gpi", "--out", str(tmp_path)])
    assert exc.value.code == 2 and "--table" in capsys.readouterr().err


def test_missing_table_file_is_refused(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        compare.main(["--table", str(tmp_path / "none.h5"), "--controllers", "gpi", "--out", str(tmp_path)])
    assert exc.value.code == 2 and "does not exist" in capsys.readouterr().err


def test_nan_and_raising_controllers_are_reported_and_others_still_run(table_path, tmp_path, capsys, monkeypatch):
    real = compare.make_controller

    def fake(name, problem, table, args):
        if name == "gpi":
            return lambda k, s: (float("nan"), 0.0) if k == 3 else (0.5, 0.0)
        if name == "cec":
            def boom(k, s):
                raise RuntimeError("no solution")
            return boom
        return real(name, problem, table, args)

    monkeypatch.setattr(compare, "make_controller", fake)
    code = compare.main(["--table", str(table_path), "--controllers", "gpi,cec,p", "--seeds", "2", "--steps", "20",
                         "--out", str(tmp_path), "--no-progress"])
    out = capsys.readouterr().out
    assert code == 1
    assert "gpi: FAILED" in out and "non-finite" in out
    assert "cec: FAILED" in out and "no solution" in out
    rows = json.loads((tmp_path / "compare.json").read_text())["rows"]
    assert [r["controller"] for r in rows] == ["p"]


def test_unknown_controller_exits_2(capsys):
    with pytest.raises(SystemExit) as exc:
        compare.main(["--controllers", "p,mpc"])
    assert exc.value.code == 2 and "mpc" in capsys.readouterr().err


def test_horizons_of_cec_and_hybrid(table_path):
    from gpi_jax.io.tables import load_table

    table = load_table(table_path)
    args = compare.build_parser().parse_args([])  # the command line's defaults
    assert compare.make_controller("cec", table.problem, table, args).horizon == 10
    import cec

    assert compare.make_controller("hybrid", table.problem, table, args).horizon == cec.HYBRID_HORIZON
    args.horizon = 7
    assert compare.make_controller("hybrid", table.problem, table, args).horizon == 7
    assert compare.make_controller("cec", table.problem, table, args).horizon == 7


def test_first_seed_and_paired_differences_against_the_cec(table_path, tmp_path, capsys):
    import numpy as np

    from gpi_jax.control.policy import TablePolicy
    from gpi_jax.control.simulate import run_seeds
    from gpi_jax.io.tables import load_table

    code = compare.main(["--table", str(table_path), "--controllers", "cec,gpi", "--seeds", "3", "--first-seed", "5",
                         "--steps", "15", "--out", str(tmp_path), "--no-progress"])
    out = capsys.readouterr().out
    assert code == 0
    data = json.loads((tmp_path / "compare.json").read_text())
    assert data["seeds"] == [5, 6, 7]
    table = load_table(table_path)
    ref = run_seeds(table.problem, TablePolicy(table, "lookup"), [5, 6, 7], steps=15).metrics["C"]
    np.testing.assert_allclose(data["per_seed"]["gpi"]["C"], ref)
    diff = np.array(data["per_seed"]["gpi"]["C"]) - np.array(data["per_seed"]["cec"]["C"])
    rows = {r["controller"]: r for r in data["rows"]}
    assert "paired_vs_cec_C_mean" not in rows["cec"]
    assert rows["gpi"]["paired_vs_cec_C_mean"] == pytest.approx(diff.mean())
    assert rows["gpi"]["paired_vs_cec_C_lo"] < diff.mean() < rows["gpi"]["paired_vs_cec_C_hi"]
    assert rows["gpi"]["seeds_better_than_cec"] == int((diff < 0).sum())
    assert "gpi C minus cec C, paired over the seeds" in out


def test_negative_first_seed_exits_2(capsys):
    with pytest.raises(SystemExit) as exc:
        compare.main(["--controllers", "p", "--first-seed", "-1"])
    assert exc.value.code == 2 and "--first-seed" in capsys.readouterr().err


def test_the_time_limit_reaches_cec_and_hybrid(table_path):
    from gpi_jax.io.tables import load_table

    table = load_table(table_path)
    args = compare.build_parser().parse_args(["--time-limit", "0.5"])
    for name in ("cec", "hybrid"):
        assert compare.make_controller(name, table.problem, table, args).settings.time_limit == 0.5


def test_every_cec_call_is_capped_by_default_and_falls_back_on_the_table(table_path):
    import cec
    from gpi_jax.control.policy import TablePolicy
    from gpi_jax.io.tables import load_table

    table = load_table(table_path)
    args = compare.build_parser().parse_args([])
    for name in ("cec", "hybrid"):
        ctrl = compare.make_controller(name, table.problem, table, args)
        assert ctrl.settings.time_limit == cec.TIME_LIMIT and isinstance(ctrl.fallback, TablePolicy)


@pytest.mark.slow
def test_a_box_on_a_figure_eight_runs_every_controller_within_its_limit(tmp_path, capsys):
    # The new user's world: a bicycle on a figure-eight in a 6 x 6 m room, a box on the track.
    import numpy as np

    from cec import TIME_LIMIT
    from gpi_jax.problem.obstacles import Rectangle

    a = 2 * np.pi * np.arange(80) / 80
    track = np.stack([2.0 * np.sin(a), 1.2 * np.sin(2 * a),
                      np.unwrap(np.arctan2(2.4 * np.cos(2 * a), 2.0 * np.cos(a)))], -1)
    box = Rectangle(xmin=1.05, xmax=1.45, ymin=1.0, ymax=1.4)
    with pytest.warns(UserWarning):  # poses inside the box, turns tighter than the bicycle's
        problem = Problem(track=track, motion="bicycle", wheelbase=0.4, w_bounds=(-0.6, 0.6), obstacles=(box,))
    grid = Grid.for_problem(problem, nx=9, nth=9, nv=3, nw=5)
    path = save_table(tmp_path / "box.h5", problem, grid,
                      solve_model(build_model(problem, grid), SolverSettings(), progress=False))
    code = compare.main(["--table", str(path), "--controllers", "cec,gpi,hybrid", "--seeds", "2", "--steps", "80",
                         "--out", str(tmp_path / "r"), "--no-progress"])
    out = capsys.readouterr().out
    assert code == 0
    rows = {r["controller"]: r for r in json.loads((tmp_path / "r" / "compare.json").read_text())["rows"]}
    assert set(rows) == {"cec", "gpi", "hybrid"}
    for name in ("cec", "hybrid"):
        assert rows[name]["step_ms_median"] < 1e3 * TIME_LIMIT
        assert f"{name} fell back on {rows[name]['fallbacks_all']} of 240 calls" in out


def test_a_table_with_a_collision_probability_reports_predicted_beside_observed(tmp_path, capsys):
    from gpi_jax.dp.collision import collision_probability

    problem = Problem(gamma=0.5, sigma=(0.08, 0.08, 0.01))
    grid = Grid.for_problem(problem, nx=5, ny=5, nth=6, nv=2, nw=3, extent=(1.0, 1.0))
    model = build_model(problem, grid)
    res = solve_model(model, SolverSettings(), progress=False)
    prob = collision_probability(model, res.policy_index, 5)
    path = save_table(tmp_path / "p.h5", problem, grid, res, collision_probability=prob,
                      extra_solver_attrs={"probability_horizon": 5})
    assert compare.main(["--table", str(path), "--controllers", "p,gpi", "--seeds", "4", "--steps", "20",
                         "--out", str(tmp_path / "o"), "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "gpi runs in 16 windows of 5 steps" in out and "the check of its model" in out
    rows = {r["controller"]: r for r in json.loads((tmp_path / "o" / "compare.json").read_text())["rows"]}
    gpi = rows["gpi"]
    assert gpi["predicted_lo"] <= gpi["predicted_collision_windows"] <= gpi["predicted_hi"]
    assert 0 <= gpi["observed_collision_windows"] <= 16 and "collision_windows" in rows["p"]
