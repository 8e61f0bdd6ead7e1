"""The pymunk world: static obstacles and walls, the robot's shapes, collision and lidar queries.

A :class:`World` owns a fresh :class:`pymunk.Space` (build a new one at each
reset: pymunk caches contact state). The robot is kinematic: its bodies are
placed from the state x every step, pymunk never integrates anything.

Shapes (sizes from :class:`followset.robot.TankTrailer`):

* obstacles: one ``Poly`` per convex piece of each map polygon (category OBSTACLE);
* walls: the four workspace edges as ``Segment`` (category WALL, seen by lidar only);
* tank box on the tank body at (x1, x2) with angle x3;
* trailer box and the hitch segment (trailer centre -> tank centre, length ℓ,
  along x4) on the trailer body at y with angle x4.

Per-step queries take a fast path when pymunk's compiled Chipmunk bindings are there:
:func:`chipmunk_fast_path` (the only code that touches pymunk's private parts) calls the C
functions behind the public API (``cpSpaceSegmentQueryFirst`` behind
``Space.segment_query_first``, ``cpSpaceShapeQuery`` behind ``Space.shape_query``,
``cpBodySetPosition`` / ``cpBodySetAngle`` behind ``Body.position`` / ``Body.angle``) with
preallocated C structs: the public wrappers build a tuple, a ShapeFilter struct, a Vec2d, a
query-info object per call (about 3 µs of Python each, 16 rays per step). The results are
identical (``tests/test_env_geometry.py`` compares both). Without the bindings (another pymunk),
:class:`World`'s own methods answer through the public API.
The poses and ray end points live in :attr:`World.points` (on the fast path a numpy view of a C
``cpVect`` array) that :func:`trailer_env.kernels.single_step` fills.
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import numpy as np
import pymunk

from followset import model
from followset.mapspec import MapSpec

from . import kernels
from .geometry import ray_directions
from .config import LidarConfig

__all__ = ["World", "OBSTACLE", "WALL", "ROBOT", "LIDAR", "ChipmunkFastPath", "chipmunk_fast_path"]

OBSTACLE, WALL, ROBOT, LIDAR = 0b0001, 0b0010, 0b0100, 0b1000

_ROBOT_FILTER = pymunk.ShapeFilter(categories=ROBOT, mask=OBSTACLE)
_LIDAR_FILTER = pymunk.ShapeFilter(categories=LIDAR, mask=OBSTACLE | WALL)


class ChipmunkFastPath(NamedTuple):
    """What :func:`chipmunk_fast_path` gives a :class:`World`: its buffers and its per-step queries."""

    points: np.ndarray                        #: (2 + R, 2) view of the C cpVect array (poses, ray ends)
    query_info: np.ndarray                    #: (max(R, 1), k) float64 view of the cpSegmentQueryInfo array
    alpha_col: int                            #: column of query_info holding the hit fraction
    place: Callable[[float, float], None]     #: :meth:`World.place`
    collides: Callable[[], bool]              #: :meth:`World.collides`
    outside_workspace: Callable[[], bool]     #: :meth:`World.outside_workspace`
    cast_rays: Callable[[], None]             #: :meth:`World.cast_rays`


def chipmunk_fast_path(world: "World") -> ChipmunkFastPath | None:
    """The world's queries as direct calls of pymunk's compiled Chipmunk functions, or None.

    The one place that uses pymunk's private parts: its cffi bindings
    ``pymunk._chipmunk_cffi`` (stable across pymunk 6-7) and the C handles of the
    space, bodies and shapes (``Space._space``, ``Body._body``, ``Shape._shape``). It
    returns closures that do what :class:`World`'s public-API methods do, with
    preallocated C structs (same results, ``tests/test_env_geometry.py``); None when
    the bindings are missing, and the world then uses its public-API methods.
    """
    try:
        from pymunk._chipmunk_cffi import ffi, lib
    except ImportError:  # pragma: no cover
        return None
    n, n_t = world.lidar.n_rays, world.lidar.tank_rays
    vec = ffi.new("cpVect[]", 2 + n)
    points = np.frombuffer(ffi.buffer(vec), dtype=np.float64).reshape(2 + n, 2)
    size, off = ffi.sizeof("cpSegmentQueryInfo"), ffi.offsetof("cpSegmentQueryInfo", "alpha")
    if size % 8 or off % 8:  # pragma: no cover - a layout the float64 view cannot read
        return None
    info = ffi.new("cpSegmentQueryInfo[]", max(n, 1))
    query_info = np.frombuffer(ffi.buffer(info), dtype=np.float64).reshape(max(n, 1), size // 8)
    cs = world.space._space
    flt = ffi.new("cpShapeFilter *", tuple(_LIDAR_FILTER))[0]
    ray_args = [(cs, vec[0 if k < n_t else 1], vec[2 + k], 0.0, flt, info + k) for k in range(n)]
    tank_c, trailer_c = world.tank_body._body, world.trailer_body._body
    robot_c = [s._shape for s in world.robot_shapes]
    box_c = [world.tank_shape._shape, world.trailer_shape._shape]
    (x0, x1), (y0, y1) = world.spec.workspace
    set_pos, set_angle, reindex = lib.cpBodySetPosition, lib.cpBodySetAngle, lib.cpSpaceReindexShapesForBody
    shape_query, get_bb, seg_query, NULL = lib.cpSpaceShapeQuery, lib.cpShapeGetBB, lib.cpSpaceSegmentQueryFirst, \
        ffi.NULL

    def place(x3: float, x4: float) -> None:
        set_pos(tank_c, vec[0])
        set_angle(tank_c, x3)
        set_pos(trailer_c, vec[1])
        set_angle(trailer_c, x4)
        reindex(cs, tank_c)
        reindex(cs, trailer_c)

    def collides() -> bool:
        for s in robot_c:
            if shape_query(cs, s, NULL, NULL):       # cpBool: any overlap
                return True
        return False

    def outside_workspace() -> bool:
        for s in box_c:
            bb = get_bb(s)
            if bb.l < x0 or bb.r > x1 or bb.b < y0 or bb.t > y1:
                return True
        return False

    def cast_rays() -> None:
        for args in ray_args:
            seg_query(*args)

    # the closures hold vec, info and flt: the C buffers live as long as the world uses them
    return ChipmunkFastPath(points, query_info, off // 8, place, collides, outside_workspace, cast_rays)


class World:
    """pymunk space of one map with the robot in it.

    ``fast``: take :func:`chipmunk_fast_path` when pymunk's bindings allow (default); False
    answers every query through pymunk's public API (same results, slower).
    """

    def __init__(self, spec: MapSpec, lidar: LidarConfig = LidarConfig(), fast: bool = True):
        self.spec = spec
        self.lidar = lidar
        self.space = space = pymunk.Space()
        static = space.static_body
        shapes = []
        for piece in spec.convex_pieces:
            s = pymunk.Poly(static, [tuple(map(float, v)) for v in piece], radius=0.0)
            s.filter = pymunk.ShapeFilter(categories=OBSTACLE)
            shapes.append(s)
        (x0, x1), (y0, y1) = spec.workspace
        corners = [(x0, y0), (x1, y0), (x1, y1), (x0, y1)]
        for i in range(4):
            s = pymunk.Segment(static, corners[i], corners[(i + 1) % 4], 0.0)
            s.filter = pymunk.ShapeFilter(categories=WALL)
            shapes.append(s)
        space.add(*shapes)
        robot = spec.robot
        self.tank_body = pymunk.Body(body_type=pymunk.Body.KINEMATIC)
        self.trailer_body = pymunk.Body(body_type=pymunk.Body.KINEMATIC)
        self.tank_shape = pymunk.Poly.create_box(self.tank_body, robot.tank, radius=0.0)
        self.trailer_shape = pymunk.Poly.create_box(self.trailer_body, robot.trailer, radius=0.0)
        self.hitch_shape = pymunk.Segment(self.trailer_body, (0.0, 0.0), (robot.hitch, 0.0), 0.0)
        self.robot_shapes = (self.tank_shape, self.trailer_shape, self.hitch_shape)
        for s in self.robot_shapes:
            s.filter = _ROBOT_FILTER
        space.add(self.tank_body, self.trailer_body, *self.robot_shapes)
        n_t, n_r = lidar.tank_rays, lidar.trailer_rays
        self._offsets_tank = np.arange(n_t) * (2 * np.pi / max(n_t, 1))
        self._offsets_trailer = np.arange(n_r) * (2 * np.pi / max(n_r, 1))
        self.n_tank_rays = n_t
        self.ray_offsets = np.concatenate([self._offsets_tank, self._offsets_trailer])   # (R,)
        self.ray_dirs = ray_directions(self.ray_offsets)                                   # (R, 2)
        n = lidar.n_rays
        (self._x0, self._x1), (self._y0, self._y1) = spec.workspace
        fp = chipmunk_fast_path(self) if fast else None
        self.fast = fp is not None
        if fp is not None:
            #: (2 + R, 2): tank centre, trailer centre, lidar ray ends
            self.points = fp.points
            #: (R, k) float64 query results; column :attr:`alpha_col` is the hit fraction (1: no hit)
            self.query_info = fp.query_info
            self.alpha_col = fp.alpha_col
            # the per-step queries: the fast path's closures stand in for the public-API methods below
            self.place, self.collides = fp.place, fp.collides
            self.outside_workspace, self.cast_rays = fp.outside_workspace, fp.cast_rays
        else:
            self.points = np.zeros((2 + n, 2))
            self.query_info = np.ones((max(n, 1), 1))
            self.alpha_col = 0

    # ------------------------------------------------------------ copy / pickle
    # pymunk's Space and the cffi structs of the fast path cannot be pickled (gymnasium tools and
    # vector-env set-ups deepcopy envs): keep what the world is built from plus the robot's pose,
    # and rebuild the space on load. The copy answers every query as the original does (same
    # static shapes, same pose); the query buffers are refilled by each step before they are read.
    def __getstate__(self) -> dict:
        return {"spec": self.spec, "lidar": self.lidar, "fast": self.fast, "points": np.array(self.points),
                "angles": (float(self.tank_body.angle), float(self.trailer_body.angle))}

    def __setstate__(self, state: dict) -> None:
        self.__init__(state["spec"], state["lidar"], state.get("fast", True))
        self.points[:] = state["points"]
        self.place(*state["angles"])

    def set_state(self, x: np.ndarray, y: np.ndarray | None = None) -> None:
        """Place the robot's bodies for state x (5,) (``y``: its trailer centre, if known)."""
        if y is None:
            y = model.output(x[:5], self.spec.robot.hitch)   # eq. (3)
        P = self.points
        P[0, 0], P[0, 1] = float(x[0]), float(x[1])
        P[1, 0], P[1, 1] = float(y[0]), float(y[1])
        self.place(float(x[2]), float(x[3]))

    # The four per-step queries through pymunk's public API (the fast path replaces them per instance).
    def place(self, x3: float, x4: float) -> None:
        """Place the tank at :attr:`points` [0] with angle x3, the trailer at :attr:`points` [1] with angle x4."""
        P = self.points
        self.tank_body.position = (float(P[0, 0]), float(P[0, 1]))
        self.tank_body.angle = x3
        self.trailer_body.position = (float(P[1, 0]), float(P[1, 1]))
        self.trailer_body.angle = x4
        self.space.reindex_shapes_for_body(self.tank_body)
        self.space.reindex_shapes_for_body(self.trailer_body)

    def collides(self) -> bool:
        """Some robot shape overlaps an obstacle (``shape_query`` non-empty)."""
        return any(self.space.shape_query(s) for s in self.robot_shapes)

    def outside_workspace(self) -> bool:
        """A corner of the tank or the trailer box leaves the workspace (the boxes' pymunk BBs)."""
        x0, x1, y0, y1 = self._x0, self._x1, self._y0, self._y1
        for shape in (self.tank_shape, self.trailer_shape):
            bb = shape.bb
            if bb.left < x0 or bb.right > x1 or bb.bottom < y0 or bb.top > y1:
                return True
        return False

    def cast_rays(self) -> None:
        """pymunk ``segment_query_first`` along every ray of :attr:`points` into :attr:`query_info`
        (fraction 1 where nothing is hit); :attr:`points` must hold the current ray ends."""
        P, q, col = self.points, self.space.segment_query_first, self.alpha_col
        for k in range(self.lidar.n_rays):
            start = tuple(P[0] if k < self.n_tank_rays else P[1])
            hit = q(start, tuple(P[2 + k]), 0.0, _LIDAR_FILTER)
            self.query_info[k, col] = 1.0 if hit is None else hit.alpha

    def colliding_parts(self) -> list[str]:
        """Names of the robot parts that overlap an obstacle (pymunk ``shape_query``)."""
        names = ("tank", "trailer", "hitch")
        return [n for n, s in zip(names, self.robot_shapes) if self.space.shape_query(s)]

    def lidar_ranges(self) -> np.ndarray:
        """(R,) distance [m] to the first obstacle or wall along each ray (``segment_query_first``)."""
        R = self.lidar.max_range
        P = self.points
        P[0] = tuple(self.tank_body.position)
        P[1] = tuple(self.trailer_body.position)
        kernels.ray_ends(P, self.tank_body.angle, self.trailer_body.angle, self.ray_dirs, self.n_tank_rays, float(R))
        self.cast_rays()
        return self.query_info[:self.lidar.n_rays, self.alpha_col] * R

    def ray_endpoints(self, ranges: np.ndarray) -> np.ndarray:
        """(R, 2, 2) segments origin -> hit point, for rendering."""
        segs = []
        i = 0
        for body, offsets in ((self.tank_body, self._offsets_tank), (self.trailer_body, self._offsets_trailer)):
            p = np.array(body.position)
            for a in offsets:
                d = np.array([np.cos(body.angle + a), np.sin(body.angle + a)])
                segs.append([p, p + ranges[i] * d])
                i += 1
        return np.array(segs).reshape(-1, 2, 2)
