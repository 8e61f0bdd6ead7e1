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
"""

from __future__ import annotations

import numpy as np
import pymunk

from followset import model
from followset.mapspec import MapSpec

from .config import LidarConfig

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

    def set_state(self, x: np.ndarray, y: np.ndarray | None = None) -> None:
        """Place the robot's bodies for state x (5,) (``y``: its trailer centre, if known)."""
        x1, x2, x3, x4 = (float(v) for v in x[:4])
        if y is None:
            y = model.output(x[:5], self.spec.robot.hitch)   # eq. (3)
        self.tank_body.position = (x1, x2)
        self.tank_body.angle = x3
        self.trailer_body.position = (float(y[0]), float(y[1]))
        self.trailer_body.angle = x4
        self.space.reindex_shapes_for_body(self.tank_body)
        self.space.reindex_shapes_for_body(self.trailer_body)

    def colliding_parts(self) -> list[str]:
        """Names of the robot parts that overlap an obstacle (pymunk ``shape_query``)."""
        names = ("tank", "trailer", "hitch")
        return [n for n, s in zip(names, self.robot_shapes) if self.space.shape_query(s)]

    def collides(self) -> bool:
        return any(self.space.shape_query(s) for s in self.robot_shapes)

    def outside_workspace(self) -> bool:
        """A corner of the tank or the trailer box leaves the workspace (the boxes' pymunk BBs)."""
        (x0, x1), (y0, y1) = self.spec.workspace
        for shape in (self.tank_shape, self.trailer_shape):
            bb = shape.bb
            if bb.left < x0 or bb.right > x1 or bb.bottom < y0 or bb.top > y1:
                return True
        return False

    def lidar_ranges(self) -> np.ndarray:
        """(R,) distance [m] to the first obstacle or wall along each ray (``segment_query_first``)."""
        R = self.lidar.max_range
        out = np.full(self.lidar.n_rays, R)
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
