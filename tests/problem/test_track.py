"""Your own track: a reference given as data runs through model, table, CEC, simulator, plots and compare."""

from __future__ import annotations

import json
import math

import jax.numpy as jnp
import numpy as np
import pytest

from gpi_jax import Grid, Problem, SolverSettings, build_model, load_table, read_track, save_table, solve_model
from gpi_jax import problem as pb
from gpi_jax.cli import compare
from gpi_jax.cli.solve import main as solve_main
from gpi_jax.dp.transitions import displacements
from gpi_jax.io.tables import table_mismatch
from gpi_jax.problem import parse_obstacles

T = 40  # steps per lap
OBSTACLES = "0,0,0.6;2.4,0.4,0.3"


def circle(n: int = T, radius: float = 1.5) -> np.ndarray:
    """``[n, 3]`` poses on a circle run counter-clockwise, heading along the tangent."""
    ang = 2 * math.pi * np.arange(n) / n
    return np.stack([radius * np.cos(ang), radius * np.sin(ang), ang + math.pi / 2], -1)


def write_csv(path, poses, header: bool = True) -> None:
    lines = (["x,y,theta"] if header else []) + [f"{x!r},{y!r},{t!r}" for x, y, t in np.asarray(poses).tolist()]
    path.write_text("\n".join(lines) + "\n")


def test_the_reference_is_the_track_repeated_and_the_default_is_unchanged():
    poses = circle()
    p = Problem(track=poses)
    assert p.ref_period == T
    k = np.arange(-T, 2 * T)
    want = poses[k % T]
    got = np.stack(pb.reference(p, k), -1)
    np.testing.assert_allclose(got[:, :2], want[:, :2], atol=0)
    np.testing.assert_allclose(pb.wrap_angle(got[:, 2] - want[:, 2]), 0.0, atol=1e-12)
    assert np.all((got[:, 2] >= -math.pi) & (got[:, 2] < math.pi))  # stored wrapped
    jgot = np.stack(pb.reference(p, jnp.arange(-T, 2 * T), jnp), -1)
    np.testing.assert_allclose(jgot, got, atol=1e-6)
    assert Problem().track is None and Problem().ref_period == 100  # the Lissajous curve stays the default


def test_the_model_moves_the_error_as_error_step_does_on_a_track():
    p = Problem(track=circle(), obstacles=())
    grid = Grid.for_problem(p, nx=5, nth=6, nv=3, nw=3)
    dx, dy, dth = displacements(p, grid)
    _, _, _, th = grid.axes()
    v, w = grid.control_axes(p)
    for k in (0, 17, T - 1):  # the last step wraps to the first pose
        for ih, eth in enumerate(th):
            for iv, vv in enumerate(v):
                for iw, ww in enumerate(w):
                    ex, ey, et = pb.error_step(p, k, 0.0, 0.0, eth, vv, ww)
                    assert (ex, ey) == pytest.approx((dx[k, ih, iv, iw], dy[k, ih, iv, iw]), abs=1e-12)
                    assert pb.wrap_angle(et - eth - dth[k, ih, iv, iw]) == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize(("track", "match"), [
    (np.zeros((1, 3)), "T >= 2"),
    (np.zeros((5, 2)), "shape"),
    ([[0, 0, 0], [1, 1, math.nan]], "pose 1"),
    ("abc", "track"),
])
def test_bad_tracks_are_refused(track, match):
    with pytest.raises((ValueError, TypeError), match=match):
        Problem(track=track)


def test_a_ref_period_other_than_the_tracks_is_refused():
    with pytest.raises(ValueError, match="ref_period 7 differs from the track's 40"):
        Problem(track=circle(), ref_period=7)
    assert Problem(track=circle(), ref_period=T).ref_period == T


def test_read_track_takes_a_header_and_names_a_bad_line(tmp_path):
    path = tmp_path / "t.csv"
    write_csv(path, circle(5))
    np.testing.assert_array_equal(read_track(path), circle(5))
    write_csv(path, circle(5), header=False)
    np.testing.assert_array_equal(read_track(path), circle(5))
    path.write_text("x,y,theta\n0,0,0\n1,2\n")
    with pytest.raises(ValueError, match="line 3"):
        read_track(path)
    path.write_text("0,0,0\n1,oops,2\n")
    with pytest.raises(ValueError, match="line 2"):
        read_track(path)
    with pytest.raises(ValueError, match="cannot be read"):
        read_track(tmp_path / "missing.csv")


def test_parse_obstacles():
    assert parse_obstacles(OBSTACLES) == ((0.0, 0.0, 0.6), (2.4, 0.4, 0.3))
    assert parse_obstacles("none") == ()
    for bad in ("1,2", "1,2,-1", "1,x,2"):
        with pytest.raises(ValueError, match="CX,CY,R"):
            parse_obstacles(bad)


def test_a_track_round_trips_through_a_table_and_another_track_mismatches(tmp_path):
    p = Problem(track=circle(), obstacles=parse_obstacles(OBSTACLES), gamma=0.5)
    grid = Grid.for_problem(p, nx=5, nth=6, nv=2, nw=3)
    res = solve_model(build_model(p, grid), SolverSettings(), progress=False)
    table = load_table(save_table(tmp_path / "t.h5", p, grid, res))
    assert table.problem == p
    assert table_mismatch(table, p) == []
    assert any(d.startswith("track") for d in table_mismatch(table, p.replace(track=circle(radius=1.4))))
    assert any(d.startswith("track") for d in table_mismatch(table, p.replace(track=None, ref_period=T)))


def test_a_circle_track_from_solve_to_compare(tmp_path, capsys):
    """The whole pipeline on a circle with other obstacles: the CLIs, every controller, the plots."""
    track = tmp_path / "circle.csv"
    write_csv(track, circle())
    table = tmp_path / "circle.h5"
    code = solve_main(["--track", str(track), "--obstacles", OBSTACLES, "--nx", "9", "--nth", "12", "--nv", "3",
                       "--nw", "5", "--extent", "0.8", "--out", str(table), "--no-progress"])
    assert code == 0
    loaded = load_table(table)
    assert loaded.grid.nt == T and tuple(map(tuple, loaded.problem.obstacles)) == parse_obstacles(OBSTACLES)
    out = tmp_path / "cmp"
    args = ["--table", str(table), "--controllers", "p,cec,gpi,hybrid", "--seeds", "2", "--steps", "60",
            "--out", str(out), "--no-progress"]
    assert compare.main(args) == 0  # the world (track, obstacles) comes from the table
    rows = {r["controller"]: r for r in json.loads((out / "compare.json").read_text())["rows"]}
    assert set(rows) == {"p", "cec", "gpi", "hybrid"}
    for name in ("cec", "gpi", "hybrid"):
        assert rows[name]["collisions"] == 0
        # Tracking a 1.5 m circle from its first pose: far better than the P controller.
        assert rows[name]["C"] < rows["p"]["C"]
    assert (out / "paths.png").stat().st_size > 0
    capsys.readouterr()
    # A flag that changes the world is checked: another track is refused, naming the track in a
    # short line (the poses summarised by shape, digest and first difference, not dumped).
    other = tmp_path / "other.csv"
    write_csv(other, circle() + np.array([0.1, 0.0, 0.0]))
    with pytest.raises(SystemExit) as exc:
        compare.main([*args, "--track", str(other)])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "track: table array [40, 3]" in err and "first difference at index (0, 0)" in err and len(err) < 500


def test_the_cli_refuses_a_bad_track_file_in_one_line(tmp_path, capsys):
    bad = tmp_path / "bad.csv"
    bad.write_text("0,0,0\n1,1\n")
    with pytest.raises(SystemExit) as exc:
        solve_main(["--track", str(bad), "--nx", "5", "--nth", "6", "--out", str(tmp_path / "t.h5")])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "line 2" in err and "Traceback" not in err and err.count("\n") == 1
