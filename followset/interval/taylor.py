"""Taylor-mode automatic differentiation of ẏ = Ψ(y) on intervals (numba, outward rounded).

The Taylor coefficients of the solution y(t) = Σ y_[k] t^k of ẏ = Ψ(y),
y(0) = y0, are f^[k](y0) = L^k_Ψ y / k!. Instead of building the symbolic Lie
derivatives (large rational expressions for rational fields) they are computed
by the classical recurrence

    y_[0] = y0,   y_[k+1] = Ψ(y)_[k] / (k + 1),

where Ψ(y)_[k], the k-th coefficient of the series of Ψ along the series of y,
is obtained from a short *tape* of Ψ (one instruction per node of the form of
:mod:`followset.expr_ir`, after CSE) by the series rules of + − × ÷, squaring and the
square root (s = √u: s_0 = √u_0, s_k = (u_k − Σ_{j=1}^{k−1} s_j s_{k−j}) / (2 s_0), from
u = s·s; domain u_0 > 0 over the box, else s and all its coefficients are the whole line). With
``grad`` the coefficients also carry their derivatives with respect to y0
(forward mode: ∂y_[k]/∂y0 = ∂f^[k]/∂y, the coefficients of the variational
equation).

Everything is evaluated in interval arithmetic over a box [y0]: every real
point y0 of the box satisfies each recurrence identity exactly, and every
interval operation below encloses its real result (one ulp outward after each
correctly rounded operation, :func:`.rounding.down_s` / :func:`.rounding.up_s`;
a NaN bound, an interval holding 0 in a denominator → the whole line). So each
returned interval holds f^[k](y0) (and its gradient) for every y0 in the box.

Supported nodes: + − ×, /, integer powers, half-integer powers u^{p/2} (SQRT, then
the integer power p: e.g. the constant-speed field v·Ψ/√(Ψ1² + Ψ2²) of
:class:`followset.fields.ConstantSpeed`), constants (enclosed by the rule of
:mod:`followset.expr_ir`: exact if binary floats, else one ulp outward; they must be
inside the float range) and bound parameters (floats taken as exact reals, as
everywhere in the interval engine). Anything else (sin, exp, abs, ...) raises
``ValueError`` so callers can fall back.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Sequence

import numba
import numpy as np
import sympy as sp

from ..expr_ir import ARITHMETIC_OPS, Node, translate
from .rounding import down_s, up_s

__all__ = ["TaylorTape", "compile_taylor_tape", "taylor_jets", "TAYLOR_OPS"]

#: opcodes: dst = op(r[a], r[b]); CONST: a = constant index; MULK: r[a] · constant b
TAYLOR_OPS = {"CONST": 0, "ADD": 1, "SUB": 2, "MUL": 3, "DIV": 4, "NEG": 5, "SQR": 6, "MULK": 7, "SQRT": 8}

_INF = np.inf


# ------------------------------------------------------------------ scalar interval kit (numba)
@numba.njit(inline="always", cache=True)
def _add(al, ah, bl, bh):
    lo = al + bl
    hi = ah + bh
    if lo != lo or hi != hi:
        return -_INF, _INF
    return down_s(lo), up_s(hi)


@numba.njit(inline="always", cache=True)
def _sub(al, ah, bl, bh):
    lo = al - bh
    hi = ah - bl
    if lo != lo or hi != hi:
        return -_INF, _INF
    return down_s(lo), up_s(hi)


@numba.njit(inline="always", cache=True)
def _mul(al, ah, bl, bh):
    p1 = al * bl
    p2 = al * bh
    p3 = ah * bl
    p4 = ah * bh
    if p1 != p1 or p2 != p2 or p3 != p3 or p4 != p4:
        return -_INF, _INF
    return down_s(min(min(p1, p2), min(p3, p4))), up_s(max(max(p1, p2), max(p3, p4)))


@numba.njit(inline="always", cache=True)
def _div(al, ah, bl, bh):
    if bl <= 0.0 <= bh or bl != bl or bh != bh:
        return -_INF, _INF
    q1 = al / bl
    q2 = al / bh
    q3 = ah / bl
    q4 = ah / bh
    if q1 != q1 or q2 != q2 or q3 != q3 or q4 != q4:
        return -_INF, _INF
    return down_s(min(min(q1, q2), min(q3, q4))), up_s(max(max(q1, q2), max(q3, q4)))


@numba.njit(inline="always", cache=True)
def _sqr(al, ah):
    if al != al or ah != ah:
        return -_INF, _INF
    a = abs(al)
    b = abs(ah)
    mag = a if a > b else b
    if al <= 0.0 <= ah:
        lo = 0.0
    else:
        mig = a if a < b else b
        lo = down_s(mig * mig)
        if lo < 0.0:
            lo = 0.0
    return lo, up_s(mag * mag)


@numba.njit(inline="always", cache=True)
def _sqrt_pos(al, ah):
    """√[al, ah] for al > 0 (the SQRT opcode's domain); otherwise (al ≤ 0, NaN) the whole line.

    math.sqrt is correctly rounded (IEEE 754), so one ulp outward encloses the real square root;
    the lower bound stays > 0 (√al ≥ 2^-537 > one ulp of it for any al > 0)."""
    if not (al > 0.0) or ah != ah:
        return -_INF, _INF
    return down_s(math.sqrt(al)), up_s(math.sqrt(ah))


@numba.njit(inline="always", cache=True)
def _twice(al, ah):
    return down_s(2.0 * al), up_s(2.0 * ah)


@numba.njit(inline="always", cache=True)
def _div_int(al, ah, n):
    """[al, ah] / n for an integer n ≥ 1 (exact float)."""
    return down_s(al / n), up_s(ah / n)


# ------------------------------------------------------------------ the kernel
_BLOCK = 128   # cells per block: the tape is interpreted once per block, the inner loops run over cells


# vector helpers on 1-D views (lo, hi arrays) of nb cells; d may not alias a or b
@numba.njit(inline="always", cache=True)
def _v_set_mul(dl, dh, al, ah, bl, bh, nb):
    for c in range(nb):
        dl[c], dh[c] = _mul(al[c], ah[c], bl[c], bh[c])


@numba.njit(inline="always", cache=True)
def _v_add_mul(dl, dh, al, ah, bl, bh, nb):
    for c in range(nb):
        pl, ph = _mul(al[c], ah[c], bl[c], bh[c])
        dl[c], dh[c] = _add(dl[c], dh[c], pl, ph)


@numba.njit(inline="always", cache=True)
def _v_sub_mul(dl, dh, al, ah, bl, bh, nb):
    for c in range(nb):
        pl, ph = _mul(al[c], ah[c], bl[c], bh[c])
        dl[c], dh[c] = _sub(dl[c], dh[c], pl, ph)


@numba.njit(inline="always", cache=True)
def _v_set_mul2(dl, dh, al, ah, bl, bh, nb):
    for c in range(nb):
        pl, ph = _mul(al[c], ah[c], bl[c], bh[c])
        dl[c], dh[c] = _twice(pl, ph)


@numba.njit(inline="always", cache=True)
def _v_add_mul2(dl, dh, al, ah, bl, bh, nb):
    for c in range(nb):
        pl, ph = _mul(al[c], ah[c], bl[c], bh[c])
        pl, ph = _twice(pl, ph)
        dl[c], dh[c] = _add(dl[c], dh[c], pl, ph)


@numba.njit(cache=True, nogil=True)
def _jets_block(code, clo, chi, out1, out2, order, ylo, yhi, c0, nb, grad, R, res):
    """One block of nb cells; R is (n_regs, order + 1, G, 2, _BLOCK): register, coefficient, value/∂, lo/hi."""
    G = 3 if grad else 1
    n_code = code.shape[0]
    for n in range(order + 1):
        if n == 0:
            for c in range(nb):
                R[0, 0, 0, 0, c] = ylo[c0 + c, 0]
                R[0, 0, 0, 1, c] = yhi[c0 + c, 0]
                R[1, 0, 0, 0, c] = ylo[c0 + c, 1]
                R[1, 0, 0, 1, c] = yhi[c0 + c, 1]
            if grad:
                R[0, 0, 1, :, :nb] = 1.0
                R[0, 0, 2, :, :nb] = 0.0
                R[1, 0, 1, :, :nb] = 0.0
                R[1, 0, 2, :, :nb] = 1.0
        else:
            for g in range(G):
                for i, o in ((0, out1), (1, out2)):
                    sl, sh = R[o, n - 1, g, 0], R[o, n - 1, g, 1]
                    dl, dh = R[i, n, g, 0], R[i, n, g, 1]
                    for c in range(nb):
                        dl[c], dh[c] = _div_int(sl[c], sh[c], n)
        for i in range(2):
            for g in range(G):
                for c in range(nb):
                    res[c0 + c, n, i, g, 0] = R[i, n, g, 0, c]
                    res[c0 + c, n, i, g, 1] = R[i, n, g, 1, c]
        if n == order:
            break
        for p in range(n_code):
            op = code[p, 0]
            d = code[p, 1]
            a = code[p, 2]
            b = code[p, 3]
            if op == 0:      # CONST
                R[d, n, :, :, :nb] = 0.0
                if n == 0:
                    R[d, 0, 0, 0, :nb] = clo[a]
                    R[d, 0, 0, 1, :nb] = chi[a]
            elif op == 1 or op == 2:    # ADD, SUB
                for g in range(G):
                    al, ah, bl, bh = R[a, n, g, 0], R[a, n, g, 1], R[b, n, g, 0], R[b, n, g, 1]
                    dl, dh = R[d, n, g, 0], R[d, n, g, 1]
                    if op == 1:
                        for c in range(nb):
                            dl[c], dh[c] = _add(al[c], ah[c], bl[c], bh[c])
                    else:
                        for c in range(nb):
                            dl[c], dh[c] = _sub(al[c], ah[c], bl[c], bh[c])
            elif op == 5:    # NEG
                for g in range(G):
                    al, ah = R[a, n, g, 0], R[a, n, g, 1]
                    dl, dh = R[d, n, g, 0], R[d, n, g, 1]
                    for c in range(nb):
                        dl[c] = -ah[c]
                        dh[c] = -al[c]
            elif op == 7:    # MULK: series times the constant interval b
                kl = clo[b]
                kh = chi[b]
                for g in range(G):
                    al, ah = R[a, n, g, 0], R[a, n, g, 1]
                    dl, dh = R[d, n, g, 0], R[d, n, g, 1]
                    for c in range(nb):
                        dl[c], dh[c] = _mul(al[c], ah[c], kl, kh)
            elif op == 3:    # MUL: c_n = Σ_i a_i b_{n−i};  ∂c_n = Σ_i ∂a_i b_{n−i} + a_i ∂b_{n−i}
                dl, dh = R[d, n, 0, 0], R[d, n, 0, 1]
                _v_set_mul(dl, dh, R[a, 0, 0, 0], R[a, 0, 0, 1], R[b, n, 0, 0], R[b, n, 0, 1], nb)
                for i in range(1, n + 1):
                    _v_add_mul(dl, dh, R[a, i, 0, 0], R[a, i, 0, 1], R[b, n - i, 0, 0], R[b, n - i, 0, 1], nb)
                for g in range(1, G):
                    dl, dh = R[d, n, g, 0], R[d, n, g, 1]
                    _v_set_mul(dl, dh, R[a, 0, g, 0], R[a, 0, g, 1], R[b, n, 0, 0], R[b, n, 0, 1], nb)
                    _v_add_mul(dl, dh, R[a, 0, 0, 0], R[a, 0, 0, 1], R[b, n, g, 0], R[b, n, g, 1], nb)
                    for i in range(1, n + 1):
                        _v_add_mul(dl, dh, R[a, i, g, 0], R[a, i, g, 1], R[b, n - i, 0, 0], R[b, n - i, 0, 1], nb)
                        _v_add_mul(dl, dh, R[a, i, 0, 0], R[a, i, 0, 1], R[b, n - i, g, 0], R[b, n - i, g, 1], nb)
            elif op == 6:    # SQR: c_n = 2 Σ_{i<n−i} a_i a_{n−i} (+ a_{n/2}² for even n);  ∂c_n = 2 Σ_i a_i ∂a_{n−i}
                dl, dh = R[d, n, 0, 0], R[d, n, 0, 1]
                first = True
                if n % 2 == 0:
                    ml, mh = R[a, n // 2, 0, 0], R[a, n // 2, 0, 1]
                    for c in range(nb):
                        dl[c], dh[c] = _sqr(ml[c], mh[c])
                    first = False
                for i in range((n + 1) // 2):
                    if first:
                        _v_set_mul2(dl, dh, R[a, i, 0, 0], R[a, i, 0, 1], R[a, n - i, 0, 0], R[a, n - i, 0, 1], nb)
                        first = False
                    else:
                        _v_add_mul2(dl, dh, R[a, i, 0, 0], R[a, i, 0, 1], R[a, n - i, 0, 0], R[a, n - i, 0, 1], nb)
                for g in range(1, G):
                    dl, dh = R[d, n, g, 0], R[d, n, g, 1]
                    _v_set_mul(dl, dh, R[a, 0, 0, 0], R[a, 0, 0, 1], R[a, n, g, 0], R[a, n, g, 1], nb)
                    for i in range(1, n + 1):
                        _v_add_mul(dl, dh, R[a, i, 0, 0], R[a, i, 0, 1], R[a, n - i, g, 0], R[a, n - i, g, 1], nb)
                    for c in range(nb):
                        dl[c], dh[c] = _twice(dl[c], dh[c])
            elif op == 8:    # SQRT: s = √a, s_0 = √a_0, s_n = (a_n − Σ_{j=1}^{n−1} s_j s_{n−j}) / (2 s_0)
                # (from a = s·s: a_n = 2 s_0 s_n + Σ_{j=1}^{n−1} s_j s_{n−j});  gradient, differentiating that:
                # ∂s_0 = ∂a_0 / (2 s_0),  ∂s_n = (∂a_n − 2 s_n ∂s_0 − Σ_{j=1}^{n−1} (∂s_j s_{n−j} + s_j ∂s_{n−j})) / (2 s_0).
                # Domain a_0 > 0 over the box (lower bound > 0): else s_0 is the whole line and so is every
                # s_n, ∂s_n (division by an interval holding 0).
                if n == 0:
                    dl, dh = R[d, 0, 0, 0], R[d, 0, 0, 1]
                    al, ah = R[a, 0, 0, 0], R[a, 0, 0, 1]
                    for c in range(nb):
                        dl[c], dh[c] = _sqrt_pos(al[c], ah[c])
                s0l, s0h = R[d, 0, 0, 0], R[d, 0, 0, 1]
                for g in range(G):
                    if n == 0 and g == 0:
                        continue
                    dl, dh = R[d, n, g, 0], R[d, n, g, 1]
                    dl[:nb] = R[a, n, g, 0, :nb]
                    dh[:nb] = R[a, n, g, 1, :nb]
                    for j in range(1, n):
                        _v_sub_mul(dl, dh, R[d, j, 0, 0], R[d, j, 0, 1], R[d, n - j, g, 0], R[d, n - j, g, 1], nb)
                        if g > 0:
                            _v_sub_mul(dl, dh, R[d, j, g, 0], R[d, j, g, 1], R[d, n - j, 0, 0], R[d, n - j, 0, 1],
                                       nb)
                    if g > 0 and n > 0:     # − 2 s_n ∂s_0
                        for c in range(nb):
                            pl, ph = _mul(R[d, n, 0, 0, c], R[d, n, 0, 1, c], R[d, 0, g, 0, c], R[d, 0, g, 1, c])
                            pl, ph = _twice(pl, ph)
                            dl[c], dh[c] = _sub(dl[c], dh[c], pl, ph)
                    for c in range(nb):
                        tl, th = _twice(s0l[c], s0h[c])
                        dl[c], dh[c] = _div(dl[c], dh[c], tl, th)
            else:            # DIV: c = a / b, c_n = (a_n − Σ_{i≥1} b_i c_{n−i}) / b_0
                b0l, b0h = R[b, 0, 0, 0], R[b, 0, 0, 1]
                for g in range(G):
                    # g > 0: ∂c_n = (∂a_n − Σ_{i≥1} (∂b_i c_{n−i} + b_i ∂c_{n−i}) − c_n ∂b_0) / b_0
                    dl, dh = R[d, n, g, 0], R[d, n, g, 1]
                    dl[:nb] = R[a, n, g, 0, :nb]
                    dh[:nb] = R[a, n, g, 1, :nb]
                    for i in range(1, n + 1):
                        if g > 0:
                            _v_sub_mul(dl, dh, R[b, i, g, 0], R[b, i, g, 1], R[d, n - i, 0, 0], R[d, n - i, 0, 1], nb)
                        _v_sub_mul(dl, dh, R[b, i, 0, 0], R[b, i, 0, 1], R[d, n - i, g, 0], R[d, n - i, g, 1], nb)
                    if g > 0:
                        _v_sub_mul(dl, dh, R[d, n, 0, 0], R[d, n, 0, 1], R[b, 0, g, 0], R[b, 0, g, 1], nb)
                    for c in range(nb):
                        dl[c], dh[c] = _div(dl[c], dh[c], b0l[c], b0h[c])


@numba.njit(cache=True, nogil=True)
def taylor_jets(code, clo, chi, n_regs, out1, out2, order, ylo, yhi, grad, res):
    """Coefficients y_[0..order] over the boxes [ylo, yhi] (N, 2), written to ``res``.

    ``res`` is (N, order + 1, 2, G, 2) with G = 3 if ``grad`` else 1:
    res[c, k, i, 0] = [lo, hi] of y_[k],i and res[c, k, i, 1 + v] = ∂y_[k],i/∂y0_v.
    """
    G = 3 if grad else 1
    N = ylo.shape[0]
    R = np.zeros((n_regs, order + 1, G, 2, _BLOCK))
    for c0 in range(0, N, _BLOCK):
        nb = min(_BLOCK, N - c0)
        _jets_block(code, clo, chi, out1, out2, order, ylo, yhi, c0, nb, grad, R, res)
    return res


# ------------------------------------------------------------------ IR -> tape
@dataclasses.dataclass(frozen=True, eq=False)
class TaylorTape:
    """Tape of Ψ = (out1, out2) for :func:`taylor_jets`; registers 0, 1 are y1, y2."""

    code: np.ndarray   # (n, 4) int64
    clo: np.ndarray    # (c,) constant lower bounds
    chi: np.ndarray    # (c,) constant upper bounds
    n_regs: int
    out1: int
    out2: int

    def jets(self, ylo: np.ndarray, yhi: np.ndarray, order: int, grad: bool) -> np.ndarray:
        """(N, order + 1, 2, G, 2) enclosures of y_[k] (and ∂y_[k]/∂y0) over the boxes (N, 2)."""
        ylo = np.ascontiguousarray(ylo, dtype=float)
        yhi = np.ascontiguousarray(yhi, dtype=float)
        res = np.empty((ylo.shape[0], order + 1, 2, 3 if grad else 1, 2))
        return taylor_jets(self.code, self.clo, self.chi, self.n_regs, self.out1, self.out2, int(order),
                           ylo, yhi, bool(grad), res)


class _Emitter:
    """IR nodes -> instructions; registers 0, 1 are the inputs, instruction i writes register i + 2."""

    def __init__(self):
        self.code: list[tuple[int, int, int, int]] = []
        self.clo: list[float] = []
        self.chi: list[float] = []
        self.kreg: dict = {}          # register -> constant index, for registers that are constants

    def new(self, op, a=0, b=0):
        self.code.append((TAYLOR_OPS[op], len(self.code) + 2, a, b))
        return len(self.code) + 1

    def const(self, lo, hi):
        self.clo.append(lo)
        self.chi.append(hi)
        d = self.new("CONST", len(self.clo) - 1)
        self.kreg[d] = len(self.clo) - 1
        return d

    def mul(self, a, b):
        if (a in self.kreg) != (b in self.kreg):       # one factor is a constant: MULK
            a, b = (b, a) if a in self.kreg else (a, b)
            return self.new("MULK", a, self.kreg[b])
        return self.new("MUL", a, b)

    def power(self, base, n):                          # by squaring
        if n == 1:
            return base
        sq = self.new("SQR", self.power(base, n // 2))
        return self.mul(sq, base) if n % 2 else sq

    def node(self, node: Node, reg: list[int]) -> int:
        op, a = node.op, [reg[i] for i in node.args]
        if op == "INPUT":
            return node.n
        if op == "CONST":
            return self.const(node.const.lo, node.const.hi)
        if op in ("ADD", "NEG"):
            return self.new(op, *a)
        if op == "MUL":
            return self.mul(*a)
        if op == "SQRT":                               # half-integer powers: SQRT, then POWI p (expr_ir)
            return self.new("SQRT", *a)
        p = self.power(a[0], abs(node.n))              # POWI, the last op translate admits here
        return p if node.n > 0 else self.new("DIV", self.const(1.0, 1.0), p)


def _signed_constants(exprs: list, constants: dict) -> tuple[list, dict]:
    """``exprs`` with each bound constant symbol replaced by a symbol of the same name that carries the
    sign of its value (positive / negative; 0 left alone), and the constants re-keyed to those symbols.

    The same real functions at the bound values. It lets sympy's CSE simplify √(c²) to c (not |c|, an op
    the tape has not): √((vΨ1)² + (vΨ2)²) of :class:`followset.fields.ConstantSpeed` becomes v·√(Ψ1² + Ψ2²)."""
    reps, out = {}, {}
    for sym, val in constants.items():
        v = float(val)
        if isinstance(sym, sp.Symbol) and v != 0.0:
            new = sp.Symbol(sym.name, positive=True) if v > 0 else sp.Symbol(sym.name, negative=True)
            reps[sym] = new
            out[new] = val
        else:
            out[sym] = val
    return [sp.sympify(e).xreplace(reps) for e in exprs], out


def compile_taylor_tape(exprs: Sequence[sp.Expr], inputs: Sequence[sp.Symbol],
                        constants: dict | None = None) -> TaylorTape:
    """Tape of the two components of Ψ in ``inputs`` (y1, y2), ``constants`` {symbol: float} bound.

    Domain: two sympy expressions built from + − × ÷, integer and half-integer powers, numbers and the
    bound constants (finite floats); anything else raises ``ValueError`` naming the node. With square
    roots the bound constants are given the sign of their value first (:func:`_signed_constants`)."""
    if len(exprs) != 2 or len(inputs) != 2:
        raise ValueError("compile_taylor_tape: expected two expressions in two inputs")
    exprs = [sp.sympify(e) for e in exprs]
    if any(not a.exp.is_Integer for e in exprs for a in e.atoms(sp.Pow)):
        # square roots only (rational fields keep exactly their tapes of before)
        exprs, constants = _signed_constants(exprs, dict(constants or {}))
    prog = translate(exprs, inputs, constants, ops=ARITHMETIC_OPS + ("SQRT",), finite_constants=True,
                     owner="compile_taylor_tape")
    em, reg = _Emitter(), []
    for node in prog.nodes:
        reg.append(em.node(node, reg))
    o1, o2 = (reg[o] for o in prog.outputs)
    return TaylorTape(np.array(em.code, dtype=np.int64).reshape(-1, 4), np.array(em.clo, float),
                      np.array(em.chi, float), len(em.code) + 2, int(o1), int(o2))
