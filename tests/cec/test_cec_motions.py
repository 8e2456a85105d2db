"""The CEC's NLP is built from the problem's own motion: its dynamics equal the numpy motion."""

from __future__ import annotations

import numpy as np
import pytest

from cec.nlp import error_step_function
from gpi_jax import Problem
from gpi_jax import problem as pb

MOTIONS = {
    "unicycle": {},
    "unicycle_exact": {},
    "bicycle": {"w_bounds": (-0.5, 0.5), "wheelbase": 0.4},
    "dubins": {"speed": 0.6},
    "user": {"motion": lambda th, u1, u2, dt, xp: (dt * u1 * xp.cos(th + 0.1 * u2), dt * u1 * xp.sin(th),
                                                   dt * u2 * (1.0 + 0.2 * u1))},
}


@pytest.mark.parametrize("name", list(MOTIONS))
def test_the_nlp_dynamics_equal_the_numpy_motion(name):
    kw = dict(MOTIONS[name])
    p = Problem(**({"motion": name} if name != "user" else {}), **kw)
    f = error_step_function(p)
    rng = np.random.default_rng(5)
    lo, hi = np.array([p.v_bounds[0], p.w_bounds[0]]), np.array([p.v_bounds[1], p.w_bounds[1]])
    for _ in range(40):
        e = rng.uniform(-1, 1, 3) * (1, 1, 3)
        u = rng.uniform(lo, hi)
        if rng.random() < 0.25:
            u[1] = rng.choice([0.0, 1e-7, -3e-5])  # the exact unicycle's arc near a straight line
        r0, r1 = rng.uniform(-2, 2, 3), rng.uniform(-2, 2, 3)
        got = np.asarray(f(e, u, r0, r1), dtype=float).ravel()
        d = pb.error_displacement(p, e[2], u[0], u[1], tuple(r0), tuple(r1))
        want = e + np.asarray(d, dtype=float)
        np.testing.assert_allclose(got, want, rtol=1e-14, atol=1e-14)


def test_the_exact_unicycle_follows_its_arc():
    p = Problem(motion="unicycle_exact")
    v, w, th = 0.8, 0.9, 0.4
    x, y, t = pb.motion(p, 0.0, 0.0, th, v, w)
    # the arc of radius v / w about the centre to the robot's left
    cx, cy = -v / w * np.sin(th), v / w * np.cos(th)
    assert np.hypot(x - cx, y - cy) == pytest.approx(v / w, rel=1e-12)
    assert t == pytest.approx(th + p.dt * w)
    assert np.arctan2(y - cy, x - cx) - np.arctan2(-cy, -cx) == pytest.approx(p.dt * w)
    straight = pb.motion(p, 0.0, 0.0, th, v, 0.0)
    assert straight[0] == pytest.approx(p.dt * v * np.cos(th), rel=1e-15)


def test_the_bicycle_turns_by_its_wheelbase():
    p = Problem(motion="bicycle", wheelbase=0.4, w_bounds=(-0.5, 0.5))
    _, _, t = pb.motion(p, 0.0, 0.0, 0.0, 0.8, 0.3)
    assert t == pytest.approx(p.dt * 0.8 * np.tan(0.3) / 0.4, rel=1e-15)
    with pytest.raises(ValueError, match="steering angle"):
        Problem(motion="bicycle", w_bounds=(-2.0, 2.0))
    with pytest.raises(ValueError, match="motion must be one of"):
        Problem(motion="tank")


def test_the_cec_keeps_clear_of_an_occupancy_map_and_of_polygons():
    from cec import CECController
    from gpi_jax.control.simulate import p_controller, run_course
    from gpi_jax.problem.obstacles import Disc, OccupancyGrid, Polygon

    # the default course's discs as a 3 cm map, and a triangle beside the reference's start
    drawn = OccupancyGrid.from_shapes((Disc(-2.0, -2.0, 0.5), Disc(1.0, 2.0, 0.5)), (-3.0, 3.0, -3.0, 3.0), 0.03)
    p = Problem(obstacles=(drawn, Polygon(((2.3, 0.4), (2.9, 0.4), (2.6, 1.0)))))
    run = run_course(p, CECController(p), steps=120)
    assert run.error is None and run.metrics["collisions"] == 0
    assert run.metrics["C"] < 0.5 * run_course(p, p_controller(p), steps=120).metrics["C"]  # it tracks
    # the plan's obstacle constraints are built from the map's interpolant and the polygon's clearance
    far = [ob.signed_distance(run.states[:, 0], run.states[:, 1]).min() for ob in p.obstacles]
    assert min(far) > 0
