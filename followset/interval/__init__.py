"""Rigorous, vectorized interval arithmetic (outward rounded; see :mod:`.rounding`)."""

from .arith import (PI, Interval, absolute, as_interval, cos, hull, intersect, isqrt_pos,
                    maximum, minimum, power, sin, sqr, sqrt)

__all__ = ["Interval", "as_interval", "sqr", "sqrt", "isqrt_pos", "power", "absolute",
           "minimum", "maximum", "sin", "cos", "hull", "intersect", "PI"]
