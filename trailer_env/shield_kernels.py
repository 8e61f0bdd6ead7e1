"""Compiled (numba) core of the follow-set shield: the backup rollout and the accept/reject decision.

No gymnasium, no pymunk. Everything is composed from kernels written once
elsewhere: the closed loop :func:`followset.model._advance_row` (the env's own
RK4), eq. (5) :func:`followset.model._flat`, the field Ψ, JΨ, HΨ as a
:class:`followset.tape.Tape` (:func:`followset.tape.eval_tape`), the tracking
controller :func:`followset.controller.beta_row`, the flat-mode envelope
:func:`trailer_env.kernels.envelope_row` and the geometry
:func:`trailer_env.geometry.collision_row` / :func:`~trailer_env.geometry.workspace_row`
(kept consistent with pymunk by ``tests/test_env_geometry.py`` and ``tests/test_shield.py``).

Outcomes (:data:`STATUS`): what a rollout proves about the *simulated model*.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from followset import model
from followset.controller import beta_row
from followset.tape import eval_tape

from . import geometry, kernels

__all__ = ["STATUS", "PHASES", "SHIELD_PARAMS", "violation_code", "backup_rollout", "shield_check", "depth_at",
           "required_margin", "chebyshev_depth"]

_JIT = dict(cache=True, nogil=True)

#: status codes of a check, by what they show
STATUS = ("verified", "collision", "workspace", "hitch", "singular", "no_convergence", "non_finite")
#: where a check failed: the proposed step itself, or the backup rollout after it
PHASES = ("agent_step", "backup_rollout")

#: layout of the float parameter vector ``sp``
SHIELD_PARAMS = ("k1", "k0", "min_z3", "hitch_limit", "e_tol", "ed_tol", "v_x0", "v_y0", "v_gx", "v_gy",
                 "margin_base", "margin_gain", "pole")

OK, COLLISION, WORKSPACE, HITCH, SINGULAR, NO_CONVERGENCE, NON_FINITE = range(7)


@numba.njit("void(int64[:, ::1], int16[:, ::1])", **_JIT)
def chebyshev_depth(bad, out):
    """out[i, j] = D − 1, D the Chebyshev distance (in pixels) from (i, j) to the nearest bad pixel or to
    the outside of the raster: the largest k with the (2k+1)² block around (i, j) all good (−1 if bad).

    Exact two-pass chamfer transform with unit weights on the 8 neighbours (the chessboard metric).
    """
    nx, ny = bad.shape
    big = nx + ny + 2
    d = np.empty((nx, ny), dtype=np.int64)
    for i in range(nx):
        for j in range(ny):
            if bad[i, j] != 0:
                d[i, j] = 0
            elif i == 0 or j == 0 or i == nx - 1 or j == ny - 1:
                d[i, j] = 1                                  # next to the outside
            else:
                d[i, j] = big
    for i in range(1, nx):
        for j in range(1, ny):
            v = d[i, j]
            v = min(v, d[i - 1, j] + 1, d[i, j - 1] + 1, d[i - 1, j - 1] + 1)
            if j + 1 < ny:
                v = min(v, d[i - 1, j + 1] + 1)
            d[i, j] = v
    for i in range(nx - 2, -1, -1):
        for j in range(ny - 2, -1, -1):
            v = d[i, j]
            v = min(v, d[i + 1, j] + 1, d[i, j + 1] + 1, d[i + 1, j + 1] + 1)
            if j - 1 >= 0:
                v = min(v, d[i + 1, j - 1] + 1)
            d[i, j] = v
    for i in range(nx):
        for j in range(ny):
            out[i, j] = min(d[i, j] - 1, 32000)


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
    """
    p = sp[12]
    return sp[10] + sp[11] * (2.0 * e / p + ed / (p * p))


@numba.njit(**_JIT, _nrt=False)
def _end_ok(z0, z1, e, ed, vdepth, sp):
    """The end condition of a backup rollout: small tracking errors and y deep enough inside V."""
    if e > sp[4] or ed > sp[5]:
        return False
    d = depth_at(z0, z1, vdepth, sp[6], sp[7], sp[8], sp[9])
    if d < 0:
        return False
    return d * min(sp[8], sp[9]) >= required_margin(e, ed, sp)


@numba.njit(**_JIT, _nrt=False)
def violation_code(q, sp, robot, reach, pts, nrm, start, bbox, ws, margin, P, Pn):
    """What is violated at state q (6,) with the safety margins: 0 nothing, else COLLISION / WORKSPACE / HITCH.

    ``reach`` already includes the collision margin (broad phase); ``ws`` is the workspace shrunk by its margin.
    """
    for j in range(6):
        if not math.isfinite(q[j]):
            return NON_FINITE
    d = q[2] - q[3]
    if abs(d) > sp[3] and abs(model._wrap(d)) > sp[3]:     # wrap only when needed (the modulo is slow)
        return HITCH
    # broad phase: the robot lies in the disc of radius reach − margin around the tank centre
    x0, x1 = q[0], q[1]
    near = not (x0 - reach >= ws[0] and x0 + reach <= ws[1] and x1 - reach >= ws[2] and x1 + reach <= ws[3])
    if not near:
        for j in range(bbox.shape[0]):
            if x0 + reach >= bbox[j, 0] and x0 - reach <= bbox[j, 1] and x1 + reach >= bbox[j, 2] \
                    and x1 - reach <= bbox[j, 3]:
                near = True
                break
    if not near:
        return OK
    depth = geometry.collision_row(x0, x1, q[2], q[3], robot, reach, pts, nrm, start, bbox, P, Pn)
    if depth < margin:
        return COLLISION
    if geometry.workspace_row(P, ws):
        return WORKSPACE
    return OK


@numba.njit(**_JIT, _nrt=False)
def _beta(q, p, sp, code, consts, outs, regs, f, z, b):
    """b (6,) = β(φ(q)) and the tracking errors for state q; returns True if β is singular."""
    z[0], z[1], z[2], z[3], z[4], z[5] = model._flat(q[0], q[1], q[2], q[3], q[4], q[5], p[7])    # eq. (5)
    regs[0] = z[0]
    regs[1] = z[1]
    eval_tape(code, consts, regs, outs, f)                       # Ψ, JΨ, HΨ at y
    return beta_row(z, f, sp[0], sp[1], sp[2], b)


@numba.njit(**_JIT, _nrt=False)
def _checked_period(q, a1, a2, p, substeps, sp, robot, reach, pts, nrm, start, bbox, ws, margin, P, Pn):
    """One control period of the env's RK4 with (a1, a2) held, in place on q, every substep checked
    (:func:`violation_code`); headings wrapped at the end as the env does. Returns the first violation or OK."""
    for _ in range(substeps):
        model._advance_row(q, a1, a2, p[7], p[8], 1, p[9], p[10], False)     # the env's RK4 substep
        c = violation_code(q, sp, robot, reach, pts, nrm, start, bbox, ws, margin, P, Pn)
        if c != OK:
            return c
    q[2] = model._wrap(q[2])
    q[3] = model._wrap(q[3])
    return OK


@numba.njit(**_JIT)
def backup_rollout(q, p, substeps, sp, max_steps, min_steps, code, consts, outs, n_regs, vok,
                   robot, reach, pts, nrm, start, bbox, ws, margin):
    """Follow the backup β for the field Ψ from q (6,) (changed in place) with the env's integrator.

    Every RK4 substep is checked (:func:`violation_code`). Verified once, after at
    least ``min_steps`` control periods, the tracking errors are small
    (|e| ≤ e_tol, |ė| ≤ ed_tol) and y lies at least :func:`required_margin` inside V
    (``vok``: :func:`trailer_env.shield.depth_raster` of V, in pixels);
    NO_CONVERGENCE after ``max_steps``. p: :data:`trailer_env.kernels.STEP_PARAMS`,
    sp: :data:`SHIELD_PARAMS`. Returns (status, control periods simulated).
    """
    regs = np.zeros(n_regs)
    f = np.empty(outs.shape[0])
    z = np.empty(6)
    b = np.empty(6)
    P = np.empty((10, 2))
    Pn = np.empty((10, 2))
    for k in range(max_steps + 1):
        if _beta(q, p, sp, code, consts, outs, regs, f, z, b):
            return SINGULAR, k
        if k >= min_steps and _end_ok(z[0], z[1], math.sqrt(b[2] * b[2] + b[3] * b[3]),
                                      math.sqrt(b[4] * b[4] + b[5] * b[5]), vok, sp):
            return OK, k
        if k == max_steps:
            break
        c = _checked_period(q, b[0], b[1], p, substeps, sp, robot, reach, pts, nrm, start, bbox, ws, margin, P, Pn)
        if c != OK:
            return c, k + 1
    return NO_CONVERGENCE, max_steps


@numba.njit(**_JIT)
def shield_check(s, act, a_in, flat_mode, p, substeps, sp, max_steps, min_steps, code, consts, outs, n_regs,
                 vok, robot, reach, pts, nrm, start, bbox, ws, margin, out):
    """Decide one step: is the proposed action safe to apply at state s (6,)?

    The proposed flat input is the env's (``flat_mode``: the clipped action through
    the envelope, as :func:`trailer_env.kernels.single_step`; else ``a_in``). It is
    simulated for one control period (every substep checked), then the backup
    rollout runs from the resulting state. out (6,) = (agent a1, a2, backup a1, a2,
    e1, e2 at s); the backup is β at s, the next action of the last verified plan.
    Returns (status, phase, periods of the backup plan after the step).
    """
    if flat_mode:
        c0 = min(max(act[0], -1.0), 1.0)
        c1 = min(max(act[1], -1.0), 1.0)
        zz = np.empty(6)
        zz[0], zz[1], zz[2], zz[3], zz[4], zz[5] = model._flat(s[0], s[1], s[2], s[3], s[4], s[5], p[7])
        a1, a2 = kernels.envelope_row(zz[2], zz[3], zz[5], c0 * p[0], c1 * p[1], p[2], p[3], p[4], p[5], p[6])
    else:
        a1, a2 = a_in[0], a_in[1]
    out[0], out[1] = a1, a2
    regs = np.zeros(n_regs)
    f = np.empty(outs.shape[0])
    z = np.empty(6)
    b = np.empty(6)
    _beta(s, p, sp, code, consts, outs, regs, f, z, b)
    out[2], out[3], out[4], out[5] = b[0], b[1], b[2], b[3]
    if not (math.isfinite(a1) and math.isfinite(a2)):
        return NON_FINITE, 0, 0
    q = s.copy()
    c = _checked_period(q, a1, a2, p, substeps, sp, robot, reach, pts, nrm, start, bbox, ws, margin,
                        np.empty((10, 2)), np.empty((10, 2)))
    if c != OK:
        return c, 0, 0
    status, steps = backup_rollout(q, p, substeps, sp, max_steps, min_steps, code, consts, outs, n_regs, vok,
                                   robot, reach, pts, nrm, start, bbox, ws, margin)
    return status, 1, steps


@numba.njit(**_JIT)
def rollout_states(s, p, substeps, sp, n_steps, code, consts, outs, n_regs, out):
    """out (n_steps + 1, 6): the backup's states every control period from s (no checks; for plots and tests)."""
    regs = np.zeros(n_regs)
    f = np.empty(outs.shape[0])
    z = np.empty(6)
    b = np.empty(6)
    q = s.copy()
    out[0] = q
    for k in range(n_steps):
        _beta(q, p, sp, code, consts, outs, regs, f, z, b)
        model._advance_row(q, b[0], b[1], p[7], p[8], substeps, p[9], p[10], True)
        out[k + 1] = q
