"""Collision and lidar against hand-computed geometry; numpy geometry == pymunk on random states."""

import math

import numpy as np
import pytest

from followset.mapspec import MapSpec, load_map
from trailer_env.config import LidarConfig
from trailer_env.geometry import MapGeometry, separation
from trailer_env.world import World


def _box_map(obstacles):
    return MapSpec.from_dict({
        "name": "box", "workspace": [[-10, 10], [-10, 10]], "obstacles": obstacles,
        "start": {"box": [[-9, -8], [-1, 1]]}, "goals": [{"center": [8, 8], "radius": 1}],
        "field": {"type": "VanDerPol"}})


SQUARE = [[2, -1], [4, -1], [4, 1], [2, 1]]
LIDAR4 = LidarConfig(tank_rays=4, trailer_rays=4, max_range=15.0)


def _x(tank_xy, x3, x4, v=1.0):
    return np.array([tank_xy[0], tank_xy[1], x3, x4, v])


def test_lidar_hand_computed():
    spec = _box_map([SQUARE])
    x = _x((0.0, 0.0), 0.0, 0.0)               # tank at the origin, trailer at (-1, 0), both heading +x
    expected = [2.0, 10.0, 10.0, 10.0,          # tank rays 0°, 90°, 180°, 270°: square face, walls
                3.0, 10.0, 9.0, 10.0]           # trailer rays from (-1, 0)
    w = World(spec, LIDAR4)
    w.set_state(x)
    np.testing.assert_allclose(w.lidar_ranges(), expected, atol=1e-9)
    np.testing.assert_allclose(MapGeometry(spec, LIDAR4).lidar_ranges(x[None])[0], expected, atol=1e-9)


def test_lidar_oblique_and_range_cap():
    spec = _box_map([SQUARE])
    lid = LidarConfig(tank_rays=8, trailer_rays=0, max_range=5.0)
    x = _x((0.0, -3.0), math.pi / 4, math.pi / 4)   # 45° ray from (0, -3) meets the square's bottom y = -1 at x = 2
    w = World(spec, lid)
    w.set_state(x)
    r = w.lidar_ranges()
    assert r[0] == pytest.approx(2 * math.sqrt(2), abs=1e-9)
    assert r[2] == pytest.approx(5.0)             # 135°: nothing within 5 m -> max_range
    np.testing.assert_allclose(MapGeometry(spec, lid).lidar_ranges(x[None])[0], r, atol=1e-9)


@pytest.mark.parametrize("tank_x, collides, depth", [(1.4, False, 0.1), (1.6, True, -0.1)])
def test_tank_collision_hand_computed(tank_x, collides, depth):
    """Tank 1.0 m long: its front is at tank_x + 0.5; the square starts at x = 2."""
    spec = _box_map([SQUARE])
    x = _x((tank_x, 0.0), 0.0, 0.0)
    w = World(spec, LIDAR4)
    w.set_state(x)
    assert w.collides() is collides
    assert (w.colliding_parts() == ["tank"]) is collides
    g = MapGeometry(spec, LIDAR4)
    assert g.collision_depth(x[None])[0] == pytest.approx(depth, abs=1e-9)


def test_only_the_hitch_crosses_a_thin_wall():
    spec = _box_map([[[-0.02, -3], [0.02, -3], [0.02, 3], [-0.02, 3]]])
    x = _x((0.65, 0.0), 0.0, 0.0)          # tank spans [0.15, 1.15], trailer [-0.65, -0.05]
    w = World(spec, LIDAR4)
    w.set_state(x)
    assert w.colliding_parts() == ["hitch"]
    assert MapGeometry(spec, LIDAR4).collides(x[None])[0]


def test_trailer_collision_rotated():
    spec = _box_map([SQUARE])
    # trailer heading 90°: trailer centre 1 m below the tank; put the trailer into the square
    x = _x((3.0, 1.9), 0.0, math.pi / 2)   # trailer at (3, 0.9) inside, tank at (3, 1.9) spans y [1.6, 2.2]
    w = World(spec, LIDAR4)
    w.set_state(x)
    assert set(w.colliding_parts()) == {"trailer", "hitch"}


def test_workspace_violation():
    spec = _box_map([SQUARE])
    g, w = MapGeometry(spec, LIDAR4), World(spec, LIDAR4)
    inside = _x((9.4, 0.0), 0.0, 0.0)       # tank front at 9.9
    outside = _x((9.6, 0.0), 0.0, 0.0)      # tank front at 10.1
    assert not g.outside_workspace(inside[None])[0]
    assert g.outside_workspace(outside[None])[0]
    w.set_state(inside)
    assert not w.outside_workspace()
    w.set_state(outside)
    assert w.outside_workspace()


def test_separation_sat():
    sq = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], dtype=float)
    P = np.array([sq + [2.5, 0.0], sq + [0.5, 0.5]])
    np.testing.assert_allclose(separation(P, sq), [1.5, -0.5])
    seg = np.array([[[-1.0, 0.5], [2.0, 0.5]], [[-1.0, 2.0], [2.0, 3.0]]])
    s = separation(seg, sq)
    assert s[0] < 0 and s[1] > 0


@pytest.mark.parametrize("name", ["harbor", "islands:4"])
def test_numpy_geometry_matches_pymunk(name):
    """Random states over the whole workspace: same collision verdicts and lidar ranges."""
    spec = load_map(name)
    lid = LidarConfig(tank_rays=6, trailer_rays=6, max_range=12.0)
    g, w = MapGeometry(spec, lid), World(spec, lid)
    rng = np.random.default_rng(7)
    (x0, x1), (y0, y1) = spec.workspace
    n = 400
    xs = np.stack([rng.uniform(x0, x1, n), rng.uniform(y0, y1, n), rng.uniform(-np.pi, np.pi, n),
                   rng.uniform(-np.pi, np.pi, n), np.ones(n)], axis=1)
    depth = g.collision_depth(xs)
    ranges = g.lidar_ranges(xs)
    outside = g.outside_workspace(xs)
    n_hit = 0
    for i in range(n):
        w.set_state(xs[i])
        assert w.outside_workspace() == outside[i]
        if abs(depth[i]) > 1e-6:
            assert w.collides() == (depth[i] < 0), (i, depth[i])
            n_hit += depth[i] < 0
        if depth[i] > 1e-6:
            np.testing.assert_allclose(w.lidar_ranges(), ranges[i], atol=1e-7)
    assert 10 < n_hit < n - 10       # both verdicts exercised
    assert 0 < outside.sum() < n


@pytest.mark.parametrize("name", ["harbor", "islands:4"])
def test_world_fast_path_equals_public_pymunk_api(name):
    """World's direct Chipmunk calls give exactly what pymunk's public API gives (rays, overlaps, BBs)."""
    import pymunk
    from trailer_env.world import _LIDAR_FILTER
    spec = load_map(name)
    lid = LidarConfig(tank_rays=5, trailer_rays=7, max_range=12.0)
    w = World(spec, lid)
    assert w.fast
    rng = np.random.default_rng(3)
    (x0, x1), (y0, y1) = spec.workspace
    n_hit = n_ray_hit = 0
    for _ in range(300):
        x = np.array([rng.uniform(x0, x1), rng.uniform(y0, y1), rng.uniform(-4, 4), rng.uniform(-4, 4), 1.0])
        w.set_state(x)
        assert tuple(w.tank_body.position) == (x[0], x[1]) and w.tank_body.angle == x[2]
        ranges = w.lidar_ranges()
        P = w.points
        for k in range(lid.n_rays):
            start = tuple(P[0] if k < lid.tank_rays else P[1])
            hit = w.space.segment_query_first(start, tuple(P[2 + k]), 0.0, _LIDAR_FILTER)
            expect = lid.max_range if hit is None else hit.alpha * lid.max_range
            assert ranges[k] == expect
            n_ray_hit += hit is not None
        public = any(w.space.shape_query(s) for s in w.robot_shapes)
        assert w.collides() == public
        n_hit += public
        bb_out = any(s.bb.left < x0 or s.bb.right > x1 or s.bb.bottom < y0 or s.bb.top > y1
                     for s in (w.tank_shape, w.trailer_shape))
        assert w.outside_workspace() == bb_out
        assert isinstance(w.space, pymunk.Space)
    assert 0 < n_hit < 300 and n_ray_hit > 0
