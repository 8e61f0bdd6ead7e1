"""Field formulas read from text (map files, certificate manifests, ``--field``), never evaluated.

:func:`parse_formula` is a small recursive-descent parser that turns a formula
such as ``-(0.01*y1^2 - 1)*y2 - y1`` into a sympy expression. It looks at the
text only through the tokens below and builds the tree with sympy's own
arithmetic on sympy objects (the construction path ``sympy.sympify`` takes
after evaluating the text as Python, without the evaluating): for benign
input the tree equals what ``sympify(text, rational=True)`` returns, so the
strings stored in maps and certificates (``str(expr)``) do not change.
Anything outside the grammar is refused with a :class:`FormulaError` naming
the offending token and its column (1-based).

Grammar (Python's precedence and associativity; ``^`` is a synonym of ``**``)::

    formula  := expr END
    expr     := term (('+' | '-') term)*
    term     := unary (('*' | '/') unary)*
    unary    := ('+' | '-') unary | power            # -y1**2 is -(y1**2)
    power    := primary (('**' | '^') unary)?        # right associative: 2**3**2 is 2**9
    primary  := NUMBER | NAME | FUNCTION '(' expr ')' | '(' expr ')'
    NUMBER   := [0-9]+ ('.' [0-9]*)? EXP? | '.' [0-9]+ EXP?      EXP := [eE] [+-]? [0-9]+
    NAME     := a declared symbol (default y1, y2) | 'pi' | 'E'
    FUNCTION := sin | cos | exp | sqrt | Abs | abs

Numbers are exact: ``0.01`` is 1/100, ``1e-3`` is 1/1000 (no binary float is
involved). Functions are those the float, interval and tape backends compile
(:data:`followset.symbolic.SUPPORTED_FUNCTIONS`; the polynomial-only Taylor and
scalar interval backends refuse them, and their callers fall back); powers take a
constant integer or half-integer exponent (``y1**(3/2)``), as the backends do.

Limits, each refused with its own message: :data:`MAX_LENGTH` characters,
:data:`MAX_DEPTH` nested parentheses / signs / exponents, :data:`MAX_NODES`
tokens, integer exponents up to :data:`MAX_EXPONENT` in magnitude, numbers (literal
or computed, numerator and denominator) below 10**:data:`MAX_DIGITS`; no division
by zero, no square root of a negative number.

Round trip: ``parse_formula(str(e)) == e`` for every ``e`` that ``parse_formula``
returns (checked on every parse, so the guarantee cannot silently break; for the
rare tree sympy builds outside its own normal form, the result is the tree its
printed form reads back as).
"""

from __future__ import annotations

import logging
import re
from typing import Callable, Mapping

import sympy as sp

__all__ = ["FormulaError", "parse_formula", "FUNCTIONS", "CONSTANTS", "MAX_LENGTH", "MAX_DEPTH",
           "MAX_NODES", "MAX_EXPONENT", "MAX_DIGITS"]

log = logging.getLogger(__name__)

MAX_LENGTH = 2000      #: characters of formula text
MAX_DEPTH = 50         #: nested parentheses, function calls, prefix signs and exponents
MAX_NODES = 1000       #: numbers, names and operators in one formula
MAX_EXPONENT = 32      #: |n| of an integer exponent (and of n in a half-integer exponent n/2)
MAX_DIGITS = 100       #: decimal digits of a number (numerator and denominator), literal or computed

#: function names -> sympy constructors (all unary); ``abs`` is Python's spelling of ``Abs``
FUNCTIONS: dict[str, Callable[[sp.Expr], sp.Expr]] = {
    "sin": sp.sin, "cos": sp.cos, "exp": sp.exp, "sqrt": sp.sqrt, "Abs": sp.Abs, "abs": sp.Abs,
}
#: named constants (``E`` is how sympy prints exp(1))
CONSTANTS: dict[str, sp.Expr] = {"pi": sp.pi, "E": sp.E}

_DEFAULT_SYMBOLS = {"y1": sp.Symbol("y1", real=True), "y2": sp.Symbol("y2", real=True)}
_NUMBER_LIMIT = 10**MAX_DIGITS
_SPACE = " \t\r\n"
# ASCII only on purpose: [0-9] and [A-Za-z_] (\d and \w would admit other scripts' digits and letters)
_TOKEN = re.compile(r"""
    (?P<number>(?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)(?:[eE][+-]?[0-9]+)?)
  | (?P<name>[A-Za-z_][A-Za-z0-9_]*)
  | (?P<op>\*\*|[-+*/^()])
""", re.VERBOSE)
_NUMBER_PARTS = re.compile(r"([0-9]*)(?:\.([0-9]*))?(?:[eE]([+-]?[0-9]+))?$")


class FormulaError(ValueError):
    """A formula that is refused: outside the grammar, over a limit, or not a finite real expression."""


def _show(text: str, n: int = 40) -> str:
    """repr of (the start of) an offending token: messages stay short whatever the input."""
    return repr(text if len(text) <= n else text[:n] + "...")


class _Parser:
    def __init__(self, text: str, symbols: Mapping[str, sp.Symbol], where: str):
        self.symbols = symbols
        self.prefix = f"{where}: " if where else ""
        self.tokens = self._tokenize(text)
        self.i = 0
        self.depth = 0

    # ----------------------------------------------------------- helpers
    def error(self, msg: str) -> FormulaError:
        return FormulaError(self.prefix + msg)

    def _names_hint(self) -> str:
        return (f"allowed names: {', '.join([*self.symbols, *CONSTANTS])}; "
                f"functions: {', '.join(FUNCTIONS)}")

    def _tokenize(self, text: str) -> list[tuple[str, str, int]]:
        """(kind, text, column) tokens, ending with ('end', '', column) or, at the first character
        outside the grammar, ('bad', char, column): the parser reports problems in reading order."""
        out, pos, n = [], 0, len(text)
        while pos < n:
            if text[pos] in _SPACE:
                pos += 1
                continue
            m = _TOKEN.match(text, pos)
            if m is None:
                out.append(("bad", text[pos], pos + 1))
                return out
            out.append((m.lastgroup, m.group(), pos + 1))
            if len(out) > MAX_NODES:
                raise self.error(f"more than {MAX_NODES} tokens (limit MAX_NODES)")
            pos = m.end()
        out.append(("end", "", n + 1))
        return out

    def peek(self) -> tuple[str, str, int]:
        return self.tokens[self.i]

    def take(self) -> tuple[str, str, int]:
        tok = self.tokens[self.i]
        self.i += 1
        return tok

    def unexpected(self, tok) -> FormulaError:
        kind, s, col = tok
        if kind == "end":
            return self.error(f"unexpected end of formula at column {col}")
        if kind == "name":
            return self.error(f"unexpected name {_show(s)} at column {col}; {self._names_hint()}")
        if kind == "bad":
            return self.error(f"unexpected character {s!r} (U+{ord(s):04X}) at column {col}; formulas use "
                              f"numbers, + - * / ^ ** ( ) and {self._names_hint()}")
        return self.error(f"unexpected {_show(s)} at column {col}")

    def enter(self, col: int):
        self.depth += 1
        if self.depth > MAX_DEPTH:
            raise self.error(f"nested deeper than {MAX_DEPTH} levels at column {col} "
                             f"(limit MAX_DEPTH)")

    def checked(self, e: sp.Expr, col: int) -> sp.Expr:
        """``e`` after checking its numbers' size (those a power could grow: ``e`` and its arguments)."""
        for a in (e, *e.args):
            if a.is_Rational and (abs(a.p) >= _NUMBER_LIMIT or a.q >= _NUMBER_LIMIT):
                raise self.error(f"number with more than {MAX_DIGITS} digits at column {col} "
                                 f"(limit MAX_DIGITS)")
        return e

    # ----------------------------------------------------------- grammar
    def parse(self) -> sp.Expr:
        e = self.expr()
        tok = self.peek()
        if tok[0] != "end":
            raise self.unexpected(tok)
        return e

    def expr(self) -> sp.Expr:
        e = self.term()
        while self.peek()[1] in ("+", "-") and self.peek()[0] == "op":
            _, op, col = self.take()
            rhs = self.term()
            e = self.checked(e + rhs if op == "+" else e - rhs, col)
        return e

    def term(self) -> sp.Expr:
        e = self.unary()
        while self.peek()[1] in ("*", "/") and self.peek()[0] == "op":
            _, op, col = self.take()
            rhs = self.unary()
            if op == "/" and rhs.is_zero:
                raise self.error(f"division by zero at column {col}")
            e = self.checked(e * rhs if op == "*" else e / rhs, col)
        return e

    def unary(self) -> sp.Expr:
        kind, s, col = self.peek()
        if kind == "op" and s in ("+", "-"):
            self.take()
            self.enter(col)
            e = self.unary()
            self.depth -= 1
            return e if s == "+" else self.checked(-e, col)
        return self.power()

    def power(self) -> sp.Expr:
        base = self.primary()
        kind, s, col = self.peek()
        if kind != "op" or s not in ("**", "^"):
            return base
        self.take()
        self.enter(col)
        ex = self.unary()
        self.depth -= 1
        return self.pow(base, ex, col)

    def pow(self, base: sp.Expr, ex: sp.Expr, col: int) -> sp.Expr:
        """base**ex, exponent checked *before* sympy computes anything (9^9^9^9 stops at 9^387420489)."""
        if not ex.is_Rational or ex.q not in (1, 2):
            raise self.error(f"exponent at column {col} must be a constant integer or half-integer "
                             f"(n or n/2), got {_show(str(ex))}")
        if abs(ex.p) > MAX_EXPONENT * ex.q:
            raise self.error(f"exponent {ex} at column {col} is larger than {MAX_EXPONENT} in magnitude "
                             f"(limit MAX_EXPONENT)")
        if ex.is_negative and base.is_zero:
            raise self.error(f"division by zero at column {col} (0 to the power {ex})")
        if ex.q == 2 and base.is_number and base.is_negative:
            raise self.error(f"square root of a negative number at column {col}")
        return self.checked(base**ex, col)

    def primary(self) -> sp.Expr:
        tok = self.take()
        kind, s, col = tok
        if kind == "number":
            return self.number(s, col)
        if kind == "op" and s == "(":
            return self.group(col)
        if kind == "name":
            if s in FUNCTIONS:
                nxt = self.take()
                if nxt[1] != "(" or nxt[0] != "op":
                    raise self.error(f"expected '(' after function {s!r} at column {nxt[2]}")
                arg = self.group(nxt[2])
                if FUNCTIONS[s] is sp.sqrt:       # sqrt(x) is x**(1/2): same checks as a power
                    return self.pow(arg, sp.S.Half, col)
                return self.checked(FUNCTIONS[s](arg), col)
            if s in self.symbols:
                return self.symbols[s]
            if s in CONSTANTS:
                return CONSTANTS[s]
        raise self.unexpected(tok)

    def group(self, col: int) -> sp.Expr:
        """The rest of '(' expr ')' (the '(' at ``col`` is taken)."""
        self.enter(col)
        e = self.expr()
        tok = self.take()
        if tok[0] != "op" or tok[1] != ")":
            if tok[0] == "end":
                raise self.error(f"missing ')' for the '(' at column {col}")
            raise self.unexpected(tok)
        self.depth -= 1
        return e

    def number(self, s: str, col: int) -> sp.Rational:
        """Exact value of a decimal literal; sizes are checked before any big power of ten is formed."""
        whole, frac, exp = _NUMBER_PARTS.match(s).groups()
        frac, exp = frac or "", exp or "0"
        shift = int(exp) - len(frac) if len(exp) <= 6 else None     # (int() of a huge exponent is slow)
        if len((whole + frac).lstrip("0")) > MAX_DIGITS or shift is None or abs(shift) > 2 * MAX_DIGITS:
            raise self.error(f"number {_show(s)} at column {col} has too many digits or too large an "
                             f"exponent (limit MAX_DIGITS = {MAX_DIGITS})")
        mant = sp.Integer(int(whole + frac or "0"))
        value = mant * sp.Integer(10) ** shift       # exact: a Rational for shift < 0
        return self.checked(value, col)


def _parse(text: str, symbols: Mapping[str, sp.Symbol], where: str) -> sp.Expr:
    prefix = f"{where}: " if where else ""
    if not isinstance(text, str):
        raise FormulaError(f"{prefix}expected a formula string, got {type(text).__name__}")
    if len(text) > MAX_LENGTH:
        raise FormulaError(f"{prefix}text is {len(text)} characters long, more than {MAX_LENGTH} "
                           f"(limit MAX_LENGTH)")
    if not text.strip(_SPACE):
        raise FormulaError(f"{prefix}empty formula")
    return _Parser(text, symbols, where).parse()


def parse_formula(text: str, symbols: Mapping[str, sp.Symbol] | None = None, *,
                  where: str = "formula") -> sp.Expr:
    """The sympy expression of ``text`` (grammar in the module docstring); never evaluates the text.

    ``symbols`` maps the allowed variable names to sympy symbols of that name
    (default: ``y1``, ``y2``, real). ``where`` prefixes error messages (e.g. ``"psi1"``).
    Raises :class:`FormulaError` naming the offending token and column. The result
    ``e`` satisfies ``parse_formula(str(e), symbols) == e``.
    """
    symbols = _DEFAULT_SYMBOLS if symbols is None else dict(symbols)
    for name, sym in symbols.items():
        if not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", name) or name in FUNCTIONS or name in CONSTANTS:
            raise ValueError(f"parse_formula: parameter 'symbols': {name!r} is not a usable variable name")
        if not isinstance(sym, sp.Symbol) or sym.name != name:   # (else str() would not read back)
            raise ValueError(f"parse_formula: parameter 'symbols': {name!r} must map to a sympy Symbol "
                             f"named {name!r}, got {sym!r}")
    expr = _parse(text, symbols, where)
    # What the code stores is str(expr) (sympy's printer): it must read back to the same tree. It may
    # not: sympy may combine powers or grow numbers past the limits ((y1^16)^4 is y1**64), and a few
    # trees are not in sympy's normal form (Abs(Abs(y1**-3)) prints as 1/(y1**2*Abs(Abs(y1))), which
    # reads back as 1/(y1**2*Abs(y1))). Then the tree read back is the result, if it is a fixed point.
    prefix = f"{where}: " if where else ""
    for _ in range(2):
        printed = str(expr)
        if printed == text:
            return expr
        try:
            again = _parse(printed, symbols, "")
        except FormulaError as exc:
            raise FormulaError(f"{prefix}the formula simplifies to {_show(printed, 80)}, which is refused: "
                               f"{exc}") from None
        if again == expr:
            return expr
        log.debug("formula %r prints as %r, which reads back as %r", text, printed, again)
        expr, text = again, printed
    raise FormulaError(f"{prefix}the formula simplifies to {_show(str(expr), 80)}, which does not read back "
                       f"exactly")
