"""Pure-numpy, batched geometry: collision, workspace and lidar (no pymunk).

The single env asks pymunk (:mod:`trailer_env.world`); the native vector env
and the future shield use these functions, which a test keeps consistent with
pymunk on random states. Robot shapes come from
:meth:`followset.robot.TankTrailer.parts`.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from followset.mapspec import MapSpec
from followset import model

from .config import LidarConfig

__all__ = ["MapGeometry", "separation"]


def _normals(P: np.ndarray) -> np.ndarray:
    """Unit outward-ish edge normals (..., m, 2) of polygons (..., m, 2) (m = 2: the segment normal)."""
    e = np.roll(P, -1, axis=-2) - P
    n = np.stack([e[..., 1], -e[..., 0]], axis=-1)
    return n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-300)


def separation(P: np.ndarray, Q: np.ndarray, Qn: np.ndarray | None = None) -> np.ndarray:
    """Signed SAT separation (N,) between convex P (N, m, 2) and one convex polygon Q (k, 2).

    > 0: the largest gap [m] along a candidate axis (disjoint); < 0: minus the
    smallest overlap over all axes (penetration depth). Axes: the edge normals
    of P (a segment, m = 2, has one) and of Q.
    """
    if Qn is None:
        Qn = _normals(Q)
    Pn = _normals(P)                                          # (N, m, 2)
    pp = np.einsum("nad,nvd->nav", Pn, P)                     # P on its own axes (N, m, m)
    qp = np.einsum("nad,vd->nav", Pn, Q)                      # Q on P's axes (N, m, k)
    gap1 = np.maximum(qp.min(-1) - pp.max(-1), pp.min(-1) - qp.max(-1)).max(-1)
    qq = Qn @ Q.T                                             # (k, k)
    pq = np.einsum("ad,nvd->nav", Qn, P)                      # P on Q's axes (N, k, m)
    gap2 = np.maximum(qq.min(-1) - pq.max(-1), pq.min(-1) - qq.max(-1)).max(-1)
    return np.maximum(gap1, gap2)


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

    # ------------------------------------------------------------ collisions
    def collision_depth(self, x: np.ndarray) -> np.ndarray:
        """Smallest SAT separation (N,) [m] of any robot part from any obstacle piece (< 0: overlap)."""
        x = np.atleast_2d(np.asarray(x, dtype=float))
        N = x.shape[0]
        out = np.full(N, np.inf)
        if not self._pieces:
            return out
        parts = self.spec.robot.parts(x)
        reach = self.spec.robot.bounding_radius + self.spec.robot.hitch
        c = x[:, 0:2]
        bb = self._piece_bbox
        near = ((c[:, None, 0] + reach >= bb[None, :, 0]) & (c[:, None, 0] - reach <= bb[None, :, 1])
                & (c[:, None, 1] + reach >= bb[None, :, 2]) & (c[:, None, 1] - reach <= bb[None, :, 3]))
        for j, (Q, Qn) in enumerate(zip(self._pieces, self._piece_normals)):
            rows = np.nonzero(near[:, j])[0]
            if rows.size == 0:
                continue
            for P in parts.values():
                out[rows] = np.minimum(out[rows], separation(P[rows], Q, Qn))
        return out

    def collides(self, x: np.ndarray) -> np.ndarray:
        """(N,) bool: some part of the robot overlaps some obstacle."""
        return self.collision_depth(x) < 0.0

    def outside_workspace(self, x: np.ndarray) -> np.ndarray:
        """(N,) bool: a corner of the tank or the trailer leaves the workspace (closed box)."""
        x = np.atleast_2d(np.asarray(x, dtype=float))
        parts = self.spec.robot.parts(x)
        pts = np.concatenate([parts["tank"], parts["trailer"]], axis=-2)
        (x0, x1), (y0, y1) = self.spec.workspace
        return ((pts[..., 0] < x0) | (pts[..., 0] > x1) | (pts[..., 1] < y0) | (pts[..., 1] > y1)).any(-1)

    # ------------------------------------------------------------ lidar
    def rays(self, x: np.ndarray):
        """Origins and unit directions (N, R, 2): tank rays (around x3) then trailer rays (around x4)."""
        x = np.atleast_2d(np.asarray(x, dtype=float))
        trailer = model.output(x, self.spec.robot.hitch)   # eq. (3)
        k_t, k_r = self._ray_offsets
        ang = np.concatenate([x[:, 2:3] + k_t, x[:, 3:4] + k_r], axis=1)
        org = np.concatenate([np.repeat(x[:, None, 0:2], len(k_t), axis=1),
                              np.repeat(trailer[:, None, :], len(k_r), axis=1)], axis=1)
        return org, np.stack([np.cos(ang), np.sin(ang)], axis=-1)

    def lidar_ranges(self, x: np.ndarray) -> np.ndarray:
        """(N, R) distance [m] along each ray to the first obstacle edge or workspace wall, ≤ max_range.

        A ray whose origin lies inside an obstacle reads 0 (as pymunk's segment query).
        """
        org, d = self.rays(x)
        R = self.lidar.max_range
        if org.shape[1] == 0:
            return np.zeros(org.shape[:2])
        S = self.segments
        p, e = S[:, 0:2], S[:, 2:4] - S[:, 0:2]
        w = p[None, None] - org[:, :, None, :]                             # (N, R, S, 2)
        den = d[..., None, 0] * e[:, 1] - d[..., None, 1] * e[:, 0]          # cross(d, e)
        num_t = w[..., 0] * e[:, 1] - w[..., 1] * e[:, 0]                    # cross(w, e)
        num_s = w[..., 0] * d[..., None, 1] - w[..., 1] * d[..., None, 0]    # cross(w, d)
        with np.errstate(divide="ignore", invalid="ignore"):
            t = num_t / den
            s = num_s / den
        hit = (np.abs(den) > 1e-12 * self._seg_len) & (t >= 0) & (s >= 0) & (s <= 1)
        t = np.where(hit, t, np.inf).min(-1)
        out = np.minimum(t, R)
        # origins inside an obstacle piece
        for Q, Qn in zip(self._pieces, self._piece_normals):
            inside = (np.einsum("ad,nrd->nra", Qn, org) - (Qn * Q).sum(-1) < 0).all(-1)
            out = np.where(inside, 0.0, out)
        return out
