"""A user's own vehicle and map from the command line and the API: tables record them, and refuse another."""

from __future__ import annotations

import subprocess
import sys

import matplotlib.pyplot as plt
import numpy as np
import pytest

from gpi_jax import Grid, Problem, build_model, load_policy, save_table, solve_model
from gpi_jax.dp.transitions import occupancy
from gpi_jax.io.tables import TableError, load_table
from gpi_jax.problem import reference
from gpi_jax.problem.obstacles import Disc, OccupancyGrid, Polygon, Rectangle

SMALL = ["--nx", "7", "--nth", "8", "--nw", "3", "--no-progress", "--no-compile-cache"]
BOX = "-0.5,-0.5 0.5,-0.5 0.5,0.5 -0.5,0.5"


def cli(*args, cwd):
    return subprocess.run([sys.executable, "-m", "gpi_jax.solve", *args], capture_output=True, text=True, cwd=cwd,
                          timeout=300)


def test_an_occupancy_grid_drawn_from_discs_gives_the_discs_dp_occupancy_within_one_cell():
    discs = (Disc(-2.0, -2.0, 0.5), Disc(1.0, 2.0, 0.5))
    resolution = 0.02
    drawn = OccupancyGrid.from_shapes(discs, (-3.0, 3.0, -3.0, 3.0), resolution)
    a, b = Problem(obstacles=discs), Problem(obstacles=(drawn,))
    grid = Grid.for_problem(a, nx=41, nth=6, nv=2, nw=2)
    occ_a, occ_b = occupancy(a, grid), occupancy(b, grid)
    differ = occ_a != occ_b
    assert occ_a.sum() > 1000 and differ.mean() < 0.01
    # every disagreement lies within one cell (diagonal) of a disc grown by the safety margin
    t, x, y, _ = grid.axes()
    rx, ry, _ = reference(a, t)
    shape = occ_a.shape
    px = np.broadcast_to(x[None, :, None] + rx[:, None, None], shape)[differ]
    py = np.broadcast_to(y[None, None, :] + ry[:, None, None], shape)[differ]
    near = np.min([np.abs(d.signed_distance(px, py) - a.safety_margin) for d in discs], axis=0)
    assert near.max() <= np.sqrt(2) * resolution


def _solved(tmp_path, name, problem):
    grid = Grid.for_problem(problem, nx=7, nth=8, nv=1 if problem.n_controls == 1 else 2, nw=3)
    path = tmp_path / f"{name}.h5"
    save_table(path, problem, grid, solve_model(build_model(problem, grid)))
    return path


def test_a_table_records_motion_and_map_and_refuses_another(tmp_path):
    rng = np.random.default_rng(0)
    image = rng.random((30, 30)) < 0.05
    shelf = OccupancyGrid(image, (-3.0, 3.0, -3.0, 3.0))
    bike = Problem(motion="bicycle", wheelbase=0.4, w_bounds=(-0.5, 0.5), obstacles=(shelf, Rectangle(1, 2, 1, 2)))
    path = _solved(tmp_path, "bike", bike)
    loaded = load_table(path)
    assert loaded.problem.motion == "bicycle" and loaded.problem.wheelbase == 0.4
    assert loaded.problem.obstacles == bike.obstacles  # the map round-trips bit for bit
    assert load_policy(path, problem=bike) is not None
    with pytest.raises(TableError, match="motion: table 'bicycle' vs 'unicycle'"):
        load_policy(path, problem=Problem(w_bounds=(-0.5, 0.5), obstacles=bike.obstacles))
    with pytest.raises(TableError, match="wheelbase"):
        load_policy(path, problem=bike.replace(wheelbase=0.5))
    other_map = OccupancyGrid(np.roll(image, 1, axis=0), shelf.extent)
    with pytest.raises(TableError, match="obstacles: table text of"):
        load_policy(path, problem=bike.replace(obstacles=(other_map, Rectangle(1, 2, 1, 2))))


def test_a_user_motion_is_recorded_by_its_fingerprint(tmp_path):
    def skid(th, u1, u2, dt, xp):
        return dt * u1 * xp.cos(th), dt * u1 * xp.sin(th), 0.9 * dt * u2

    p = Problem(motion=skid)
    path = _solved(tmp_path, "skid", p)
    table = load_table(path)
    assert table.problem.motion_record == p.motion_record and p.motion_record.startswith("user:skid#")
    assert load_policy(path, problem=p) is not None

    def other(th, u1, u2, dt, xp):
        return dt * u1 * xp.cos(th), dt * u1 * xp.sin(th), 0.8 * dt * u2

    other.__name__ = "skid"
    with pytest.raises(TableError, match="motion: table 'user:skid#"):
        load_policy(path, problem=Problem(motion=other))
    with pytest.raises(ValueError, match="pass the Problem"):
        load_policy(path, mode="lookahead")  # the loaded table cannot evaluate the user's motion


@pytest.mark.slow
def test_the_cli_solves_a_dubins_car_among_polygons_and_a_png_map(tmp_path):
    image = np.ones((40, 40))
    image[5:12, 25:35] = 0.0  # dark: occupied, top right
    plt.imsave(tmp_path / "map.png", image, cmap="gray", vmin=0, vmax=1)
    run = cli(*SMALL, "--motion", "dubins", "--speed", "0.4", "--polygons", BOX, "--map", "map.png",
              "--map-extent", "-3,3,-3,3", "--out", "d.h5", cwd=tmp_path)
    assert run.returncode == 0, run.stderr[-2000:]
    table = load_table(tmp_path / "d.h5")
    assert table.grid.nv == 1 and table.problem.motion == "dubins" and table.problem.speed == 0.4
    kinds = [ob.kind for ob in table.problem.obstacles]
    assert kinds == ["polygon", "occupancy"]  # --map and --polygons drop the default discs
    assert table.problem.obstacles[0] == Polygon(((-0.5, -0.5), (0.5, -0.5), (0.5, 0.5), (-0.5, 0.5)))
    occ = table.problem.obstacles[1]
    assert occ.array[5:12, 25:35].all() and occ.array.sum() == 70
    assert occ.inside(2.0, 2.0) and not occ.inside(-2.0, -2.0)  # row 0 is the top of the image


@pytest.mark.slow
@pytest.mark.parametrize("args, what", [
    (["--speed", "0.5"], "--speed is a dubins parameter"),
    (["--motion", "bicycle", "--steer-max", "2"], "in (0, pi/2)"),
    (["--map-extent", "0,1,0,1"], "pass --map too"),
    (["--map", "nowhere.png"], "nowhere.png"),
    (["--polygons", "0,0 1,1 2,2"], "polygon"),
    (["--motion", "dubins", "--nv", "3"], "nv=1"),
])
def test_bad_vehicle_and_map_flags_are_refused_in_one_line(tmp_path, args, what):
    run = cli(*SMALL, *args, cwd=tmp_path)
    assert run.returncode == 2 and what in run.stderr and run.stderr.count("\n") == 1, run.stderr[-2000:]
