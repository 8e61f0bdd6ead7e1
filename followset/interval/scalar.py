"""Interval operations on one (lo, hi) pair, for numba kernels: the rounding rule of :mod:`.rounding`
(one ulp outward after every correctly rounded operation, :func:`.rounding.down_s` / :func:`.rounding.up_s`)
applied to scalars.

Used by the batched engine's fused ufuncs (:mod:`.arith`) and the validated integrator's kernels
(:mod:`followset.validated`): one definition of each operation. All are ``inline="always"``: they compile into
their caller. NaN semantics are numpy's, named after the numpy function each mirrors.

Domains: any floats (±inf included). ``imul_s``: [0, 0] × an infinite interval is {0} (the NaN of 0·inf dropped);
``idiv_s``: a denominator holding 0, or a NaN bound, gives the whole line.
"""

from __future__ import annotations

import math

import numba

from .rounding import down_s, up_s

__all__ = ["nmax_s", "nmin_s", "fmin_s", "fmax_s", "iadd_s", "isub_s", "imul_s", "idiv_s"]

_JIT = dict(cache=True, nogil=True, error_model="numpy")


@numba.njit(inline="always", **_JIT)
def nmax_s(a, b):
    """np.maximum: NaN propagates from either side."""
    return a if (a >= b or a != a) else b


@numba.njit(inline="always", **_JIT)
def nmin_s(a, b):
    """np.minimum: NaN propagates from either side."""
    return a if (a <= b or a != a) else b


@numba.njit(inline="always", **_JIT)
def fmin_s(a, b):
    """np.fmin: a NaN operand is ignored."""
    if a != a:
        return b
    if b != b:
        return a
    return a if a <= b else b


@numba.njit(inline="always", **_JIT)
def fmax_s(a, b):
    """np.fmax: a NaN operand is ignored."""
    if a != a:
        return b
    if b != b:
        return a
    return a if a >= b else b


@numba.njit(inline="always", **_JIT)
def iadd_s(al, ah, bl, bh):
    return down_s(al + bl), up_s(ah + bh)


@numba.njit(inline="always", **_JIT)
def isub_s(al, ah, bl, bh):
    return down_s(al - bh), up_s(ah - bl)


@numba.njit(inline="always", **_JIT)
def imul_s(al, ah, bl, bh):
    p1 = al * bl
    p2 = al * bh
    p3 = ah * bl
    p4 = ah * bh
    lo = fmin_s(fmin_s(p1, p2), fmin_s(p3, p4))
    hi = fmax_s(fmax_s(p1, p2), fmax_s(p3, p4))
    if lo != lo:            # all four NaN: [0, 0] times an infinite interval is {0}
        lo = 0.0
    if hi != hi:
        hi = 0.0
    return down_s(lo), up_s(hi)


@numba.njit(inline="always", **_JIT)
def idiv_s(al, ah, bl, bh):
    q1 = al / bl
    q2 = al / bh
    q3 = ah / bl
    q4 = ah / bh
    lo = nmin_s(nmin_s(q1, q2), nmin_s(q3, q4))
    hi = nmax_s(nmax_s(q1, q2), nmax_s(q3, q4))
    if (bl <= 0.0 and bh >= 0.0) or lo != lo or hi != hi:
        return -math.inf, math.inf
    return down_s(lo), up_s(hi)
