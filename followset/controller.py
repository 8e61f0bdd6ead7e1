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
import math

import numba
import numpy as np

from . import model
from .fields import VectorField
from .flatness import gamma

__all__ = ["TrackingController", "ClosedLoopResult", "beta_row", "beta_core_row", "error_level", "beta_kernel",
           "field_values"]


# _nrt=False: takes arrays but allocates none, so a call does no reference counting
# (~100 ns per call saved in the shield's rollouts, which call these millions of times).
@numba.njit(cache=True, nogil=True, _nrt=False)
def error_level(e0, e1, ed0, ed1, P11, P12, P22):
    """ξᵀ(P⊗I₂)ξ for the tracking error ξ = (e, ė), e = (e0, e1) [m/s], ė = (ed0, ed1) [m/s²], P = [[P11, P12],
    [P12, P22]]: the quadratic form whose sublevel sets are the error sets E of :mod:`followset.error_set` (the
    one place it is written for the kernels: the shield's end test and :func:`beta_core_row`)."""
    return P11 * (e0 * e0 + e1 * e1) + 2.0 * P12 * (e0 * ed0 + e1 * ed1) + P22 * (ed0 * ed0 + ed1 * ed1)


@numba.njit(cache=True, nogil=True, _nrt=False)
def beta_core_row(z, f, c, s, k1, k0, k1_out, k0_out, P11, P12, P22, level, min_z3, out):
    """a = β(z) for one robot, the formula of the module docstring (the only place it is written), with the
    gains chosen by the tracking error: (k1, k0) where ξᵀ(P⊗I₂)ξ ≤ ``level`` (:func:`error_level`), else
    (k1_out, k0_out). ξ does not depend on the gains, so the choice is a function of the state.

    z (6,) flat state; c, s = cos z5, sin z5 (the caller computed them for eq. (5):
    :func:`followset.model.flat_coordinates_trig_row`); f (14,) = Ψ(y) (2), JΨ(y) (4, row-major), HΨ(y) (8,
    [i, j, k] at i·4 + j·2 + k) (:meth:`followset.fields.VectorField.tape`). out (6,) = (a1, a2, e1, e2, ė1, ė2).
    Returns True (and a = 0) where |z3| < min_z3 (β singular). A NaN level test picks (k1_out, k0_out).
    """
    z3, z4, z6 = z[2], z[3], z[5]
    yd0, yd1 = z3 * c, z3 * s                                    # ẏ = z3·w
    ydd0, ydd1 = z4 * c - z3 * z6 * s, z4 * s + z3 * z6 * c      # ÿ = z4·w + z3 z6·w⊥
    e0, e1 = yd0 - f[0], yd1 - f[1]
    ed0 = ydd0 - (f[2] * yd0 + f[3] * yd1)
    ed1 = ydd1 - (f[4] * yd0 + f[5] * yd1)
    if not error_level(e0, e1, ed0, ed1, P11, P12, P22) <= level:
        k1, k0 = k1_out, k0_out
    h0 = f[6] * yd0 * yd0 + f[7] * yd0 * yd1 + f[8] * yd1 * yd0 + f[9] * yd1 * yd1
    h1 = f[10] * yd0 * yd0 + f[11] * yd0 * yd1 + f[12] * yd1 * yd0 + f[13] * yd1 * yd1
    t0 = h0 + (f[2] * ydd0 + f[3] * ydd1) - k1 * ed0 - k0 * e0   # y⃛*
    t1 = h1 + (f[4] * ydd0 + f[5] * ydd1) - k1 * ed1 - k0 * e1
    out[2], out[3], out[4], out[5] = e0, e1, ed0, ed1
    if abs(z3) < min_z3:
        out[0], out[1] = 0.0, 0.0
        return True
    out[0] = c * t0 + s * t1 + z3 * z6 * z6
    out[1] = (-s * t0 + c * t1 - 2.0 * z4 * z6) / z3
    return False


@numba.njit(cache=True, nogil=True, _nrt=False)
def beta_row(z, f, k1, k0, min_z3, out):
    """a = β(z) for one robot with gains (k1, k0) everywhere (:func:`beta_core_row` with one gain pair).

    z (6,) flat state; f (14,) = Ψ(y) (2), JΨ(y) (4, row-major), HΨ(y) (8, [i, j, k] at i·4 + j·2 + k)
    (:meth:`followset.fields.VectorField.tape`). out (6,) = (a1, a2, e1, e2, ė1, ė2).
    Returns True (and a = 0) where |z3| < min_z3 (β singular).
    """
    return beta_core_row(z, f, math.cos(z[4]), math.sin(z[4]), k1, k0, k1, k0, 0.0, 0.0, 0.0, 0.0, min_z3, out)


@numba.njit("void(float64[:, ::1], float64[:, ::1], float64, float64, float64, float64[:, ::1], boolean[::1])",
            cache=True, nogil=True)
def beta_kernel(z, f, k1, k0, min_z3, out, singular):
    """out[i], singular[i] = :func:`beta_row` (z[i], f[i]); z (N, 6), f (N, 14), out (N, 6)."""
    for i in range(z.shape[0]):
        singular[i] = beta_row(z[i], f[i], k1, k0, min_z3, out[i])


def field_values(field, y) -> np.ndarray:
    """(..., 14) = Ψ, JΨ, HΨ at y (..., 2), the layout :func:`beta_row` reads."""
    lead = np.shape(y)[:-1]
    return np.concatenate([np.reshape(field(y), lead + (2,)), np.reshape(field.jacobian(y), lead + (4,)),
                           np.reshape(field.hessian(y), lead + (8,))], axis=-1)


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

    def _beta(self, z):
        z = np.asarray(z, dtype=float)
        lead = z.shape[:-1]
        zr = np.ascontiguousarray(z.reshape(-1, 6))
        f = np.ascontiguousarray(field_values(self.field, zr[:, :2]).reshape(-1, 14), dtype=float)
        out = np.empty((zr.shape[0], 6))
        singular = np.empty(zr.shape[0], dtype=bool)
        beta_kernel(zr, f, float(self.k1), float(self.k0), float(self.min_trailer_speed), out, singular)
        return out.reshape(lead + (6,)), singular.reshape(lead)

    def errors(self, z):
        """(e, ė) for flat states z (..., 6): e = ẏ − Ψ(y), ė = ÿ − JΨ·ẏ."""
        out, _ = self._beta(z)
        return out[..., 2:4], out[..., 4:6]

    def __call__(self, z, on_singular: str = "flag"):
        """a = β(z), (..., 2) (:func:`beta_row`). ``on_singular``: 'flag' returns (a, singular), a = 0 there; 'raise'."""
        if on_singular not in ("flag", "raise"):
            raise ValueError(f"TrackingController: parameter 'on_singular' must be 'flag' or 'raise', "
                             f"got {on_singular!r}")
        out, singular = self._beta(z)
        if on_singular == "raise" and np.any(singular):
            z3 = np.asarray(z, dtype=float)[..., 2]
            raise model.SingularFeedbackError(
                f"tracking controller undefined at trailer speed z3 = {z3[singular].ravel()[0]!r}")
        a = out[..., :2]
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
