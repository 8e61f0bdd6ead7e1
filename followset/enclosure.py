"""Interval enclosure of the robot's configuration γ(y) over a batch of boxes.

For boxes [y] (two :class:`Interval` arrays), everything the constraints look at
is enclosed once, in this order (all outward rounded):

* Ψ and the curvature terms det(Ψ, L²_Ψ y), |Ψ|² — mean-value form ∩ natural form;
* the trailer heading u = Ψ/|Ψ| = (cos x4, sin x4) — exact range (monotonicity);
* t = tan(x3 − x4) = ℓ·κ = ℓ·det/|Ψ|³ (on the manifold, Section IV);
* cos δ = 1/√(1+t²), sin δ = t/√(1+t²) — exact ranges (monotone in t, |t|);
* the tank heading d = cos δ·u + sin δ·u⊥ = (cos x3, sin x3);
* the three parts as oriented rectangles: trailer (centre y, axis u), hitch
  (centre y + ℓu/2, axis u, zero width), tank (centre y + ℓu, axis d).

Where |Ψ|² may vanish the heading is unknown: u and d are then enclosed by
[-1, 1]² (true for any unit vector) and ``defined`` is False.
"""

from __future__ import annotations

import dataclasses
import functools

import numpy as np

from . import interval as ia
from .fields import VectorField
from .robot import TankTrailer

__all__ = ["Part", "BoxEnclosure", "enclose", "unit_vector_range", "cos_sin_of_atan"]


@dataclasses.dataclass
class Part:
    """Oriented rectangle: centre (c1, c2), unit axis (a1, a2), half-length, half-width."""

    name: str
    c1: ia.Interval
    c2: ia.Interval
    a1: ia.Interval
    a2: ia.Interval
    half_length: float
    half_width: float

    def corners(self):
        """Interval enclosures of the 4 corners: list of (X, Y) (2 for a zero-width part)."""
        hl, hw = self.half_length, self.half_width
        out = []
        for sl in (1.0, -1.0):
            base1 = self.c1 + (sl * hl) * self.a1
            base2 = self.c2 + (sl * hl) * self.a2
            if hw == 0.0:
                out.append((base1, base2))
                continue
            for sw in (1.0, -1.0):
                # axis⊥ = (−a2, a1)
                out.append((base1 - (sw * hw) * self.a2, base2 + (sw * hw) * self.a1))
        return out


class BoxEnclosure:
    """Lazily computed enclosures over boxes [y1] × [y2]; each quantity once, on first use.

    A constraint that needs only the curvature (HitchAngle) never pays for the
    geometry of the parts, and every quantity is shared between constraints.
    """

    def __init__(self, field: VectorField, robot: TankTrailer, y1: ia.Interval, y2: ia.Interval,
                 centered: bool = True):
        self.field = field
        self.robot = robot
        self.y1 = y1
        self.y2 = y2
        self.centered = centered

    def _ev(self, name, *extra):
        f = self.field.interval_centered if self.centered else self.field.interval
        return f(name, self.y1, self.y2, *extra)

    @functools.cached_property
    def psi(self) -> tuple[ia.Interval, ia.Interval]:
        return self._ev("psi")

    @functools.cached_property
    def curvature_terms(self) -> tuple[ia.Interval, ia.Interval]:
        """(det(Ψ, L²_Ψ y), |Ψ|²)."""
        det, n2 = self._ev("curvature_terms")
        return det, ia.Interval(np.maximum(n2.lo, 0.0), n2.hi)

    @functools.cached_property
    def defined(self) -> np.ndarray:
        """True where Ψ ≠ 0 on the whole box (γ defined everywhere in it)."""
        P, Q = self.psi
        return ((P.lo > 0) | (P.hi < 0) | (Q.lo > 0) | (Q.hi < 0))

    @functools.cached_property
    def tan_hitch(self) -> ia.Interval:
        """tan(x3 − x4) = ℓκ = ℓ·det/|Ψ|³ (whole line where Ψ may vanish)."""
        det, n2 = self.curvature_terms
        with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
            t = (self.robot.hitch * det) / (n2 * ia.sqrt(n2))
        bad = ~(n2.lo > 0) | np.isnan(t.lo) | np.isnan(t.hi)
        return ia.Interval(np.where(bad, -np.inf, t.lo), np.where(bad, np.inf, t.hi))

    def hitch_poly(self, tan_sq: ia.Interval) -> ia.Interval:
        """ℓ²·det² − tan²θ·|Ψ|⁶ (≤ 0 ⇔ |tan(x3 − x4)| ≤ tan θ), mean-value ∩ natural form."""
        ell = self.robot.hitch
        return self._ev("hitch_poly", ia.Interval(ell) * ell, tan_sq)[0]

    @functools.cached_property
    def heading(self) -> tuple[ia.Interval, ia.Interval]:
        """u = (cos x4, sin x4) = Ψ/|Ψ|."""
        return unit_vector_range(*self.psi)

    @functools.cached_property
    def tank_heading(self) -> tuple[ia.Interval, ia.Interval]:
        """d = (cos x3, sin x3) = cos δ·u + sin δ·u⊥."""
        u1, u2 = self.heading
        c, s = cos_sin_of_atan(self.tan_hitch)
        d1 = c * u1 - s * u2
        d2 = c * u2 + s * u1
        return (ia.Interval(np.maximum(d1.lo, -1.0), np.minimum(d1.hi, 1.0)),
                ia.Interval(np.maximum(d2.lo, -1.0), np.minimum(d2.hi, 1.0)))

    @functools.cached_property
    def _parts(self) -> list[Part]:
        r = self.robot
        ell = r.hitch
        u1, u2 = self.heading
        d1, d2 = self.tank_heading
        tank = Part("tank", self.y1 + ell * u1, self.y2 + ell * u2, d1, d2,
                    0.5 * r.tank[0], 0.5 * r.tank[1])
        trailer = Part("trailer", self.y1, self.y2, u1, u2, 0.5 * r.trailer[0], 0.5 * r.trailer[1])
        hitch = Part("hitch", self.y1 + (0.5 * ell) * u1, self.y2 + (0.5 * ell) * u2,
                     u1, u2, 0.5 * ell, 0.0)
        return [trailer, hitch, tank]

    def parts(self) -> list[Part]:
        """The robot's parts as oriented rectangles: trailer, hitch (zero width), tank."""
        return self._parts


def _point(f, p, q):
    """Rigorous enclosure of f at float points (p, q)."""
    return f(ia.Interval(p), ia.Interval(q))


def _ratio(p, q):
    """p / sqrt(p² + q²) (rigorous); q enters through q² only."""
    return p / ia.sqrt(ia.sqr(p) + ia.sqr(q))


def unit_vector_range(P: ia.Interval, Q: ia.Interval):
    """Exact range (outward rounded) of (P, Q)/|(P, Q)| over boxes not holding 0.

    u1 = P/√(P²+Q²) increases with P; it decreases with |Q| when P > 0 and
    increases with |Q| when P < 0. So its extremes sit at corners of
    [P] × [|Q|], picked by the sign of P; same for u2 with roles swapped.
    Boxes holding (0, 0) get [-1, 1].
    """
    with np.errstate(invalid="ignore", divide="ignore"):
        u1 = _axis_range(P, Q)
        u2 = _axis_range(Q, P)
    origin = (P.lo <= 0) & (P.hi >= 0) & (Q.lo <= 0) & (Q.hi >= 0)
    for u in (u1, u2):
        u.lo = np.where(origin | np.isnan(u.lo), -1.0, np.maximum(u.lo, -1.0))
        u.hi = np.where(origin | np.isnan(u.hi), 1.0, np.minimum(u.hi, 1.0))
    return u1, u2


def _axis_range(P: ia.Interval, Q: ia.Interval) -> ia.Interval:
    qmig, qmag = Q.mig, Q.mag
    q_for_max = np.where(P.hi > 0, qmig, qmag)
    q_for_min = np.where(P.lo > 0, qmag, qmig)
    hi = _point(_ratio, P.hi, q_for_max).hi
    lo = _point(_ratio, P.lo, q_for_min).lo
    return ia.Interval(lo, hi)


def _cos_atan(t):
    return 1.0 / ia.sqrt(1.0 + ia.sqr(t))


def _sin_atan(t):
    return t / ia.sqrt(1.0 + ia.sqr(t))


def cos_sin_of_atan(t: ia.Interval):
    """Exact ranges of cos(atan t) = 1/√(1+t²) and sin(atan t) = t/√(1+t²)."""
    with np.errstate(invalid="ignore", over="ignore"):
        tmig, tmag = t.mig, t.mag
        c_lo = np.where(np.isfinite(tmag), _cos_atan(ia.Interval(tmag)).lo, 0.0)
        c_hi = np.minimum(_cos_atan(ia.Interval(tmig)).hi, 1.0)
        s_lo = np.where(np.isfinite(t.lo), _sin_atan(ia.Interval(t.lo)).lo, -1.0)
        s_hi = np.where(np.isfinite(t.hi), _sin_atan(ia.Interval(t.hi)).hi, 1.0)
    c_lo = np.maximum(np.nan_to_num(c_lo, nan=0.0), 0.0)
    s_lo = np.maximum(np.nan_to_num(s_lo, nan=-1.0), -1.0)
    s_hi = np.minimum(np.nan_to_num(s_hi, nan=1.0), 1.0)
    return ia.Interval(c_lo, c_hi), ia.Interval(s_lo, s_hi)


def enclose(field: VectorField, robot: TankTrailer, y1: ia.Interval, y2: ia.Interval,
            centered: bool = True) -> BoxEnclosure:
    """Enclosures of γ(y)'s geometry for all y in the boxes [y1] × [y2] (computed on demand)."""
    return BoxEnclosure(field, robot, y1, y2, centered)
