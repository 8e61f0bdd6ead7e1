"""Tank-trailer kinematics, flat coordinates and the flattened feedback (Theorem 1).

Every function is vectorized over a leading batch axis: ``x`` has shape
(N, 5) (or (5,), or any (..., 5)) and returns the same leading shape. The
closed loop is written once, as numba kernels over rows (float64, compiled at
import, ``cache=True`` so later processes load the machine code from
``__pycache__``): :func:`_eq2` (eq. (2)), :func:`_feedback` (eq. (4)) and
:func:`flat_coordinates_row` (eq. (5)) for one robot, :func:`advance_row` (RK4 of the
closed loop for one robot, what the env, its vector version and the shield call from
their own kernels), and the batch kernels built on them
(:func:`dynamics_kernel`, :func:`feedback_kernel`, :func:`flat_kernel`,
:func:`closed_loop_kernel`, :func:`advance_kernel`). The public functions below
(:func:`dynamics`, :func:`flattened_feedback`, :func:`flat_from_state`,
:func:`closed_loop_dynamics`, :func:`advance`) check and broadcast their
arguments and call these kernels; the env, its vector version, the
controller's ``simulate`` and the shield's rollouts all call them, so the
dynamics are written once. (:func:`decoupling_matrix`, :func:`output` and
:func:`state_from_flat` stay numpy: they are not on the integration path.)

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

import math
from typing import Callable

import numba
import numpy as np

__all__ = ["SingularFeedbackError", "dynamics", "output", "hitch_angle", "flat_from_state",
           "state_from_flat", "decoupling_matrix", "flattened_feedback", "flat_dynamics",
           "closed_loop_dynamics", "rk4_step", "advance", "DEFAULT_MIN_SPEED", "wrap_angle",
           "dynamics_kernel", "feedback_kernel", "flat_kernel", "closed_loop_kernel", "advance_kernel",
           "wrap_angle_row", "flat_coordinates_row", "flat_coordinates_trig_row", "advance_row", "as_rows"]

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


# ------------------------------------------------------------------ numba kernels
# One robot per call (scalars in, tuples out): the only place eq. (2), (4), (5)
# are written for integration. The batch kernels loop over rows.
_JIT = dict(cache=True, nogil=True)
_TWO_PI = 2.0 * math.pi


@numba.njit(**_JIT)
def wrap_angle_row(a):
    """One angle a [rad] wrapped to [−π, π) (Python/numpy float modulo semantics, as :func:`wrap_angle`).

    numba-compiled; callable from other kernels (the env's, the shield's)."""
    return (a + math.pi) % _TWO_PI - math.pi


@numba.njit(**_JIT)
def _eq2(x3, x4, x5, u1, u2, hitch):
    """ẋ = f(x) + g·u, eq. (2), for one robot (ẋ1 … ẋ5)."""
    return x5 * math.cos(x3), x5 * math.sin(x3), u1, (x5 / hitch) * math.sin(x3 - x4), u2


@numba.njit(**_JIT)
def _feedback_sin(x3, x4, x5, v1, a2, hitch, min_speed):
    """u = A⁻¹(x)·((v1, a2) − b(x)), eq. (4), for one robot: (u1, u2, singular, sin(x3 − x4)); u = 0 if
    |x5| < min_speed. The sine is returned for eq. (2), which needs the same one."""
    d = x3 - x4
    s = math.sin(d)
    if abs(x5) < min_speed:
        return 0.0, 0.0, True, s
    c = math.cos(d)
    w1 = v1 - x5**2 * s**2 / hitch                   # v1 − b1
    w2 = a2 + x5**2 * s * c / hitch**2               # a2 − b2
    # A⁻¹ = (ℓ / −x5)·[[s/ℓ, −c], [−x5 c/ℓ, −x5 s]]
    return (-s * w1 + hitch * c * w2) / x5, c * w1 + hitch * s * w2, False, s


@numba.njit(**_JIT)
def _feedback(x3, x4, x5, v1, a2, hitch, min_speed):
    """u = A⁻¹(x)·((v1, a2) − b(x)), eq. (4), for one robot: (u1, u2, singular); u = 0 if |x5| < min_speed."""
    u1, u2, sing, _ = _feedback_sin(x3, x4, x5, v1, a2, hitch, min_speed)
    return u1, u2, sing


@numba.njit(**_JIT)
def flat_coordinates_trig_row(x1, x2, x3, x4, x5, v1, hitch):
    """(z1 … z6, cos x4, sin x4): z = φ(x, v1), eq. (5), for one robot and the cosine and sine of the trailer
    heading z5 = x4 it computed (the tracking controller needs them again: :func:`followset.controller.beta_core_row`).

    numba-compiled; callable from other kernels (the env's, the shield's)."""
    c4, s4 = math.cos(x4), math.sin(x4)
    d = x3 - x4
    return x1 - hitch * c4, x2 - hitch * s4, x5 * math.cos(d), v1, x4, x5 * math.sin(d) / hitch, c4, s4


@numba.njit(**_JIT)
def flat_coordinates_row(x1, x2, x3, x4, x5, v1, hitch):
    """z = φ(x, v1), eq. (5), for one robot: the tuple (z1 … z6) of the flat coordinates
    (:func:`flat_coordinates_trig_row`, the one place eq. (5) is written).

    numba-compiled; callable from other kernels (the env's, the shield's)."""
    z1, z2, z3, z4, z5, z6, _, _ = flat_coordinates_trig_row(x1, x2, x3, x4, x5, v1, hitch)
    return z1, z2, z3, z4, z5, z6


@numba.njit(**_JIT)
def _closed_loop(s0, s1, s2, s3, s4, s5, a1, a2, hitch, min_speed, stall_accel):
    """ṡ for s = (x, v1) of one robot under feedback (4), v̇1 = a1: (ṡ1 … ṡ6, singular).

    Singular rows (|x5| < min_speed) get u = (0, stall_accel) (finite, never NaN).
    """
    u1, u2, sing, sd = _feedback_sin(s2, s3, s4, s5, a2, hitch, min_speed)
    if sing:
        u2 = stall_accel
    # eq. (2) as _eq2 writes it, with the sin(x3 − x4) the feedback computed (the same float expression, so
    # the same bits): 4 trigonometric calls per stage instead of 5 in the env's step and the shield's rollouts
    return s4 * math.cos(s2), s4 * math.sin(s2), u1, (s4 / hitch) * sd, u2, a1, sing


@numba.njit("void(float64[:, ::1], float64[:, ::1], float64, float64[:, ::1])", **_JIT)
def dynamics_kernel(x, u, hitch, out):
    """out[i] = eq. (2) at (x[i], u[i]); x (N, 5), u (N, 2), out (N, 5)."""
    for i in range(x.shape[0]):
        out[i, 0], out[i, 1], out[i, 2], out[i, 3], out[i, 4] = _eq2(x[i, 2], x[i, 3], x[i, 4], u[i, 0], u[i, 1],
                                                                      hitch)


@numba.njit("void(float64[:, ::1], float64[::1], float64[:, ::1], float64, float64, float64[:, ::1], "
            "boolean[::1])", **_JIT)
def feedback_kernel(x, v1, a, hitch, min_speed, u, singular):
    """u[i], singular[i] = feedback (4) at (x[i], v1[i], a[i]) (u = 0 where singular)."""
    for i in range(x.shape[0]):
        u[i, 0], u[i, 1], singular[i] = _feedback(x[i, 2], x[i, 3], x[i, 4], v1[i], a[i, 1], hitch, min_speed)


@numba.njit("void(float64[:, ::1], float64[::1], float64, float64[:, ::1])", **_JIT)
def flat_kernel(x, v1, hitch, out):
    """out[i] = φ(x[i], v1[i]), eq. (5); x (N, 5), v1 (N,), out (N, 6)."""
    for i in range(x.shape[0]):
        out[i, 0], out[i, 1], out[i, 2], out[i, 3], out[i, 4], out[i, 5] = flat_coordinates_row(
            x[i, 0], x[i, 1], x[i, 2], x[i, 3], x[i, 4], v1[i], hitch)


@numba.njit("void(float64[:, ::1], float64[:, ::1], float64, float64, float64, float64[:, ::1], boolean[::1])",
            **_JIT)
def closed_loop_kernel(s, a, hitch, min_speed, stall_accel, out, singular):
    """out[i] = ṡ at (s[i], a[i]) under feedback (4); s (N, 6), a (N, 2), out (N, 6)."""
    for i in range(s.shape[0]):
        (out[i, 0], out[i, 1], out[i, 2], out[i, 3], out[i, 4], out[i, 5], singular[i]) = _closed_loop(
            s[i, 0], s[i, 1], s[i, 2], s[i, 3], s[i, 4], s[i, 5], a[i, 0], a[i, 1], hitch, min_speed, stall_accel)


# _nrt=False: takes arrays but allocates none, so a call does no reference counting
# (~100 ns per call saved in the shield's rollouts, which call these millions of times).
@numba.njit(**_JIT, _nrt=False)
def advance_row(s, a1, a2, hitch, dt, substeps, min_speed, stall_accel, wrap):
    """``substeps`` classical RK4 steps of length dt of the closed loop (eq. (2) under feedback (4),
    v̇1 = a1) for one robot with (a1, a2) held, in place on s = (x, v1) (6,).

    Returns True if some RK4 stage was singular (|x5| < min_speed: u = (0, stall_accel) there).
    ``wrap``: headings x3, x4 wrapped to [−π, π) at the end. numba-compiled, allocates nothing;
    the one RK4 of the closed loop (:func:`advance_kernel`, the env's step and the shield's rollouts).
    """
    sing = False
    h2 = 0.5 * dt
    h6 = dt / 6.0
    for _ in range(substeps):
        q0, q1, q2, q3, q4, q5 = s[0], s[1], s[2], s[3], s[4], s[5]
        k10, k11, k12, k13, k14, k15, f = _closed_loop(q0, q1, q2, q3, q4, q5, a1, a2, hitch, min_speed, stall_accel)
        sing |= f
        k20, k21, k22, k23, k24, k25, f = _closed_loop(q0 + h2 * k10, q1 + h2 * k11, q2 + h2 * k12, q3 + h2 * k13,
                                                       q4 + h2 * k14, q5 + h2 * k15, a1, a2, hitch, min_speed,
                                                       stall_accel)
        sing |= f
        k30, k31, k32, k33, k34, k35, f = _closed_loop(q0 + h2 * k20, q1 + h2 * k21, q2 + h2 * k22, q3 + h2 * k23,
                                                       q4 + h2 * k24, q5 + h2 * k25, a1, a2, hitch, min_speed,
                                                       stall_accel)
        sing |= f
        k40, k41, k42, k43, k44, k45, f = _closed_loop(q0 + dt * k30, q1 + dt * k31, q2 + dt * k32, q3 + dt * k33,
                                                       q4 + dt * k34, q5 + dt * k35, a1, a2, hitch, min_speed,
                                                       stall_accel)
        sing |= f
        s[0] = q0 + h6 * (k10 + 2 * k20 + 2 * k30 + k40)
        s[1] = q1 + h6 * (k11 + 2 * k21 + 2 * k31 + k41)
        s[2] = q2 + h6 * (k12 + 2 * k22 + 2 * k32 + k42)
        s[3] = q3 + h6 * (k13 + 2 * k23 + 2 * k33 + k43)
        s[4] = q4 + h6 * (k14 + 2 * k24 + 2 * k34 + k44)
        s[5] = q5 + h6 * (k15 + 2 * k25 + 2 * k35 + k45)
    if wrap:
        s[2] = wrap_angle_row(s[2])
        s[3] = wrap_angle_row(s[3])
    return sing


@numba.njit("void(float64[:, ::1], float64[:, ::1], float64, float64, int64, float64, float64, boolean, "
            "float64[:, ::1], boolean[::1])", **_JIT)
def advance_kernel(s, a, hitch, dt, substeps, min_speed, stall_accel, wrap, out, singular):
    """out[i]: ``substeps`` RK4 steps of length dt of the closed loop from s[i] with a[i] held (zero-order hold).

    singular[i]: row i touched |x5| < min_speed at some RK4 stage (where u = (0, stall_accel)).
    ``wrap``: wrap x3, x4 to [−π, π) at the end. ``out`` may be ``s`` (in place).
    """
    for i in range(s.shape[0]):
        if out is not s:
            for j in range(6):
                out[i, j] = s[i, j]
        singular[i] = advance_row(out[i], a[i, 0], a[i, 1], hitch, dt, substeps, min_speed, stall_accel, wrap)


def as_rows(arrays_widths) -> tuple[tuple[int, ...], list[np.ndarray]]:
    """Broadcast arrays to one leading batch shape and flatten them to rows for the batch kernels.

    ``arrays_widths``: (array, width) pairs; width is the trailing axis length, or None for an
    array without a trailing axis. Returns (lead, rows): the broadcast leading shape and, per
    array, a writeable C-contiguous float64 array of shape (n, width) (or (n,)), n = prod(lead).
    """
    lead = np.broadcast_shapes(*[a.shape[:-1] if w else a.shape for a, w in arrays_widths])
    out = []
    for a, w in arrays_widths:
        shape = lead + ((w,) if w else ())
        b = a if a.shape == shape else np.broadcast_to(a, shape)
        b = np.ascontiguousarray(b.reshape((-1, w) if w else (-1,)), dtype=np.float64)
        out.append(b if b.flags.writeable else b.copy())     # the kernels take writeable arrays
    return lead, out


def dynamics(x, u, hitch: float = 1.0) -> np.ndarray:
    """ẋ = f(x) + g·u, eq. (2). x: (..., 5), u: (..., 2). (:func:`dynamics_kernel`.)"""
    x = _as_batch(x, 5, "x")
    u = _as_batch(u, 2, "u")
    lead, (xr, ur) = as_rows([(x, 5), (u, 2)])
    out = np.empty((xr.shape[0], 5))
    dynamics_kernel(xr, ur, float(hitch), out)
    return out.reshape(lead + (5,))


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
    """z = φ(x, v1), eq. (5), shape (..., 6). (:func:`flat_kernel`.)"""
    x = _as_batch(x, 5, "x")
    v1 = np.asarray(v1, dtype=float)
    lead = x.shape[:-1]
    _, (xr, vr) = as_rows([(x, 5), (v1 if v1.shape == lead else np.broadcast_to(v1, lead), None)])
    out = np.empty((xr.shape[0], 6))
    flat_kernel(xr, vr, float(hitch), out)
    return out.reshape(lead + (6,))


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
    """u = A⁻¹(x)·((v1, a2) − b(x)), eq. (4). (:func:`feedback_kernel`.)

    A⁻¹ is written in closed form (det A = −x5/ℓ). Where |x5| < ``min_speed``
    the feedback is undefined: ``on_singular="raise"`` raises
    :class:`SingularFeedbackError`; ``"flag"`` returns ``(u, singular)`` with
    u = 0 on singular rows (never NaN).
    """
    x = _as_batch(x, 5, "x")
    a = _as_batch(a, 2, "a")
    v1 = np.asarray(v1, dtype=float)
    if on_singular not in ("raise", "flag"):
        raise ValueError(f"on_singular must be 'raise' or 'flag', got {on_singular!r}")
    lead, (xr, vr, ar) = as_rows([(x, 5), (v1, None), (a, 2)])
    u = np.empty((xr.shape[0], 2))
    singular = np.empty(xr.shape[0], dtype=bool)
    feedback_kernel(xr, vr, ar, float(hitch), float(min_speed), u, singular)
    if on_singular == "raise" and singular.any():
        raise SingularFeedbackError(
            f"flattened feedback undefined at tank speed x5 = {xr[singular, 4][0]!r} "
            f"(|x5| < min_speed = {min_speed}); the decoupling matrix A(x) has det −x5/ℓ")
    u = u.reshape(lead + (2,))
    if on_singular == "flag":
        return u, singular.reshape(lead)
    return u


def flat_dynamics(z, a) -> np.ndarray:
    """ż = f_z(z) + g_z·a, eq. (6)."""
    z = _as_batch(z, 6, "z")
    a = _as_batch(a, 2, "a")
    return np.stack([z[..., 2] * np.cos(z[..., 4]), z[..., 2] * np.sin(z[..., 4]), z[..., 3],
                     a[..., 0], z[..., 5], a[..., 1]], axis=-1)


def closed_loop_dynamics(s, a, hitch: float = 1.0, min_speed: float = DEFAULT_MIN_SPEED,
                         on_singular: str = "raise") -> np.ndarray:
    """d/dt of s = (x, v1) (..., 6) under the flattened feedback with input a (..., 2). (:func:`closed_loop_kernel`.)

    ``on_singular``: as :func:`flattened_feedback` (``"flag"``: u = 0 on singular rows; returns ṡ only).
    """
    s = _as_batch(s, 6, "s")
    a = _as_batch(a, 2, "a")
    if on_singular not in ("raise", "flag"):
        raise ValueError(f"on_singular must be 'raise' or 'flag', got {on_singular!r}")
    lead, (sr, ar) = as_rows([(s, 6), (a, 2)])
    out = np.empty((sr.shape[0], 6))
    singular = np.empty(sr.shape[0], dtype=bool)
    closed_loop_kernel(sr, ar, float(hitch), float(min_speed), 0.0, out, singular)
    if on_singular == "raise" and singular.any():
        raise SingularFeedbackError(
            f"flattened feedback undefined at tank speed x5 = {sr[singular, 4][0]!r} "
            f"(|x5| < min_speed = {min_speed}); the decoupling matrix A(x) has det −x5/ℓ")
    return out.reshape(lead + (6,))


def advance(s, a, hitch: float, dt: float, substeps: int = 1, min_speed: float = DEFAULT_MIN_SPEED,
            stall_accel: float = 0.0, wrap: bool = True):
    """``substeps`` classical RK4 steps of length dt of the closed loop from s (..., 6), a (..., 2) held.

    Returns (s_new, singular): ``singular`` (batch-shaped bool) marks rows that
    touched |x5| < ``min_speed`` at some RK4 stage; there u = (0, ``stall_accel``)
    (finite: never NaN). ``wrap``: headings x3, x4 wrapped to [−π, π) at the end.
    Same result as :func:`rk4_step` on :func:`closed_loop_dynamics` (``stall_accel = 0``),
    in one compiled call (:func:`advance_kernel`).
    """
    s = _as_batch(s, 6, "s")
    a = _as_batch(a, 2, "a")
    lead, (sr, ar) = as_rows([(s, 6), (a, 2)])
    out = np.empty_like(sr)
    singular = np.empty(sr.shape[0], dtype=bool)
    advance_kernel(sr, ar, float(hitch), float(dt), int(substeps), float(min_speed), float(stall_accel),
                   bool(wrap), out, singular)
    return out.reshape(lead + (6,)), singular.reshape(lead)


def rk4_step(f: Callable[[np.ndarray], np.ndarray], s: np.ndarray, dt: float) -> np.ndarray:
    """One classical Runge-Kutta 4 step of ṡ = f(s)."""
    k1 = f(s)
    k2 = f(s + 0.5 * dt * k1)
    k3 = f(s + 0.5 * dt * k2)
    k4 = f(s + dt * k3)
    return s + (dt / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
