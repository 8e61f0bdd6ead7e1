"""Viable subset V of a follow set: cells from which the Ψ-flow provably never leaves.

The paper stops at "a reachability analysis could be performed to find viable
domains". This is it, as a discrete abstraction of the flow on the INSIDE cells
of a paving (greatest fixed point):

1. INSIDE boxes are split into cells no wider than ``cell_size``.
2. Every cell's flow over a horizon τ is enclosed rigorously, all cells at once:
   an interval Taylor method (order K; its coefficients f^[k] and ∂f^[k]/∂y from the
   symbolic Lie derivatives for polynomial fields, by interval Taylor-mode AD of the
   ODE for rational ones, :mod:`followset.interval.taylor`) with a
   verified a-priori enclosure per step and QR-Lohner wrapping control, batched
   over the cells with the numpy interval engine. The set at each step end is a
   rotated rectangle ŷ + Q·[r] (the Lohner set); what is swept in between lies in
   the convex hull of two consecutive ones grown by the chord bound h²/8·max|ÿ|.
3. Tube: every cell whose swept sets are not all inside the follow set's INSIDE
   cells is dropped (a static test).
4. Fixed point: remove every cell whose image at τ (a rotated rectangle) is not
   covered by the cells still kept; repeat until nothing changes.

Why the result is viable: from any y in a kept cell the trajectory stays in the
INSIDE paving over [0, τ] (3.) and is, at τ, in some kept cell (4.) — and so on,
for all time: the robot following Ψ from V satisfies every constraint forever.
(Between the multiples of τ the trajectory may pass through INSIDE cells that are
not in V; it is safe there and back in V at the next multiple.)

Two choices make the fixed point keep a useful set rather than erode to nothing:
the tube is tested against the *static* INSIDE set (a tube overhanging into a
removed neighbour would otherwise remove every cell on the rim, iteration after
iteration), and images are tested as the Lohner *rectangles*, not their bounding
boxes (Van der Pol's flow is strongly sheared: the image box of a cell is 1.5-2.6
cells wide where the true image is a thin rotated rectangle). The horizon is a
fraction of the field's period so that the flow's contraction towards its
attractor absorbs the one-cell granularity of the abstraction.

Coverage "polygon ⊆ ∪ cells" is tested on a raster of the search box, row by row
(:func:`_covered_sweeps`, numba): exact for cells (they sit on the raster),
conservative for the polygons (their row ranges are rounded outward).
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import math
import time

import numba
import numpy as np
import sympy as sp

from . import interval as ia
from .budget import check_boxes, check_time
from .fields import VectorField, Y1, Y2
from .interval.rounding import down, up
from .interval.taylor import TAYLOR_OPS, compile_taylor_tape
from .paving import Paving, _BoxIndex
from .sivia import _bisect
from .symbolic import compile_interval

__all__ = ["viable_set", "ViableSet", "split_cells", "flow_enclosures", "FlowEnclosures"]

log = logging.getLogger(__name__)

MAX_RASTER = 2048


def split_cells(boxes: np.ndarray, cell_size: float) -> np.ndarray:
    """Bisect boxes (K, 2, 2) (SIVIA's rule: widest side first) until no side exceeds ``cell_size``."""
    out = []
    todo = np.asarray(boxes, dtype=float)
    while len(todo):
        check_boxes(sum(map(len, out)) + len(todo), "viable_set", f"INSIDE boxes split to cells <= {cell_size:g} m")
        big = (todo[:, :, 1] - todo[:, :, 0]).max(axis=1) > cell_size
        out.append(todo[~big])
        todo = _bisect(todo[big])
    return np.concatenate(out) if out else np.zeros((0, 2, 2))


# ------------------------------------------------------------------ raster
class _Raster:
    """'Not kept' raster over the search box, with O(1) box-coverage queries."""

    def __init__(self, root: np.ndarray, g: np.ndarray):
        self.root = root
        self.g = g
        self.n = np.round((root[:, 1] - root[:, 0]) / g).astype(int)

    @classmethod
    def fitting(cls, root: np.ndarray, cells: np.ndarray, n=None) -> "_Raster":
        """``n`` cells per axis, or (default) the finest cell side, capped at MAX_RASTER per axis."""
        side = root[:, 1] - root[:, 0]
        if n is not None:
            return cls(root, side / np.asarray(n, float))
        g = np.maximum((cells[:, :, 1] - cells[:, :, 0]).min(axis=0), side / MAX_RASTER) if len(cells) \
            else side / 16
        return cls(root, side / np.round(side / g))

    @classmethod
    def union(cls, root: np.ndarray, cells: np.ndarray, n=None) -> "_Raster":
        """Raster (:meth:`fitting`) whose kept pixels are the union of the dyadic ``cells``; cells that
        do not sit on the raster are left out (coverage only gets more conservative)."""
        r = cls.fitting(root, cells, n=n)
        ranges, on = r.placed(cells)
        r.build(ranges[on], np.ones(int(on.sum()), bool))
        return r

    def cell_ranges(self, cells: np.ndarray) -> np.ndarray:
        """Raster index ranges [i0, i1) of dyadic cells, (K, 2, 2) ints (exact: cells sit on it)."""
        rel = (cells - self.root[None, :, :1]) / self.g[None, :, None]
        return np.round(rel).astype(np.int64)

    def placed(self, cells: np.ndarray):
        """(ranges, on): index ranges of the cells and which of them sit exactly on the raster."""
        r = self.cell_ranges(cells) if len(cells) else np.zeros((0, 2, 2), np.int64)
        tol = 1e-9 * float(np.max(self.root[:, 1] - self.root[:, 0]))
        on = np.all(np.abs(cells - (self.root[None, :, :1] + r * self.g[None, :, None])) <= tol, axis=(1, 2))
        return r, on & np.all(r[:, :, 1] > r[:, :, 0], axis=1)

    def build(self, ranges: np.ndarray, keep: np.ndarray):
        diff = np.zeros((self.n[0] + 1, self.n[1] + 1), dtype=np.int64)
        r = ranges[keep]
        np.add.at(diff, (r[:, 0, 0], r[:, 1, 0]), 1)
        np.add.at(diff, (r[:, 0, 1], r[:, 1, 0]), -1)
        np.add.at(diff, (r[:, 0, 0], r[:, 1, 1]), -1)
        np.add.at(diff, (r[:, 0, 1], r[:, 1, 1]), 1)
        cover = diff.cumsum(0).cumsum(1)[:-1, :-1]
        self.bad = (cover <= 0).astype(np.int64)
        self._refresh()

    def _refresh(self):
        cx = np.zeros((self.n[0] + 1, self.n[1]), dtype=np.int64)
        cx[1:] = self.bad.cumsum(0)
        self.cumx = cx                      # per row j: Σ bad[i' < i, j]
        sat = np.zeros((self.n[0] + 1, self.n[1] + 1), dtype=np.int64)
        sat[1:, 1:] = cx[1:].cumsum(1)
        self.sat = sat

    def covered_sweeps(self, c0, c1, Q, e) -> np.ndarray:
        return _covered_sweeps(np.ascontiguousarray(c0), np.ascontiguousarray(c1),
                               np.ascontiguousarray(Q), np.ascontiguousarray(e), self.cumx,
                               self.root, self.g.astype(float), self.n.astype(np.int64))

    def remove(self, ranges: np.ndarray):
        for (i0, i1), (j0, j1) in ranges:
            self.bad[i0:i1, j0:j1] = 1
        self._refresh()

    def covered_cells(self, cells: np.ndarray) -> np.ndarray:
        """True where a dyadic cell that sits on the raster lies in the kept cells (exact)."""
        r, on = self.placed(cells)
        r = np.clip(r, 0, self.n[None, :, None])
        s = self.sat
        i0, i1, j0, j1 = r[:, 0, 0], r[:, 0, 1], r[:, 1, 0], r[:, 1, 1]
        total = s[i1, j1] - s[i0, j1] - s[i1, j0] + s[i0, j0]
        return on & (total == 0)

    def covered(self, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        """True where the closed box [lo, hi] (N, 2) lies in the kept cells (conservative)."""
        ok = np.all(np.isfinite(lo), axis=1) & np.all(np.isfinite(hi), axis=1)
        lo = np.where(ok[:, None], lo, self.root[:, 0])
        hi = np.where(ok[:, None], hi, self.root[:, 0])
        inside_root = np.all((lo >= self.root[:, 0]) & (hi <= self.root[:, 1]), axis=1)
        a = (lo - self.root[:, 0]) / self.g
        b = (hi - self.root[:, 0]) / self.g
        # outward: every raster cell the closed box may touch (1e-9 absorbs the division's rounding)
        i0 = np.clip(np.floor(a - 1e-9).astype(np.int64), 0, self.n)
        i1 = np.clip(np.floor(b + 1e-9).astype(np.int64) + 1, 0, self.n)
        s = self.sat
        total = s[i1[:, 0], i1[:, 1]] - s[i0[:, 0], i1[:, 1]] - s[i1[:, 0], i0[:, 1]] + s[i0[:, 0], i0[:, 1]]
        return ok & inside_root & (total == 0)


# ------------------------------------------------------------------ batched Lohner
@functools.lru_cache(maxsize=16)
def _taylor_interval_functions(field_key, order: int, field: VectorField):
    """f^[1..K] = L^k_Ψ y / k!, their Jacobians and f^[K+1], compiled for batched intervals."""
    psi = sp.Matrix(field.expressions["psi"])
    y = sp.Matrix([Y1, Y2])
    lie = [y, psi]
    for _ in range(2, order + 2):
        lie.append(lie[-1].jacobian(y) * psi)
    co = [lie[k] / sp.factorial(k) for k in range(order + 2)]
    coeffs = [e for c in co[1:order + 1] for e in c]
    jac = [sp.diff(co[k][i], v) for k in range(1, order + 1) for i in range(2) for v in (Y1, Y2)]
    return (compile_interval(coeffs, field.symbols), compile_interval(jac, field.symbols),
            compile_interval(list(co[order + 1]), field.symbols))


class _SymbolicCoefficients:
    """f^[k] from the symbolic Lie derivatives (numpy interval engine): any field."""

    def __init__(self, field: VectorField, order: int):
        self.coef_fn, self.jac_fn, self.top_fn = _taylor_interval_functions(field._key, order, field)
        self.pv = field._param_values

    def coefs_jac(self, y1, y2):
        return list(self.coef_fn(y1, y2, *self.pv)), list(self.jac_fn(y1, y2, *self.pv))

    def coefs(self, y1, y2):
        return list(self.coef_fn(y1, y2, *self.pv))

    def top(self, y1, y2):
        return self.top_fn(y1, y2, *self.pv)

    def top_f2(self, y1, y2):
        t1, t2 = self.top_fn(y1, y2, *self.pv)
        f = self.coef_fn(y1, y2, *self.pv)
        return t1, t2, f[2], f[3]


class _TaylorADCoefficients:
    """f^[k] (and ∂f^[k]/∂y) by interval Taylor-mode AD of the ODE (numba; rational fields).

    Same quantities as :class:`_SymbolicCoefficients`, enclosed by a different (also
    rigorous) evaluation: see :mod:`followset.interval.taylor`.
    """

    def __init__(self, field: VectorField, order: int):
        self.tape = _taylor_tape(field._key, field._param_values, field)
        self.K = order

    @staticmethod
    def _boxes(y1, y2):
        lo = np.stack(np.broadcast_arrays(y1.lo, y2.lo), 1)
        hi = np.stack(np.broadcast_arrays(y1.hi, y2.hi), 1)
        return lo, hi

    def _coefs(self, J):
        return [ia.Interval(J[:, k, i, 0, 0], J[:, k, i, 0, 1]) for k in range(1, self.K + 1) for i in range(2)]

    def coefs_jac(self, y1, y2):
        J = self.tape.jets(*self._boxes(y1, y2), self.K, True)
        jac = [ia.Interval(J[:, k, i, 1 + v, 0], J[:, k, i, 1 + v, 1])
               for k in range(1, self.K + 1) for i in range(2) for v in range(2)]
        return self._coefs(J), jac

    def coefs(self, y1, y2):
        return self._coefs(self.tape.jets(*self._boxes(y1, y2), self.K, False))

    def top(self, y1, y2):
        J = self.tape.jets(*self._boxes(y1, y2), self.K + 1, False)
        K1 = self.K + 1
        return ia.Interval(J[:, K1, 0, 0, 0], J[:, K1, 0, 0, 1]), ia.Interval(J[:, K1, 1, 0, 0], J[:, K1, 1, 0, 1])

    def top_f2(self, y1, y2):
        J = self.tape.jets(*self._boxes(y1, y2), self.K + 1, False)
        K1 = self.K + 1
        return (ia.Interval(J[:, K1, 0, 0, 0], J[:, K1, 0, 0, 1]), ia.Interval(J[:, K1, 1, 0, 0], J[:, K1, 1, 0, 1]),
                ia.Interval(J[:, 2, 0, 0, 0], J[:, 2, 0, 0, 1]), ia.Interval(J[:, 2, 1, 0, 0], J[:, 2, 1, 0, 1]))


@functools.lru_cache(maxsize=16)
def _taylor_tape(field_key, param_values: tuple, field: VectorField):
    consts = dict(zip(field.symbols[2:], param_values))
    return compile_taylor_tape(field.expressions["psi"], (Y1, Y2), consts)


#: How f^[k] are enclosed: "symbolic" (Lie derivatives), "ad" (Taylor-mode AD), or "auto":
#: AD for rational (non-polynomial) fields such as Loiter, whose symbolic Lie derivatives
#: take ~30-45 s of sympy CSE to compile and are large to evaluate; the symbolic form for
#: polynomial fields (VanDerPol), where it compiles in ~1 s and encloses a little tighter.
COEFFICIENTS = "auto"


def _rational_ad(field: VectorField, order: int) -> "_TaylorADCoefficients | None":
    """The "auto" rule: AD coefficients if Ψ is rational (its tape divides), None if it is
    polynomial or has nodes the AD tape does not support (sin, sqrt, ...)."""
    try:
        ad = _TaylorADCoefficients(field, order)
    except ValueError:
        return None
    return ad if np.any(ad.tape.code[:, 0] == TAYLOR_OPS["DIV"]) else None


def _coefficients(field: VectorField, order: int, method: str | None = None):
    method = COEFFICIENTS if method is None else method
    if method not in ("auto", "ad", "symbolic"):
        raise ValueError(f"flow_enclosures: parameter 'coefficients' must be 'auto', 'ad' or 'symbolic', "
                         f"got {method!r}")
    if method == "ad":
        return _TaylorADCoefficients(field, order)
    ad = _rational_ad(field, order) if method == "auto" else None
    return ad if ad is not None else _SymbolicCoefficients(field, order)


def _clip_iv(x: ia.Interval, bound: float = 1e150) -> ia.Interval:
    """Keep blown-up enclosures finite-but-huge (such cells fail their checks anyway)."""
    return ia.Interval(np.clip(np.nan_to_num(x.lo, nan=-np.inf), -np.inf, bound),
                       np.clip(np.nan_to_num(x.hi, nan=np.inf), -bound, np.inf))


def flow_enclosures(field: VectorField, cells: np.ndarray, horizon: float, dt: float,
                    order: int = 4, n_sub: int = 2, coefficients: str | None = None):
    """Tube and image of the flow from each cell over [0, horizon], all cells at once.

    Returns ``(tube_lo, tube_hi, img_lo, img_hi, ok)``: tube boxes (N, S, 2) with
    S = steps·n_sub, image boxes (N, 2) at ``horizon``, and the mask of cells for
    which every step's a-priori enclosure was verified.
    """
    cf = _coefficients(field, order, coefficients)
    K = order
    N = len(cells)
    n_steps = max(1, int(math.ceil(horizon / dt - 1e-9)))
    h = horizon / n_steps
    y1 = ia.Interval(cells[:, 0, 0].copy(), cells[:, 0, 1].copy())
    y2 = ia.Interval(cells[:, 1, 0].copy(), cells[:, 1, 1].copy())
    yh = np.stack([y1.mid, y2.mid], axis=1)                       # ŷ
    A = np.broadcast_to(np.eye(2), (N, 2, 2)).copy()              # basis
    r1, r2 = y1 - yh[:, 0], y2 - yh[:, 1]                          # y − ŷ ∈ A·r
    ok = np.ones(N, dtype=bool)
    T = ia.Interval(0.0, h)
    Tk = [None] + [ia.power(T, k) for k in range(1, K + 2)]
    H = ia.Interval(h)
    Hk = [None] + [ia.power(H, k) for k in range(1, K + 2)]
    subs = [ia.Interval(max(float(down(h * i / n_sub)), 0.0), float(up(h * (i + 1) / n_sub)))
            for i in range(n_sub)]
    Sk = [[None] + [ia.power(s, k) for k in range(1, K + 2)] for s in subs]
    tube_lo = np.empty((N, n_steps * n_sub, 2))
    tube_hi = np.empty_like(tube_lo)
    # Lohner sets ŷ + Q·[r] at the step ends, as rotated rectangles c + Q·[−e, e]
    rect_c = np.empty((N, n_steps + 1, 2))
    rect_Q = np.empty((N, n_steps + 1, 2, 2))
    rect_e = np.empty((N, n_steps + 1, 2))
    chord = np.empty((N, n_steps, 2))   # h²/8 · max|ÿ| over the step (interpolation error bound)
    rect_c[:, 0] = np.stack([0.5 * (cells[:, 0, 0] + cells[:, 0, 1]), 0.5 * (cells[:, 1, 0] + cells[:, 1, 1])], 1)
    rect_Q[:, 0] = np.eye(2)
    rect_e[:, 0] = np.stack([up(0.5 * (cells[:, 0, 1] - cells[:, 0, 0])),
                             up(0.5 * (cells[:, 1, 1] - cells[:, 1, 0]))], 1)
    H8 = ia.sqr(ia.Interval(h)) / 8.0
    with np.errstate(all="ignore"):
        for j in range(n_steps):
            check_time("viable_set", f"flow enclosures of {N} cells, step {j} of {n_steps}")
            fc, J = cf.coefs_jac(y1, y2)
            P1, P2 = y1, y2
            for k in range(1, K + 1):
                P1 = P1 + Tk[k] * fc[2 * k - 2]
                P2 = P2 + Tk[k] * fc[2 * k - 1]
            t1, t2 = cf.top(P1, P2)
            c1, c2 = P1 + Tk[K + 1] * t1, P2 + Tk[K + 1] * t2
            pad = 0.5 * np.maximum(c1.hi - c1.lo, c2.hi - c2.lo) + 1e-9
            B1 = ia.Interval(c1.lo - pad, c1.hi + pad)
            B2 = ia.Interval(c2.lo - pad, c2.hi + pad)
            verified = np.zeros(N, dtype=bool)
            for _ in range(4):
                t1, t2 = cf.top(B1, B2)
                c1, c2 = P1 + Tk[K + 1] * t1, P2 + Tk[K + 1] * t2
                verified |= (c1.lo > B1.lo) & (c1.hi < B1.hi) & (c2.lo > B2.lo) & (c2.hi < B2.hi)
                if verified[ok].all():
                    break
                g = 0.5 * np.maximum(c1.hi - c1.lo, c2.hi - c2.lo) + 1e-9
                B1 = ia.Interval(np.where(verified, B1.lo, np.minimum(B1.lo, c1.lo) - g),
                                 np.where(verified, B1.hi, np.maximum(B1.hi, c1.hi) + g))
                B2 = ia.Interval(np.where(verified, B2.lo, np.minimum(B2.lo, c2.lo) - g),
                                 np.where(verified, B2.hi, np.maximum(B2.hi, c2.hi) + g))
            ok &= verified
            # f^[K+1](B); ÿ = 2·f^[2] along the flow: |ÿ| over B bounds the chord deviation on the step
            rem1, rem2, ydd1, ydd2 = cf.top_f2(B1, B2)
            chord[:, j, 0] = (H8 * (2.0 * ia.absolute(ydd1))).hi
            chord[:, j, 1] = (H8 * (2.0 * ia.absolute(ydd2))).hi
            # tube on sub-intervals of the step, ∩ B
            for i, sk in enumerate(Sk):
                Q1, Q2 = y1, y2
                for k in range(1, K + 1):
                    Q1 = Q1 + sk[k] * fc[2 * k - 2]
                    Q2 = Q2 + sk[k] * fc[2 * k - 1]
                Q1, Q2 = Q1 + sk[K + 1] * rem1, Q2 + sk[K + 1] * rem2
                col = j * n_sub + i
                tube_lo[:, col, 0] = np.maximum(Q1.lo, B1.lo)
                tube_lo[:, col, 1] = np.maximum(Q2.lo, B2.lo)
                tube_hi[:, col, 0] = np.minimum(Q1.hi, B1.hi)
                tube_hi[:, col, 1] = np.minimum(Q2.hi, B2.hi)
            # point Taylor polynomial at ŷ + remainder: v ∋ T(ŷ) + h^{K+1} f^[K+1](B)
            m1, m2 = ia.Interval(yh[:, 0]), ia.Interval(yh[:, 1])
            fm = cf.coefs(m1, m2)
            v1, v2 = m1, m2
            D1, D2 = y1, y2
            for k in range(1, K + 1):
                v1 = v1 + Hk[k] * fm[2 * k - 2]
                v2 = v2 + Hk[k] * fm[2 * k - 1]
                D1 = D1 + Hk[k] * fc[2 * k - 2]
                D2 = D2 + Hk[k] * fc[2 * k - 1]
            v1, v2 = v1 + Hk[K + 1] * rem1, v2 + Hk[K + 1] * rem2
            D1, D2 = D1 + Hk[K + 1] * rem1, D2 + Hk[K + 1] * rem2
            # S = I + Σ h^k ∂f^[k]/∂y over [y];  M = S·A
            S = [ia.Interval(1.0), ia.Interval(0.0), ia.Interval(0.0), ia.Interval(1.0)]
            for k in range(1, K + 1):
                for e in range(4):
                    S[e] = S[e] + Hk[k] * J[4 * (k - 1) + e]
            M = [S[0] * A[:, 0, 0] + S[1] * A[:, 1, 0], S[0] * A[:, 0, 1] + S[1] * A[:, 1, 1],
                 S[2] * A[:, 0, 0] + S[3] * A[:, 1, 0], S[2] * A[:, 0, 1] + S[3] * A[:, 1, 1]]
            # new orthonormal basis from mid(M): longest (column · r width) first (QR-Lohner)
            Mm = np.stack([np.stack([M[0].mid, M[1].mid], 1), np.stack([M[2].mid, M[3].mid], 1)], 1)
            Mm = np.nan_to_num(Mm, nan=0.0, posinf=0.0, neginf=0.0)
            rw = np.stack([r1.hi - r1.lo, r2.hi - r2.lo], 1)
            score = np.linalg.norm(Mm, axis=1) * np.nan_to_num(rw, nan=0.0, posinf=1e300)
            first = np.where(score[:, 0] >= score[:, 1], 0, 1)
            col = Mm[np.arange(N), :, first]
            nrm = np.linalg.norm(col, axis=1)
            good = nrm > 0
            q1 = np.where(good[:, None], col / np.where(good, nrm, 1.0)[:, None], np.array([1.0, 0.0]))
            Q = np.stack([np.stack([q1[:, 0], -q1[:, 1]], 1), np.stack([q1[:, 1], q1[:, 0]], 1)], 1)
            # rigorous inverse of the float matrix Q: adj(Q) / det(Q) in intervals
            a, b, c, d = (ia.Interval(Q[:, i, k]) for i, k in ((0, 0), (0, 1), (1, 0), (1, 1)))
            det = a * d - b * c
            Qi = [d / det, -b / det, -c / det, a / det]
            yh_new = np.stack([v1.mid, v2.mid], 1)
            dv1, dv2 = v1 - yh_new[:, 0], v2 - yh_new[:, 1]
            QiM = [Qi[0] * M[0] + Qi[1] * M[2], Qi[0] * M[1] + Qi[1] * M[3],
                   Qi[2] * M[0] + Qi[3] * M[2], Qi[2] * M[1] + Qi[3] * M[3]]
            r1n = QiM[0] * r1 + QiM[1] * r2 + Qi[0] * dv1 + Qi[1] * dv2
            r2n = QiM[2] * r1 + QiM[3] * r2 + Qi[2] * dv1 + Qi[3] * dv2
            Y1n = yh_new[:, 0] + (r1n * Q[:, 0, 0] + r2n * Q[:, 0, 1])
            Y2n = yh_new[:, 1] + (r1n * Q[:, 1, 0] + r2n * Q[:, 1, 1])
            y1 = _clip_iv(ia.Interval(np.maximum(Y1n.lo, D1.lo), np.minimum(Y1n.hi, D1.hi)))
            y2 = _clip_iv(ia.Interval(np.maximum(Y2n.lo, D2.lo), np.minimum(Y2n.hi, D2.hi)))
            ok &= (y1.lo <= y1.hi) & (y2.lo <= y2.hi)
            yh, A, r1, r2 = np.nan_to_num(yh_new), Q, _clip_iv(r1n), _clip_iv(r2n)
            # rectangle: centre ŷ + Q·mid(r), half-extents rad(r) (rounded up)
            mr = np.stack([r1.mid, r2.mid], 1)
            rect_c[:, j + 1] = yh + np.einsum("nij,nj->ni", Q, mr)
            rect_Q[:, j + 1] = Q
            rect_e[:, j + 1] = np.stack([up(np.maximum(r1.hi - mr[:, 0], mr[:, 0] - r1.lo)),
                                         up(np.maximum(r2.hi - mr[:, 1], mr[:, 1] - r2.lo))], 1)
    img_lo = np.stack([y1.lo, y2.lo], 1)
    img_hi = np.stack([y1.hi, y2.hi], 1)
    ok &= np.all(np.isfinite(img_lo) & np.isfinite(img_hi), axis=1)
    ok &= np.all(np.isfinite(tube_lo) & np.isfinite(tube_hi), axis=(1, 2))
    ok &= np.all(np.isfinite(rect_c), axis=(1, 2)) & np.all(np.isfinite(rect_e), axis=(1, 2))
    ok &= np.all(np.isfinite(chord), axis=(1, 2))
    return FlowEnclosures(tube_lo, tube_hi, img_lo, img_hi, ok, rect_c, rect_Q, rect_e, chord)


@dataclasses.dataclass
class FlowEnclosures:
    """Rigorous enclosures of the flow from N cells (see :func:`flow_enclosures`)."""

    tube_lo: np.ndarray   # (N, S, 2) tube boxes: y(t) for t in the s-th sub-interval
    tube_hi: np.ndarray
    img_lo: np.ndarray    # (N, 2) box holding y(horizon)
    img_hi: np.ndarray
    ok: np.ndarray        # (N,) every a-priori enclosure verified, all finite
    rect_c: np.ndarray    # (N, J+1, 2) Lohner set at step end j: c + Q·[−e, e]
    rect_Q: np.ndarray    # (N, J+1, 2, 2)
    rect_e: np.ndarray    # (N, J+1, 2)
    chord: np.ndarray     # (N, J, 2) |y(t) − chord| bound on step j (h²/8·max|ÿ|)

    def sweep_queries(self):
        """Per cell, J sweep polygons (step j: conv of two congruent rectangles) + the image.

        Returns (owner, c0, c1, Q, e): the set swept on step j lies in
        conv((c0 + Q·[−e, e]) ∪ (c1 + Q·[−e, e])) — the Lohner sets at both ends
        written in the frame of the first, grown to common extents and by the
        chord bound (linear interpolation error of each trajectory); the last row
        of each cell is its image rectangle at the horizon (c0 = c1).
        """
        N, J1 = self.rect_c.shape[:2]
        J = J1 - 1
        Q0 = self.rect_Q[:, :-1]                                   # (N, J, 2, 2)
        Q1 = self.rect_Q[:, 1:]
        R = np.abs(np.einsum("njki,njkl->njil", Q0, Q1))          # |Q0ᵀ Q1|
        e1 = np.einsum("njil,njl->nji", R, self.rect_e[:, 1:])
        m = np.einsum("njki,njk->nji", np.abs(Q0), self.chord)     # |Q0ᵀ|·chord
        e = np.maximum(self.rect_e[:, :-1], e1) + m
        e = e * (1 + 1e-9) + 1e-9                                   # float slack of the frame change
        c0, c1 = self.rect_c[:, :-1], self.rect_c[:, 1:]
        owner = np.repeat(np.arange(N), J + 1)
        C0 = np.concatenate([c0, self.rect_c[:, -1:]], axis=1).reshape(-1, 2)
        C1 = np.concatenate([c1, self.rect_c[:, -1:]], axis=1).reshape(-1, 2)
        QQ = np.concatenate([Q0, self.rect_Q[:, -1:]], axis=1).reshape(-1, 2, 2)
        EE = np.concatenate([e, self.rect_e[:, -1:] * (1 + 1e-9) + 1e-9], axis=1).reshape(-1, 2)
        return owner, C0, C1, QQ, EE


@numba.njit(cache=True)
def _covered_sweeps(c0, c1, Q, e, cumx, root, g, n):
    """For each query: is conv((c0 + Q[−e,e]) ∪ (c1 + Q[−e,e])) inside the kept raster cells?

    Row by row (raster strips in y), the polygon's x-range in the strip is the
    union of the x-ranges of its 12 candidate edges (both rectangles' edges and
    the 4 corner-to-corner segments, which include every hull edge); the strip
    and the x-range are widened by a relative 1e-9 so float rounding can only
    make the answer False more often.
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
        ymin = P[0, 1]
        ymax = P[0, 1]
        finite = True
        for k in range(8):
            if not (np.isfinite(P[k, 0]) and np.isfinite(P[k, 1])):
                finite = False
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


# ------------------------------------------------------------------ result
@dataclasses.dataclass
class ViableSet:
    """Cells (K, 2, 2) of a follow set from which the Ψ-flow provably stays in the cells."""

    cells: np.ndarray
    box: np.ndarray
    field: VectorField
    horizon: float
    stats: dict

    @property
    def area(self) -> float:
        c = self.cells
        return float(np.prod(c[:, :, 1] - c[:, :, 0], axis=1).sum()) if len(c) else 0.0

    def contains(self, points) -> np.ndarray:
        """True where a point lies in a kept (closed) cell."""
        return _BoxIndex.of(self, "cells").contains(points)

    def plot(self, ax=None, color="#1f4fff", label="viable set V", alpha=0.45):
        import matplotlib.pyplot as plt
        from matplotlib.collections import PolyCollection
        if ax is None:
            _, ax = plt.subplots(figsize=(7, 7))
        c = self.cells
        if len(c):
            verts = np.stack([np.stack([c[:, 0, 0], c[:, 1, 0]], 1), np.stack([c[:, 0, 1], c[:, 1, 0]], 1),
                              np.stack([c[:, 0, 1], c[:, 1, 1]], 1), np.stack([c[:, 0, 0], c[:, 1, 1]], 1)], 1)
            ax.add_collection(PolyCollection(verts, facecolors=color, edgecolors="none", alpha=alpha,
                                             label=label))
        ax.set_xlim(self.box[0])
        ax.set_ylim(self.box[1])
        ax.set_aspect("equal")
        return ax


def viable_set(paving: Paving, field: VectorField | None = None, cell_size: float | None = None,
               horizon: float | None = None, dt: float | None = None, order: int = 4, n_sub: int = 2,
               progress: bool | None = None, max_iter: int = 100_000) -> ViableSet:
    """Largest union of INSIDE cells (at this resolution) from which the Ψ-flow provably stays in it.

    Parameters
    ----------
    paving : Paving
        A follow set (its INSIDE boxes are the candidates).
    field : VectorField
        Ψ (default: the paving's field).
    cell_size : float
        Cells are INSIDE boxes split to at most this side [m] (default 0.5 m, ≥ 4·eps).
    horizon : float
        Flow time per abstraction step [s] (default: 1/6 of the field's period).
    dt : float
        Taylor step [s] (default: 1/120 of the field's period).
    order : int
        Taylor order K of the enclosures.
    """
    field = paving.field if field is None else field
    if field is None:
        raise ValueError("viable_set: parameter 'field' is required (the paving has none)")
    period = float(getattr(field, "period", 2 * math.pi))
    cell_size = max(0.5, 4 * float(paving.eps)) if cell_size is None else float(cell_size)
    horizon = period / 6 if horizon is None else float(horizon)
    dt = period / 120 if dt is None else float(dt)
    for name, v in (("cell_size", cell_size), ("horizon", horizon), ("dt", dt)):
        if not (math.isfinite(v) and v > 0):
            raise ValueError(f"viable_set: parameter {name!r} must be a finite number > 0, got {v!r}")
    t0 = time.perf_counter()
    root = np.asarray(paving.box, dtype=float)
    cells = split_cells(paving.inside, cell_size)
    # the raster resolves cells down to side/MAX_RASTER; finer cells are dropped (sound: V shrinks)
    raster = _Raster.fitting(root, cells)
    ranges, on_raster = raster.placed(cells)
    cells, ranges = cells[on_raster], ranges[on_raster]
    if len(cells) == 0:
        return ViableSet(cells, root, field, horizon, {"iterations": 0, "candidate_cells": 0,
                                                       "kept_cells": 0, "seconds": 0.0})
    bar = None
    if progress or (progress is None and len(cells) > 20_000):
        from tqdm.auto import tqdm
        bar = tqdm(total=2, desc="viable set (flow enclosures, fixed point)", leave=False)
    fe = flow_enclosures(field, cells, horizon, dt, order, n_sub)
    if bar is not None:
        bar.update(1)
    n = len(cells)
    owner, C0, C1, QQ, EE = fe.sweep_queries()
    J1 = C0.shape[0] // n                      # J sweeps + 1 image per cell
    is_image = (np.arange(len(owner)) % J1) == J1 - 1
    # (a) the tube must stay in the follow set's INSIDE cells (static: all candidate cells)
    raster.build(ranges, np.ones(n, dtype=bool))
    tube_q = np.nonzero(~is_image & fe.ok[owner])[0]
    tube_bad = ~raster.covered_sweeps(C0[tube_q], C1[tube_q], QQ[tube_q], EE[tube_q])
    keep = fe.ok.copy()
    keep[np.unique(owner[tube_q[tube_bad]])] = False
    # (b) the image at the horizon must land in kept cells: greatest fixed point
    img_q = np.nonzero(is_image)[0]
    raster.build(ranges, keep)
    it = 0
    while it < max_iter:
        check_time("viable_set", f"fixed point iteration {it}, {int(keep.sum())} of {n} cells kept")
        it += 1
        idx = img_q[keep[owner[img_q]]]
        bad = ~raster.covered_sweeps(C0[idx], C1[idx], QQ[idx], EE[idx])
        drop = np.unique(owner[idx[bad]])
        log.debug("viable_set iteration %d: removing %d of %d cells", it, drop.size, int(keep.sum()))
        if drop.size == 0:
            break
        keep[drop] = False
        raster.remove(ranges[drop])
    else:
        raise RuntimeError(f"viable_set: no fixed point after max_iter={max_iter} iterations")
    if bar is not None:
        bar.update(1)
        bar.close()
    stats = {"iterations": it, "candidate_cells": int(n), "kept_cells": int(keep.sum()),
             "enclosure_failures": int((~fe.ok).sum()), "cell_size": cell_size, "horizon": horizon,
             "dt": dt, "order": order, "raster": [int(v) for v in raster.n],
             "seconds": time.perf_counter() - t0}
    log.info("viable_set: %d of %d cells kept after %d iterations (%.2f s)",
             stats["kept_cells"], n, it, stats["seconds"])
    return ViableSet(cells[keep], root, field, horizon, stats)
