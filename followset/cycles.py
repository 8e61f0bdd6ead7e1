"""Ψ's attracting limit cycle: the one finder used by the certificate, the paper and the CLI.

Before issue #11 the cycle was found three times (the certificate, the paper's
figures, the CLI's overlay), from three different starting points and with two
fallback periods (7.0 and 2π). Here it is found once, per field type:

* :class:`~followset.fields.Loiter`: known analytically, the circle (center,
  radius) travelled at ``speed`` in the field's direction, starting at
  center + (radius, 0);
* :class:`~followset.fields.VanDerPol`: float RK4 after a transient, started at
  center + (2/scale, 0) (the cycle's amplitude is ≈ 2/scale for every mu, so
  the transient is short);
* any other field (:class:`~followset.fields.SympyField`): no known cycle —
  :func:`cycle_point` returns None and :func:`limit_cycle` raises
  :class:`NoKnownCycleError`. A user formula may have no cycle, several, or a
  repelling one; guessing one from a float simulation would let a certificate
  or a figure claim a cycle that does not exist.

The fields expose this as :meth:`VectorField.cycle_point` and
:meth:`VectorField.limit_cycle`.
"""

from __future__ import annotations

import functools
import math

import numpy as np

__all__ = ["NoKnownCycleError", "cycle_point", "limit_cycle", "has_known_cycle",
           "DEFAULT_DT", "MIN_TRANSIENT", "TRANSIENT_PERIODS", "MAX_STEPS", "LOITER_POINTS_PER_PERIOD"]

#: [s] RK4 step of the Van der Pol cycle at speed 1 (divided by the field's speed: time scaling only)
DEFAULT_DT = 0.02
#: [s] shortest transient at speed 1 before the cycle is recorded (divided by the speed)
MIN_TRANSIENT = 20.0
#: the transient also lasts at least this many periods (large mu: long relaxation periods)
TRANSIENT_PERIODS = 3.0
#: at most about this many RK4 steps per call (a map's field may have any period): dt grows if needed
MAX_STEPS = 100_000
#: sampling of the analytic Loiter circle when no dt is given
LOITER_POINTS_PER_PERIOD = 400


class NoKnownCycleError(ValueError):
    """The field has no known attracting limit cycle (e.g. a :class:`~followset.fields.SympyField`)."""


def has_known_cycle(field) -> bool:
    """True for the field types whose limit cycle this module knows (Loiter, VanDerPol)."""
    from .fields import Loiter, VanDerPol
    return isinstance(field, (Loiter, VanDerPol))


def _check_positive(name: str, v) -> float:
    try:
        f = float(v)
    except (TypeError, ValueError):
        raise ValueError(f"limit_cycle: parameter {name!r} must be a number, got {v!r}") from None
    if not (math.isfinite(f) and f > 0):
        raise ValueError(f"limit_cycle: parameter {name!r} must be a finite number > 0, got {v!r}")
    return f


def _no_cycle(field) -> NoKnownCycleError:
    return NoKnownCycleError(f"no known limit cycle for field type {type(field).__name__} "
                             f"(known: Loiter, VanDerPol)")


def limit_cycle(field, n_periods: float = 1.0, dt: float | None = None) -> np.ndarray:
    """Points (K, 2) of Ψ's limit cycle over ``n_periods`` periods, every ``dt`` seconds, from :func:`cycle_point`.

    ``dt`` default: Loiter, period / 400 (exact points on the circle); Van der
    Pol, 0.02 s / speed (RK4 step; also the transient's step). For Van der Pol the
    transient lasts max(20 s / speed, 3 periods). ``dt`` is raised so that a call
    takes at most about :data:`MAX_STEPS` steps (points). The first point is
    :func:`cycle_point` (for the default ``dt``); K = ceil(n_periods·period/dt) + 1.
    Cached per (field, n_periods, dt) — fields are frozen dataclasses; a copy is
    returned. Raises :class:`NoKnownCycleError` for other field types.
    """
    n_periods = _check_positive("n_periods", n_periods)
    dt = None if dt is None else _check_positive("dt", dt)
    if not has_known_cycle(field):
        raise _no_cycle(field)
    return _cached_cycle(field, n_periods, dt).copy()


def cycle_point(field) -> np.ndarray | None:
    """One point (2,) of Ψ's attracting limit cycle, or None when the field type has no known cycle.

    Raises ValueError when the cycle is known but its period is not a finite number > 0.
    """
    if not has_known_cycle(field):
        return None
    return _cached_cycle(field, 1.0, None)[0].copy()


@functools.lru_cache(maxsize=32)
def _cached_cycle(field, n_periods: float, dt: float | None) -> np.ndarray:
    from .fields import Loiter
    period = float(field.period)
    if not (math.isfinite(period) and period > 0):   # e.g. speed 1e-300: no step count is finite
        raise ValueError(f"limit_cycle: the period of {type(field).__name__} is {period!r}, not a finite "
                         f"number > 0 (check its parameters 'speed' and 'mu')")
    if isinstance(field, Loiter):
        return _loiter_cycle(field, n_periods, dt)
    return _rk4_cycle(field, n_periods, dt)


def _loiter_cycle(field, n_periods: float, dt: float | None) -> np.ndarray:
    """The circle (center, radius): on it Ψ is tangent with |Ψ| = speed (fields.Loiter's docstring)."""
    period = field.period
    dt = period / LOITER_POINTS_PER_PERIOD if dt is None else dt
    dt = max(dt, n_periods * period / MAX_STEPS)
    t = np.arange(int(math.ceil(n_periods * period / dt)) + 1) * dt
    angle = field.turn * (field.speed / field.radius) * t      # angular rate speed/radius, sign = direction
    c = np.asarray(field.center, float)
    return c + field.radius * np.stack([np.cos(angle), np.sin(angle)], axis=-1)


def _rk4_cycle(field, n_periods: float, dt: float | None) -> np.ndarray:
    """Van der Pol: RK4 from center + (2/scale, 0) through the transient, then n_periods periods."""
    from .model import rk4_step
    period = float(field.period)
    transient = max(MIN_TRANSIENT / field.speed, TRANSIENT_PERIODS * period)
    dt = DEFAULT_DT / field.speed if dt is None else dt
    dt = max(dt, (transient + n_periods * period) / MAX_STEPS)
    y = np.array([2.0 / field.scale, 0.0]) + np.asarray(field.center, float)
    for _ in range(int(transient / dt)):
        y = rk4_step(field, y, dt)
    pts = [y]
    for _ in range(int(math.ceil(n_periods * period / dt))):
        y = rk4_step(field, y, dt)
        pts.append(y)
    return np.array(pts)
