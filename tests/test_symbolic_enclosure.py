"""Enclosure tests of the symbolic compiler and of the heading enclosures.

* :func:`followset.symbolic.compile_interval` of random sympy expressions (Rational
  coefficients, Floats parsed from text, sin/cos/sqrt/exp/Abs compositions,
  divisions) and of the Van der Pol field's derived expressions encloses the exact
  value (sympy ``evalf(50, subs=...)`` at the exact rational point, or exact
  rational arithmetic for polynomials) at random points of random boxes.
* :func:`followset.symbolic.compile_float` agrees with ``sympy.lambdify`` (numpy).
* :func:`followset.enclosure.unit_vector_range` and
  :func:`followset.enclosure.cos_sin_of_atan` enclose the exact functions (mpmath,
  200 bits) and are tight: on small boxes their width exceeds the exact range
  width by a few ulps only.
"""

from __future__ import annotations

import functools
import math
from fractions import Fraction

import mpmath
import numpy as np
import pytest
import sympy as sp
from hypothesis import HealthCheck, assume, example, given, settings
from hypothesis import strategies as st

from followset.enclosure import cos_sin_of_atan, unit_vector_range
from followset.fields import VanDerPol
from followset.interval import Interval
from followset.symbolic import compile_float, compile_interval

INF = math.inf
PREC = 200

#: Division by an interval holding 0 gives the whole line, and 0 * inf is then
#: computed (and repaired) inside the engine; overflow to inf is allowed. numpy's
#: warnings about these are not enclosure failures.
pytestmark = [pytest.mark.filterwarnings("ignore:overflow encountered:RuntimeWarning"),
              pytest.mark.filterwarnings("ignore:invalid value encountered in multiply:RuntimeWarning")]

SETTINGS = settings(max_examples=250, deadline=None,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                           HealthCheck.filter_too_much])
FEW = settings(max_examples=100, deadline=None,
               suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


# --------------------------------------------------------------------------- helpers
def _exact_ok(lo: float, hi: float, ref) -> bool:
    """lo <= ref <= hi with ref a Fraction/sympy Rational (exact) or Float/mpf (PREC bits)."""
    if isinstance(ref, (sp.Rational, Fraction, int)):
        ref = Fraction(int(ref.p), int(ref.q)) if isinstance(ref, sp.Rational) else Fraction(ref)
        lo_ok = lo == -INF or (lo != INF and Fraction(lo) <= ref)
        hi_ok = hi == INF or (hi != -INF and ref <= Fraction(hi))
        return lo_ok and hi_ok
    with mpmath.workprec(PREC):
        r = mpmath.mpf(ref)
        return mpmath.mpf(lo) <= r <= mpmath.mpf(hi)


def assert_encloses(r: Interval, ref, what, idx=()):
    lo, hi = float(r.lo[idx]), float(r.hi[idx])
    assert not (math.isnan(lo) or math.isnan(hi)), f"{what}: NaN bound [{lo}, {hi}]"
    assert lo <= hi, f"{what}: empty [{lo}, {hi}]"
    if isinstance(ref, str) and ref == "zero":  # sympy could only say |value| < 2**-500
        assert lo <= _ZERO_EPS and -_ZERO_EPS <= hi, f"{what}: ~0 not in [{lo!r}, {hi!r}]"
        return
    assert _exact_ok(lo, hi, ref), f"{what}: exact {ref} not in [{lo!r}, {hi!r}]"


def _ulps_up(x: float, k: int) -> float:
    for _ in range(k):
        x = float(np.nextafter(x, INF))
    return x


def _rat(p: Fraction) -> sp.Rational:
    return sp.Rational(p.numerator, p.denominator)


@st.composite
def boxes(draw, lo=-10.0, hi=10.0):
    a = draw(st.one_of(st.floats(lo, hi), st.sampled_from([0.0, 1.0, -1.0, 0.1, -0.1, 1 / 3, 0.5]),
                       st.integers(int(lo), int(hi)).map(float)))
    kind = draw(st.sampled_from(["point", "ulps", "small", "any"]))
    if kind == "point":
        b = a
    elif kind == "ulps":
        b = _ulps_up(a, draw(st.integers(1, 4)))
    elif kind == "small":
        b = a + draw(st.floats(0.0, 1.0))
    else:
        b = a + draw(st.floats(0.0, 5.0))
    return a, b


@st.composite
def box_and_points(draw, **kw):
    """(lo, hi, [lo, an exact rational point inside])."""
    lo, hi = draw(boxes(**kw))
    t = draw(st.fractions(0, 1, max_denominator=10**6))
    return lo, hi, [Fraction(lo), Fraction(lo) + (Fraction(hi) - Fraction(lo)) * t]


# ---------------------------------------------------------- random sympy expressions
X, Y = sp.symbols("x y", real=True)
DECIMALS = ["0.1", "0.3", "2.5", "0.01", "1.7", "-0.7", "0.001", "3.14159", "0.5", "-2.2"]
_DEC_FLOATS = {sp.Float(s): sp.Rational(s) for s in DECIMALS}

LEAVES = st.one_of(
    st.sampled_from([X, Y]),
    st.integers(-5, 5).map(sp.Integer),
    st.tuples(st.integers(-7, 7), st.integers(2, 12)).map(lambda t: sp.Rational(*t)),
    st.sampled_from(DECIMALS).map(sp.Float),
)


def _extend(ch):
    pair = st.tuples(ch, ch)
    return st.one_of(
        pair.map(lambda ab: ab[0] + ab[1]),
        pair.map(lambda ab: ab[0] - ab[1]),
        pair.map(lambda ab: ab[0] * ab[1]),
        st.tuples(ch, st.integers(2, 3)).map(lambda t: t[0] ** t[1]),
        ch.map(sp.sin),
        ch.map(sp.cos),
        ch.map(lambda a: sp.sqrt(sp.Rational(1, 3) + a**2)),
        ch.map(lambda a: (1 + a**2) ** sp.Rational(-1, 2)),
        ch.map(lambda a: (2 + a**2) ** sp.Rational(3, 2)),
        ch.map(sp.Abs),
        ch.map(lambda a: sp.exp(sp.sin(a))),
        pair.map(lambda ab: ab[0] / (1 + ab[1] ** 2)),
        pair.map(lambda ab: ab[0] / ab[1]),  # the denominator may hold 0: whole line
    )


EXPRS = st.recursive(LEAVES, _extend, max_leaves=7).filter(
    lambda e: not e.has(sp.zoo, sp.nan, sp.oo, -sp.oo, sp.I) and not e.atoms(sp.AccumBounds))


#: sympy's evalf reports a result it cannot tell from 0 as a 1-bit Float of tiny
#: magnitude (e.g. ``0.e-159``); such a value means "0 up to ~2**-500"
_ZERO_EPS = 2.0**-400


def _sympy_value(expr, px: Fraction, py: Fraction):
    """Exact (Rational) or 50-digit value of expr at the rational point, None if undefined,
    or the string "zero" for sympy's 'indistinguishable from 0' result."""
    try:
        v = sp.N(expr, 50, subs={X: _rat(px), Y: _rat(py)})
    except (TypeError, ValueError, ZeroDivisionError):  # sympy chokes on e.g. cos(1/0)
        return None
    if v.has(sp.zoo, sp.nan, sp.oo, -sp.oo) or not v.is_real:
        return None
    if isinstance(v, sp.Float) and v._mpf_[3] < 64 and abs(v) < _ZERO_EPS:
        return "zero"
    return v


def _decimal_reading(expr):
    """expr with every Float leaf read as the decimal it was typed as (0.1 -> 1/10), or
    None when sympy has folded Floats into new ones (their decimal is then unknown)."""
    floats = expr.atoms(sp.Float)
    if not floats or any(f not in _DEC_FLOATS for f in floats):
        return None
    return expr.xreplace({f: _DEC_FLOATS[f] for f in floats})


@functools.lru_cache(maxsize=4096)
def _compile(expr):
    try:
        return compile_interval([expr], [X, Y]), compile_float([expr], [X, Y])
    except ValueError as exc:
        if "too large" in str(exc):  # documented: constants beyond 2**53 are rejected
            return None
        raise


def _compiled(expr):
    fns = _compile(expr)
    assume(fns is not None)
    return fns


@SETTINGS
@given(EXPRS, box_and_points(), box_and_points())
@example(sp.Rational(1, 3) * X, (3.0, 3.0, [Fraction(3)] * 2), (0.0, 0.0, [Fraction(0)] * 2))
@example(X + sp.Float("0.1"), (-0.1, -0.1, [Fraction(-0.1)] * 2), (0.0, 0.0, [Fraction(0)] * 2))
@example(sp.Float("0.1") + 0 * X, (0.0, 0.0, [Fraction(0)] * 2), (0.0, 0.0, [Fraction(0)] * 2))
@example(sp.Float("0.3") * X - Y, (1.0, 1.0, [Fraction(1)] * 2), (0.3, 0.3, [Fraction(0.3)] * 2))
@example(sp.sin(X) - sp.Float("0.5"), (0.5235987755982989, 0.5235987755982989,
                                         [Fraction(0.5235987755982989)] * 2), (0.0, 0.0, [Fraction(0)] * 2))
@example(sp.sqrt(X**2 + Y**2), (3.0, 3.0, [Fraction(3)] * 2), (4.0, 4.0, [Fraction(4)] * 2))
@example(X / Y, (1.0, 2.0, [Fraction(1), Fraction(3, 2)]), (-1.0, 1.0, [Fraction(-1), Fraction(0)]))
@example(sp.cos(X * Y) ** 3 + sp.Rational(-1, 7), (1.5707963267948966, 1.5707963267948966,
                                                    [Fraction(1.5707963267948966)] * 2),
         (1.0, 1.0, [Fraction(1)] * 2))
def test_compile_interval_encloses_sympy_value(expr, bx, by):
    f_iv, _ = _compiled(expr)  # the generator only builds supported nodes
    xlo, xhi, xs = bx
    ylo, yhi, ys = by
    (r,) = f_iv(Interval(np.float64(xlo), np.float64(xhi)), Interval(np.float64(ylo), np.float64(yhi)))
    assert isinstance(r, Interval) and r.shape == ()
    dec = _decimal_reading(expr)
    for px, py in zip(xs, ys):
        v = _sympy_value(expr, px, py)
        if v is not None:
            assert_encloses(r, v, f"{expr} on x=[{xlo!r},{xhi!r}], y=[{ylo!r},{yhi!r}] at ({px}, {py})")
        if dec is not None:  # a Float typed as '0.1' may mean 1/10: enclose that too
            vd = _sympy_value(dec, px, py)
            if vd is not None:
                assert_encloses(r, vd, f"decimal reading {dec} of {expr} at ({px}, {py})")


@pytest.mark.parametrize("text", DECIMALS + ["0.2", "1e-5", "123.456", "0.07", "6.02e23"])
def test_decimal_float_constants_are_enclosed(text):
    """A Float parsed from text ('0.1') is enclosed both as sympy's binary value and as
    the decimal the text means, also where the float result alone is exact (x = -c)."""
    c_float = sp.sympify(text)
    c_dec = sp.Rational(text)
    assert isinstance(c_float, sp.Float)
    cf = float(c_float)
    for build in (lambda c: c + 0 * X, lambda c: X + c, lambda c: c - X, lambda c: c * X,
                  lambda c: X * Y + c, lambda c: (X - c) ** 2, lambda c: sp.cos(X - c)):
        e_f, e_d = build(c_float), build(c_dec)
        f_iv, _ = _compile(e_f)
        for x in (-cf, cf, 1.0, 0.0):
            (r,) = f_iv(Interval(np.float64(x)), Interval(np.float64(1.0)))
            for e in (e_f, e_d):
                v = _sympy_value(e, Fraction(x), Fraction(1))
                assert_encloses(r, v, f"{e} at x={x!r}")


@SETTINGS
@given(EXPRS, boxes(), boxes(), st.integers(0, 2**32 - 1))
def test_compile_float_agrees_with_lambdify(expr, bx, by, seed):
    _, f_fl = _compiled(expr)
    g = sp.lambdify([X, Y], expr, modules="numpy")
    rng = np.random.default_rng(seed)
    xs = np.concatenate([[bx[0], bx[1]], rng.uniform(bx[0], bx[1], 6)])
    ys = np.concatenate([[by[0], by[1]], rng.uniform(by[0], by[1], 6)])
    with np.errstate(all="ignore"):
        (a,) = f_fl(xs, ys)
        b = np.broadcast_to(np.asarray(g(xs, ys), dtype=float), xs.shape)
    assert a.shape == xs.shape
    # rigorous enclosure at the same float points: its width bounds the rounding noise
    f_iv, _ = _compiled(expr)
    (r,) = f_iv(Interval(xs), Interval(ys))
    ok = np.isfinite(a) & np.isfinite(b) & np.isfinite(r.lo) & np.isfinite(r.hi)
    w = (r.hi - r.lo)[ok]
    tol = 1e-12 * np.maximum(1.0, np.abs(b[ok])) + 4 * w
    assert np.all(np.abs(a[ok] - b[ok]) <= tol), (expr, xs[ok], a[ok], b[ok])
    # the float value lies in the enclosure widened by its own width
    assert np.all((r.lo[ok] - w - 1e-300 <= a[ok]) & (a[ok] <= r.hi[ok] + w + 1e-300)), (expr, a[ok], r)
    # where the float says finite, the enclosure is not NaN
    assert not np.isnan(r.lo).any() and not np.isnan(r.hi).any()


@FEW
@given(st.lists(st.tuples(boxes(), boxes()), min_size=1, max_size=8), EXPRS)
def test_compile_interval_batch_equals_singles(bxy, expr):
    f_iv, _ = _compiled(expr)
    xl = np.array([b[0][0] for b in bxy]); xh = np.array([b[0][1] for b in bxy])  # noqa: E702
    yl = np.array([b[1][0] for b in bxy]); yh = np.array([b[1][1] for b in bxy])  # noqa: E702
    (r,) = f_iv(Interval(xl, xh), Interval(yl, yh))
    assert r.shape == xl.shape
    for k in range(len(bxy)):
        (s,) = f_iv(Interval(np.float64(xl[k]), np.float64(xh[k])), Interval(np.float64(yl[k]), np.float64(yh[k])))
        assert r.lo[k] == s.lo and r.hi[k] == s.hi, (expr, k)


EXP_EXPRS = [sp.exp(X), sp.exp(-X), sp.exp(X) * Y, sp.exp(-X**2) + Y, sp.exp(X * Y)]


@SETTINGS
@given(st.sampled_from(EXP_EXPRS),
       st.one_of(boxes(lo=-800.0, hi=800.0), boxes(lo=700.0, hi=720.0),
                 st.sampled_from([(-INF, INF), (0.0, INF), (-INF, 0.0), (709.0, 800.0)])),
       boxes(lo=-3.0, hi=3.0), st.fractions(0, 1, max_denominator=1000))
@example(sp.exp(X), (800.0, 800.0), (0.0, 0.0), Fraction(0))
@example(sp.exp(X), (0.0, 710.0), (0.0, 0.0), Fraction(1))
@example(sp.exp(X), (709.782712893384, 709.782712893384), (0.0, 0.0), Fraction(0))
@example(sp.exp(X), (-INF, INF), (0.0, 0.0), Fraction(1, 2))
@example(sp.exp(-X), (-800.0, -800.0), (0.0, 0.0), Fraction(0))
@example(sp.exp(X), (-745.2, -745.2), (0.0, 0.0), Fraction(0))  # exp underflows to 0
def test_exp_encloses_including_overflow(expr, bx, by, t):
    """exp over any box, including ones where exp overflows (x > 709.78) or is unbounded:
    never NaN, lower bound >= 0, and the exact value (mpmath) is inside."""
    f_iv, _ = _compiled(expr)
    (r,) = f_iv(Interval(np.float64(bx[0]), np.float64(bx[1])), Interval(np.float64(by[0]), np.float64(by[1])))
    assert not np.isnan(r.lo) and not np.isnan(r.hi), (expr, bx, r)
    assert r.lo <= r.hi
    if expr == sp.exp(X):
        assert r.lo >= 0.0
    if bx[1] == INF and expr in (sp.exp(X),):
        assert r.hi == INF
    xs = [Fraction(v) for v in bx if math.isfinite(v)]
    if all(math.isfinite(v) for v in bx):
        xs.append(Fraction(bx[0]) + (Fraction(bx[1]) - Fraction(bx[0])) * t)
    f_mp = sp.lambdify([X, Y], expr, modules="mpmath")
    with mpmath.workprec(PREC):
        for px in xs:
            for py in (Fraction(by[0]), Fraction(by[1])):
                v = f_mp(mpmath.mpf(px.numerator) / px.denominator, mpmath.mpf(py.numerator) / py.denominator)
                assert_encloses(r, v, f"{expr} on x=[{bx[0]!r},{bx[1]!r}], y=[{by[0]!r},{by[1]!r}] at ({px}, {py})")


def test_compile_rejects_unsupported():
    with pytest.raises(ValueError, match="tan"):
        compile_interval([sp.tan(X)], [X, Y])
    with pytest.raises(ValueError):
        compile_interval([X ** sp.Rational(1, 3)], [X, Y])


# ------------------------------------------------------------------ Van der Pol field
VDP_NAMES = ["psi", "lie2", "lie3", "jacobian", "hessian", "curvature_terms", "hitch_poly",
             "psi/grad", "lie2/grad", "curvature_terms/grad", "hitch_poly/grad"]
_EXTRA = sp.symbols("ell_sq tan_sq", positive=True)


@functools.lru_cache(maxsize=None)
def _vdp_exact(name):
    """The derived polynomials, evaluated exactly on Fractions (integer coefficients only)."""
    field = VanDerPol()
    exprs = field.expressions[name]
    syms = list(field.symbols) + (list(_EXTRA) if name.startswith("hitch_poly") else [])
    for e in exprs:
        nums = [a for a in sp.sympify(e).atoms(sp.Number)]
        assert all(a.is_Integer for a in nums), (name, nums)  # so Python ints/Fractions are exact
    return sp.lambdify(syms, exprs, modules=[{}])


VDP_PARAMS = st.fixed_dictionaries({
    "mu": st.one_of(st.floats(0.05, 3.0), st.just(1.0)),
    "scale": st.one_of(st.floats(0.01, 1.0), st.just(0.1)),
    "center": st.tuples(st.floats(-5.0, 5.0), st.floats(-5.0, 5.0)),
    "speed": st.one_of(st.floats(0.1, 3.0), st.just(1.0)),
})


@FEW
@given(VDP_PARAMS, box_and_points(lo=-40.0, hi=40.0), box_and_points(lo=-40.0, hi=40.0),
       st.floats(0.1, 4.0), st.floats(0.0, 3.0), st.sampled_from(VDP_NAMES))
@example({"mu": 1.0, "scale": 0.1, "center": (0.0, 0.0), "speed": 1.0},
         (0.1, 0.1, [Fraction(0.1)] * 2), (0.3, 0.3, [Fraction(0.3)] * 2), 1.0, 0.5, "lie3")
@example({"mu": 1.0, "scale": 0.1, "center": (0.0, 0.0), "speed": 1.0},
         (-20.0, -19.0, [Fraction(-20), Fraction(-39, 2)]), (2.0, 2.5, [Fraction(2), Fraction(9, 4)]),
         1.0, 0.5, "curvature_terms")
def test_vanderpol_expressions_enclosed(params, bx, by, ell_sq, tan_sq, name):
    field = VanDerPol(**params)
    xlo, xhi, xs = bx
    ylo, yhi, ys = by
    Y1, Y2 = Interval(np.float64(xlo), np.float64(xhi)), Interval(np.float64(ylo), np.float64(yhi))
    extra = (ell_sq, tan_sq) if name.startswith("hitch_poly") else ()
    nat = field.interval(name, Y1, Y2, *extra)
    cen = None
    if name in ("psi", "lie2", "curvature_terms", "hitch_poly"):
        cen = field.interval_centered(name, Y1, Y2, *extra)
    exact = _vdp_exact(name)
    pvals = [Fraction(v) for v in field._param_values] + [Fraction(v) for v in extra]
    for px, py in zip(xs, ys):
        vals = exact(px, py, *pvals)
        assert len(vals) == len(nat)
        for k, v in enumerate(vals):
            v = Fraction(v)
            assert_encloses(nat[k], v, f"VanDerPol({params}).{name}[{k}] at ({px}, {py})")
            if cen is not None:
                assert_encloses(cen[k], v, f"centred VanDerPol({params}).{name}[{k}] at ({px}, {py})")


# ------------------------------------------------------ gradients of a Loiter at constant speed
CS_GRAD_NAMES = ["psi/grad", "jacobian/grad", "hessian/grad", "curvature_terms/grad", "hitch_poly/grad",
                 "flat_terms/grad"]


@functools.lru_cache(maxsize=None)
def _loiter_cs():
    from followset.fields import ConstantSpeed, Loiter
    return ConstantSpeed(base=Loiter(center=(3.0, -2.0), radius=9.0, gain=0.75), speed=1.25)


@functools.lru_cache(maxsize=None)
def _cs_reference(name):
    """The quantity of '<name>/grad' (its symbolic form) for mpmath: its partial derivatives are taken by central
    differences at 2·PREC bits (an independent reference: no sympy derivative, no program)."""
    f = _loiter_cs()
    field = f.base if name.startswith("flat_terms") else f      # flat_terms: of Ψ itself (the opaque route)
    syms = list(field.symbols) + (list(_EXTRA) if name.startswith("hitch_poly") else [])
    return field, sp.lambdify(syms, field.expressions[name[:-5]], modules="mpmath")


@settings(FEW, max_examples=40)
@given(st.floats(-20, 20), st.floats(-20, 20), st.sampled_from([0.0, 1e-6, 0.01, 0.3]),
       st.sampled_from(CS_GRAD_NAMES), st.integers(0, 2**31))
@example(12.0, -2.0, 0.3, "hessian/grad", 0)
@example(3.5, 5.0, 0.01, "hitch_poly/grad", 1)
def test_loiter_constant_speed_gradients_enclose_the_symbolic_derivative(x, y, w, name, seed):
    """The compiled '<name>/grad' (forward mode on the quantity's program: :func:`followset.expr_ir.gradient`) of
    a Loiter travelled at constant speed holds the derivative of the quantity's symbolic form (central differences
    at 400 bits) at points of the box, through both chain-rule routes (ConstantSpeed's and the opaque one of
    flat_terms)."""
    field, ref = _cs_reference(name)
    extra = (1.0, 2.5) if name.startswith("hitch_poly") else ()
    Y1, Y2 = Interval(np.float64(x), np.float64(x + w)), Interval(np.float64(y), np.float64(y + w))
    got = field.interval(name, Y1, Y2, *[Interval(np.float64(e)) for e in extra])
    rng = np.random.default_rng(seed)
    for px, py in [(x, y), (x + w, y + w), (x + rng.uniform(0, w), y + rng.uniform(0, w))]:
        px, py = min(float(px), float(Y1.hi)), min(float(py), float(Y2.hi))
        with mpmath.workprec(2 * PREC):      # central differences, step 2^-PREC/2: error ~2^-PREC
            rest = [mpmath.mpf(v) for v in field._param_values] + [mpmath.mpf(e) for e in extra]
            h = mpmath.mpf(2) ** (-PREC // 2)
            a, b = mpmath.mpf(px), mpmath.mpf(py)
            dx = [(p - m) / (2 * h) for p, m in zip(ref(a + h, b, *rest), ref(a - h, b, *rest))]
            dy = [(p - m) / (2 * h) for p, m in zip(ref(a, b + h, *rest), ref(a, b - h, *rest))]
            assert 2 * len(dx) == len(got)
            for k in range(len(dx)):
                for j, d in enumerate((dx[k], dy[k])):
                    assert_encloses(got[2 * k + j], d, f"{name}[{2 * k + j}] of {field} at ({px}, {py})")


@functools.lru_cache(maxsize=None)
def _vdp_numpy(name):
    field = VanDerPol()
    return sp.lambdify(list(field.symbols), field.expressions[name], modules="numpy")


@FEW
@given(VDP_PARAMS, st.lists(st.tuples(st.floats(-40, 40), st.floats(-40, 40)), min_size=1, max_size=10))
def test_vanderpol_float_matches_lambdify(params, pts):
    field = VanDerPol(**params)
    y = np.array(pts, dtype=float)
    for name, method in (("psi", field.psi), ("lie2", field.lie2), ("lie3", field.lie3)):
        g = _vdp_numpy(name)
        ref = np.stack([np.broadcast_to(np.asarray(v, dtype=float), y.shape[:1])
                        for v in g(y[:, 0], y[:, 1], *field._param_values)], axis=-1)
        got = method(y)
        # rounding noise of the expanded polynomials (cancellation near the centre):
        # bounded by the width of the rigorous enclosure at the same points
        nat = field.interval(name, Interval(y[:, 0]), Interval(y[:, 1]))
        w = np.stack([r.hi - r.lo for r in nat], axis=-1)
        assert np.all(np.abs(got - ref) <= 1e-12 * np.maximum(1.0, np.abs(ref)) + 2 * w), (name, got, ref, w)
        lo = np.stack([r.lo for r in nat], axis=-1)
        hi = np.stack([r.hi for r in nat], axis=-1)
        assert np.all((lo - w <= got) & (got <= hi + w)), (name, got, lo, hi)


# ------------------------------------------------------------- unit_vector_range
def _u_exact(p: Fraction, q: Fraction):
    with mpmath.workprec(PREC):
        P, Q = mpmath.mpf(p.numerator) / p.denominator, mpmath.mpf(q.numerator) / q.denominator
        n = mpmath.sqrt(P * P + Q * Q)
        return P / n, Q / n


MAGS = st.one_of(st.floats(-1e3, 1e3), st.sampled_from([0.0, 1.0, -1.0, 1e-3, -1e-3, 5e-324, 1e-200, 1e6]))


@st.composite
def uv_boxes(draw, mags=MAGS, max_width=10.0):
    a = draw(mags)
    kind = draw(st.sampled_from(["point", "ulps", "small", "any"]))
    if kind == "point":
        b = a
    elif kind == "ulps":
        b = _ulps_up(a, draw(st.integers(1, 4)))
    elif kind == "small":
        b = a + draw(st.floats(0.0, 1e-3)) * max(1.0, abs(a))
    else:
        b = a + draw(st.floats(0.0, max_width))
    return min(a, b), max(a, b)


def _grid(lo, hi, n):
    flo, fhi = Fraction(lo), Fraction(hi)
    return [flo + (fhi - flo) * Fraction(i, n - 1) for i in range(n)] if n > 1 else [flo]


def _axis_candidates(lo, hi):
    """Points of [lo, hi] where the exact extremes of u1, u2 can sit: the ends, and 0."""
    c = [Fraction(lo), Fraction(hi)]
    if lo <= 0.0 <= hi:
        c.append(Fraction(0))
    return c


@SETTINGS
@given(st.lists(st.tuples(uv_boxes(), uv_boxes()), min_size=1, max_size=6),
       st.fractions(0, 1, max_denominator=1000), st.fractions(0, 1, max_denominator=1000))
@example([((1.0, 1.0), (0.0, 0.0))], Fraction(0), Fraction(0))
@example([((-1.0, 1.0), (1e-3, 2e-3)), ((0.0, 0.0), (-1.0, -1.0))], Fraction(1, 2), Fraction(1, 3))
@example([((-1.0, 1.0), (-1.0, 1.0))], Fraction(1, 2), Fraction(1, 2))
@example([((3.0, 3.0), (4.0, 4.0)), ((-3.0, -3.0), (-4.0, -4.0))], Fraction(0), Fraction(0))
@example([((1e-200, 1e-200), (-1e-200, 1e-200))], Fraction(0), Fraction(1, 2))
@example([((5e-324, 5e-324), (5e-324, 5e-324))], Fraction(0), Fraction(0))
def test_unit_vector_range_encloses(bs, tp, tq):
    P = Interval(np.array([b[0][0] for b in bs]), np.array([b[0][1] for b in bs]))
    Q = Interval(np.array([b[1][0] for b in bs]), np.array([b[1][1] for b in bs]))
    u1, u2 = unit_vector_range(P, Q)
    for u in (u1, u2):
        assert u.shape == P.shape
        assert not np.isnan(u.lo).any() and not np.isnan(u.hi).any()
        assert np.all(-1.0 <= u.lo) and np.all(u.lo <= u.hi) and np.all(u.hi <= 1.0)
    for k, ((plo, phi), (qlo, qhi)) in enumerate(bs):
        if plo <= 0.0 <= phi and qlo <= 0.0 <= qhi:  # (0, 0) in the box: any unit vector
            for u in (u1, u2):
                assert u.lo[k] == -1.0 and u.hi[k] == 1.0
            continue
        ps = _axis_candidates(plo, phi) + [Fraction(plo) + (Fraction(phi) - Fraction(plo)) * tp]
        qs = _axis_candidates(qlo, qhi) + [Fraction(qlo) + (Fraction(qhi) - Fraction(qlo)) * tq]
        for p in ps:
            for q in qs:
                if p == 0 and q == 0:
                    continue
                e1, e2 = _u_exact(p, q)
                what = f"unit_vector_range P=[{plo!r},{phi!r}] Q=[{qlo!r},{qhi!r}] at ({p}, {q})"
                assert_encloses(u1, e1, what + " u1", (k,))
                assert_encloses(u2, e2, what + " u2", (k,))


TIGHT_MAGS = st.one_of(st.floats(-1e3, -1e-2), st.floats(1e-2, 1e3), st.floats(-1.0, 1.0))


@SETTINGS
@given(uv_boxes(TIGHT_MAGS, max_width=0.05), uv_boxes(TIGHT_MAGS, max_width=0.05))
@example((1.0, 1.01), (-0.01, 0.01))
@example((-1.0, -0.99), (-0.01, 0.01))
@example((-0.01, 0.01), (0.5, 0.51))
@example((3.0, 3.0), (4.0, 4.0))
def test_unit_vector_range_tight(bp, bq):
    (plo, phi), (qlo, qhi) = bp, bq
    assume(not (plo <= 0.0 <= phi and qlo <= 0.0 <= qhi))
    assume(min(abs(plo), abs(phi)) >= 1e-3 or min(abs(qlo), abs(qhi)) >= 1e-3)  # no underflow
    u1, u2 = unit_vector_range(Interval(np.float64(plo), np.float64(phi)),
                               Interval(np.float64(qlo), np.float64(qhi)))
    # dense exact samples plus the analytic candidates (ends and 0): the exact range
    ps = _grid(plo, phi, 7) + _axis_candidates(plo, phi)
    qs = _grid(qlo, qhi, 7) + _axis_candidates(qlo, qhi)
    vals1, vals2 = [], []
    for p in ps:
        for q in qs:
            e1, e2 = _u_exact(p, q)
            vals1.append(e1)
            vals2.append(e2)
    with mpmath.workprec(PREC):
        for u, vals, nm in ((u1, vals1, "u1"), (u2, vals2, "u2")):
            lo, hi = mpmath.mpf(float(u.lo)), mpmath.mpf(float(u.hi))
            vmin, vmax = min(vals), max(vals)
            assert lo <= vmin and vmax <= hi, (nm, bp, bq, float(u.lo), float(u.hi), float(vmin), float(vmax))
            # tight: at most a few ulps (of 1) beyond the exact range on each side
            slack = 16 * 2.0**-52
            assert vmin - lo <= slack and hi - vmax <= slack, \
                (nm, bp, bq, float(vmin - lo), float(hi - vmax))


# ------------------------------------------------------------- cos_sin_of_atan
def _cs_exact(t: Fraction):
    with mpmath.workprec(PREC):
        T = mpmath.mpf(t.numerator) / t.denominator
        n = mpmath.sqrt(1 + T * T)
        return 1 / n, T / n


T_REALS = st.one_of(st.floats(-1e6, 1e6), st.floats(-10.0, 10.0),
                    st.sampled_from([0.0, 1.0, -1.0, 1e-8, 1e8, -1e8, 1e200, 5e-324, 0.1]))


@st.composite
def t_boxes(draw, reals=T_REALS, max_rel=1e-3):
    a = draw(reals)
    kind = draw(st.sampled_from(["point", "ulps", "small", "any", "unbounded"]))
    if kind == "point":
        return a, a
    if kind == "ulps":
        return a, _ulps_up(a, draw(st.integers(1, 4)))
    if kind == "small":
        return a, a + draw(st.floats(0.0, max_rel)) * max(1.0, abs(a))
    if kind == "unbounded":
        return draw(st.sampled_from([(-INF, a), (a, INF), (-INF, INF)]))
    b = draw(reals)
    return min(a, b), max(a, b)


@SETTINGS
@given(st.lists(t_boxes(), min_size=1, max_size=6), st.fractions(0, 1, max_denominator=1000))
@example([(0.0, 0.0)], Fraction(0))
@example([(-1.0, 1.0), (1e200, 1e200), (-INF, INF)], Fraction(1, 2))
@example([(0.1, 0.1), (-0.1, 3.0)], Fraction(1, 3))
def test_cos_sin_of_atan_encloses(bs, tt):
    T = Interval(np.array([b[0] for b in bs]), np.array([b[1] for b in bs]))
    c, s = cos_sin_of_atan(T)
    assert not np.isnan(c.lo).any() and not np.isnan(c.hi).any()
    assert not np.isnan(s.lo).any() and not np.isnan(s.hi).any()
    assert np.all((0.0 <= c.lo) & (c.lo <= c.hi) & (c.hi <= 1.0))
    assert np.all((-1.0 <= s.lo) & (s.lo <= s.hi) & (s.hi <= 1.0))
    for k, (lo, hi) in enumerate(bs):
        pts = [Fraction(v) for v in (lo, hi) if math.isfinite(v)]
        if lo <= 0.0 <= hi:
            pts.append(Fraction(0))
        if math.isfinite(lo) and math.isfinite(hi):
            pts.append(Fraction(lo) + (Fraction(hi) - Fraction(lo)) * tt)
        for t in pts:
            ec, es = _cs_exact(t)
            assert_encloses(c, ec, f"cos(atan) on [{lo!r},{hi!r}] at {t}", (k,))
            assert_encloses(s, es, f"sin(atan) on [{lo!r},{hi!r}] at {t}", (k,))
        if hi == INF:  # sin(atan t) -> 1 and cos(atan t) -> 0 as t -> inf
            assert s.hi[k] == 1.0 and c.lo[k] == 0.0
        if lo == -INF:
            assert s.lo[k] == -1.0 and c.lo[k] == 0.0


@SETTINGS
@given(t_boxes(st.one_of(st.floats(-1e3, 1e3), st.floats(-2.0, 2.0)), max_rel=1e-2)
       .filter(lambda b: math.isfinite(b[0]) and math.isfinite(b[1]) and b[1] - b[0] <= 10.0))
@example((-0.01, 0.01))
@example((1.0, 1.0))
@example((999.0, 1000.0))
def test_cos_sin_of_atan_tight(b):
    lo, hi = b
    c, s = cos_sin_of_atan(Interval(np.float64(lo), np.float64(hi)))
    ts = _grid(lo, hi, 17) + _axis_candidates(lo, hi)
    cs, ss = zip(*(_cs_exact(t) for t in ts))
    with mpmath.workprec(PREC):
        for r, vals, nm in ((c, cs, "cos"), (s, ss, "sin")):
            rlo, rhi = mpmath.mpf(float(r.lo)), mpmath.mpf(float(r.hi))
            vmin, vmax = min(vals), max(vals)
            assert rlo <= vmin and vmax <= rhi, (nm, b)
            slack = 16 * 2.0**-52
            assert vmin - rlo <= slack and rhi - vmax <= slack, (nm, b, float(vmin - rlo), float(rhi - vmax))
