"""Compile sympy expressions to a *tape*: straight-line float code that numba kernels evaluate.

The third backend of :mod:`followset.symbolic` (after numpy floats and
outward-rounded intervals), from the same expression tree: every node of the
intermediate form of :mod:`followset.expr_ir` (after common subexpression
elimination) becomes one instruction ``(op, dst, a, b)`` on a register file,
constants their nearest floats. A tape is plain arrays, so one compiled,
cached kernel (:func:`eval_tape`) evaluates the fields of every map inside other
numba kernels (the shield's backup rollouts call Ψ, JΨ and HΨ thousands of
times per step) without compiling anything per field.

:func:`native_tape` compiles a tape's instructions to straight-line machine code (a numba ``cfunc``, one
per tape *structure*: the constants stay run-time data), the same IEEE operations in the same order as
:func:`eval_tape`, so the same bits, 8-16x faster (the interpreter pays a branch chain per instruction).
Kernels call it by its address (:func:`native_address`, an int64 through :func:`call_native`), so the
kernel itself is compiled once for all fields and cached, and a call into the kernel unboxes an integer,
not a function object (numba's first-class function values cost ~10 µs to unbox on every call).

Registers 0 and 1 hold y1 and y2; field parameters are bound as constants when
the tape is built. Evaluation is float64 with the usual rounding (this is the
simulator's backend, not a rigorous one) and IEEE semantics (numba's
``error_model="numpy"``): a division by zero gives ±inf or NaN, which the
callers test, instead of raising inside a kernel.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Sequence

import numba
import numpy as np
import sympy as sp
from llvmlite import ir
from numba.core import types as nbtypes
from numba.extending import intrinsic

from .expr_ir import translate

__all__ = ["Tape", "compile_tape", "eval_tape", "native_tape", "native_address", "call_native", "eval_native",
           "NATIVE_SIGNATURE", "OPS"]

#: instruction set: name -> opcode (dst = op(r[a], r[b]); POWI's b is the integer exponent, CONST's a the constant)
OPS = {"CONST": 0, "ADD": 1, "SUB": 2, "MUL": 3, "DIV": 4, "NEG": 5, "POWI": 6, "SQRT": 7, "SIN": 8, "COS": 9,
       "EXP": 10, "ABS": 11}


# _nrt=False: takes arrays but allocates none, so a call does no reference counting
# (~100 ns per call saved in the shield's rollouts, which call these millions of times).
@numba.njit(cache=True, nogil=True, _nrt=False, error_model="numpy")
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


@numba.njit(cache=True, nogil=True, error_model="numpy")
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


#: the C signature of :func:`native_tape` functions: (y1, y2, consts, n_consts, out, n_out) -> ok (1) or 0
#: (0: ``n_consts`` or ``n_out`` too small for this tape; nothing is read or written then)
NATIVE_SIGNATURE = numba.types.int64(numba.types.float64, numba.types.float64,
                                     numba.types.CPointer(numba.types.float64), numba.types.int64,
                                     numba.types.CPointer(numba.types.float64), numba.types.int64)

_NATIVE: dict = {}       # tape structure (code, outs) -> compiled cfunc, per process


def _native_source(code: np.ndarray, n_consts: int, outs: np.ndarray) -> str:
    """The Python source of :func:`native_tape`'s function: one line per instruction of :func:`eval_tape`.

    Only op templates and integer register / constant indices go into the text (the tape's arrays are
    int64); no value or name from a field. Refuses (ValueError) a tape that reads a register before any
    instruction writes it, a constant beyond ``n_consts`` or an unknown opcode.
    """
    code = np.asarray(code, dtype=np.int64).reshape(-1, 4)
    written = {0, 1}                                     # y1, y2
    lines = ["def f(y0, y1, c, n_consts, out, n_out):",
             f"    if n_consts < {n_consts} or n_out < {len(outs)}:",
             "        return 0",
             "    r0 = y0",
             "    r1 = y1"]
    unary = {5: "-r{a}", 7: "np.sqrt(r{a})", 8: "np.sin(r{a})", 9: "np.cos(r{a})", 10: "np.exp(r{a})",
             11: "abs(r{a})"}
    binary = {1: "r{a} + r{b}", 2: "r{a} - r{b}", 3: "r{a} * r{b}", 4: "r{a} / r{b}"}
    for i, (op, d, a, b) in enumerate(code.tolist()):
        reads = [] if op == 0 else [a] + ([b] if op in binary else [])
        if any(r not in written for r in reads) or d < 0 or (op == 0 and not 0 <= a < n_consts):
            raise ValueError(f"native_tape: instruction {i} {(op, d, a, b)} reads an unwritten register or a "
                             f"constant beyond the {n_consts} of the tape")
        if op == 0:
            expr = f"c[{a}]"
        elif op in binary:
            expr = binary[op].format(a=a, b=b)
        elif op == 6:                                    # eval_tape's loop: p = 1.0, p *= x |b| times
            prod = "1.0" + f" * r{a}" * abs(b)
            expr = prod if b >= 0 else f"1.0 / ({prod})"
        elif op in unary:
            expr = unary[op].format(a=a)
        else:
            raise ValueError(f"native_tape: instruction {i} has unknown opcode {op}")
        lines.append(f"    r{d} = {expr}")
        written.add(d)
    for k, r in enumerate(np.asarray(outs, dtype=np.int64).tolist()):
        if r not in written:
            raise ValueError(f"native_tape: output {k} reads register {r}, which no instruction writes")
        lines.append(f"    out[{k}] = r{r}")
    lines.append("    return 1")
    return "\n".join(lines) + "\n"


def native_tape(tape: Tape):
    """The compiled straight-line form of ``tape``: a numba ``cfunc`` of :data:`NATIVE_SIGNATURE`.

    Call it from a kernel as ``call_native(native_address(tape), y1, y2, tape.consts, out)`` with ``out`` of at
    least ``len(tape.outs)`` floats: out[k] is :func:`eval_tape`'s result k, bit for bit (the same float
    operations in the same order; numba compiles without fast-math).
    Compiled once per process and tape structure (instructions and outputs; ~0.2 s), so fields that differ
    only in their constants (e.g. loiters of one family) share it.
    """
    return _native(tape.code, tape.outs, len(tape.consts))


def native_address(tape: Tape) -> int:
    """The machine address of :func:`native_tape` (tape), for :func:`call_native`. Valid for the life of the
    process (compiled functions are kept in a per-process cache and never freed); meaningless in another
    process: never store it in anything that is pickled without rebuilding it there."""
    return int(native_tape(tape).address)


@intrinsic
def call_native(typingctx, address, y1, y2, consts, out):
    """In a kernel: ok = call_native(address, y1, y2, consts, out) calls the :func:`native_tape` function at
    ``address`` (:func:`native_address`) on the float64 C arrays ``consts`` (the tape's constants) and
    ``out`` (its outputs), passing their lengths, which the function checks (0: too short, nothing done)."""
    def c_float_vector(t):
        return isinstance(t, nbtypes.Array) and t.dtype == nbtypes.float64 and t.ndim == 1 and t.layout == "C"
    if not (address == nbtypes.int64 and c_float_vector(consts) and c_float_vector(out)):
        return None                                      # numba then reports no matching signature
    sig = nbtypes.int64(address, nbtypes.float64, nbtypes.float64, consts, out)

    def codegen(context, builder, signature, args):
        addr, a, b, c_val, o_val = args
        c_arr = context.make_array(signature.args[3])(context, builder, c_val)
        o_arr = context.make_array(signature.args[4])(context, builder, o_val)
        fnty = ir.FunctionType(context.get_value_type(NATIVE_SIGNATURE.return_type),
                               [context.get_value_type(t) for t in NATIVE_SIGNATURE.args])
        fn = builder.inttoptr(addr, fnty.as_pointer())
        return builder.call(fn, [a, b, c_arr.data, builder.extract_value(c_arr.shape, 0), o_arr.data,
                                 builder.extract_value(o_arr.shape, 0)])
    return sig, codegen


def _native(code, outs, n_consts: int):
    code = np.ascontiguousarray(code, dtype=np.int64)
    outs = np.ascontiguousarray(outs, dtype=np.int64)
    key = (code.tobytes(), outs.tobytes(), int(n_consts))
    fn = _NATIVE.get(key)
    if fn is None:
        namespace = {"np": np}
        exec(compile(_native_source(code, int(n_consts), outs), "<native_tape>", "exec"), namespace)
        fn = _NATIVE[key] = numba.cfunc(NATIVE_SIGNATURE, nopython=True, error_model="numpy")(namespace["f"])
    return fn


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _eval_points_native(address, consts, y, out):
    res = np.empty(out.shape[1])
    for i in range(y.shape[0]):
        if call_native(address, y[i, 0], y[i, 1], consts, res) == 0:
            return False
        out[i] = res
    return True


def eval_native(tape: Tape, y) -> np.ndarray:
    """Outputs (..., m) of ``tape`` at points y (..., 2) through :func:`native_tape` (what the shield's kernels
    evaluate; for tests and tools: the same values as ``tape(y)``, bit for bit)."""
    y = np.asarray(y, dtype=float)
    if y.shape[-1:] != (2,):
        raise ValueError(f"eval_native: y must have shape (..., 2), got {y.shape}")
    flat = np.ascontiguousarray(y.reshape(-1, 2))
    out = np.empty((flat.shape[0], len(tape.outs)))
    if not _eval_points_native(native_address(tape), np.ascontiguousarray(tape.consts, dtype=float), flat, out):
        raise ValueError("eval_native: the tape's constants or outputs do not match its compiled form")
    return out.reshape(y.shape[:-1] + (len(tape.outs),))
