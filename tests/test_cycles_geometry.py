"""The one limit-cycle finder (followset.cycles) and the one float geometry module (followset.geometry).

The cycle is checked against what defines it (a closed orbit of ẏ = Ψ(y) that
Ψ is tangent to); the float geometry against matplotlib's point-in-polygon and
shapely's intersections and distances.
"""

import math

import numpy as np
import pytest
import shapely
from matplotlib.path import Path as MPath

from followset import cli, geometry
from followset.cycles import NoKnownCycleError, limit_cycle
from followset.fields import Loiter, SympyField, VanDerPol
from followset.maps import PAPER_OBSTACLE
from followset.robot import TankTrailer


# ------------------------------------------------------------------ limit cycle
@pytest.mark.parametrize("field", [Loiter(center=(3.0, -1.0), radius=8.0, speed=1.5),
                                   Loiter(center=(0.0, 0.0), radius=5.0, clockwise=True),
                                   VanDerPol(mu=1.0, scale=0.1), VanDerPol(mu=0.5, scale=0.5, center=(1.0, -2.0)),
                                   VanDerPol(mu=1.0, scale=0.1, speed=0.05)])
def test_cycle_is_a_closed_orbit_of_psi(field):
    pts = field.limit_cycle()
    assert np.array_equal(pts[0], field.cycle_point())
    # one period closes the orbit (up to one step: K = ceil(period / dt) + 1)
    step = np.max(np.linalg.norm(np.diff(pts, axis=0), axis=1))
    assert np.linalg.norm(pts[-1] - pts[0]) <= 1.01 * step
    # consecutive points follow Ψ (tangent, same direction of travel)
    chord = np.diff(pts, axis=0)
    v = field(0.5 * (pts[1:] + pts[:-1]))
    cos = np.sum(chord * v, axis=1) / (np.linalg.norm(chord, axis=1) * np.linalg.norm(v, axis=1))
    assert cos.min() > 0.99
    # a second period runs along the first one (a periodic orbit, not a spiral)
    again = limit_cycle(field, n_periods=2.0)
    np.testing.assert_array_equal(again[:len(pts)], pts)
    drift = geometry.distance_to_polyline(again[len(pts):], pts)
    assert drift.max() < 1e-3 * np.ptp(pts[:, 0])


def test_loiter_cycle_is_the_circle():
    f = Loiter(center=(38.0, 42.0), radius=8.0, speed=1.5, clockwise=True)
    pts = f.limit_cycle(n_periods=0.5)
    np.testing.assert_allclose(np.linalg.norm(pts - f.center, axis=1), 8.0, rtol=1e-12)
    np.testing.assert_allclose(pts[0], (46.0, 42.0))
    assert pts[1, 1] < 42.0   # clockwise: from the east point downwards
    np.testing.assert_allclose(pts[-1], (30.0, 42.0), atol=1e-9)


def test_van_der_pol_cycle_uses_center_and_is_speed_invariant():
    base = VanDerPol(mu=1.0, scale=0.1).limit_cycle()
    moved = VanDerPol(mu=1.0, scale=0.1, center=(5.0, -3.0)).limit_cycle()
    np.testing.assert_allclose(moved - (5.0, -3.0), base, atol=1e-9)
    slow = VanDerPol(mu=1.0, scale=0.1, speed=0.05).limit_cycle()   # time scaling only: same points
    np.testing.assert_allclose(slow, base, atol=1e-9)
    amp = np.max(np.abs(base[:, 0]))
    assert 19.0 < amp < 21.0   # amplitude ≈ 2 / scale


def test_no_known_cycle_for_formulas():
    f = SympyField("y2", "-(y1**2 - 1)*y2 - y1")
    assert f.cycle_point() is None
    with pytest.raises(NoKnownCycleError, match="SympyField"):
        f.limit_cycle()
    assert cli._limit_cycle_overlay(f) is None


@pytest.mark.parametrize("kw, name", [({"n_periods": 0.0}, "n_periods"), ({"n_periods": math.nan}, "n_periods"),
                                      ({"dt": -1.0}, "dt"), ({"dt": "x"}, "dt")])
def test_bad_arguments_name_the_parameter(kw, name):
    with pytest.raises(ValueError, match=name):
        VanDerPol().limit_cycle(**kw)


def test_non_finite_period_is_a_clear_error_and_no_overlay():
    f = VanDerPol(speed=1e-310)
    assert not math.isfinite(f.period)
    with pytest.raises(ValueError, match="period"):
        f.cycle_point()
    assert cli._limit_cycle_overlay(f) is None


def test_cli_overlay_draws_the_fields_cycle():
    f = VanDerPol(mu=1.0, scale=0.1, center=(5.0, -3.0))
    drawn = []

    class Ax:
        def plot(self, x, y, **kw):
            drawn.append(np.stack([x, y], axis=-1))
    cli._limit_cycle_overlay(f)(Ax())
    np.testing.assert_array_equal(drawn[0], f.limit_cycle())


def test_certificate_check_uses_the_field_cycle():
    from followset.certificate import check_cycle_in_viable

    class Empty:
        cells = np.zeros((0, 2, 2))
        box = ((0.0, 1.0), (0.0, 1.0))
    f = Loiter(center=(12.0, 12.0), radius=5.0, speed=1.0)
    out = check_cycle_in_viable(f, Empty())
    assert out["checked"] and not out["inside_V"] and out["reason"] == "V is empty"
    out = check_cycle_in_viable(SympyField("y2", "-y1"), Empty())
    assert not out["checked"] and "no known limit cycle" in out["reason"]


# ------------------------------------------------------------------ float geometry
POLYGONS = [np.array(PAPER_OBSTACLE, float), np.array(PAPER_OBSTACLE, float)[::-1],
            np.array([[0, 0], [4, 0], [4, 4], [2, 1], [0, 4]], float) * 5,      # non-convex
            np.array([[-10, -10], [-2, -10], [-2, -2], [-10, -2]], float)]


@pytest.mark.parametrize("poly", POLYGONS)
def test_points_in_polygon_matches_matplotlib_even_on_the_boundary(poly):
    rng = np.random.default_rng(1)
    g = np.linspace(-30, 30, 241)   # 0.25 m grid: many points exactly on edges and vertices
    pts = np.concatenate([np.stack(np.meshgrid(g, g), axis=-1).reshape(-1, 2), rng.uniform(-30, 30, (20000, 2))])
    got = geometry.points_in_polygon(poly, pts)
    np.testing.assert_array_equal(got, MPath(poly).contains_points(pts))
    assert 0 < got.sum() < len(pts)


@pytest.mark.parametrize("poly", POLYGONS)
def test_signed_distance_matches_shapely(poly):
    rng = np.random.default_rng(2)
    pts = rng.uniform(-30, 30, (3000, 2))
    d = geometry.signed_distance_to_polygon(pts, poly)
    sp = shapely.Polygon(poly)
    ref = np.array([sp.exterior.distance(shapely.Point(p)) for p in pts])
    inside = np.array([sp.contains(shapely.Point(p)) for p in pts])
    np.testing.assert_allclose(np.abs(d), ref, atol=1e-9)
    np.testing.assert_array_equal(d < 0, inside)
    open_line = geometry.distance_to_polyline(pts, poly)   # open: the closing edge is not part of it
    ref_line = np.array([shapely.LineString(poly).distance(shapely.Point(p)) for p in pts])
    np.testing.assert_allclose(open_line, ref_line, atol=1e-9)


def test_robot_hits_polygons_matches_shapely():
    rng = np.random.default_rng(3)
    robot = TankTrailer()
    polys = [POLYGONS[0], POLYGONS[2]]
    shp = [shapely.Polygon(p) for p in polys]
    n_hit = 0
    for _ in range(400):
        x = np.array([*rng.uniform(0, 20, 2), *rng.uniform(-np.pi, np.pi, 2), 1.0])
        hits = geometry.robot_hits_polygons(robot, x, polys)
        for name, shape in robot.parts(x).items():
            geom = shapely.LineString(shape) if len(shape) == 2 else shapely.Polygon(shape)
            assert hits[name] == any(geom.intersects(s) for s in shp), (x, name)
        n_hit += any(hits.values())
    assert 20 < n_hit < 380   # both outcomes exercised


def test_env_geometry_reexports_the_one_implementation():
    from trailer_env import geometry as env_geometry
    for name in ("separation", "sat_row", "parts_row", "collision_row", "workspace_row"):
        assert getattr(env_geometry, name) is getattr(geometry, name)
    sq = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], float)
    np.testing.assert_allclose(geometry.separation(np.stack([sq + 2.5, sq + 0.5]), sq), [1.5, -0.5])


@pytest.mark.parametrize("mu, period", [(2.0, 7.62987), (3.0, 8.85909), (10.0, 19.07837)])
def test_vanderpol_period_for_large_mu_is_the_cycle_period(mu, period):
    """Known periods of the Van der Pol cycle (the relaxation formula alone gave 3.2 s at mu = 2):
    the certificate's cycle check and the viable-set horizon take their length from it."""
    f = VanDerPol(mu=mu, scale=0.5, center=(1.0, -2.0), speed=2.0)
    assert f.period == pytest.approx(period / 2.0, rel=2e-4)
    cyc = f.limit_cycle(n_periods=1.0)
    assert np.linalg.norm(cyc[-1] - cyc[0]) < 0.05 * np.ptp(cyc[:, 0])   # one period closes the orbit
