"""Boxes of a paving on the dyadic grid of its search box: one raster type, one point lookup.

Every box a paving, a viable set or a certificate holds is *dyadic*: a bisection
of the search box ``root`` (2, 2), so it sits on a regular grid anchored at
``root``. Two structures use that:

* :class:`Raster` — a dense pixel raster of ``root`` (n₀ × n₁ pixels of side g),
  with the pixels *not* in a union of cells marked ``bad``. It answers, in O(1) per
  query from summed-area tables, whether a dyadic cell or any closed box lies in the
  union (:meth:`Raster.covered_cells`, :meth:`Raster.covered`), whether a swept
  rotated rectangle does (:meth:`Raster.covered_sweeps`, numba), and how deep each
  pixel lies inside it (:meth:`Raster.depth`, the Chebyshev depth that the shield's
  clearance test uses, :func:`depth_raster`). Used by the viable set's fixed point,
  the certificate's checks and the shield.
* :class:`BoxIndex` — point-in-boxes lookup over boxes of *any* depth (SIVIA goes
  down to 2⁻⁴⁰ of the box, far below what a dense raster holds): one sorted sparse
  grid per bisection level, every hit confirmed by exact comparisons lo ≤ p ≤ hi.
  Used by :meth:`followset.paving.Paving.contains` / ``classify`` and
  :meth:`followset.viability.ViableSet.contains`.

Soundness: a cell that does not sit exactly on the raster is left out of a union
(coverage only gets more conservative); every query rounds outward (a float slip
can only answer "not covered" more often); the box index can miss a box through a
rounding slip in ``floor`` only when a neighbour candidate holds the point too.
"""

from __future__ import annotations

import numba
import numpy as np

__all__ = ["Raster", "BoxIndex", "depth_raster", "chebyshev_depth", "covered_sweeps", "cells_meeting", "MAX_RASTER"]

#: most pixels per axis of a :meth:`Raster.fitting` raster (cells finer than side / MAX_RASTER are dropped)
MAX_RASTER = 2048


class Raster:
    """'Not in the union' raster over the search box ``root``, with O(1) box-coverage queries.

    Attributes: ``root`` (2, 2) search box, ``g`` (2,) pixel side [m], ``n`` (2,) pixels
    per axis, and after :meth:`build` ``bad`` (n₀, n₁) int64 (1: pixel not in the union)
    with its prefix sums ``cumx`` (per column j, Σ bad[i' < i, j]) and ``sat`` (summed-area table).
    """

    def __init__(self, root: np.ndarray, g: np.ndarray):
        self.root = np.asarray(root, dtype=float)
        self.g = np.asarray(g, dtype=float)
        self.n = np.round((self.root[:, 1] - self.root[:, 0]) / self.g).astype(int)

    @classmethod
    def fitting(cls, root: np.ndarray, cells: np.ndarray, n=None) -> "Raster":
        """``n`` pixels per axis, or (default) the finest cell side, capped at :data:`MAX_RASTER` per axis."""
        root = np.asarray(root, dtype=float)
        side = root[:, 1] - root[:, 0]
        if n is not None:
            return cls(root, side / np.asarray(n, float))
        g = np.maximum((cells[:, :, 1] - cells[:, :, 0]).min(axis=0), side / MAX_RASTER) if len(cells) \
            else side / 16
        return cls(root, side / np.round(side / g))

    @classmethod
    def union(cls, root: np.ndarray, cells: np.ndarray, n=None) -> "Raster":
        """Raster (:meth:`fitting`) whose good pixels are the union of the dyadic ``cells`` (K, 2, 2); cells
        that do not sit on the raster are left out (coverage only gets more conservative)."""
        r = cls.fitting(root, cells, n=n)
        ranges, on = r.placed(cells)
        r.build(ranges[on], np.ones(int(on.sum()), bool))
        return r

    def cell_ranges(self, cells: np.ndarray) -> np.ndarray:
        """Pixel index ranges [i0, i1) of dyadic cells, (K, 2, 2) ints (exact: cells sit on it)."""
        rel = (cells - self.root[None, :, :1]) / self.g[None, :, None]
        return np.round(rel).astype(np.int64)

    def placed(self, cells: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(ranges, on): pixel ranges of the cells and which of them sit exactly on the raster (non-empty)."""
        r = self.cell_ranges(cells) if len(cells) else np.zeros((0, 2, 2), np.int64)
        tol = 1e-9 * float(np.max(self.root[:, 1] - self.root[:, 0]))
        on = np.all(np.abs(cells - (self.root[None, :, :1] + r * self.g[None, :, None])) <= tol, axis=(1, 2))
        return r, on & np.all(r[:, :, 1] > r[:, :, 0], axis=1)

    def build(self, ranges: np.ndarray, keep: np.ndarray) -> None:
        """Mark good exactly the pixels of the cells ``ranges[keep]`` (pixel ranges from :meth:`placed`)."""
        m0, m1 = int(self.n[0]) + 1, int(self.n[1]) + 1
        r = ranges[keep]
        # the corners' +1/−1 of a 2-D difference array, counted with bincount (np.add.at is ~10× slower)
        corners = np.concatenate([r[:, 0, 0] * m1 + r[:, 1, 0], r[:, 0, 1] * m1 + r[:, 1, 1],
                                  r[:, 0, 1] * m1 + r[:, 1, 0], r[:, 0, 0] * m1 + r[:, 1, 1]])
        weights = np.repeat(np.array([1, 1, -1, -1], dtype=np.int64), len(r))
        diff = np.bincount(corners, weights=weights, minlength=m0 * m1).astype(np.int64).reshape(m0, m1)
        cover = diff.cumsum(0).cumsum(1)[:-1, :-1]
        self.bad = (cover <= 0).astype(np.int64)
        self._refresh()

    def _refresh(self) -> None:
        cx = np.zeros((self.n[0] + 1, self.n[1]), dtype=np.int64)
        cx[1:] = self.bad.cumsum(0)
        self.cumx = cx                      # per column j: Σ bad[i' < i, j]
        sat = np.zeros((self.n[0] + 1, self.n[1] + 1), dtype=np.int64)
        sat[1:, 1:] = cx[1:].cumsum(1)
        self.sat = sat

    def remove(self, ranges: np.ndarray) -> None:
        """Mark bad the pixels of the cells with pixel ranges ``ranges`` (K, 2, 2)."""
        for (i0, i1), (j0, j1) in ranges:
            self.bad[i0:i1, j0:j1] = 1
        self._refresh()

    def covered_sweeps(self, c0, c1, Q, e) -> np.ndarray:
        """Per query q: conv((c0 + Q·[−e, e]) ∪ (c1 + Q·[−e, e])) in the union? (:func:`covered_sweeps`)."""
        return covered_sweeps(np.ascontiguousarray(c0), np.ascontiguousarray(c1), np.ascontiguousarray(Q),
                              np.ascontiguousarray(e), self.cumx, self.root, self.g.astype(float),
                              self.n.astype(np.int64), self.sat)

    def covered_cells(self, cells: np.ndarray) -> np.ndarray:
        """True where a dyadic cell that sits on the raster lies in the union (exact)."""
        r, on = self.placed(cells)
        r = np.clip(r, 0, self.n[None, :, None])
        s = self.sat
        i0, i1, j0, j1 = r[:, 0, 0], r[:, 0, 1], r[:, 1, 0], r[:, 1, 1]
        total = s[i1, j1] - s[i0, j1] - s[i1, j0] + s[i0, j0]
        return on & (total == 0)

    def covered(self, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        """True where the closed box [lo, hi] (N, 2) lies in the union (conservative)."""
        ok = np.all(np.isfinite(lo), axis=1) & np.all(np.isfinite(hi), axis=1)
        lo = np.where(ok[:, None], lo, self.root[:, 0])
        hi = np.where(ok[:, None], hi, self.root[:, 0])
        inside_root = np.all((lo >= self.root[:, 0]) & (hi <= self.root[:, 1]), axis=1)
        a = (lo - self.root[:, 0]) / self.g
        b = (hi - self.root[:, 0]) / self.g
        # outward: every pixel the closed box may touch (1e-9 absorbs the division's rounding)
        i0 = np.clip(np.floor(a - 1e-9).astype(np.int64), 0, self.n)
        i1 = np.clip(np.floor(b + 1e-9).astype(np.int64) + 1, 0, self.n)
        s = self.sat
        total = s[i1[:, 0], i1[:, 1]] - s[i0[:, 0], i1[:, 1]] - s[i1[:, 0], i0[:, 1]] + s[i0[:, 0], i0[:, 1]]
        return ok & inside_root & (total == 0)

    def depth(self) -> np.ndarray:
        """Chebyshev depth (n₀, n₁) int16 of every pixel in the union (:func:`chebyshev_depth`): the largest
        k such that the (2k+1)² block of pixels centred on it is good; −1 on bad pixels."""
        bad = np.ascontiguousarray(self.bad, dtype=np.int64)
        out = np.empty(bad.shape, dtype=np.int16)
        chebyshev_depth(bad, out)
        return out


def depth_raster(boxes: np.ndarray, root: np.ndarray) -> tuple[np.ndarray, float, float, float, float]:
    """(depth, x0, y0, gx, gy) of the union of the dyadic ``boxes`` (K, 2, 2) of the search box ``root`` (2, 2).

    ``depth[i, j]`` (int16) is the largest k such that the (2k+1)² block of pixels centred on pixel
    (i, j) lies in the union (:meth:`Raster.depth` of :meth:`Raster.union`); −1 where pixel (i, j)
    itself is not covered. Pixel (i, j) spans [x0 + i·gx, x0 + (i+1)·gx] × [y0 + j·gy, y0 + (j+1)·gy].
    Sound for clearance: a point of pixel (i, j) is at least depth·min(gx, gy) [m] inside the union
    (boxes that do not sit on the raster are left out, which only shrinks it).
    """
    root = np.asarray(root, dtype=float)
    boxes = np.asarray(boxes, dtype=float).reshape(-1, 2, 2)
    r = Raster.union(root, boxes)
    return r.depth(), float(root[0, 0]), float(root[1, 0]), float(r.g[0]), float(r.g[1])


@numba.njit("void(int64[:, ::1], int16[:, ::1])", cache=True, nogil=True)
def chebyshev_depth(bad, out):
    """out[i, j] = D − 1, D the Chebyshev distance (in pixels) from (i, j) to the nearest bad pixel or to
    the outside of the raster: the largest k with the (2k+1)² block around (i, j) all good (−1 if bad).

    Exact two-pass chamfer transform with unit weights on the 8 neighbours (the chessboard metric).
    """
    nx, ny = bad.shape
    big = nx + ny + 2
    d = np.empty((nx, ny), dtype=np.int64)
    for i in range(nx):
        for j in range(ny):
            if bad[i, j] != 0:
                d[i, j] = 0
            elif i == 0 or j == 0 or i == nx - 1 or j == ny - 1:
                d[i, j] = 1                                  # next to the outside
            else:
                d[i, j] = big
    for i in range(1, nx):
        for j in range(1, ny):
            v = d[i, j]
            v = min(v, d[i - 1, j] + 1, d[i, j - 1] + 1, d[i - 1, j - 1] + 1)
            if j + 1 < ny:
                v = min(v, d[i - 1, j + 1] + 1)
            d[i, j] = v
    for i in range(nx - 2, -1, -1):
        for j in range(ny - 2, -1, -1):
            v = d[i, j]
            v = min(v, d[i + 1, j] + 1, d[i, j + 1] + 1, d[i + 1, j + 1] + 1)
            if j - 1 >= 0:
                v = min(v, d[i + 1, j - 1] + 1)
            d[i, j] = v
    for i in range(nx):
        for j in range(ny):
            out[i, j] = min(d[i, j] - 1, 32000)


@numba.njit(cache=True)
def covered_sweeps(c0, c1, Q, e, cumx, root, g, n, sat):
    """For each query q: is conv((c0 + Q[−e,e]) ∪ (c1 + Q[−e,e])) inside the good pixels of a raster?

    ``cumx``, ``root``, ``g``, ``n``, ``sat``: a :class:`Raster`'s column prefix sums of ``bad``, search box,
    pixel side, pixel counts and summed-area table. First the polygon's bounding box (the 8 corners' ranges,
    widened like the strips below): when all its pixels are good, so are the polygon's (it lies inside its
    bounding box), O(1) from ``sat``, the common case away from the union's border. Otherwise row by row
    (pixel strips in y), the polygon's x-range in the strip is the union of the x-ranges of its 12 candidate
    edges (both rectangles' edges and the 4 corner-to-corner segments, which include every hull edge); the
    strip and the x-range are widened by a relative 1e-9 so float rounding can only make the answer False
    more often.
    """
    M = c0.shape[0]
    out = np.zeros(M, dtype=np.bool_)
    sx = ((1.0, 1.0), (-1.0, 1.0), (-1.0, -1.0), (1.0, -1.0))
    P = np.empty((8, 2))
    for q in range(M):
        for k in range(4):
            ox = Q[q, 0, 0] * sx[k][0] * e[q, 0] + Q[q, 0, 1] * sx[k][1] * e[q, 1]
            oy = Q[q, 1, 0] * sx[k][0] * e[q, 0] + Q[q, 1, 1] * sx[k][1] * e[q, 1]
            P[k, 0] = c0[q, 0] + ox
            P[k, 1] = c0[q, 1] + oy
            P[4 + k, 0] = c1[q, 0] + ox
            P[4 + k, 1] = c1[q, 1] + oy
        xlo = xhi = P[0, 0]
        ymin = ymax = P[0, 1]
        finite = True
        for k in range(8):              # the 8 corners' ranges (the bounding box) and finiteness, in one pass
            if not (np.isfinite(P[k, 0]) and np.isfinite(P[k, 1])):
                finite = False
            xlo = min(xlo, P[k, 0])
            xhi = max(xhi, P[k, 0])
            ymin = min(ymin, P[k, 1])
            ymax = max(ymax, P[k, 1])
        if not finite:
            continue
        scale = 1.0 + abs(ymin) + abs(ymax) + abs(P[0, 0])
        delta = 1e-9 * scale
        ja = int(np.floor((ymin - delta - root[1, 0]) / g[1] - 1e-9))
        jb = int(np.floor((ymax + delta - root[1, 0]) / g[1] + 1e-9))
        if ja < 0 or jb >= n[1]:
            continue
        ba = int(np.floor((xlo - delta - root[0, 0]) / g[0] - 1e-9))
        bb = int(np.floor((xhi + delta - root[0, 0]) / g[0] + 1e-9)) + 1
        if ba >= 0 and bb <= n[0] and sat[bb, jb + 1] - sat[ba, jb + 1] - sat[bb, ja] + sat[ba, ja] == 0:
            out[q] = True                         # the bounding box's pixels are all good
            continue
        good = True
        for j in range(ja, jb + 1):
            ya = root[1, 0] + j * g[1] - delta
            yb = root[1, 0] + (j + 1) * g[1] + delta
            xmin = np.inf
            xmax = -np.inf
            for s in range(12):
                if s < 4:
                    a, b = s, (s + 1) % 4
                elif s < 8:
                    a, b = 4 + (s - 4), 4 + (s - 3) % 4
                else:
                    a, b = s - 8, s - 4
                px, py = P[a, 0], P[a, 1]
                dx, dy = P[b, 0] - px, P[b, 1] - py
                if abs(dy) <= 1e-300:
                    if ya <= py <= yb:
                        xmin = min(xmin, px, px + dx)
                        xmax = max(xmax, px, px + dx)
                    continue
                ta = (ya - py) / dy
                tb = (yb - py) / dy
                t0 = max(0.0, min(ta, tb))
                t1 = min(1.0, max(ta, tb))
                if t0 > t1:
                    continue
                x0 = px + t0 * dx
                x1 = px + t1 * dx
                xmin = min(xmin, x0, x1)
                xmax = max(xmax, x0, x1)
            if xmin > xmax:
                continue
            ia_ = int(np.floor((xmin - delta - root[0, 0]) / g[0] - 1e-9))
            ib_ = int(np.floor((xmax + delta - root[0, 0]) / g[0] + 1e-9)) + 1
            if ia_ < 0 or ib_ > n[0]:
                good = False
                break
            if cumx[ib_, j] - cumx[ia_, j] > 0:
                good = False
                break
        out[q] = good
    return out


@numba.njit("void(int64[:, ::1], int64[:, ::1], int64[:, ::1], boolean[::1])", cache=True, nogil=True)
def cells_meeting(owner, a, b, out):
    """out[c] = True for every cell c that owns a pixel of some block [a[k, 0], b[k, 0]) × [a[k, 1], b[k, 1])
    (pixel index ranges, clipped to ``owner``'s shape); ``owner`` (n₀, n₁): the cell index of each pixel,
    −1 where none."""
    n0, n1 = owner.shape
    for k in range(a.shape[0]):
        for i in range(max(a[k, 0], 0), min(b[k, 0], n0)):
            for j in range(max(a[k, 1], 0), min(b[k, 1], n1)):
                c = owner[i, j]
                if c >= 0:
                    out[c] = True


class BoxIndex:
    """Point-in-boxes lookup for the dyadic boxes (K, 2, 2) of the search box ``root`` (2, 2), any depth.

    Boxes of one size (one bisection level) sit on a grid anchored at the search
    box: a point's candidate box at each level is found by ``floor`` and a sorted
    key search, then *checked with exact comparisons* lo ≤ p ≤ hi (a rounding
    slip in the floor can only miss a box, never invent one). Neighbouring
    candidates are tried too, so boxes sharing an edge are all found.
    """

    #: attribute of an owner object under which :meth:`of` caches its indexes
    CACHE_ATTR = "_box_index_cache"

    def __init__(self, boxes: np.ndarray, root: np.ndarray):
        self.root = np.asarray(root, dtype=float)
        self.levels: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []   # (cell side, sorted keys, boxes)
        boxes = np.asarray(boxes, dtype=float)
        if len(boxes) == 0:
            return
        root = self.root
        w = boxes[:, :, 1] - boxes[:, :, 0]
        keys_w = np.round(np.log2((root[:, 1] - root[:, 0])[None, :] / w)).astype(np.int64)
        lvl_key = keys_w[:, 0] * 4096 + keys_w[:, 1]
        for k in np.unique(lvl_key):
            sel = boxes[lvl_key == k]
            cw = sel[0, :, 1] - sel[0, :, 0]
            ij = np.floor((0.5 * (sel[:, :, 0] + sel[:, :, 1]) - root[:, 0]) / cw).astype(np.int64)
            key = ij[:, 0] * (1 << 31) + ij[:, 1]
            order = np.argsort(key)
            self.levels.append((cw, key[order], sel[order]))

    @classmethod
    def of(cls, owner, which: str, root=None) -> "BoxIndex":
        """The index of ``getattr(owner, which)`` (search box ``root``, default ``owner.box``), cached on
        ``owner`` and rebuilt when that attribute is rebound to another array."""
        cache = owner.__dict__.setdefault(cls.CACHE_ATTR, {})
        boxes = getattr(owner, which)
        entry = cache.get(which)
        if entry is None or entry[0] is not boxes:
            entry = (boxes, cls(np.asarray(boxes, float), np.asarray(owner.box if root is None else root, float)))
            cache[which] = entry
        return entry[1]

    def contains(self, points) -> np.ndarray:
        """True where a point (..., 2) lies in some (closed) box; non-finite points never do."""
        pts = np.asarray(points, dtype=float)
        if pts.shape[-1:] != (2,):
            raise ValueError(f"BoxIndex.contains: parameter 'points' must have shape (..., 2), got {pts.shape}")
        flat = pts.reshape(-1, 2)
        finite = np.all(np.isfinite(flat), axis=1)
        flat = np.where(finite[:, None], flat, self.root[:, 0])  # NaN/inf: never inside (masked below)
        hit = np.zeros(len(flat), dtype=bool)
        for cw, keys, boxes in self.levels:
            base = np.floor((flat - self.root[:, 0]) / cw).astype(np.int64)
            for di in (-1, 0, 1):
                for dj in (-1, 0, 1):
                    ij = base + np.array([di, dj])
                    key = ij[:, 0] * (1 << 31) + ij[:, 1]
                    pos = np.clip(np.searchsorted(keys, key), 0, len(keys) - 1)
                    found = keys[pos] == key
                    b = boxes[pos]
                    ok = found & (b[:, 0, 0] <= flat[:, 0]) & (flat[:, 0] <= b[:, 0, 1]) \
                        & (b[:, 1, 0] <= flat[:, 1]) & (flat[:, 1] <= b[:, 1, 1])
                    hit |= ok
        hit &= finite
        return hit.reshape(pts.shape[:-1])
