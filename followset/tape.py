"""Compile sympy expressions to a *tape*: straight-line float code that numba kernels evaluate.

The third backend of :mod:`followset.symbolic` (after numpy floats and
outward-rounded intervals), from the same expression tree: every node of the
intermediate form of :mod:`followset.expr_ir` (after common subexpression
elimination) becomes one instruction ``(op, dst, a, b)`` on a register file,
constants their nearest floats. A tape is plain arrays, so one compiled,
cached kernel (:func:`eval_tape`) evaluates the fields of every map inside other
numba kernels (the shield's backup rollouts call Ψ, JΨ and HΨ thousands of
times per step) without compiling anything per field.

Registers 0 and 1 hold y1 and y2; field parameters are bound as constants when
the tape is built. Evaluation is float64 with the usual rounding (this is the
simulator's backend, not a rigorous one).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Sequence

import numba
import numpy as np
import sympy as sp

from .expr_ir import translate

__all__ = ["Tape", "compile_tape", "eval_tape", "OPS"]

#: instruction set: name -> opcode (dst = op(r[a], r[b]); POWI's b is the integer exponent, CONST's a the constant)
OPS = {"CONST": 0, "ADD": 1, "SUB": 2, "MUL": 3, "DIV": 4, "NEG": 5, "POWI": 6, "SQRT": 7, "SIN": 8, "COS": 9,
       "EXP": 10, "ABS": 11}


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


def compile_tape(exprs: Sequence[sp.Expr], inputs: Sequence[sp.Symbol] = (), constants: dict | None = None) -> Tape:
    """Tape of ``exprs`` in the two ``inputs`` (registers 0, 1), ``constants`` {symbol: float} bound."""
    if len(inputs) != 2:
        raise ValueError(f"compile_tape: parameter 'inputs' must be two symbols (y1, y2), got {inputs!r}")
    prog = translate(exprs, inputs, constants, owner="compile_tape")
    code: list[tuple[int, int, int, int]] = []
    consts: list[float] = []
    for d, node in enumerate(prog.nodes):   # node d writes register d (INPUT k is node k: register k)
        if node.op in ("CONST", "PI"):
            consts.append(math.pi if node.op == "PI" else node.const.nearest)
            code.append((OPS["CONST"], d, len(consts) - 1, 0))
        elif node.op != "INPUT":
            a, b = (*node.args, 0)[:2]
            code.append((OPS[node.op], d, a, node.n if node.op == "POWI" else b))
    return Tape(np.array(code, dtype=np.int64).reshape(-1, 4), np.array(consts, dtype=float),
                np.array(prog.outputs, dtype=np.int64), len(prog.nodes))
