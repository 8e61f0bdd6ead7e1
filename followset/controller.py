"""Tracking controller a = β(z): the trailer centre y follows a desired field Ψ.

With w = (cos z5, sin z5) and w⊥ = (−sin z5, cos z5), the flat system (6) gives

    ẏ = z3·w,   ÿ = z4·w + z3 z6·w⊥,
    y⃛ = (a1 − z3 z6²)·w + (z3 a2 + 2 z4 z6)·w⊥.

The error e = ẏ − Ψ(y) has ė = ÿ − JΨ·ẏ and ë = y⃛ − HΨ[ẏ, ẏ] − JΨ·ÿ, so
imposing ë + k1·ė + k0·e = 0 (paper: k1 = 2, k0 = 1, a double pole at −1) asks

    y⃛* = HΨ[ẏ, ẏ] + JΨ·ÿ − k1·ė − k0·e,
    a1 = w·y⃛* + z3 z6²,   a2 = (w⊥·y⃛* − 2 z4 z6) / z3.

This is the paper's β(z) written for any field: L_{g_z}L²_{f_z} h_z = [w, z3 w⊥]
is singular only at trailer speed z3 = 0.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from . import model
from .fields import VectorField
from .flatness import gamma

__all__ = ["TrackingController", "ClosedLoopResult"]


@dataclasses.dataclass(frozen=True)
class ClosedLoopResult:
    t: np.ndarray   # (T,) [s]
    s: np.ndarray   # (T, ..., 6): state x and the controller state v1
    a: np.ndarray   # (T, ..., 2): flat inputs applied on the following interval
    hitch: float

    @property
    def x(self) -> np.ndarray:
        return self.s[..., :5]

    @property
    def y(self) -> np.ndarray:
        return model.output(self.x, self.hitch)


@dataclasses.dataclass(frozen=True)
class TrackingController:
    """β(z) for field Ψ: error dynamics ë + k1·ė + k0·e = 0."""

    field: VectorField
    hitch: float = 1.0                  # [m] ℓ
    k1: float = 2.0                     # [1/s]  damping gain (paper: 2)
    k0: float = 1.0                     # [1/s²] stiffness gain (paper: 1)
    min_trailer_speed: float = 1e-6     # [m/s] |z3| below which β is singular

    def __post_init__(self):
        if not (np.isfinite(self.k1) and np.isfinite(self.k0) and self.k1 > 0 and self.k0 > 0):
            raise ValueError(f"TrackingController: gains must be finite and > 0 (Hurwitz), got k1={self.k1}, k0={self.k0}")

    def errors(self, z):
        """(e, ė) for flat states z (..., 6)."""
        z = np.asarray(z, dtype=float)
        y = z[..., :2]
        w = np.stack([np.cos(z[..., 4]), np.sin(z[..., 4])], axis=-1)
        wp = np.stack([-w[..., 1], w[..., 0]], axis=-1)
        yd = z[..., 2:3] * w
        ydd = z[..., 3:4] * w + (z[..., 2] * z[..., 5])[..., None] * wp
        J = self.field.jacobian(y)
        e = yd - self.field(y)
        ed = ydd - np.einsum("...ij,...j->...i", J, yd)
        return e, ed

    def __call__(self, z, on_singular: str = "flag"):
        """a = β(z), (..., 2). ``on_singular``: 'flag' returns (a, singular), a = 0 there; 'raise'."""
        z = np.asarray(z, dtype=float)
        y = z[..., :2]
        z3, z4, z6 = z[..., 2], z[..., 3], z[..., 5]
        w = np.stack([np.cos(z[..., 4]), np.sin(z[..., 4])], axis=-1)
        wp = np.stack([-w[..., 1], w[..., 0]], axis=-1)
        yd = z3[..., None] * w
        ydd = z4[..., None] * w + (z3 * z6)[..., None] * wp
        J = self.field.jacobian(y)
        H = self.field.hessian(y)
        e = yd - self.field(y)
        ed = ydd - np.einsum("...ij,...j->...i", J, yd)
        ydddd = (np.einsum("...ijk,...j,...k->...i", H, yd, yd)
                 + np.einsum("...ij,...j->...i", J, ydd) - self.k1 * ed - self.k0 * e)
        singular = np.abs(z3) < self.min_trailer_speed
        if on_singular == "raise" and np.any(singular):
            raise model.SingularFeedbackError(
                f"tracking controller undefined at trailer speed z3 = {z3[singular].ravel()[0]!r}")
        safe_z3 = np.where(singular, 1.0, z3)
        a1 = np.sum(w * ydddd, axis=-1) + z3 * z6**2
        a2 = (np.sum(wp * ydddd, axis=-1) - 2 * z4 * z6) / safe_z3
        a = np.where(singular[..., None], 0.0, np.stack([a1, a2], axis=-1))
        return (a, singular) if on_singular == "flag" else a

    def action(self, s):
        """Flat input a for the augmented state s = (x, v1) (..., 6)."""
        s = np.asarray(s, dtype=float)
        return self(model.flat_from_state(s[..., :5], s[..., 5], self.hitch))[0]

    def closed_loop(self, s):
        """ṡ for s = (x, v1) under a = β(φ(s))."""
        return model.closed_loop_dynamics(s, self.action(s), self.hitch, on_singular="flag")

    def state_on_field(self, y) -> np.ndarray:
        """s = (γ(y), v1) with zero tracking error: v1 = ż3 = d|ẏ|/dt along the flow."""
        y = np.asarray(y, dtype=float)
        x = gamma(self.field, y, self.hitch)
        p, l2 = self.field(y), self.field.lie2(y)
        v1 = np.sum(p * l2, axis=-1) / np.linalg.norm(p, axis=-1)
        return np.concatenate([x, v1[..., None]], axis=-1)

    def simulate(self, s0, t_end: float, dt: float = 0.01, substeps: int = 1) -> ClosedLoopResult:
        """RK4 closed loop from s0 = (x, v1) (..., 6); a is held over each dt (zero-order hold)."""
        s = np.array(s0, dtype=float)
        n = int(round(t_end / dt))
        h = dt / substeps
        ts, ss, aa = [0.0], [s.copy()], []
        for k in range(n):
            a = self.action(s)
            s, _ = model.advance(s, a, self.hitch, h, substeps, wrap=False)   # RK4 of closed_loop_dynamics
            aa.append(a)
            ts.append((k + 1) * dt)
            ss.append(s.copy())
        aa.append(self.action(s))
        return ClosedLoopResult(np.array(ts), np.array(ss), np.array(aa), self.hitch)

    def simulate_continuous(self, s0, t_end: float, dt: float = 0.01) -> ClosedLoopResult:
        """RK4 on the continuous closed loop ṡ = F(s) (β re-evaluated in every stage)."""
        s = np.array(s0, dtype=float)
        n = int(round(t_end / dt))
        ts, ss = [0.0], [s.copy()]
        for k in range(n):
            s = model.rk4_step(self.closed_loop, s, dt)
            ts.append((k + 1) * dt)
            ss.append(s.copy())
        S = np.array(ss)
        return ClosedLoopResult(np.array(ts), S, self.action(S), self.hitch)
