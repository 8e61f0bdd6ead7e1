"""The one sympy -> intermediate form translation (:mod:`followset.expr_ir`) and its four backends.

* The constant rule (exact binary floats, rationals, ``Float('0.1')``, integers and
  rationals beyond 2**53) gives the same enclosure in every interval backend
  (symbolic intervals, the Taylor AD tape, the scalar interval code), and it holds
  the exact value and, for a Float typed as a decimal, the decimal too.
* Random expressions: the float backends (numpy, tape) agree bit for bit on the
  correctly rounded ops and closely on libm ones; every interval backend encloses
  the exact value (Fraction arithmetic) under both readings of decimal Floats.
* Unsupported functions are rejected by one place, naming the function; nothing of
  an expression's text (symbol names) reaches emitted source.
"""

from __future__ import annotations

import math
from fractions import Fraction

import numpy as np
import pytest
import sympy as sp
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from followset import interval as ia
from followset.expr_ir import OPS, constant, translate
from followset.interval.scalar_codegen import compile_scalar_interval
from followset.interval.taylor import compile_taylor_tape
from followset.symbolic import compile_float, compile_interval
from followset.tape import compile_tape, eval_native

#: exp of a large argument overflows to inf in the float backends: not an agreement failure
pytestmark = pytest.mark.filterwarnings("ignore:overflow encountered:RuntimeWarning")

X, Y = sp.symbols("x y", real=True)
SETTINGS = settings(max_examples=100, deadline=None,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])

#: constants of every kind the rule distinguishes: (sympy number, exact values it may mean)
CONSTANTS = [
    (sp.Rational(1, 3), [Fraction(1, 3)]),
    (sp.Rational(3, 4), [Fraction(3, 4)]),
    (sp.Float(0.5), [Fraction(1, 2)]),
    (sp.Float("2.5"), [Fraction(5, 2)]),
    (sp.Float("0.1"), [Fraction(1, 10), Fraction(0.1)]),
    (sp.Float("-0.7"), [Fraction(-7, 10), Fraction(-0.7)]),
    (sp.Float("1e-5"), [Fraction(1, 10**5), Fraction(1e-5)]),
    (sp.Integer(2**60), [Fraction(2**60)]),
    (sp.Integer(2**53 + 1), [Fraction(2**53 + 1)]),
    (sp.Integer(-(3**40)), [Fraction(-(3**40))]),
    (sp.Rational(10**30 + 1, 2**81), [Fraction(10**30 + 1, 2**81)]),
    (sp.Rational(3, 2**60), [Fraction(3, 2**60)]),
]


def _holds(lo: float, hi: float, v: Fraction) -> bool:
    return (lo == -math.inf or Fraction(lo) <= v) and (hi == math.inf or v <= Fraction(hi))


def _interval_backends(c):
    """[lo, hi] of the constant c as each interval backend holds it."""
    (r,) = compile_interval([c], [X, Y])(ia.Interval(0.0), ia.Interval(0.0))
    symbolic = (float(r.lo), float(r.hi))
    scalar = tuple(compile_scalar_interval([c], [X, Y])(0.0, 0.0, 0.0, 0.0))
    tape = compile_taylor_tape([c * X, Y], [X, Y])
    taylor = (float(tape.clo[0]), float(tape.chi[0]))   # the tape's only constant
    assert len(tape.clo) == 1
    return {"symbolic": symbolic, "scalar": scalar, "taylor": taylor}


def test_scalar_interval_encloses_the_decimal_a_float_was_typed_as():
    """Float('0.1') means 1/10 in text: the scalar backend widens it like the others (it took it as exact)."""
    lo, hi = compile_scalar_interval([sp.Float("0.1")], [X])(0.0, 0.0)
    assert lo < hi
    assert Fraction(lo) <= Fraction(1, 10) <= Fraction(hi)
    assert Fraction(lo) <= Fraction(0.1) <= Fraction(hi)
    # x − 0.1 at x = fl(0.1): the float result is 0, the decimal reading is fl(0.1) − 1/10 ≈ 5.6e-18
    lo, hi = compile_scalar_interval([X - sp.Float("0.1")], [X])(0.1, 0.1)
    assert Fraction(lo) <= Fraction(0.1) - Fraction(1, 10) <= Fraction(hi)


@pytest.mark.parametrize("c, values", CONSTANTS, ids=[str(c) for c, _ in CONSTANTS])
def test_constant_rule_is_the_same_in_every_interval_backend(c, values):
    k = constant(c)
    got = _interval_backends(c)
    for name, (lo, hi) in got.items():
        assert (lo, hi) == (k.lo, k.hi), (name, got)
        for v in values:
            assert _holds(lo, hi, v), (name, lo, hi, v)
    # exact exactly when the number is a binary float and (for a Float) its printed decimal
    assert (k.lo == k.hi) == all(Fraction(k.nearest) == v for v in values)
    if k.lo != k.hi:   # otherwise one ulp outward of the nearest float
        assert k.lo == float(np.nextafter(k.nearest, -np.inf)) and k.hi == float(np.nextafter(k.nearest, np.inf))
    # the float backends use the nearest float
    assert compile_float([c], [X, Y])(0.0, 0.0)[0] == k.nearest
    assert compile_tape([c], [X, Y])([0.0, 0.0])[0] == k.nearest


def test_constant_beyond_the_float_range():
    c = constant(sp.Integer(10) ** 400)
    assert (c.lo, c.hi, c.nearest) == (np.finfo(float).max, math.inf, math.inf)
    c = constant(-sp.Rational(10**400, 3))
    assert (c.lo, c.hi) == (-math.inf, -np.finfo(float).max)
    with pytest.raises(ValueError, match="outside the float range"):
        compile_scalar_interval([sp.Integer(10) ** 400 * X], [X])
    with pytest.raises(ValueError, match="outside the float range"):
        compile_taylor_tape([sp.Integer(10) ** 400 * X, Y], [X, Y])


def test_bound_constants_are_exact_floats():
    p = sp.Symbol("p")
    prog = translate([p * X], [X, Y], {p: 0.1})
    (k,) = [n.const for n in prog.nodes if n.op == "CONST"]
    assert k.lo == k.hi == k.nearest == 0.1 and k.value == Fraction(0.1)
    with pytest.raises(ValueError, match="bound constant p"):
        translate([p * X], [X, Y], {p: math.nan})


def test_translation_shape():
    """Left folds in sympy's order, NEG for (−1)·rest, SQRT then POWI for p/2, inputs first."""
    prog = translate([X + Y + X * Y, -X, (1 + X**2) ** sp.Rational(-3, 2)], [X, Y])
    ops = [n.op for n in prog.nodes]
    assert set(ops) <= set(OPS) and ops[:2] == ["INPUT", "INPUT"]
    out = [prog.nodes[o] for o in prog.outputs]
    assert out[0].op == "ADD" and prog.nodes[out[0].args[0]].op == "ADD"   # (a + b) + c
    assert out[1].op == "NEG" and out[1].args == (0,)
    assert out[2].op == "POWI" and out[2].n == -3 and prog.nodes[out[2].args[0]].op == "SQRT"
    assert all(a < i for i, n in enumerate(prog.nodes) for a in n.args)


# ------------------------------------------------------------------ random expressions
DECIMALS = ["0.1", "0.3", "2.5", "-0.7", "0.01"]
LEAVES = st.one_of(
    st.sampled_from([X, Y]),
    st.integers(-5, 5).map(sp.Integer),
    st.tuples(st.integers(-7, 7), st.integers(2, 12)).map(lambda t: sp.Rational(*t)),
    st.sampled_from(DECIMALS).map(sp.Float),
    st.sampled_from([sp.Integer(2**53 + 1), sp.Rational(10**20 + 3, 2**70)]),
)


def _small(e) -> bool:
    """Every exact number in e of at most 256 bits (numerator and denominator) and every integer power at
    most 27. sympy evaluates a number's power at construction: without this bound nested cubes of 7/12
    grow 3x in digits per level, (7/12)**(3**15) has 14 million digits, and _exact evaluates x**(3**k)
    exactly; either filled 22 GB (CI, 2026-12-17). The children of every node are small, so no node
    grows beyond 3x a small one before it is refused."""
    return (all(int(r.p).bit_length() <= 256 and int(r.q).bit_length() <= 256 for r in e.atoms(sp.Rational))
            and all(abs(int(p.exp)) <= 27 for p in e.atoms(sp.Pow) if p.exp.is_Integer))


def _arith(ch):
    ch = ch.filter(_small)
    pair = st.tuples(ch, ch)
    return st.one_of(pair.map(lambda ab: ab[0] + ab[1]), pair.map(lambda ab: ab[0] - ab[1]),
                     pair.map(lambda ab: ab[0] * ab[1]), st.tuples(ch, st.integers(2, 3)).map(lambda t: t[0] ** t[1]),
                     pair.map(lambda ab: ab[0] / (1 + ab[1] ** 2)))


def _modest(e) -> bool:
    """No number in e beyond 1e30 in size. sympy evaluates sin, cos and exp of a number at
    construction, with mpmath, at a precision that grows with the argument's magnitude: nested
    powers of 2.5 reach 2**(10**15), and exp of that filled memory (CI, 2026-12-17)."""
    return all(abs(n) < 1e30 for n in e.atoms(sp.Number))


def _exp_argument(e) -> bool:
    """No exp inside and no number of 64 or more: exp(exp(·)) reaches e**787 in three levels from small
    numbers, and sympy's exp.eval then asks evalf for sin of it at a precision that grows with the value
    (a worker filled 22 GB in test_float_backends_agree, CI, 2026-12-17). With this bound every exp is at
    most e**8 times bounded factors, so sin and cos of it evaluate at a modest precision."""
    return not e.has(sp.exp) and all(abs(n) < 64 for n in e.atoms(sp.Number))


def _full(ch):
    tame = ch.filter(_modest)
    return st.one_of(_arith(ch), tame.map(sp.sin), tame.map(sp.cos), ch.map(sp.Abs),
                     ch.filter(_exp_argument).map(lambda a: sp.exp(a / 8)), ch.map(lambda a: sp.sqrt(1 + a**2)))


ARITH = st.recursive(LEAVES, _arith, max_leaves=6)
FULL = st.recursive(LEAVES, _full, max_leaves=6)
POINTS = st.tuples(st.sampled_from([0.0, 1.0, -1.5, 0.1, 2.0, -0.3]), st.sampled_from([0.0, 0.5, -2.0, 0.7, 1.25]))


def _readings(e):
    """e with its Floats read as their binary values, and as the shortest decimals they print as
    (``repr``: '0.1' for Float('0.1'); the text a user would have typed)."""
    fl = e.atoms(sp.Float)
    return [e.xreplace({f: sp.Rational(f) for f in fl}), e.xreplace({f: sp.Rational(repr(float(f))) for f in fl})]


def _exact(e, px: float, py: float):
    v = e.subs({X: sp.Rational(px), Y: sp.Rational(py)})
    return None if v.has(sp.zoo, sp.nan, sp.oo) else Fraction(int(v.p), int(v.q))


#: ops on which numpy and the tape both round correctly (or are exact): bit-for-bit equal
_CORRECTLY_ROUNDED = {"INPUT", "CONST", "ADD", "MUL", "NEG", "SQRT", "ABS"}


@SETTINGS
@given(FULL, FULL, st.lists(POINTS, min_size=1, max_size=6))
@example(sp.Float("0.1") * X + Y, X * Y - sp.Rational(1, 3), [(1.0, 2.0)])
@example(X, sp.sqrt(1 + sp.E), [(0.0, 0.0)])     # found by CI: E (sympy's atom for exp(1)) was refused
def test_float_backends_agree(e1, e2, pts):
    pts = np.array(pts, dtype=float)
    a = np.stack(compile_float([e1, e2], [X, Y])(pts[:, 0], pts[:, 1]), -1)
    b = compile_tape([e1, e2], [X, Y])(pts)
    prog = translate([e1, e2], [X, Y])
    ok = np.isfinite(a) & np.isfinite(b)
    assert np.array_equal(np.isfinite(a), np.isfinite(b))
    if all(n.op in _CORRECTLY_ROUNDED or (n.op == "POWI" and abs(n.n) <= 2) for n in prog.nodes):
        assert np.array_equal(a[ok], b[ok]), (e1, e2, a, b)
    else:   # libm sin/cos/exp and pow may differ in the last bits
        np.testing.assert_allclose(a[ok], b[ok], rtol=1e-9, atol=1e-9)


@settings(SETTINGS, max_examples=30)      # each new structure compiles a cfunc (~0.1 s)
@given(FULL, FULL, st.lists(POINTS, min_size=1, max_size=6))
@example(sp.sin(X) * sp.exp(-Y) + sp.Abs(X - Y) ** 3, sp.sqrt(X * X + 1) / (Y ** 2 + 2) - sp.cos(X * Y),
         [(1.0, 2.0), (-1.5, 0.5), (0.0, 0.0)])
@example(X ** -3 + Y, -X, [(0.0, 1.0), (2.0, -2.0)])              # a division by 0: inf in both
def test_native_tape_is_the_tape_bit_for_bit(e1, e2, pts):
    """The shield's kernels evaluate fields through native_tape: the tape's instructions as straight-line
    machine code, which must give eval_tape's bits (same operations, same order), NaN and inf included."""
    pts = np.array(pts, dtype=float)
    tape = compile_tape([e1, e2], [X, Y])
    a, b = tape(pts), eval_native(tape, pts)
    assert np.array_equal(a, b, equal_nan=True), (e1, e2, a, b)
    assert np.array_equal(np.signbit(a), np.signbit(b))               # -0.0 is not 0.0


@SETTINGS
@given(ARITH, ARITH, POINTS)
@example(sp.Float("0.1") * X, sp.Rational(10**20 + 3, 2**70) * Y + sp.Integer(2**53 + 1), (1.0, 1.0))
@example(sp.Float("0.3") - X, Y * sp.Float("0.01"), (0.3, 0.0))
def test_interval_backends_enclose_the_exact_value(e1, e2, pt):
    px, py = pt
    (s1, s2) = compile_interval([e1, e2], [X, Y])(ia.Interval(px), ia.Interval(py))
    symbolic = [(float(s1.lo), float(s1.hi)), (float(s2.lo), float(s2.hi))]
    try:
        lo1, hi1, lo2, hi2 = compile_scalar_interval([e1, e2], [X, Y])(px, px, py, py)
        scalar = [(lo1, hi1), (lo2, hi2)]
    except ArithmeticError:   # documented: overflow or a denominator interval holding 0
        scalar = []
    J = compile_taylor_tape([e1, e2], [X, Y]).jets(np.array([[px, py]]), np.array([[px, py]]), 1, False)
    taylor = [(J[0, 1, i, 0, 0], J[0, 1, i, 0, 1]) for i in range(2)]   # y_[1] = Ψ(y0)
    for i, e in enumerate((e1, e2)):
        for r in _readings(e):
            v = _exact(r, px, py)
            if v is None:
                continue
            for name, res in (("symbolic", symbolic), ("scalar", scalar), ("taylor", taylor)):
                if res:
                    assert _holds(*res[i], v), (name, e, r, pt, res[i], v)


def test_eulers_number_is_exp_of_one_in_every_backend():
    """sympy writes exp(1) as the atom E (formulas may name it too: followset.formula.CONSTANTS): every backend
    computes it as exp(1), the interval ones enclosing e."""
    import mpmath
    (f,) = compile_float([sp.E * X], [X, Y])(np.array([2.0]), np.array([0.0]))
    assert f[0] == pytest.approx(2 * math.e, rel=1e-15)
    assert compile_tape([sp.E * X], [X, Y])(np.array([[2.0, 0.0]]))[0, 0] == pytest.approx(2 * math.e, rel=1e-15)
    (iv,) = compile_interval([sp.E + 0 * X], [X, Y])(ia.Interval(0.0), ia.Interval(0.0))
    with mpmath.workprec(200):
        assert mpmath.mpf(float(iv.lo)) < mpmath.e < mpmath.mpf(float(iv.hi))


# ------------------------------------------------------------------ rejection, no text in source
def test_unsupported_functions_are_named_by_every_backend():
    for compile_ in (lambda e: compile_float([e], [X, Y]), lambda e: compile_interval([e], [X, Y]),
                     lambda e: compile_tape([e], [X, Y])):
        with pytest.raises(ValueError, match="unsupported function 'tan'"):
            compile_(sp.tan(X))
    with pytest.raises(ValueError, match="compile_scalar_interval: unsupported function 'sin'"):
        compile_scalar_interval([sp.sin(X)], [X])
    with pytest.raises(ValueError, match="compile_taylor_tape: unsupported function 'sin'"):
        compile_taylor_tape([sp.sin(X), Y], [X, Y])        # (sqrt is supported since the real-time viable set)
    with pytest.raises(ValueError, match="unsupported power"):
        compile_interval([X ** sp.Rational(1, 3)], [X, Y])


def test_symbol_names_never_reach_emitted_source():
    evil = sp.Symbol("__import__('os').getcwd()")
    f = compile_float([evil * 2 + 1], [evil, Y])
    assert f(3.0, 0.0)[0] == 7.0
    assert "import" not in f.source
    # a free symbol is an error at compile time (it used to resolve to a namespace name such as PI)
    with pytest.raises(ValueError, match="free symbol PI"):
        compile_float([sp.Symbol("PI") * X], [X, Y])
    with pytest.raises(ValueError, match="free symbol z"):
        compile_scalar_interval([sp.Symbol("z") * X], [X])


# ------------------------------------------------------------------ forward-mode gradient, composition
def _no_abs(e) -> bool:
    return not e.has(sp.Abs)


def _mp_value(e, px: float, py: float):
    """e at (px, py) to 60 digits (None where it is undefined): the reference of the gradient test."""
    import mpmath
    with mpmath.workdps(60):
        try:
            v = sp.N(e.subs({X: sp.Rational(px), Y: sp.Rational(py)}), 60)
        except (ZeroDivisionError, ValueError):
            return None
        if v.has(sp.zoo, sp.nan, sp.oo, sp.I) or not v.is_real:
            return None
        return sp.Rational(v)


@settings(SETTINGS, max_examples=60)
@given(FULL.filter(_no_abs), FULL.filter(_no_abs), POINTS, st.sampled_from([0.0, 1e-9, 1e-3, 0.25]))
@example(X * Y + sp.sqrt(1 + X**2) * sp.sin(Y), sp.exp(X / 8) / (1 + Y**2) - sp.cos(X) ** 3, (0.7, -2.0), 0.25)
@example((X + 1) ** -3 * Y, -X * X * X, (0.1, 0.5), 1e-3)
@example(X, sp.sin(X + 9007199254740993), (0.0, 0.0), 0.0)     # found by a full run: 2**53 + 1 is no float
def test_gradient_program_encloses_the_symbolic_derivative(e1, e2, pt, w):
    """gradient(translate(exprs)) evaluated over a box [p, p + w]² by the interval backend holds sympy's derivative
    at p, for both inputs, in sympy's output order; the float backend's value at p lies in the interval backend's
    enclosure at p widened by its width (the rounding of the same program; a constant such as 2**53 + 1 is its
    nearest float there)."""
    from followset.expr_ir import gradient
    from followset.symbolic import compile_float_program, compile_interval_program
    px, py = pt
    prog = gradient(translate([e1, e2], [X, Y]))
    assert len(prog.outputs) == 4 and prog.n_inputs == 2
    box = (ia.Interval(px, px + w), ia.Interval(py, py + w))
    got = compile_interval_program(prog)(*box)
    flt = compile_float_program(prog)(np.array([px]), np.array([py]))
    refs = [sp.diff(e, v) for e in (e1, e2) for v in (X, Y)]
    for k, d in enumerate(refs):
        for r in _readings(d):
            v = _mp_value(r, px, py)
            if v is None:
                continue
            lo, hi = float(got[k].lo), float(got[k].hi)
            assert (math.isnan(lo) or math.isnan(hi) or _holds(lo, hi, Fraction(int(v.p), int(v.q)))), \
                (k, e1, e2, d, pt, w, lo, hi, float(v))
    at_p = compile_interval_program(prog)(ia.Interval(px), ia.Interval(py))
    for k in range(4):
        f, lo, hi = float(flt[k][0]), float(at_p[k].lo), float(at_p[k].hi)
        if math.isfinite(f) and math.isfinite(lo) and math.isfinite(hi):
            slack = (hi - lo) + 1e-9 * (1.0 + max(abs(lo), abs(hi)))
            assert lo - slack <= f <= hi + slack, (k, e1, e2, pt, f, lo, hi)


def test_gradient_of_a_polynomial_at_a_point():
    """x²·y + 3y: ∂/∂x = 2xy, ∂/∂y = x² + 3, enclosed within a few ulps at a point (the engine steps every
    rounded result one ulp outward); a constant output has zero derivatives; ABS has no rule (named); 'wrt' out
    of range is refused."""
    from followset.expr_ir import gradient
    from followset.symbolic import compile_interval_program
    prog = gradient(translate([X**2 * Y + 3 * Y, sp.Integer(5)], [X, Y]))
    out = compile_interval_program(prog)(ia.Interval(1.5), ia.Interval(-2.0))
    for o, v in zip(out, (-6.0, 5.25, 0.0, 0.0)):
        assert float(o.lo) <= v <= float(o.hi) and float(o.hi) - float(o.lo) <= 8 * np.spacing(max(abs(v), 1.0))
    assert [(float(o.lo), float(o.hi)) for o in out[2:]] == [(0.0, 0.0), (0.0, 0.0)]
    with pytest.raises(ValueError, match="no derivative rule for ABS"):
        gradient(translate([sp.Abs(X)], [X, Y]), owner="test")
    with pytest.raises(ValueError, match="parameter 'wrt'"):
        gradient(translate([X], [X, Y]), wrt=(2,))


def test_compose_feeds_the_inner_outputs_to_the_outer_inputs_bit_for_bit():
    """compose(outer, inner): the same bits as evaluating inner, then outer on its results; mismatched inputs are
    refused."""
    from followset.expr_ir import compose
    from followset.symbolic import compile_interval_program
    Z1, Z2 = sp.symbols("z1 z2", real=True)
    inner = translate([X * Y + sp.Rational(1, 3), sp.sqrt(1 + X**2)], [X, Y])
    outer = translate([Z1 * Z2 - X, Z2**3 + Z1 / (1 + Y**2)], [X, Y, Z1, Z2])
    box = (ia.Interval(np.array([0.5, -1.0]), np.array([0.75, 2.0])), ia.Interval(np.array([0.1, -3.0]),
                                                                                  np.array([0.1, -2.5])))
    mid = compile_interval_program(inner)(*box)
    two = compile_interval_program(outer)(*box, *mid)
    one = compile_interval_program(compose(outer, inner, 2))(*box)
    for a, b in zip(one, two):
        assert np.array_equal(a.lo, b.lo) and np.array_equal(a.hi, b.hi)
    with pytest.raises(ValueError, match="compose: the outer program takes 4 inputs"):
        compose(outer, inner, 1)
