"""Straight-line interval code for ONE box at a time, in plain Python floats.

The batched engine (:mod:`.arith`) pays numpy's per-call overhead (~µs) on every
operation, which dominates when a validated integrator evaluates long Taylor
expressions on a single box thousands of times. This backend emits, from a
sympy expression list, a Python function whose body is straight-line float code
on (lo, hi) pairs, each bound rounded outward with ``math.nextafter`` — the same
rounding rule as :mod:`.rounding` (one ulp outward after every correctly
rounded operation), applied inline.

Supported nodes: + − ×, integer powers (negative ones on intervals without 0),
rational and float constants, and the symbols (inputs). Domain: finite inputs; every result is checked finite (an
overflow raises ``ArithmeticError`` rather than producing a NaN that Python's
``min``/``max`` could silently drop).
"""

from __future__ import annotations

import math
from fractions import Fraction
from typing import Callable, Sequence

import sympy as sp

__all__ = ["compile_scalar_interval"]

_INF = math.inf


def _const_bounds(e) -> tuple[float, float]:
    """Float enclosure [lo, hi] of an exact sympy number."""
    if e.is_Integer or e.is_Rational:
        q = Fraction(int(e.p), int(e.q))
        try:
            v = int(e.p) / int(e.q)  # int true division is correctly rounded, even for big ints
        except OverflowError:
            return -_INF, _INF
        if Fraction(v) == q:
            return v, v
        return math.nextafter(v, -_INF), math.nextafter(v, _INF)
    if e.is_Float:
        v = float(e)
        if sp.Rational(e) == sp.Rational(v):
            return v, v
        return math.nextafter(v, -_INF), math.nextafter(v, _INF)
    raise ValueError(f"unsupported constant {e!r}")


class _Gen:
    def __init__(self):
        self.lines: list[str] = []
        self.n = 0
        self.consts: dict = {}
        self.named: dict = {}

    def tmp(self) -> str:
        self.n += 1
        return f"t{self.n}"

    def emit(self, s: str):
        self.lines.append("    " + s)

    # each method returns (lo_name, hi_name)
    def node(self, e, env) -> tuple[str, str]:
        if e.is_Symbol:
            return env[e]
        if e.is_Number:
            lo, hi = _const_bounds(e)
            key = (lo, hi)
            if key not in self.consts:
                i = len(self.consts)
                self.consts[key] = (f"C{i}l", f"C{i}h")
            return self.consts[key]
        if e.is_Add:
            args = [self.node(a, env) for a in e.args]
            lo, hi = args[0]
            for alo, ahi in args[1:]:
                t = self.tmp()
                self.emit(f"{t}l = nx({lo} + {alo}, NINF); {t}h = nx({hi} + {ahi}, PINF)")
                lo, hi = f"{t}l", f"{t}h"
            return lo, hi
        if e.is_Mul:
            coeff, rest = e.as_coeff_Mul()
            if coeff == -1:
                lo, hi = self.node(rest, env)
                t = self.tmp()
                self.emit(f"{t}l = -{hi}; {t}h = -{lo}")
                return f"{t}l", f"{t}h"
            args = [self.node(a, env) for a in e.args]
            lo, hi = args[0]
            for alo, ahi in args[1:]:
                lo, hi = self.mul(lo, hi, alo, ahi)
            return lo, hi
        if e.is_Pow:
            base, ex = e.args
            if not ex.is_Integer or int(ex) == 0:
                raise ValueError(f"scalar interval code supports nonzero integer powers only, got {e}")
            n = int(ex)
            blo, bhi = self.node(base, env)
            if n < 0:
                # 1/x on an interval not holding 0 (holding 0: ArithmeticError, no whole-line result)
                t = self.tmp()
                self.emit(f"if {blo} <= 0.0 <= {bhi}: raise ArithmeticError('division by an interval holding 0')")
                self.emit(f"{t}l = nx(1.0 / {bhi}, NINF); {t}h = nx(1.0 / {blo}, PINF)")
                blo, bhi, n = f"{t}l", f"{t}h", -n
            if n == 1:
                return blo, bhi
            if n % 2 == 0:
                # even power: through |x| ∈ [mig, mag], then repeated products of nonnegatives
                t = self.tmp()
                self.emit(f"{t}a = abs({blo}); {t}b = abs({bhi})")
                self.emit(f"{t}g = 0.0 if {blo} <= 0.0 <= {bhi} else ({t}a if {t}a < {t}b else {t}b)")
                self.emit(f"{t}m = {t}a if {t}a > {t}b else {t}b")
                lo, hi = f"{t}g", f"{t}m"
                rlo, rhi = lo, hi
                for _ in range(n - 1):
                    u = self.tmp()
                    self.emit(f"{u}l = nx({rlo} * {lo}, NINF); {u}h = nx({rhi} * {hi}, PINF)")
                    self.emit(f"{u}l = 0.0 if {u}l < 0.0 else {u}l")
                    rlo, rhi = f"{u}l", f"{u}h"
                self.emit(f"if not {rhi} < PINF: raise ArithmeticError('overflow')")
                return rlo, rhi
            rlo, rhi = blo, bhi
            for _ in range(n - 1):
                rlo, rhi = self.mul(rlo, rhi, blo, bhi)
            return rlo, rhi
        raise ValueError(f"scalar interval code: unsupported node {type(e).__name__}: {e}")

    def mul(self, alo, ahi, blo, bhi):
        t = self.tmp()
        self.emit(f"{t}1 = {alo} * {blo}; {t}2 = {alo} * {bhi}; {t}3 = {ahi} * {blo}; {t}4 = {ahi} * {bhi}")
        self.emit(f"{t}l = nx(min({t}1, {t}2, {t}3, {t}4), NINF); {t}h = nx(max({t}1, {t}2, {t}3, {t}4), PINF)")
        self.emit(f"if not (NINF < {t}l and {t}h < PINF): raise ArithmeticError('overflow')")
        return f"{t}l", f"{t}h"


def compile_scalar_interval(exprs: Sequence[sp.Expr], args: Sequence[sp.Symbol]) -> Callable:
    """f(lo_1, hi_1, lo_2, hi_2, ...) -> flat tuple (lo, hi, lo, hi, ...) enclosing the exact values."""
    exprs = [sp.sympify(e) for e in exprs]
    # Every non-trivial number becomes an opaque symbol before CSE: CSE may otherwise
    # split one exact coefficient p/q into factors (a huge integer times a tiny
    # power of 2) that are each outside the float range although p/q is not.
    numbers = sorted({n for e in exprs for n in e.atoms(sp.Rational)
                      if abs(int(n.p)) > 2**53 or int(n.q) > 2**53}, key=sp.default_sort_key)
    placeholders = {n: sp.Symbol(f"_k{i}") for i, n in enumerate(numbers)}
    exprs = [e.xreplace(placeholders) for e in exprs]
    reps, reduced = sp.cse(exprs, symbols=sp.numbered_symbols("_s"), optimizations="basic")
    g = _Gen()
    env = {a: (f"{a}_l", f"{a}_h") for a in args}
    for n, sym in placeholders.items():
        lo, hi = _const_bounds(n)
        if not (math.isfinite(lo) and math.isfinite(hi)):
            raise ValueError(f"constant {n} is outside the float range")
        g.named[f"{sym}_l"], g.named[f"{sym}_h"] = lo, hi
        env[sym] = (f"{sym}_l", f"{sym}_h")
    for sym, val in reps:
        lo, hi = g.node(val, env)
        env[sym] = (lo, hi)
    outs = []
    for r in reduced:
        outs.extend(g.node(r, env))
    params = ", ".join(f"{a}_l, {a}_h" for a in args)
    head = [f"def _scalar_interval({params}):"]
    body = g.lines + [f"    return ({', '.join(outs)},)"]
    src = "\n".join(head + body)
    scope = {"nx": math.nextafter, "NINF": -_INF, "PINF": _INF}
    for (lo, hi), (nlo, nhi) in g.consts.items():
        scope[nlo], scope[nhi] = lo, hi
    scope.update(g.named)
    exec(compile(src, "<followset.scalar_interval>", "exec"), scope)  # noqa: S102 - emitted by us
    fn = scope["_scalar_interval"]
    fn.source = src
    return fn
