"""Straight-line interval code for ONE box at a time, in plain Python floats.

The batched engine (:mod:`.arith`) pays numpy's per-call overhead (~µs) on every
operation, which dominates when a validated integrator evaluates long Taylor
expressions on a single box thousands of times. This backend emits, from the
intermediate form of :mod:`followset.expr_ir` (the one translation of sympy
expressions), a Python function whose body is straight-line float code on
(lo, hi) pairs, each bound rounded outward with ``math.nextafter`` — the same
rounding rule as :mod:`.rounding` (one ulp outward after every correctly
rounded operation), applied inline.

Supported nodes: + − ×, integer powers (negative ones on intervals without 0),
constants (enclosed by the rule of :mod:`followset.expr_ir`: ``Float('0.1')`` is
one ulp wide, so it holds 1/10), and the symbols (inputs). Domain: finite
inputs; every result is checked finite (an overflow raises ``ArithmeticError``
rather than producing a NaN that Python's ``min``/``max`` could silently drop).
"""

from __future__ import annotations

import math
from typing import Callable, Sequence

import sympy as sp

from ..expr_ir import ARITHMETIC_OPS, Node, translate

__all__ = ["compile_scalar_interval"]

_INF = math.inf


class _Gen:
    def __init__(self):
        self.lines: list[str] = []
        self.n = 0
        self.consts: dict = {}

    def tmp(self) -> str:
        self.n += 1
        return f"t{self.n}"

    def emit(self, s: str):
        self.lines.append("    " + s)

    # each method returns (lo_name, hi_name)
    def node(self, node: Node, names: list) -> tuple[str, str]:
        op = node.op
        if op == "INPUT":
            return f"a{node.n}_l", f"a{node.n}_h"
        if op == "CONST":   # one pair of names per distinct enclosure
            k = len(self.consts)
            return self.consts.setdefault((node.const.lo, node.const.hi), (f"C{k}l", f"C{k}h"))
        args = [names[a] for a in node.args]
        if op == "ADD":
            (lo, hi), (alo, ahi) = args
            t = self.tmp()
            self.emit(f"{t}l = nx({lo} + {alo}, NINF); {t}h = nx({hi} + {ahi}, PINF)")
            return f"{t}l", f"{t}h"
        if op == "MUL":
            return self.mul(*args[0], *args[1])
        if op == "NEG":
            lo, hi = args[0]
            t = self.tmp()
            self.emit(f"{t}l = -{hi}; {t}h = -{lo}")
            return f"{t}l", f"{t}h"
        # POWI (translate admits no other op)
        n = node.n
        blo, bhi = args[0]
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

    def mul(self, alo, ahi, blo, bhi):
        t = self.tmp()
        self.emit(f"{t}1 = {alo} * {blo}; {t}2 = {alo} * {bhi}; {t}3 = {ahi} * {blo}; {t}4 = {ahi} * {bhi}")
        self.emit(f"{t}l = nx(min({t}1, {t}2, {t}3, {t}4), NINF); {t}h = nx(max({t}1, {t}2, {t}3, {t}4), PINF)")
        self.emit(f"if not (NINF < {t}l and {t}h < PINF): raise ArithmeticError('overflow')")
        return f"{t}l", f"{t}h"


def compile_scalar_interval(exprs: Sequence[sp.Expr], args: Sequence[sp.Symbol]) -> Callable:
    """f(lo_1, hi_1, lo_2, hi_2, ...) -> flat tuple (lo, hi, lo, hi, ...) enclosing the exact values."""
    prog = translate(exprs, args, ops=ARITHMETIC_OPS, finite_constants=True, owner="compile_scalar_interval")
    g, names = _Gen(), []
    for node in prog.nodes:
        names.append(g.node(node, names))
    params = ", ".join(f"a{k}_l, a{k}_h" for k in range(prog.n_inputs))
    outs = ", ".join(b for o in prog.outputs for b in names[o])
    src = "\n".join([f"def _scalar_interval({params}):", *g.lines, f"    return ({outs},)"])
    scope = {"nx": math.nextafter, "NINF": -_INF, "PINF": _INF}
    for (lo, hi), (nlo, nhi) in g.consts.items():
        scope[nlo], scope[nhi] = lo, hi
    exec(compile(src, "<followset.scalar_interval>", "exec"), scope)  # noqa: S102 - emitted from IR nodes only
    fn = scope["_scalar_interval"]
    fn.source = src
    return fn
