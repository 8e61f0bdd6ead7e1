"""Float geometry of maps and robot footprints: the one implementation (no pymunk, no intervals).

Used by the env's map geometry (:mod:`trailer_env.geometry`), the shield's
compiled rollouts (:mod:`trailer_env.shield_kernels`, through
:func:`collision_row` / :func:`workspace_row`) and the paper's figures
(:mod:`followset.paper`). Tests keep it consistent with pymunk
(``tests/test_env_geometry.py``, ``tests/test_shield.py``) and shapely.

* robot footprint from the state: :func:`parts_row` (tank corners, trailer
  corners, hitch segment; as :meth:`followset.robot.TankTrailer.parts`, eq. (3));
* convex collision depth: :func:`sat_row` / :func:`separation` (separating axes),
  :func:`collision_row` (one robot against a map's convex pieces) and the
  batched :func:`collision_depth`;
* the workspace test: :func:`workspace_row` / :func:`outside_workspace`;
* point in polygon: :func:`inside_convex_pieces` (numba, strict) and
  :func:`points_in_polygon` (numpy, any simple polygon, even-odd rule);
* segment distance: :func:`distance_to_segments`, :func:`distance_to_polyline`,
  :func:`signed_distance_to_polygon`;
* exact float intersection of arbitrary (not only convex) shapes:
  :func:`segments_cross`, :func:`shapes_intersect`, :func:`robot_hits_polygons`.

The per-robot loops are numba kernels (``cache=True``). Robot parameters for the
kernels are the flat array ``robot = (ℓ, tank length, tank width, trailer length,
trailer width)`` (:func:`robot_row_params`); a map's convex pieces are flattened
as in :class:`trailer_env.geometry.MapGeometry` (:func:`collision_depth`).
"""

from __future__ import annotations

import math

import numba
import numpy as np

from .robot import corners_row

__all__ = ["polygon_normals", "edge_normals", "sat_row", "separation", "parts_row", "collision_row",
           "workspace_row", "collision_kernel", "workspace_kernel", "collision_depth", "outside_workspace",
           "inside_convex_pieces", "robot_row_params", "points_in_polygon",
           "distance_to_segments", "distance_to_polyline", "signed_distance_to_polygon", "segments_cross",
           "shapes_intersect", "robot_hits_polygons"]

_JIT = dict(cache=True, nogil=True)


def polygon_normals(P: np.ndarray) -> np.ndarray:
    """Unit outward-ish edge normals (..., m, 2) of polygons (..., m, 2) (m = 2: the segment normal)."""
    e = np.roll(P, -1, axis=-2) - P
    n = np.stack([e[..., 1], -e[..., 0]], axis=-1)
    return n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-300)


# _nrt=False: takes arrays but allocates none, so a call does no reference counting
# (~100 ns per call saved in the shield's rollouts, which call these millions of times).
@numba.njit(**_JIT, _nrt=False)
def edge_normals(P, j, m, out):
    """out[j:j+m] = unit normals (e1, −e0)/|e| of the edges e = P[j+(a+1)%m] − P[j+a] (as :func:`polygon_normals`)."""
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
        edge_normals(P[i], 0, m, Pn)
        out[i] = sat_row(P[i], Pn, 0, m, Q, Qn, 0, Q.shape[0])


def separation(P: np.ndarray, Q: np.ndarray, Qn: np.ndarray | None = None) -> np.ndarray:
    """Signed SAT separation (N,) between convex P (N, m, 2) and one convex polygon Q (k, 2).

    > 0: the largest gap [m] along a candidate axis (disjoint); < 0: minus the
    smallest overlap over all axes (penetration depth). Axes: the edge normals
    of P (a segment, m = 2, has one) and of Q. (:func:`sat_row` per row.)
    """
    Q = np.ascontiguousarray(Q, dtype=float)
    Qn = polygon_normals(Q) if Qn is None else Qn
    P = np.asarray(P, dtype=float)
    lead = P.shape[:-2]
    P = np.ascontiguousarray(P.reshape(-1, *P.shape[-2:]))
    out = np.empty(P.shape[0])
    _separation_kernel(P, Q, np.ascontiguousarray(Qn, dtype=float), out)
    return out.reshape(lead)


# ------------------------------------------------------------------ robot footprint
def robot_row_params(robot) -> np.ndarray:
    """The kernels' flat robot parameters (ℓ, tank length, tank width, trailer length, trailer width)
    of a :class:`followset.robot.TankTrailer`."""
    return np.array([robot.hitch, *robot.tank, *robot.trailer], dtype=float)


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
    edge_normals(P, 0, 4, Pn)
    edge_normals(P, 4, 4, Pn)
    edge_normals(P, 8, 2, Pn)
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
def collision_kernel(x, robot, reach, pts, nrm, start, bbox, out):
    """out[i] = :func:`collision_row` of state x[i] (x: (N, ≥4) C-contiguous)."""
    P = np.empty((10, 2))
    Pn = np.empty((10, 2))
    for i in range(x.shape[0]):
        out[i] = collision_row(x[i, 0], x[i, 1], x[i, 2], x[i, 3], robot, reach, pts, nrm, start, bbox, P, Pn)


@numba.njit(**_JIT)
def workspace_kernel(x, robot, ws, out):
    """out[i] = :func:`workspace_row` of the parts of state x[i]."""
    P = np.empty((10, 2))
    for i in range(x.shape[0]):
        parts_row(x[i, 0], x[i, 1], x[i, 2], x[i, 3], robot[0], robot[1], robot[2], robot[3], robot[4], P)
        out[i] = workspace_row(P, ws)


def collision_depth(x: np.ndarray, robot: np.ndarray, reach: float, pts: np.ndarray, nrm: np.ndarray,
                    start: np.ndarray, bbox: np.ndarray) -> np.ndarray:
    """Smallest SAT separation (N,) [m] of any part of robots x (N, ≥4) from any convex piece (< 0: overlap).

    inf where no piece is near. ``robot``: :func:`robot_row_params`; pieces: piece j
    is pts[start[j]:start[j+1]] (vertices) with unit edge normals nrm (same rows,
    :func:`polygon_normals`) and bounding box bbox[j] = (x0, x1, y0, y1); pieces
    whose box is farther than ``reach`` from the tank centre are skipped.
    """
    x = np.ascontiguousarray(np.atleast_2d(np.asarray(x, dtype=float))[:, :5])
    out = np.empty(x.shape[0])
    collision_kernel(x, robot, float(reach), pts, nrm, start, bbox, out)
    return out


def outside_workspace(x: np.ndarray, robot: np.ndarray, ws: np.ndarray) -> np.ndarray:
    """(N,) bool: a tank or trailer corner of robots x (N, ≥4) leaves the closed box ws = (x0, x1, y0, y1)."""
    x = np.ascontiguousarray(np.atleast_2d(np.asarray(x, dtype=float))[:, :5])
    out = np.empty(x.shape[0], dtype=bool)
    workspace_kernel(x, robot, np.asarray(ws, dtype=float), out)
    return out


# ------------------------------------------------------------------ point in polygon
@numba.njit(**_JIT)
def inside_convex_pieces(ox, oy, nrm, noff, start):
    """(ox, oy) strictly inside some convex piece j: n·o − noff < 0 on all its edges a (rows start[j]:start[j+1]
    of the unit edge normals nrm, noff[a] = n_a·q_a for a vertex q_a of the edge)."""
    for j in range(start.shape[0] - 1):
        inside = True
        for a in range(start[j], start[j + 1]):
            if not (nrm[a, 0] * ox + nrm[a, 1] * oy - noff[a] < 0):
                inside = False
                break
        if inside:
            return True
    return False


def points_in_polygon(poly: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """(N,) bool: points (N, 2) inside the simple polygon ``poly`` (k, 2, implicitly closed), even-odd rule.

    The crossing-number test of a horizontal ray, edges half-open in y
    (y_vertex >= y_point), without division — the same rule and the same
    results as matplotlib's ``Path.contains_points``, boundary points included
    (which way a point exactly on an edge goes depends on the edge's direction).
    """
    poly = np.asarray(poly, dtype=float)
    p = np.asarray(pts, dtype=float).reshape(-1, 2)
    v0, v1 = poly[None], np.roll(poly, -1, axis=0)[None]      # edges v0 -> v1, the last one closing
    tx, ty = p[:, 0:1], p[:, 1:2]
    above0, above1 = v0[..., 1] >= ty, v1[..., 1] >= ty
    # the edge straddles y = ty, and the point lies left of it (sign of a cross product, no division)
    left = ((v1[..., 1] - ty) * (v0[..., 0] - v1[..., 0]) >= (v1[..., 0] - tx) * (v0[..., 1] - v1[..., 1])) == above1
    return np.sum((above0 != above1) & left, axis=1) % 2 == 1


# ------------------------------------------------------------------ distances
def distance_to_segments(points, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Float distance (N,) of each point (N, 2) to the nearest of the segments [a_k, b_k] (a, b: (K, 2))."""
    p = np.asarray(points, float)[:, None, :]
    a, b = np.asarray(a, float)[None], np.asarray(b, float)[None]
    ab = b - a
    u = np.clip(np.sum((p - a) * ab, axis=-1) / np.maximum(np.sum(ab * ab, axis=-1), 1e-300), 0.0, 1.0)
    return np.min(np.linalg.norm(p - (a + u[..., None] * ab), axis=-1), axis=1)


def distance_to_polyline(points, poly) -> np.ndarray:
    """Float distance of each point (N, 2) to the open polyline ``poly`` (K, 2)."""
    poly = np.asarray(poly, float)
    return distance_to_segments(points, poly[:-1], poly[1:])


def signed_distance_to_polygon(points, poly) -> np.ndarray:
    """Distance (N,) of points (N, 2) to the boundary of polygon ``poly`` (k, 2): negative inside."""
    poly = np.asarray(poly, float)
    p = np.asarray(points, float)
    d = distance_to_segments(p, poly, np.roll(poly, -1, axis=0))
    return np.where(points_in_polygon(poly, p), -d, d)


# ------------------------------------------------------------------ general shapes (not only convex)
def segments_cross(p1, p2, q1, q2) -> bool:
    """Closed segments [p1, p2] and [q1, q2] meet (orientation tests; touching counts)."""
    def orient(a, b, c):
        return (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])
    d1, d2 = orient(q1, q2, p1), orient(q1, q2, p2)
    d3, d4 = orient(p1, p2, q1), orient(p1, p2, q2)
    if ((d1 > 0) != (d2 > 0)) and ((d3 > 0) != (d4 > 0)) and d1 != 0 and d2 != 0 and d3 != 0 and d4 != 0:
        return True

    def on(a, b, c):
        return (min(a[0], b[0]) <= c[0] <= max(a[0], b[0])) and (min(a[1], b[1]) <= c[1] <= max(a[1], b[1]))
    return ((d1 == 0 and on(q1, q2, p1)) or (d2 == 0 and on(q1, q2, p2))
            or (d3 == 0 and on(p1, p2, q1)) or (d4 == 0 and on(p1, p2, q2)))


def shapes_intersect(a: np.ndarray, b: np.ndarray) -> bool:
    """Float test: closed polygon (k ≥ 3) or segment (k = 2) ``a`` (k, 2) meets polygon ``b`` (m, 2).

    Some edges cross, or one shape lies inside the other (its first vertex is inside).
    """
    ea = [(a[i], a[(i + 1) % len(a)]) for i in range(len(a) if len(a) > 2 else 1)]
    eb = [(b[i], b[(i + 1) % len(b)]) for i in range(len(b))]
    if any(segments_cross(p, q, r, s) for p, q in ea for r, s in eb):
        return True
    if points_in_polygon(b, a[:1]).any():
        return True
    return len(a) > 2 and bool(points_in_polygon(a, b[:1]).any())


def robot_hits_polygons(robot, x, polygons) -> dict[str, bool]:
    """Float check of one state x (5,): which part (tank, trailer, hitch) touches a polygon (any simple polygon)."""
    parts = robot.parts(np.asarray(x, float))
    return {name: any(shapes_intersect(np.asarray(shape), np.asarray(poly, float)) for poly in polygons)
            for name, shape in parts.items()}
