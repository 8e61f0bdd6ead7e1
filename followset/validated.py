"""Validated trajectories of ẏ = Ψ(y): an interval Taylor method with QR-Lohner wrapping control.

For one box [y0] of initial conditions this computes a *tube*: boxes [y](t) that
provably contain y(t) for every t ∈ [0, t_end] and every y(0) ∈ [y0].

Method (Nedialkov-Jackson-Corliss interval Taylor series, Lohner's QR variant):

* Taylor coefficients f^[k] = L^k_Ψ y / k! come from the *symbolic Lie
  derivatives* of Ψ (sympy), compiled to straight-line outward-rounded code
  (:mod:`followset.interval.scalar_codegen`).
* A-priori enclosure over a step [t_j, t_j + h] (high-order enclosure): a box B
  with  [y_j] + Σ_{k=1}^{K} [0,h]^k f^[k]([y_j]) + [0,h]^{K+1} f^[K+1](B) ⊆ B
  proves existence and y(t) ∈ B on the step.
* Step: y_{j+1} ∈ T(ŷ_j) + h^{K+1} f^[K+1](B) + S([y_j])·(y_j − ŷ_j), with
  T(ŷ) = Σ_{k≤K} h^k f^[k](ŷ) and S = I + Σ_k h^k ∂f^[k]/∂y over [y_j] (mean
  value theorem). The set y_j − ŷ_j is kept as A_j·[r_j], A_j orthogonal from
  the QR factorization of mid(S·A) (Lohner), which controls the wrapping effect.
* Within a step the tube is refined on sub-intervals [s, s'] ⊂ [0, h] by the
  Taylor polynomial with interval time, intersected with B.

All soundness lies in interval operations; floats (midpoints, Q) are free
choices whose inverses are enclosed rigorously.

Hostile input: :meth:`TaylorIntegrator.integrate` refuses starts beyond
±:data:`MAX_COORD` and horizons of more than :data:`MAX_STEPS` nominal steps
(``ValueError``), honours the time budget of :func:`followset.budget.work_budget`
(``BudgetExceeded``), and raises :class:`TubeBlowUp` (an ``ArithmeticError``,
carrying the tube computed so far) when the tube blows up: no a-priori
enclosure down to ``min_dt``, an overflow, or boxes that are non-finite, wider
than :data:`MAX_TUBE_WIDTH` or beyond ±MAX_COORD. :func:`validate_trajectory`
never raises on a blow-up: the result is UNKNOWN from the blow-up time on
(VIOLATED if a violation was proven before it).
"""

from __future__ import annotations

import dataclasses
import enum
import functools
import logging
import math
import time
from typing import Sequence

import numpy as np
import sympy as sp

from .budget import box_limit, check_time, exceeded_boxes
from .fields import VectorField, Y1, Y2, _param_symbols
from .interval.scalar_codegen import compile_scalar_interval
from .sivia import MAX_COORD  # one coordinate bound for search boxes, starts and tube boxes

__all__ = ["TaylorIntegrator", "Tube", "TubeBlowUp", "TrajectoryStatus", "TrajectoryResult",
           "validate_trajectory", "integrate_tube", "MAX_COORD", "MAX_TUBE_WIDTH", "MAX_STEPS"]

#: a tube box wider than this [m] has blown up: it proves nothing and its arithmetic is near overflow
MAX_TUBE_WIDTH = 1e12
#: most nominal steps (t_end / dt) of one integration: beyond it the tube's memory is the problem
MAX_STEPS = 10_000_000

log = logging.getLogger(__name__)

_NX = math.nextafter
_NINF, _PINF = -math.inf, math.inf


# --------------------------------------------------------------- tiny scalar interval kit
def _add(a, b):
    return (_NX(a[0] + b[0], _NINF), _NX(a[1] + b[1], _PINF))


def _sub(a, b):
    return (_NX(a[0] - b[1], _NINF), _NX(a[1] - b[0], _PINF))


def _mul(a, b):
    p = (a[0] * b[0], a[0] * b[1], a[1] * b[0], a[1] * b[1])
    return (_NX(min(p), _NINF), _NX(max(p), _PINF))


def _scale(c: float, a):
    if c >= 0:
        return (_NX(c * a[0], _NINF), _NX(c * a[1], _PINF))
    return (_NX(c * a[1], _NINF), _NX(c * a[0], _PINF))


def _point(v: float):
    return (v, v)


def _hull(a, b):
    return (min(a[0], b[0]), max(a[1], b[1]))


def _inside(a, b) -> bool:
    """a ⊂ interior(b)."""
    return b[0] < a[0] and a[1] < b[1]


def _inflate(a, rel: float = 0.05, abs_: float = 1e-12):
    w = a[1] - a[0]
    d = rel * w + abs_ + 1e-15 * max(abs(a[0]), abs(a[1]))
    return (_NX(a[0] - d, _NINF), _NX(a[1] + d, _PINF))


def _tpow(t, k: int):
    """[0, h]-type time interval (t ≥ 0) to the power k, rounded outward."""
    lo, hi = 1.0, 1.0
    for _ in range(k):
        lo = _NX(lo * t[0], _NINF)
        hi = _NX(hi * t[1], _PINF)
    return (max(lo, 0.0), hi)


def _taylor_sum(y, coeffs, t, K: int):
    """y + Σ_{k=1..K} t^k · coeffs[k] for an interval 2-vector y and time interval t ≥ 0."""
    out = [y[0], y[1]]
    for k in range(1, K + 1):
        tk = _tpow(t, k)
        out[0] = _add(out[0], _mul(tk, coeffs[k][0]))
        out[1] = _add(out[1], _mul(tk, coeffs[k][1]))
    return out


def _mat_vec(M, v):
    """Interval 2×2 matrix (tuple of 4 intervals, row major) times interval 2-vector."""
    return (_add(_mul(M[0], v[0]), _mul(M[1], v[1])), _add(_mul(M[2], v[0]), _mul(M[3], v[1])))


def _mat_mat(M, N):
    return (_add(_mul(M[0], N[0]), _mul(M[1], N[2])), _add(_mul(M[0], N[1]), _mul(M[1], N[3])),
            _add(_mul(M[2], N[0]), _mul(M[3], N[2])), _add(_mul(M[2], N[1]), _mul(M[3], N[3])))


def _inverse_enclosure(A: np.ndarray):
    """Interval enclosure of the inverse of a float 2×2 matrix."""
    a, b, c, d = (_point(float(v)) for v in A.ravel())
    det = _sub(_mul(a, d), _mul(b, c))
    if det[0] <= 0.0 <= det[1]:
        raise ArithmeticError("singular basis matrix")

    def div(x):
        p = (x[0] / det[0], x[0] / det[1], x[1] / det[0], x[1] / det[1])
        return (_NX(min(p), _NINF), _NX(max(p), _PINF))
    return (div(d), div((-b[1], -b[0])), div((-c[1], -c[0])), div(a))


def _mid(a) -> float:
    return 0.5 * a[0] + 0.5 * a[1]


# --------------------------------------------------------------- compiled Taylor data
@functools.lru_cache(maxsize=32)
def _taylor_functions(field_key, param_values: tuple, order: int, field: VectorField):
    """Compile f^[0..K+1] (coefficients), f^[K+1] alone, and ∂f^[k]/∂y for k = 1..K."""
    # parameters enter as their exact binary rationals (no float rounding in sympy)
    psyms = _param_symbols(field._param_names)
    subs = {s: sp.Rational(v) for s, v in zip(psyms, param_values)}
    psi = sp.Matrix(field.expressions["psi"]).subs(subs)
    y = sp.Matrix([Y1, Y2])
    lie = [y, psi]
    for _ in range(2, order + 2):
        lie.append(sp.expand(lie[-1].jacobian(y) * psi))
    coeffs = [lie[k] / sp.factorial(k) for k in range(order + 2)]
    flat = [e for c in coeffs for e in c]
    jac = [sp.diff(coeffs[k][i], v) for k in range(1, order + 1) for i in range(2) for v in (Y1, Y2)]
    args = (Y1, Y2)
    return (compile_scalar_interval(flat, args), compile_scalar_interval(list(coeffs[-1]), args),
            compile_scalar_interval(jac, args))


def _ad_functions(field: VectorField, order: int):
    """The three functions of :func:`_taylor_functions` by interval Taylor-mode AD
    (:mod:`followset.interval.taylor`), for rational fields (a division in Ψ's tape, e.g.
    Loiter): their symbolic Lie derivatives up to order K + 1 take minutes of sympy
    expansion. Same quantities, a different rigorous evaluation; None for other fields."""
    from .viability import _rational_ad
    ad = _rational_ad(field, order)         # polynomial: the symbolic form compiles fast and is tighter
    if ad is None:
        return None
    tape = ad.tape

    def box(l1, h1, l2, h2):
        return np.array([[l1, l2]], dtype=float), np.array([[h1, h2]], dtype=float)

    def coef_fn(l1, h1, l2, h2):
        J = tape.jets(*box(l1, h1, l2, h2), order + 1, False)[0]     # (K + 2, 2, 1, 2)
        return tuple(float(J[k, i, 0, b]) for k in range(order + 2) for i in range(2) for b in range(2))

    def top_fn(l1, h1, l2, h2):
        J = tape.jets(*box(l1, h1, l2, h2), order + 1, False)[0]
        return tuple(float(J[order + 1, i, 0, b]) for i in range(2) for b in range(2))

    def jac_fn(l1, h1, l2, h2):
        J = tape.jets(*box(l1, h1, l2, h2), order, True)[0]           # (K + 1, 2, 3, 2)
        return tuple(float(J[k, i, 1 + v, b]) for k in range(1, order + 1) for i in range(2) for v in range(2)
                     for b in range(2))

    return coef_fn, top_fn, jac_fn


def _pairs(flat):
    return [(flat[i], flat[i + 1]) for i in range(0, len(flat), 2)]


@dataclasses.dataclass
class Tube:
    """Boxes enclosing the flow: ``boxes[i]`` holds y(t) for all t in ``[t[i], t[i+1]]``.

    ``step_boxes[j]`` encloses y(step_times[j]) (the set at the step's grid time).
    """

    t: np.ndarray            # (M+1,) sub-interval ends [s]
    boxes: np.ndarray        # (M, 2, 2)
    step_times: np.ndarray   # (J+1,)
    step_boxes: np.ndarray   # (J+1, 2, 2)
    seconds: float = 0.0

    @property
    def final_box(self) -> np.ndarray:
        return self.step_boxes[-1]

    @property
    def t_reached(self) -> float:
        """End of the time span the tube covers (t_end unless the integration blew up)."""
        return float(self.step_times[-1])

    @property
    def final_width(self) -> float:
        b = self.final_box
        return float(np.max(b[:, 1] - b[:, 0]))

    def contains(self, t: float, y) -> bool:
        """True if point y lies in a tube box whose time span holds t."""
        y = np.asarray(y, float)
        idx = np.nonzero((self.t[:-1] <= t) & (t <= self.t[1:]))[0]
        return any(np.all((self.boxes[i, :, 0] <= y) & (y <= self.boxes[i, :, 1])) for i in idx)

    def plot(self, ax=None, color="#1f77b4", label="validated tube"):
        import matplotlib.pyplot as plt
        from matplotlib.collections import PolyCollection
        if ax is None:
            _, ax = plt.subplots()
        b = self.boxes
        verts = np.stack([np.stack([b[:, 0, 0], b[:, 1, 0]], 1), np.stack([b[:, 0, 1], b[:, 1, 0]], 1),
                          np.stack([b[:, 0, 1], b[:, 1, 1]], 1), np.stack([b[:, 0, 0], b[:, 1, 1]], 1)], 1)
        ax.add_collection(PolyCollection(verts, facecolors=color, edgecolors=color, linewidths=0.5,
                                         label=label, zorder=4))
        ax.autoscale_view()
        return ax


class TubeBlowUp(ArithmeticError):
    """The validated tube blew up at time ``t``; ``tube`` holds the (sound) tube over [0, t]."""

    def __init__(self, message: str, t: float, tube: "Tube"):
        super().__init__(message)
        self.t = t
        self.tube = tube


def _box_ok(box) -> bool:
    """A tube box that still means something: finite, not huge, within ±MAX_COORD."""
    return all(math.isfinite(lo) and math.isfinite(hi) and hi - lo <= MAX_TUBE_WIDTH
               and -MAX_COORD <= lo and hi <= MAX_COORD for lo, hi in box)


@dataclasses.dataclass(frozen=True)
class TaylorIntegrator:
    """Interval Taylor (order ``order``) + QR-Lohner integrator for ẏ = Ψ(y).

    Works for fields whose Lie derivatives are rational functions (VanDerPol,
    Loiter, polynomial/rational SympyField); others raise ``ValueError``.
    """

    field: VectorField
    order: int = 10          # Taylor order K
    dt: float = 0.1          # [s] nominal step (halved where the a-priori enclosure fails)
    min_dt: float = 1e-6     # [s]
    tube_width: float = 0.5  # [m] target width of tube sub-boxes (refinement inside a step)

    def __post_init__(self):
        if not isinstance(self.order, int) or not (1 <= self.order <= 30):
            raise ValueError(f"TaylorIntegrator: parameter 'order' must be an int in 1..30, got {self.order!r}")
        for name in ("dt", "min_dt", "tube_width"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"TaylorIntegrator: parameter {name!r} must be > 0, got {v!r}")

    @property
    def _fns(self):
        ad = _ad_functions(self.field, self.order)
        if ad is not None:
            return ad
        return _taylor_functions(self.field._key, self.field._param_values, self.order, self.field)

    def _apriori(self, yb, h, coeffs):
        """High-order a-priori enclosure over [0, h]; None if not verified."""
        coef_fn, top_fn, _ = self._fns
        K = self.order
        th = (0.0, h)
        P = _taylor_sum(yb, coeffs, th, K)  # Σ_{k=0..K} [0,h]^k f^[k]([y])
        tK = _tpow(th, K + 1)
        top = coeffs[K + 1]
        B = [_inflate(_add(P[0], _mul(tK, top[0])), 0.5), _inflate(_add(P[1], _mul(tK, top[1])), 0.5)]
        for _ in range(6):
            try:
                t2 = _pairs(top_fn(B[0][0], B[0][1], B[1][0], B[1][1]))
            except ArithmeticError:  # the candidate box grew out of the float range
                return None
            cand = [_add(P[0], _mul(tK, t2[0])), _add(P[1], _mul(tK, t2[1]))]
            if _inside(cand[0], B[0]) and _inside(cand[1], B[1]):
                return cand, t2
            B = [_inflate(_hull(cand[0], B[0]), 0.5), _inflate(_hull(cand[1], B[1]), 0.5)]
        return None

    def integrate(self, y0, t_end: float) -> Tube:
        """Tube from the box (or point) y0 over [0, t_end]."""
        t_start = time.perf_counter()
        y0 = np.asarray(y0, dtype=float)
        if y0.shape == (2,):
            y0 = np.stack([y0, y0], axis=1)
        if y0.shape != (2, 2) or not np.all(np.isfinite(y0)) or np.any(y0[:, 0] > y0[:, 1]):
            raise ValueError(f"validate: parameter 'y0' must be a point (2,) or a box ((lo, hi), (lo, hi)) "
                             f"with lo <= hi, finite; got {y0.tolist()}")
        if np.any(np.abs(y0) > MAX_COORD):
            raise ValueError(f"validate: parameter 'y0' has a coordinate beyond ±{MAX_COORD:g} m, got {y0.tolist()}")
        try:
            t_end = float(t_end)
        except (TypeError, ValueError):
            raise ValueError(f"validate: parameter 't_end' must be a number, got {t_end!r}") from None
        if not (math.isfinite(t_end) and t_end > 0):
            raise ValueError(f"validate: parameter 't_end' must be a finite time > 0, got {t_end!r}")
        if t_end / self.dt > MAX_STEPS:
            raise ValueError(f"validate: parameter 't_end' = {t_end!r} s needs {t_end / self.dt:.3g} steps of "
                             f"dt = {self.dt:g} s, more than {MAX_STEPS}")
        coef_fn, top_fn, jac_fn = self._fns
        K = self.order
        yhat = [float(np.mean(y0[0])), float(np.mean(y0[1]))]
        yhat = [min(max(yhat[0], y0[0, 0]), y0[0, 1]), min(max(yhat[1], y0[1, 0]), y0[1, 1])]
        A = np.eye(2)
        r = (_sub((y0[0, 0], y0[0, 1]), _point(yhat[0])), _sub((y0[1, 0], y0[1, 1]), _point(yhat[1])))
        yb = [(y0[0, 0], y0[0, 1]), (y0[1, 0], y0[1, 1])]
        t = 0.0
        step_t, step_b = [0.0], [np.array(yb)]
        sub_t, sub_b = [0.0], []
        h = self.dt

        def tube_so_far() -> Tube:  # _step appends only whole steps, so the lists are always consistent
            return Tube(np.array(sub_t), np.array(sub_b).reshape(-1, 2, 2), np.array(step_t),
                        np.array(step_b).reshape(-1, 2, 2), time.perf_counter() - t_start)

        limit, source = box_limit(None)  # tube boxes count against the work budget's box limit (memory)
        while t < t_end * (1 - 1e-15):
            check_time("validate", f"t = {t:.6g} of {t_end:g} s ({len(step_t) - 1} steps)")
            if limit is not None and len(sub_b) > limit:
                raise exceeded_boxes("validate", limit, source, f"{len(sub_b)} tube boxes up to t = {t:.6g} of "
                                                                f"{t_end:g} s", hint="shorten t_end")
            try:
                t, h, state = self._step(t, t_end, h, yhat, A, r, yb, sub_t, sub_b)
            except (ArithmeticError, np.linalg.LinAlgError) as exc:  # overflow, singular basis, no a-priori
                raise TubeBlowUp(f"validated integration failed at t = {t:.6g} s: {exc}", t,
                                 tube_so_far()) from exc
            yhat, A, r, yb = state
            step_t.append(t)
            step_b.append(np.array(yb))
        return tube_so_far()

    def _step(self, t, t_end, h, yhat, A, r, yb, sub_t, sub_b):
        """One step from t: appends its sub-boxes; returns (t + h, next nominal h, (ŷ, A, r, [y]))."""
        coef_fn, top_fn, jac_fn = self._fns
        K = self.order
        h = min(h, t_end - t)
        coeffs = _pairs(coef_fn(yb[0][0], yb[0][1], yb[1][0], yb[1][1]))
        coeffs = [(coeffs[2 * k], coeffs[2 * k + 1]) for k in range(K + 2)]
        res = self._apriori(yb, h, coeffs)
        while res is None:
            h *= 0.5
            if h < self.min_dt:
                raise ArithmeticError(f"no a-priori enclosure even with dt = {h:.3g} s (the tube blew up)")
            res = self._apriori(yb, h, coeffs)
        Btube, top_B = res
        if not _box_ok(Btube):
            raise ArithmeticError(f"the a-priori enclosure is non-finite or huge: {Btube}")
        # point Taylor polynomial at ŷ + remainder
        cp = _pairs(coef_fn(yhat[0], yhat[0], yhat[1], yhat[1]))
        cp = [(cp[2 * k], cp[2 * k + 1]) for k in range(K + 2)]
        hh = (h, h)
        v = _taylor_sum(cp[0], cp, hh, K)
        hK = _tpow(hh, K + 1)
        v[0] = _add(v[0], _mul(hK, top_B[0]))
        v[1] = _add(v[1], _mul(hK, top_B[1]))
        # S = I + Σ h^k ∂f^[k]/∂y over [y]
        jf = _pairs(jac_fn(yb[0][0], yb[0][1], yb[1][0], yb[1][1]))
        S = [(1.0, 1.0), (0.0, 0.0), (0.0, 0.0), (1.0, 1.0)]
        for k in range(1, K + 1):
            hk = _tpow(hh, k)
            for e in range(4):
                S[e] = _add(S[e], _mul(hk, jf[4 * (k - 1) + e]))
        Ai = tuple(_point(float(a)) for a in A.ravel())
        M = _mat_mat(S, Ai)
        # QR-Lohner: new orthogonal basis from mid(M), longest column first
        Mm = np.array([[_mid(M[0]), _mid(M[1])], [_mid(M[2]), _mid(M[3])]])
        rw = np.array([r[0][1] - r[0][0], r[1][1] - r[1][0]])
        order_cols = np.argsort(-np.linalg.norm(Mm, axis=0) * rw)
        Q, _ = np.linalg.qr(Mm[:, order_cols])
        if not np.all(np.isfinite(Q)):
            Q = np.eye(2)
        Qi = _inverse_enclosure(Q)
        yhat_new = [_mid(v[0]), _mid(v[1])]
        dv = (_sub(v[0], _point(yhat_new[0])), _sub(v[1], _point(yhat_new[1])))
        r_new = _add_vec(_mat_vec(_mat_mat(Qi, M), r), _mat_vec(Qi, dv))
        Qp = tuple(_point(float(a)) for a in Q.ravel())
        ar = _mat_vec(Qp, r_new)
        yb_new = [_add(_point(yhat_new[0]), ar[0]), _add(_point(yhat_new[1]), ar[1])]
        # intersect with the direct (mean-value-free) Taylor enclosure of the set
        direct = _taylor_sum(yb, coeffs, hh, K)
        direct = [_add(direct[0], _mul(hK, top_B[0])), _add(direct[1], _mul(hK, top_B[1]))]
        yb_new = [(max(yb_new[i][0], direct[i][0]), min(yb_new[i][1], direct[i][1])) for i in range(2)]
        if not _box_ok(yb_new):
            raise ArithmeticError(f"the enclosure of y(t + h) is non-finite or huge: {yb_new}")
        # tube refinement on sub-intervals of [0, h]
        width = max(Btube[0][1] - Btube[0][0], Btube[1][1] - Btube[1][0])
        n_sub = max(1, min(64, int(math.ceil(width / self.tube_width))))
        boxes = []
        for i in range(n_sub):
            s0, s1 = h * i / n_sub, h * (i + 1) / n_sub
            ts = (_NX(s0, _NINF) if s0 > 0 else 0.0, _NX(s1, _PINF))
            box = _taylor_sum(yb, coeffs, ts, K)
            tK = _tpow(ts, K + 1)
            box = [_add(box[0], _mul(tK, top_B[0])), _add(box[1], _mul(tK, top_B[1]))]
            box = [(max(box[j][0], Btube[j][0]), min(box[j][1], Btube[j][1])) for j in range(2)]
            boxes.append(box)
        # appended only once the whole step succeeded: a blow-up leaves whole steps behind
        for i, box in enumerate(boxes):
            sub_b.append(box)
            sub_t.append(t + h * (i + 1) / n_sub if i < n_sub - 1 else t + h)
        t = t + h
        return t, min(self.dt, 2 * h), (yhat_new, Q, r_new, yb_new)


def _add_vec(a, b):
    return (_add(a[0], b[0]), _add(a[1], b[1]))


def integrate_tube(field: VectorField, y0, t_end: float, **kwargs) -> Tube:
    """Shortcut: ``TaylorIntegrator(field, **kwargs).integrate(y0, t_end)``."""
    return TaylorIntegrator(field, **kwargs).integrate(y0, t_end)


class TrajectoryStatus(str, enum.Enum):
    VALIDATED = "VALIDATED"   # every tube box proven to satisfy every constraint
    VIOLATED = "VIOLATED"     # some tube box proven to violate a constraint
    UNKNOWN = "UNKNOWN"       # neither proven


@dataclasses.dataclass
class TrajectoryResult:
    status: TrajectoryStatus
    tube: Tube
    verdicts: np.ndarray              # per tube box (Verdict values)
    first_violation_time: float | None = None
    first_unknown_time: float | None = None
    blowup: str | None = None         # why the tube ended before t_end (None: it reached t_end)

    def __bool__(self):
        return self.status is TrajectoryStatus.VALIDATED

    @property
    def t_reached(self) -> float:
        """End of the time span the tube covers (t_end unless it blew up)."""
        return self.tube.t_reached


def validate_trajectory(field: VectorField, y0, t_end: float, robot=None, constraints: Sequence = (),
                        **integrator_kwargs) -> TrajectoryResult:
    """Validate the Ψ-flow from y0 (point or small box) over [0, t_end] against constraints.

    VALIDATED: the robot following Ψ from any y(0) ∈ [y0] satisfies every
    constraint for all t ∈ [0, t_end]. VIOLATED: a tube box (or the start box
    itself, at t = 0) is OUTSIDE, so a violation is certain
    (``first_violation_time`` = start of that box's time span). UNKNOWN: some
    box is UNDECIDED (``first_unknown_time``), or the tube blew up before
    t_end (``blowup`` says why; ``first_unknown_time`` is at most the blow-up
    time and the tube covers [0, ``t_reached``]). Raises ``ValueError`` for bad
    parameters and :class:`followset.budget.BudgetExceeded` when a time budget
    is reached, never on a blow-up.
    """
    from .constraints import Verdict
    from .robot import TankTrailer
    from .sivia import classify_boxes
    robot = TankTrailer() if robot is None else robot
    constraints = list(constraints)
    integrator_kwargs.setdefault("tube_width", 0.1)  # thin boxes: constraints decide more often
    blowup = None
    try:
        tube = TaylorIntegrator(field, **integrator_kwargs).integrate(y0, t_end)
    except TubeBlowUp as exc:
        log.info("validate_trajectory: %s; the result is UNKNOWN from then on", exc)
        tube, blowup = exc.tube, str(exc)
    verdicts = (classify_boxes(field, robot, constraints, tube.boxes) if len(tube.boxes)
                else np.zeros(0, dtype=np.int8))
    out = np.nonzero(verdicts == Verdict.OUTSIDE)[0]
    und = np.nonzero(verdicts == Verdict.UNDECIDED)[0]
    first_out = float(tube.t[out[0]]) if out.size else None
    first_und = float(tube.t[und[0]]) if und.size else None
    if not out.size and (blowup is not None or und.size):
        # y(0) lies in the start box: an OUTSIDE start box proves a violation at t = 0 even when the
        # tube proves nothing (it blew up, e.g. a start far outside the map's workspace)
        if classify_boxes(field, robot, constraints, tube.step_boxes[:1])[0] == Verdict.OUTSIDE:
            first_out = 0.0
    if blowup is not None:
        first_und = tube.t_reached if first_und is None else min(first_und, tube.t_reached)
    if first_out is not None:
        status = TrajectoryStatus.VIOLATED
    elif first_und is not None:
        status = TrajectoryStatus.UNKNOWN
    else:
        status = TrajectoryStatus.VALIDATED
    return TrajectoryResult(status, tube, verdicts, first_out, first_und, blowup)
