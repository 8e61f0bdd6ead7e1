"""Batched geometry: collision, workspace and lidar (no pymunk; numpy API over numba kernels).

The single env asks pymunk (:mod:`trailer_env.world`); the native vector env
and the shield's compiled rollouts (:mod:`trailer_env.shield_kernels`) use these functions, which a test keeps consistent with
pymunk on random states. Robot shapes come from
:func:`followset.robot.corners_row` (what :meth:`followset.robot.TankTrailer.parts`
returns). The per-robot loops are numba kernels (``cache=True``) over the
leading batch axis: :func:`sat_row` (separating-axis test), :func:`parts_row`,
``_collision_kernel``, ``_workspace_kernel``, ``_lidar_kernel``.
"""

from __future__ import annotations

import dataclasses
import math

import numba
import numpy as np

from followset.mapspec import MapSpec
from followset import model
from followset.robot import corners_row

from .config import LidarConfig

__all__ = ["MapGeometry", "separation"]


def _normals(P: np.ndarray) -> np.ndarray:
    """Unit outward-ish edge normals (..., m, 2) of polygons (..., m, 2) (m = 2: the segment normal)."""
    e = np.roll(P, -1, axis=-2) - P
    n = np.stack([e[..., 1], -e[..., 0]], axis=-1)
    return n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-300)


_JIT = dict(cache=True, nogil=True)


# _nrt=False: takes arrays but allocates none, so a call does no reference counting
# (~100 ns per call saved in the shield's rollouts, which call these millions of times).
@numba.njit(**_JIT, _nrt=False)
def _edge_normals(P, j, m, out):
    """out[j:j+m] = unit normals (e1, −e0)/|e| of the edges e = P[j+(a+1)%m] − P[j+a] (as :func:`_normals`)."""
    for a in range(m):
        b = j + (a + 1) % m
        e0 = P[b, 0] - P[j + a, 0]
        e1 = P[b, 1] - P[j + a, 1]
        nn = max(math.sqrt(e0 * e0 + e1 * e1), 1e-300)
        out[j + a, 0] = e1 / nn
        out[j + a, 1] = -e0 / nn


@numba.njit(**_JIT, _nrt=False)
def _gap(N, na, m_axes, A, ia, na_pts, B, ib, nb_pts):
    """max over the axes N[na:na+m_axes] of the gap between point sets A[ia:ia+na_pts] and B[ib:ib+nb_pts]."""
    g = -np.inf
    for a in range(na, na + m_axes):
        n0, n1 = N[a, 0], N[a, 1]
        amin, amax = np.inf, -np.inf
        for v in range(ia, ia + na_pts):
            p = n0 * A[v, 0] + n1 * A[v, 1]
            amin = min(amin, p)
            amax = max(amax, p)
        bmin, bmax = np.inf, -np.inf
        for v in range(ib, ib + nb_pts):
            p = n0 * B[v, 0] + n1 * B[v, 1]
            bmin = min(bmin, p)
            bmax = max(bmax, p)
        g = max(g, max(bmin - amax, amin - bmax))
    return g


@numba.njit(**_JIT, _nrt=False)
def sat_row(P, Pn, ip, m, Q, Qn, iq, k):
    """Signed SAT separation of convex P[ip:ip+m] (normals Pn, same rows) and Q[iq:iq+k] (normals Qn).

    Axes: P's m edge normals (a segment, m = 2, has two opposite ones) and Q's k.
    """
    return max(_gap(Pn, ip, m, P, ip, m, Q, iq, k), _gap(Qn, iq, k, Q, iq, k, P, ip, m))


@numba.njit("void(float64[:, :, ::1], float64[:, ::1], float64[:, ::1], float64[::1])", **_JIT)
def _separation_kernel(P, Q, Qn, out):
    m = P.shape[1]
    Pn = np.empty((m, 2))
    for i in range(P.shape[0]):
        _edge_normals(P[i], 0, m, Pn)
        out[i] = sat_row(P[i], Pn, 0, m, Q, Qn, 0, Q.shape[0])


def separation(P: np.ndarray, Q: np.ndarray, Qn: np.ndarray | None = None) -> np.ndarray:
    """Signed SAT separation (N,) between convex P (N, m, 2) and one convex polygon Q (k, 2).

    > 0: the largest gap [m] along a candidate axis (disjoint); < 0: minus the
    smallest overlap over all axes (penetration depth). Axes: the edge normals
    of P (a segment, m = 2, has one) and of Q. (:func:`sat_row` per row.)
    """
    Q = np.ascontiguousarray(Q, dtype=float)
    Qn = _normals(Q) if Qn is None else Qn
    P = np.asarray(P, dtype=float)
    lead = P.shape[:-2]
    P = np.ascontiguousarray(P.reshape(-1, *P.shape[-2:]))
    out = np.empty(P.shape[0])
    _separation_kernel(P, Q, np.ascontiguousarray(Qn, dtype=float), out)
    return out.reshape(lead)


@numba.njit(**_JIT, _nrt=False)
def parts_row(x0, x1, x2, x3, hitch, tank_l, tank_w, trailer_l, trailer_w, P):
    """P (10, 2) = tank corners 0-3, trailer corners 4-7, hitch segment 8-9 (trailer centre, tank centre),
    as :meth:`followset.robot.TankTrailer.parts`."""
    y0 = x0 - hitch * math.cos(x3)             # eq. (3)
    y1 = x1 - hitch * math.sin(x3)
    corners_row(x0, x1, x2, tank_l, tank_w, P, 0)
    corners_row(y0, y1, x3, trailer_l, trailer_w, P, 4)
    P[8, 0], P[8, 1], P[9, 0], P[9, 1] = y0, y1, x0, x1


@numba.njit(**_JIT, _nrt=False)
def collision_row(x0, x1, x2, x3, robot, reach, pts, nrm, start, bbox, P, Pn):
    """Min SAT separation of one robot's parts from the pieces near it (inf if none); robot = (ℓ, tl, tw, rl, rw).
    P, Pn: (10, 2) work arrays (P holds :func:`parts_row` on return)."""
    parts_row(x0, x1, x2, x3, robot[0], robot[1], robot[2], robot[3], robot[4], P)
    _edge_normals(P, 0, 4, Pn)
    _edge_normals(P, 4, 4, Pn)
    _edge_normals(P, 8, 2, Pn)
    best = np.inf
    for j in range(bbox.shape[0]):
        if not (x0 + reach >= bbox[j, 0] and x0 - reach <= bbox[j, 1] and x1 + reach >= bbox[j, 2]
                and x1 - reach <= bbox[j, 3]):
            continue
        q0, k = start[j], start[j + 1] - start[j]
        best = min(best, sat_row(P, Pn, 0, 4, pts, nrm, q0, k))
        best = min(best, sat_row(P, Pn, 4, 4, pts, nrm, q0, k))
        best = min(best, sat_row(P, Pn, 8, 2, pts, nrm, q0, k))
    return best


@numba.njit(**_JIT, _nrt=False)
def workspace_row(P, ws):
    """A tank or trailer corner of P (:func:`parts_row`) is outside the closed box ws = (x0, x1, y0, y1)."""
    for v in range(8):
        if P[v, 0] < ws[0] or P[v, 0] > ws[1] or P[v, 1] < ws[2] or P[v, 1] > ws[3]:
            return True
    return False


@numba.njit(**_JIT)
def _collision_kernel(x, robot, reach, pts, nrm, start, bbox, out):
    P = np.empty((10, 2))
    Pn = np.empty((10, 2))
    for i in range(x.shape[0]):
        out[i] = collision_row(x[i, 0], x[i, 1], x[i, 2], x[i, 3], robot, reach, pts, nrm, start, bbox, P, Pn)


@numba.njit(**_JIT)
def _workspace_kernel(x, robot, ws, out):
    P = np.empty((10, 2))
    for i in range(x.shape[0]):
        parts_row(x[i, 0], x[i, 1], x[i, 2], x[i, 3], robot[0], robot[1], robot[2], robot[3], robot[4], P)
        out[i] = workspace_row(P, ws)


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
def _inside_any(ox, oy, nrm, noff, start):
    """(ox, oy) strictly inside some obstacle piece j (n·o − n·q < 0 on all its edges)."""
    for j in range(start.shape[0] - 1):
        inside = True
        for a in range(start[j], start[j + 1]):
            if not (nrm[a, 0] * ox + nrm[a, 1] * oy - noff[a] < 0):
                inside = False
                break
        if inside:
            return True
    return False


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
    in_tank = _inside_any(x0, x1, nrm, noff, start)
    in_trailer = _inside_any(y0, y1, nrm, noff, start)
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
        object.__setattr__(self, "_piece_normals", [_normals(p) for p in pieces])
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
        object.__setattr__(self, "_robot", np.array([r.hitch, *r.tank, *r.trailer], dtype=float))
        object.__setattr__(self, "_reach", float(r.bounding_radius + r.hitch))
        start = np.cumsum([0] + [len(p) for p in pieces]).astype(np.int64)
        pts = np.concatenate(pieces, axis=0) if pieces else np.zeros((0, 2))
        nrm = np.concatenate(self._piece_normals, axis=0) if pieces else np.zeros((0, 2))
        object.__setattr__(self, "_flat_pieces", (np.ascontiguousarray(pts), np.ascontiguousarray(nrm), start,
                                                  np.ascontiguousarray((nrm * pts).sum(-1))))
        object.__setattr__(self, "_dirs", ray_directions(np.concatenate([k_t, k_r])))
        object.__setattr__(self, "_ws", np.array([x0, x1, y0, y1], dtype=float))
        object.__setattr__(self, "_segs", np.ascontiguousarray(self.segments, dtype=float))

    # ------------------------------------------------------------ collisions
    def collision_depth(self, x: np.ndarray) -> np.ndarray:
        """Smallest SAT separation (N,) [m] of any robot part from any obstacle piece (< 0: overlap)."""
        x = np.ascontiguousarray(np.atleast_2d(np.asarray(x, dtype=float))[:, :5])
        out = np.empty(x.shape[0])
        pts, nrm, start, _ = self._flat_pieces
        _collision_kernel(x, self._robot, self._reach, pts, nrm, start, self._piece_bbox, out)
        return out

    def collides(self, x: np.ndarray) -> np.ndarray:
        """(N,) bool: some part of the robot overlaps some obstacle."""
        return self.collision_depth(x) < 0.0

    def outside_workspace(self, x: np.ndarray) -> np.ndarray:
        """(N,) bool: a corner of the tank or the trailer leaves the workspace (closed box)."""
        x = np.ascontiguousarray(np.atleast_2d(np.asarray(x, dtype=float))[:, :5])
        out = np.empty(x.shape[0], dtype=bool)
        _workspace_kernel(x, self._robot, self._ws, out)
        return out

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
