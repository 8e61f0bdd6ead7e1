"""Compiled (numba) core of the follow-set shield: the backup rollout and the accept/reject decision.

No gymnasium, no pymunk. Everything is composed from kernels written once
elsewhere: the closed loop :func:`followset.model.advance_row` (the env's own
RK4), eq. (5) :func:`followset.model.flat_coordinates_row`, the field Ψ, JΨ, HΨ as a
:class:`followset.tape.Tape` (:func:`followset.tape.eval_tape`), the tracking
controller :func:`followset.controller.beta_row`, the flat-mode envelope
:func:`trailer_env.kernels.envelope_row` and the geometry
:func:`trailer_env.geometry.collision_row` / :func:`~trailer_env.geometry.workspace_row`
(kept consistent with pymunk by ``tests/test_env_geometry.py`` and ``tests/test_shield.py``).

Parameters are named structures: the env's :data:`trailer_env.kernels.STEP_PARAMS` record,
this module's :data:`SHIELD_PARAMS` record (:func:`shield_params`), the field's
:class:`FieldTape` and the map's :class:`trailer_env.kernels.RobotGeometry`.

Outcomes (:data:`STATUS`): what a rollout proves about the *simulated model*.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numba
import numpy as np

from followset import model
from followset.controller import beta_row
from followset.raster import chebyshev_depth   # re-exported: the depth of :func:`followset.raster.depth_raster`
from followset.tape import Tape, eval_tape

from . import geometry, kernels

__all__ = ["STATUS", "PHASES", "SHIELD_PARAMS", "shield_params", "FieldTape", "field_tape", "violation_code",
           "backup_rollout", "shield_check", "rollout_states", "depth_at", "required_margin", "chebyshev_depth"]

_JIT = dict(cache=True, nogil=True)

#: status codes of a check, by what they show
STATUS = ("verified", "collision", "workspace", "hitch", "singular", "no_convergence", "non_finite")
#: where a check failed: the proposed step itself, or the backup rollout after it
PHASES = ("agent_step", "backup_rollout")

#: The shield's parameters (numpy record dtype; build them with :func:`shield_params`): the tracking
#: gains ``k1`` [1/s], ``k0`` [1/s²] and ``min_z3`` [m/s] (β singular below), ``hitch_limit`` [rad]
#: (map bound − margin), the end tolerances ``e_tol`` [m/s], ``ed_tol`` [m/s²], the raster of V
#: (origin ``v_x0``, ``v_y0``, pixel ``v_gx``, ``v_gy`` [m]), the end clearance ``margin_base`` [m]
#: + ``margin_gain`` × drift bound at the error pole ``pole`` [1/s] (:func:`required_margin`),
#: ``collision_margin`` [m] and the rollout length bounds ``max_steps``, ``min_steps`` (control periods).
SHIELD_PARAMS = np.dtype([("k1", np.float64), ("k0", np.float64), ("min_z3", np.float64),
                          ("hitch_limit", np.float64), ("e_tol", np.float64), ("ed_tol", np.float64),
                          ("v_x0", np.float64), ("v_y0", np.float64), ("v_gx", np.float64), ("v_gy", np.float64),
                          ("margin_base", np.float64), ("margin_gain", np.float64), ("pole", np.float64),
                          ("collision_margin", np.float64), ("max_steps", np.int64), ("min_steps", np.int64)],
                         align=True)

OK, COLLISION, WORKSPACE, HITCH, SINGULAR, NO_CONVERGENCE, NON_FINITE = range(7)


def shield_params(**fields) -> np.ndarray:
    """The :data:`SHIELD_PARAMS` record (an array of shape (1,); the kernels read ``sp[0].k1`` …).

    Every field must be given by name (ValueError naming a missing or unknown one); values are
    stored as the dtype's float64 / int64. A record array crosses into numba as cheaply as a plain
    float array.
    """
    names = SHIELD_PARAMS.names
    unknown = sorted(set(fields) - set(names))
    missing = [n for n in names if n not in fields]
    if unknown or missing:
        raise ValueError(f"shield_params: unknown field(s) {unknown}, missing field(s) {missing}; "
                         f"the fields are {list(names)}")
    sp = np.zeros(1, dtype=SHIELD_PARAMS)
    for n in names:
        sp[0][n] = fields[n]
    return sp


class FieldTape(NamedTuple):
    """A field's Ψ, JΨ, HΨ tape as :func:`followset.tape.eval_tape` reads it (:func:`field_tape`)."""

    code: np.ndarray     #: (L, 4) int64 instructions
    consts: np.ndarray   #: constants the instructions load
    outs: np.ndarray     #: (14,) int64 registers of Ψ (2), JΨ (4), HΨ (8)
    n_regs: int          #: registers the tape needs (regs[0], regs[1] = y)


def field_tape(tape: Tape) -> FieldTape:
    """:class:`FieldTape` of a :class:`followset.tape.Tape` (``field.tape(("psi", "jacobian", "hessian"))``)."""
    return FieldTape(tape.code, tape.consts, tape.outs, int(tape.n_regs))


# _nrt=False: takes arrays but allocates none, so a call does no reference counting
# (~100 ns per call saved in the shield's rollouts, which call these millions of times).
@numba.njit(**_JIT, _nrt=False)
def depth_at(y0, y1, depth, x0, yy0, gx, gy):
    """depth[i, j] at the raster pixel holding (y0, y1) (pixels of clearance inside the set); −1 off the raster."""
    u = (y0 - x0) / gx
    v = (y1 - yy0) / gy
    if not (u >= 0.0 and v >= 0.0):
        return -1
    i = int(math.floor(u))
    j = int(math.floor(v))
    if i >= depth.shape[0] or j >= depth.shape[1]:
        return -1
    return depth[i, j]


@numba.njit(**_JIT, _nrt=False)
def required_margin(e, ed, sp):
    """Clearance [m] inside V asked of a rollout's end point with tracking errors |e| = e, |ė| = ed.

    With ë + k1·ė + k0·e = 0 critically damped at pole p (paper: k1 = 2, k0 = 1, p = 1),
    e(t) = (e0 + (ė0 + p·e0)·t)·e^(−pt), so the trailer's remaining drift from the field,
    ∫|e| dt, is at most 2|e0|/p + |ė0|/p². The margin is base + gain × that bound.
    ``sp``: one :data:`SHIELD_PARAMS` record (``shield_params(...)[0]``).
    """
    p = sp.pole
    return sp.margin_base + sp.margin_gain * (2.0 * e / p + ed / (p * p))


@numba.njit(**_JIT, _nrt=False)
def _end_ok(z0, z1, e, ed, vdepth, sp):
    """The end condition of a backup rollout: small tracking errors and y deep enough inside V."""
    if e > sp.e_tol or ed > sp.ed_tol:
        return False
    d = depth_at(z0, z1, vdepth, sp.v_x0, sp.v_y0, sp.v_gx, sp.v_gy)
    if d < 0:
        return False
    return d * min(sp.v_gx, sp.v_gy) >= required_margin(e, ed, sp)


@numba.njit(**_JIT, _nrt=False)
def violation_code(q, sp, geom, P, Pn):
    """What is violated at state q (6,) with the safety margins: 0 nothing, else COLLISION / WORKSPACE / HITCH.

    ``sp``: one :data:`SHIELD_PARAMS` record (hitch limit, collision margin); ``geom``: the
    :class:`~trailer_env.kernels.RobotGeometry` whose ``reach`` already includes the collision
    margin (broad phase) and whose ``workspace`` is shrunk by its margin. P, Pn: (10, 2) work arrays.
    """
    for j in range(6):
        if not math.isfinite(q[j]):
            return NON_FINITE
    d = q[2] - q[3]
    lim = sp.hitch_limit
    if abs(d) > lim and abs(model.wrap_angle_row(d)) > lim:     # wrap only when needed (the modulo is slow)
        return HITCH
    # broad phase: the robot lies in the disc of radius reach − margin around the tank centre
    x0, x1 = q[0], q[1]
    reach = geom.reach
    ws = geom.workspace
    bbox = geom.bboxes
    near = not (x0 - reach >= ws[0] and x0 + reach <= ws[1] and x1 - reach >= ws[2] and x1 + reach <= ws[3])
    if not near:
        for j in range(bbox.shape[0]):
            if x0 + reach >= bbox[j, 0] and x0 - reach <= bbox[j, 1] and x1 + reach >= bbox[j, 2] \
                    and x1 - reach <= bbox[j, 3]:
                near = True
                break
    if not near:
        return OK
    depth = geometry.collision_row(x0, x1, q[2], q[3], geom.footprint, reach, geom.points, geom.normals,
                                   geom.starts, bbox, P, Pn)
    if depth < sp.collision_margin:
        return COLLISION
    if geometry.workspace_row(P, ws):
        return WORKSPACE
    return OK


@numba.njit(**_JIT, _nrt=False)
def _beta(q, p, sp, tape, regs, f, z, b):
    """b (6,) = β(φ(q)) and the tracking errors for state q; returns True if β is singular."""
    z[0], z[1], z[2], z[3], z[4], z[5] = model.flat_coordinates_row(q[0], q[1], q[2], q[3], q[4], q[5],
                                                                    p.hitch)         # eq. (5)
    regs[0] = z[0]
    regs[1] = z[1]
    eval_tape(tape.code, tape.consts, regs, tape.outs, f)        # Ψ, JΨ, HΨ at y
    return beta_row(z, f, sp.k1, sp.k0, sp.min_z3, b)


@numba.njit(**_JIT, _nrt=False)
def _checked_period(q, a1, a2, p, sp, geom, P, Pn):
    """One control period of the env's RK4 with (a1, a2) held, in place on q, every substep checked
    (:func:`violation_code`); headings wrapped at the end as the env does. Returns the first violation or OK."""
    for _ in range(p.substeps):
        model.advance_row(q, a1, a2, p.hitch, p.dt, 1, p.sim_min_speed, p.stall_accel, False)   # one env substep
        c = violation_code(q, sp, geom, P, Pn)
        if c != OK:
            return c
    q[2] = model.wrap_angle_row(q[2])
    q[3] = model.wrap_angle_row(q[3])
    return OK


@numba.njit(**_JIT)
def _backup(q, p, sp, tape, vok, geom):
    """:func:`backup_rollout` on the records p (:data:`~trailer_env.kernels.STEP_PARAMS`), sp (:data:`SHIELD_PARAMS`)."""
    regs = np.zeros(tape.n_regs)
    f = np.empty(tape.outs.shape[0])
    z = np.empty(6)
    b = np.empty(6)
    P = np.empty((10, 2))
    Pn = np.empty((10, 2))
    max_steps, min_steps = sp.max_steps, sp.min_steps
    for k in range(max_steps + 1):
        if _beta(q, p, sp, tape, regs, f, z, b):
            return SINGULAR, k
        if k >= min_steps and _end_ok(z[0], z[1], math.sqrt(b[2] * b[2] + b[3] * b[3]),
                                      math.sqrt(b[4] * b[4] + b[5] * b[5]), vok, sp):
            return OK, k
        if k == max_steps:
            break
        c = _checked_period(q, b[0], b[1], p, sp, geom, P, Pn)
        if c != OK:
            return c, k + 1
    return NO_CONVERGENCE, max_steps


@numba.njit(**_JIT)
def backup_rollout(q, params, sparams, tape, vok, geom):
    """Follow the backup β for the field Ψ from q (6,) (changed in place) with the env's integrator.

    Every RK4 substep is checked (:func:`violation_code`). Verified once, after at
    least ``min_steps`` control periods, the tracking errors are small
    (|e| ≤ e_tol, |ė| ≤ ed_tol) and y lies at least :func:`required_margin` inside V
    (``vok``: :func:`followset.raster.depth_raster` of V, in pixels);
    NO_CONVERGENCE after ``max_steps``. params: the env's :data:`trailer_env.kernels.STEP_PARAMS`
    record, sparams: the :data:`SHIELD_PARAMS` record, tape: :class:`FieldTape`,
    geom: :class:`~trailer_env.kernels.RobotGeometry` with the shield's margins.
    Returns (status, control periods simulated).
    """
    return _backup(q, params[0], sparams[0], tape, vok, geom)


@numba.njit(**_JIT)
def shield_check(s, act, a_in, flat_mode, params, sparams, tape, vok, geom, out):
    """Decide one step: is the proposed action safe to apply at state s (6,)?

    The proposed flat input is the env's (``flat_mode``: the clipped action through
    the envelope, as :func:`trailer_env.kernels.single_step`; else ``a_in``). It is
    simulated for one control period (every substep checked), then the backup
    rollout runs from the resulting state (arguments as :func:`backup_rollout`). out (6,) =
    (agent a1, a2, backup a1, a2, e1, e2 at s); the backup is β at s, the next action of the
    last verified plan. Returns (status, phase, periods of the backup plan after the step).
    """
    p = params[0]
    sp = sparams[0]
    if flat_mode:
        c0 = min(max(act[0], -1.0), 1.0)
        c1 = min(max(act[1], -1.0), 1.0)
        zz = np.empty(6)
        zz[0], zz[1], zz[2], zz[3], zz[4], zz[5] = model.flat_coordinates_row(s[0], s[1], s[2], s[3], s[4], s[5],
                                                                              p.hitch)
        a1, a2 = kernels.envelope_row(zz[2], zz[3], zz[5], c0 * p.max_jerk, c1 * p.max_turn_accel, p.min_speed,
                                      p.max_speed, p.max_accel, p.max_turn_rate, p.envelope_gain)
    else:
        a1, a2 = a_in[0], a_in[1]
    out[0], out[1] = a1, a2
    regs = np.zeros(tape.n_regs)
    f = np.empty(tape.outs.shape[0])
    z = np.empty(6)
    b = np.empty(6)
    _beta(s, p, sp, tape, regs, f, z, b)
    out[2], out[3], out[4], out[5] = b[0], b[1], b[2], b[3]
    if not (math.isfinite(a1) and math.isfinite(a2)):
        return NON_FINITE, 0, 0
    q = s.copy()
    c = _checked_period(q, a1, a2, p, sp, geom, np.empty((10, 2)), np.empty((10, 2)))
    if c != OK:
        return c, 0, 0
    status, steps = _backup(q, p, sp, tape, vok, geom)
    return status, 1, steps


@numba.njit(**_JIT)
def rollout_states(s, params, sparams, n_steps, tape, out):
    """out (n_steps + 1, 6): the backup's states every control period from s (no checks; for plots and tests)."""
    p = params[0]
    sp = sparams[0]
    regs = np.zeros(tape.n_regs)
    f = np.empty(tape.outs.shape[0])
    z = np.empty(6)
    b = np.empty(6)
    q = s.copy()
    out[0] = q
    for k in range(n_steps):
        _beta(q, p, sp, tape, regs, f, z, b)
        model.advance_row(q, b[0], b[1], p.hitch, p.dt, p.substeps, p.sim_min_speed, p.stall_accel, True)
        out[k + 1] = q
