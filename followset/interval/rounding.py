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

__all__ = ["down", "up", "widen_down", "widen_up", "LIBM_ULPS"]

_NEG_INF = -np.inf
_POS_INF = np.inf

#: outward widening, in ulps, of results of non-correctly-rounded libm calls
LIBM_ULPS = 4


def down(x):
    """Largest float strictly below ``x``: a lower bound for a correctly rounded result."""
    return np.nextafter(x, _NEG_INF)


def up(x):
    """Smallest float strictly above ``x``: an upper bound for a correctly rounded result."""
    return np.nextafter(x, _POS_INF)


def widen_down(x, ulps: int = LIBM_ULPS):
    """Lower bound for a libm result ``x`` accurate to fewer than ``ulps`` ulps."""
    x = np.asarray(x, dtype=float)
    return down(x - ulps * np.abs(np.spacing(x)))


def widen_up(x, ulps: int = LIBM_ULPS):
    """Upper bound for a libm result ``x`` accurate to fewer than ``ulps`` ulps."""
    x = np.asarray(x, dtype=float)
    return up(x + ulps * np.abs(np.spacing(x)))
