"""Compile sympy expressions once, for floats (numpy) and for intervals.

One emitter turns a list of sympy expressions into Python source (after common
subexpression elimination); the *backend namespace* decides what the names in
that source mean. For floats they are numpy functions; for intervals they are
the outward-rounded functions of :mod:`followset.interval`. So the float code
used by the simulator and the interval code used by SIVIA come from the same
expression tree: one derivation, two evaluations.

Constants are handled for rigour in the interval backend:

* integers, and Floats that are binary floats equal to the decimal they print as
  (``0.5``, ``2.0``, ``0.25``), are exact;
* a rational ``p/q`` becomes ``[down(p/q), up(p/q)]``;
* any other sympy ``Float`` (e.g. ``0.01`` parsed from text, whose real value is
  not a binary float) becomes a one-ulp enclosure of its nearest float. sympy
  stores ``Float('0.01')`` and ``Float(0.01)`` identically, so a Python float
  that is not a short decimal gets this (sound, one ulp wider) enclosure too.

Supported: ``+ - * /``, integer powers, ``sqrt`` (power 1/2), ``sin``, ``cos``,
``exp``, ``Abs``. Anything else raises ``ValueError`` naming the function.
"""

from __future__ import annotations

import math
from fractions import Fraction
from typing import Callable, Sequence

import numpy as np
import sympy as sp

from . import interval as ia
from .interval.rounding import down, up, widen_down, widen_up

__all__ = ["compile_float", "compile_interval", "SUPPORTED_FUNCTIONS"]

SUPPORTED_FUNCTIONS = ("sin", "cos", "exp", "sqrt", "Abs")


def _float_is_exact(f: sp.Float) -> bool:
    """True if ``f``'s real value is unambiguous: it is a binary float that is also the
    decimal it prints as (0.5, 3.0, 0.25). sympy stores ``Float('0.1')`` as the nearest
    binary64, exactly like ``Float(0.1)``, so the two cannot be told apart; the text
    meant 1/10, so such constants get the one-ulp enclosure (holding both readings)."""
    try:
        v = float(f)
        return sp.Rational(f) == sp.Rational(v) and Fraction(repr(v)) == Fraction(v)
    except (OverflowError, ValueError):
        return False


class _Emitter:
    def __init__(self):
        self.lines: list[str] = []

    def expr(self, e) -> str:
        if e.is_Symbol:
            return str(e)
        if e.is_Integer:
            n = int(e)
            if abs(n) > 2**53:
                raise ValueError(f"integer constant {n} is too large to be exact")
            return f"({n})"
        if e.is_Rational:
            return f"rat({int(e.p)}, {int(e.q)})"
        if e.is_Float:
            if _float_is_exact(e):
                return f"({float(e)!r})"
            return f"flt({float(e)!r})"
        if e is sp.pi:
            return "PI"
        if e.is_Add:
            return "(" + " + ".join(self.expr(a) for a in e.args) + ")"
        if e.is_Mul:
            coeff, rest = e.as_coeff_Mul()
            if coeff == -1:
                return "(-" + self.expr(rest) + ")"
            return "(" + " * ".join(self.expr(a) for a in e.args) + ")"
        if e.is_Pow:
            base, ex = e.args
            if ex.is_Integer:
                return f"pw({self.expr(base)}, {int(ex)})"
            if ex == sp.Rational(1, 2):
                return f"sqrt({self.expr(base)})"
            if ex == sp.Rational(-1, 2):
                return f"(1.0 / sqrt({self.expr(base)}))"
            if ex.is_Rational and ex.q == 2:
                return f"(pw(sqrt({self.expr(base)}), {int(ex.p)}))"
            raise ValueError(f"unsupported power in field expression: exponent {ex} in {e}")
        if isinstance(e, sp.Function) or e.is_Function:
            name = type(e).__name__
            if name not in SUPPORTED_FUNCTIONS:
                raise ValueError(f"unsupported function {name!r} in field expression {e}; "
                                 f"supported: {', '.join(SUPPORTED_FUNCTIONS)}")
            return f"{name}(" + ", ".join(self.expr(a) for a in e.args) + ")"
        raise ValueError(f"unsupported expression node {type(e).__name__}: {e}")


def _source(exprs: Sequence[sp.Expr], args: Sequence[sp.Symbol]) -> str:
    exprs = [sp.sympify(e) for e in exprs]
    reps, reduced = sp.cse(exprs, symbols=sp.numbered_symbols("_c"), optimizations="basic")
    em = _Emitter()
    body = [f"    {sym} = {em.expr(val)}" for sym, val in reps]
    outs = ", ".join(em.expr(r) for r in reduced)
    head = "def _compiled(" + ", ".join(str(a) for a in args) + "):"
    return "\n".join([head, *body, f"    return ({outs},)"])


# ----------------------------------------------------------------- backends
def _float_ns():
    return {
        "rat": lambda p, q: p / q,
        "flt": float,
        "pw": lambda x, n: x**n if n >= 0 else 1.0 / x ** (-n),
        "sqrt": np.sqrt, "sin": np.sin, "cos": np.cos, "exp": np.exp, "Abs": np.abs,
        "PI": math.pi,
    }


def _rat_interval(p: int, q: int) -> ia.Interval:
    """Enclosure of the rational p/q (any size of p and q)."""
    try:
        v = p / q  # Python's int true division is correctly rounded, whatever the sizes
    except OverflowError:  # |p/q| beyond the largest float
        big = float(np.finfo(float).max)
        return ia.Interval(big, np.inf) if (p > 0) == (q > 0) else ia.Interval(-np.inf, -big)
    if Fraction(v) == Fraction(p, q):
        return ia.Interval(v)
    return ia.Interval(down(v), up(v))


def _flt_interval(v: float) -> ia.Interval:
    return ia.Interval(down(v), up(v))


def _exp_interval(x):
    x = ia.as_interval(x)
    with np.errstate(over="ignore"):
        e_lo, e_hi = np.exp(x.lo), np.exp(x.hi)
        # exp overflows to inf only for x > 709, and widening inf would give NaN: there
        # the lower bound is (a lower bound of) exp(709), the upper bound is inf
        lo = np.maximum(widen_down(np.where(np.isinf(e_lo), np.exp(709.0), e_lo)), 0.0)
        hi = np.where(np.isinf(e_hi), np.inf, widen_up(np.where(np.isinf(e_hi), 0.0, e_hi)))
    return ia.Interval(lo, hi)


def _interval_ns():
    return {
        "rat": _rat_interval, "flt": _flt_interval, "pw": ia.power, "sqrt": ia.sqrt,
        "sin": ia.sin, "cos": ia.cos, "exp": _exp_interval, "Abs": ia.absolute, "PI": ia.PI,
    }


def _build(exprs, args, ns) -> Callable:
    src = _source(exprs, args)
    scope = dict(ns)
    exec(compile(src, "<followset.symbolic>", "exec"), scope)  # noqa: S102 - our own emitted code
    fn = scope["_compiled"]
    fn.__doc__ = src
    return fn


def compile_float(exprs: Sequence[sp.Expr], args: Sequence[sp.Symbol]) -> Callable:
    """f(*arrays) -> tuple of float arrays broadcast to the arguments' shape."""
    fn = _build(exprs, args, _float_ns())

    def evaluate(*vals):
        shape = np.broadcast_shapes(*(np.shape(v) for v in vals))
        with np.errstate(divide="ignore", invalid="ignore"):
            out = fn(*vals)
        return tuple(np.broadcast_to(np.asarray(o, dtype=float), shape) for o in out)

    evaluate.source = fn.__doc__
    return evaluate


def compile_interval(exprs: Sequence[sp.Expr], args: Sequence[sp.Symbol]) -> Callable:
    """f(*Intervals-or-floats) -> tuple of Intervals enclosing the exact results."""
    fn = _build(exprs, args, _interval_ns())

    def evaluate(*vals):
        shape = np.broadcast_shapes(*(np.shape(v.lo) if isinstance(v, ia.Interval)
                                      else np.shape(v) for v in vals))
        out = fn(*vals)
        res = []
        for o in out:
            o = ia.as_interval(o)
            res.append(ia.Interval(np.broadcast_to(o.lo, shape), np.broadcast_to(o.hi, shape)))
        return tuple(res)

    evaluate.source = fn.__doc__
    return evaluate
