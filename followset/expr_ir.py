"""One translation of sympy expressions into the straight-line form every backend compiles.

The four compilers of field expressions (:mod:`followset.symbolic`: numpy floats
and intervals; :mod:`followset.tape`: float tape for numba;
:mod:`followset.interval.taylor`: interval Taylor-mode AD;
:mod:`followset.interval.scalar_codegen`: scalar intervals) all start from
:func:`translate`, the only code that walks sympy trees: CSE, nodes to ops,
constants to enclosures and the rejection of unsupported functions happen once.

A :class:`Program` lists :class:`Node` s in evaluation order (arguments are
earlier nodes; INPUT k is node k; one node per distinct subexpression). The op
set :data:`OPS` is the union of what the backends implement: INPUT (``n``),
CONST (``const``), PI, ADD and MUL (``args = (a, b)``), NEG, SQRT, SIN, COS,
EXP, ABS (``args = (a,)``), POWI (a**n, integer n ≠ 0; n < 0 is 1 / a**|n|).
No SUB or DIV: sympy has none (a − b is a + (−1)·b, a / b is a·b**−1). A sum
or product of n terms is a left fold of binary nodes in sympy's argument order
(the evaluation order, hence the rounding, the backends always had),
``(−1)·rest`` is NEG, a power p/2 is SQRT (then POWI p).

Constants (:class:`Const`: exact value, enclosure [lo, hi], nearest float; the
rounding is :mod:`followset.interval.rounding`'s):

* a rational p/q (any size) is exact (lo = hi) if it is a binary float, else
  [down(v), up(v)] around its nearest float v ([max float, inf] beyond the range);
* a ``Float`` is exact only if it is a binary float *and* the decimal it prints
  as (0.5, 2.0): sympy stores ``Float('0.1')`` like ``Float(0.1)``, so the text
  may have meant 1/10, and any other Float gets the one-ulp enclosure of its
  nearest float, which holds both readings;
* a bound constant (a parameter given a float) *is* that float: exact.

Rationals with a numerator or denominator beyond 2**53 are hidden from CSE as
opaque symbols: CSE would split p/q into factors (a huge integer times a tiny
power of 2) each wider than p/q, or outside the float range although p/q is not.

Programs are also transformed here, without sympy: :func:`compose` feeds one
program's outputs to another's inputs, :func:`gradient` differentiates a program
by forward mode (the mean-value forms' gradients: linear in the program's size,
where differentiating the sympy trees cost seconds per quantity).
"""

from __future__ import annotations

import dataclasses
import math
from fractions import Fraction
from typing import Collection, Mapping, Sequence

import sympy as sp

from .interval.rounding import down, up

__all__ = ["OPS", "ARITHMETIC_OPS", "SUPPORTED_FUNCTIONS", "Const", "Node", "Program", "constant", "translate",
           "compose", "gradient"]

#: the closed op set of the intermediate form
OPS = ("INPUT", "CONST", "PI", "ADD", "MUL", "NEG", "POWI", "SQRT", "SIN", "COS", "EXP", "ABS")
#: the ops of polynomial and rational expressions (the interval Taylor and scalar backends)
ARITHMETIC_OPS = ("INPUT", "CONST", "ADD", "MUL", "NEG", "POWI")
#: sympy function -> op (sqrt is sympy's power 1/2)
_FUNCTION_OPS = {"sin": "SIN", "cos": "COS", "exp": "EXP", "sqrt": "SQRT", "Abs": "ABS"}
SUPPORTED_FUNCTIONS = tuple(_FUNCTION_OPS)


@dataclasses.dataclass(frozen=True)
class Const:
    """A number: its exact value (a Float's binary value), an enclosure of the real it means, its nearest float."""

    value: Fraction
    lo: float          # lo <= the real number meant <= hi (infinite beyond the float range)
    hi: float
    nearest: float     # ±inf beyond the float range


@dataclasses.dataclass(frozen=True)
class Node:
    """``op`` of the nodes ``args``; ``n`` is INPUT's index or POWI's exponent, ``const`` CONST's value."""

    op: str
    args: tuple[int, ...] = ()
    n: int = 0
    const: Const | None = None


@dataclasses.dataclass(frozen=True)
class Program:
    """Straight-line code: ``nodes`` in evaluation order, ``outputs`` indexing them."""

    nodes: tuple[Node, ...]
    outputs: tuple[int, ...]
    n_inputs: int

    def uses(self) -> list[int]:
        """How many times each node is an argument or an output."""
        count = [0] * len(self.nodes)
        for i in [a for node in self.nodes for a in node.args] + list(self.outputs):
            count[i] += 1
        return count


def constant(e: sp.Expr, owner: str = "constant") -> Const:
    """The :class:`Const` of a sympy Integer, Rational or finite Float, by the module's rule."""
    if not (e.is_Rational or (e.is_Float and e.is_finite)):
        raise ValueError(f"{owner}: unsupported constant {e}: expected an integer, a rational or a finite float")
    r = sp.Rational(e)
    q = Fraction(int(r.p), int(r.q))
    try:
        v = float(q)  # int true division: correctly rounded, whatever the sizes
    except OverflowError:
        v = math.inf if q > 0 else -math.inf
    if math.isfinite(v) and Fraction(v) == q and (e.is_Rational or Fraction(repr(v)) == q):
        return Const(q, v, v, v)
    return Const(q, float(down(v)), float(up(v)), v)   # at ±inf: [max float, inf] (or its negative)


class _Builder:
    def __init__(self, owner: str, ops: Collection[str], finite: bool, inputs: tuple, bound: dict, shown: dict):
        self.owner, self.ops, self.finite = owner, ops, finite
        self.bound = bound         # symbol -> Const: bound parameters and hidden huge numbers
        self.shown = shown         # hidden symbol -> its number (for messages)
        self.nodes: list[Node] = []
        self.memo: dict = {}       # sympy node -> node: one node per distinct subexpression
        for k, s in enumerate(inputs):
            self.memo.setdefault(s, self.add("INPUT", n=k))

    def _show(self, e) -> str:
        return str(e.xreplace(self.shown))

    def _need(self, op: str | None, name: str, e) -> None:
        """The one place an unsupported function is rejected (``op`` None: no backend has it)."""
        if op is None or op not in self.ops:
            names = [f for f, o in _FUNCTION_OPS.items() if o in self.ops] or ["none (+ - * / and integer powers)"]
            raise ValueError(f"{self.owner}: unsupported function {name!r} in {self._show(e)}; "
                             f"supported: {', '.join(names)}")

    def add(self, op: str, args: tuple[int, ...] = (), n: int = 0, const: Const | None = None) -> int:
        self.nodes.append(Node(op, args, n, const))
        return len(self.nodes) - 1

    def const(self, e) -> int:
        c = self.bound[e] if e.is_Symbol else constant(e, self.owner)
        if self.finite and not (math.isfinite(c.lo) and math.isfinite(c.hi)):
            raise ValueError(f"{self.owner}: constant {self._show(e)} is outside the float range")
        return self.add("CONST", const=c)

    def expr(self, e) -> int:
        if e not in self.memo:
            self.memo[e] = self._expr(e)
        return self.memo[e]

    def _fold(self, op: str, args) -> int:
        r = self.expr(args[0])
        for a in args[1:]:
            r = self.add(op, (r, self.expr(a)))
        return r

    def _expr(self, e) -> int:
        if e.is_Symbol:
            if e in self.bound:
                return self.const(e)
            raise ValueError(f"{self.owner}: free symbol {e} is neither an input nor a bound constant")
        if e.is_Number:
            return self.const(e)
        if e is sp.pi:
            self._need("PI", "pi", e)
            return self.add("PI")
        if e is sp.E:        # sympy's atom for exp(1) (what exp of 1 evaluates to): computed as exp(1)
            self._need("EXP", "exp", e)
            return self.add("EXP", (self.const(sp.Integer(1)),))
        if e.is_Add:
            return self._fold("ADD", e.args)
        if e.is_Mul:
            coeff, rest = e.as_coeff_Mul()
            return self.add("NEG", (self.expr(rest),)) if coeff == -1 else self._fold("MUL", e.args)
        if e.is_Pow:
            base, ex = e.args
            if ex.is_Integer:
                return self.add("POWI", (self.expr(base),), int(ex))
            if ex.is_Rational and ex.q == 2:
                self._need("SQRT", "sqrt", e)
                s = self.add("SQRT", (self.expr(base),))
                return s if ex.p == 1 else self.add("POWI", (s,), int(ex.p))
            raise ValueError(f"{self.owner}: unsupported power: exponent {self._show(ex)} in {self._show(e)} "
                             "(integer and half-integer exponents only)")
        if isinstance(e, sp.Function):
            op = _FUNCTION_OPS.get(type(e).__name__)
            self._need(op, type(e).__name__, e)
            return self.add(op, (self.expr(e.args[0]),))
        raise ValueError(f"{self.owner}: unsupported expression node {type(e).__name__}: {self._show(e)}")


def translate(exprs: Sequence[sp.Expr], inputs: Sequence[sp.Symbol], constants: Mapping | None = None, *,
              ops: Collection[str] = OPS, finite_constants: bool = False, owner: str = "translate") -> Program:
    """The :class:`Program` computing ``exprs`` from ``inputs`` (after CSE).

    ``constants`` {symbol: float} binds parameters (exact CONST nodes). ``ops`` is the
    calling backend's op set: a node needing another op raises ``ValueError`` naming the
    sympy function; ``owner`` starts every message. ``finite_constants`` rejects
    constants outside the float range (backends whose constants must be finite).
    """
    inputs = tuple(inputs)
    if not all(isinstance(s, sp.Symbol) for s in inputs):
        raise ValueError(f"{owner}: inputs must be sympy symbols, got {inputs!r}")
    exprs = [sp.sympify(e) for e in exprs]
    bound = {}
    for s, v in (constants or {}).items():
        if not math.isfinite(float(v)):
            raise ValueError(f"{owner}: bound constant {s} = {v!r} must be a finite float")
        bound[s] = Const(Fraction(float(v)), float(v), float(v), float(v))
    taken = set(inputs).union(bound, *(e.free_symbols for e in exprs))
    huge = sorted({n for e in exprs for n in e.atoms(sp.Rational) if abs(n.p) > 2**53 or n.q > 2**53},
                  key=sp.default_sort_key)
    hidden = dict(zip(huge, sp.numbered_symbols("_k", exclude=taken)))
    exprs = [e.xreplace(hidden) for e in exprs] if hidden else exprs
    bound.update({s: constant(n) for n, s in hidden.items()})
    b = _Builder(owner, ops, finite_constants, inputs, bound, {s: n for n, s in hidden.items()})
    # no pre-optimizations: "basic" runs factor_terms over every tree, 60 % of a Loiter's compile time (26 of 43 s),
    # for enclosures of the same width (paper's west: INSIDE 3410 m² either way)
    reps, reduced = sp.cse(exprs, symbols=sp.numbered_symbols("_s", exclude=taken | set(bound)),
                           optimizations=None)
    for sym, val in reps:
        b.memo[sym] = b.expr(val)
    outputs = tuple(b.expr(r) for r in reduced)   # before the nodes are read: this adds nodes
    return Program(tuple(b.nodes), outputs, len(inputs))


# ------------------------------------------------------------------ program transformations
def _exact(v: float) -> Const:
    """A small integer or half as an exact constant (the derivative rules' coefficients)."""
    f = float(v)
    return Const(Fraction(f), f, f, f)


class _Emitter:
    """Nodes appended to a program, one node per distinct (op, args, n, const): the transformations' CSE."""

    def __init__(self, nodes: Sequence[Node]):
        self.nodes: list[Node] = list(nodes)
        self.memo: dict[Node, int] = {}
        for i, node in enumerate(self.nodes):
            self.memo.setdefault(node, i)

    def add(self, op: str, args: tuple[int, ...] = (), n: int = 0, const: Const | None = None) -> int:
        node = Node(op, tuple(args), n, const)
        i = self.memo.get(node)
        if i is None:
            self.nodes.append(node)
            i = self.memo[node] = len(self.nodes) - 1
        return i

    def const(self, v: float) -> int:
        return self.add("CONST", const=_exact(v))


def compose(outer: Program, inner: Program, n_direct: int) -> Program:
    """The program computing ``outer`` with its inputs 0 .. ``n_direct`` − 1 taken from ``inner``'s inputs of the
    same index and its input ``n_direct`` + k from ``inner``'s output k (so it has ``inner``'s inputs).

    The composition of the two functions, node for node the operations of evaluating ``inner`` and then
    ``outer`` on its results: the same bits in every backend. ``ValueError`` when the inputs do not match."""
    n_inner_in = inner.n_inputs
    if not (0 <= n_direct <= n_inner_in and outer.n_inputs == n_direct + len(inner.outputs)):
        raise ValueError(f"compose: the outer program takes {outer.n_inputs} inputs, not n_direct ({n_direct}) + the "
                         f"inner program's {len(inner.outputs)} outputs (inner inputs: {n_inner_in})")
    em = _Emitter(inner.nodes)
    inputs = {node.n: i for i, node in enumerate(inner.nodes) if node.op == "INPUT"}
    where: list[int] = []
    for node in outer.nodes:
        if node.op == "INPUT":
            where.append(inputs[node.n] if node.n < n_direct else inner.outputs[node.n - n_direct])
        else:
            where.append(em.add(node.op, tuple(where[a] for a in node.args), node.n, node.const))
    return Program(tuple(em.nodes), tuple(where[o] for o in outer.outputs), n_inner_in)


_ONE = -1     # the tangent of the input differentiated by: 1, kept symbolic (x·1 = x costs no node)


def gradient(prog: Program, wrt: Sequence[int] = (0, 1), owner: str = "gradient") -> Program:
    """The program of the partial derivatives of ``prog``'s outputs by its inputs ``wrt`` (forward mode), outputs
    in the order ∂out_0/∂x_wrt[0], ∂out_0/∂x_wrt[1], ..., ∂out_1/∂x_wrt[0], ... (sympy's
    ``[diff(e, v) for e in exprs for v in wrt]``), with the same inputs as ``prog``.

    Each node's derivative is the chain rule on its arguments' derivatives (structural zeros are dropped):
    (a + b)' = a' + b', (a·b)' = a·b' + a'·b, (−a)' = −a', (a^n)' = n·a^(n−1)·a', (√a)' = ½·(√a)^−1·a',
    sin' = cos·a', cos' = −sin·a', exp' = exp·a'. **Claim**: wherever every node of ``prog`` is differentiable
    (no √ of 0, no negative power of 0), each output of the new program is, in real arithmetic, the partial
    derivative of ``prog``'s function; an interval backend evaluating it over a box therefore encloses the
    derivative at every point of the box where that holds, like the interval extension of any formula of it.
    Where a node is not differentiable, the nodes computing its derivative divide by an interval holding 0
    (unbounded or NaN bounds: nothing is claimed there, as with the symbolic derivative). ABS has no rule:
    ``ValueError`` naming ``owner``."""
    em = _Emitter(prog.nodes)
    for w in wrt:
        if not (isinstance(w, int) and 0 <= w < prog.n_inputs):
            raise ValueError(f"{owner}: parameter 'wrt' must hold input indices in [0, {prog.n_inputs}), got {w!r}")

    def mul(a, b):                 # a·b, either a node, _ONE or None (0)
        if a is None or b is None:
            return None
        if a == _ONE:
            return b
        if b == _ONE:
            return a
        return em.add("MUL", (a, b))

    def add(a, b):
        if a is None:
            return b
        if b is None:
            return a
        return em.add("ADD", (em.const(1) if a == _ONE else a, em.const(1) if b == _ONE else b))

    def neg(a):
        if a is None:
            return None
        return em.const(-1) if a == _ONE else em.add("NEG", (a,))

    tangents = []
    for w in wrt:
        t: list = [None] * len(prog.nodes)
        for i, node in enumerate(prog.nodes):
            op, a = node.op, node.args
            if op == "INPUT":
                t[i] = _ONE if node.n == w else None
            elif op in ("CONST", "PI"):
                t[i] = None
            elif op == "ADD":
                t[i] = add(t[a[0]], t[a[1]])
            elif op == "MUL":
                t[i] = add(mul(a[0], t[a[1]]), mul(t[a[0]], a[1]))
            elif op == "NEG":
                t[i] = neg(t[a[0]])
            elif t[a[0]] is None:      # a function of a constant
                t[i] = None
            elif op == "POWI":
                n = node.n
                if n == 1:
                    t[i] = t[a[0]]
                else:
                    base = a[0] if n == 2 else em.add("POWI", (a[0],), n - 1)
                    t[i] = mul(em.add("MUL", (em.const(n), base)), t[a[0]])
            elif op == "SQRT":
                t[i] = mul(em.add("MUL", (em.const(0.5), em.add("POWI", (i,), -1))), t[a[0]])
            elif op == "SIN":
                t[i] = mul(em.add("COS", (a[0],)), t[a[0]])
            elif op == "COS":
                t[i] = neg(mul(em.add("SIN", (a[0],)), t[a[0]]))
            elif op == "EXP":
                t[i] = mul(i, t[a[0]])
            else:
                raise ValueError(f"{owner}: no derivative rule for {op} (the derivative of Abs is not a supported "
                                 f"function)")
        tangents.append(t)
    outputs = []
    for o in prog.outputs:
        for t in tangents:
            v = t[o]
            outputs.append(em.const(0) if v is None else em.const(1) if v == _ONE else v)
    return Program(tuple(em.nodes), tuple(outputs), prog.n_inputs)
