"""All directed rounding of the interval engine lives here.

Every bound produced by :mod:`followset.interval.arith` passes through one of
these functions, so the soundness argument is local: an IEEE-754 operation that
is *correctly rounded* (``+ - * /`` and ``sqrt``) is off by at most half an ulp
from the real result, and moving the float one ulp outward (``np.nextafter``)
gives a bound that encloses the real result. Library functions that are not
correctly rounded (``sin``, ``cos``) are widened by :data:`LIBM_ULPS` ulps:
glibc documents errors below 1-2 ulp for them on binary64, we keep margin.

Domain: any float array. ``down(-inf) == -inf`` and ``up(inf) == inf``; NaN
stays NaN (callers never feed NaN: inputs are validated at the API boundary).
"""

from __future__ import annotations

import numpy as np

__all__ = ["down", "up", "widen_down", "widen_up", "LIBM_ULPS", "down_s", "up_s"]

_NEG_INF = -np.inf
_POS_INF = np.inf

#: outward widening, in ulps, of results of non-correctly-rounded libm calls
LIBM_ULPS = 4


def down(x):
    """Largest float strictly below ``x``: a lower bound for a correctly rounded result."""
    if _fast(x):
        return _step_array(x, -1)
    return np.nextafter(x, _NEG_INF)


def up(x):
    """Smallest float strictly above ``x``: an upper bound for a correctly rounded result."""
    if _fast(x):
        return _step_array(x, 1)
    return np.nextafter(x, _POS_INF)


def widen_down(x, ulps: int = LIBM_ULPS):
    """Lower bound for a libm result ``x`` accurate to fewer than ``ulps`` ulps."""
    x = np.asarray(x, dtype=float)
    return down(x - ulps * np.abs(np.spacing(x)))


def widen_up(x, ulps: int = LIBM_ULPS):
    """Upper bound for a libm result ``x`` accurate to fewer than ``ulps`` ulps."""
    x = np.asarray(x, dtype=float)
    return up(x + ulps * np.abs(np.spacing(x)))


# ------------------------------------------------------------------ fast exact nextafter
# ``np.nextafter`` calls libm once per element (~10 ns); on binary64 the next float
# is the neighbouring bit pattern, so the same results (bit for bit, including
# ±0, subnormals, ±inf and NaN) come from an integer ±1 on the bits, ~20x faster.
# :func:`down`/:func:`up` use it for float64 arrays of some size (the interval
# engine's hot path; a strided view, e.g. a column of a stacked array, is copied
# to contiguous memory first: ~1 ns an element against nextafter's ~10, and the
# tail proof's cell checks pass 73 M strided elements per 6000 cells); everything
# else still goes through np.nextafter.
# ``tests/test_viability_speed_equivalence.py`` checks the equality with np.nextafter.
import numba as _numba  # noqa: E402
from llvmlite import ir as _ir  # noqa: E402
from numba.core import types as _types  # noqa: E402
from numba.extending import intrinsic as _intrinsic  # noqa: E402

_FAST_MIN_SIZE = 64
_TINY = 5e-324            # smallest positive subnormal


def _fast(x) -> bool:
    return type(x) is np.ndarray and x.dtype == np.float64 and x.size >= _FAST_MIN_SIZE


@_intrinsic
def _f2i(typingctx, x):
    """Reinterpret a float64's bits as an int64 (no conversion)."""
    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], _ir.IntType(64))
    return _types.int64(_types.float64), codegen


@_intrinsic
def _i2f(typingctx, i):
    """Reinterpret an int64's bits as a float64 (no conversion)."""
    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], _ir.DoubleType())
    return _types.float64(_types.int64), codegen


@_numba.njit(inline="always", cache=True)
def down_s(x):
    """Scalar :func:`down` (= np.nextafter(x, -inf), bit for bit) for numba kernels."""
    if x > 0.0:                      # (0, inf]: one pattern down (inf -> largest float)
        return _i2f(_f2i(x) - 1)
    if x < 0.0:
        if x == _NEG_INF:
            return x
        return _i2f(_f2i(x) + 1)     # sign-magnitude: a larger magnitude
    if x == 0.0:
        return -_TINY
    return x                         # NaN


@_numba.njit(inline="always", cache=True)
def up_s(x):
    """Scalar :func:`up` (= np.nextafter(x, +inf), bit for bit) for numba kernels."""
    if x < 0.0:                      # [-inf, 0): a smaller magnitude (-inf -> -largest float)
        return _i2f(_f2i(x) - 1)
    if x > 0.0:
        if x == _POS_INF:
            return x
        return _i2f(_f2i(x) + 1)
    if x == 0.0:
        return _TINY
    return x


@_numba.njit(cache=True, nogil=True)
def _step_kernel(x, out, direction):
    if direction < 0:
        for i in range(x.size):
            out[i] = down_s(x[i])
    else:
        for i in range(x.size):
            out[i] = up_s(x[i])


def _step_array(x: np.ndarray, direction: int) -> np.ndarray:
    if not x.flags.c_contiguous:
        x = np.ascontiguousarray(x)
    out = np.empty(x.shape)                          # C order: reshape(-1) below is a view, never a copy
    _step_kernel(x.reshape(-1), out.reshape(-1), direction)
    return out
