"""State constraints as inclusion tests over batches of boxes.

Each constraint maps a :class:`~followset.enclosure.BoxEnclosure` (the robot's
configuration γ(y) enclosed over N boxes) to N verdicts, named by what they
prove about *every* y of the box:

* ``INSIDE``    — the constraint holds (proven with outward-rounded arithmetic);
* ``OUTSIDE``   — the constraint is violated;
* ``UNDECIDED`` — neither could be proven at this box size.

Verdicts combine with ``min``: a box is INSIDE for a set of constraints when it is
INSIDE for all, OUTSIDE when it is OUTSIDE for one.
"""

from __future__ import annotations

import dataclasses
import math
from enum import IntEnum
from fractions import Fraction
from typing import Any, Iterable, Mapping

import mpmath
import numpy as np

from . import interval as ia
from . import jsoncheck
from .enclosure import BoxEnclosure, Part
from .envelope import ROW_INFO, Envelope
from .fields import ConstantSpeed
from .interval.rounding import down, up

__all__ = ["Verdict", "Constraint", "HitchAngle", "Obstacles", "Workspace", "ActuatorEnvelope", "validate_polygon",
           "check_box", "constraint_from_dict", "combine"]


class Verdict(IntEnum):
    OUTSIDE = 0     # proven: the constraint is violated for every y of the box
    UNDECIDED = 1   # not proven either way
    INSIDE = 2      # proven: the constraint holds for every y of the box


def combine(verdicts: Iterable[np.ndarray]) -> np.ndarray:
    out = None
    for v in verdicts:
        out = v if out is None else np.minimum(out, v)
    return out


class Constraint:
    """Base class. Subclasses implement :meth:`verdict` and :meth:`to_dict`."""

    def verdict(self, enc: BoxEnclosure) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError

    def to_dict(self) -> dict:  # pragma: no cover - abstract
        raise NotImplementedError


def _tan_enclosure(deg: float) -> tuple[float, float]:
    """[lo, hi] floats around the real tan(deg·π/180)."""
    with mpmath.workprec(200):
        t = mpmath.tan(mpmath.mpf(deg) * mpmath.pi / 180)
        f = float(t)
        lo = f if mpmath.mpf(f) <= t else float(down(f))
        hi = f if mpmath.mpf(f) >= t else float(up(f))
    return lo, hi


@dataclasses.dataclass(frozen=True)
class HitchAngle(Constraint):
    """|x3 − x4| ≤ max_deg (internal collision between tank and trailer).

    On the follow manifold tan(x3 − x4) = ℓ·κ(y), κ = det(Ψ, L²_Ψ y)/|Ψ|³: the
    test needs no atan2 and does not depend on the field's time scaling.
    Domain: 0 < max_deg < 90 (the forward branch has |x3 − x4| < 90°).
    """

    max_deg: float = 70.0   # [deg]

    def __post_init__(self):
        if not (isinstance(self.max_deg, (int, float)) and math.isfinite(self.max_deg)
                and 0.0 < self.max_deg < 90.0):
            raise ValueError(f"HitchAngle: parameter 'max_deg' must be in (0, 90), got {self.max_deg!r}")

    @property
    def tan_bounds(self) -> tuple[float, float]:
        return _tan_enclosure(float(self.max_deg))

    @property
    def max_rad(self) -> float:
        return math.radians(self.max_deg)

    def verdict(self, enc: BoxEnclosure) -> np.ndarray:
        # g = ℓ²det² − tan²θ·|Ψ|⁶ in mean-value form: sign-definite on a box decides it
        t_lo, t_hi = self.tan_bounds
        tan_sq = ia.sqr(ia.Interval(t_lo, t_hi))
        g = enc.hitch_poly(tan_sq)
        out = np.full(g.shape, Verdict.UNDECIDED, dtype=np.int8)
        out[(g.hi <= 0) & enc.defined] = Verdict.INSIDE
        out[(g.lo > 0) & enc.defined] = Verdict.OUTSIDE
        return out

    def to_dict(self) -> dict:
        return {"type": "HitchAngle", "max_deg": float(self.max_deg)}


# ---------------------------------------------------------------- polygons
def _orient(a, b, c) -> Fraction:
    """Exact orientation (twice the signed area) of a, b, c (Fractions)."""
    return (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])


def _segments_intersect(p1, p2, q1, q2) -> bool:
    d1, d2 = _orient(q1, q2, p1), _orient(q1, q2, p2)
    d3, d4 = _orient(p1, p2, q1), _orient(p1, p2, q2)
    if ((d1 > 0) != (d2 > 0)) and d1 != 0 and d2 != 0 and ((d3 > 0) != (d4 > 0)) and d3 != 0 and d4 != 0:
        return True

    def on_seg(a, b, c):
        return (min(a[0], b[0]) <= c[0] <= max(a[0], b[0])
                and min(a[1], b[1]) <= c[1] <= max(a[1], b[1]))
    return ((d1 == 0 and on_seg(q1, q2, p1)) or (d2 == 0 and on_seg(q1, q2, p2))
            or (d3 == 0 and on_seg(p1, p2, q1)) or (d4 == 0 and on_seg(p1, p2, q2)))


def validate_polygon(vertices, name: str = "polygon") -> np.ndarray:
    """Check a simple polygon and return it counter-clockwise, shape (n, 2).

    Errors (ValueError, naming ``name``): fewer than 3 vertices, non-finite
    coordinates, repeated consecutive vertices, zero area, self-intersection.
    All predicates are exact (rational arithmetic on the float coordinates).
    """
    try:
        v = np.asarray(vertices, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}: vertices must be numbers, got {vertices!r}") from exc
    if v.ndim != 2 or v.shape[1] != 2:
        raise ValueError(f"{name}: vertices must have shape (n, 2), got {v.shape}")
    if len(v) > 1 and np.array_equal(v[0], v[-1]):
        v = v[:-1]  # closed ring given
    if len(v) < 3:
        raise ValueError(f"{name}: a polygon needs at least 3 vertices, got {len(v)}")
    if not np.all(np.isfinite(v)):
        raise ValueError(f"{name}: vertices must be finite, got {v.tolist()}")
    P = [(Fraction(float(a)), Fraction(float(b))) for a, b in v]
    n = len(P)
    for i in range(n):
        if P[i] == P[(i + 1) % n]:
            raise ValueError(f"{name}: repeated vertex {v[i].tolist()} at index {i}")
    area2 = sum(P[i][0] * P[(i + 1) % n][1] - P[(i + 1) % n][0] * P[i][1] for i in range(n))
    problem = _self_intersection(P)
    # a symmetric bow-tie has zero net area but crossing edges: name the crossing, the cause;
    # zero area without a crossing (collinear vertices) is reported as such
    if problem is not None and (area2 != 0 or problem[0] == "cross"):
        kind, a, b = problem
        raise ValueError(f"{name}: self-intersecting (edges {a} and {b} {kind})")
    if area2 == 0:
        raise ValueError(f"{name}: zero area")
    if area2 < 0:
        v = v[::-1].copy()
    return v


def _self_intersection(P) -> tuple[str, int, int] | None:
    """The first pair of edges (in index order) that cross or fold back: ("cross" | "fold back", a, b)."""
    n = len(P)
    for i in range(n):
        for j in range(i + 1, n):
            if j == i + 1 or (i == 0 and j == n - 1):
                # adjacent edges share a vertex; they must not overlap (collinear fold-back)
                a, b = (i, j) if j == i + 1 else (j, i)
                p, q, r = P[a], P[(a + 1) % n], P[(b + 1) % n]
                if _orient(p, q, r) == 0 and ((q[0] - p[0]) * (r[0] - q[0]) + (q[1] - p[1]) * (r[1] - q[1])) < 0:
                    return "fold back", a, b
                continue
            if _segments_intersect(P[i], P[(i + 1) % n], P[j], P[(j + 1) % n]):
                return "cross", i, j
    return None


def _is_convex(P) -> bool:
    n = len(P)
    return all(_orient(P[i], P[(i + 1) % n], P[(i + 2) % n]) >= 0 for i in range(n))


def convex_pieces(v: np.ndarray) -> list[np.ndarray]:
    """Split a CCW simple polygon into convex pieces whose union is exactly the polygon.

    Ear clipping in exact arithmetic, then greedy merging of neighbouring pieces
    while the union stays convex (Hertel-Mehlhorn). Vertices are the polygon's own
    floats, so the pieces cover the polygon exactly.
    """
    P = [(Fraction(float(a)), Fraction(float(b))) for a, b in v]
    if _is_convex(P):
        return [v.copy()]
    idx = list(range(len(P)))
    tris = []
    guard = 0
    while len(idx) > 3:
        guard += 1
        if guard > 10 * len(P) ** 2:
            raise ValueError("polygon: triangulation failed (is it simple?)")
        m = len(idx)
        for k in range(m):
            i0, i1, i2 = idx[(k - 1) % m], idx[k], idx[(k + 1) % m]
            a, b, c = P[i0], P[i1], P[i2]
            if _orient(a, b, c) <= 0:
                continue
            if any(_orient(a, b, P[j]) >= 0 and _orient(b, c, P[j]) >= 0 and _orient(c, a, P[j]) >= 0
                   for j in idx if j not in (i0, i1, i2)):
                continue
            tris.append([i0, i1, i2])
            idx.pop(k)
            break
    tris.append(idx[:])
    pieces = [t[:] for t in tris]
    merged = True
    while merged:
        merged = False
        for i in range(len(pieces)):
            for j in range(i + 1, len(pieces)):
                u = _merge(pieces[i], pieces[j])
                if u is not None and _is_convex([P[k] for k in u]):
                    pieces[i] = u
                    pieces.pop(j)
                    merged = True
                    break
            if merged:
                break
    return [v[p].copy() for p in pieces]


def _merge(a: list[int], b: list[int]):
    """Union of two CCW index rings sharing exactly one edge (a[i]→a[i+1] = b[j+1]→b[j])."""
    na, nb = len(a), len(b)
    for i in range(na):
        s, t = a[i], a[(i + 1) % na]
        for j in range(nb):
            if b[j] == t and b[(j + 1) % nb] == s:
                ring = [a[(i + 1 + k) % na] for k in range(na)]       # t ... s
                ring += [b[(j + 2 + k) % nb] for k in range(nb - 2)]  # b after s back before t
                return ring
    return None


@dataclasses.dataclass(frozen=True)
class _Piece:
    verts: np.ndarray        # (m, 2) CCW convex
    normals: np.ndarray      # (m, 2) outward edge normals (any floats: every axis is valid)
    proj_lo: np.ndarray      # (m,) lower bound of min_v v·n
    proj_lo_hi: np.ndarray   # (m,) upper bound of min_v v·n
    proj_hi: np.ndarray      # (m,) upper bound of max_v v·n
    proj_hi_lo: np.ndarray   # (m,) lower bound of max_v v·n
    bbox: np.ndarray         # (2, 2) [[xmin, xmax], [ymin, ymax]]

    @classmethod
    def build(cls, verts: np.ndarray) -> "_Piece":
        e = np.roll(verts, -1, axis=0) - verts
        normals = np.stack([e[:, 1], -e[:, 0]], axis=1)
        # rigorous projections v·n of every vertex on every normal
        lo = np.empty((len(verts), len(verts)))
        hi = np.empty_like(lo)
        for k, (nx, ny) in enumerate(normals):
            p = ia.Interval(verts[:, 0]) * float(nx) + ia.Interval(verts[:, 1]) * float(ny)
            lo[k], hi[k] = p.lo, p.hi
        bbox = np.array([[verts[:, 0].min(), verts[:, 0].max()],
                         [verts[:, 1].min(), verts[:, 1].max()]])
        return cls(verts, normals, lo.min(axis=1), hi.min(axis=1), hi.max(axis=1), lo.max(axis=1), bbox)


def _dot_rel(vx, vy, c1: ia.Interval, c2: ia.Interval, a1: ia.Interval, a2: ia.Interval):
    """(v − c)·a for float vertices v (m,) against N boxes: Interval (N, m)."""
    ex = (-c1[:, None]) + vx[None, :]
    ey = (-c2[:, None]) + vy[None, :]
    return ex * a1[:, None] + ey * a2[:, None]


def _sat_pair(part: Part, piece: _Piece, rows: np.ndarray):
    """Separation / certain overlap of a part and a convex piece, for the given box rows.

    Separating axis theorem: two convex polygons are disjoint iff some edge
    normal of one of them separates their projections. Candidate axes: the
    part's own axes (interval-valued, per y) and the piece's edge normals.
    * separated on an axis for every y of the box  ⇒ disjoint (INSIDE for the pair);
    * projections overlap on every candidate axis for every y ⇒ they intersect
      (OUTSIDE: the closed shapes touch or overlap).
    """
    c1, c2, a1, a2 = part.c1[rows], part.c2[rows], part.a1[rows], part.a2[rows]
    hl, hw = part.half_length, part.half_width
    vx, vy = piece.verts[:, 0], piece.verts[:, 1]
    n = len(rows)
    separated = np.zeros(n, dtype=bool)
    overlap = np.ones(n, dtype=bool)
    # part axes: a and a⊥ = (−a2, a1)
    for (b1, b2, h) in ((a1, a2, hl), (-a2, a1, hw)):
        p = _dot_rel(vx, vy, c1, c2, b1, b2)
        separated |= (p.lo.min(axis=1) > h) | (p.hi.max(axis=1) < -h)
        overlap &= (p.hi.min(axis=1) <= h) & (p.lo.max(axis=1) >= -h)
    # piece axes (fixed floats)
    for k, (nx, ny) in enumerate(piece.normals):
        nx, ny = float(nx), float(ny)
        cn = c1 * nx + c2 * ny
        r = ia.absolute(a1 * nx + a2 * ny) * hl
        if hw:
            r = r + ia.absolute(a2 * (-nx) + a1 * ny) * hw  # |a⊥·n|, a⊥ = (−a2, a1)
        lo_set = cn - r   # lower end of the part's projection (interval over y)
        hi_set = cn + r
        separated |= (lo_set.lo > piece.proj_hi[k]) | (hi_set.hi < piece.proj_lo[k])
        overlap &= (lo_set.hi <= piece.proj_hi_lo[k]) & (hi_set.lo >= piece.proj_lo_hi[k])
    return separated, overlap


@dataclasses.dataclass(frozen=True, eq=False)
class Obstacles(Constraint):
    """No part of the robot (tank, trailer, hitch) touches any obstacle polygon.

    ``polygons``: a sequence of simple polygons (n ≥ 3 vertices each, convex or
    not, either orientation). Each is split into convex pieces whose union is
    exactly the polygon; the robot is safe if every part is separated from every
    piece (SAT), and in collision if some part certainly overlaps some piece.
    """

    polygons: tuple = ()

    def __post_init__(self):
        if isinstance(self.polygons, np.ndarray) and self.polygons.ndim == 2:
            raise ValueError("Obstacles: parameter 'polygons' must be a list of polygons; "
                             "wrap a single polygon in a list")
        polys = tuple(validate_polygon(p, name=f"Obstacles: polygon {i}")
                      for i, p in enumerate(self.polygons))
        object.__setattr__(self, "polygons", polys)
        pieces = [_Piece.build(c) for p in polys for c in convex_pieces(p)]
        object.__setattr__(self, "_pieces", pieces)

    def __eq__(self, other):
        return (isinstance(other, Obstacles) and len(self.polygons) == len(other.polygons)
                and all(np.array_equal(a, b) for a, b in zip(self.polygons, other.polygons)))

    def __hash__(self):
        return hash(tuple(p.tobytes() for p in self.polygons))

    @property
    def pieces(self) -> list[np.ndarray]:
        return [p.verts for p in self._pieces]

    def verdict(self, enc: BoxEnclosure) -> np.ndarray:
        N = enc.y1.shape[0]
        out = np.full(N, Verdict.INSIDE, dtype=np.int8)
        if not self._pieces:
            return out
        radius = enc.robot.bounding_radius
        for part in enc.parts():
            # broad phase: the part's reach is within `radius` of the trailer-centre box
            for piece in self._pieces:
                bb = piece.bbox
                near = ((enc.y1.hi + radius >= bb[0, 0]) & (enc.y1.lo - radius <= bb[0, 1])
                        & (enc.y2.hi + radius >= bb[1, 0]) & (enc.y2.lo - radius <= bb[1, 1]))
                rows = np.nonzero(near & (out != Verdict.OUTSIDE))[0]
                if rows.size == 0:
                    continue
                sep, ovl = _sat_pair(part, piece, rows)
                cur = out[rows]
                cur = np.where(ovl, Verdict.OUTSIDE, np.where(sep, cur, np.minimum(cur, Verdict.UNDECIDED)))
                out[rows] = cur
        return out

    def to_dict(self) -> dict:
        return {"type": "Obstacles", "polygons": [p.tolist() for p in self.polygons]}


@dataclasses.dataclass(frozen=True)
class Workspace(Constraint):
    """The whole robot stays in the closed box ``bounds = ((xmin, xmax), (ymin, ymax))``."""

    bounds: tuple = ((-30.0, 30.0), (-30.0, 30.0))   # [m]

    def __post_init__(self):
        b = check_box(self.bounds, "Workspace: parameter 'bounds'")
        object.__setattr__(self, "bounds", tuple(tuple(map(float, r)) for r in b))

    def verdict(self, enc: BoxEnclosure) -> np.ndarray:
        (x0, x1), (y0, y1) = self.bounds
        N = enc.y1.shape[0]
        inside = np.ones(N, dtype=bool)
        outside = np.zeros(N, dtype=bool)
        for part in enc.parts():
            for X, Y in part.corners():
                inside &= (X.lo >= x0) & (X.hi <= x1) & (Y.lo >= y0) & (Y.hi <= y1)
                outside |= (X.lo > x1) | (X.hi < x0) | (Y.lo > y1) | (Y.hi < y0)
        out = np.full(N, Verdict.UNDECIDED, dtype=np.int8)
        out[inside] = Verdict.INSIDE
        out[outside] = Verdict.OUTSIDE
        return out

    def to_dict(self) -> dict:
        return {"type": "Workspace", "bounds": [list(r) for r in self.bounds]}


# ------------------------------------------------------------------- actuator envelope (design §2.3)
def _const(v: float) -> ia.Interval:
    return ia.Interval(float(v))


@dataclasses.dataclass(frozen=True)
class ActuatorEnvelope(Constraint):
    """The steady backup's flat state and inputs at y lie in the agent's flat-mode envelope minus ``reserve``.

    docs/design/shield_proof.md §2.2-2.3. ``envelope``: :class:`followset.envelope.Envelope`; ``speed``: v
    [m/s] (finite > 0) of Ψ_v = v·Ψ/|Ψ|, or None for the field as is; ``reserve`` ρ in [0, 1): every bound b
    becomes (1 − ρ)·b; ``error_radius`` ε ≥ 0 [m/s]: the speed band [v_min + ε, (1 − ρ)·v_max − ε] and the
    coupled acceleration row at z3 ± ε leave room for a speed error |e| ≤ ε (design §2.2 "speed band").

    The rows (each "lhs ≤ rhs", named as in :data:`followset.envelope.ROW_INFO`; a1 = ż4, a2 = ż6):
    speed=None: speed_lo v_min + ε ≤ z3, speed_hi z3 ≤ (1−ρ)v_max − ε, accel |z4| ≤ (1−ρ)A, turn_rate
    |z6| ≤ (1−ρ)ω, jerk |a1| ≤ (1−ρ)J, turn_accel |a2| ≤ (1−ρ)T, turn_coupled |z6 + a2/g| ≤ (1−ρ)ω,
    accel_coupled_hi z4 + a1/g ≤ (1−ρ)acc_hi(z3 + ε), accel_coupled_lo (1−ρ)acc_lo(z3 − ε) ≤ z4 + a1/g.
    speed=v: z3 = v, z4 = a1 = 0 (accel and jerk hold), z6 = vκ, a2 = v²·dκ/ds; the same rows otherwise.

    Evaluated on the *base* field's enclosure (Ψ; ``enc.field`` may also be a ConstantSpeed, whose base is then
    used and whose speed must equal ``speed``, or gives it when ``speed`` is None) from the derived quantity
    ``flat_terms`` = [n², p2, d2, p3, d3] (mean-value ∩ natural form, cached on the enclosure), with n² also
    intersected with Ψ1² + Ψ2². The inputs follow by outward-rounded interval division (design §2.1:
    z3 = n, z4 = p2/n, z6 = d2/n², a1 = p3/n + d2²/n³, a2 = d3/n² − 2p2d2/n⁴, κ = d2/n³,
    dκ/ds = (d3·n² − 3d2p2)/n⁶ ∩ (d3/n⁴ − 3d2p2/n⁶)). A ratio test |x/n^k| ≤ c by interval division is the
    sign test |x| − c·n^k ≤ 0 on the same enclosures (|x|.hi/n^k.lo ≤ c), so no tightness is lost by dividing.

    Verdict: INSIDE if every row is proved for the whole box (and n².lo > 0); OUTSIDE if one row is proved
    violated for the whole box; UNDECIDED otherwise. A row that divides by n may prove OUTSIDE only where
    n².lo > 0 (Ψ may vanish elsewhere, where the inputs are undefined); the speed rows need no division and
    may (the speed is then below v_min + ε wherever Ψ is defined, and γ is undefined where Ψ = 0).
    """

    envelope: Envelope = Envelope()
    speed: float | None = None    # [m/s]
    reserve: float = 0.25         # [-]
    error_radius: float = 0.0     # [m/s]

    def __post_init__(self):
        if not isinstance(self.envelope, Envelope):
            raise ValueError(f"ActuatorEnvelope: parameter 'envelope' must be a followset.envelope.Envelope, "
                             f"got {type(self.envelope).__name__}")
        v = self.speed
        if v is not None:
            if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, float, np.integer, np.floating)) \
                    or not (math.isfinite(float(v)) and float(v) > 0):
                raise ValueError(f"ActuatorEnvelope: parameter 'speed' must be None or a finite number > 0 [m/s], "
                                 f"got {v!r}")
            object.__setattr__(self, "speed", float(v))
        r = self.reserve
        if isinstance(r, (bool, np.bool_)) or not isinstance(r, (int, float, np.integer, np.floating)) \
                or not (0.0 <= float(r) < 1.0):
            raise ValueError(f"ActuatorEnvelope: parameter 'reserve' must be a number in [0, 1), got {r!r}")
        object.__setattr__(self, "reserve", float(r))
        e = self.error_radius
        if isinstance(e, (bool, np.bool_)) or not isinstance(e, (int, float, np.integer, np.floating)) \
                or not (math.isfinite(float(e)) and float(e) >= 0):
            raise ValueError(f"ActuatorEnvelope: parameter 'error_radius' must be a finite number >= 0 [m/s], "
                             f"got {e!r}")
        object.__setattr__(self, "error_radius", float(e))

    # -- enclosures ---------------------------------------------------------------------------------------
    def _base_and_speed(self, enc: BoxEnclosure):
        field, v = enc.field, self.speed
        if isinstance(field, ConstantSpeed):
            if v is None:
                v = field.speed
            elif v != field.speed:
                raise ValueError(f"ActuatorEnvelope: parameter 'speed' ({v} m/s) differs from the enclosure's "
                                 f"ConstantSpeed field ({field.speed} m/s)")
            field = field.base
        return field, v

    @staticmethod
    def flat_terms(enc: BoxEnclosure, field) -> tuple[ia.Interval, ...]:
        """[n², p2, d2, p3, d3] of ``field`` over the enclosure's boxes (cached on ``enc``)."""
        cache = enc.error_free.setdefault("actuator_flat_terms", {})      # of the boxes alone: see quantities
        out = cache.get(field)
        if out is None:
            ev = field.interval_centered if enc.centered else field.interval
            n2, p2, d2, p3, d3 = ev("flat_terms", enc.y1, enc.y2)
            P, Q = enc.psi if field is enc.field else ev("psi", enc.y1, enc.y2)
            n2 = ia.intersect(ia.intersect(n2, ia.sqr(P) + ia.sqr(Q)),
                              ia.Interval(np.zeros_like(n2.lo), np.full_like(n2.hi, np.inf)))
            out = cache[field] = (n2, p2, d2, p3, d3)
        return out

    def quantities(self, enc: BoxEnclosure) -> dict[str, ia.Interval]:
        """Enclosures over each box of z3, z4, z6, a1, a2, kappa, dkds (the steady backup; design §2.1) and
        ``n2``; whole line where n² may vanish."""
        field, v = self._base_and_speed(enc)
        # every quantity here is of the base field over the boxes (and of v): none depends on enc.error, so it is
        # kept with the enclosure's error-free values (BoxEnclosure.restricted reuses them)
        cache = enc.error_free.setdefault("actuator_quantities", {})
        if (field, v) in cache:
            return cache[(field, v)]
        n2, p2, d2, p3, d3 = self.flat_terms(enc, field)
        with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
            n = ia.sqrt(n2)
            n3 = n2 * n
            n4 = ia.sqr(n2)
            n6 = ia.power(n2, 3)
            kappa = d2 / n3
            dkds = ia.intersect((d3 * n2 - 3.0 * (d2 * p2)) / n6, d3 / n4 - 3.0 * (d2 * p2) / n6)
            if v is None:
                q = {"z3": n, "z4": p2 / n, "z6": d2 / n2, "a1": p3 / n + ia.sqr(d2) / n3,
                     "a2": d3 / n2 - 2.0 * (p2 * d2) / n4}
            else:
                zero = ia.Interval(np.zeros_like(n2.lo))
                q = {"z3": ia.Interval(np.full_like(n2.lo, v)), "z4": zero, "z6": kappa * v, "a1": zero,
                     "a2": dkds * (ia.Interval(v) * v)}
        q.update(kappa=kappa, dkds=dkds, n2=n2)
        cache[(field, v)] = q
        return q

    def rows(self, enc: BoxEnclosure) -> dict[str, tuple[ia.Interval, ia.Interval, bool]]:
        """Each row as (lhs, rhs, divides): the row holds where lhs ≤ rhs; ``divides``: its enclosure divides
        by n (meaningless where n² may vanish)."""
        q = self.quantities(enc)
        e, v = self.envelope, self._base_and_speed(enc)[1]
        k = _const(1.0) - self.reserve                               # 1 − ρ
        eps = self.error_radius
        g = e.envelope_gain
        N = q["n2"].shape
        full = (lambda c: ia.Interval(np.broadcast_to(c.lo, N).copy(), np.broadcast_to(c.hi, N).copy()))
        with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
            z3, z4, z6, a1, a2 = q["z3"], q["z4"], q["z6"], q["a1"], q["a2"]
            acc_in = z4 + a1 / g
            half_g = _const(g) * 0.5

            def acc_hi(z):   # min(A, (g/2)(v_max − z)), increasing bound of the acc row (design §2.2)
                return ia.minimum(_const(e.max_accel), half_g * (e.max_speed - z))

            def acc_lo(z):
                return ia.maximum(_const(-e.max_accel), half_g * (e.min_speed - z))

            rows = {"speed_lo": (full(_const(e.min_speed) + eps), z3, False),
                    "speed_hi": (z3, full(k * e.max_speed - eps), False),
                    "turn_rate": (ia.absolute(z6), full(k * e.max_turn_rate), True),
                    "turn_accel": (ia.absolute(a2), full(k * e.max_turn_accel), True),
                    "turn_coupled": (ia.absolute(z6 + a2 / g), full(k * e.max_turn_rate), True),
                    "accel_coupled_hi": (acc_in, k * acc_hi(z3 + eps), v is None),
                    "accel_coupled_lo": (k * acc_lo(z3 - eps), acc_in, v is None)}
            if v is None:
                rows["accel"] = (ia.absolute(z4), full(k * e.max_accel), True)
                rows["jerk"] = (ia.absolute(a1), full(k * e.max_jerk), True)
        return rows

    def row_verdicts(self, enc: BoxEnclosure) -> dict[str, np.ndarray]:
        """Verdict of each row over each box (:class:`Verdict`, int8)."""
        defined = self.quantities(enc)["n2"].lo > 0
        out = {}
        for name, (lhs, rhs, divides) in self.rows(enc).items():
            ok = defined | (not divides)
            v = np.full(lhs.shape, Verdict.UNDECIDED, dtype=np.int8)
            v[(lhs.hi <= rhs.lo) & ok] = Verdict.INSIDE
            v[(lhs.lo > rhs.hi) & ok] = Verdict.OUTSIDE
            out[name] = v
        return out

    def verdict(self, enc: BoxEnclosure) -> np.ndarray:
        rv = self.row_verdicts(enc)
        out = combine(rv.values())
        defined = self.quantities(enc)["n2"].lo > 0
        return np.where((out == Verdict.INSIDE) & ~defined, Verdict.UNDECIDED, out).astype(np.int8)

    def explain(self, enc: BoxEnclosure, i: int) -> list[dict]:
        """The rows that are not proved on box ``i`` (an int index into the enclosure's batch), worst first:
        dicts with ``row``, ``verdict`` (OUTSIDE / UNDECIDED), ``what`` (the row, :data:`ROW_INFO`),
        ``unit``, ``lhs`` and ``rhs`` ([lo, hi] enclosures over the box) and ``box`` ([[y1 lo, hi], [y2 lo, hi]])."""
        N = enc.y1.shape[0]
        if isinstance(i, (bool, np.bool_)) or not isinstance(i, (int, np.integer)) or not (0 <= i < N):
            raise ValueError(f"ActuatorEnvelope.explain: parameter 'i' must be an int in [0, {N}), got {i!r}")
        rows, rv = self.rows(enc), self.row_verdicts(enc)
        box = [[float(enc.y1.lo[i]), float(enc.y1.hi[i])], [float(enc.y2.lo[i]), float(enc.y2.hi[i])]]
        out = []
        for name, (lhs, rhs, _) in rows.items():
            if rv[name][i] == Verdict.INSIDE:
                continue
            out.append({"row": name, "verdict": Verdict(int(rv[name][i])).name, "what": ROW_INFO[name][0],
                        "unit": ROW_INFO[name][1], "lhs": [float(lhs.lo[i]), float(lhs.hi[i])],
                        "rhs": [float(rhs.lo[i]), float(rhs.hi[i])], "box": box})
        out.sort(key=lambda r: (r["verdict"] != "OUTSIDE", -(r["lhs"][1] - r["rhs"][0])))
        return out

    def describe(self, enc: BoxEnclosure, i: int) -> str:
        """One line naming the worst unproved row of box ``i`` and its enclosure (refusal messages)."""
        rows = self.explain(enc, i)
        if not rows:
            return (f"all rows proved on y in [[{enc.y1.lo[i]:.6g}, {enc.y1.hi[i]:.6g}], "
                    f"[{enc.y2.lo[i]:.6g}, {enc.y2.hi[i]:.6g}]]")
        r = rows[0]
        return (f"row {r['row']} ({r['what']} <= 0) {r['verdict']} on y in {r['box']}: lhs in "
                f"[{r['lhs'][0]:.4g}, {r['lhs'][1]:.4g}] vs rhs in [{r['rhs'][0]:.4g}, {r['rhs'][1]:.4g}] "
                f"{r['unit']}" + (f" (v = {self.speed} m/s, reserve {self.reserve})" if self.speed else ""))

    def to_dict(self) -> dict:
        return {"type": "ActuatorEnvelope", "envelope": self.envelope.to_dict(), "speed": self.speed,
                "reserve": float(self.reserve), "error_radius": float(self.error_radius)}


def check_box(box, name: str) -> np.ndarray:
    """``box`` as a float array ((lo, hi), (lo, hi)), finite with lo < hi; else ValueError naming ``name``."""
    try:
        b = np.asarray(box, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be ((lo, hi), (lo, hi)) numbers, got {box!r}") from exc
    if b.shape != (2, 2):
        raise ValueError(f"{name} must be ((lo, hi), (lo, hi)), got shape {b.shape}: {box!r}")
    if np.any(np.isnan(b)):
        raise ValueError(f"{name} has NaN bounds: {b.tolist()}")
    if not np.all(np.isfinite(b)):
        raise ValueError(f"{name} must be finite, got {b.tolist()}")
    if np.any(b[:, 0] >= b[:, 1]):
        raise ValueError(f"{name} is empty or inverted (need lo < hi): {b.tolist()}")
    return b


_TYPES = {"HitchAngle": HitchAngle, "Obstacles": Obstacles, "Workspace": Workspace,
          "ActuatorEnvelope": ActuatorEnvelope}


#: keys of each type's dict (besides "type")
_KEYS = {"HitchAngle": ("max_deg",), "Obstacles": ("polygons",), "Workspace": ("bounds",),
         "ActuatorEnvelope": ("envelope", "speed", "reserve", "error_radius")}


def constraint_from_dict(d: Mapping[str, Any]) -> Constraint:
    """Inverse of :meth:`Constraint.to_dict` for untrusted input (a certificate manifest).

    Numbers must be reals (not bools or strings), finite and within
    ±:data:`~followset.jsoncheck.MAX_COORD`; polygon and vertex counts are bounded
    (:mod:`followset.jsoncheck`). Errors are ``ValueError`` naming the type, the
    key and the bad value.
    """
    if not isinstance(d, Mapping) or "type" not in d:
        raise ValueError(f"constraint: expected a mapping with a 'type' key, got {jsoncheck.brief(d)}")
    kind = d["type"]
    if not isinstance(kind, str) or kind not in _TYPES:
        raise ValueError(f"constraint: unknown type {jsoncheck.brief(kind)}; known: {sorted(_TYPES)}")
    where = f"constraint {kind}"
    jsoncheck.check_keys({k: v for k, v in d.items() if k != "type"}, where, _KEYS[kind])
    if kind == "HitchAngle":
        return HitchAngle(jsoncheck.number(d.get("max_deg", 70.0), f"{where}: max_deg", lo=0.0, hi=90.0,
                                           lo_open=True, hi_open=True, unit="deg"))
    if kind == "ActuatorEnvelope":
        env = d.get("envelope", {})
        if not isinstance(env, Mapping):
            raise ValueError(f"{where}: envelope: expected an object, got {jsoncheck.brief(env)}")
        for k, v in env.items():
            jsoncheck.number(v, f"{where}: envelope.{k}", lo=0.0, lo_open=True)
        try:
            envelope = Envelope.from_dict(env)
        except ValueError as exc:
            raise ValueError(f"{where}: {exc}") from None
        speed = d.get("speed")
        if speed is not None:
            speed = jsoncheck.number(speed, f"{where}: speed", lo=0.0, lo_open=True, unit="m/s")
        reserve = jsoncheck.number(d.get("reserve", 0.25), f"{where}: reserve", lo=0.0, hi=1.0, hi_open=True)
        radius = jsoncheck.number(d.get("error_radius", 0.0), f"{where}: error_radius", lo=0.0, unit="m/s")
        return ActuatorEnvelope(envelope, speed, reserve, radius)
    if kind == "Workspace":
        if "bounds" not in d:
            return Workspace()
        return Workspace(tuple(map(tuple, jsoncheck.numbers_array(d["bounds"], (2, 2), f"{where}: bounds").tolist())))
    polys = jsoncheck.bounded_list(d.get("polygons", []), f"{where}: polygons", jsoncheck.MAX_POLYGONS,
                                   what="polygons")
    out, total = [], 0
    for i, p in enumerate(polys):
        verts = jsoncheck.bounded_list(p, f"{where}: polygons[{i}]", jsoncheck.MAX_POLYGON_VERTICES,
                                       what="vertices")
        total += len(verts)
        if total > jsoncheck.MAX_TOTAL_VERTICES:
            raise ValueError(f"{where}: polygons: more than {jsoncheck.MAX_TOTAL_VERTICES} vertices in all")
        out.append(jsoncheck.numbers_array(verts, (len(verts), 2), f"{where}: polygons[{i}]"))
    return Obstacles(tuple(out))
