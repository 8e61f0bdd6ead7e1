"""Tank-trailer kinematics, flat coordinates and the flattened feedback (Theorem 1).

Everything here is pure numpy, vectorized over a leading batch axis: ``x`` has
shape (N, 5) (or (5,) for one robot) and every function returns the same
leading shape. The env, its vector version, the shield's rollouts and the tests
all call these functions: the dynamics are written once.

State x = (x1, x2, x3, x4, x5): tank position [m], tank heading [rad], trailer
heading [rad], tank speed [m/s]. Input u = (u1, u2): tank turn rate [rad/s],
tank acceleration [m/s²]. Output y = trailer centre [m]. ℓ = hitch length [m].

The paper takes ℓ = 1; with a general ℓ the same derivation gives

    ẋ4 = (x5/ℓ)·sin(x3 − x4)                                        # eq. (2)
    y  = (x1 − ℓ cos x4, x2 − ℓ sin x4)                              # eq. (3)
    z  = (y1, y2, x5 cos δ, v1, x4, (x5/ℓ) sin δ),  δ = x3 − x4      # eq. (5)
    A  = [[−x5 sin δ, cos δ], [x5 cos δ / ℓ, sin δ / ℓ]]             # Theorem 1
    b  = [x5² sin² δ / ℓ, −x5² sin δ cos δ / ℓ²]
    u  = A⁻¹((v1, a2) − b),  v̇1 = a1                                 # eq. (4)

so that ż = (z3 cos z5, z3 sin z5, z4, a1, z6, a2)                    # eq. (6)
(z6 is the trailer's turn rate ẋ4, as in the paper where ℓ = 1).
det A = −x5/ℓ: the feedback is singular at x5 = 0.
"""

from __future__ import annotations

from typing import Callable

import numpy as np

__all__ = ["SingularFeedbackError", "dynamics", "output", "hitch_angle", "flat_from_state",
           "state_from_flat", "decoupling_matrix", "flattened_feedback", "flat_dynamics",
           "closed_loop_dynamics", "rk4_step", "DEFAULT_MIN_SPEED", "wrap_angle"]

#: |x5| below which the flattened feedback is declared singular [m/s]
DEFAULT_MIN_SPEED = 1e-6


class SingularFeedbackError(ValueError):
    """The flattened feedback is undefined here (tank speed x5 ≈ 0, det A = −x5/ℓ)."""


def _as_batch(a, width: int, name: str) -> np.ndarray:
    a = np.asarray(a, dtype=float)
    if a.shape[-1:] != (width,):
        raise ValueError(f"{name} must have shape (..., {width}), got {a.shape}")
    return a


def wrap_angle(a):
    """Angle(s) wrapped to [−π, π)."""
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def dynamics(x, u, hitch: float = 1.0) -> np.ndarray:
    """ẋ = f(x) + g·u, eq. (2). x: (..., 5), u: (..., 2)."""
    x = _as_batch(x, 5, "x")
    u = _as_batch(u, 2, "u")
    x3, x4, x5 = x[..., 2], x[..., 3], x[..., 4]
    return np.stack([x5 * np.cos(x3), x5 * np.sin(x3), u[..., 0],
                     (x5 / hitch) * np.sin(x3 - x4), u[..., 1]], axis=-1)


def output(x, hitch: float = 1.0) -> np.ndarray:
    """Trailer centre y = h(x), eq. (3), shape (..., 2)."""
    x = _as_batch(x, 5, "x")
    return np.stack([x[..., 0] - hitch * np.cos(x[..., 3]),
                     x[..., 1] - hitch * np.sin(x[..., 3])], axis=-1)


def hitch_angle(x) -> np.ndarray:
    """Signed hitch angle x3 − x4 wrapped to [−π, π) [rad]."""
    x = _as_batch(x, 5, "x")
    return wrap_angle(x[..., 2] - x[..., 3])


def flat_from_state(x, v1, hitch: float = 1.0) -> np.ndarray:
    """z = φ(x, v1), eq. (5), shape (..., 6)."""
    x = _as_batch(x, 5, "x")
    v1 = np.asarray(v1, dtype=float)
    d = x[..., 2] - x[..., 3]
    y = output(x, hitch)
    return np.stack([y[..., 0], y[..., 1], x[..., 4] * np.cos(d), np.broadcast_to(v1, d.shape),
                     x[..., 3], x[..., 4] * np.sin(d) / hitch], axis=-1)


def state_from_flat(z, hitch: float = 1.0):
    """Inverse of eq. (5) on the forward branch x5 ≥ 0: returns (x, v1).

    (x5, δ) and (−x5, δ + π) give the same z; we pick x5 = |(z3, ℓ z6)| ≥ 0,
    δ = atan2(ℓ z6, z3), the branch on which the robot drives forward.
    """
    z = _as_batch(z, 6, "z")
    x4 = z[..., 4]
    x5 = np.hypot(z[..., 2], hitch * z[..., 5])
    d = np.arctan2(hitch * z[..., 5], z[..., 2])
    x1 = z[..., 0] + hitch * np.cos(x4)
    x2 = z[..., 1] + hitch * np.sin(x4)
    return np.stack([x1, x2, x4 + d, x4, x5], axis=-1), z[..., 3].copy()


def decoupling_matrix(x, hitch: float = 1.0):
    """A(x) (..., 2, 2) and b(x) (..., 2) of Theorem 1 with (ż3, ż6) = A·u + b, eq. (8)."""
    x = _as_batch(x, 5, "x")
    d = x[..., 2] - x[..., 3]
    x5 = x[..., 4]
    s, c = np.sin(d), np.cos(d)
    A = np.stack([np.stack([-x5 * s, c], axis=-1),
                  np.stack([x5 * c / hitch, s / hitch], axis=-1)], axis=-2)
    b = np.stack([x5**2 * s**2 / hitch, -(x5**2) * s * c / hitch**2], axis=-1)
    return A, b


def flattened_feedback(x, v1, a, hitch: float = 1.0, min_speed: float = DEFAULT_MIN_SPEED,
                       on_singular: str = "raise"):
    """u = A⁻¹(x)·((v1, a2) − b(x)), eq. (4).

    A⁻¹ is written in closed form (det A = −x5/ℓ). Where |x5| < ``min_speed``
    the feedback is undefined: ``on_singular="raise"`` raises
    :class:`SingularFeedbackError`; ``"flag"`` returns ``(u, singular)`` with
    u = 0 on singular rows (never NaN).
    """
    x = _as_batch(x, 5, "x")
    a = _as_batch(a, 2, "a")
    v1 = np.asarray(v1, dtype=float)
    x5 = x[..., 4]
    singular = np.abs(x5) < min_speed
    if on_singular == "raise" and np.any(singular):
        raise SingularFeedbackError(
            f"flattened feedback undefined at tank speed x5 = {x5[singular].ravel()[0]!r} "
            f"(|x5| < min_speed = {min_speed}); the decoupling matrix A(x) has det −x5/ℓ")
    if on_singular not in ("raise", "flag"):
        raise ValueError(f"on_singular must be 'raise' or 'flag', got {on_singular!r}")
    d = x[..., 2] - x[..., 3]
    s, c = np.sin(d), np.cos(d)
    safe_x5 = np.where(singular, 1.0, x5)
    w1 = v1 - safe_x5**2 * s**2 / hitch                   # v1 − b1
    w2 = a[..., 1] + safe_x5**2 * s * c / hitch**2        # a2 − b2
    # A⁻¹ = (ℓ / −x5)·[[s/ℓ, −c], [−x5 c/ℓ, −x5 s]]
    u1 = (-s * w1 + hitch * c * w2) / safe_x5
    u2 = c * w1 + hitch * s * w2
    u = np.stack([u1, u2], axis=-1)
    u = np.where(singular[..., None], 0.0, u)
    if on_singular == "flag":
        return u, singular
    return u


def flat_dynamics(z, a) -> np.ndarray:
    """ż = f_z(z) + g_z·a, eq. (6)."""
    z = _as_batch(z, 6, "z")
    a = _as_batch(a, 2, "a")
    return np.stack([z[..., 2] * np.cos(z[..., 4]), z[..., 2] * np.sin(z[..., 4]), z[..., 3],
                     a[..., 0], z[..., 5], a[..., 1]], axis=-1)


def closed_loop_dynamics(s, a, hitch: float = 1.0, min_speed: float = DEFAULT_MIN_SPEED,
                         on_singular: str = "raise") -> np.ndarray:
    """d/dt of s = (x, v1) (..., 6) under the flattened feedback with input a (..., 2)."""
    s = _as_batch(s, 6, "s")
    x, v1 = s[..., :5], s[..., 5]
    u = flattened_feedback(x, v1, a, hitch, min_speed, on_singular=on_singular)
    if on_singular == "flag":
        u = u[0]
    return np.concatenate([dynamics(x, u, hitch), np.asarray(a, dtype=float)[..., :1]], axis=-1)


def rk4_step(f: Callable[[np.ndarray], np.ndarray], s: np.ndarray, dt: float) -> np.ndarray:
    """One classical Runge-Kutta 4 step of ṡ = f(s)."""
    k1 = f(s)
    k2 = f(s + 0.5 * dt * k1)
    k3 = f(s + 0.5 * dt * k2)
    k4 = f(s + dt * k3)
    return s + (dt / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
