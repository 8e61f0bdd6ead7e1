"""x = Φ(y, ẏ, ÿ) (Prop. 3) and γ(y) = Φ(y, Ψ(y), L²_Ψ y) (Section IV).

Prop. 3 with its sign slips corrected (tank = y + ℓ·(cos x4, sin x4)) and a
general hitch length ℓ, on the forward branch (ẏ·(cos x4, sin x4) > 0):

    x4 = atan2(ẏ2, ẏ1)                                              # eq. (11)
    ẋ4 = (ẏ1 ÿ2 − ÿ1 ẏ2) / |ẏ|²
    (x1, x2) = y + ℓ·(cos x4, sin x4)
    d/dt (x1, x2) = ẏ + ℓ·ẋ4·(−sin x4, cos x4)
    x3 = atan2(ẋ2, ẋ1),  x5 = |d/dt (x1, x2)|

Φ is undefined where ẏ = 0 (the trailer's heading is then unknown).
"""

from __future__ import annotations

import numpy as np

from .fields import VectorField

__all__ = ["phi", "gamma"]


def phi(y, ydot, yddot, hitch: float = 1.0) -> np.ndarray:
    """State x (..., 5) from the output and its first two derivatives (each (..., 2))."""
    y, ydot, yddot = (np.asarray(v, dtype=float) for v in (y, ydot, yddot))
    for name, v in (("y", y), ("ydot", ydot), ("yddot", yddot)):
        if v.shape[-1:] != (2,):
            raise ValueError(f"phi: {name} must have shape (..., 2), got {v.shape}")
    try:
        np.broadcast_shapes(y.shape, ydot.shape, yddot.shape)
    except ValueError as exc:
        raise ValueError(f"phi: shapes of y {y.shape}, ydot {ydot.shape}, yddot {yddot.shape} "
                         f"do not broadcast") from exc
    n2 = ydot[..., 0] ** 2 + ydot[..., 1] ** 2
    if np.any(n2 == 0):
        raise ValueError("phi: ydot = 0 somewhere; the trailer heading x4 is undefined there")
    x4 = np.arctan2(ydot[..., 1], ydot[..., 0])
    x4dot = (ydot[..., 0] * yddot[..., 1] - yddot[..., 0] * ydot[..., 1]) / n2
    c, s = np.cos(x4), np.sin(x4)
    x1 = y[..., 0] + hitch * c
    x2 = y[..., 1] + hitch * s
    v1 = ydot[..., 0] - hitch * x4dot * s
    v2 = ydot[..., 1] + hitch * x4dot * c
    return np.stack([x1, x2, np.arctan2(v2, v1), x4, np.hypot(v1, v2)], axis=-1)


def gamma(field: VectorField, y, hitch: float = 1.0) -> np.ndarray:
    """γ(y) = Φ(y, Ψ(y), L²_Ψ y): the unique state of a robot whose trailer follows Ψ at y."""
    y = np.asarray(y, dtype=float)
    return phi(y, field(y), field.lie2(y), hitch)
