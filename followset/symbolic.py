"""Compile sympy expressions once, for floats (numpy) and for intervals.

One emitter turns the intermediate form of :mod:`followset.expr_ir` (after CSE)
into Python source; the *backend namespace* decides what the names in it mean:
numpy functions for floats, the outward-rounded functions of
:mod:`followset.interval` for intervals. So the float code of the simulator and
the interval code of SIVIA come from one expression tree. Exact constants are
float literals; the others (1/3, ``Float('0.01')``) are their nearest float,
resp. their one-ulp enclosure (the rule of :mod:`followset.expr_ir`). No text of
the expressions (not even symbol names) reaches the source: arguments are
positional, every name comes from a fixed table.

Supported: ``+ - * /``, integer powers, ``sqrt`` (powers p/2), ``sin``, ``cos``,
``exp``, ``Abs``, ``pi``. Anything else raises ``ValueError`` naming the function.
"""

from __future__ import annotations

import math
from typing import Callable, Sequence

import numpy as np
import sympy as sp

from . import interval as ia
from .expr_ir import SUPPORTED_FUNCTIONS, Program, translate
from .interval.rounding import widen_down, widen_up

__all__ = ["compile_float", "compile_interval", "compile_float_program", "compile_interval_program",
           "SUPPORTED_FUNCTIONS"]

_CALLS = {"POWI": "pw", "SQRT": "sqrt", "SIN": "sin", "COS": "cos", "EXP": "exp", "ABS": "Abs"}


def _source(prog: Program) -> tuple[str, list]:
    """Python source of ``prog`` and its inexact constants (bound in the scope as ``_k<i>``).

    A node used once is written inline (as in the sympy tree: numpy temporaries are
    freed at once), one used more often is computed once into a variable. Each text
    carries its precedence (0 sum, 1 product, 2 negation, 3 atom) so that left folds
    need no parentheses and Python evaluates them in the IR's order.
    """
    uses, text, body, consts = prog.uses(), [], [], []

    def arg(i: int, prec: int) -> str:
        s, p = text[i]
        return s if p >= prec else f"({s})"

    for i, node in enumerate(prog.nodes):
        op, a, c = node.op, node.args, node.const
        if op == "INPUT":
            s, p = f"_a{node.n}", 3
        elif op == "CONST" and c.lo == c.hi:
            s, p = f"({c.lo!r})", 3
        elif op == "CONST":
            consts.append(c)
            s, p = f"_k{len(consts) - 1}", 3
        elif op == "PI":
            s, p = "PI", 3
        elif op == "ADD":
            s, p = f"{arg(a[0], 0)} + {arg(a[1], 1)}", 0
        elif op == "MUL":
            s, p = f"{arg(a[0], 1)} * {arg(a[1], 2)}", 1
        elif op == "NEG":
            s, p = f"-{arg(a[0], 3)}", 2
        else:
            s, p = f"{_CALLS[op]}({text[a[0]][0]}{f', {node.n}' if op == 'POWI' else ''})", 3
        if uses[i] > 1 and op not in ("INPUT", "CONST", "PI"):
            body.append(f"    _t{i} = {s}")
            s, p = f"_t{i}", 3
        text.append((s, p))
    head = f"def _compiled({', '.join(f'_a{k}' for k in range(prog.n_inputs))}):"
    return "\n".join([head, *body, f"    return ({', '.join(text[o][0] for o in prog.outputs)},)"]), consts


# ----------------------------------------------------------------- backends
def _float_ns(consts) -> dict:
    return {"pw": lambda x, n: x**n if n >= 0 else 1.0 / x ** (-n), "sqrt": np.sqrt, "sin": np.sin,
            "cos": np.cos, "exp": np.exp, "Abs": np.abs, "PI": math.pi,
            **{f"_k{k}": c.nearest for k, c in enumerate(consts)}}


def _exp_interval(x):
    x = ia.as_interval(x)
    with np.errstate(over="ignore"):
        e_lo, e_hi = np.exp(x.lo), np.exp(x.hi)
        # exp overflows to inf only for x > 709, and widening inf would give NaN: there
        # the lower bound is (a lower bound of) exp(709), the upper bound is inf
        lo = np.maximum(widen_down(np.where(np.isinf(e_lo), np.exp(709.0), e_lo)), 0.0)
        hi = np.where(np.isinf(e_hi), np.inf, widen_up(np.where(np.isinf(e_hi), 0.0, e_hi)))
    return ia.Interval(lo, hi)


def _interval_ns(consts) -> dict:
    return {"pw": ia.power, "sqrt": ia.sqrt, "sin": ia.sin, "cos": ia.cos, "exp": _exp_interval,
            "Abs": ia.absolute, "PI": ia.PI, **{f"_k{k}": ia.Interval(c.lo, c.hi) for k, c in enumerate(consts)}}


def _build(prog: Program, make_ns) -> Callable:
    src, consts = _source(prog)
    scope = make_ns(consts)
    exec(compile(src, "<followset.symbolic>", "exec"), scope)  # noqa: S102 - emitted from IR nodes only
    fn = scope["_compiled"]
    fn.__doc__ = src
    return fn


def compile_float(exprs: Sequence[sp.Expr], args: Sequence[sp.Symbol]) -> Callable:
    """f(*arrays) -> tuple of float arrays broadcast to the arguments' shape."""
    return compile_float_program(translate(exprs, args, owner="compile_float"))


def compile_float_program(prog: Program) -> Callable:
    """:func:`compile_float` of a program (:mod:`followset.expr_ir`: e.g. a :func:`~followset.expr_ir.gradient`)."""
    fn = _build(prog, _float_ns)

    def evaluate(*vals):
        shape = np.broadcast_shapes(*(np.shape(v) for v in vals))
        with np.errstate(divide="ignore", invalid="ignore"):
            out = fn(*vals)
        return tuple(np.broadcast_to(np.asarray(o, dtype=float), shape) for o in out)

    evaluate.source = fn.__doc__
    return evaluate


def compile_interval(exprs: Sequence[sp.Expr], args: Sequence[sp.Symbol]) -> Callable:
    """f(*Intervals-or-floats) -> tuple of Intervals enclosing the exact results."""
    return compile_interval_program(translate(exprs, args, owner="compile_interval"))


def compile_interval_program(prog: Program) -> Callable:
    """:func:`compile_interval` of a program (:mod:`followset.expr_ir`: e.g. a
    :func:`~followset.expr_ir.gradient`): Intervals enclosing the exact results of its nodes' real operations."""
    fn = _build(prog, _interval_ns)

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
