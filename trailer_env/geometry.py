"""The env's map geometry: collision, workspace and lidar of a map (no pymunk; numpy API over numba kernels).

The single env asks pymunk (:mod:`trailer_env.world`); the native vector env
and the shield's compiled rollouts (:mod:`trailer_env.shield_kernels`) use these functions, which a test keeps consistent with
pymunk on random states. The float geometry itself (robot footprint :func:`parts_row`,
separating-axis depth :func:`sat_row` / :func:`separation`, :func:`collision_row`,
:func:`workspace_row`, point in convex pieces) lives in :mod:`followset.geometry`
and is re-exported here under the same names; this module adds the map's
precomputed arrays (:class:`MapGeometry`) and the lidar (numba kernels,
``cache=True``: :func:`lidar_row`, ``_lidar_kernel``).
"""

from __future__ import annotations

import dataclasses
import math

import numba
import numpy as np

from followset.mapspec import MapSpec
from followset import model
from followset.geometry import (collision_depth, collision_row, inside_convex_pieces, outside_workspace,
                                parts_row, polygon_normals, robot_row_params, sat_row, separation,
                                workspace_row)

from .config import LidarConfig

__all__ = ["MapGeometry", "separation", "sat_row", "parts_row", "collision_row", "workspace_row", "lidar_row",
           "ray_dir", "ray_directions"]


_JIT = dict(cache=True, nogil=True)


def ray_directions(offsets) -> np.ndarray:
    """(R, 2) (cos, sin) of the ray offsets: ray r points along heading + offsets[r] (see :func:`ray_dir`)."""
    offsets = np.asarray(offsets, dtype=float)
    return np.ascontiguousarray(np.stack([np.cos(offsets), np.sin(offsets)], axis=-1).reshape(-1, 2))


@numba.njit(**_JIT)
def ray_dir(c, s, dirs, r):
    """Unit direction of ray r for a body heading h with (c, s) = (cos h, sin h): the rotation of
    dirs[r] = (cos o_r, sin o_r) by h, i.e. (cos(h + o_r), sin(h + o_r)) (2 trig per body, not per ray)."""
    return c * dirs[r, 0] - s * dirs[r, 1], s * dirs[r, 0] + c * dirs[r, 1]


@numba.njit(**_JIT)
def _origin_terms(ox, oy, segs, max_range, work, row, near):
    """work[row + 0/1/2, s] = w0, w1, cross(w, e) for w = p_s − o, e = q_s − p_s (independent of the ray);
    near[row // 3, 1 + j] = the segments within max_range of o (with a 1e-9 relative margin),
    near[row // 3, 0] = their number. Farther segments cannot change min(t, max_range)."""
    lim = max_range * (1.0 + 1e-9) + 1e-9
    lim2 = lim * lim
    n = 0
    for s in range(segs.shape[0]):
        e0 = segs[s, 2] - segs[s, 0]
        e1 = segs[s, 3] - segs[s, 1]
        w0 = segs[s, 0] - ox
        w1 = segs[s, 1] - oy
        work[row, s] = w0
        work[row + 1, s] = w1
        work[row + 2, s] = w0 * e1 - w1 * e0
        ee = e0 * e0 + e1 * e1
        u = 0.0 if ee == 0 else min(max(-(w0 * e0 + w1 * e1) / ee, 0.0), 1.0)
        c0 = w0 + u * e0                                  # closest point of the segment − o
        c1 = w1 + u * e1
        if c0 * c0 + c1 * c1 <= lim2:
            near[row // 3, 1 + n] = s
            n += 1
    near[row // 3, 0] = n


@numba.njit(**_JIT)
def lidar_row(x0, x1, x2, x3, hitch, dirs, n_tank, segs, seg_len, max_range, nrm, noff, start, out, work, near):
    """out[r]: distance along ray r of one robot to the first segment (≤ max_range); 0 if the origin is
    inside an obstacle piece. Rays r < n_tank from the tank centre around x3, the others from the
    trailer centre around x4 (:meth:`MapGeometry.rays`); dirs = :func:`ray_directions` of the offsets.
    work: (6, S) float and near: (2, 1 + S) int scratch.

    Ray o + t·d meets segment p + u·e (e = q − p) at t = cross(w, e)/cross(d, e),
    u = cross(w, d)/cross(d, e), w = p − o: a hit if |cross(d, e)| > 1e-12·|e|, t ≥ 0, 0 ≤ u ≤ 1.
    """
    c4 = math.cos(x3)
    s4 = math.sin(x3)
    c3 = math.cos(x2)
    s3 = math.sin(x2)
    y0 = x0 - hitch * c4      # eq. (3)
    y1 = x1 - hitch * s4
    in_tank = inside_convex_pieces(x0, x1, nrm, noff, start)
    in_trailer = inside_convex_pieces(y0, y1, nrm, noff, start)
    _origin_terms(x0, x1, segs, max_range, work, 0, near)
    _origin_terms(y0, y1, segs, max_range, work, 3, near)
    for r in range(dirs.shape[0]):
        if r < n_tank:
            row = 0
            d0, d1 = ray_dir(c3, s3, dirs, r)
            if in_tank:
                out[r] = 0.0
                continue
        else:
            row = 3
            d0, d1 = ray_dir(c4, s4, dirs, r)
            if in_trailer:
                out[r] = 0.0
                continue
        t = np.inf
        o = row // 3
        for js in range(near[o, 0]):
            s = near[o, 1 + js]
            nt = work[row + 2, s]                     # cross(w, e)
            den = d0 * (segs[s, 3] - segs[s, 1]) - d1 * (segs[s, 2] - segs[s, 0])   # cross(d, e)
            if not abs(den) > 1e-12 * seg_len[s]:
                continue
            if (nt < 0) != (den < 0) and nt != 0:     # t = nt / den < 0: no hit (exact sign test)
                continue
            tt = nt / den
            if not tt < t:
                continue
            ss = (work[row, s] * d1 - work[row + 1, s] * d0) / den    # cross(w, d) / cross(d, e)
            if tt >= 0 and ss >= 0 and ss <= 1:
                t = tt
        out[r] = min(t, max_range)


@numba.njit(**_JIT)
def _lidar_kernel(x, hitch, dirs, n_tank, segs, seg_len, max_range, nrm, noff, start, out):
    work = np.empty((6, segs.shape[0]))
    near = np.empty((2, 1 + segs.shape[0]), dtype=np.int64)
    for i in range(x.shape[0]):
        lidar_row(x[i, 0], x[i, 1], x[i, 2], x[i, 3], hitch, dirs, n_tank, segs, seg_len, max_range, nrm, noff,
                  start, out[i], work, near)


@dataclasses.dataclass(frozen=True, eq=False)
class MapGeometry:
    """Precomputed numpy geometry of a map: convex pieces, their normals, lidar segments."""

    spec: MapSpec
    lidar: LidarConfig = LidarConfig()

    def __post_init__(self):
        pieces = [np.asarray(p, dtype=float) for p in self.spec.convex_pieces]
        object.__setattr__(self, "_pieces", pieces)
        object.__setattr__(self, "_piece_normals", [polygon_normals(p) for p in pieces])
        object.__setattr__(self, "_piece_bbox", np.array([[p[:, 0].min(), p[:, 0].max(), p[:, 1].min(),
                                                           p[:, 1].max()] for p in pieces]).reshape(-1, 4))
        segs = [np.concatenate([p, np.roll(p, -1, axis=0)], axis=1) for p in self.spec.obstacles]
        (x0, x1), (y0, y1) = self.spec.workspace
        corners = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])
        segs.append(np.concatenate([corners, np.roll(corners, -1, axis=0)], axis=1))
        object.__setattr__(self, "segments", np.concatenate(segs, axis=0))   # (S, 4): p, q
        object.__setattr__(self, "_seg_len", np.hypot(*(self.segments[:, 2:4] - self.segments[:, 0:2]).T))
        k_t = np.arange(self.lidar.tank_rays) * (2 * np.pi / max(self.lidar.tank_rays, 1))
        k_r = np.arange(self.lidar.trailer_rays) * (2 * np.pi / max(self.lidar.trailer_rays, 1))
        object.__setattr__(self, "_ray_offsets", (k_t, k_r))
        # flat arrays for the kernels
        r = self.spec.robot
        object.__setattr__(self, "_robot", robot_row_params(r))
        object.__setattr__(self, "_reach", float(r.bounding_radius + r.hitch))
        start = np.cumsum([0] + [len(p) for p in pieces]).astype(np.int64)
        pts = np.concatenate(pieces, axis=0) if pieces else np.zeros((0, 2))
        nrm = np.concatenate(self._piece_normals, axis=0) if pieces else np.zeros((0, 2))
        object.__setattr__(self, "_flat_pieces", (np.ascontiguousarray(pts), np.ascontiguousarray(nrm), start,
                                                  np.ascontiguousarray((nrm * pts).sum(-1))))
        object.__setattr__(self, "_dirs", ray_directions(np.concatenate([k_t, k_r])))
        object.__setattr__(self, "_ws", np.array([x0, x1, y0, y1], dtype=float))
        object.__setattr__(self, "_segs", np.ascontiguousarray(self.segments, dtype=float))

    # ------------------------------------------------------------ arrays for the kernels (read-only by contract)
    # What the compiled rows read (trailer_env.kernels.robot_geometry / lidar_geometry build their
    # named structures from these); the arrays are the geometry's own, not copies: do not modify.
    @property
    def robot_footprint(self) -> np.ndarray:
        """(5,) ℓ, tank length, tank width, trailer length, trailer width [m]."""
        return self._robot

    @property
    def reach(self) -> float:
        """[m] the whole robot lies within this distance of the tank centre (bounding radius + ℓ)."""
        return self._reach

    @property
    def piece_arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The convex obstacle pieces stacked: (points (V, 2), unit edge normals (V, 2),
        starts (K + 1,) int64 with piece j at rows starts[j]:starts[j + 1], normal·point (V,))."""
        return self._flat_pieces

    @property
    def piece_bboxes(self) -> np.ndarray:
        """(K, 4) bounding box (x0, x1, y0, y1) [m] of each convex piece."""
        return self._piece_bbox

    @property
    def workspace_box(self) -> np.ndarray:
        """(4,) the workspace (x0, x1, y0, y1) [m]."""
        return self._ws

    @property
    def lidar_segments(self) -> np.ndarray:
        """(S, 4) C-contiguous float64 :attr:`segments` (obstacle edges and walls p, q) [m]."""
        return self._segs

    @property
    def segment_lengths(self) -> np.ndarray:
        """(S,) |q − p| of each lidar segment [m]."""
        return self._seg_len

    @property
    def ray_dirs(self) -> np.ndarray:
        """(R, 2) (cos, sin) of the ray offsets from the body heading (tank rays, then trailer rays)."""
        return self._dirs

    # ------------------------------------------------------------ collisions
    def collision_depth(self, x: np.ndarray) -> np.ndarray:
        """Smallest SAT separation (N,) [m] of any robot part from any obstacle piece (< 0: overlap)."""
        pts, nrm, start, _ = self._flat_pieces
        return collision_depth(x, self._robot, self._reach, pts, nrm, start, self._piece_bbox)

    def collides(self, x: np.ndarray) -> np.ndarray:
        """(N,) bool: some part of the robot overlaps some obstacle."""
        return self.collision_depth(x) < 0.0

    def outside_workspace(self, x: np.ndarray) -> np.ndarray:
        """(N,) bool: a corner of the tank or the trailer leaves the workspace (closed box)."""
        return outside_workspace(x, self._robot, self._ws)

    # ------------------------------------------------------------ lidar
    def rays(self, x: np.ndarray):
        """Origins and unit directions (N, R, 2): tank rays (around x3) then trailer rays (around x4)."""
        x = np.atleast_2d(np.asarray(x, dtype=float))
        trailer = model.output(x, self.spec.robot.hitch)   # eq. (3)
        k_t, k_r = self._ray_offsets
        dirs = self._dirs
        h = np.concatenate([np.repeat(x[:, 2:3], len(k_t), axis=1), np.repeat(x[:, 3:4], len(k_r), axis=1)], axis=1)
        c, s = np.cos(h), np.sin(h)                                       # ray_dir: rotate (cos, sin)(offset) by h
        d = np.stack([c * dirs[:, 0] - s * dirs[:, 1], s * dirs[:, 0] + c * dirs[:, 1]], axis=-1)
        org = np.concatenate([np.repeat(x[:, None, 0:2], len(k_t), axis=1),
                              np.repeat(trailer[:, None, :], len(k_r), axis=1)], axis=1)
        return org, d

    def lidar_ranges(self, x: np.ndarray) -> np.ndarray:
        """(N, R) distance [m] along each ray to the first obstacle edge or workspace wall, ≤ max_range.

        A ray whose origin lies inside an obstacle reads 0 (as pymunk's segment query).
        """
        x = np.ascontiguousarray(np.atleast_2d(np.asarray(x, dtype=float))[:, :5])
        out = np.empty((x.shape[0], self.lidar.n_rays))
        if out.shape[1] == 0:
            return out
        _, nrm, start, noff = self._flat_pieces
        _lidar_kernel(x, float(self.spec.robot.hitch), self._dirs, self.lidar.tank_rays, self._segs, self._seg_len,
                      float(self.lidar.max_range), nrm, noff, start, out)
        return out
