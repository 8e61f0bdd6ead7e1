"""Validated trajectories of ẏ = Ψ(y): the one interval Taylor + QR-Lohner integrator.

For boxes [y0] of initial conditions this computes rigorous enclosures of the flow:
for every t and every y(0) ∈ [y0], y(t) lies in the computed sets. The same
integrator, batched over boxes, serves three callers: validated trajectories
(:class:`TaylorIntegrator`, a batch of one box with adaptive steps and a tube),
the viable set's flow enclosures (:func:`followset.viability.flow_enclosures`,
thousands of cells, fixed steps) and the certificate's cycle check.

Method (Nedialkov-Jackson-Corliss interval Taylor series, Lohner's QR variant):

* Taylor coefficients f^[k] = L^k_Ψ y / k! (:meth:`followset.fields.VectorField.lie_series`)
  and their Jacobians ∂f^[k]/∂y, enclosed over boxes by one of three rigorous
  evaluators behind one chooser (:func:`taylor_coefficients`): the symbolic Lie
  derivatives on the batched numpy interval engine, the same (expanded) as
  straight-line scalar code for one box at a time, or interval Taylor-mode AD of
  the ODE (the default for polynomial and rational fields, :func:`auto_ad`).
* A-priori enclosure over a step [t_j, t_j + h] (high-order enclosure): a box B
  with  P + [0,h]^{K+1} f^[K+1](B) ⊂ int B,  P = [y_j] + Σ_{k=1}^{K} [0,h]^k f^[k]([y_j]),
  proves existence and y(t) ∈ B on the step; then y(t) ∈ P + [0,h]^{K+1} f^[K+1](B) too.
* Step: y_{j+1} ∈ T(ŷ_j) + h^{K+1} f^[K+1](B) + S([y_j])·(y_j − ŷ_j), with
  T(ŷ) = ŷ + Σ_{k≤K} h^k f^[k](ŷ) and S = I + Σ_k h^k ∂f^[k]/∂y over [y_j] (mean
  value theorem). The set y_j − ŷ_j is kept as A_j·[r_j], A_j orthogonal from the
  QR factorization of mid(S·A) (Lohner, longest column first), which controls the
  wrapping effect; the result is intersected with the direct Taylor enclosure
  [y_j] + Σ h^k f^[k]([y_j]) + h^{K+1} f^[K+1](B).
* Within a step the flow is refined on sub-intervals [s, s'] ⊂ [0, h] by the
  Taylor polynomial with interval time, intersected with the a-priori enclosure.
* Bounded disturbances (:meth:`QRLohner.step` with ``absolute``/``relative``, :meth:`QRLohner.disturb`):
  every solution of ẏ = Ψ(y) + u(t), |u|₂ ≤ a + η·|Ψ(y)|₂, stays within δ of the undisturbed
  solution from the same start over a step (Grönwall with the one-sided Lipschitz constant
  μ₂(JΨ) over proven regions, :func:`gronwall_deviation`); δ is added to the Lohner set (r and box),
  so later steps propagate it through S·A like any other width.

The step's interval arithmetic is compiled (numba) once, looping over the boxes
of a batch, with directed rounding from :mod:`followset.interval.rounding` only
(one ulp outward after every correctly rounded operation); it performs exactly the
operations of the numpy interval engine (:mod:`followset.interval.arith`), so a batch
gives the same bits either way. All soundness lies in interval operations; floats
(midpoints, Q) are free choices whose inverses are enclosed rigorously.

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
import typing
from typing import Sequence

import numba
import numpy as np

from . import interval as ia
from .budget import box_limit, check_time, exceeded_boxes
from .fields import VectorField, Y1, Y2
from .interval.rounding import down, down_s, up, up_s
from .interval.scalar import iadd_s, idiv_s, imul_s, isub_s, nmax_s, nmin_s
from .interval.scalar_codegen import compile_scalar_interval
from .interval.taylor import TAYLOR_OPS, compile_taylor_tape
from .sivia import MAX_COORD  # one coordinate bound for search boxes, starts and tube boxes
from .symbolic import compile_interval

__all__ = ["TaylorIntegrator", "Tube", "TubeBlowUp", "TrajectoryStatus", "TrajectoryResult",
           "validate_trajectory", "integrate_tube", "MAX_COORD", "MAX_TUBE_WIDTH", "MAX_STEPS",
           "TaylorCoefficients", "SymbolicCoefficients", "ScalarSymbolicCoefficients", "TaylorADCoefficients",
           "taylor_coefficients", "auto_ad", "COEFFICIENT_METHODS",
           "LohnerState", "LohnerStep", "QRLohner", "time_powers", "sub_intervals",
           "exp_upper", "lognorm_upper", "gronwall_deviation"]

#: a tube box wider than this [m] has blown up: it proves nothing and its arithmetic is near overflow
MAX_TUBE_WIDTH = 1e12
#: most nominal steps (t_end / dt) of one integration: beyond it the tube's memory is the problem
MAX_STEPS = 10_000_000
#: how :func:`taylor_coefficients` may enclose f^[k]
COEFFICIENT_METHODS = ("auto", "ad", "symbolic")

log = logging.getLogger(__name__)

_WHOLE = (-math.inf, math.inf)


# =============================================================== Taylor coefficients over boxes
class TaylorCoefficients:
    """Enclosures of the Taylor coefficients f^[k] = L^k_Ψ y / k! of the flow over a batch of boxes.

    Boxes are given as ``lo``, ``hi`` float arrays (N, 2). Arrays returned (intervals as a last
    axis (lo, hi)):

    * :meth:`series`: ``C`` (N, K+1, 2, 2) with ``C[:, k, i]`` ∋ f^[k]_i([y]) for k = 1..K
      (``C[:, 0]`` is the box itself; with ``top`` (N, K+2, 2, 2), k = K+1 too), and with
      ``jacobian`` also ``J`` (N, K+1, 4, 2) with
      ``J[:, k, e]`` ∋ ∂f^[k]_i/∂y_j, e = 2i + j (``J[:, 0]`` unused);
    * :meth:`remainder`: (N, 2, 2) ∋ f^[K+1]([y]);
    * :meth:`second`: (N, 2, 2) ∋ f^[2]([y]) = ÿ/2 along the flow;
    * :meth:`first_order`: f^[1] = Ψ and its Jacobian (N, 2, 2), (N, 4, 2) alone.

    :meth:`coefs_jac`, :meth:`coefs` and :meth:`top` are the same on
    :class:`~followset.interval.Interval` pairs (lists of intervals, f^[k]_i at index 2(k−1)+i).
    """

    order: int

    def series(self, lo: np.ndarray, hi: np.ndarray, jacobian: bool = True, top: bool = False):
        raise NotImplementedError

    def remainder(self, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def second(self, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def first_order(self, lo: np.ndarray, hi: np.ndarray):
        """(f^[1] = Ψ (N, 2, 2), ∂f^[1]/∂y = JΨ (N, 4, 2)) enclosed over the boxes: :meth:`series`'s k = 1
        (subclasses that can stop at order 1 do)."""
        C, J = self.series(lo, hi, jacobian=True)
        return C[:, 1], J[:, 1]

    # -- the same on Interval pairs -------------------------------------------------------
    @staticmethod
    def _bounds(y1: ia.Interval, y2: ia.Interval):
        lo = np.stack(np.broadcast_arrays(y1.lo, y2.lo), 1)
        hi = np.stack(np.broadcast_arrays(y1.hi, y2.hi), 1)
        return lo, hi

    def coefs_jac(self, y1: ia.Interval, y2: ia.Interval):
        """([f^[1]_1, f^[1]_2, ..., f^[K]_2], [∂f^[1]_1/∂y1, ..., ∂f^[K]_2/∂y2]) as Intervals."""
        C, J = self.series(*self._bounds(y1, y2), jacobian=True)
        K = self.order
        return ([ia.Interval(C[:, k, i, 0], C[:, k, i, 1]) for k in range(1, K + 1) for i in range(2)],
                [ia.Interval(J[:, k, e, 0], J[:, k, e, 1]) for k in range(1, K + 1) for e in range(4)])

    def coefs(self, y1: ia.Interval, y2: ia.Interval):
        """[f^[1]_1, f^[1]_2, ..., f^[K]_2] as Intervals."""
        C, _ = self.series(*self._bounds(y1, y2), jacobian=False)
        return [ia.Interval(C[:, k, i, 0], C[:, k, i, 1]) for k in range(1, self.order + 1) for i in range(2)]

    def top(self, y1: ia.Interval, y2: ia.Interval):
        """(f^[K+1]_1, f^[K+1]_2) as Intervals."""
        R = self.remainder(*self._bounds(y1, y2))
        return ia.Interval(R[:, 0, 0], R[:, 0, 1]), ia.Interval(R[:, 1, 0], R[:, 1, 1])


def _iv_columns(lo: np.ndarray, hi: np.ndarray):
    """Boxes (N, 2) as two contiguous Intervals (the rounding fast path needs contiguous arrays)."""
    return (ia.Interval(np.ascontiguousarray(lo[:, 0]), np.ascontiguousarray(hi[:, 0])),
            ia.Interval(np.ascontiguousarray(lo[:, 1]), np.ascontiguousarray(hi[:, 1])))


def _to_array(ivs, n: int) -> np.ndarray:
    """A list of Intervals (each (n,) or 0-d) -> (n, len, 2)."""
    out = np.empty((n, len(ivs), 2))
    for j, x in enumerate(ivs):
        out[:, j, 0] = x.lo
        out[:, j, 1] = x.hi
    return out


@functools.lru_cache(maxsize=16)
def _batched_symbolic(field_key, order: int, field: VectorField):
    """f^[1..K], their Jacobians and f^[K+1], compiled for the batched interval engine (parameters as
    arguments: one compilation per field structure)."""
    ls = field.lie_series(order)
    co = ls.coefficients
    coeffs = [e for k in range(1, order + 1) for e in co[k]]
    jac = [e for row in ls.jacobians for e in row]
    return (compile_interval(coeffs, ls.symbols), compile_interval(jac, ls.symbols),
            compile_interval(list(co[order + 1]), ls.symbols))


class SymbolicCoefficients(TaylorCoefficients):
    """f^[k] from the symbolic Lie derivatives on the batched numpy interval engine: any field
    the engine evaluates (the "auto" choice for fields the AD tape does not take, :func:`auto_ad`)."""

    def __init__(self, field: VectorField, order: int):
        self.order = order
        self.coef_fn, self.jac_fn, self.top_fn = _batched_symbolic(field.structure_key, order, field)
        self.pv = field.param_intervals          # intervals: products of parameters rounded outward

    def series(self, lo, hi, jacobian=True, top=False):
        y1, y2 = _iv_columns(lo, hi)
        n, K = len(lo), self.order
        C = np.empty((n, K + 1 + top, 2, 2))
        C[:, 0] = np.stack([lo, hi], axis=2)
        C[:, 1:K + 1] = _to_array(self.coef_fn(y1, y2, *self.pv), n).reshape(n, K, 2, 2)
        if top:
            C[:, K + 1] = _to_array(self.top_fn(y1, y2, *self.pv), n)
        if not jacobian:
            return C, None
        J = np.zeros((n, K + 1, 4, 2))
        J[:, 1:] = _to_array(self.jac_fn(y1, y2, *self.pv), n).reshape(n, K, 4, 2)
        return C, J

    def remainder(self, lo, hi):
        return _to_array(self.top_fn(*_iv_columns(lo, hi), *self.pv), len(lo))

    def second(self, lo, hi):
        return _to_array(self.coef_fn(*_iv_columns(lo, hi), *self.pv)[2:4], len(lo))


@functools.lru_cache(maxsize=32)
def _scalar_symbolic(field_key, param_values: tuple, order: int, field: VectorField):
    """f^[1..K+1], ∂f^[1..K]/∂y and f^[K+1] (parameters as exact rationals, expanded) as straight-line
    scalar interval code (:mod:`followset.interval.scalar_codegen`)."""
    ls = field.lie_series(order, substitute=True)
    co = ls.coefficients
    flat = [e for k in range(1, order + 2) for e in co[k]]      # with f^[K+1]: shares the CSE of f^[K]
    jac = [e for row in ls.jacobians for e in row]
    return (compile_scalar_interval(flat, ls.symbols), compile_scalar_interval(jac, ls.symbols),
            compile_scalar_interval(list(co[order + 1]), ls.symbols))


class ScalarSymbolicCoefficients(TaylorCoefficients):
    """f^[k] from the expanded symbolic Lie derivatives as plain-float interval code, one box at a time
    (no numpy call per operation; ``method="symbolic"`` with ``single_box``). Polynomial fields (the code has
    + − × and integer powers); others raise ``ValueError`` when compiled. An overflow inside the code
    gives the whole line for that box (the caller's checks then fail for it)."""

    def __init__(self, field: VectorField, order: int):
        self.order = order
        self.coef_fn, self.jac_fn, self.top_fn = _scalar_symbolic(field.structure_key, field.param_values, order, field)

    @staticmethod
    def _eval(fn, lo, hi, width: int) -> np.ndarray:
        out = np.empty((len(lo), width, 2))
        for n in range(len(lo)):
            try:
                out[n] = np.asarray(fn(lo[n, 0], hi[n, 0], lo[n, 1], hi[n, 1])).reshape(width, 2)
            except ArithmeticError:        # overflow in the straight-line code: nothing is known
                out[n] = _WHOLE
        return out

    def series(self, lo, hi, jacobian=True, top=False):
        n, K = len(lo), self.order
        C = np.empty((n, K + 2, 2, 2))
        C[:, 0] = np.stack([lo, hi], axis=2)
        C[:, 1:] = self._eval(self.coef_fn, lo, hi, 2 * (K + 1)).reshape(n, K + 1, 2, 2)
        if not top:
            C = C[:, :K + 1]
        if not jacobian:
            return C, None
        J = np.zeros((n, K + 1, 4, 2))
        J[:, 1:] = self._eval(self.jac_fn, lo, hi, 4 * K).reshape(n, K, 4, 2)
        return C, J

    def remainder(self, lo, hi):
        return self._eval(self.top_fn, lo, hi, 2)

    def second(self, lo, hi):
        return self._eval(self.coef_fn, lo, hi, 2 * (self.order + 1))[:, 2:4]


@functools.lru_cache(maxsize=16)
def _taylor_tape(field_key, param_values: tuple, field: VectorField):
    consts = dict(zip(field.symbols[2:], param_values))
    return compile_taylor_tape(field.expressions["psi"], (Y1, Y2), consts)


class TaylorADCoefficients(TaylorCoefficients):
    """f^[k] (and ∂f^[k]/∂y) by interval Taylor-mode AD of the ODE (numba, :mod:`followset.interval.taylor`):
    the same quantities as the symbolic forms by a different rigorous evaluation, without building
    the Lie derivatives (large for rational fields). ``ValueError`` for fields whose Ψ has nodes the
    AD tape does not support (sin, exp, abs, ...); square roots are supported (:class:`ConstantSpeed`'s
    Ψ_v = v·Ψ/|Ψ|: where |Ψ| may vanish over a box its coefficients are the whole line)."""

    def __init__(self, field: VectorField, order: int):
        self.order = order
        self.tape = _taylor_tape(field.structure_key, field.param_values, field)

    def series(self, lo, hi, jacobian=True, top=False):
        K = self.order
        T = self.tape.jets(lo, hi, K + top, jacobian)          # (N, K + 1 (+1), 2, G, 2)
        C = np.empty((len(lo), K + 1 + top, 2, 2))
        C[:, 0] = np.stack([lo, hi], axis=2)
        C[:, 1:] = T[:, 1:, :, 0]
        if not jacobian:
            return C, None
        J = np.zeros((len(lo), K + 1, 4, 2))
        J[:, 1:] = T[:, 1:K + 1, :, 1:].reshape(len(lo), K, 4, 2)   # e = 2i + v
        return C, J

    def remainder(self, lo, hi):
        return self.tape.jets(lo, hi, self.order + 1, False)[:, self.order + 1, :, 0]

    def first_order(self, lo, hi):
        """(Ψ, JΨ) over the boxes from the jets of order ≤ 1 only: Taylor-mode AD computes coefficient k from
        those below it, so these are the numbers :meth:`series` gives for k = 1, at a fraction of its cost."""
        T = self.tape.jets(lo, hi, 1, True)                    # (N, 2, 2, 3, 2)
        return T[:, 1, :, 0], T[:, 1, :, 1:].reshape(len(lo), 4, 2)

    def second(self, lo, hi):
        return self.tape.jets(lo, hi, 2, False)[:, 2, :, 0]


def auto_ad(field: VectorField, order: int) -> TaylorADCoefficients | None:
    """The "auto" rule: AD coefficients whenever Ψ's tape compiles without square roots (polynomial and rational
    fields), else None (nodes the AD tape does not support: sin, ...; or square roots, which "ad" accepts).

    Why AD for both: rational fields (Loiter) have symbolic Lie derivatives that take ~30-45 s of sympy to
    compile and are large to evaluate; for polynomial ones (VanDerPol) the symbolic form compiles in 2-5 s per
    process (paid by every certify worker), its batched evaluation is slower, and it is not tighter: on
    VanDerPol's cycle tube (order 8, one box) AD ends 7x narrower (8.6e-7 vs 6.0e-6 m) and the viable set of
    paper's map keeps the same cells (10587), 2 s sooner.
    """
    try:
        ad = TaylorADCoefficients(field, order)
    except ValueError:
        return None
    if np.any(ad.tape.code[:, 0] == TAYLOR_OPS["SQRT"]):
        return None        # "auto" keeps its choice of before the SQRT opcode (ConstantSpeed: symbolic); "ad" takes it
    return ad


def taylor_coefficients(field: VectorField, order: int, method: str = "auto",
                        single_box: bool = False) -> TaylorCoefficients:
    """The one chooser of how f^[k] are enclosed (:data:`COEFFICIENT_METHODS`).

    ``"auto"``: :func:`auto_ad` (AD for polynomial and rational fields), else the symbolic Lie derivatives;
    ``"ad"``: Taylor-mode AD; ``"symbolic"``: the Lie derivatives. The symbolic form is the
    batched numpy engine, or (``single_box``: a caller that integrates one box at a time)
    the scalar straight-line code.
    """
    if method not in COEFFICIENT_METHODS:
        raise ValueError(f"taylor_coefficients: parameter 'method' must be one of {COEFFICIENT_METHODS}, "
                         f"got {method!r}")
    if isinstance(order, bool) or not isinstance(order, int) or order < 1:
        raise ValueError(f"taylor_coefficients: parameter 'order' must be an int >= 1, got {order!r}")
    if method == "ad":
        return TaylorADCoefficients(field, order)
    ad = auto_ad(field, order) if method == "auto" else None
    if ad is not None:
        return ad
    return ScalarSymbolicCoefficients(field, order) if single_box else SymbolicCoefficients(field, order)


# =============================================================== the QR-Lohner step (numba)
# Scalar interval operations on (lo, hi) floats, each exactly the numpy engine's operation
# (followset.interval.arith) on one element: same products, same NaN rules, same rounding.
# error_model="numpy": x / 0 is ±inf or NaN as in numpy (no ZeroDivisionError)
_JIT = dict(cache=True, nogil=True, error_model="numpy")
_MAXF = 1.7976931348623157e308


@numba.njit(inline="always", **_JIT)
def _imid(lo, hi):
    """Interval.mid: 0.5·lo + 0.5·hi clipped into [lo, hi] (np.clip's NaN rule)."""
    m = 0.5 * lo + 0.5 * hi
    if m == m:
        m = m if m > lo else lo
    if m == m:
        m = m if m < hi else hi
    return m


@numba.njit(inline="always", **_JIT)
def _clip_lo(x, bound):
    """Keep a blown-up lower bound finite-but-huge: np.clip(np.nan_to_num(x, nan=-inf), -inf, bound)
    (NaN → −inf, ±inf → ±the largest float, then at most ``bound``)."""
    if x != x:
        return -math.inf
    if x == math.inf:
        x = _MAXF
    elif x == -math.inf:
        x = -_MAXF
    return x if x <= bound else bound


@numba.njit(inline="always", **_JIT)
def _clip_hi(x, bound):
    """The upper-bound twin of :func:`_clip_lo`: np.clip(np.nan_to_num(x, nan=inf), -bound, inf)."""
    if x != x:
        return math.inf
    if x == math.inf:
        x = _MAXF
    elif x == -math.inf:
        x = -_MAXF
    return x if x >= -bound else -bound


@numba.njit(inline="always", **_JIT)
def _nan_to_num(x, nan, posinf, neginf):
    if x != x:
        return nan
    if x == math.inf:
        return posinf
    if x == -math.inf:
        return neginf
    return x


@numba.njit(**_JIT)
def _taylor_sum(y, C, tp, K, rem, with_rem, out):
    """out[n, i] ∋ y[n, i] + Σ_{k=1..K} tp[k]·C[n, k, i] (+ tp[K+1]·rem[n, i]): the Taylor polynomial
    with interval time tp[k] = [t]^k, summed in order k = 1, 2, ... (eq. of the a-priori enclosure)."""
    for n in range(y.shape[0]):
        for i in range(2):
            lo, hi = y[n, i, 0], y[n, i, 1]
            for k in range(1, K + 1):
                ml, mh = imul_s(tp[k, 0], tp[k, 1], C[n, k, i, 0], C[n, k, i, 1])
                lo, hi = iadd_s(lo, hi, ml, mh)
            if with_rem:
                ml, mh = imul_s(tp[K + 1, 0], tp[K + 1, 1], rem[n, i, 0], rem[n, i, 1])
                lo, hi = iadd_s(lo, hi, ml, mh)
            out[n, i, 0] = lo
            out[n, i, 1] = hi


@numba.njit(**_JIT)
def _plus_remainder(P, t, tK1, out):
    """out = P + [0,h]^{K+1}·t: the Taylor polynomial over the step closed by a remainder t."""
    for n in range(P.shape[0]):
        for i in range(2):
            ml, mh = imul_s(tK1[0], tK1[1], t[n, i, 0], t[n, i, 1])
            out[n, i, 0], out[n, i, 1] = iadd_s(P[n, i, 0], P[n, i, 1], ml, mh)


@numba.njit(inline="always", **_JIT)
def _axis_pad(lo, hi):
    """Per-axis growth of [lo, hi]: half its width + 1e-12 m + 1e-15 of its magnitude."""
    return 0.5 * (hi - lo) + 1e-12 + 1e-15 * max(abs(lo), abs(hi))


@numba.njit(**_JIT)
def _apriori_start(c, B, tight):
    """First candidate B ⊃ c: per axis, c grown by :func:`_axis_pad` (rounded outward), or on every
    side by half the widest side of c + 1e-9 m."""
    for n in range(c.shape[0]):
        pad = 0.5 * nmax_s(c[n, 0, 1] - c[n, 0, 0], c[n, 1, 1] - c[n, 1, 0]) + 1e-9
        for i in range(2):
            if tight:
                d = _axis_pad(c[n, i, 0], c[n, i, 1])
                B[n, i, 0] = down_s(c[n, i, 0] - d)
                B[n, i, 1] = up_s(c[n, i, 1] + d)
            else:
                B[n, i, 0] = c[n, i, 0] - pad
                B[n, i, 1] = c[n, i, 1] + pad


@numba.njit(**_JIT)
def _apriori_check(P, t, tK1, B, c, verified):
    """c = P + [0,h]^{K+1}·t (t ∋ f^[K+1](B)); a box is verified once c ⊂ int B (then y(t) ∈ c ⊂ B)."""
    _plus_remainder(P, t, tK1, c)
    for n in range(P.shape[0]):
        if c[n, 0, 0] > B[n, 0, 0] and c[n, 0, 1] < B[n, 0, 1] and c[n, 1, 0] > B[n, 1, 0] and c[n, 1, 1] < B[n, 1, 1]:
            verified[n] = True


@numba.njit(**_JIT)
def _apriori_grow(B, c, verified, tight):
    """Unverified boxes: B ← hull(B, c), grown per axis by :func:`_axis_pad` of the hull (rounded
    outward), or on every side by half the widest side of c + 1e-9 m."""
    for n in range(B.shape[0]):
        if verified[n]:
            continue
        g = 0.5 * nmax_s(c[n, 0, 1] - c[n, 0, 0], c[n, 1, 1] - c[n, 1, 0]) + 1e-9
        for i in range(2):
            lo = nmin_s(B[n, i, 0], c[n, i, 0])
            hi = nmax_s(B[n, i, 1], c[n, i, 1])
            if tight:
                d = _axis_pad(lo, hi)
                B[n, i, 0] = down_s(lo - d)
                B[n, i, 1] = up_s(hi + d)
            else:
                B[n, i, 0] = lo - g
                B[n, i, 1] = hi + g


@numba.njit(**_JIT)
def _lohner_update(y, yh, A, r, C, J, Cm, rem, hp, K, y_out, yh_out, Q_out, r_out, good):
    """One QR-Lohner step for every box n (see the module docstring), with hp[k] = [h, h]^k:

    v = ŷ + Σ h^k f^[k](ŷ) + h^{K+1} f^[K+1](B);  D = [y] + Σ h^k f^[k]([y]) + h^{K+1} f^[K+1](B);
    M = (I + Σ h^k ∂f^[k]/∂y([y]))·A;  Q orthonormal from mid(M)'s longest (column · r width);
    r' = (Q⁻¹M)·r + Q⁻¹·(v − ŷ'),  ŷ' = mid(v);  [y'] = (ŷ' + Q·r') ∩ D.
    Blown-up bounds are kept finite-but-huge (1e150) or infinite, never NaN.
    """
    big = 1e150
    for n in range(y.shape[0]):
        yh0 = yh[n, 0]
        yh1 = yh[n, 1]
        v0l, v0h, v1l, v1h = yh0, yh0, yh1, yh1
        d0l, d0h, d1l, d1h = y[n, 0, 0], y[n, 0, 1], y[n, 1, 0], y[n, 1, 1]
        for k in range(1, K + 1):
            ml, mh = imul_s(hp[k, 0], hp[k, 1], Cm[n, k, 0, 0], Cm[n, k, 0, 1])
            v0l, v0h = iadd_s(v0l, v0h, ml, mh)
            ml, mh = imul_s(hp[k, 0], hp[k, 1], Cm[n, k, 1, 0], Cm[n, k, 1, 1])
            v1l, v1h = iadd_s(v1l, v1h, ml, mh)
            ml, mh = imul_s(hp[k, 0], hp[k, 1], C[n, k, 0, 0], C[n, k, 0, 1])
            d0l, d0h = iadd_s(d0l, d0h, ml, mh)
            ml, mh = imul_s(hp[k, 0], hp[k, 1], C[n, k, 1, 0], C[n, k, 1, 1])
            d1l, d1h = iadd_s(d1l, d1h, ml, mh)
        r0l, r0h = imul_s(hp[K + 1, 0], hp[K + 1, 1], rem[n, 0, 0], rem[n, 0, 1])
        r1l, r1h = imul_s(hp[K + 1, 0], hp[K + 1, 1], rem[n, 1, 0], rem[n, 1, 1])
        v0l, v0h = iadd_s(v0l, v0h, r0l, r0h)
        v1l, v1h = iadd_s(v1l, v1h, r1l, r1h)
        d0l, d0h = iadd_s(d0l, d0h, r0l, r0h)
        d1l, d1h = iadd_s(d1l, d1h, r1l, r1h)
        # S = I + Σ h^k ∂f^[k]/∂y over [y]  (row major S0 S1 / S2 S3)
        s = np.empty((4, 2))
        s[0, 0], s[0, 1] = 1.0, 1.0
        s[1, 0], s[1, 1] = 0.0, 0.0
        s[2, 0], s[2, 1] = 0.0, 0.0
        s[3, 0], s[3, 1] = 1.0, 1.0
        for k in range(1, K + 1):
            for e in range(4):
                ml, mh = imul_s(hp[k, 0], hp[k, 1], J[n, k, e, 0], J[n, k, e, 1])
                s[e, 0], s[e, 1] = iadd_s(s[e, 0], s[e, 1], ml, mh)
        # M = S·A
        a00, a01, a10, a11 = A[n, 0, 0], A[n, 0, 1], A[n, 1, 0], A[n, 1, 1]
        m = np.empty((4, 2))
        for row in range(2):
            sal, sah = s[2 * row, 0], s[2 * row, 1]
            sbl, sbh = s[2 * row + 1, 0], s[2 * row + 1, 1]
            xl, xh = imul_s(sal, sah, a00, a00)
            zl, zh = imul_s(sbl, sbh, a10, a10)
            m[2 * row, 0], m[2 * row, 1] = iadd_s(xl, xh, zl, zh)
            xl, xh = imul_s(sal, sah, a01, a01)
            zl, zh = imul_s(sbl, sbh, a11, a11)
            m[2 * row + 1, 0], m[2 * row + 1, 1] = iadd_s(xl, xh, zl, zh)
        # new orthonormal basis from mid(M): longest (column · r width) first (QR-Lohner)
        mm = np.empty(4)
        for e in range(4):
            mm[e] = _nan_to_num(_imid(m[e, 0], m[e, 1]), 0.0, 0.0, 0.0)
        rw0 = _nan_to_num(r[n, 0, 1] - r[n, 0, 0], 0.0, 1e300, -1.7976931348623157e308)
        rw1 = _nan_to_num(r[n, 1, 1] - r[n, 1, 0], 0.0, 1e300, -1.7976931348623157e308)
        sc0 = math.sqrt(mm[0] * mm[0] + mm[2] * mm[2]) * rw0
        sc1 = math.sqrt(mm[1] * mm[1] + mm[3] * mm[3]) * rw1
        first = 0 if sc0 >= sc1 else 1
        cx, cy = mm[first], mm[2 + first]
        nrm = math.sqrt(cx * cx + cy * cy)
        if nrm > 0:
            q0, q1 = cx / nrm, cy / nrm
        else:
            q0, q1 = 1.0, 0.0
        Q_out[n, 0, 0], Q_out[n, 0, 1], Q_out[n, 1, 0], Q_out[n, 1, 1] = q0, -q1, q1, q0
        # rigorous inverse of the float matrix Q = [[a, b], [c, d]]: adj(Q) / det(Q) in intervals
        xl, xh = imul_s(q0, q0, q0, q0)
        zl, zh = imul_s(-q1, -q1, q1, q1)
        dtl, dth = isub_s(xl, xh, zl, zh)
        qi = np.empty((4, 2))
        qi[0, 0], qi[0, 1] = idiv_s(q0, q0, dtl, dth)
        qi[1, 0], qi[1, 1] = idiv_s(q1, q1, dtl, dth)          # −b = q1
        qi[2, 0], qi[2, 1] = idiv_s(-q1, -q1, dtl, dth)        # −c
        qi[3, 0], qi[3, 1] = idiv_s(q0, q0, dtl, dth)
        yn0 = _imid(v0l, v0h)
        yn1 = _imid(v1l, v1h)
        dv0l, dv0h = isub_s(v0l, v0h, yn0, yn0)
        dv1l, dv1h = isub_s(v1l, v1h, yn1, yn1)
        # Q⁻¹·M
        qm = np.empty((4, 2))
        for row in range(2):
            for col in range(2):
                xl, xh = imul_s(qi[2 * row, 0], qi[2 * row, 1], m[col, 0], m[col, 1])
                zl, zh = imul_s(qi[2 * row + 1, 0], qi[2 * row + 1, 1], m[2 + col, 0], m[2 + col, 1])
                qm[2 * row + col, 0], qm[2 * row + col, 1] = iadd_s(xl, xh, zl, zh)
        rn = np.empty((2, 2))
        for row in range(2):
            xl, xh = imul_s(qm[2 * row, 0], qm[2 * row, 1], r[n, 0, 0], r[n, 0, 1])
            zl, zh = imul_s(qm[2 * row + 1, 0], qm[2 * row + 1, 1], r[n, 1, 0], r[n, 1, 1])
            al, ah = iadd_s(xl, xh, zl, zh)
            xl, xh = imul_s(qi[2 * row, 0], qi[2 * row, 1], dv0l, dv0h)
            al, ah = iadd_s(al, ah, xl, xh)
            xl, xh = imul_s(qi[2 * row + 1, 0], qi[2 * row + 1, 1], dv1l, dv1h)
            rn[row, 0], rn[row, 1] = iadd_s(al, ah, xl, xh)
        # [y'] = (ŷ' + Q·r') ∩ D
        for row in range(2):
            qa = Q_out[n, row, 0]
            qb = Q_out[n, row, 1]
            xl, xh = imul_s(rn[0, 0], rn[0, 1], qa, qa)
            zl, zh = imul_s(rn[1, 0], rn[1, 1], qb, qb)
            al, ah = iadd_s(xl, xh, zl, zh)
            yc = yn0 if row == 0 else yn1
            al, ah = iadd_s(al, ah, yc, yc)
            dl = d0l if row == 0 else d1l
            dh = d0h if row == 0 else d1h
            lo = _clip_lo(nmax_s(al, dl), big)
            hi = _clip_hi(nmin_s(ah, dh), big)
            y_out[n, row, 0] = lo
            y_out[n, row, 1] = hi
            r_out[n, row, 0] = _clip_lo(rn[row, 0], big)
            r_out[n, row, 1] = _clip_hi(rn[row, 1], big)
        good[n] = y_out[n, 0, 0] <= y_out[n, 0, 1] and y_out[n, 1, 0] <= y_out[n, 1, 1]
        yh_out[n, 0] = _nan_to_num(yn0, 0.0, 1.7976931348623157e308, -1.7976931348623157e308)
        yh_out[n, 1] = _nan_to_num(yn1, 0.0, 1.7976931348623157e308, -1.7976931348623157e308)


@numba.njit(**_JIT)
def _sub_boxes(y, C, sp_, K, rem, hull, out):
    """out[n, s] ∋ y(t) for t in the s-th time sub-interval (sp_[s, k] = [s_lo, s_hi]^k): the Taylor
    polynomial with interval time plus its remainder, ∩ the step's enclosure ``hull``."""
    for n in range(y.shape[0]):
        for s in range(sp_.shape[0]):
            for i in range(2):
                lo, hi = y[n, i, 0], y[n, i, 1]
                for k in range(1, K + 1):
                    ml, mh = imul_s(sp_[s, k, 0], sp_[s, k, 1], C[n, k, i, 0], C[n, k, i, 1])
                    lo, hi = iadd_s(lo, hi, ml, mh)
                ml, mh = imul_s(sp_[s, K + 1, 0], sp_[s, K + 1, 1], rem[n, i, 0], rem[n, i, 1])
                lo, hi = iadd_s(lo, hi, ml, mh)
                out[n, s, i, 0] = nmax_s(lo, hull[n, i, 0])
                out[n, s, i, 1] = nmin_s(hi, hull[n, i, 1])


# =============================================================== the integrator
@functools.lru_cache(maxsize=256)
def time_powers(lo: float, hi: float, order: int) -> np.ndarray:
    """[lo, hi]^k for k = 0..order+1 as an (order+2, 2) array (read-only), by
    :func:`followset.interval.power` (outward rounded; [1, 1] at k = 0)."""
    t = ia.Interval(lo, hi)
    out = np.empty((order + 2, 2))
    out[0] = 1.0
    for k in range(1, order + 2):
        p = ia.power(t, k)
        out[k] = float(p.lo), float(p.hi)
    out.flags.writeable = False
    return out


@functools.lru_cache(maxsize=256)
def sub_intervals(h: float, n_sub: int) -> tuple[tuple[float, float], ...]:
    """The n_sub time intervals [s_i, s_{i+1}] ⊃ [h·i/n_sub, h·(i+1)/n_sub] of a step (outward rounded, s_0 = 0)."""
    return tuple((max(float(down(h * i / n_sub)), 0.0), float(up(h * (i + 1) / n_sub))) for i in range(n_sub))


@dataclasses.dataclass
class LohnerState:
    """The sets y ∈ ([box]) ∩ (center + basis·[r]) of N boxes at one time (the Lohner set and its hull).

    ``box`` (N, 2, 2), ``center`` ŷ (N, 2), ``basis`` A (N, 2, 2) orthonormal, ``r`` (N, 2, 2) intervals.
    """

    box: np.ndarray
    center: np.ndarray
    basis: np.ndarray
    r: np.ndarray

    @classmethod
    def from_boxes(cls, boxes: np.ndarray) -> "LohnerState":
        """Start sets: the boxes themselves (ŷ their midpoints, A = I, r = box − ŷ rounded outward)."""
        boxes = np.ascontiguousarray(boxes, dtype=float)
        n = len(boxes)
        y1 = ia.Interval(boxes[:, 0, 0].copy(), boxes[:, 0, 1].copy())
        y2 = ia.Interval(boxes[:, 1, 0].copy(), boxes[:, 1, 1].copy())
        center = np.stack([y1.mid, y2.mid], axis=1)
        r1, r2 = y1 - center[:, 0], y2 - center[:, 1]
        r = np.stack([np.stack([r1.lo, r1.hi], 1), np.stack([r2.lo, r2.hi], 1)], 1)
        return cls(boxes.copy(), center, np.broadcast_to(np.eye(2), (n, 2, 2)).copy(), r)

    def __len__(self) -> int:
        return len(self.box)


@dataclasses.dataclass
class LohnerStep:
    """One step of :meth:`QRLohner.step` for N boxes, over [t, t + h].

    ``state``: the sets at t + h; ``verified`` (N,): the a-priori enclosure was proven
    (where False nothing below means anything); ``apriori`` B (N, 2, 2): y(s) ∈ B for all s in
    the step; ``enclosure`` (N, 2, 2) = P + [0,h]^{K+1} f^[K+1](B) ⊂ B, also holding y(s) on the
    step; ``finite`` (N,): the new set is non-empty (lo ≤ hi after the intersection).
    """

    h: float
    start: LohnerState
    state: LohnerState
    verified: np.ndarray
    apriori: np.ndarray
    enclosure: np.ndarray
    finite: np.ndarray
    coefficients: np.ndarray      # f^[k]([y_t]) (N, K+1, 2, 2)
    remainder: np.ndarray         # f^[K+1](B) (N, 2, 2)
    order: int
    #: disturbed steps only (:meth:`QRLohner.step` with a disturbance; None otherwise): δ (N,) [m], the
    #: proven bound on |y(s) − x(s)|₂ over the step between a solution y of the inclusion and the
    #: solution x of ẏ = Ψ from the same start (:func:`gronwall_deviation`)
    deviation: np.ndarray | None = None
    #: disturbed steps only: the verified a-priori box B0 and enclosure c0 ⊂ B0 of the undisturbed
    #: flow ẏ = Ψ from the start box (``apriori`` and ``enclosure`` then hold the disturbed solutions)
    apriori_flow: np.ndarray | None = None
    enclosure_flow: np.ndarray | None = None

    def sub_boxes(self, n_sub: int) -> np.ndarray:
        """(N, n_sub, 2, 2) boxes: the s-th holds y(t') for all t' in the s-th of n_sub equal parts of
        the step (:func:`sub_intervals`), each ∩ :attr:`enclosure`.

        Disturbed steps: the undisturbed sub-boxes (∩ c0) grown by δ on every side (a disc of radius δ
        lies in the box of half-width δ; δ bounds the deviation over the whole step), ∩ ``apriori``."""
        K = self.order
        sp_ = np.stack([time_powers(lo, hi, K) for lo, hi in sub_intervals(self.h, n_sub)])
        out = np.empty((len(self.start), n_sub, 2, 2))
        hull = self.enclosure if self.deviation is None else self.enclosure_flow
        _sub_boxes(self.start.box, self.coefficients, sp_, K, self.remainder, hull, out)
        if self.deviation is None:
            return out
        d = self.deviation[:, None, None]
        with np.errstate(invalid="ignore"):
            out[..., 0] = np.maximum(down(out[..., 0] - d), self.apriori[:, None, :, 0])
            out[..., 1] = np.minimum(up(out[..., 1] + d), self.apriori[:, None, :, 1])
        return out


class QRLohner:
    """The interval Taylor + QR-Lohner integrator, batched over boxes (a one-box call is a batch of one).

    ``coefficients``: how f^[k] are enclosed (:func:`taylor_coefficients`; its ``order`` is the
    Taylor order K). ``apriori_iterations``: tries to verify the a-priori enclosure per step.
    ``tight`` chooses how the a-priori candidate box is found (both are rigorous: only the
    verification c ⊂ int B matters): ``True`` starts from f^[K+1] at the box and grows each axis
    by half its own width (thin boxes stay thin: the smallest remainders, for validated
    trajectories); ``False`` starts from f^[K+1] over the Taylor polynomial and grows every side by
    half the widest one (the viable sets' rule, which the certified V counts depend on).
    """

    #: pieces of a step for the deviation bound of :meth:`disturb`
    DEVIATION_PIECES: typing.ClassVar[int] = 4

    def __init__(self, coefficients: TaylorCoefficients, apriori_iterations: int = 4, tight: bool = False):
        if isinstance(apriori_iterations, bool) or not isinstance(apriori_iterations, int) or apriori_iterations < 1:
            raise ValueError(f"QRLohner: parameter 'apriori_iterations' must be an int >= 1, "
                             f"got {apriori_iterations!r}")
        self.coefficients = coefficients
        self.order = coefficients.order
        self.apriori_iterations = apriori_iterations
        self.tight = bool(tight)
        #: Ψ = f^[1] and JΨ for :meth:`disturb` (None: ``coefficients``; an order-1 evaluator is cheaper)
        self.first: TaylorCoefficients | None = None

    def series(self, state: LohnerState):
        """f^[k] and ∂f^[k]/∂y over the sets' boxes: (C, J) of :meth:`TaylorCoefficients.series`
        (with f^[K+1] in C when ``tight``)."""
        return self.coefficients.series(np.ascontiguousarray(state.box[:, :, 0]),
                                        np.ascontiguousarray(state.box[:, :, 1]), top=self.tight)

    def apriori(self, C: np.ndarray, box: np.ndarray, h: float, active: np.ndarray | None = None):
        """(B, enclosure c, f^[K+1](B), verified) over [0, h] from :meth:`series`'s C at the boxes.

        P = [y] + Σ [0,h]^k f^[k]([y]); a candidate B is verified once c = P + [0,h]^{K+1} f^[K+1](B)
        ⊂ int B. Iterates until every ``active`` box (default: all) is verified or the tries are
        used up; where ``verified`` is False nothing is proven."""
        K = self.order
        cf = self.coefficients
        n = len(box)
        tp = time_powers(0.0, h, K)
        P = np.empty((n, 2, 2))
        _taylor_sum(box, C, tp, K, P, False, P)          # (the remainder argument is unused here)
        c = np.empty((n, 2, 2))
        guess = C[:, K + 1] if self.tight else cf.remainder(P[:, :, 0], P[:, :, 1])
        _plus_remainder(P, guess, tp[K + 1], c)
        B = np.empty((n, 2, 2))
        _apriori_start(c, B, self.tight)
        verified = np.zeros(n, dtype=np.bool_)
        t = None
        for _ in range(self.apriori_iterations):
            t = cf.remainder(np.ascontiguousarray(B[:, :, 0]), np.ascontiguousarray(B[:, :, 1]))
            _apriori_check(P, t, tp[K + 1], B, c, verified)
            if verified[active].all() if active is not None else verified.all():
                break
            _apriori_grow(B, c, verified, self.tight)
        # a verified box's B did not change after its check: t is f^[K+1](B) there
        return B, c, t, verified

    def step(self, state: LohnerState, h: float, active: np.ndarray | None = None,
             absolute: float = 0.0, relative: float = 0.0, rho: np.ndarray | None = None) -> LohnerStep:
        """Advance every set by h (one Taylor step; see the module docstring): :meth:`series`,
        :meth:`apriori`, :meth:`advance`.

        ``absolute`` a ≥ 0 [m/s] and ``relative`` η ≥ 0 [-] (finite): enclose instead every solution of
        the differential inclusion ẏ = Ψ(y) + u(t), u measurable, |u(t)|₂ ≤ a + η·|Ψ(y(t))|₂
        (:meth:`disturb`, with its first radius guess ``rho``). Both 0 (the default): exactly the undisturbed step.
        """
        C, J = self.series(state)
        st = self.advance(state, h, C, J, self.apriori(C, state.box, h, active))
        if absolute == 0.0 and relative == 0.0:
            return st
        return self.disturb(st, absolute, relative, rho)

    @staticmethod
    def next_rho(st: LohnerStep) -> np.ndarray:
        """A first radius guess for :meth:`disturb` on the step after ``st``: 1.5·δ + 1e-12 m where ``st``'s
        deviation bound was proved (the bound changes little from one step to the next), NaN elsewhere."""
        if st.deviation is None:
            raise ValueError("QRLohner.next_rho: parameter 'st' must be a disturbed step (it has no deviation)")
        with np.errstate(all="ignore"):
            return np.where(st.verified & np.isfinite(st.deviation), up(1.5 * st.deviation + 1e-12), np.nan)

    def disturb(self, st: LohnerStep, absolute: float, relative: float,
                rho: np.ndarray | None = None) -> LohnerStep:
        """The undisturbed step ``st`` widened to every solution of ẏ = Ψ(y) + u, |u|₂ ≤ a + η·|Ψ(y)|₂.

        Domain: a = ``absolute`` [m/s] and η = ``relative`` [-] finite ≥ 0; ``st`` an undisturbed step
        of this integrator (h = ``st.h`` > 0).

        Let x be the solution of ẏ = Ψ(y) from a start y0 in the start set and y a solution of the
        inclusion (u measurable) from the same y0. Split [0, h] into P = :attr:`DEVIATION_PIECES`
        sub-intervals I_i of length ≤ h_i (:func:`sub_intervals`) with the undisturbed tube boxes
        X_i ∋ x(s), s ∈ I_i (:meth:`LohnerStep.sub_boxes`), and take ρ > 0. With regions
        R_i = X_i + [−ρ, ρ]² (rounded outward), :func:`gronwall_deviation` computes

            δ_0 = 0,  δ_{i+1} ≥ δ_i·e^{μ_i⁺h_i} + ε_i·h_i·(1 + (μ_i⁺h_i/2)·e^{μ_i⁺h_i}),

        ε_i ≥ a + η·sup_{R_i}|Ψ|₂, μ_i⁺ = max(0, sup_{R_i} μ₂(JΨ)) (μ₂ = the logarithmic 2-norm).
        **If δ_P < ρ**, then for all s ∈ [0, h]:  |y(s) − x(s)|₂ ≤ δ_P  (G).
        Proof: while |y − x| < ρ, y(s) and the whole segment [x(s), y(s)] lie in the convex R_i, so
        (y − x)·(Ψ(y) − Ψ(x)) ≤ μ_i·|y − x|² (one-sided Lipschitz: μ₂ bounds the log-norm of the mean
        of JΨ on the segment) and |u| ≤ ε_i; so r = |y − x| satisfies r' ≤ μ_i r + ε_i on I_i and,
        by Grönwall, r(s) ≤ r(s_i)·e^{μ_i(s − s_i)} + ε_i·(e^{μ_i(s − s_i)} − 1)/μ_i ≤ δ_{i+1}
        ((e^x − 1)/x = Σ x^k/(k+1)! ≤ 1 + (x/2)e^x termwise as (k+1)! ≥ 2(k−1)!; for μ ≤ 0 the
        bound with μ⁺ = 0 holds). δ_i increases with i, so r ≤ δ_P < ρ on [0, h]: at a first time
        with r = ρ this would fail. ∎ Any ρ > 0 may be tried: ρ starts at the caller's guess ``rho`` (N,) where
        it is finite and > 0 (:meth:`next_rho`: from the previous step's δ, which saves a deviation bound per
        step), else at 1.5·δ_P(ρ = 0) + 1e-12 m, and becomes 1.5·δ_P + 1e-12 m after a failed try
        (:attr:`apriori_iterations` tries); where (G) is not proved ``verified`` is False.

        Then y(h) ∈ x(h) + disc(δ_P): the Lohner set grows as r' ← r' + [−δ_r, δ_r]² with
        δ_r = δ_P/ρ_Q ≥ δ_P/|column of Q| (the float basis Q = ρ_Q·rotation: disc(δ) ⊂ Q·[−δ_r, δ_r]²),
        and its box by [−δ_P, δ_P]²; both enter the next steps' S·A, so a contracting direction
        contracts the disturbance as well. ``apriori`` becomes B0 + [−δ_P, δ_P]² (holds y(s)),
        ``enclosure`` (c0 + [−δ_P, δ_P]²) ∩ that, :meth:`LohnerStep.sub_boxes` grows by δ_P; the
        undisturbed B0, c0 stay as ``apriori_flow``, ``enclosure_flow``; ``deviation`` = δ_P.
        Ψ and JΨ over R_i come from :attr:`first` (default: the step's coefficients).
        """
        for name, v in (("absolute", absolute), ("relative", relative)):
            if isinstance(v, bool) or not isinstance(v, (int, float, np.floating)) or not (math.isfinite(v) and v >= 0):
                raise ValueError(f"QRLohner.disturb: parameter {name!r} must be a finite number >= 0, got {v!r}")
        if st.deviation is not None:
            raise ValueError("QRLohner.disturb: parameter 'st' must be an undisturbed step (it has a deviation)")
        first = self.coefficients if self.first is None else self.first
        B0, c0 = st.apriori, st.enclosure
        n = len(B0)
        P = self.DEVIATION_PIECES
        X = st.sub_boxes(P)                                   # (n, P, 2, 2) ∋ x(s) on each piece
        verified = np.zeros(n, dtype=bool)
        delta = np.zeros(n)
        with np.errstate(all="ignore"):
            rho = np.full(n, np.nan) if rho is None else np.array(rho, dtype=float)
            if rho.shape != (n,):
                raise ValueError(f"QRLohner.disturb: parameter 'rho' must have shape ({n},) (one radius per set), "
                                 f"got {rho.shape}")
            guess = np.isfinite(rho) & (rho > 0)
            if not guess.all():
                idx = np.nonzero(~guess)[0]
                rho[idx] = up(1.5 * gronwall_deviation(first, X[idx], st.h, absolute, relative) + 1e-12)
            todo = st.verified & np.isfinite(rho)
            for _ in range(self.apriori_iterations):
                if not todo.any():
                    break
                idx = np.nonzero(todo)[0]
                R = np.empty((len(idx), P, 2, 2))
                R[..., 0] = down(X[idx, :, :, 0] - rho[idx, None, None])
                R[..., 1] = up(X[idx, :, :, 1] + rho[idx, None, None])
                di = gronwall_deviation(first, R, st.h, absolute, relative)
                good = np.isfinite(di) & np.isfinite(R).all(axis=(1, 2, 3)) & (di < rho[idx])
                gi = idx[good]
                delta[gi], verified[gi] = di[good], True
                todo[gi] = False
                rho[idx[~good]] = up(1.5 * di[~good] + 1e-12)
                todo &= np.isfinite(rho)
            dd = delta[:, None]
            new = st.state
            q = new.basis
            col = ia.sqrt(ia.sqr(ia.Interval(q[:, 0, 0])) + ia.sqr(ia.Interval(q[:, 1, 0]))).lo  # ≤ |Q e1| = |Q e2|
            dr = np.where(col > 0, (ia.Interval(delta) / ia.Interval(np.where(col > 0, col, 1.0))).hi, np.inf)
            r = np.empty_like(new.r)
            r[:, :, 0] = down(new.r[:, :, 0] - dr[:, None])
            r[:, :, 1] = up(new.r[:, :, 1] + dr[:, None])
            box = np.empty_like(new.box)
            box[:, :, 0] = down(new.box[:, :, 0] - dd)
            box[:, :, 1] = up(new.box[:, :, 1] + dd)
            B = np.empty_like(B0)
            B[:, :, 0] = down(B0[:, :, 0] - dd)
            B[:, :, 1] = up(B0[:, :, 1] + dd)
            enc = np.empty_like(c0)
            enc[:, :, 0] = np.maximum(down(c0[:, :, 0] - dd), B[:, :, 0])
            enc[:, :, 1] = np.minimum(up(c0[:, :, 1] + dd), B[:, :, 1])
            finite = st.finite & np.isfinite(r).all(axis=(1, 2)) & np.isfinite(box).all(axis=(1, 2))
        state = LohnerState(box, new.center, new.basis, r)
        return dataclasses.replace(st, state=state, verified=st.verified & verified, apriori=B, enclosure=enc,
                                   finite=finite, deviation=delta, apriori_flow=B0, enclosure_flow=c0)

    def advance(self, state: LohnerState, h: float, C: np.ndarray, J: np.ndarray, apriori) -> LohnerStep:
        """The Lohner step over [t, t + h] from the series (C, J) at the boxes and :meth:`apriori`'s result."""
        K = self.order
        n = len(state)
        B, c, rem, verified = apriori
        Cm, _ = self.coefficients.series(state.center, state.center, jacobian=False)
        new = LohnerState(np.empty((n, 2, 2)), np.empty((n, 2)), np.empty((n, 2, 2)), np.empty((n, 2, 2)))
        finite = np.empty(n, dtype=np.bool_)
        _lohner_update(state.box, state.center, state.basis, state.r, C, J, Cm, rem, time_powers(h, h, K), K,
                       new.box, new.center, new.basis, new.r, finite)
        return LohnerStep(h, state, new, verified, B, c, finite, C, rem, K)


# =============================================================== bounded disturbances
def exp_upper(x: np.ndarray) -> np.ndarray:
    """Rigorous upper bounds of e^x for float arrays x ≥ 0 (inf where x is inf, NaN or > 709).

    e^x = (e^y)^{2^m} with y = x·2^−m ≤ 1/2 (enclosed), e^y ≤ Σ_{k≤12} y^k/k! + 2·y^13/13! (Lagrange
    remainder, e^{θy} ≤ e^{1/2} < 2), then m interval squarings: every operation outward rounded
    (:mod:`followset.interval`), no libm exp.
    """
    x = np.asarray(x, dtype=float)
    bad = ~np.isfinite(x) | (x > 709.0) | (x < 0)
    xs = np.where(bad, 0.0, x)
    with np.errstate(divide="ignore"):
        ms = np.where(xs <= 0.5, 0, np.ceil(np.log2(np.maximum(xs, 0.5) / 0.5)) + 1).astype(int)
    out = np.empty_like(xs)
    for m in np.unique(ms):                          # one reduction per 2^m (few distinct values)
        sel = ms == m
        y = ia.Interval(xs[sel]) * ia.Interval(2.0 ** -int(m))
        term = ia.Interval(np.ones_like(y.lo))
        total = ia.Interval(np.ones_like(y.lo))
        for k in range(1, 13):
            term = term * y / float(k)
            total = total + term
        total = total + term * y * (2.0 / 13.0)      # 2·y^13/13!: term = y^12/12!
        for _ in range(int(m)):
            total = ia.sqr(total)
        out[sel] = total.hi
    return np.where(bad, np.inf, out).reshape(x.shape)


def lognorm_upper(J: np.ndarray) -> np.ndarray:
    """Upper bounds of the logarithmic norm μ₂(A) = λ_max((A + Aᵀ)/2) over interval 2×2 matrices.

    ``J`` (N, 4, 2): entries A = [[a, b], [c, d]] as intervals at e = 2i + j (the layout of
    :meth:`TaylorCoefficients.series`'s Jacobians). Closed form for 2×2:
    μ₂ = (a + d)/2 + sqrt(((a − d)/2)² + ((b + c)/2)²), evaluated in intervals (hi; NaN → inf).
    """
    a, b, c, d = (ia.Interval(J[:, e, 0], J[:, e, 1]) for e in range(4))
    s = (a + d) * 0.5
    r = ia.sqrt(ia.sqr((a - d) * 0.5) + ia.sqr((b + c) * 0.5))
    mu = (s + r).hi
    return np.where(np.isnan(mu), np.inf, mu)


def gronwall_deviation(coefficients: TaylorCoefficients, regions: np.ndarray, h: float, absolute: float = 0.0,
                       relative: float = 0.0) -> np.ndarray:
    """δ_P (N,) [m]: the deviation recursion of :meth:`QRLohner.disturb`, rigorously rounded up.

    ``regions`` (N, P, 2, 2): box R_i for the i-th of P equal pieces of [0, h] (:func:`sub_intervals`);
    h > 0 [s]; a = ``absolute`` [m/s], η = ``relative`` [-] finite ≥ 0. Per piece (length h_i rounded up):
    ε_i ≥ a + η·sup_{R_i}|Ψ|₂ (Ψ = f^[1] of ``coefficients`` over R_i), μ_i⁺ = max(0, :func:`lognorm_upper`
    of ∂f^[1]/∂y over R_i), g_i = e^{μ_i⁺h_i} (:func:`exp_upper`), and
    δ_{i+1} = δ_i·g_i + ε_i·h_i·(1 + (μ_i⁺h_i/2)·g_i), δ_0 = 0. inf where anything is not finite.
    """
    N, P = regions.shape[:2]
    flat = regions.reshape(N * P, 2, 2)
    C1, J1 = coefficients.first_order(np.ascontiguousarray(flat[:, :, 0]), np.ascontiguousarray(flat[:, :, 1]))
    p1 = ia.Interval(C1[:, 0, 0], C1[:, 0, 1])
    p2 = ia.Interval(C1[:, 1, 0], C1[:, 1, 1])
    speed = ia.sqrt(ia.sqr(ia.Interval(p1.mag)) + ia.sqr(ia.Interval(p2.mag))).hi      # ≥ sup_R |Ψ|₂
    eps = (ia.Interval(absolute) + ia.Interval(relative) * ia.Interval(speed)).hi.reshape(N, P)
    mu = np.maximum(lognorm_upper(J1), 0.0).reshape(N, P)
    delta = ia.Interval(np.zeros(N))
    for i, (lo, hi) in enumerate(sub_intervals(float(h), P)):
        hi_i = float((ia.Interval(hi) - ia.Interval(lo)).hi)
        x = (ia.Interval(mu[:, i]) * hi_i).hi
        g = ia.Interval(exp_upper(x))
        delta = delta * g + ia.Interval(eps[:, i]) * hi_i * (1.0 + ia.Interval(x) * 0.5 * g)
    out = delta.hi
    return np.where(np.isfinite(out) & np.isfinite(eps).all(axis=1) & np.isfinite(mu).all(axis=1), out, np.inf)


# =============================================================== validated trajectories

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
    """Validated trajectories: :class:`QRLohner` (Taylor order ``order``) on one box, adaptive steps.

    Works for fields whose Lie derivatives are rational functions (VanDerPol,
    Loiter, polynomial/rational SympyField); others raise ``ValueError``.
    """

    field: VectorField
    order: int = 10          # Taylor order K
    dt: float = 0.1          # [s] nominal step (halved where the a-priori enclosure fails)
    min_dt: float = 1e-6     # [s]
    tube_width: float = 0.5  # [m] target width of tube sub-boxes (refinement inside a step)

    #: a-priori tries per step before the step is halved
    APRIORI_ITERATIONS: typing.ClassVar[int] = 6
    #: most tube sub-boxes per step
    MAX_SUB_BOXES: typing.ClassVar[int] = 64

    def __post_init__(self):
        if not isinstance(self.order, int) or not (1 <= self.order <= 30):
            raise ValueError(f"TaylorIntegrator: parameter 'order' must be an int in 1..30, got {self.order!r}")
        for name in ("dt", "min_dt", "tube_width"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"TaylorIntegrator: parameter {name!r} must be > 0, got {v!r}")

    @property
    def lohner(self) -> QRLohner:
        """The integrator (coefficients by :func:`taylor_coefficients`, one box at a time)."""
        return QRLohner(taylor_coefficients(self.field, self.order, single_box=True), self.APRIORI_ITERATIONS,
                        tight=True)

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
        lohner = self.lohner
        state = LohnerState.from_boxes(y0[None])
        t = 0.0
        step_t, step_b = [0.0], [y0.copy()]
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
                t, h, state = self._step(lohner, state, t, t_end, h, sub_t, sub_b)
            except (ArithmeticError, FloatingPointError) as exc:  # overflow, no a-priori enclosure
                raise TubeBlowUp(f"validated integration failed at t = {t:.6g} s: {exc}", t,
                                 tube_so_far()) from exc
            step_t.append(t)
            step_b.append(state.box[0].copy())
        return tube_so_far()

    def _step(self, lohner: QRLohner, state: LohnerState, t, t_end, h, sub_t, sub_b):
        """One step from t: appends its sub-boxes; returns (t + h, next nominal h, the new state)."""
        h = min(h, t_end - t)
        C, J = lohner.series(state)
        apriori = lohner.apriori(C, state.box, h)
        while not apriori[3][0]:
            h *= 0.5
            if h < self.min_dt:
                raise ArithmeticError(f"no a-priori enclosure even with dt = {h:.3g} s (the tube blew up)")
            apriori = lohner.apriori(C, state.box, h)
        st = lohner.advance(state, h, C, J, apriori)
        Btube = st.enclosure[0]
        if not _box_ok(Btube):
            raise ArithmeticError(f"the a-priori enclosure is non-finite or huge: {Btube.tolist()}")
        if not (st.finite[0] and _box_ok(st.state.box[0])):
            raise ArithmeticError(f"the enclosure of y(t + h) is non-finite or huge: {st.state.box[0].tolist()}")
        # tube refinement on sub-intervals of [0, h]: about tube_width wide
        width = float(np.max(Btube[:, 1] - Btube[:, 0]))
        n_sub = max(1, min(self.MAX_SUB_BOXES, int(math.ceil(width / self.tube_width))))
        boxes = st.sub_boxes(n_sub)[0]
        # appended only once the whole step succeeded: a blow-up leaves whole steps behind
        for i in range(n_sub):
            sub_b.append(boxes[i])
            sub_t.append(t + h * (i + 1) / n_sub if i < n_sub - 1 else t + h)
        return t + h, min(self.dt, 2 * h), st.state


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
