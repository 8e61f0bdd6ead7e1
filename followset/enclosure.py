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

**Robust enclosure** (``error=(e_max, ed_max)``, design S4 §3.4, assumption A6). Off the
follow manifold the trailer moves with a bounded tracking error,

    ẏ = Ψ(y) + e,   ÿ = JΨ(y)·ẏ + ė,   e ∈ [−e_max, e_max]²,  ė ∈ [−ed_max, ed_max]²,

(e [m/s], ė [m/s²]; the discs |e| ≤ e_max, |ė| ≤ ed_max boxed), and the state is
x = Φ(y, ẏ, ÿ) (Prop. 3, :func:`followset.flatness.phi`): u = ẏ/|ẏ| and
tan(x3 − x4) = ℓ·det(ẏ, ÿ)/|ẏ|³. Every quantity the constraints read (``heading``,
``tan_hitch``, ``hitch_poly``, ``tank_heading``, ``parts``, ``defined``, and
``curvature_terms`` = (det(ẏ, ÿ), |ẏ|²)) then encloses its range over y ∈ box **and**
every (e, ė) in the boxes; ``psi`` stays Ψ(y). With L = L²_Ψ y = JΨ·Ψ,
ÿ = L + JΨ·e + ė and (eq. R1, expanded about e = ė = 0)

    det(ẏ, ÿ) = det(Ψ, L) + e1·(Ψ1·J21 − Ψ2·J11 + L2) + e2·(Ψ1·J22 − Ψ2·J12 − L1)
                + J21·e1² + (J22 − J11)·e1·e2 − J12·e2² + (Ψ1 + e1)·ė2 − (Ψ2 + e2)·ė1,
    |ẏ|² = |Ψ|² + 2·(Ψ1·e1 + Ψ2·e2) + e1² + e2²                           (eq. R2)

with det(Ψ, L) and |Ψ|² in their mean-value ∩ natural form (the nominal ``curvature_terms``);
each is intersected with its natural form over the boxes of ẏ and ÿ. The error enters
*absolutely*, so it is relative to the field's speed |Ψ|: use a constant-speed field.
``error=None`` is the nominal enclosure (e = ė = 0), bit for bit as without the argument.
"""

from __future__ import annotations

import dataclasses
import functools

import numpy as np

from . import interval as ia
from .fields import VectorField
from .robot import TankTrailer

__all__ = ["Part", "BoxEnclosure", "enclose", "unit_vector_range", "cos_sin_of_atan", "check_error"]

#: largest e_max [m/s] / ed_max [m/s²] accepted (a sanity bound against typos, far above any
#: tracking error a certificate could close; the trailer speeds are a few m/s)
MAX_ERROR = 1e6


def check_error(error, owner: str = "BoxEnclosure") -> tuple[float, float] | None:
    """``error`` as (e_max [m/s], ed_max [m/s²]) floats, or None (no tracking error).

    Domain: None, or a pair of real numbers (not bools, not strings) that are finite,
    >= 0 and <= :data:`MAX_ERROR`. Otherwise ValueError naming ``owner``, the
    parameter 'error' and the bad value.
    """
    if error is None:
        return None
    where = f"{owner}: parameter 'error'"
    if isinstance(error, (str, bytes, dict)) or not hasattr(error, "__len__"):
        raise ValueError(f"{where} must be None or a pair (e_max [m/s], ed_max [m/s^2]), got {error!r}")
    try:
        items = list(error)
    except TypeError as exc:  # e.g. a 0-d array
        raise ValueError(f"{where} must be None or a pair (e_max [m/s], ed_max [m/s^2]), got {error!r}") from exc
    if len(items) != 2:
        raise ValueError(f"{where} must be a pair (e_max [m/s], ed_max [m/s^2]), got {len(items)} values: {error!r}")
    out = []
    for name, v in zip(("e_max", "ed_max"), items):
        if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, float, np.integer, np.floating)):
            raise ValueError(f"{where}: {name} must be a real number, got {v!r} ({type(v).__name__})")
        f = float(v)
        if not np.isfinite(f) or f < 0.0 or f > MAX_ERROR:
            raise ValueError(f"{where}: {name} must be finite, >= 0 and <= {MAX_ERROR:g}, got {v!r}")
        out.append(f)
    return out[0], out[1]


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

    ``error``: None (on the follow manifold, ẏ = Ψ, ÿ = L²_Ψ y) or (e_max [m/s],
    ed_max [m/s²]) >= 0: every quantity but ``psi`` is then enclosed for all tracking
    errors e ∈ [−e_max, e_max]², ė ∈ [−ed_max, ed_max]² too (module docstring,
    eqs. R1-R2). Bad values raise ValueError naming 'error' (:func:`check_error`).
    """

    #: the cached quantities of the boxes alone, never of ``error`` (what :meth:`restricted` reuses)
    ERROR_FREE = ("psi", "_nominal_curvature_terms", "_jacobian", "_lie2")

    def __init__(self, field: VectorField, robot: TankTrailer, y1: ia.Interval, y2: ia.Interval,
                 centered: bool = True, error=None):
        self.field = field
        self.robot = robot
        self.y1 = y1
        self.y2 = y2
        self.centered = centered
        self.error = check_error(error)
        #: other modules' caches on this enclosure of quantities of the boxes alone (never of ``error``), by key:
        #: reused by :meth:`restricted` (:class:`followset.constraints.ActuatorEnvelope` keeps its flat terms here).
        #: Values: Intervals or arrays with the batch on their first axis (or scalars), in tuples / lists / dicts
        self.error_free: dict = {}

    def _ev(self, name, *extra):
        f = self.field.interval_centered if self.centered else self.field.interval
        return f(name, self.y1, self.y2, *extra)

    def restricted(self, rows: np.ndarray, error=None) -> "BoxEnclosure":
        """The enclosure of the boxes ``rows`` (integer indices) with the tracking error ``error``, holding from
        the start what this one already computed of :data:`ERROR_FREE` and ``error_free``, at those rows.

        Every enclosure here is computed box by box (elementwise interval operations, mean-value forms about
        each box's own midpoint), so a reused value is, bit for bit, the one the new enclosure would compute:
        the robust follow set's second pass over the boxes the nominal pass did not reject
        (:func:`followset.sivia.classify_boxes`) then skips Ψ, the nominal curvature terms and the actuator
        envelope's flat terms, a third of its work."""
        rows = np.asarray(rows)
        out = BoxEnclosure(self.field, self.robot, self.y1[rows], self.y2[rows], self.centered, error)
        n = self.y1.shape[0]
        for name in self.ERROR_FREE:
            if name in self.__dict__:
                out.__dict__[name] = _take(self.__dict__[name], rows, n)
        out.error_free = _take(self.error_free, rows, n)
        return out

    @functools.cached_property
    def _lie2(self) -> tuple[ia.Interval, ia.Interval]:
        """L²_Ψ y over the boxes (mean-value ∩ natural form)."""
        return self._ev("lie2")

    @functools.cached_property
    def psi(self) -> tuple[ia.Interval, ia.Interval]:
        return self._ev("psi")

    @functools.cached_property
    def _nominal_curvature_terms(self) -> tuple[ia.Interval, ia.Interval]:
        det, n2 = self._ev("curvature_terms")
        return det, ia.Interval(np.maximum(n2.lo, 0.0), n2.hi)

    @functools.cached_property
    def _error_boxes(self) -> tuple[ia.Interval, ia.Interval]:
        """([−e_max, e_max], [−ed_max, ed_max]) broadcast to the batch (error mode only)."""
        e, ed = self.error
        z = np.zeros(self.y1.shape)
        return ia.Interval(z - e, z + e), ia.Interval(z - ed, z + ed)

    @functools.cached_property
    def velocity(self) -> tuple[ia.Interval, ia.Interval]:
        """ẏ = Ψ + e over the boxes (= ``psi`` without error)."""
        P, Q = self.psi
        if self.error is None:
            return P, Q
        E, _ = self._error_boxes
        return P + E, Q + E

    @functools.cached_property
    def _jacobian(self) -> tuple[ia.Interval, ...]:
        """JΨ = (J11, J12, J21, J22) over the boxes (J_ij = ∂Ψ_i/∂y_j)."""
        return self._ev("jacobian")

    @functools.cached_property
    def acceleration(self) -> tuple[ia.Interval, ia.Interval]:
        """ÿ = L²_Ψ y + JΨ·e + ė over the boxes (= L²_Ψ y without error), natural form in e, ė."""
        L1, L2 = self._lie2
        if self.error is None:
            return L1, L2
        E, D = self._error_boxes
        J11, J12, J21, J22 = self._jacobian
        return L1 + (J11 * E + J12 * E) + D, L2 + (J21 * E + J22 * E) + D

    @functools.cached_property
    def curvature_terms(self) -> tuple[ia.Interval, ia.Interval]:
        """(det(ẏ, ÿ), |ẏ|²); without error (det(Ψ, L²_Ψ y), |Ψ|²). |ẏ|² is clipped at 0."""
        if self.error is None:
            return self._nominal_curvature_terms
        d0, n0 = self._nominal_curvature_terms
        P0, Q0 = self.psi
        E, D = self._error_boxes
        J11, J12, J21, J22 = self._jacobian
        L1, L2 = self._lie2
        P, Q = self.velocity
        with np.errstate(invalid="ignore", over="ignore"):   # unbounded inputs (Ψ may vanish): NaN -> whole line
            A1, A2 = self.acceleration
            E2 = ia.sqr(E)
            # eq. R1: expansion about e = ė = 0 (e1, e2, ė1, ė2 independent: each box enters once per term)
            det_mv = (d0 + E * (P0 * J21 - Q0 * J11 + L2) + E * (P0 * J22 - Q0 * J12 - L1)
                      + (J21 * E2 + (J22 - J11) * (E * E) - J12 * E2) + (P * D - Q * D))
            det_nat = P * A2 - Q * A1
            # eq. R2
            n2_mv = n0 + 2.0 * (P0 * E + Q0 * E) + (E2 + E2)
            n2_nat = ia.sqr(P) + ia.sqr(Q)
        det = _meet(det_mv, det_nat, -np.inf)
        n2 = _meet(n2_mv, n2_nat, 0.0)
        n2 = ia.Interval(np.maximum(n2.lo, 0.0), n2.hi)
        return det, n2

    @functools.cached_property
    def defined(self) -> np.ndarray:
        """True where Ψ ≠ 0 on the whole box (γ defined everywhere in it); with an error,
        also |ẏ| > 0 proved for every y and e (|ẏ|².lo > 0)."""
        P, Q = self.psi
        nominal = ((P.lo > 0) | (P.hi < 0) | (Q.lo > 0) | (Q.hi < 0))
        if self.error is None:
            return nominal
        return nominal & (self.curvature_terms[1].lo > 0)

    @functools.cached_property
    def tan_hitch(self) -> ia.Interval:
        """tan(x3 − x4) = ℓκ = ℓ·det/|Ψ|³ (whole line where Ψ may vanish)."""
        det, n2 = self.curvature_terms
        with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
            t = (self.robot.hitch * det) / (n2 * ia.sqrt(n2))
        bad = ~(n2.lo > 0) | np.isnan(t.lo) | np.isnan(t.hi)
        return ia.Interval(np.where(bad, -np.inf, t.lo), np.where(bad, np.inf, t.hi))

    def hitch_poly(self, tan_sq: ia.Interval) -> ia.Interval:
        """ℓ²·det² − tan²θ·|Ψ|⁶ (≤ 0 ⇔ |tan(x3 − x4)| ≤ tan θ), mean-value ∩ natural form.

        With an error: g = ℓ²·det(ẏ, ÿ)² − tan²θ·|ẏ|⁶, enclosed as the intersection of
        ℓ²·[det]² − tan²θ·[|ẏ|²]³ and, where |ẏ|² > 0 is proved, [|ẏ|²]³·([tan(x3 − x4)]² − tan²θ)
        (the same real g, since tan(x3 − x4) = ℓ·det/|ẏ|³).
        """
        ell = self.robot.hitch
        ell_sq = ia.Interval(ell) * ell
        if self.error is None:
            return self._ev("hitch_poly", ell_sq, tan_sq)[0]
        det, n2 = self.curvature_terms
        with np.errstate(invalid="ignore", over="ignore"):   # unbounded inputs: NaN -> whole line
            n6 = ia.power(n2, 3)
            g1 = ell_sq * ia.sqr(det) - tan_sq * n6
            g2 = n6 * (ia.sqr(self.tan_hitch) - tan_sq)
        ok = (n2.lo > 0) & np.isfinite(g2.lo) & np.isfinite(g2.hi)
        g2 = ia.Interval(np.where(ok, g2.lo, -np.inf), np.where(ok, g2.hi, np.inf))
        return _meet(g1, g2, -np.inf)

    @functools.cached_property
    def heading(self) -> tuple[ia.Interval, ia.Interval]:
        """u = (cos x4, sin x4) = ẏ/|ẏ| (= Ψ/|Ψ| without error): exact range over ẏ's box."""
        return unit_vector_range(*self.velocity)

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


def _take(value, rows: np.ndarray, n: int):
    """``value`` (an Interval, array, or a tuple / list / dict of them, nested) at ``rows`` of its batch of ``n``
    boxes; anything else (scalars, keys, a value not of the batch's length) as it is."""
    if isinstance(value, ia.Interval):
        return value[rows] if np.ndim(value.lo) >= 1 and len(value.lo) == n else value
    if isinstance(value, np.ndarray):
        return value[rows] if value.ndim >= 1 and len(value) == n else value
    if isinstance(value, dict):
        return {k: _take(v, rows, n) for k, v in value.items()}
    if isinstance(value, (tuple, list)):
        return type(value)(_take(v, rows, n) for v in value)
    return value


def _meet(a: ia.Interval, b: ia.Interval, floor: float) -> ia.Interval:
    """a ∩ b for two enclosures of one quantity; a NaN bound (an indeterminate form of unbounded
    inputs) counts as unbounded, a bound NaN in both as ``floor`` (lo) / +inf (hi)."""
    lo = np.fmax(a.lo, b.lo)
    hi = np.fmin(a.hi, b.hi)
    return ia.Interval(np.where(np.isnan(lo), floor, lo), np.where(np.isnan(hi), np.inf, hi))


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
            centered: bool = True, error=None) -> BoxEnclosure:
    """Enclosures of γ(y)'s geometry for all y in the boxes [y1] × [y2] (computed on demand);
    with ``error`` = (e_max, ed_max), for every tracking error in those bounds too."""
    return BoxEnclosure(field, robot, y1, y2, centered, error)
