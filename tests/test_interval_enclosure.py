"""Property-based tests of the ENCLOSURE property of :mod:`followset.interval`.

For random boxes and random real points inside them, the exact real result of
each operation at the point must lie in the interval result. References are
exact (``fractions.Fraction`` for + - * / sqr power abs min max) or computed
with mpmath at 200 bits (sqrt, 1/sqrt, sin, cos): never with floats. Point
(degenerate) intervals are drawn often, since there the float result alone is
usually wrong and only outward rounding makes the enclosure hold.

Every result is also checked for NaN-freedom and ``lo <= hi``; batches of N
intervals must give exactly the N single (0-d) evaluations.
"""

from __future__ import annotations

import math
import operator
from fractions import Fraction

import mpmath
import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from followset import interval as ia
from followset.interval import Interval

INF = math.inf
PREC = 200  # bits, for every mpmath reference

SETTINGS = settings(max_examples=400, deadline=None,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
#: Overflow to ±inf is part of the design (unbounded results are allowed and the
#: outward rounding of ±inf is sound); numpy's overflow warning is not a failure.
pytestmark = pytest.mark.filterwarnings("ignore:overflow encountered:RuntimeWarning")

FEW = settings(max_examples=150, deadline=None,
               suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


# --------------------------------------------------------------------------- helpers
def _mp(v) -> mpmath.mpf:
    """Exact float, or a Fraction to PREC bits, as an mpf (call inside workprec)."""
    if isinstance(v, Fraction):
        return mpmath.mpf(v.numerator) / v.denominator
    return mpmath.mpf(v)


def _bound_ok(lo: float, hi: float, ref) -> bool:
    """lo <= ref <= hi, compared exactly (Fraction/int) or at PREC bits (mpf)."""
    if isinstance(ref, mpmath.mpf):
        with mpmath.workprec(PREC):
            return mpmath.mpf(lo) <= ref <= mpmath.mpf(hi)
    ref = Fraction(ref)
    lo_ok = lo == -INF or (lo != INF and Fraction(lo) <= ref)
    hi_ok = hi == INF or (hi != -INF and ref <= Fraction(hi))
    return lo_ok and hi_ok


def assert_sane(r: Interval):
    assert isinstance(r, Interval)
    assert not np.isnan(r.lo).any() and not np.isnan(r.hi).any(), r
    assert np.all(r.lo <= r.hi), r


def assert_encloses(r: Interval, ref, what="", idx=()):
    assert_sane(r)
    lo, hi = float(r.lo[idx]), float(r.hi[idx])
    assert _bound_ok(lo, hi, ref), f"{what}: exact {ref} (~{float(ref):.17g}) not in [{lo!r}, {hi!r}]"


def I(lo, hi=None) -> Interval:  # noqa: E743 - a 0-d interval
    return Interval(np.float64(lo), np.float64(lo if hi is None else hi))


# ------------------------------------------------------------------------- strategies
FINITE = st.floats(min_value=-1e6, max_value=1e6, allow_nan=False, allow_infinity=False)
SPECIAL = st.sampled_from([
    0.0, -0.0, 1.0, -1.0, 0.1, -0.1, 1 / 3, -2 / 3, 0.5, 3.0, 7.0, 1e6, -1e6, 1e-300, -1e-300,
    5e-324, -5e-324, 2.0**-1022, 2.0**-30, 1 + 2.0**-52, 1 - 2.0**-53, 123456.789, 2.0**19 + 0.5,
])
REALS = st.one_of(FINITE, SPECIAL, st.integers(-1000, 1000).map(float))


def _ulps_up(x: float, k: int) -> float:
    for _ in range(k):
        x = float(np.nextafter(x, INF))
    return x


@st.composite
def boxes(draw, reals=REALS):
    """(lo, hi): degenerate, a few ulps wide, small, or arbitrary."""
    a = draw(reals)
    kind = draw(st.sampled_from(["point", "ulps", "small", "any"]))
    if kind == "point":
        b = a
    elif kind == "ulps":
        b = _ulps_up(a, draw(st.integers(1, 6)))
    elif kind == "small":
        b = a + draw(st.floats(0.0, 1.0))
    else:
        b = draw(reals)
    return min(a, b), max(a, b)


@st.composite
def box_points(draw, reals=REALS):
    """(lo, hi, points): the endpoints and an exact rational point inside."""
    lo, hi = draw(boxes(reals))
    t = draw(st.fractions(min_value=0, max_value=1, max_denominator=10**9))
    pts = [Fraction(lo), Fraction(hi), Fraction(lo) + (Fraction(hi) - Fraction(lo)) * t]
    return lo, hi, pts


# --------------------------------------------------------------------- + - * / and neg
def _frac_div(a, b):
    return None if b == 0 else a / b


BIN_OPS = [("+", operator.add, operator.add), ("-", operator.sub, operator.sub),
           ("*", operator.mul, operator.mul), ("/", operator.truediv, _frac_div)]


@SETTINGS
@given(box_points(), box_points())
@example((0.1, 0.1, [Fraction(0.1)] * 3), (0.2, 0.2, [Fraction(0.2)] * 3))
@example((1 / 3, 1 / 3, [Fraction(1 / 3)] * 3), (3.0, 3.0, [Fraction(3)] * 3))
@example((-1.0, 2.0, [Fraction(-1), Fraction(2), Fraction(0)]), (0.0, 0.0, [Fraction(0)] * 3))
@example((1e-300, 1e-300, [Fraction(1e-300)] * 3), (1e-300, 1e-300, [Fraction(1e-300)] * 3))
@example((5e-324, 1.0, [Fraction(5e-324), Fraction(1), Fraction(1, 2)]),
         (-1e6, -5e-324, [Fraction(-1e6), Fraction(-5e-324), Fraction(-1)]))
def test_binary_interval_interval(bx, by):
    xlo, xhi, xs = bx
    ylo, yhi, ys = by
    X, Y = I(xlo, xhi), I(ylo, yhi)
    for name, op, fop in BIN_OPS:
        r = op(X, Y)
        assert_sane(r)
        for p in xs:
            for q in ys:
                ref = fop(p, q)
                if ref is not None:
                    assert_encloses(r, ref, f"[{xlo!r},{xhi!r}] {name} [{ylo!r},{yhi!r}] at {p}, {q}")
    if ylo <= 0.0 <= yhi:  # denominator holding 0: the whole line
        r = X / Y
        assert r.lo == -INF and r.hi == INF


@SETTINGS
@given(box_points())
@example((0.1, 0.1, [Fraction(0.1)] * 3))
@example((-0.0, 0.0, [Fraction(0)] * 3))
def test_negation_and_pos(bx):
    lo, hi, xs = bx
    X = I(lo, hi)
    for p in xs:
        assert_encloses(-X, -p, "-X")
        assert_encloses(+X, p, "+X")
    assert (-X).lo == -hi and (-X).hi == -lo  # exact


_BIG_INTS = st.sampled_from([2**53, -(2**53), 2**53 + 1, -(2**53) - 1, 2**60 + 1, 3**40, 10**17 + 1])
SCALARS = st.one_of(
    REALS,
    st.integers(-(2**53), 2**53),
    st.integers(-1000, 1000),
    _BIG_INTS,
    REALS.map(np.float64),
    st.integers(-(2**53), 2**53).map(np.int64),
)


def _apply(op, X, s, side):
    return op(X, s) if side == "right" else op(s, X)


def _frac_op(fop, p, c, side):
    return fop(p, c) if side == "right" else fop(c, p)


@SETTINGS
@given(box_points(), SCALARS, st.sampled_from(["scalar", "array0d", "array1"]))
@example((1.0000001, 1.0000001, [Fraction(1.0000001)] * 3), 2**53 + 1, "scalar")
@example((0.1, 0.1, [Fraction(0.1)] * 3), 3, "scalar")
@example((1.0, 1.0, [Fraction(1)] * 3), 0.1, "scalar")
@example((-2.0, 3.0, [Fraction(-2), Fraction(3), Fraction(0)]), 0, "scalar")
@example((-2.0, 3.0, [Fraction(-2), Fraction(3), Fraction(0)]), 0.0, "array1")
@example((1.0, 1.0, [Fraction(1)] * 3), 1e-300, "scalar")
def test_binary_with_scalar_and_array_operands(bx, s, form):
    """Interval op c and c op Interval for floats, ints, numpy scalars and numpy arrays.

    An int that is not exactly a float may be rejected (ValueError) but must never
    be silently rounded into a non-enclosure.
    """
    lo, hi, xs = bx
    c = Fraction(int(s)) if isinstance(s, (int, np.integer)) else Fraction(float(s))
    if form == "scalar":
        X, operand, idx = I(lo, hi), s, ()
    elif form == "array0d":
        X, operand, idx = I(lo, hi), np.asarray(s), ()
        if isinstance(s, (int, np.integer)) and abs(int(s)) > 2**53:
            return  # numpy float conversion of a huge int array: not a supported input
    else:
        X, operand, idx = Interval(np.array([lo]), np.array([hi])), np.array([s]), (0,)
        if isinstance(s, (int, np.integer)) and abs(int(s)) > 2**53:
            return
    for name, op, fop in BIN_OPS:
        for side in ("right", "left"):
            try:
                r = _apply(op, X, operand, side)
            except ValueError:
                assert isinstance(s, (int, np.integer)) and Fraction(float(s)) != c, \
                    f"{name} rejected exactly representable {s!r}"
                continue
            assert isinstance(r, Interval), type(r)
            assert_sane(r)
            assert r.shape == X.shape
            for p in xs:
                ref = _frac_op(fop, p, c, side)
                if ref is None:  # division by an exact 0 scalar / point
                    continue
                assert_encloses(r, ref, f"{side} {name}: X=[{lo!r},{hi!r}], c={s!r} at {p}", idx)
            if name == "/" and side == "right" and c == 0:
                assert r.lo[idx] == -INF and r.hi[idx] == INF
            if name == "/" and side == "left" and lo <= 0.0 <= hi:
                assert r.lo[idx] == -INF and r.hi[idx] == INF


# --------------------------------------------------------------- sqr, power, abs, ...
@SETTINGS
@given(box_points(), st.integers(-3, 7))
@example((0.1, 0.1, [Fraction(0.1)] * 3), 3)
@example((1 / 3, 1 / 3, [Fraction(1 / 3)] * 3), -3)
@example((-0.1, 0.1, [Fraction(-0.1), Fraction(0.1), Fraction(0)]), 7)
@example((-1e6, -1e6, [Fraction(-1e6)] * 3), 7)
@example((1e-300, 1e-300, [Fraction(1e-300)] * 3), 7)
@example((1e-300, 1e-300, [Fraction(1e-300)] * 3), -2)
@example((1e-160, 1e-160, [Fraction(1e-160)] * 3), 2)
@example((-2.0, -2.0, [Fraction(-2)] * 3), 0)
def test_sqr_and_power(bx, n):
    lo, hi, xs = bx
    X = I(lo, hi)
    r = ia.power(X, n)
    r2 = X**n
    np.testing.assert_array_equal(r.lo, r2.lo)
    np.testing.assert_array_equal(r.hi, r2.hi)
    s = ia.sqr(X)
    for p in xs:
        if n >= 0 or p != 0:
            assert_encloses(r, p**n, f"power([{lo!r},{hi!r}], {n}) at {p}")
        assert_encloses(s, p * p, f"sqr([{lo!r},{hi!r}]) at {p}")
    assert s.lo >= 0.0
    if n >= 0 and n % 2 == 0:
        assert r.lo >= 0.0
    if n < 0 and lo <= 0.0 <= hi:
        assert r.lo == -INF and r.hi == INF
    if n == 0:
        assert r.lo == 1.0 and r.hi == 1.0


def test_power_rejects_non_integer_exponent():
    with pytest.raises(ValueError):
        ia.power(I(2.0), 0.5)
    np.testing.assert_array_equal(ia.power(I(3.0), 2.0).lo, ia.power(I(3.0), 2).lo)


@SETTINGS
@given(box_points(), box_points())
@example((-1.0, 2.0, [Fraction(-1), Fraction(2), Fraction(0)]), (0.5, 0.5, [Fraction(1, 2)] * 3))
def test_absolute_minimum_maximum_hull(bx, by):
    xlo, xhi, xs = bx
    ylo, yhi, ys = by
    X, Y = I(xlo, xhi), I(ylo, yhi)
    a = ia.absolute(X)
    mn, mx, hl = ia.minimum(X, Y), ia.maximum(X, Y), ia.hull(X, Y)
    for p in xs:
        assert_encloses(a, abs(p), "abs")
        assert_encloses(hl, p, "hull")
        for q in ys:
            assert_encloses(mn, min(p, q), "minimum")
            assert_encloses(mx, max(p, q), "maximum")
            assert_encloses(hl, q, "hull")
    # also with a plain number on either side
    for q in ys[:2]:
        qf = float(q)
        for fn, ref in ((ia.minimum, min), (ia.maximum, max)):
            for r in (fn(X, qf), fn(qf, X)):
                for p in xs:
                    assert_encloses(r, ref(p, q), f"{fn.__name__} with scalar")
    assert a.lo >= 0.0


@SETTINGS
@given(box_points(), SCALARS)
@example((0.0, 0.0, [Fraction(0)] * 3), 2**53 + 1)
def test_minimum_maximum_hull_with_int_scalars(bx, s):
    """Ints mixed into min/max/hull are exact, or rejected (never silently rounded)."""
    lo, hi, xs = bx
    c = Fraction(int(s)) if isinstance(s, (int, np.integer)) else Fraction(float(s))
    X = I(lo, hi)
    for fn in (ia.minimum, ia.maximum, ia.hull):
        try:
            r = fn(X, s)
        except ValueError:
            assert Fraction(float(s)) != c
            continue
        for p in xs:
            ref = {"minimum": min, "maximum": max}.get(fn.__name__)
            if ref is None:
                assert_encloses(r, p, "hull")
                assert_encloses(r, c, "hull with scalar")
            else:
                assert_encloses(r, ref(p, c), fn.__name__)


# ----------------------------------------------------------------- sqrt, isqrt_pos
@SETTINGS
@given(box_points())
@example((2.0, 2.0, [Fraction(2)] * 3))
@example((0.1, 0.1, [Fraction(0.1)] * 3))
@example((-3.0, 4.0, [Fraction(-3), Fraction(4), Fraction(0)]))
@example((5e-324, 5e-324, [Fraction(5e-324)] * 3))
@example((0.0, 0.0, [Fraction(0)] * 3))
def test_sqrt_and_isqrt_pos(bx):
    lo, hi, xs = bx
    if hi < 0.0:  # all-negative argument: caller error; make the box reach the domain
        lo, hi = hi, -lo
        xs = [-p for p in xs]
    X = I(lo, hi)
    r = ia.sqrt(X)
    ri = ia.isqrt_pos(X)
    assert_sane(r)
    assert_sane(ri)
    assert r.lo >= 0.0
    with mpmath.workprec(PREC):
        for p in xs:
            if p < 0:
                continue  # sqrt works on x ∩ [0, inf)
            sp_ = mpmath.sqrt(_mp(p))
            assert_encloses(r, sp_, f"sqrt([{lo!r},{hi!r}]) at {p}")
            if p > 0:
                assert_encloses(ri, 1 / sp_, f"isqrt_pos([{lo!r},{hi!r}]) at {p}")
    if lo > 0:
        assert ri.lo >= 0.0 or ri.lo == -INF
    if lo <= 0.0:
        assert ri.hi == INF


# --------------------------------------------------------------------- sin and cos
def _crit_points(lo: float, hi: float):
    """All integers m with m*pi/2 in [lo, hi] (box widths here are small), with mpf m*pi/2."""
    with mpmath.workprec(PREC):
        hp = mpmath.pi / 2
        m0 = int(mpmath.ceil(mpmath.mpf(lo) / hp))
        m1 = int(mpmath.floor(mpmath.mpf(hi) / hp))
        return [m for m in range(m0, m1 + 1)]


_SIN_AT = (0, 1, 0, -1)  # sin(m*pi/2)
_COS_AT = (1, 0, -1, 0)


@st.composite
def trig_boxes(draw):
    """Boxes around k*pi/2 (a few ulps off), small random boxes, wide boxes, big arguments."""
    kind = draw(st.sampled_from(["crit", "crit", "small", "wide", "big", "any"]))
    if kind == "crit":
        # ends at offsets (a few ulps, or 10^-12 .. 3) from the float nearest k*pi/2,
        # half the time on both sides of it: the critical point is then strictly
        # inside, with ends far enough from it that libm values at the ends are
        # visibly below the extremum (this is what tests the extremum detection)
        k = draw(st.one_of(st.integers(-8, 8), st.integers(-636_000, 636_000)))
        with mpmath.workprec(PREC):
            c = float(k * mpmath.pi / 2)

        def offset():
            if draw(st.integers(0, 3)) == 0:
                return ("ulps", draw(st.integers(0, 4)))
            return ("abs", 10.0 ** draw(st.floats(-10.0, 0.5)))

        def place(off, sign):
            kind_, v = off
            if kind_ == "ulps":
                return _ulps_up(c, v) if sign > 0 else -_ulps_up(-c, v)
            return c + sign * v

        if draw(st.booleans()):
            lo, hi = place(offset(), -1), place(offset(), +1)
        else:
            a, b = (place(offset(), draw(st.sampled_from([-1, 1]))) for _ in range(2))
            lo, hi = min(a, b), max(a, b)
    elif kind == "small":
        lo = draw(st.floats(-20.0, 20.0))
        hi = lo + draw(st.floats(0.0, 7.0))
    elif kind == "wide":
        lo = draw(st.floats(-1e6, 1e6))
        hi = lo + draw(st.floats(6.3, 1e3))
    elif kind == "big":
        lo = draw(st.floats(-1e6, 1e6))
        if abs(lo) < 1e3:
            lo = math.copysign(1e6, lo) - lo
        hi = lo + draw(st.sampled_from([0.0, 1e-10, 1e-6, 1e-3, 0.1, 1.0, 3.0]))
    else:
        lo, hi = draw(boxes())
    t = draw(st.fractions(min_value=0, max_value=1, max_denominator=10**9))
    return lo, hi, t


@SETTINGS
@given(trig_boxes())
@example((1.5707963267948966, 1.5707963267948966, Fraction(0)))   # float(pi/2) < pi/2
@example((1.5707963267948966, 1.5707963267948968, Fraction(1, 2)))  # brackets pi/2
@example((3.141592653589793, 3.141592653589793, Fraction(0)))
@example((3.141592653589793, 3.1415926535897936, Fraction(1, 2)))  # brackets pi
@example((-3.1415926535897936, -3.141592653589793, Fraction(1, 2)))
@example((0.0, 0.0, Fraction(0)))
@example((-0.0, 5e-324, Fraction(1, 2)))
@example((6.283185307179586, 6.283185307179587, Fraction(1, 2)))  # brackets 2 pi
@example((0.0, 6.283185307179586, Fraction(1, 3)))  # just below 2 pi wide
@example((999999.0, 999999.0, Fraction(0)))
@example((1e6, 1e6, Fraction(0)))
@example((-1e6, -999990.0, Fraction(1, 7)))
@example((355.0, 355.0, Fraction(0)))  # 355 ~ 113 pi: cos(355) ~ -1, sin(355) ~ -3e-5
@example((103993.0, 103993.0, Fraction(0)))  # 103993 ~ 33102 pi
@example((99999999.0, 99999999.0, Fraction(0)))
@example((1e8, 1e8, Fraction(0)))
@example((-1e300, 1e300, Fraction(1, 2)))
def test_sin_cos(box):
    lo, hi, t = box
    X = I(lo, hi)
    s, c = ia.sin(X), ia.cos(X)
    assert_sane(s)
    assert_sane(c)
    for r in (s, c):
        assert -1.0 <= r.lo and r.hi <= 1.0
    pts = [Fraction(lo), Fraction(hi), Fraction(lo) + (Fraction(hi) - Fraction(lo)) * t]
    with mpmath.workprec(PREC):
        for p in pts:
            x = _mp(p)
            assert_encloses(s, mpmath.sin(x), f"sin([{lo!r},{hi!r}]) at {p}")
            assert_encloses(c, mpmath.cos(x), f"cos([{lo!r},{hi!r}]) at {p}")
    if hi - lo < 20.0:
        for m in _crit_points(lo, hi):  # exact extrema and zeros at m*pi/2 inside the box
            assert_encloses(s, _SIN_AT[m % 4], f"sin([{lo!r},{hi!r}]) at {m}*pi/2")
            assert_encloses(c, _COS_AT[m % 4], f"cos([{lo!r},{hi!r}]) at {m}*pi/2")
    else:
        assert s.lo == -1.0 and s.hi == 1.0 and c.lo == -1.0 and c.hi == 1.0
    if lo == hi and abs(lo) <= 1e6:  # a point: tight (only ~ulps, or the 1e-12 crit slack)
        assert s.hi - s.lo <= 1e-11 and c.hi - c.lo <= 1e-11, (s, c)


def test_trig_extrema_grid():
    """Boxes [c - d1, c + d2] around the float c nearest m*pi/2, for many m up to |x| ~ 1e6
    and offsets from 1 ulp to 0.3: the exact value at the real m*pi/2 (0 or ±1) is in
    the result (one vectorized batch). Misplacing an extremum by 1e-6 fails this."""
    rng = np.random.default_rng(20240607)
    ms = np.concatenate([np.arange(-12, 13), rng.integers(-636_000, 636_000, 40),
                         [636_000, -636_000, 63_661, 2**19, 314_159]])
    offs = [0.0, 6e-8, 4e-7, 2e-6, 1e-3, 0.3]
    los, his, mm = [], [], []
    with mpmath.workprec(PREC):
        for m in ms:
            c = float(int(m) * mpmath.pi / 2)
            for d1 in offs:
                for d2 in offs:
                    lo = float(np.nextafter(c - d1, -INF)) if d1 == 0.0 else c - d1
                    hi = float(np.nextafter(c + d2, INF)) if d2 == 0.0 else c + d2
                    los.append(lo), his.append(hi), mm.append(int(m))
    X = Interval(np.array(los), np.array(his))
    s, c = ia.sin(X), ia.cos(X)
    assert_sane(s)
    assert_sane(c)
    with mpmath.workprec(PREC):
        for k, (lo, hi, m) in enumerate(zip(los, his, mm)):
            assert m in _crit_points(lo, hi)
            assert_encloses(s, _SIN_AT[m % 4], f"sin([{lo!r},{hi!r}]) at {m}*pi/2", (k,))
            assert_encloses(c, _COS_AT[m % 4], f"cos([{lo!r},{hi!r}]) at {m}*pi/2", (k,))


@pytest.mark.parametrize("fn, extreme", [(ia.sin, "sin"), (ia.cos, "cos")])
def test_trig_unbounded_and_wide(fn, extreme):
    for lo, hi in ((-INF, INF), (0.0, INF), (-INF, 0.0), (0.0, 2 * math.pi), (-1e9, -1e9),
                   (1e20, 1e20), (0.0, 7.0)):
        r = fn(I(lo, hi))
        assert_sane(r)
        assert r.lo == -1.0 and r.hi == 1.0, (extreme, lo, hi, r)


# ---------------------------------------------------------------- unbounded operands
WHOLE = I(-INF, INF)


# _mul computes 0 * inf = nan on purpose and then replaces it (see its comment);
# numpy's warning about it is not a failure of the enclosure.
@pytest.mark.filterwarnings("ignore:invalid value encountered in multiply:RuntimeWarning")
@SETTINGS
@given(box_points(), st.sampled_from([(-INF, INF), (0.0, INF), (-INF, 0.0), (1.0, INF),
                                      (-INF, -2.0), (-INF, 0.5)]))
@example((0.0, 0.0, [Fraction(0)] * 3), (-INF, INF))
@example((0.0, 0.0, [Fraction(0)] * 3), (1.0, INF))
@example((-1.0, 0.0, [Fraction(-1), Fraction(0), Fraction(-1, 2)]), (0.0, INF))
def test_unbounded_operands(bx, ub):
    """Whole/half lines (e.g. from a division by an interval holding 0) stay NaN-free."""
    lo, hi, xs = bx
    X, U = I(lo, hi), I(*ub)
    ups = [Fraction(-7), Fraction(0), Fraction(1), Fraction(10**9), Fraction(-10**9), Fraction(3, 7)]
    ups = [u for u in ups if (ub[0] == -INF or u >= Fraction(ub[0])) and (ub[1] == INF or u <= Fraction(ub[1]))]
    for name, op, fop in BIN_OPS:
        for A, B, a_pts, b_pts in ((X, U, xs, ups), (U, X, ups, xs)):
            r = op(A, B)
            for p in a_pts:
                for q in b_pts:
                    ref = fop(p, q)
                    if ref is not None:
                        assert_encloses(r, ref, f"{name} with unbounded {ub}")
    for f, ref in ((ia.sqr, lambda u: u * u), (ia.absolute, abs), (lambda v: -v, operator.neg),
                   (lambda v: ia.power(v, 3), lambda u: u**3), (lambda v: ia.power(v, 4), lambda u: u**4)):
        r = f(U)
        for u in ups:
            assert_encloses(r, ref(u), f"unary on {ub}")
    if ub[1] >= 0:
        r = ia.sqrt(U)
        with mpmath.workprec(PREC):
            for u in ups:
                if u >= 0:
                    assert_encloses(r, mpmath.sqrt(_mp(u)), f"sqrt on {ub}")
        assert (r.hi == INF) == (ub[1] == INF)


# ------------------------------------------------------------------ vectorization
UNARY = {
    "neg": lambda x: -x, "sqr": ia.sqr, "abs": ia.absolute, "sin": ia.sin, "cos": ia.cos,
    "sqrt": ia.sqrt, "isqrt_pos": ia.isqrt_pos,
    **{f"pow{n}": (lambda n: lambda x: ia.power(x, n))(n) for n in range(-3, 8)},
}
BINARY = {
    "add": operator.add, "sub": operator.sub, "mul": operator.mul, "div": operator.truediv,
    "min": ia.minimum, "max": ia.maximum, "hull": ia.hull,
    "radd_c": lambda x, y: 0.1 + x, "rsub_c": lambda x, y: 3 - x, "rmul_c": lambda x, y: -1.5 * x,
    "rdiv_c": lambda x, y: 2.0 / x, "div_c": lambda x, y: x / 3.0, "mul_arr": lambda x, y: x * y.lo,
}


@st.composite
def batches(draw, n_max=12):
    n = draw(st.integers(1, n_max))
    kinds = st.one_of(boxes(), trig_boxes().map(lambda b: (b[0], b[1])))
    a = [draw(kinds) for _ in range(n)]
    b = [draw(boxes()) for _ in range(n)]
    return a, b


@FEW
@given(batches())
def test_batch_equals_single_evaluations(ab):
    a, b = ab
    A = Interval(np.array([v[0] for v in a]), np.array([v[1] for v in a]))
    B = Interval(np.array([v[0] for v in b]), np.array([v[1] for v in b]))
    for name, f in UNARY.items():
        batch = f(A)
        assert_sane(batch)
        assert batch.shape == A.shape
        for k in range(len(a)):
            single = f(I(*a[k]))
            assert batch.lo[k] == single.lo and batch.hi[k] == single.hi, (name, a[k])
    for name, f in BINARY.items():
        batch = f(A, B)
        assert_sane(batch)
        assert batch.shape == A.shape
        for k in range(len(a)):
            single = f(I(*a[k]), I(*b[k]))
            assert batch.lo[k] == single.lo and batch.hi[k] == single.hi, (name, a[k], b[k])


@FEW
@given(batches(6), st.integers(0, 3))
def test_batch_enclosure_2d_broadcast(ab, n):
    """A 2-D batch against a broadcast row: every element encloses its own exact result."""
    a, b = ab
    lo = np.array([v[0] for v in a])
    hi = np.array([v[1] for v in a])
    A = Interval(np.tile(lo, (2, 1)), np.tile(hi, (2, 1)))
    B = Interval(np.array([v[0] for v in b]), np.array([v[1] for v in b]))
    r = A * B + ia.power(A, n) - B
    assert r.shape == (2, len(a))
    for k in range(len(a)):
        for j in range(2):
            p, q = Fraction(a[k][1]), Fraction(b[k][0])
            assert_encloses(r, p * q + p**n - q, "2-D broadcast", (j, k))


def test_pi_constant_encloses_pi():
    with mpmath.workprec(PREC):
        assert_encloses(ia.PI, +mpmath.pi, "PI")
        assert_encloses(ia.PI * 2, 2 * mpmath.pi, "2 PI")


# --------------------------------------------------------------------------- fused kernels
def _unfused_mul(a: Interval, b: Interval):
    """The product's bounds by the numpy formula the fused kernels replace (four products, NaN-skipping
    min/max, an all-NaN bound read as 0, then one ulp outward)."""
    from followset.interval.rounding import down, up
    with np.errstate(invalid="ignore", over="ignore"):
        p = (a.lo * b.lo, a.lo * b.hi, a.hi * b.lo, a.hi * b.hi)
    lo = np.fmin(np.fmin(p[0], p[1]), np.fmin(p[2], p[3]))
    hi = np.fmax(np.fmax(p[0], p[1]), np.fmax(p[2], p[3]))
    return down(np.where(np.isnan(lo), 0.0, lo)), up(np.where(np.isnan(hi), 0.0, hi))


def _unfused_sqr(x: Interval):
    """x² by the numpy formula the fused kernels replace (mig², mag², one ulp outward, the lower bound >= 0)."""
    from followset.interval.rounding import down, up
    with np.errstate(over="ignore"):
        m = np.minimum(np.abs(x.lo), np.abs(x.hi))
        mig = np.where((x.lo <= 0) & (x.hi >= 0), 0.0, m)
        mag = np.maximum(np.abs(x.lo), np.abs(x.hi))
        return np.where(mig == 0.0, 0.0, np.maximum(down(mig * mig), 0.0)), up(mag * mag)


EDGE = st.sampled_from([0.0, -0.0, INF, -INF, 5e-324, -5e-324, 1.7976931348623157e308, -1.7976931348623157e308,
                        1.0, -1.0, 1e-300, 3.0])
ANY_FLOAT = st.one_of(EDGE, st.floats(allow_nan=False))


@st.composite
def float_intervals(draw, n):
    """n intervals [lo, hi] of any finite or infinite floats (lo <= hi), edge values often."""
    pairs = [sorted((draw(ANY_FLOAT), draw(ANY_FLOAT))) for _ in range(n)]
    return Interval(np.array([p[0] for p in pairs]), np.array([p[1] for p in pairs]))


@SETTINGS
@given(st.integers(1, 100).flatmap(lambda n: st.tuples(float_intervals(n), float_intervals(n))))
@example((Interval(np.array([0.0]), np.array([0.0])), Interval(np.array([-INF]), np.array([INF]))))
@example((Interval(np.array([-0.0] * 70), np.array([1.0] * 70)), Interval(np.array([1.0] * 70), np.array([INF] * 70))))
def test_fused_kernels_match_the_numpy_formulas(ab):
    """The fused product, sum, difference and square (numba ufuncs) give the unfused numpy formulas' bounds bit for
    bit, on small arrays (np.nextafter path) and large ones (the bit-step path), with zeros, infinities and
    subnormals; and they broadcast like numpy."""
    a, b = ab
    pairs = [(a, b), (Interval(np.tile(a.lo, 80), np.tile(a.hi, 80)), Interval(np.tile(b.lo, 80), np.tile(b.hi, 80)))]
    for x, y in pairs:
        got, ref = x * y, _unfused_mul(x, y)
        assert np.array_equal(got.lo, ref[0]) and np.array_equal(got.hi, ref[1])
        from followset.interval.rounding import down, up
        with np.errstate(invalid="ignore", over="ignore"):
            s, d = x + y, x - y
            s_ref = (down(x.lo + y.lo), up(x.hi + y.hi))
            d_ref = (down(x.lo - y.hi), up(x.hi - y.lo))
        assert np.array_equal(s.lo, s_ref[0], equal_nan=True) and np.array_equal(s.hi, s_ref[1], equal_nan=True)
        assert np.array_equal(d.lo, d_ref[0], equal_nan=True) and np.array_equal(d.hi, d_ref[1], equal_nan=True)
        q, q_ref = ia.sqr(x), _unfused_sqr(x)
        assert np.array_equal(q.lo, q_ref[0]) and np.array_equal(q.hi, q_ref[1])
    col = Interval(a.lo[:, None], a.hi[:, None])          # (n, 1) x (n,) -> (n, n), as numpy broadcasts
    got, ref = col * b, _unfused_mul(col, b)
    assert got.shape == (len(a), len(b)) and np.array_equal(got.lo, ref[0]) and np.array_equal(got.hi, ref[1])
