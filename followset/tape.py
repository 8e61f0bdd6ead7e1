"""Compile sympy expressions to a *tape*: straight-line float code that numba kernels evaluate.

The third backend of :mod:`followset.symbolic` (after numpy floats and
outward-rounded intervals), from the same expression tree: after common
subexpression elimination every node becomes one instruction
``(op, dst, a, b)`` on a register file. A tape is plain arrays, so one compiled,
cached kernel (:func:`eval_tape`) evaluates the fields of every map inside other
numba kernels (the shield's backup rollouts call Ψ, JΨ and HΨ thousands of
times per step) without compiling anything per field.

Registers 0 and 1 hold y1 and y2; field parameters are bound as constants when
the tape is built. Evaluation is float64 with the usual rounding (this is the
simulator's backend, not a rigorous one).
"""

from __future__ import annotations

import dataclasses
from typing import Sequence

import numba
import numpy as np
import sympy as sp

__all__ = ["Tape", "compile_tape", "eval_tape", "OPS"]

#: instruction set: name -> opcode (dst = op(r[a], r[b]); POWI's b is the integer exponent, CONST's a the constant)
OPS = {"CONST": 0, "ADD": 1, "SUB": 2, "MUL": 3, "DIV": 4, "NEG": 5, "POWI": 6, "SQRT": 7, "SIN": 8, "COS": 9,
       "EXP": 10, "ABS": 11}
_FUNCS = {"sin": "SIN", "cos": "COS", "exp": "EXP", "Abs": "ABS"}


# _nrt=False: takes arrays but allocates none, so a call does no reference counting
# (~100 ns per call saved in the shield's rollouts, which call these millions of times).
@numba.njit(cache=True, nogil=True, _nrt=False)
def eval_tape(code, consts, regs, outs, result):
    """Run ``code`` (n, 4) on ``regs`` (regs[0], regs[1] = y1, y2 set by the caller); result[k] = regs[outs[k]]."""
    for i in range(code.shape[0]):
        op, d, a, b = code[i, 0], code[i, 1], code[i, 2], code[i, 3]
        if op == 3:
            regs[d] = regs[a] * regs[b]
        elif op == 1:
            regs[d] = regs[a] + regs[b]
        elif op == 0:
            regs[d] = consts[a]
        elif op == 2:
            regs[d] = regs[a] - regs[b]
        elif op == 4:
            regs[d] = regs[a] / regs[b]
        elif op == 5:
            regs[d] = -regs[a]
        elif op == 6:
            x = regs[a]
            n = b if b >= 0 else -b
            p = 1.0
            for _ in range(n):
                p *= x
            regs[d] = p if b >= 0 else 1.0 / p
        elif op == 7:
            regs[d] = np.sqrt(regs[a])
        elif op == 8:
            regs[d] = np.sin(regs[a])
        elif op == 9:
            regs[d] = np.cos(regs[a])
        elif op == 10:
            regs[d] = np.exp(regs[a])
        else:
            regs[d] = abs(regs[a])
    for k in range(outs.shape[0]):
        result[k] = regs[outs[k]]


@numba.njit(cache=True, nogil=True)
def _eval_points(code, consts, n_regs, outs, y, out):
    regs = np.zeros(n_regs)
    res = np.empty(outs.shape[0])
    for i in range(y.shape[0]):
        regs[0] = y[i, 0]
        regs[1] = y[i, 1]
        eval_tape(code, consts, regs, outs, res)
        out[i] = res


@dataclasses.dataclass(frozen=True, eq=False)
class Tape:
    """A compiled list of outputs f_k(y1, y2): arrays for :func:`eval_tape`."""

    code: np.ndarray      # (n, 4) int64: op, dst, a, b
    consts: np.ndarray    # (c,) float64
    outs: np.ndarray      # (m,) int64: registers holding the outputs
    n_regs: int

    def __call__(self, y) -> np.ndarray:
        """Outputs (..., m) at points y (..., 2) (the numpy entry point, for tests and tools)."""
        y = np.asarray(y, dtype=float)
        if y.shape[-1:] != (2,):
            raise ValueError(f"Tape: y must have shape (..., 2), got {y.shape}")
        flat = np.ascontiguousarray(y.reshape(-1, 2))
        out = np.empty((flat.shape[0], len(self.outs)))
        _eval_points(self.code, self.consts, self.n_regs, self.outs, flat, out)
        return out.reshape(y.shape[:-1] + (len(self.outs),))


class _Emitter:
    def __init__(self, inputs: dict, constants: dict):
        self.code: list[tuple[int, int, int, int]] = []
        self.consts: list[float] = []
        self.reg: dict = dict(inputs)          # sympy node -> register
        self.n = max(inputs.values()) + 1
        self.constants = constants             # symbol -> float value (bound parameters)

    def _new(self, op: str, a: int = 0, b: int = 0) -> int:
        d = self.n
        self.n += 1
        self.code.append((OPS[op], d, a, b))
        return d

    def _const(self, v: float) -> int:
        self.consts.append(float(v))
        return self._new("CONST", len(self.consts) - 1)

    def _fold(self, op: str, regs: list[int]) -> int:
        r = regs[0]
        for q in regs[1:]:
            r = self._new(op, r, q)
        return r

    def emit(self, e) -> int:
        if e in self.reg:
            return self.reg[e]
        r = self._emit(e)
        self.reg[e] = r
        return r

    def _emit(self, e) -> int:
        if e.is_Symbol:
            if e in self.constants:
                return self._const(self.constants[e])
            raise ValueError(f"tape: free symbol {e} is neither an input nor a bound parameter")
        if e.is_Integer:
            n = int(e)
            if abs(n) > 2**53:
                raise ValueError(f"tape: integer constant {n} is too large to be exact")
            return self._const(float(n))
        if e.is_Rational:
            return self._const(int(e.p) / int(e.q))     # correctly rounded (Python int division)
        if e.is_Float:
            return self._const(float(e))
        if e is sp.pi:
            return self._const(np.pi)
        if e.is_Add:
            return self._fold("ADD", [self.emit(a) for a in e.args])
        if e.is_Mul:
            coeff, rest = e.as_coeff_Mul()
            if coeff == -1:
                return self._new("NEG", self.emit(rest))
            return self._fold("MUL", [self.emit(a) for a in e.args])
        if e.is_Pow:
            base, ex = e.args
            if ex.is_Integer:
                return self._new("POWI", self.emit(base), int(ex))
            if ex == sp.Rational(1, 2):
                return self._new("SQRT", self.emit(base))
            if ex.is_Rational and ex.q == 2:
                return self._new("POWI", self._new("SQRT", self.emit(base)), int(ex.p))
            raise ValueError(f"tape: unsupported power, exponent {ex} in {e}")
        name = type(e).__name__
        if name in _FUNCS:
            (arg,) = e.args
            return self._new(_FUNCS[name], self.emit(arg))
        raise ValueError(f"tape: unsupported expression node {name}: {e}")


def compile_tape(exprs: Sequence[sp.Expr], inputs: Sequence[sp.Symbol] = (), constants: dict | None = None) -> Tape:
    """Tape of ``exprs`` in the two ``inputs`` (registers 0, 1), ``constants`` {symbol: float} bound."""
    if len(inputs) != 2:
        raise ValueError(f"compile_tape: parameter 'inputs' must be two symbols (y1, y2), got {inputs!r}")
    exprs = [sp.sympify(e) for e in exprs]
    reps, reduced = sp.cse(exprs, symbols=sp.numbered_symbols("_t"), optimizations="basic")
    em = _Emitter({inputs[0]: 0, inputs[1]: 1}, dict(constants or {}))
    for sym, val in reps:
        em.reg[sym] = em.emit(val)
    outs = [em.emit(r) for r in reduced]
    code = np.array(em.code, dtype=np.int64).reshape(-1, 4)
    return Tape(code, np.array(em.consts, dtype=float), np.array(outs, dtype=np.int64), em.n)
