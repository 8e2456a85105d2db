"""Obstacle shapes (gpi_jax.problem.obstacles) against brute-force geometry written out here."""

from __future__ import annotations

import json
import math

import casadi
import jax
import jax.numpy as jnp
import matplotlib.path
import matplotlib.pyplot as plt
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from scipy.spatial import ConvexHull, cKDTree

from gpi_jax.problem import obstacles as ob
from gpi_jax.problem import occupancy

EXTENT = (-2.0, 2.0, -1.5, 1.3)
DISCS = (ob.Disc(0.3, 0.2, 0.5), ob.Disc(-1.1, -0.4, 0.3), ob.Disc(1.2, 0.9, 0.25))


def brute_signed_distance(vertices, px, py, n_samples=20000):
    """Min distance to 20000 points spaced evenly along the boundary, negative where Path says inside."""
    v = np.asarray(vertices, dtype=float)
    closed = np.vstack([v, v[:1]])
    lengths = np.hypot(*np.diff(closed, axis=0).T)
    s = np.linspace(0.0, lengths.sum(), n_samples, endpoint=False)
    edge = np.minimum(np.searchsorted(np.cumsum(lengths), s, side="right"), len(v) - 1)
    t = (s - np.concatenate([[0.0], np.cumsum(lengths)])[edge]) / lengths[edge]
    boundary = closed[edge] + t[:, None] * (closed[edge + 1] - closed[edge])
    d = cKDTree(boundary).query(np.stack([px, py], axis=1))[0]  # exact nearest of the samples
    inside = matplotlib.path.Path(v).contains_points(np.stack([px, py], axis=1))
    return np.where(inside, -d, d), lengths.sum() / n_samples


def random_polygon(seed):
    pts = np.random.default_rng(seed).uniform(-1, 1, (8, 2)) * [1.5, 0.7]
    return ob.Polygon([tuple(p) for p in pts[ConvexHull(pts).vertices][::-1]])  # clockwise given


def shapes():
    return [ob.Rectangle(-0.5, 0.7, -0.2, 0.4), ob.RotatedRectangle(0.2, -0.1, 1.1, 0.4, 0.6),
            ob.Polygon([(0, 0), (1, 0.2), (0.4, 0.9)]), random_polygon(3)]


def queries(n, lo=(-2.0, -2.0), hi=(2.0, 2.0), seed=0):
    rng = np.random.default_rng(seed)
    return rng.uniform(lo[0], hi[0], n), rng.uniform(lo[1], hi[1], n)


@given(st.integers(0, 2**31 - 1))
def test_polygon_signed_distance_matches_brute_force(seed):
    poly = random_polygon(seed)
    px, py = queries(1000, seed=seed)
    ref, spacing = brute_signed_distance(poly.vertices, px, py)
    sd = poly.signed_distance(px, py)
    np.testing.assert_allclose(sd, ref, atol=spacing)
    assert np.array_equal(poly.inside(px, py), ref < 0)


@pytest.mark.parametrize("shape", shapes()[:2], ids=["rectangle", "rotated"])
def test_rectangle_signed_distance_matches_brute_force(shape):
    px, py = queries(2000)
    ref, spacing = brute_signed_distance(shape.outline(), px, py)
    np.testing.assert_allclose(shape.signed_distance(px, py), ref, atol=spacing)


def test_rectangle_polygon_and_rotated_rectangle_agree():
    px, py = queries(5000)
    rect = ob.Rectangle(-0.5, 0.7, -0.2, 0.4)
    poly = ob.Polygon([(0.7, 0.4), (-0.5, 0.4), (-0.5, -0.2), (0.7, -0.2)])
    rot0 = ob.RotatedRectangle(0.1, 0.1, 1.2, 0.6, 0.0)
    rot90 = ob.RotatedRectangle(0.1, 0.1, 0.6, 1.2, math.pi / 2)
    for other in (poly, rot0, rot90, rect.polygon(), rot90.polygon()):
        np.testing.assert_allclose(other.signed_distance(px, py), rect.signed_distance(px, py), rtol=0, atol=1e-12)
    assert set(rect.polygon().vertices) == set(poly.vertices) and rect.bounds() == (-0.5, 0.7, -0.2, 0.4)
    np.testing.assert_allclose(rot90.bounds(), rect.bounds(), atol=1e-12)


@pytest.mark.parametrize("margin", [0.0, 0.025, 0.3])
def test_disc_inside_is_the_squared_distance_formula(margin):
    px, py = queries(20000, seed=1)
    px = np.concatenate([px, 0.3 + (0.5 + margin) * np.cos(np.linspace(0, 7, 999))])  # on the boundary
    py = np.concatenate([py, 0.2 + (0.5 + margin) * np.sin(np.linspace(0, 7, 999))])
    disc = ob.Disc(0.3, 0.2, 0.5)
    expected = (px - 0.3) ** 2 + (py - 0.2) ** 2 < (0.5 + margin) ** 2
    assert np.array_equal(disc.inside(px, py, margin), expected)
    f32 = px.astype(np.float32), py.astype(np.float32)
    assert np.array_equal(np.asarray(disc.inside(*map(jnp.asarray, f32), margin, xp=jnp)),
                          (f32[0] - 0.3) ** 2 + (f32[1] - 0.2) ** 2 < (0.5 + margin) ** 2)
    np.testing.assert_allclose(disc.signed_distance(px, py), np.hypot(px - 0.3, py - 0.2) - 0.5)


def clearance_and_gradient(shape, px, py):
    x, y = casadi.SX.sym("x"), casadi.SX.sym("y")
    c = shape.casadi_clearance(x, y)
    f = casadi.Function("f", [x, y], [c, casadi.jacobian(c, casadi.vertcat(x, y))]).map(px.size)
    value, grad = f(px[None, :], py[None, :])
    return np.asarray(value).ravel(), np.asarray(grad).reshape(px.size, 2)


def max_turn(vertices):
    e = np.diff(np.vstack([vertices, vertices[:1]]), axis=0)
    f = np.roll(e, -1, axis=0)
    return np.max(np.abs(np.arctan2(e[:, 0] * f[:, 1] - e[:, 1] * f[:, 0], np.sum(e * f, axis=1))))


@pytest.mark.parametrize("shape", [*shapes(), ob.Disc(0.3, 0.2, 0.5)], ids=lambda s: s.kind)
def test_casadi_clearance_is_conservative_smooth_and_close(shape):
    px, py = queries(4000, seed=2)
    px, py = np.concatenate([px, [0.3]]), np.concatenate([py, [0.2]])  # the disc's centre too
    sd = shape.signed_distance(px, py)
    value, grad = clearance_and_gradient(shape, px, py)
    assert np.all(np.isfinite(value)) and np.all(np.isfinite(grad))
    near = (sd >= 0) & (sd <= 1)
    assert near.sum() > 500
    assert np.all(value[near] <= sd[near] + 1e-12)
    if isinstance(shape, ob.Disc):
        bound = np.full(px.shape, 1e-6)
    else:
        bound = math.log(len(shape.outline())) / ob.KAPPA + (1 - math.cos(max_turn(shape.outline()) / 2)) * sd
    assert np.all(sd[near] - value[near] <= bound[near] + 1e-12)
    assert np.all(value[sd < 0] <= sd[sd < 0] + 1e-12)


def test_casadi_clearance_accepts_mx_and_is_tight_beside_an_edge():
    rect = ob.Rectangle(-0.5, 0.7, -0.2, 0.4)
    x = casadi.MX.sym("x", 2)
    f = casadi.Function("f", [x], [rect.casadi_clearance(x[0], x[1])])
    value = float(f([0.1, 0.9]))  # 0.5 m above the top edge's middle
    assert 0.5 - math.log(4) / ob.KAPPA - 1e-9 <= value <= 0.5


def union_sd(px, py, shapes=DISCS):
    return np.min([s.signed_distance(px, py) for s in shapes], axis=0)


@pytest.mark.parametrize("resolution", [0.05, 0.13])
@pytest.mark.parametrize("margin", [0.0, 0.1, 0.37])
def test_occupancy_from_discs_agrees_except_near_the_boundary(resolution, margin):
    grid = ob.OccupancyGrid.from_shapes(DISCS, EXTENT, resolution)
    diag = math.hypot(*grid.cell)
    assert grid.cell[0] <= resolution and grid.cell[1] <= resolution
    px, py = queries(40000, lo=(-2.5, -2.0), hi=(2.5, 1.8), seed=3)
    sd = union_sd(px, py)
    expected = sd < margin
    if margin == 0:
        expected &= (px >= EXTENT[0]) & (px < EXTENT[1]) & (py > EXTENT[2]) & (py <= EXTENT[3])
    got = grid.inside(px, py, margin)
    assert got.dtype == bool and got.shape == px.shape
    wrong = got != expected
    assert wrong.sum() < 0.05 * px.size
    assert np.all(np.abs(sd[wrong] - margin) <= diag)


def test_occupancy_signed_distance_within_a_cell_inside_the_extent():
    grid = ob.OccupancyGrid.from_shapes(DISCS, EXTENT, 0.05)
    px, py = queries(20000, lo=EXTENT[::2], hi=EXTENT[1::2], seed=4)
    err = np.abs(grid.signed_distance(px, py) - union_sd(px, py))
    assert np.max(err) <= math.hypot(*grid.cell)
    assert grid.signed_distance(0.3, 0.2) < -0.4 and grid.signed_distance(np.array([[1.9]]), 0.0).shape == (1, 1)


def test_occupancy_signed_distance_is_exact_across_a_cell_aligned_edge():
    grid = ob.OccupancyGrid.from_shapes([ob.Rectangle(-5, 0, -5, 5)], (-1, 1, -0.6, 0.6), 0.1)  # occupied x < 0
    px, py = queries(2000, lo=(-1.2, -0.3), hi=(1.2, 0.3), seed=7)
    px = px[(px < -0.75) | (px > -0.25)]  # clear of the kinks where the top/bottom edges become the nearest
    expected = ob.Rectangle(-1, 0, -0.6, 0.6).signed_distance(px, py[:px.size])  # outside the extent is free
    np.testing.assert_allclose(grid.signed_distance(px, py[:px.size]), expected, atol=1e-9)
    full = ob.OccupancyGrid(np.ones((5, 5)), (0, 1, 0, 1))
    np.testing.assert_allclose(full.signed_distance([0.5, 0.1, 1.3], [0.5, 0.5, 0.5]), [-0.5, -0.1, 0.3], atol=1e-9)


def test_occupancy_interpolant_matches_numpy_field():
    grid = ob.OccupancyGrid.from_shapes(DISCS, EXTENT, 0.1)  # 28 rows x 40 cols: a wrong data order shows
    xs, ys = grid.centres()
    px, py = (a.ravel() for a in np.meshgrid(xs, ys))
    sd = grid.signed_distance(px, py)
    x, y = casadi.SX.sym("x"), casadi.SX.sym("y")
    c = grid.casadi_clearance(x, y)
    f = casadi.Function("f", [x, y], [c, casadi.gradient(c, casadi.vertcat(x, y))]).map(px.size)
    value, grad = (np.asarray(a) for a in f(px[None, :], py[None, :]))
    away = np.abs(union_sd(px, py)) > 2 * max(grid.cell)
    assert away.sum() > 500 and np.all(np.isfinite(grad))
    assert np.max(np.abs(value.ravel() - sd)[away]) <= min(grid.cell)
    np.testing.assert_allclose(value.ravel(), sd, atol=0.5)
    same = ob.OccupancyGrid(grid.array.copy(), grid.extent)
    assert occupancy._interpolant(grid) is occupancy._interpolant(same)  # cached
    with pytest.raises(ValueError, match=r"4 cells each way.*\(3, 5\)"):
        ob.OccupancyGrid(np.zeros((3, 5)), EXTENT).casadi_clearance(x, y)


@pytest.mark.parametrize("margin", [0.0, 0.1])
def test_occupancy_margin_is_distance_to_cells(margin):
    occ = np.zeros((4, 6), dtype=bool)
    occ[1, 2] = True  # x in [0, 1), y in [2, 3) with 1 m cells over (-2, 4, 0, 4)
    grid = ob.OccupancyGrid(occ, (-2, 4, 0, 4))
    px, py = np.array([0.5, 1.05, 1.2, 0.5, -0.08, -0.05]), np.array([2.5, 2.5, 3.1, 1.95, 3.05, 3.05])
    cell_dist = np.hypot(np.maximum(np.maximum(-px, px - 1), 0), np.maximum(np.maximum(2 - py, py - 3), 0))
    assert np.array_equal(grid.inside(px, py, margin), cell_dist < margin if margin else cell_dist == 0)
    assert grid.inside(0.5, 3.0) and not grid.inside(0.5, 2.0) and grid.inside(0.0, 2.5) and not grid.inside(1.0, 2.5)


def test_png_round_trip_keeps_orientation(tmp_path):
    occ = np.random.default_rng(5).random((6, 9)) < 0.4
    occ[0, 0], occ[-1, 0] = True, False  # top-left occupied, bottom-left free
    path = tmp_path / "map.png"
    plt.imsave(path, (~occ).astype(float), cmap="gray", vmin=0.0, vmax=1.0)  # dark = occupied
    grid = ob.OccupancyGrid.from_png(path, (0.0, 9.0, 0.0, 3.0))
    assert grid.shape == (6, 9) and np.array_equal(grid.array, occ) and grid.cell == (1.0, 0.5)
    assert grid.inside(0.5, 2.75) and not grid.inside(0.5, 0.25)  # top-left cell is row 0, col 0
    from PIL import Image
    Image.fromarray(np.where(occ, 30, 220).astype(np.uint8)).save(tmp_path / "grey.png")
    assert np.array_equal(ob.OccupancyGrid.from_png(tmp_path / "grey.png", (0, 9, 0, 3)).array, occ)
    assert not ob.OccupancyGrid.from_png(path, (0, 9, 0, 3), threshold=0.0).array.any()


def test_record_round_trip_and_tampering():
    grid = ob.OccupancyGrid.from_shapes(DISCS, EXTENT, 0.1)
    for shape in [*shapes(), *DISCS, grid, ob.OccupancyGrid(np.zeros((1, 1)), (0, 1, 0, 1))]:
        back = ob.from_record(json.loads(json.dumps(shape.record())))
        assert back == shape and hash(back) == hash(shape) and type(back) is type(shape)
    rec = grid.record()
    assert rec["kind"] == "occupancy" and rec["shape"] == [28, 40] and len(rec["digest"]) == 64
    with pytest.raises(ValueError, match="digest"):
        ob.from_record({**rec, "digest": "0" * 64})
    with pytest.raises(ValueError, match="digest"):
        ob.from_record({**rec, "extent": [-2.0, 2.0, -1.5, 1.4]})
    with pytest.raises(ValueError, match="malformed"):
        ob.from_record({**rec, "bits": "not base64!"})
    with pytest.raises(ValueError, match="'hexagon'"):
        ob.from_record({"kind": "hexagon"})
    with pytest.raises(ValueError, match="disc record must have the fields"):
        ob.from_record({"kind": "disc", "cx": 0, "cy": 0})


def test_shapes_are_frozen_hashable_and_grids_compare_by_content():
    a = ob.OccupancyGrid([[1, 0], [0, 0]], (0, 1, 0, 1))
    b = ob.OccupancyGrid(np.array([[True, False], [False, False]]), [0, 1, 0, 1])
    assert a == b and hash(a) == hash(b) and a.digest == b.digest and len({a, b, *DISCS}) == 4
    assert a != ob.OccupancyGrid([[0, 1], [0, 0]], (0, 1, 0, 1))
    assert a.digest != ob.OccupancyGrid(a.array, (0, 2, 0, 1)).digest
    assert not a.array.flags.writeable and a.outline() is None and a.bounds() == (0.0, 1.0, 0.0, 1.0)
    with pytest.raises(AttributeError):
        DISCS[0].radius = 1.0
    assert ob.Disc(0, 0, 1).outline().shape == (64, 2)


def test_as_shape_and_parse_polygons():
    assert ob.as_shape((0.5, 0.4, 0.25)) == ob.Disc(0.5, 0.4, 0.25) and ob.as_shape(DISCS[0]) is DISCS[0]
    assert ob.as_shape(np.array([1, 2, 3])) == ob.Disc(1, 2, 3)
    polys = ob.parse_polygons(" 0,0 1,0 1,1 ; 0,0 0,1 1,1 1,0")
    assert polys == (ob.Polygon([(0, 0), (1, 0), (1, 1)]), ob.Polygon([(1, 0), (1, 1), (0, 1), (0, 0)]))
    assert ob.parse_polygons("none") == () and ob.parse_polygons("") == ()


@pytest.mark.parametrize(("make", "error", "match"), [
    (lambda: ob.Polygon([(0, 0), (2, 0), (1, 0.3), (1, 2)]), ValueError, r"convex.*\[1\.0, 0\.3\]"),
    (lambda: ob.Polygon([(0, 0), (1, 0)]), ValueError, r"n >= 3.*\(1, 0\)"),
    (lambda: ob.Polygon([(0, 0), (1, 0), (float("nan"), 1)]), ValueError, "finite.*nan"),
    (lambda: ob.Polygon([(0, 0), (1, 0), (2, 0)]), ValueError, r"collinear.*\[2\.0, 0\.0\]"),
    (lambda: ob.Polygon([(0, 0), (2, 0), (0, 1), (2, 1)]), ValueError, "convex and simple"),
    (lambda: ob.Polygon([(0, 0), (2, 0), (2, 1), (0, 1)] * 2), ValueError, "repeated or collinear|simple"),
    (lambda: ob.Disc(0, 0, 0.0), ValueError, "Disc radius must be a finite positive number, got 0.0"),
    (lambda: ob.Disc(0, float("inf"), 1), ValueError, "Disc cy .* inf"),
    (lambda: ob.Rectangle(1, 0, 0, 1), ValueError, r"xmin < xmax.*x \[1\.0, 0\.0\]"),
    (lambda: ob.RotatedRectangle(0, 0, 1, -1, 0), ValueError, "height .* -1"),
    (lambda: ob.OccupancyGrid(np.zeros(5), (0, 1, 0, 1)), ValueError, r"2-D .*\(5,\)"),
    (lambda: ob.OccupancyGrid(np.full((2, 2), 0.5), (0, 1, 0, 1)), ValueError, "booleans .*float64"),
    (lambda: ob.OccupancyGrid(np.zeros((2, 2)), (0, 1, 1, 1)), ValueError, r"extent .*\(0, 1, 1, 1\)"),
    (lambda: ob.OccupancyGrid.from_png("/nonexistent/map.png", (0, 1, 0, 1)), ValueError, "'/nonexistent/map.png'"),
    (lambda: ob.OccupancyGrid.from_shapes(DISCS, EXTENT, 0), ValueError, "resolution .* 0"),
    (lambda: ob.OccupancyGrid(np.zeros((2, 2)), (0, 1, 0, 1)).inside(0, 0, -0.1), ValueError, "margin .* -0.1"),
    (lambda: ob.parse_polygons("0,0 1,0 1,1;0,0 1,0"), ValueError, "polygon '0,0 1,0' must be 'x,y x,y x,y"),
    (lambda: ob.parse_polygons("0,0 1,0 1;2"), ValueError, "polygon '0,0 1,0 1' .* two numbers"),
    (lambda: ob.parse_polygons("0,0 a,0 1,1"), ValueError, "polygon '0,0 a,0 1,1'"),
    (lambda: ob.as_shape("abc"), TypeError, "obstacle 'abc' is not a shape: expected a Disc, Rectangle"),
    (lambda: ob.as_shape((1, 2)), TypeError, r"\(1, 2\)"),
    (lambda: ob.as_shape((0, 0, -1)), ValueError, "radius .* -1"),
])
def test_bad_inputs_are_refused_by_name(make, error, match):
    with pytest.raises(error, match=match):
        make()


def test_unreadable_png_is_refused_by_name(tmp_path):
    path = tmp_path / "notes.png"
    path.write_text("not an image")
    with pytest.raises(ValueError, match="notes.png.*cannot be read"):
        ob.OccupancyGrid.from_png(path, (0, 1, 0, 1))


def decided_clearly(shape, px, py, margin):
    """Points whose answer float32 rounding cannot flip: off cell edges and away from the decision boundary."""
    if not isinstance(shape, ob.OccupancyGrid):
        return np.abs(shape.signed_distance(px, py) - margin) > 1e-4
    (xmin, _, _, ymax), (dx, dy) = shape.extent, shape.cell
    fx, fy = (px - xmin) / dx, (ymax - py) / dy
    clear = (np.abs(fx - np.round(fx)) > 1e-3) & (np.abs(fy - np.round(fy)) > 1e-3)
    return clear & (np.abs(union_sd(px, py) - margin) > 2 * math.hypot(dx, dy))


@pytest.mark.parametrize("margin", [0.0, 0.1])
def test_inside_with_jax_equals_numpy(margin):
    all_shapes = [*shapes(), DISCS[0], ob.OccupancyGrid.from_shapes(DISCS, EXTENT, 0.1)]
    px, py = (a.astype(np.float32) for a in queries(5000, seed=6))
    x, y = jnp.asarray(px), jnp.asarray(py)
    jitted = jax.jit(lambda x, y: [s.inside(x, y, margin, xp=jnp) for s in all_shapes])(x, y)
    for shape, got in zip(all_shapes, jitted, strict=True):
        ref, clear = shape.inside(px, py, margin), decided_clearly(shape, px, py, margin)
        assert isinstance(got, jax.Array) and got.dtype == bool and got.shape == px.shape
        assert clear.mean() > 0.6 and np.array_equal(np.asarray(got)[clear], ref[clear]), shape.kind
        if isinstance(shape, ob.OccupancyGrid):  # eagerly too (op by op; slow to compile, so the grid only)
            eager = shape.inside(x, y, margin, xp=jnp)
            assert isinstance(eager, jax.Array) and np.array_equal(np.asarray(eager)[clear], ref[clear])
