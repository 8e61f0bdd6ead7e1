"""Vectorized interval arithmetic with outward rounding.

An :class:`Interval` holds two float arrays ``lo`` and ``hi`` of the same shape:
element ``k`` is the real interval ``[lo[k], hi[k]]``. Every operation returns an
interval that *encloses* the exact real result of the operation applied to every
real point of its operands (the enclosure property, tested with hypothesis in
``tests/test_interval_enclosure.py``). Directed rounding comes from
:mod:`followset.interval.rounding` only.

Conventions
-----------
* Python ints and floats mix freely with intervals and are taken as exact reals
  (a float parameter *is* the parameter). Constants that are not floats (1/3,
  0.1 typed in a formula) are enclosed by the symbolic compiler, not here.
* Unbounded results are allowed (``[-inf, inf]`` is the whole line), empty
  intervals are not produced: functions restricted to a domain (``sqrt``)
  intersect their argument with that domain first, as in pyinterval.
* NaN never appears in a result: indeterminate forms widen to the whole line.
"""

from __future__ import annotations

import math

import numpy as np

import numba

from .rounding import down, down_s, up, up_s, widen_down, widen_up
from .scalar import imul_s

__all__ = ["Interval", "as_interval", "sqr", "sqrt", "isqrt_pos", "power", "absolute",
           "minimum", "maximum", "sin", "cos", "hull", "intersect", "PI"]

_TWO_PI_LO = 6.283185307179586  # float(2*pi) rounds down: 2*pi = 6.28318530717958647692...
_TWO_PI_HI = 6.283185307179587


class Interval:
    """A batch of closed real intervals ``[lo, hi]`` (numpy arrays of one shape)."""

    __slots__ = ("lo", "hi")
    __array_ufunc__ = None  # numpy scalars defer to our reflected operators

    def __init__(self, lo, hi=None):
        lo = np.asarray(lo, dtype=float)
        hi = lo if hi is None else np.asarray(hi, dtype=float)
        if lo.shape != hi.shape:
            lo, hi = np.broadcast_arrays(lo, hi)
        self.lo = lo
        self.hi = hi

    # ----------------------------------------------------------------- basics
    @property
    def shape(self):
        return self.lo.shape

    @property
    def mid(self):
        """A float inside each interval (finite bounds assumed)."""
        m = 0.5 * self.lo + 0.5 * self.hi
        return np.clip(m, self.lo, self.hi)

    @property
    def width(self):
        """Upper bound of ``hi - lo``."""
        return up(self.hi - self.lo)

    @property
    def mag(self):
        """max |x| over the interval."""
        return np.maximum(np.abs(self.lo), np.abs(self.hi))

    @property
    def mig(self):
        """min |x| over the interval (0 if it holds 0)."""
        m = np.minimum(np.abs(self.lo), np.abs(self.hi))
        return np.where((self.lo <= 0) & (self.hi >= 0), 0.0, m)

    def contains(self, x):
        x = np.asarray(x, dtype=float)
        return (self.lo <= x) & (x <= self.hi)

    def __getitem__(self, key):
        return Interval(self.lo[key], self.hi[key])

    def __repr__(self):
        return f"Interval(lo={self.lo!r}, hi={self.hi!r})"

    def __len__(self):
        return len(self.lo)

    # ------------------------------------------------------------- arithmetic
    def __neg__(self):
        return Interval(-self.hi, -self.lo)

    def __pos__(self):
        return self

    def __add__(self, other):
        if isinstance(other, np.ndarray):
            other = Interval(other)
        if isinstance(other, Interval):
            with np.errstate(invalid="ignore", over="ignore"):   # inf - inf: NaN, as the unfused sum
                return Interval(_add_down(self.lo, other.lo), _add_up(self.hi, other.hi))
        c = _scalar(other)
        if c == 0.0:
            return self
        return Interval(down(self.lo + c), up(self.hi + c))

    __radd__ = __add__

    def __sub__(self, other):
        if isinstance(other, np.ndarray):
            other = Interval(other)
        if isinstance(other, Interval):
            with np.errstate(invalid="ignore", over="ignore"):
                return Interval(_sub_down(self.lo, other.hi), _sub_up(self.hi, other.lo))
        c = _scalar(other)
        if c == 0.0:
            return self
        return Interval(down(self.lo - c), up(self.hi - c))

    def __rsub__(self, other):
        if isinstance(other, np.ndarray):
            return Interval(other) - self
        c = _scalar(other)
        return Interval(down(c - self.hi), up(c - self.lo))

    def __mul__(self, other):
        if isinstance(other, np.ndarray):
            other = Interval(other)
        if isinstance(other, Interval):
            return _mul(self, other)
        c = _scalar(other)
        if c == 1.0:
            return self
        if c == 0.0:
            return Interval(np.zeros_like(self.lo))
        a, b = self.lo * c, self.hi * c
        if c < 0:
            a, b = b, a
        return Interval(_nan_to(down(a), 0.0), _nan_to(up(b), 0.0))

    __rmul__ = __mul__

    def __truediv__(self, other):
        if isinstance(other, np.ndarray):
            other = Interval(other)
        if isinstance(other, Interval):
            return _div(self, other)
        c = _scalar(other)
        if c == 0.0:
            full = np.full_like(self.lo, np.inf)
            return Interval(-full, full)
        a, b = self.lo / c, self.hi / c
        if c < 0:
            a, b = b, a
        return Interval(down(a), up(b))

    def __rtruediv__(self, other):
        return _div(as_interval(other, like=self.lo), self)

    def __pow__(self, n):
        return power(self, n)


def _scalar(v) -> float:
    if isinstance(v, (int, np.integer)):
        f = float(v)
        if int(f) != int(v):  # |v| > 2**53 would be silently rounded
            raise ValueError(f"integer constant {v} is not exactly representable as a float")
        return f
    if isinstance(v, (float, np.floating)):
        return float(v)
    raise TypeError(f"cannot mix Interval with {type(v).__name__}")


def _nan_to(x, value):
    return np.where(np.isnan(x), value, x)


def as_interval(v, like=None) -> Interval:
    """``v`` as an :class:`Interval` (numbers and arrays are degenerate intervals)."""
    if isinstance(v, Interval):
        return v
    if isinstance(v, (int, np.integer)):
        v = _scalar(v)  # an int that is not exactly a float is rejected, never rounded
    if like is not None:
        return Interval(np.broadcast_to(np.asarray(v, dtype=float), np.shape(like)).copy())
    return Interval(np.asarray(v, dtype=float))


# ------------------------------------------------------------------ fused kernels
# The bounds of a product, sum, difference and square, element by element in one pass (numpy ufuncs compiled by
# numba: they broadcast like numpy; the product is :func:`.scalar.imul_s`, the validated integrator's too).
# Each is the numpy formula it replaces, operation for operation: the same correctly
# rounded IEEE products / sums, then the one-ulp step of :func:`.rounding.down_s` / :func:`.rounding.up_s`
# (bit for bit np.nextafter), so results are identical to the unfused code, bit for bit
# (``tests/test_interval_enclosure.py::test_fused_kernels_match_the_numpy_formulas``); they only skip the
# ~14 temporaries of the numpy version (the interval engine's hot path: 40 % of a tail proof).
_SIG4 = ["float64(float64, float64, float64, float64)"]
_SIG2 = ["float64(float64, float64)"]
_KEEP: list = []


def _ufunc(signatures):
    """``numba.vectorize(signatures, cache=True)`` as the plain numpy ufunc it builds: the DUFunc wrapper's
    Python-level ``__call__`` costs ~2.5 µs a call, and a certificate makes ~10⁶ calls."""
    def deco(fn):
        du = numba.vectorize(signatures, cache=True)(fn)
        _KEEP.append(du)            # the ufunc's loops live in the DUFunc's compiled library: keep it alive
        return du.ufunc
    return deco


@_ufunc(_SIG4)
def _mul_lo(alo, ahi, blo, bhi):
    return imul_s(alo, ahi, blo, bhi)[0]


@_ufunc(_SIG4)
def _mul_hi(alo, ahi, blo, bhi):
    return imul_s(alo, ahi, blo, bhi)[1]


@_ufunc(_SIG2)
def _add_down(a, b):
    return down_s(a + b)


@_ufunc(_SIG2)
def _add_up(a, b):
    return up_s(a + b)


@_ufunc(_SIG2)
def _sub_down(a, b):
    return down_s(a - b)


@_ufunc(_SIG2)
def _sub_up(a, b):
    return up_s(a - b)


@_ufunc(_SIG2)
def _sqr_lo(lo, hi):
    if lo != lo or hi != hi:        # NaN in, NaN out (as np.minimum / np.maximum)
        return lo + hi
    if lo <= 0.0 <= hi:
        return 0.0
    m = min(abs(lo), abs(hi))
    r = down_s(m * m)
    return r if r > 0.0 else 0.0


@_ufunc(_SIG2)
def _sqr_hi(lo, hi):
    if lo != lo or hi != hi:
        return lo + hi
    m = max(abs(lo), abs(hi))
    return up_s(m * m)


def _mul(a: Interval, b: Interval) -> Interval:
    with np.errstate(invalid="ignore", over="ignore"):  # 0·inf and overflow: handled in the kernels / inf
        return Interval(_mul_lo(a.lo, a.hi, b.lo, b.hi), _mul_hi(a.lo, a.hi, b.lo, b.hi))


def _div(a: Interval, b: Interval) -> Interval:
    """a / b; a denominator interval holding 0 gives the whole line."""
    zero_in = (b.lo <= 0.0) & (b.hi >= 0.0)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        q1 = a.lo / b.lo
        q2 = a.lo / b.hi
        q3 = a.hi / b.lo
        q4 = a.hi / b.hi
        lo = np.minimum(np.minimum(q1, q2), np.minimum(q3, q4))
        hi = np.maximum(np.maximum(q1, q2), np.maximum(q3, q4))
    bad = zero_in | np.isnan(lo) | np.isnan(hi)
    lo = np.where(bad, -np.inf, down(lo))
    hi = np.where(bad, np.inf, up(hi))
    return Interval(lo, hi)


# ------------------------------------------------------------------ functions
def sqr(x: Interval) -> Interval:
    """x**2, exact range (the dependency of x*x removed). Domain: all reals."""
    x = as_interval(x)
    # (compiled branches may be evaluated eagerly: flags of the unused branch, e.g. inf + -inf, mean nothing)
    with np.errstate(over="ignore", invalid="ignore"):
        return Interval(_sqr_lo(x.lo, x.hi), _sqr_hi(x.lo, x.hi))


def _pow_nonneg(v, n: int, rnd):
    """v**n for float arrays v >= 0 by repeated squaring, each product rounded by ``rnd``."""
    result = np.ones_like(v)
    base = v
    with np.errstate(over="ignore"):    # overflow to inf is an enclosure (unbounded results are allowed)
        while n:
            if n & 1:
                result = rnd(result * base)
            n >>= 1
            if n:
                base = rnd(base * base)
    return np.maximum(result, 0.0) if rnd is down else result


def power(x: Interval, n: int) -> Interval:
    """x**n for an integer n (negative n: 1 / x**|n|). Domain: all reals (x != 0 for n < 0)."""
    if not isinstance(n, (int, np.integer)) or isinstance(n, bool):
        if isinstance(n, float) and n.is_integer():
            n = int(n)
        else:
            raise ValueError(f"power: exponent must be an integer, got {n!r}")
    n = int(n)
    x = as_interval(x)
    if n == 0:
        return Interval(np.ones_like(x.lo))
    if n < 0:
        return 1.0 / power(x, -n)
    if n == 1:
        return x
    if n == 2:
        return sqr(x)
    if n % 2 == 0:
        return Interval(_pow_nonneg(x.mig, n, down), _pow_nonneg(x.mag, n, up))
    # odd power: monotone increasing, sign-symmetric
    lo_mag_lo = _pow_nonneg(np.abs(x.lo), n, down)
    lo_mag_hi = _pow_nonneg(np.abs(x.lo), n, up)
    hi_mag_lo = _pow_nonneg(np.abs(x.hi), n, down)
    hi_mag_hi = _pow_nonneg(np.abs(x.hi), n, up)
    lo = np.where(x.lo >= 0, lo_mag_lo, -lo_mag_hi)
    hi = np.where(x.hi >= 0, hi_mag_hi, -hi_mag_lo)
    return Interval(lo, hi)


def sqrt(x: Interval) -> Interval:
    """sqrt over x ∩ [0, inf). Domain: x.hi >= 0 (an all-negative argument is a caller error)."""
    x = as_interval(x)
    lo = np.maximum(x.lo, 0.0)
    hi = np.maximum(x.hi, 0.0)
    r_lo = np.maximum(down(np.sqrt(lo)), 0.0)
    return Interval(np.where(lo == 0.0, 0.0, r_lo), up(np.sqrt(hi)))


def isqrt_pos(x: Interval) -> Interval:
    """1 / sqrt(x) for x > 0; [0, inf] where x may reach 0."""
    return 1.0 / sqrt(x)


def absolute(x: Interval) -> Interval:
    """|x|, exact range. Domain: all reals."""
    x = as_interval(x)
    return Interval(x.mig, x.mag)


def minimum(a, b) -> Interval:
    a, b = as_interval(a), as_interval(b)
    return Interval(np.minimum(a.lo, b.lo), np.minimum(a.hi, b.hi))


def maximum(a, b) -> Interval:
    a, b = as_interval(a), as_interval(b)
    return Interval(np.maximum(a.lo, b.lo), np.maximum(a.hi, b.hi))


def hull(a, b) -> Interval:
    a, b = as_interval(a), as_interval(b)
    return Interval(np.minimum(a.lo, b.lo), np.maximum(a.hi, b.hi))


def intersect(a, b) -> Interval:
    """a ∩ b for two enclosures of the same quantity (never empty for sound inputs)."""
    a, b = as_interval(a), as_interval(b)
    lo = np.maximum(a.lo, b.lo)
    hi = np.minimum(a.hi, b.hi)
    if np.any(lo > hi):
        raise ArithmeticError("intersect: disjoint enclosures of one quantity (unsound input)")
    return Interval(lo, hi)


def _contains_crit(lo, hi, phase):
    """True where [lo, hi] may contain phase + 2*k*pi for an integer k (conservative).

    t = (x - phase) / (2 pi) is computed in floats; its error is below
    1e-15 * (1 + |t|), so the tolerance 1e-12 * (1 + |t|) can only make the
    answer "may contain" more often, never less: sound.
    """
    t_lo = (lo - phase) / _TWO_PI_LO
    t_hi = (hi - phase) / _TWO_PI_LO
    tol_lo = 1e-12 * (1.0 + np.abs(t_lo))
    tol_hi = 1e-12 * (1.0 + np.abs(t_hi))
    return np.floor(t_hi + tol_hi) >= np.ceil(t_lo - tol_lo)


def _trig(x: Interval, fn, phase_max, phase_min) -> Interval:
    x = as_interval(x)
    lo, hi = x.lo, x.hi
    with np.errstate(invalid="ignore"):
        fa, fb = fn(lo), fn(hi)
    r_lo = np.maximum(widen_down(np.minimum(fa, fb)), -1.0)
    r_hi = np.minimum(widen_up(np.maximum(fa, fb)), 1.0)
    r_hi = np.where(_contains_crit(lo, hi, phase_max), 1.0, r_hi)
    r_lo = np.where(_contains_crit(lo, hi, phase_min), -1.0, r_lo)
    # wide, huge (libm loses its accuracy guarantee far out) or unbounded arguments
    whole = ~(np.abs(lo) < 1e8) | ~(np.abs(hi) < 1e8) | ((hi - lo) >= _TWO_PI_LO)
    r_lo = np.where(whole, -1.0, r_lo)
    r_hi = np.where(whole, 1.0, r_hi)
    return Interval(r_lo, r_hi)


def cos(x: Interval) -> Interval:
    """cos with exact extrema: max 1 at 2kπ, min -1 at π + 2kπ. Domain: all reals."""
    return _trig(x, np.cos, 0.0, math.pi)


def sin(x: Interval) -> Interval:
    """sin with exact extrema: max 1 at π/2 + 2kπ, min -1 at -π/2 + 2kπ. Domain: all reals."""
    return _trig(x, np.sin, 0.5 * math.pi, -0.5 * math.pi)


#: an enclosure of the real number π
PI = Interval(3.141592653589793, 3.1415926535897936)
