"""Compiled (numba) core of the follow-set shield: the backup rollout and the accept/reject decision.

No gymnasium, no pymunk. Everything is composed from kernels written once
elsewhere: the closed loop :func:`followset.model.advance_row` (the env's own
RK4), eq. (5) :func:`followset.model.flat_coordinates_row`, the field Ψ, JΨ, HΨ as a
:class:`followset.tape.Tape` compiled by :func:`followset.tape.native_tape`, the tracking
controller :func:`followset.controller.beta_row`, the flat-mode envelope
:func:`trailer_env.kernels.envelope_row`, the continuous-time motion bound
:func:`trailer_env.motion.substep_motion_row` and the geometry
:func:`trailer_env.geometry.collision_row` (kept consistent with pymunk by
``tests/test_env_geometry.py`` and ``tests/test_shield.py``).

Parameters are named structures: the env's :data:`trailer_env.kernels.STEP_PARAMS` record,
this module's :data:`SHIELD_PARAMS` record (:func:`shield_params`), the field's
:class:`FieldTape` and the map's :class:`trailer_env.kernels.RobotGeometry`, whose ``reach``
is the robot's reach plus the largest margin a substep may ask (``max_margin``) and whose
``workspace`` is the map's box, not shrunk (the margins are per substep).

## What every rollout does (design ``docs/design/shield_proof.md`` §1, §3.4, §4)

* **One envelope** (claim 1 of the theorem in :mod:`trailer_env.shield`): the backup's input is
  applied the way the agent's is, a = envelope_row(z, clip(β1, ±max_jerk), clip(β2, ±max_turn_accel))
  (:func:`enveloped_backup`, the env's :data:`~trailer_env.kernels.STEP_PARAMS` limits), so every
  applied input is one of the agent's set A(z).
* **Gains by the tracking error** (A11): β uses the certified (k1, k0) where ξᵀ(P⊗I₂)ξ ≤ APPROACH_SWITCH·c
  (1 % above E's level) and the approach gains ``k1_approach``, ``k0_approach`` elsewhere
  (:func:`followset.controller.beta_core_row`); ξ does not depend on the gains, so the law is a function of
  the state, and a plan is reproduced by applying it at the current state.
* **Continuous time** (A8): before each RK4 substep, from the flat state at its start and the held input,
  :func:`~trailer_env.motion.substep_motion_row` bounds the path length s of every robot point and the
  hitch-angle change Δ over the substep. The substep is checked at BOTH ends with

      collision clearance ≥ m = max(collision_margin, max(s_trailer, s_tank)/2 + rk_eps)
      workspace clearance ≥ m_w = max(workspace_margin, same)
      |x3 − x4| ≤ hitch_bound − max(hitch_margin, Δ/2 + rk_eps_angle)

  (a point whose path has length ≤ s is, at every intermediate time, within s/2 of its position at one
  end; clearances are lower bounds of the Euclidean distance: the separating-axis gap along a unit axis
  is ≤ the distance). A substep whose margin exceeds ``max_margin`` (the broad phase's allowance) or is
  infinite is refused (status ``motion_bound``); an RK4 stage at the singular speed is ``singular``.
* **Proven end test** (A9): verified after at least ``min_steps`` periods when the tracking error
  ξ = (e, ė) satisfies ξᵀ(P⊗I₂)ξ ≤ c·(1 − 1e-9) and y lies in a pixel of V's depth raster (depth ≥ 0).

Outcomes (:data:`STATUS`): what a rollout proves about the *simulated model*.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numba
import numpy as np

from followset import model
from followset.controller import beta_core_row, error_level
from followset.raster import chebyshev_depth   # re-exported: the depth of :func:`followset.raster.depth_raster`
from followset.tape import Tape, call_native, native_address

from . import geometry, kernels
from .motion import substep_motion_row

__all__ = ["STATUS", "PHASES", "SHIELD_PARAMS", "shield_params", "FieldTape", "field_tape", "violation_code",
           "clearance_row", "substep_margins", "constant_speed_row", "enveloped_backup", "end_ok", "backup_rollout",
           "shield_check",
           "rollout_states", "depth_at", "chebyshev_depth", "compiled_entry", "RK_EPS", "RK_EPS_ANGLE",
           "RK_DT_MAX",
           "MAX_MOTION_MARGIN", "END_SLACK", "OUT_SIZE", "APPROACH_SWITCH", "MIN_APPROACH_E"]

# IEEE division (numba's error_model="numpy"): where the base field vanishes, Ψ_v = v·Ψ/|Ψ| is inf/NaN and the
# rollout reports it (status singular / non_finite) instead of raising ZeroDivisionError out of env.step
_JIT = dict(cache=True, nogil=True, error_model="numpy")

#: status codes of a check, by what they show
STATUS = ("verified", "collision", "workspace", "hitch", "singular", "no_convergence", "non_finite", "motion_bound")
#: where a check failed: the proposed step itself, or the backup rollout after it
PHASES = ("agent_step", "backup_rollout")

OK, COLLISION, WORKSPACE, HITCH, SINGULAR, NO_CONVERGENCE, NON_FINITE, MOTION_BOUND = range(8)

#: [m] assumption A2: bound on |RK4 state − continuous solution| of every robot point (position of the tank
#: and trailer centres + r × heading error) after one RK4 substep of length dt ≤ :data:`RK_DT_MAX`, from the
#: same state, inputs in the agent's set, z3 ∈ [min_speed, max_speed + 0.1], |z4| ≤ max_accel,
#: |z6| ≤ max_turn_rate
#: (ActionLimits defaults). Measured (tests/test_shield_proof.py::test_rk_eps_bounds_the_rk4_defect, 20 000 random
#: states and enveloped inputs, reference 64 substeps of dt/64): worst 4.6e-5 m at dt = 0.1 s (6.1e-5 m on a second
#: sample of 20 000 with z3 up to max_speed + 0.1 and 30% action-box corners); this is ≥ 16× the larger.
RK_EPS = 1e-3
#: [rad] the same for the hitch angle x3 − x4: measured worst 3.9e-5 rad (9.5e-5 rad on the second sample) at
#: dt = 0.1 s: ≥ 21× the larger.
RK_EPS_ANGLE = 2e-3
#: [s] the longest RK4 substep (control_period / substeps) for which :data:`RK_EPS` was measured; the shield
#: refuses a longer one (at dt = 0.2 s the defect is already 2.0e-3 m, at 0.5 s 0.27 m).
RK_DT_MAX = 0.1
#: [m] the largest per-substep motion margin allowed by default (the broad phase is sized for it)
MAX_MOTION_MARGIN = 0.5
#: [-] relative float slack of the end test ξᵀ(P⊗I₂)ξ ≤ c·(1 − END_SLACK)
END_SLACK = 1e-9
#: [-] the backup uses the certified gains (k1, k0) where ξᵀ(P⊗I₂)ξ ≤ APPROACH_SWITCH·c and its approach gains
#: elsewhere. 1 % above E's level: a ξ of E is classified "inside" unless the float ξ is off by more than ~0.5 %
#: of E's radius (its rounding error is ~1e-15 of |ẏ|, |ÿ|: the shield refuses approach gains for an E so small
#: that this could matter, :data:`MIN_APPROACH_E`), so the tail (ξ ∈ E at every sample, A5) runs the certified β.
APPROACH_SWITCH = 1.01
#: [-] smallest e_max / (max_speed + speed) for which approach gains are allowed (see :data:`APPROACH_SWITCH`)
MIN_APPROACH_E = 1e-9
#: length of :func:`shield_check`'s ``out`` array
OUT_SIZE = 11

#: The shield's parameters (numpy record dtype; build them with :func:`shield_params`): the certified tracking
#: gains ``k1`` [1/s], ``k0`` [1/s²], the approach gains ``k1_approach``, ``k0_approach`` (β outside
#: E(APPROACH_SWITCH·c); k1, k0 again for one pair everywhere) and ``min_z3`` [m/s] (β singular below); the
#: map's ``hitch_bound`` [rad] and the user floors ``hitch_margin`` [rad], ``collision_margin``,
#: ``workspace_margin`` [m];
#: ``max_margin`` [m] (largest per-substep margin, the broad-phase allowance of the geometry's ``reach``),
#: ``robot_reach`` [m] (the robot lies within this of the tank centre, no margin), the motion radii
#: ``r_trailer`` (trailer parts and hitch bar around the trailer centre) and ``r_tank`` [m], the RK4
#: defect bounds ``rk_eps`` [m], ``rk_eps_angle`` [rad]; the error set E = {ξᵀ(P⊗I₂)ξ ≤ c}: ``P11``,
#: ``P12``, ``P22`` [s², s³, s⁴ units of e, ė], ``c``; the raster of V (origin ``v_x0``, ``v_y0``,
#: pixel ``v_gx``, ``v_gy`` [m]), the grid of the INSIDE raster :func:`shield_check` reads (``in_x0``, ``in_y0``,
#: ``in_gx``, ``in_gy`` [m]) and the rollout length bounds ``max_steps``, ``min_steps`` (control periods).
SHIELD_PARAMS = np.dtype([("k1", np.float64), ("k0", np.float64), ("k1_approach", np.float64),
                          ("k0_approach", np.float64), ("min_z3", np.float64),
                          ("hitch_bound", np.float64), ("hitch_margin", np.float64),
                          ("collision_margin", np.float64), ("workspace_margin", np.float64),
                          ("max_margin", np.float64), ("robot_reach", np.float64), ("r_trailer", np.float64),
                          ("r_tank", np.float64), ("rk_eps", np.float64), ("rk_eps_angle", np.float64),
                          ("P11", np.float64), ("P12", np.float64), ("P22", np.float64), ("c", np.float64),
                          ("v_x0", np.float64), ("v_y0", np.float64), ("v_gx", np.float64), ("v_gy", np.float64),
                          ("in_x0", np.float64), ("in_y0", np.float64), ("in_gx", np.float64), ("in_gy", np.float64),
                          ("max_steps", np.int64), ("min_steps", np.int64)], align=True)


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
    """A field's Ψ, JΨ, HΨ tape and its compiled form :func:`followset.tape.native_tape` (build it with
    :func:`field_tape`; the kernels call it by ``fn_address``, bit for bit :func:`followset.tape.eval_tape`).

    ``speed`` > 0: the tape is the base field Ψ's and the kernels evaluate the constant-speed field
    Ψ_v = v·Ψ/|Ψ| from it by the chain rule (:func:`constant_speed_row`); 0: the tape's field as is."""

    code: np.ndarray     #: (L, 4) int64 instructions
    consts: np.ndarray   #: constants the instructions load
    outs: np.ndarray     #: (14,) int64 registers of Ψ (2), JΨ (4), HΨ (8)
    n_regs: int          #: registers the tape needs (regs[0], regs[1] = y)
    speed: float = 0.0   #: [m/s] v of Ψ_v = v·Ψ/|Ψ| applied on top of the tape, or 0
    fn_address: int = 0  #: :func:`followset.tape.native_address` of the tape: what the kernels call (0: none,
    #: every β is then singular); a number only :func:`field_tape` may set, valid in its process only

    def __reduce__(self):
        # the address is this process's: a copy or an unpickled tape takes its own (compiled there if needed)
        return _field_tape_of, (self.code, self.consts, self.outs, self.n_regs, self.speed)


def field_tape(tape: Tape, speed: float = 0.0) -> FieldTape:
    """:class:`FieldTape` of a :class:`followset.tape.Tape` (``field.tape(("psi", "jacobian", "hessian"))``).

    ``speed`` [m/s] (finite, ≥ 0): > 0 makes the kernels use Ψ_v = v·Ψ/|Ψ| of the tape's field Ψ (the
    symbolic tape of Ψ_v is 2-3× longer than Ψ's; the chain rule costs ~40 flops)."""
    speed = float(speed)
    if not (math.isfinite(speed) and speed >= 0.0):
        raise ValueError(f"field_tape: parameter 'speed' must be a finite number >= 0 [m/s], got {speed!r}")
    return FieldTape(tape.code, np.ascontiguousarray(tape.consts, dtype=np.float64), tape.outs, int(tape.n_regs),
                     speed, native_address(tape))


def _field_tape_of(code, consts, outs, n_regs, speed) -> FieldTape:
    return field_tape(Tape(code, consts, outs, n_regs), speed)


@numba.njit(**_JIT, _nrt=False)
def constant_speed_row(f, v):
    """In place on f (14,) = Ψ (2), JΨ (4, row-major), HΨ (8, [i, j, k] at 6 + 4i + 2j + k) at one point:
    the same of Ψ_v = v·Ψ/n, n = |Ψ| (chain rule; inf/NaN where Ψ = 0, which β then flags):

        n_j = Ψ_k J_kj / n,   n_jl = (J_kj J_kl + Ψ_k H_kjl)/n − n_j n_l / n
        ∂_j(Ψ_i/n) = J_ij/n − Ψ_i n_j/n²
        ∂_jl(Ψ_i/n) = H_ijl/n − (J_ij n_l + J_il n_j + Ψ_i n_jl)/n² + 2 Ψ_i n_j n_l/n³
    """
    p0, p1 = f[0], f[1]
    n = math.sqrt(p0 * p0 + p1 * p1)
    inv = 1.0 / n
    J00, J01, J10, J11 = f[2], f[3], f[4], f[5]
    nj0 = (p0 * J00 + p1 * J10) * inv
    nj1 = (p0 * J01 + p1 * J11) * inv
    n00 = (J00 * J00 + J10 * J10 + p0 * f[6] + p1 * f[10]) * inv - nj0 * nj0 * inv
    n01 = (J00 * J01 + J10 * J11 + p0 * f[7] + p1 * f[11]) * inv - nj0 * nj1 * inv
    n11 = (J01 * J01 + J11 * J11 + p0 * f[9] + p1 * f[13]) * inv - nj1 * nj1 * inv
    inv2 = inv * inv
    inv3 = inv2 * inv
    nj = (nj0, nj1)
    for i in range(2):
        pi = f[i]
        for j in range(2):
            for l in range(j, 2):
                Jij = f[2 + 2 * i + j]
                Jil = f[2 + 2 * i + l]
                njl_ = n00 if (j == 0 and l == 0) else (n11 if j == 1 else n01)
                h = (f[6 + 4 * i + 2 * j + l] * inv - (Jij * nj[l] + Jil * nj[j] + pi * njl_) * inv2
                     + 2.0 * pi * nj[j] * nj[l] * inv3)
                f[6 + 4 * i + 2 * j + l] = v * h
                f[6 + 4 * i + 2 * l + j] = v * h
    for i in range(2):
        pi = f[i]
        for j in range(2):
            f[2 + 2 * i + j] = v * (f[2 + 2 * i + j] * inv - pi * nj[j] * inv2)
    f[0] = v * p0 * inv
    f[1] = v * p1 * inv


# _nrt=False: takes arrays but allocates none, so a call does no reference counting
# (~100 ns per call saved in the shield's rollouts, which call these millions of times).
@numba.njit(**_JIT, _nrt=False)
def depth_at(y0, y1, depth, x0, yy0, gx, gy):
    """depth[i, j] at the raster pixel holding (y0, y1) (pixels of clearance inside the set); −1 off the raster."""
    u = (y0 - x0) / gx
    v = (y1 - yy0) / gy
    # compared as floats before the conversion: int() of inf or of a huge u is undefined in compiled code
    # (it gave a negative index, read outside the raster, for y0 = inf); NaN fails the test too
    if not (0.0 <= u < depth.shape[0] and 0.0 <= v < depth.shape[1]):
        return -1
    return depth[int(u), int(v)]                        # int = floor for u, v >= 0


@numba.njit(**_JIT, _nrt=False)
def end_ok(z0, z1, e0, e1, ed0, ed1, vdepth, sp):
    """The end test of a rollout (A9): ξᵀ(P⊗I₂)ξ ≤ c·(1 − END_SLACK) for ξ = (e, ė) and y = (z0, z1) in a
    pixel of V's depth raster (depth ≥ 0). ``sp``: one :data:`SHIELD_PARAMS` record."""
    if not error_level(e0, e1, ed0, ed1, sp.P11, sp.P12, sp.P22) <= sp.c * (1.0 - END_SLACK):
        return False
    return depth_at(z0, z1, vdepth, sp.v_x0, sp.v_y0, sp.v_gx, sp.v_gy) >= 0


@numba.njit(**_JIT, _nrt=False)
def clearance_row(q, sp, geom, P, Pn):
    """(collision clearance [m], workspace clearance [m], |hitch angle| [rad]) of state q (6,) (finite).

    Collision clearance: the smallest separating-axis gap of any robot part from any obstacle piece within
    ``geom.reach`` of the tank centre (a lower bound of the Euclidean distance; < 0: overlap; inf if no piece
    is that near, then the true clearance exceeds ``geom.reach − sp.robot_reach`` = the largest margin).
    Workspace clearance: min over the tank and trailer corners of the distance to the walls (< 0: outside);
    when the robot's reach disc is far from every wall and piece, the lower bound
    (distance of the tank centre to the walls) − robot_reach. P, Pn: (10, 2) work arrays.
    """
    d = q[2] - q[3]
    hd = abs(d)
    if hd > math.pi:
        hd = abs(model.wrap_angle_row(d))               # wrap only when needed (the modulo is slow)
    x0, x1 = q[0], q[1]
    reach = geom.reach
    ws = geom.workspace
    bbox = geom.bboxes
    far_ws = min(min(x0 - ws[0], ws[1] - x0), min(x1 - ws[2], ws[3] - x1))
    near = far_ws < reach
    if not near:
        for j in range(bbox.shape[0]):
            if x0 + reach >= bbox[j, 0] and x0 - reach <= bbox[j, 1] and x1 + reach >= bbox[j, 2] \
                    and x1 - reach <= bbox[j, 3]:
                near = True
                break
    if not near:
        return math.inf, far_ws - sp.robot_reach, hd
    depth = geometry.collision_row(x0, x1, q[2], q[3], geom.footprint, reach, geom.points, geom.normals,
                                   geom.starts, bbox, P, Pn)                  # fills P with the parts
    cw = math.inf
    for v in range(8):
        cw = min(cw, min(min(P[v, 0] - ws[0], ws[1] - P[v, 0]), min(P[v, 1] - ws[2], ws[3] - P[v, 1])))
    return depth, cw, hd


@numba.njit(**_JIT, _nrt=False)
def _verdict(cc, cw, hd, m, mw, mh, sp):
    """COLLISION / WORKSPACE / HITCH if a clearance is below its margin, else OK (hitch checked first)."""
    if not hd <= sp.hitch_bound - mh:
        return HITCH
    if not cc >= m:
        return COLLISION
    if not cw >= mw:
        return WORKSPACE
    return OK


@numba.njit(**_JIT, _nrt=False)
def violation_code(q, sp, geom, P, Pn, margin, ws_margin, hitch_margin):
    """What is violated at state q (6,) with these margins: OK, else COLLISION / WORKSPACE / HITCH / NON_FINITE.

    ``margin`` [m]: collision clearance asked (≤ geom.reach − sp.robot_reach, the broad phase's allowance);
    ``ws_margin`` [m]: workspace clearance asked; ``hitch_margin`` [rad]: |x3 − x4| ≤ sp.hitch_bound − this.
    ``sp``: one :data:`SHIELD_PARAMS` record; ``geom``: :class:`~trailer_env.kernels.RobotGeometry`.
    """
    for j in range(6):
        if not math.isfinite(q[j]):
            return NON_FINITE
    cc, cw, hd = clearance_row(q, sp, geom, P, Pn)
    return _verdict(cc, cw, hd, margin, ws_margin, hitch_margin, sp)


@numba.njit(**_JIT, _nrt=False)
def substep_margins(q, a1, a2, p, sp):
    """(collision margin, workspace margin [m], hitch margin [rad]) a substep from state q (6,) with (a1, a2)
    held must keep at both ends (design §4; :func:`trailer_env.motion.substep_motion_row` at the flat state of q)."""
    d = q[2] - q[3]
    z3 = q[4] * math.cos(d)                             # eq. (5), as followset.model.flat_coordinates_row
    z6 = q[4] * math.sin(d) / p.hitch
    return _flat_margins(z3, q[5], z6, a1, a2, p, sp)


@numba.njit(**_JIT, _nrt=False)
def _flat_margins(z3, z4, z6, a1, a2, p, sp):
    """:func:`substep_margins` from the flat state's z3 [m/s], z4 [m/s²], z6 [rad/s] at the substep start."""
    s_tr, s_tk, d_h = substep_motion_row(z3, z4, z6, a1, a2, p.dt, p.hitch, sp.r_trailer, sp.r_tank)
    half = 0.5 * max(s_tr, s_tk) + sp.rk_eps
    return (max(sp.collision_margin, half), max(sp.workspace_margin, half),
            max(sp.hitch_margin, 0.5 * d_h + sp.rk_eps_angle))


@numba.njit(**_JIT, _nrt=False)
def _checked_period(q, a1, a2, p, sp, geom, P, Pn, clr, z):
    """One control period of the env's RK4 with (a1, a2) held, in place on q, every substep checked at both
    ends with its own margins (:func:`substep_margins`); headings wrapped at the end as the env does.
    ``clr`` (3,): :func:`clearance_row` of q on entry, of the new q on return; ``z`` (6,): φ(q) on entry
    (eq. (5), :func:`followset.model.flat_coordinates_row`: the first substep's margins read its z3, z6, the
    same bits substep_margins computes). Returns the first failure or OK."""
    for i in range(p.substeps):
        if i == 0:
            m, mw, mh = _flat_margins(z[2], q[5], z[5], a1, a2, p, sp)
        else:
            m, mw, mh = substep_margins(q, a1, a2, p, sp)
        if not (m <= sp.max_margin and mw <= sp.max_margin and mh < sp.hitch_bound):
            return MOTION_BOUND
        c = _verdict(clr[0], clr[1], clr[2], m, mw, mh, sp)                  # the substep's start
        if c != OK:
            return c
        if model.advance_row(q, a1, a2, p.hitch, p.dt, 1, p.sim_min_speed, p.stall_accel, False):
            return SINGULAR                                                  # not the flat chain: no bound
        for j in range(6):
            if not math.isfinite(q[j]):
                return NON_FINITE
        clr[0], clr[1], clr[2] = clearance_row(q, sp, geom, P, Pn)
        c = _verdict(clr[0], clr[1], clr[2], m, mw, mh, sp)                  # the substep's end
        if c != OK:
            return c
    q[2] = model.wrap_angle_row(q[2])
    q[3] = model.wrap_angle_row(q[3])
    return OK


@numba.njit(**_JIT, _nrt=False)
def enveloped_backup(z3, z4, z6, b1, b2, p):
    """(a1, a2, c0, c1): the backup input applied as the agent's is, a = envelope_row(z, clip(b1, ±max_jerk),
    clip(b2, ±max_turn_accel)) with the env's limits ``p`` (one STEP_PARAMS record), and the normalized action
    c = (clip(b1)/max_jerk, clip(b2)/max_turn_accel) ∈ [−1, 1]² that asks for it in flat mode."""
    j = p.max_jerk
    t = p.max_turn_accel
    u1 = min(max(b1, -j), j)
    u2 = min(max(b2, -t), t)
    a1, a2 = kernels.envelope_row(z3, z4, z6, u1, u2, p.min_speed, p.max_speed, p.max_accel, p.max_turn_rate,
                                  p.envelope_gain)
    return a1, a2, u1 / j, u2 / t


@numba.njit(**_JIT, _nrt=False)
def _beta(q, p, sp, tape, f, z, b):
    """b (6,) = β(φ(q)) and the tracking errors for state q; returns True if β is singular or not finite
    (or if ``f`` is too short for the tape's outputs)."""
    z[0], z[1], z[2], z[3], z[4], z[5], c4, s4 = model.flat_coordinates_trig_row(q[0], q[1], q[2], q[3], q[4],
                                                                                 q[5], p.hitch)      # eq. (5)
    if tape.fn_address == 0 or call_native(tape.fn_address, z[0], z[1], tape.consts, f) == 0:
        for j in range(6):                                       # no field values (a FieldTape not made by
            b[j] = math.nan                                      # field_tape): nothing downstream may use b
        return True
    # Ψ, JΨ, HΨ at y: native_tape's straight-line code, called by address
    if tape.speed > 0.0:
        constant_speed_row(f, tape.speed)                        # Ψ_v = v·Ψ/|Ψ|
    # the certified gains on E(APPROACH_SWITCH·c) ⊃ E, the approach gains outside (the same pair when none)
    # (cos z5, sin z5 from eq. (5): the same bits beta_row computes from z5)
    sing = beta_core_row(z, f, c4, s4, sp.k1, sp.k0, sp.k1_approach, sp.k0_approach, sp.P11, sp.P12, sp.P22,
                         sp.c * APPROACH_SWITCH, sp.min_z3, b)
    return sing or not (math.isfinite(b[0]) and math.isfinite(b[1]))


@numba.njit(**_JIT, _nrt=False)
def _backup(q, p, sp, tape, vok, geom, clr, f, z, b, P, Pn):
    """:func:`backup_rollout` on the records p (:data:`~trailer_env.kernels.STEP_PARAMS`), sp (:data:`SHIELD_PARAMS`);
    ``clr``: :func:`clearance_row` of q; work arrays (overwritten) f (tape.outs.shape[0],), z, b (6,), P, Pn (10, 2)
    (the caller's: no allocation per rollout)."""
    max_steps, min_steps = sp.max_steps, sp.min_steps
    for k in range(max_steps + 1):
        if _beta(q, p, sp, tape, f, z, b):
            return SINGULAR, k
        if k >= min_steps and end_ok(z[0], z[1], b[2], b[3], b[4], b[5], vok, sp):
            return OK, k
        if k == max_steps:
            break
        a1, a2, _, _ = enveloped_backup(z[2], z[3], z[5], b[0], b[1], p)
        c = _checked_period(q, a1, a2, p, sp, geom, P, Pn, clr, z)
        if c != OK:
            return c, k + 1
    return NO_CONVERGENCE, max_steps


@numba.njit(**_JIT)
def backup_rollout(q, params, sparams, tape, vok, geom):
    """Follow the backup β for the field Ψ from q (6,) (changed in place) with the env's integrator, its
    input applied through the agent's envelope (:func:`enveloped_backup`).

    Every RK4 substep is checked at both ends with its continuous-time margins (:func:`substep_margins`).
    Verified once, after at least ``min_steps`` control periods, ξ = (e, ė) is in the error set and y in V
    (:func:`end_ok`; ``vok``: :func:`followset.raster.depth_raster` of V); NO_CONVERGENCE after ``max_steps``.
    params: the env's :data:`trailer_env.kernels.STEP_PARAMS` record, sparams: the :data:`SHIELD_PARAMS`
    record, tape: :class:`FieldTape`, geom: :class:`~trailer_env.kernels.RobotGeometry` (reach with the
    ``max_margin`` allowance, workspace not shrunk). Returns (status, control periods simulated).
    """
    sp = sparams[0]
    for j in range(6):
        if not math.isfinite(q[j]):
            return NON_FINITE, 0
    clr = np.empty(3)
    P = np.empty((10, 2))
    Pn = np.empty((10, 2))
    clr[0], clr[1], clr[2] = clearance_row(q, sp, geom, P, Pn)
    return _backup(q, params[0], sp, tape, vok, geom, clr, np.empty(tape.outs.shape[0]), np.empty(6), np.empty(6),
                   P, Pn)


@numba.njit(**_JIT)
def shield_check(s, act, a_in, flat_mode, params, sparams, tape, vok, inside, geom, out):
    """Decide one step: is the proposed action safe to apply at state s (6,)?

    The proposed flat input is the env's (``flat_mode``: the clipped action through
    the envelope, as :func:`trailer_env.kernels.single_step`; else ``a_in``). It is
    simulated for one control period (every substep checked), then the backup
    rollout runs from the resulting state (arguments as :func:`backup_rollout`). out (:data:`OUT_SIZE`,) =
    (agent a1, a2, backup a1, a2, e1, e2 at s, backup normalized c0, c1, agent normalized c0, c1, INSIDE flag);
    the backup is the enveloped β at s (:func:`enveloped_backup`), the next input of the last verified plan; the
    agent's normalized action is ``act`` clipped to [−1, 1]² (flat mode; ``act`` itself otherwise); the INSIDE
    flag is 1.0 if y after the agent's step (the state the env reaches when the action is accepted) lies on a
    pixel of ``inside`` (a coverage raster: ≥ 0 covered, on the grid ``sp.in_*``), 0.0 if not, NaN if the step
    failed. A non-finite ``act`` (flat mode) or ``a_in`` returns NON_FINITE in phase 0 before anything is
    simulated. Returns (status, phase, periods of the backup plan after the step).
    """
    if out.shape[0] < OUT_SIZE:                           # it writes out[0:OUT_SIZE]: never past a short array
        raise ValueError("shield_check: parameter 'out' must hold at least OUT_SIZE (11) numbers")
    out[10] = math.nan                                    # the INSIDE flag, set once the agent's step passed
    p = params[0]
    sp = sparams[0]
    f = np.empty(tape.outs.shape[0])
    w = np.empty(21)                                      # z, b, q, clr: one allocation (views below)
    z, b, q, clr = w[0:6], w[6:12], w[12:18], w[18:21]
    PP = np.empty((20, 2))
    P, Pn = PP[0:10], PP[10:20]
    _beta(s, p, sp, tape, f, z, b)                        # z = φ(s) (eq. (5)), b = β(z)
    if flat_mode:
        if not (math.isfinite(act[0]) and math.isfinite(act[1])):          # inf would clip to a finite action
            out[0] = out[1] = out[8] = out[9] = math.nan
            return NON_FINITE, 0, 0
        c0 = min(max(act[0], -1.0), 1.0)
        c1 = min(max(act[1], -1.0), 1.0)
        a1, a2 = kernels.envelope_row(z[2], z[3], z[5], c0 * p.max_jerk, c1 * p.max_turn_accel, p.min_speed,
                                      p.max_speed, p.max_accel, p.max_turn_rate, p.envelope_gain)
    else:
        a1, a2 = a_in[0], a_in[1]
        c0, c1 = act[0], act[1]
    out[0], out[1], out[8], out[9] = a1, a2, c0, c1
    out[2], out[3], out[6], out[7] = enveloped_backup(z[2], z[3], z[5], b[0], b[1], p)
    out[4], out[5] = b[2], b[3]
    if not (math.isfinite(a1) and math.isfinite(a2)):
        return NON_FINITE, 0, 0
    for j in range(6):
        if not math.isfinite(s[j]):
            return NON_FINITE, 0, 0
    q[:] = s
    clr[0], clr[1], clr[2] = clearance_row(q, sp, geom, P, Pn)
    c = _checked_period(q, a1, a2, p, sp, geom, P, Pn, clr, z)
    if c != OK:
        return c, 0, 0
    y0, y1, _, _, _, _ = model.flat_coordinates_row(q[0], q[1], q[2], q[3], q[4], q[5], p.hitch)    # eq. (5)
    out[10] = 1.0 if depth_at(y0, y1, inside, sp.in_x0, sp.in_y0, sp.in_gx, sp.in_gy) >= 0 else 0.0
    status, steps = _backup(q, p, sp, tape, vok, geom, clr, f, z, b, P, Pn)
    return status, 1, steps


def compiled_entry(dispatcher, *args):
    """``dispatcher`` (a numba function) compiled for the numba types of ``args`` (``numba.typeof`` of each;
    loaded from numba's disk cache when there), as a callable that skips numba's type dispatch on each call.

    Why: dispatch types every argument on every call, and typing the shield's NamedTuple arguments
    (:class:`FieldTape`, :class:`~trailer_env.kernels.RobotGeometry`) costs ~2-3 µs, ~1/15 of a decision.
    Contract: later calls pass arguments of exactly these types (arrays of the same dtype, dimension, layout
    and writability, records of the same dtype); nothing checks it, so use it only where the caller makes
    every argument itself (:meth:`trailer_env.shield.FollowSetShield.step`). Where ``dispatcher`` is not a
    numba dispatcher (``NUMBA_DISABLE_JIT=1`` makes it a plain function) or numba's ``compile`` does not
    return a callable, the dispatcher itself (always correct)."""
    compile_ = getattr(dispatcher, "compile", None)
    if compile_ is None:
        return dispatcher
    entry = compile_(tuple(numba.typeof(a) for a in args))
    return entry if callable(entry) else dispatcher


@numba.njit(**_JIT)
def rollout_states(s, params, sparams, n_steps, tape, out):
    """out (n_steps + 1, 6): the backup's states every control period from s, its input enveloped as in the
    rollouts (:func:`enveloped_backup`); no checks (for plots and tests)."""
    p = params[0]
    sp = sparams[0]
    f = np.empty(tape.outs.shape[0])
    z = np.empty(6)
    b = np.empty(6)
    q = s.copy()
    out[0] = q
    for k in range(n_steps):
        _beta(q, p, sp, tape, f, z, b)
        a1, a2, _, _ = enveloped_backup(z[2], z[3], z[5], b[0], b[1], p)
        model.advance_row(q, a1, a2, p.hitch, p.dt, p.substeps, p.sim_min_speed, p.stall_accel, True)
        out[k + 1] = q
