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

Per-step calls go straight to pymunk's compiled Chipmunk functions
(``pymunk._chipmunk_cffi.lib``: ``cpSpaceSegmentQueryFirst``, the function behind
``Space.segment_query_first``, ``cpSpaceShapeQuery`` behind ``Space.shape_query``,
``cpBodySetPosition`` / ``cpBodySetAngle`` behind ``Body.position`` / ``Body.angle``)
with preallocated C structs: the public wrappers build a tuple, a ShapeFilter
struct, a Vec2d, a query-info object per call (about 3 µs of Python each, 16
rays per step). The results are identical (``tests/test_env_geometry.py``).
The poses and ray end points live in :attr:`World.points`, a numpy view of a C
``cpVect`` array that :func:`trailer_env.kernels.single_step` fills.
"""

from __future__ import annotations

import numpy as np
import pymunk

from followset import model
from followset.mapspec import MapSpec

from . import kernels
from .geometry import ray_directions
from .config import LidarConfig

try:   # pymunk's compiled Chipmunk bindings (stable across pymunk 6-7); the public API is the fallback
    from pymunk._chipmunk_cffi import ffi as _ffi, lib as _lib
except ImportError:  # pragma: no cover
    _ffi = _lib = None

__all__ = ["World", "OBSTACLE", "WALL", "ROBOT", "LIDAR"]

OBSTACLE, WALL, ROBOT, LIDAR = 0b0001, 0b0010, 0b0100, 0b1000

_ROBOT_FILTER = pymunk.ShapeFilter(categories=ROBOT, mask=OBSTACLE)
_LIDAR_FILTER = pymunk.ShapeFilter(categories=LIDAR, mask=OBSTACLE | WALL)


class World:
    """pymunk space of one map with the robot in it."""

    def __init__(self, spec: MapSpec, lidar: LidarConfig = LidarConfig()):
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
        self.fast = _lib is not None
        if self.fast:
            #: (2 + R, 2): tank centre, trailer centre, lidar ray ends (numpy view of C cpVect[2 + R])
            self._vec = _ffi.new("cpVect[]", 2 + n)
            self.points = np.frombuffer(_ffi.buffer(self._vec), dtype=np.float64).reshape(2 + n, 2)
            size, off = _ffi.sizeof("cpSegmentQueryInfo"), _ffi.offsetof("cpSegmentQueryInfo", "alpha")
            assert size % 8 == 0 and off % 8 == 0
            self._info = _ffi.new("cpSegmentQueryInfo[]", max(n, 1))
            #: (R, size/8) float64 view of the query results; column :attr:`alpha_col` is the hit fraction
            self.query_info = np.frombuffer(_ffi.buffer(self._info), dtype=np.float64).reshape(max(n, 1), size // 8)
            self.alpha_col = off // 8
            cs = self._cspace = space._space
            flt = _ffi.new("cpShapeFilter *", tuple(_LIDAR_FILTER))[0]
            vec, info = self._vec, self._info
            self._ray_args = [(cs, vec[0 if k < n_t else 1], vec[2 + k], 0.0, flt, info + k) for k in range(n)]
            self._tank_c, self._trailer_c = self.tank_body._body, self.trailer_body._body
            self._robot_c = [s._shape for s in self.robot_shapes]
            self._box_c = [self.tank_shape._shape, self.trailer_shape._shape]
        else:  # pragma: no cover
            self.points = np.zeros((2 + n, 2))

    # ------------------------------------------------------------ copy / pickle
    # pymunk's Space and the cffi structs of the fast path cannot be pickled (gymnasium tools and
    # vector-env set-ups deepcopy envs): keep what the world is built from plus the robot's pose,
    # and rebuild the space on load. The copy answers every query as the original does (same
    # static shapes, same pose); the query buffers are refilled by each step before they are read.
    def __getstate__(self) -> dict:
        return {"spec": self.spec, "lidar": self.lidar, "points": np.array(self.points),
                "angles": (float(self.tank_body.angle), float(self.trailer_body.angle))}

    def __setstate__(self, state: dict) -> None:
        self.__init__(state["spec"], state["lidar"])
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

    def place(self, x3: float, x4: float) -> None:
        """Place the tank at :attr:`points` [0] with angle x3, the trailer at :attr:`points` [1] with angle x4."""
        if self.fast:
            lib, vec = _lib, self._vec
            lib.cpBodySetPosition(self._tank_c, vec[0])
            lib.cpBodySetAngle(self._tank_c, x3)
            lib.cpBodySetPosition(self._trailer_c, vec[1])
            lib.cpBodySetAngle(self._trailer_c, x4)
            lib.cpSpaceReindexShapesForBody(self._cspace, self._tank_c)
            lib.cpSpaceReindexShapesForBody(self._cspace, self._trailer_c)
            return
        P = self.points  # pragma: no cover
        self.tank_body.position = (float(P[0, 0]), float(P[0, 1]))
        self.tank_body.angle = x3
        self.trailer_body.position = (float(P[1, 0]), float(P[1, 1]))
        self.trailer_body.angle = x4
        self.space.reindex_shapes_for_body(self.tank_body)
        self.space.reindex_shapes_for_body(self.trailer_body)

    def colliding_parts(self) -> list[str]:
        """Names of the robot parts that overlap an obstacle (pymunk ``shape_query``)."""
        names = ("tank", "trailer", "hitch")
        return [n for n, s in zip(names, self.robot_shapes) if self.space.shape_query(s)]

    def collides(self) -> bool:
        """Some robot shape overlaps an obstacle (``shape_query`` non-empty)."""
        if self.fast:
            q, cs, NULL = _lib.cpSpaceShapeQuery, self._cspace, _ffi.NULL
            for s in self._robot_c:
                if q(cs, s, NULL, NULL):       # cpBool: any overlap
                    return True
            return False
        return any(self.space.shape_query(s) for s in self.robot_shapes)  # pragma: no cover

    def outside_workspace(self) -> bool:
        """A corner of the tank or the trailer box leaves the workspace (the boxes' pymunk BBs)."""
        x0, x1, y0, y1 = self._x0, self._x1, self._y0, self._y1
        if self.fast:
            for s in self._box_c:
                bb = _lib.cpShapeGetBB(s)
                if bb.l < x0 or bb.r > x1 or bb.b < y0 or bb.t > y1:
                    return True
            return False
        for shape in (self.tank_shape, self.trailer_shape):  # pragma: no cover
            bb = shape.bb
            if bb.left < x0 or bb.right > x1 or bb.bottom < y0 or bb.top > y1:
                return True
        return False

    def cast_rays(self) -> None:
        """pymunk ``segment_query_first`` along every ray of :attr:`points` into :attr:`query_info`
        (fraction 1 where nothing is hit); :attr:`points` must hold the current ray ends."""
        q = _lib.cpSpaceSegmentQueryFirst
        for args in self._ray_args:
            q(*args)

    def lidar_ranges(self) -> np.ndarray:
        """(R,) distance [m] to the first obstacle or wall along each ray (``segment_query_first``)."""
        R = self.lidar.max_range
        if self.fast:
            P = self.points
            P[0] = tuple(self.tank_body.position)
            P[1] = tuple(self.trailer_body.position)
            kernels.ray_ends(P, self.tank_body.angle, self.trailer_body.angle, self.ray_dirs,
                             self.n_tank_rays, float(R))
            self.cast_rays()
            return self.query_info[:self.lidar.n_rays, self.alpha_col] * R
        out = np.full(self.lidar.n_rays, R)  # pragma: no cover
        q = self.space.segment_query_first
        i = 0
        for body, offsets in ((self.tank_body, self._offsets_tank), (self.trailer_body, self._offsets_trailer)):
            if not len(offsets):
                continue
            px, py = body.position
            ang = body.angle + offsets
            ends = np.stack([px + R * np.cos(ang), py + R * np.sin(ang)], axis=1).tolist()
            for end in ends:
                hit = q((px, py), end, 0.0, _LIDAR_FILTER)
                if hit is not None:
                    out[i] = hit.alpha * R
                i += 1
        return out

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
