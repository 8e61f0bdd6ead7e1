"""The env's dynamics step: pure, batched, no gymnasium, no pymunk.

State s = (x1, x2, x3, x4, x5, v1) (..., 6): the robot state x of eq. (2) and
the flattened controller's internal state v1 (= z4, the trailer acceleration).
Everything here composes :mod:`followset.model` and
:class:`followset.controller.TrackingController`; eq. (2) is not rewritten.

* :func:`flat_input` maps a normalized action in [-1, 1]² to the flat input
  a = (a1, a2) of eq. (6), for both action modes;
* :func:`advance` integrates eq. (2) under the flattened feedback (4) with a
  held over one control period (RK4 substeps);
* :func:`rollout_field` is the same integrator driven by a field Ψ through the
  tracking controller, in numpy (the shield's own rollouts are compiled:
  :mod:`trailer_env.shield_kernels`, same kernels).

All functions take and return arrays with a leading batch shape, so the single
env (batch of one), the native vector env and the shield share them.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from followset import model
from followset.controller import TrackingController

from . import kernels
from .config import ActionLimits, SimConfig

__all__ = ["ConstantField", "flat_input", "advance", "initial_state", "rollout_field", "closed_loop_rhs"]


@dataclasses.dataclass(frozen=True, eq=False)
class ConstantField:
    """Ψ(y) ≡ v: a uniform desired velocity (batched, one per robot), JΨ = 0, HΨ = 0.

    Duck-types the part of :class:`followset.fields.VectorField` that
    :class:`~followset.controller.TrackingController` uses.
    """

    velocity: np.ndarray   # (..., 2) [m/s]

    def __call__(self, y):
        return np.broadcast_to(self.velocity, np.shape(y)).astype(float)

    def jacobian(self, y):
        return np.zeros(np.shape(y)[:-1] + (2, 2))

    def hessian(self, y):
        return np.zeros(np.shape(y)[:-1] + (2, 2, 2))


def velocity_command(s: np.ndarray, action: np.ndarray, limits: ActionLimits) -> np.ndarray:
    """Desired trailer velocity (..., 2) [m/s] in the world frame for ``velocity`` actions.

    a0 ∈ [-1, 1] -> speed in [min_speed, max_speed]; a1 ∈ [-1, 1] -> direction
    x4 + a1·max_heading_offset (left positive).
    """
    speed = limits.min_speed + 0.5 * (action[..., 0] + 1.0) * (limits.max_speed - limits.min_speed)
    theta = s[..., 3] + action[..., 1] * limits.max_heading_offset
    return np.stack([speed * np.cos(theta), speed * np.sin(theta)], axis=-1)


def _envelope(z: np.ndarray, a: np.ndarray, limits: ActionLimits) -> np.ndarray:
    """Clip flat inputs so z3 ∈ [min_speed, max_speed], |z4| ≤ max_accel, |z6| ≤ max_turn_rate.

    z3' = z4, z4' = a1 and z6' = a2 (eq. (6)): a1 may only move z4 toward the
    band [acc_lo(z3), acc_hi(z3)], which shrinks to a restoring acceleration
    k·(limit − z3) outside the speed band (k = g/2, g = envelope_gain).
    """
    lead, (zr, ar) = model.as_rows([(np.asarray(z, dtype=float), 6), (np.asarray(a, dtype=float), 2)])
    out = np.empty((zr.shape[0], 2))
    kernels.envelope_kernel(zr, ar, float(limits.min_speed), float(limits.max_speed), float(limits.max_accel),
                            float(limits.max_turn_rate), float(limits.envelope_gain), out)          # kernels.envelope_row per robot
    return out.reshape(lead + (2,))


def _velocity_envelope(z: np.ndarray, beta: np.ndarray, limits: ActionLimits) -> np.ndarray:
    """envelope(z, clip(β1, ±max_jerk), clip(β2, ±max_turn_accel)) (..., 2): the velocity mode's input
    (:func:`trailer_env.kernels.clipped_envelope_kernel` per robot; a direct call for (N, 6), (N, 2)
    float64 C arrays, the env's case)."""
    if not (z.ndim == 2 and beta.ndim == 2 and z.shape[0] == beta.shape[0] and z.shape[1] == 6
            and beta.shape[1] == 2 and z.dtype == np.float64 and beta.dtype == np.float64
            and z.flags.c_contiguous and beta.flags.c_contiguous):
        lead, (zr, br) = model.as_rows([(np.asarray(z, dtype=float), 6), (np.asarray(beta, dtype=float), 2)])
        return _velocity_envelope(zr, br, limits).reshape(lead + (2,))
    out = np.empty((z.shape[0], 2))
    kernels.clipped_envelope_kernel(z, beta, float(limits.max_jerk), float(limits.max_turn_accel),
                                    float(limits.min_speed), float(limits.max_speed), float(limits.max_accel),
                                    float(limits.max_turn_rate), float(limits.envelope_gain), out)
    return out


def flat_input(s: np.ndarray, action: np.ndarray, mode: str, limits: ActionLimits,
               hitch: float, z: np.ndarray | None = None) -> np.ndarray:
    """Flat input a (..., 2) of eq. (6) for normalized actions (..., 2) in [-1, 1]².

    ``mode="flat"``: a = (action0·max_jerk [m/s³], action1·max_turn_accel [rad/s²]),
    clipped by the (soft: overshoot < 0.1 m/s at the defaults) speed envelope. ``mode="velocity"``: β(z), the
    paper's tracking controller (ë + k1 ė + k0 e = 0) for the uniform field Ψ ≡ v_cmd, through the same
    envelope as flat mode (one envelope for everybody, ``docs/design/shield_proof.md`` §1):
    a = envelope(z, clip(β1, ±max_jerk), clip(β2, ±max_turn_accel)), so both modes apply only inputs of
    the set A(z) = {envelope(z, (c0·max_jerk, c1·max_turn_accel)) : c ∈ [−1, 1]²}; where z3 = 0 (β
    undefined) a = envelope(z, 0). ``z``: the flat state φ(s) if already computed.
    """
    s = np.asarray(s, dtype=float)
    action = np.asarray(action, dtype=float)
    if z is None:
        z = model.flat_from_state(s[..., :5], s[..., 5], hitch)    # eq. (5)
    if mode == "flat":
        a = np.stack([action[..., 0] * limits.max_jerk, action[..., 1] * limits.max_turn_accel], axis=-1)
        return _envelope(z, a, limits)
    if mode == "velocity":
        ctrl = TrackingController(ConstantField(velocity_command(s, action, limits)), hitch=hitch,
                                  k1=limits.tracking_k1, k0=limits.tracking_k0)
        beta, _ = ctrl(z, on_singular="flag")   # β = 0 where the trailer speed z3 = 0
        return _velocity_envelope(z, beta, limits)
    raise ValueError(f"action_mode must be one of ('velocity', 'flat'), got {mode!r}")


def closed_loop_rhs(s: np.ndarray, a: np.ndarray, hitch: float, sim: SimConfig, flags: list | None = None):
    """ṡ for s = (x, v1) under u = feedback (4) with flat input a; v̇1 = a1.

    Where the feedback is singular (|x5| < sim.min_speed, det A = −x5/ℓ) the tank
    instead accelerates straight ahead at ``sim.stall_accel`` (u = (0, stall_accel)),
    so the state never becomes NaN and leaves the singular set.
    (:func:`followset.model.closed_loop_kernel`, the kernel :func:`advance` integrates.)
    """
    s = np.asarray(s, dtype=float)
    a = np.asarray(a, dtype=float)
    lead, (sr, ar) = model.as_rows([(s, 6), (a, 2)])
    out = np.empty_like(sr)
    singular = np.empty(sr.shape[0], dtype=bool)
    model.closed_loop_kernel(sr, ar, float(hitch), float(sim.min_speed), float(sim.stall_accel), out, singular)
    if flags is not None and singular.any():
        flags.append(singular.reshape(lead))
    return out.reshape(lead + (6,))


def advance(s: np.ndarray, a: np.ndarray, hitch: float, sim: SimConfig):
    """One control period: RK4 substeps of the closed loop with a held. Returns (s_new, singular).

    ``singular`` (batch-shaped bool) marks robots that touched the singular set
    during the period (u = (0, ``sim.stall_accel``) there, see :func:`closed_loop_rhs`).
    Headings x3, x4 are wrapped to [−π, π). One call of the compiled
    :func:`followset.model.advance_kernel`.
    """
    return model.advance(s, a, hitch, sim.dt, sim.substeps, sim.min_speed, sim.stall_accel, wrap=True)


def initial_state(y, heading, speed, hitch: float) -> np.ndarray:
    """s (..., 6) at rest on a straight line: trailer centre y, x3 = x4 = heading, x5 = speed, v1 = 0."""
    y = np.asarray(y, dtype=float)
    heading = np.asarray(heading, dtype=float)
    speed = np.broadcast_to(np.asarray(speed, dtype=float), heading.shape)
    zero = np.zeros_like(heading)
    z = np.stack([y[..., 0], y[..., 1], speed, zero, heading, zero], axis=-1)   # eq. (5) with δ = 0
    x, v1 = model.state_from_flat(z, hitch)
    return np.concatenate([x, v1[..., None]], axis=-1)


def rollout_field(s0: np.ndarray, field, hitch: float, sim: SimConfig, n_steps: int,
                  k1: float = 2.0, k0: float = 1.0) -> np.ndarray:
    """States (n_steps + 1, ..., 6) while the trailer follows ``field`` (a = β(z) held per period).

    The same integrator as the env's step, without pymunk: for backup rollouts.
    """
    ctrl = TrackingController(field, hitch=hitch, k1=k1, k0=k0)
    s = np.array(s0, dtype=float)
    out = [s.copy()]
    for _ in range(n_steps):
        s, _ = advance(s, ctrl.action(s), hitch, sim)
        out.append(s.copy())
    return np.stack(out)
