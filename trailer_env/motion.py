"""Continuous-time motion bounds over one RK4 substep (design ``docs/design/shield_proof.md`` §4, assumption A8).

No gymnasium, no pymunk, no allocation: :func:`substep_motion_row` is a numba kernel
(``cache=True, nogil=True, _nrt=False``) callable from the env's and the shield's kernels.

## The flat chain over a substep (eq. (6) of :mod:`followset.model`)

With the flat input (a1, a2) held on [0, dt], the closed loop of eq. (2) + (4) is the flat chain
ż = (z3 cos z5, z3 sin z5, z4, a1, z6, a2), so, exactly in real arithmetic (t ∈ [0, dt]):

    z3(t) = z3 + z4·t + a1·t²/2          (trailer speed [m/s], quadratic)           (M1)
    z4(t) = z4 + a1·t                    (linear)                                   (M2)
    z6(t) = z6 + a2·t                    (trailer turn rate ẋ4 [rad/s], linear)     (M3)

A quadratic's range on [0, dt] is spanned by its values at 0, dt and, if it lies inside, the vertex
t* = −z4/a1; a linear function's by its two end values. These ranges are therefore exact.

## Path length bounds

* **Trailer points.** The trailer is rigid around its centre y (heading x4 = z5, ẋ4 = z6, |ẏ| = |z3|).
  A point at distance ρ ≤ r_trailer from y (the hitch bar's points too, ρ ≤ ℓ, pass r_trailer ≥ ℓ)
  moves at speed ≤ |z3(t)| + ρ·|z6(t)|, so its path length over the substep is

      s_trailer ≤ dt·(max_t |z3(t)| + r_trailer·max_t |z6(t)|).                    (M4)

* **Tank points.** The tank centre moves at |x5| = sqrt(z3² + ℓ²z6²) (eq. (5): z3 = x5 cos δ,
  ℓz6 = x5 sin δ) with heading x3 = x4 + δ, ẋ3 = z6 + δ̇; a point at distance ρ ≤ r_tank from the
  tank centre moves at speed ≤ |x5(t)| + ρ·|ẋ3(t)|:

      s_tank ≤ dt·(sqrt(max|z3|² + ℓ²·max|z6|²) + r_tank·(max|z6| + max|δ̇|)).       (M5)

* **Hitch angle.** δ = atan2(ℓz6, z3) (up to the constant π on the x5 < 0 branch), hence

      δ̇ = ℓ(ż6 z3 − z6 ż3)/(z3² + ℓ²z6²) = ℓ(a2 z3 − z6 z4)/(z3² + ℓ²z6²)          (M6)

  and |Δδ| ≤ dt·max_t |δ̇(t)|.

**Bound on |δ̇|.** Substituting (M1)-(M3), the numerator of (M6) divided by ℓ is a quadratic in t
(the z4·t terms cancel):

      N(t) = a2 z3(t) − z6(t) z4(t) = (a2 z3 − z6 z4) − a1 z6·t − (a1 a2/2)·t²,      (M7)

so max_t |N(t)| is exact from the end values and the vertex t* = −z6/a2 (a1 a2 ≠ 0). The
denominator D(t) = z3(t)² + ℓ²z6(t)² is bounded below by the sum of the minima,
D(t) ≥ (min_t |z3(t)|)² + ℓ²(min_t |z6(t)|)² =: D_lo (a minimum of |·| is 0 when the range
crosses 0). Then max_t |δ̇(t)| ≤ ℓ·max|N| / D_lo whenever D_lo > 0, i.e. whenever x5 stays away
from 0; otherwise (the feedback may be singular in the substep) s_tank = d_hitch = +inf.

## Floating point

Every polynomial value p = Σ c_k t^k (k ≤ 2) computed in float64 is within a few ulp of
Σ |c_k| t^k (each of the ≤ 6 operations has relative error ≤ 2⁻⁵³); we add (for maxima) or
subtract (for minima) 1e-12·Σ |c_k| t^k, which exceeds that by a factor > 1000. The final
combinations (M4)-(M6) only add, multiply, divide and take square roots of non-negative numbers
(≤ 12 operations, relative error ≤ 12·2⁻⁵³ < 2e-15), covered by the factor (1 + 1e-12) applied to
each result. So the three returned numbers are upper bounds in real arithmetic of the continuous
motion from the given flat state with the given input held.

Domain: finite z3, z4, z6, a1, a2; dt > 0 [s]; hitch ℓ > 0 [m]; r_trailer, r_tank ≥ 0 [m]. Outside it
(any NaN or inf, dt ≤ 0, ℓ ≤ 0, a negative radius) the function returns (inf, inf, inf): a kernel
cannot raise without allocating, and +inf makes every margin check fail (the conservative answer).
"""

from __future__ import annotations

import math

import numba

__all__ = ["substep_motion_row", "ROUNDING_INFLATION"]

#: relative inflation of every float bound (see the module docstring, "Floating point")
ROUNDING_INFLATION = 1e-12

_INF = math.inf


@numba.njit(cache=True, nogil=True, _nrt=False)
def _quad_range_abs(c0, c1, c2, dt):
    """(min_t |p(t)|, max_t |p(t)|) for p(t) = c0 + c1 t + c2 t² on t ∈ [0, dt], outward-inflated by
    1e-12·(|c0| + |c1| dt + |c2| dt²) (covers the float evaluation; min clamped at 0).

    Exact range in real arithmetic: values at 0, dt and at the vertex −c1/(2 c2) if inside (0, dt)."""
    p0 = c0
    p1 = c0 + dt * (c1 + dt * c2)
    lo = min(p0, p1)
    hi = max(p0, p1)
    if c2 != 0.0:
        tv = -c1 / (2.0 * c2)
        if 0.0 < tv < dt:
            pv = c0 + tv * (c1 + tv * c2)
            lo = min(lo, pv)
            hi = max(hi, pv)
    tol = ROUNDING_INFLATION * (abs(c0) + abs(c1) * dt + abs(c2) * dt * dt)
    lo -= tol
    hi += tol
    amax = max(abs(lo), abs(hi))
    if lo <= 0.0 <= hi:
        amin = 0.0
    else:
        amin = min(abs(lo), abs(hi))
    return amin, amax


@numba.njit(cache=True, nogil=True, _nrt=False)
def substep_motion_row(z3, z4, z6, a1, a2, dt, hitch, r_trailer, r_tank):
    """Upper bounds of the path length [m] of every trailer point (distance <= r_trailer from the trailer centre,
    including the hitch bar: pass r_trailer >= hitch if the bar is a collision part) and every tank point
    (<= r_tank from the tank centre), and of |change of the hitch angle| [rad], over one RK4 substep of length dt
    with the flat input (a1, a2) held, from flat state (z3, z4, z6) at the substep start (design §4: z3, z4, z6 are
    polynomial in t; exact ranges from endpoints and vertex; x5 = sqrt(z3²+ℓ²z6²), ẋ3 = z6 + δ̇,
    δ̇ = ℓ(a2 z3 − z6 z4)/(z3² + ℓ²z6²)). Returns (s_trailer, s_tank, d_hitch); +inf where z3 may reach 0.

    Precisely: s_tank and d_hitch are +inf where the lower bound (min|z3|)² + ℓ²(min|z6|)² of the
    denominator of δ̇ is not positive (x5 may reach 0; this needs z3 to reach 0). Units: z3 [m/s], z4 [m/s²],
    z6 [rad/s], a1 [m/s³], a2 [rad/s²], dt [s], hitch, r_trailer, r_tank [m]. Domain and the derivation
    ((M1)-(M7), float rounding): the module docstring; out of the domain: (inf, inf, inf).
    """
    if not (math.isfinite(z3) and math.isfinite(z4) and math.isfinite(z6) and math.isfinite(a1)
            and math.isfinite(a2) and math.isfinite(dt) and math.isfinite(hitch) and math.isfinite(r_trailer)
            and math.isfinite(r_tank)):
        return _INF, _INF, _INF
    if not (dt > 0.0 and hitch > 0.0 and r_trailer >= 0.0 and r_tank >= 0.0):
        return _INF, _INF, _INF
    k = 1.0 + ROUNDING_INFLATION
    v_min, v_max = _quad_range_abs(z3, z4, 0.5 * a1, dt)            # (M1)
    w_min, w_max = _quad_range_abs(z6, a2, 0.0, dt)                 # (M3)
    s_trailer = k * (dt * (v_max + r_trailer * w_max))              # (M4)
    _, n_max = _quad_range_abs(a2 * z3 - z6 * z4, -a1 * z6, -0.5 * a1 * a2, dt)   # (M7)
    # the constant term a2 z3 − z6 z4 is itself a computed value: its float error (≤ 2 ulp of
    # |a2 z3| + |z6 z4|) is added explicitly
    n_max += ROUNDING_INFLATION * (abs(a2 * z3) + abs(z6 * z4))
    d_lo = v_min * v_min + hitch * hitch * w_min * w_min
    if not d_lo > 0.0:
        return s_trailer, _INF, _INF
    rate = k * (hitch * n_max / d_lo)                               # max |δ̇|, (M6)
    x5_max = math.sqrt(v_max * v_max + hitch * hitch * w_max * w_max)
    s_tank = k * (dt * (x5_max + r_tank * (w_max + rate)))          # (M5)
    d_hitch = k * (dt * rate)
    return s_trailer, s_tank, d_hitch
