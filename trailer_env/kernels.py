"""Compiled (numba) pieces of the env's step: the flat-mode envelope, the lidar rays and the single-env step.

No gymnasium, no pymunk. The closed loop itself is :func:`followset.model.advance_row`
(the same kernel as :func:`followset.model.advance`, which the vector env and the
rollouts call); eq. (5) is :func:`followset.model.flat_coordinates_row`. The numpy API of
:mod:`trailer_env.dynamics` (``flat_input``'s envelope) and :mod:`trailer_env.world`
(ray end points) calls these kernels too, so each formula is written once.

:func:`single_step` does, for one robot and in one call, everything in
``TankTrailerEnv.step`` that is arithmetic (action check and clip, flat input,
RK4, eq. (5), observation entries 0-6, goal distance, hitch angle, the body
poses and the lidar ray end points for pymunk); :func:`finish_observation`
turns pymunk's lidar fractions into ranges and the float32 observation.

## Continuous time (design ``docs/design/shield_proof.md`` §4)

:func:`checked_period` runs a control period substep by substep and judges every
substep end (collision, workspace, hitch; the single env leaves the period end to
pymunk, the vector env judges it too) and computes ``swept``: the env cannot exclude
a violation between two checks. It compares lower bounds of the clearances
(:func:`clearance_row`, :data:`CLEAR_ROWS`) with the motion bounds of
:func:`trailer_env.motion.substep_motion_row` and the RK4 pose defect against the
exact flat solution (:func:`exact_flat_pose`). Far from everything (the usual case)
a *fast path* decides a whole period from the stored clearances and the motion
bounds alone, without geometry (~0.4 µs per period).

## Kernel parameters as named structures

* :data:`STEP_PARAMS`: the step's numbers (action scaling, envelope, hitch length,
  RK4 step, substeps, ...) as a numpy record, built in one place,
  :func:`step_params`. A record array of shape (1,) crosses into numba as cheaply as a
  plain float array (a named tuple of 15 numbers costs ~1.5 µs more per call); the
  kernels read ``params[0].hitch``.
* :class:`RobotGeometry`: the robot's footprint and the map's convex obstacle pieces,
  their normals, bounding boxes and the workspace (:func:`robot_geometry`, from a
  :class:`~trailer_env.geometry.MapGeometry`).
* :class:`LidarGeometry`: the lidar segments and ray directions (:func:`lidar_geometry`).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numba
import numpy as np

from followset import model
from followset.geometry import edge_normals

from . import geometry, rewards
from .config import ActionLimits, SimConfig
from .motion import substep_motion_row

__all__ = ["envelope_row", "envelope_kernel", "clipped_envelope_kernel",
           "ray_ends", "single_step", "finish_observation", "STEP_PARAMS",
           "step_params", "RobotGeometry", "robot_geometry", "LidarGeometry", "lidar_geometry", "COST_ROWS",
           "FLAG_ROWS", "obs_row", "observe_kernel", "vector_step", "CLEAR_ROWS", "clearance_row",
           "clearance_kernel", "exact_flat_pose", "checked_period", "POSE_SLACK", "clearance_pad", "check_body",
           "MID_COLLISION", "MID_WORKSPACE", "MID_HITCH", "SWEPT", "ASK_COLLISION", "ASK_WORKSPACE"]

_JIT = dict(cache=True, nogil=True)

#: The step parameters (numpy record dtype; build them with :func:`step_params`), field by field:
#: the flat-mode action scaling and envelope (:class:`~trailer_env.config.ActionLimits`:
#: ``max_jerk`` [m/s³], ``max_turn_accel`` [rad/s²], ``min_speed``, ``max_speed`` [m/s],
#: ``max_accel`` [m/s²], ``max_turn_rate`` [rad/s], ``envelope_gain`` [1/s]), the hitch length
#: ``hitch`` ℓ [m], the integrator (:class:`~trailer_env.config.SimConfig`: RK4 step ``dt`` [s],
#: ``substeps`` per control period, ``sim_min_speed`` [m/s] singular |x5|, ``stall_accel`` [m/s²]),
#: ``lidar_range`` [m], the map's ``hitch_bound`` [rad], ``terminate_on_violation`` and
#: ``clearance_pad`` [m] (the broad phase of :func:`clearance_row`, :func:`clearance_pad`).
STEP_PARAMS = np.dtype([("max_jerk", np.float64), ("max_turn_accel", np.float64), ("min_speed", np.float64),
                        ("max_speed", np.float64), ("max_accel", np.float64), ("max_turn_rate", np.float64),
                        ("envelope_gain", np.float64), ("hitch", np.float64), ("dt", np.float64),
                        ("sim_min_speed", np.float64), ("stall_accel", np.float64), ("lidar_range", np.float64),
                        ("hitch_bound", np.float64), ("substeps", np.int64), ("terminate_on_violation", np.int64),
                        ("clearance_pad", np.float64)],
                       align=True)

#: rows of the ``costs`` output of :func:`vector_step`: the cost channels, then their sum (0/1)
COST_ROWS = (*rewards.COST_CHANNELS, "cost")
#: rows of the ``flags`` output of :func:`vector_step` (``swept``: :func:`checked_period`)
FLAG_ROWS = ("is_success", "singular", "terminated", "swept")
#: rows of a clearance vector (:func:`clearance_row`) [m, m, m, m, m, rad]: SAT separation of the tank, the
#: trailer and the hitch bar from the obstacles; slack of the tank's and the trailer's corners inside the
#: workspace box; hitch margin = hitch bound − |x3 − x4|. Negative = that constraint is violated.
CLEAR_ROWS = ("tank", "trailer", "hitch_bar", "tank_walls", "trailer_walls", "hitch")
#: bits of the ``flags`` returned by :func:`single_step`: a violation at an intermediate substep end
#: (collision, workspace, hitch), ``swept`` (:func:`checked_period`), and "ask pymunk" for the period
#: end's collision / workspace verdict (unset where the clearance lower bounds exceed ``skip_clearance``)
MID_COLLISION, MID_WORKSPACE, MID_HITCH, SWEPT, ASK_COLLISION, ASK_WORKSPACE = 1, 2, 4, 8, 16, 32
#: [m] / [rad] added to every RK4 pose defect estimate of :func:`checked_period` (covers the Gauss-Legendre
#: quadrature of :func:`exact_flat_pose` and the float evaluation; the measured defects are 1e-7-1e-2)
POSE_SLACK = 1e-6


def clearance_pad(limits: ActionLimits, sim: SimConfig) -> float:
    """[m] broad-phase pad of :func:`clearance_row`: 0.25 m + 2·dt·max_speed (dt = RK4 step [s]).

    Obstacle pieces farther than the pad are not measured by separating axes but bounded by their
    bounding box's gap (> pad), so the pad only has to exceed half of a substep's motion bound for
    :func:`checked_period` to decide with the measured pieces: 2·pad ≥ 4·dt·max_speed > the envelope's
    worst tank-point path length (≈ 2.1·max_speed·dt, ``docs/design/shield_proof.md`` §4). Any pad
    is sound; a small one only makes ``swept`` more frequent.
    """
    return 0.25 + 2.0 * float(sim.dt) * float(limits.max_speed)


def step_params(limits: ActionLimits, sim: SimConfig, hitch: float, lidar_range: float, hitch_bound: float,
                terminate_on_violation: bool) -> np.ndarray:
    """The :data:`STEP_PARAMS` record (an array of shape (1,)) of an env: the one place it is built.

    ``hitch``: ℓ [m]; ``lidar_range``: the rays' max range [m]; ``hitch_bound``: the map's largest
    |x3 − x4| [rad]; ``terminate_on_violation``: a violation ends the episode (vector env).
    """
    p = np.zeros(1, dtype=STEP_PARAMS)
    r = p[0]
    for name in ("max_jerk", "max_turn_accel", "min_speed", "max_speed", "max_accel", "max_turn_rate",
                 "envelope_gain"):
        r[name] = float(getattr(limits, name))
    r["hitch"] = float(hitch)
    r["dt"] = float(sim.dt)
    r["substeps"] = int(sim.substeps)
    r["sim_min_speed"] = float(sim.min_speed)
    r["stall_accel"] = float(sim.stall_accel)
    r["lidar_range"] = float(lidar_range)
    r["hitch_bound"] = float(hitch_bound)
    r["terminate_on_violation"] = int(bool(terminate_on_violation))
    r["clearance_pad"] = clearance_pad(limits, sim)
    return p


class RobotGeometry(NamedTuple):
    """The robot and the map's obstacles as the compiled collision test reads them
    (:func:`trailer_env.geometry.collision_row`, :func:`~trailer_env.geometry.workspace_row`)."""

    footprint: np.ndarray   #: (5,) ℓ, tank length, tank width, trailer length, trailer width [m]
    reach: float            #: [m] broad phase: the robot lies within reach of the tank centre (plus any margin)
    points: np.ndarray      #: (V, 2) vertices of the convex obstacle pieces, piece after piece [m]
    normals: np.ndarray     #: (V, 2) unit edge normals, same rows
    offsets: np.ndarray     #: (V,) normal · vertex: piece j is {p : normals·p < offsets on its rows}
    starts: np.ndarray      #: (K + 1,) int64: piece j is rows starts[j]:starts[j + 1]
    bboxes: np.ndarray      #: (K, 4) piece bounding boxes (x0, x1, y0, y1) [m]
    workspace: np.ndarray   #: (4,) workspace box (x0, x1, y0, y1) [m] (shrunk by any margin)


class LidarGeometry(NamedTuple):
    """The lidar as :func:`trailer_env.geometry.lidar_row` reads it."""

    segments: np.ndarray    #: (S, 4) obstacle edges and workspace walls p, q [m]
    lengths: np.ndarray     #: (S,) |q − p| [m]
    dirs: np.ndarray        #: (R, 2) ray directions relative to the body heading (cos, sin)
    n_tank: int             #: rays 0 … n_tank − 1 start at the tank centre, the others at the trailer centre


def robot_geometry(geo: geometry.MapGeometry, collision_margin: float = 0.0,
                   workspace_margin: float = 0.0) -> RobotGeometry:
    """:class:`RobotGeometry` of a map; ``collision_margin`` [m] widens the broad phase (the shield asks
    that much clearance), ``workspace_margin`` [m] shrinks the workspace box."""
    pts, nrm, start, noff = geo.piece_arrays
    ws = geo.workspace_box + np.array([1.0, -1.0, 1.0, -1.0]) * float(workspace_margin)
    return RobotGeometry(geo.robot_footprint, float(geo.reach + collision_margin), pts, nrm, noff, start,
                         geo.piece_bboxes, np.ascontiguousarray(ws))


def check_body(robot: RobotGeometry) -> np.ndarray:
    """(12,) float64: the robot numbers the continuous-time checks read (:func:`clearance_row`,
    :func:`checked_period`): ℓ, tank length, tank width, trailer length, trailer width, reach [m]
    (:class:`RobotGeometry`), the workspace box x0, x1, y0, y1 [m], and the radii of the tank's and the
    trailer's corners around their centres, hypot(length/2, width/2) [m]."""
    f = robot.footprint
    radii = [math.hypot(0.5 * f[1], 0.5 * f[2]), math.hypot(0.5 * f[3], 0.5 * f[4])]
    return np.ascontiguousarray(np.concatenate([f, [robot.reach], robot.workspace, radii]), dtype=float)


def lidar_geometry(geo: geometry.MapGeometry) -> LidarGeometry:
    """:class:`LidarGeometry` of a map and its lidar configuration."""
    return LidarGeometry(geo.lidar_segments, geo.segment_lengths, geo.ray_dirs, int(geo.lidar.tank_rays))


@numba.njit(**_JIT)
def envelope_row(z3, z4, z6, a1, a2, min_speed, max_speed, max_accel, max_turn_rate, g):
    """Flat input (a1, a2) clipped so z3 ∈ [min_speed, max_speed], |z4| ≤ max_accel, |z6| ≤ max_turn_rate.

    See :func:`trailer_env.dynamics.flat_input` (the documentation of the rule).
    """
    k = 0.5 * g
    acc_hi = min(max_accel, k * (max_speed - z3))
    acc_lo = max(-max_accel, k * (min_speed - z3))
    acc_hi = max(acc_hi, acc_lo)
    a1 = min(max(a1, g * (acc_lo - z4)), g * (acc_hi - z4))            # np.clip(a1, lo, hi)
    a2 = min(max(a2, g * (-max_turn_rate - z6)), g * (max_turn_rate - z6))
    return a1, a2


@numba.njit("void(float64[:, ::1], float64[:, ::1], float64, float64, float64, float64, float64, float64[:, ::1])",
            **_JIT)
def envelope_kernel(z, a, min_speed, max_speed, max_accel, max_turn_rate, g, out):
    """out[i] = :func:`envelope_row` at (z[i], a[i]); z (N, 6), a (N, 2)."""
    for i in range(z.shape[0]):
        out[i, 0], out[i, 1] = envelope_row(z[i, 2], z[i, 3], z[i, 5], a[i, 0], a[i, 1], min_speed, max_speed,
                                            max_accel, max_turn_rate, g)


@numba.njit("void(float64[:, ::1], float64[:, ::1], float64, float64, float64, float64, float64, float64, float64, "
            "float64[:, ::1])", **_JIT)
def clipped_envelope_kernel(z, a, max_a1, max_a2, min_speed, max_speed, max_accel, max_turn_rate, g, out):
    """out[i] = :func:`envelope_row` at (z[i], clip(a[i, 0], ±max_a1), clip(a[i, 1], ±max_a2)); z (N, 6),
    a (N, 2). The velocity mode's input (max_a1 = max_jerk [m/s³], max_a2 = max_turn_accel [rad/s²]):
    the flat-mode set A(z), :func:`trailer_env.dynamics.flat_input`."""
    for i in range(z.shape[0]):
        a1 = min(max(a[i, 0], -max_a1), max_a1)
        a2 = min(max(a[i, 1], -max_a2), max_a2)
        out[i, 0], out[i, 1] = envelope_row(z[i, 2], z[i, 3], z[i, 5], a1, a2, min_speed, max_speed, max_accel,
                                            max_turn_rate, g)


@numba.njit(**_JIT)
def ray_ends(points, x3, x4, dirs, n_tank, max_range):
    """points[2 + k] = end of lidar ray k, from points[0] (tank centre, around x3) for k < n_tank,
    else from points[1] (trailer centre, around x4): origin + max_range·(cos, sin)(heading + offset k)
    (:func:`trailer_env.geometry.ray_dir`, the same directions as the numpy geometry)."""
    c3, s3 = math.cos(x3), math.sin(x3)
    c4, s4 = math.cos(x4), math.sin(x4)
    for k in range(dirs.shape[0]):
        if k < n_tank:
            o = 0
            d0, d1 = geometry.ray_dir(c3, s3, dirs, k)
        else:
            o = 1
            d0, d1 = geometry.ray_dir(c4, s4, dirs, k)
        points[2 + k, 0] = points[o, 0] + max_range * d0
        points[2 + k, 1] = points[o, 1] + max_range * d1


@numba.njit(**_JIT)
def obs_row(s, z, gx, gy, out):
    """out[0:7] = observation entries 0-6 (unclipped) of one robot: z3, z4, z6, x5, hitch angle,
    goal centre − trailer centre along x4 and left of x4 (:mod:`trailer_env.observation`)."""
    dx = gx - z[0]
    dy = gy - z[1]
    c = math.cos(s[3])
    sn = math.sin(s[3])
    out[0], out[1], out[2], out[3], out[4] = z[2], z[3], z[5], s[4], model.wrap_angle_row(s[2] - s[3])
    out[5] = c * dx + sn * dy
    out[6] = -sn * dx + c * dy


@numba.njit(**_JIT)
def _clip_f32(v, lo, hi):
    return np.float32(min(max(v, np.float64(lo)), np.float64(hi)))


@numba.njit(**_JIT)
def observe_kernel(s, z, goal, ranges, low, high, out):
    """out (N, 7 + R) float32 = clip((obs_row, ranges), low, high) for s, z (N, 6), goal (N, 2), ranges (N, R)."""
    buf = np.empty(7)
    for i in range(s.shape[0]):
        obs_row(s[i], z[i], goal[i, 0], goal[i, 1], buf)
        for j in range(7):
            out[i, j] = _clip_f32(buf[j], low[j], high[j])
        for k in range(ranges.shape[1]):
            out[i, 7 + k] = _clip_f32(ranges[i, k], low[7 + k], high[7 + k])


# ------------------------------------------------------------------ continuous-time checks (design §4)
@numba.njit(**_JIT, _nrt=False)
def clearance_row(x0, x1, x2, x3, body, pad, pts, nrm, starts, bboxes, hitch_bound, P, Pn, out):
    """out (6,) = lower bounds of the clearances (:data:`CLEAR_ROWS`) of one robot at x = (x0, x1, x2, x3)
    (tank centre [m], tank heading, trailer heading [rad]); negative = violated.

    * out[0:3]: tank rectangle, trailer rectangle, hitch segment against the obstacle pieces [m]. A piece
      whose bounding box meets the square of half-side reach + pad around the tank centre (the robot lies
      within ``reach`` = body[5] of it) is measured by the SAT separation (:func:`trailer_env.geometry.sat_row`):
      a positive separation g along an axis n is a lower bound of the Euclidean distance (for a ∈ part,
      b ∈ piece: |b − a| ≥ n·(b − a) ≥ g), a negative one is minus a penetration depth. Any other piece is
      bounded by the L∞ gap between that square (grown by reach only) and its bounding box (≥ pad, a lower
      bound of the distance). inf if the map has no obstacle. min(out[0:3]) < 0 exactly where
      :func:`~trailer_env.geometry.collision_row` < 0 (the same :func:`sat_row` calls on every piece that
      can overlap).
    * out[3], out[4]: min over the tank's (trailer's) 4 corners of the slack to the workspace box
      body[6:10] = (x0, x1, y0, y1) [m]. A rectangle's points are convex combinations of its corners, so this is the
      smallest slack of any point of it; < 0 exactly where :func:`~trailer_env.geometry.workspace_row` is True.
    * out[5] = hitch_bound − |wrap(x2 − x3)| [rad]: < 0 exactly where the hitch cost channel is 1.

    Each entry is a lower bound of a 1-Lipschitz function of its points' positions (the hitch margin of
    the angle): what :func:`checked_period` needs. ``body``: :func:`check_body`; pieces as
    :class:`RobotGeometry`; P, Pn: (10, 2) work arrays (P holds the parts on return).
    Domain: finite x, pad ≥ 0 [m]; no allocation.
    """
    geometry.parts_row(x0, x1, x2, x3, body[0], body[1], body[2], body[3], body[4], P)
    edge_normals(P, 0, 4, Pn)
    edge_normals(P, 4, 4, Pn)
    edge_normals(P, 8, 2, Pn)
    c_tank = np.inf
    c_trailer = np.inf
    c_bar = np.inf
    reach = body[5]
    r = reach + pad
    for j in range(bboxes.shape[0]):
        if not (x0 + r >= bboxes[j, 0] and x0 - r <= bboxes[j, 1] and x1 + r >= bboxes[j, 2]
                and x1 - r <= bboxes[j, 3]):
            gap = max(bboxes[j, 0] - (x0 + reach), (x0 - reach) - bboxes[j, 1], bboxes[j, 2] - (x1 + reach),
                      (x1 - reach) - bboxes[j, 3])                 # L∞ gap > pad: a distance lower bound
            c_tank = min(c_tank, gap)
            c_trailer = min(c_trailer, gap)
            c_bar = min(c_bar, gap)
            continue
        q0, k = starts[j], starts[j + 1] - starts[j]
        c_tank = min(c_tank, geometry.sat_row(P, Pn, 0, 4, pts, nrm, q0, k))
        c_trailer = min(c_trailer, geometry.sat_row(P, Pn, 4, 4, pts, nrm, q0, k))
        c_bar = min(c_bar, geometry.sat_row(P, Pn, 8, 2, pts, nrm, q0, k))
    out[0] = c_tank
    out[1] = c_trailer
    out[2] = c_bar
    for b in range(2):
        m = np.inf
        for v in range(4 * b, 4 * b + 4):
            m = min(m, P[v, 0] - body[6], body[7] - P[v, 0], P[v, 1] - body[8], body[9] - P[v, 1])
        out[3 + b] = m
    out[5] = hitch_bound - abs(model.wrap_angle_row(x2 - x3))


@numba.njit(**_JIT)
def clearance_kernel(x, body, pad, pts, nrm, starts, bboxes, hitch_bound, out):
    """out[i] (6,) = :func:`clearance_row` of state x[i] (x: (N, ≥4) C-contiguous; body: :func:`check_body`)."""
    P = np.empty((10, 2))
    Pn = np.empty((10, 2))
    for i in range(x.shape[0]):
        clearance_row(x[i, 0], x[i, 1], x[i, 2], x[i, 3], body, pad, pts, nrm, starts, bboxes, hitch_bound, P, Pn,
                      out[i])


# Gauss-Legendre, 4 nodes on [0, 1] (exact for degree 7): nodes 1/2 ± u_k/2, weights w_k/2
_GL_U0, _GL_U1 = 0.3399810435848563, 0.8611363115940526
_GL_W0, _GL_W1 = 0.6521451548625461, 0.3478548451374538


@numba.njit(**_JIT, _nrt=False)
def exact_flat_pose(y0, y1, z3, z4, z5, z6, a1, a2, t0, t1):
    """The trailer centre at t1 [s] of the exact flat chain (eq. (6)) from flat state (·, ·, z3, z4, z5, z6)
    at t = 0 with (a1, a2) held, given its value (y0, y1) [m] at t0: (y0 + Δ0, y1 + Δ1) with

        Δ = ∫_{t0}^{t1} z3(t)·(cos z5(t), sin z5(t)) dt,
        z3(t) = z3 + z4 t + a1 t²/2,  z5(t) = z5 + z6 t + a2 t²/2,

    by 4-point Gauss-Legendre (error ≤ 6e-10·τ·max|z3|·(τ·max|ż5|)⁸ plus terms of the same order in the
    polynomials' coefficients, τ = t1 − t0: below 1e-9 m for τ ≤ 0.5 s at the envelope's rates).
    Domain: finite numbers, t1 ≥ t0 ≥ 0.
    """
    tau = t1 - t0
    s0 = 0.0
    s1 = 0.0
    for k in range(4):
        u = _GL_U0 if k < 2 else _GL_U1
        w = _GL_W0 if k < 2 else _GL_W1
        t = t0 + 0.5 * tau * (1.0 + (u if k % 2 == 0 else -u))
        v = z3 + t * (z4 + 0.5 * a1 * t)
        h = z5 + t * (z6 + 0.5 * a2 * t)
        s0 += w * v * math.cos(h)
        s1 += w * v * math.sin(h)
    return y0 + 0.5 * tau * s0, y1 + 0.5 * tau * s1


@numba.njit(**_JIT, _nrt=False)
def checked_period(s, z, a1, a2, p, body, pts, nrm, starts, bboxes, c, cn, check_last, P, Pn):
    """One control period of RK4 substeps (:func:`followset.model.advance_row`, one substep per call:
    the same arithmetic as ``advance_row(s, ..., substeps)``) with the env's verdict at every substep end
    and the continuous-time ``swept`` flag. In place on s (6,) (headings wrapped at the end).

    z (6,): the flat state φ(s) at the period start (read); (a1, a2): the held flat input [m/s³, rad/s²];
    p: the :data:`STEP_PARAMS` record (``params[0]``); body: :func:`check_body`; pts … bboxes: the
    obstacle pieces (:class:`RobotGeometry`); c (6,): lower bounds of the clearances (:data:`CLEAR_ROWS`)
    of s on input (:func:`clearance_row`, or this function's output; c[0] = NaN: not known, measured
    here first, e.g. after a reset), of the period's end state on return; cn (6,), P, Pn (10, 2):
    scratch. Allocates nothing (no reference counting either).

    Returns (singular, collision, workspace, hitch, swept):

    * collision / workspace / hitch: that constraint is violated at some substep end 1 … n − 1, and also
      at n if ``check_last`` (the single env judges the period end with pymunk);
    * swept: the env cannot exclude a violation of the continuous-time solution between two checks.

    **Why.** Let c⁰ be the clearances at the period start (the env's state, where the RK4 states and the
    exact solution coincide). Over substep j (t_{j−1} to t_j) the exact flat chain from z with the input
    held (eq. (6)) is polynomial in t (:mod:`trailer_env.motion`), so ``substep_motion_row`` at z(t_{j−1})
    bounds the path length s_j of every point of each part (tank points, trailer points; a hitch-bar
    point is a convex combination of the two centres: max of the centre bounds) and the variation of
    the hitch angle; S_j = s_1 + … + s_j. Each clearance is 1-Lipschitz in its points' positions, so:

    1. *fast path* (every check of the period at once, no geometry): the exact solution keeps
       clearance ≥ c⁰ − S_j up to t_j, and the RK4 state at t_j keeps ≥ c⁰ − D_j, where D_j bounds how far
       any point of the part is from its start position in the RK4 pose (centre displacement + radius ×
       heading change; a rotation by θ moves a point at radius ρ by 2ρ·sin(θ/2) ≤ ρθ). If c⁰ > S_j and
       c⁰ − D_j > 0 for every part, substep j has no violation at its check and none between; the stored
       clearance is the lower bound c⁰ − D_n.
    2. *measured path* (from the first substep where 1 fails, to the period end): the clearances c_j of
       the RK4 state (:func:`clearance_row`), and its pose defect e_j against the exact solution
       (:func:`exact_flat_pose`, heading errors × the parts' radii, + :data:`POSE_SLACK`). The exact
       solution has clearance ≥ L_j = max(c⁰ − S_j, c_j − e_j) at t_j, and a point with clearance L_{j−1},
       L_j at the two ends of a path of length ≤ s_j keeps ≥ max(L_{j−1} − l, L_j − (s_j − l)) ≥
       (L_{j−1} + L_j − s_j)/2 in between: substep j is proven clear if L_{j−1} + L_j > s_j.

    swept is True if some part fails both, or if an RK4 stage was singular (the flat chain does not hold
    there). A step with a violation at a check has a negative clearance there, so it is swept too unless
    the motion bound proves the crossing happened at the check itself (it never does in practice).

    Domain: finite s, z, a1, a2; p.substeps ≥ 1, p.dt > 0. No allocation.
    """
    n = p.substeps
    dt = p.dt
    hitch = p.hitch
    pad = p.clearance_pad
    hb = p.hitch_bound
    r_tank = body[10]                                        # [m] tank corners from its centre
    r_trailer = body[11]                                     # [m] trailer corners from its centre
    if not c[0] == c[0]:                                     # NaN: the start's clearances are not known yet
        clearance_row(s[0], s[1], s[2], s[3], body, pad, pts, nrm, starts, bboxes, hb, P, Pn, c)
    z3, z4, z5, z6 = z[2], z[3], z[4], z[5]
    x0, x1, x2, x3 = s[0], s[1], s[2], s[3]                 # the start pose
    c_tank, c_trailer, c_bar = c[0], c[1], c[2]              # c⁰
    w_tank, w_trailer, m_hitch = c[3], c[4], c[5]
    S_tank = 0.0                                             # S_j, per part
    S_trailer = 0.0
    S_bar = 0.0
    S_hitch = 0.0
    D_tank = 0.0                                             # D_j, per part
    D_trailer = 0.0
    D_hitch = 0.0
    ye0, ye1 = z[0], z[1]                                    # exact trailer centre, at t_y
    t_y = 0.0
    L0 = c_tank                                              # L_{j−1} per part (measured path)
    L1 = c_trailer
    L2 = c_bar
    L3 = w_tank
    L4 = w_trailer
    L5 = m_hitch
    fast = True
    sing = False
    collision = False
    workspace = False
    hitch_v = False
    swept = False
    for j in range(n):
        t = j * dt
        t1 = (j + 1) * dt
        # motion bounds of the exact solution over [t, t1] from its flat state at t, (M1)-(M3)
        zt3 = z3 + t * (z4 + 0.5 * a1 * t)
        zt4 = z4 + a1 * t
        zt6 = z6 + a2 * t
        s_trailer, s_tank, d_hitch = substep_motion_row(zt3, zt4, zt6, a1, a2, dt, hitch, r_trailer, r_tank)
        s_bar = max(s_trailer, s_tank)
        if not (fast and s_bar < np.inf and c_bar > S_bar + s_bar):
            s_y, s_c, _ = substep_motion_row(zt3, zt4, zt6, a1, a2, dt, hitch, 0.0, 0.0)
            s_bar = max(s_y, s_c)                      # the two centres: every hitch-bar point
        Sp_tank, Sp_trailer, Sp_bar, Sp_hitch = S_tank, S_trailer, S_bar, S_hitch     # S_{j−1}
        S_tank += s_tank
        S_trailer += s_trailer
        S_bar += s_bar
        S_hitch += d_hitch
        last = j == n - 1
        # RK4; the headings are wrapped after the checks (wrap_angle_row, as advance_row(..., wrap=True)
        # does: the same arithmetic), so that their changes since the start are plain differences here
        sing |= model.advance_row(s, a1, a2, hitch, dt, 1, p.sim_min_speed, p.stall_accel, False)
        if fast:
            dxc = math.hypot(s[0] - x0, s[1] - x1)                 # tank centre displacement
            d3 = abs(s[2] - x2)
            d4 = abs(s[3] - x3)
            D_tank = dxc + r_tank * d3
            D_bar = dxc + hitch * d4                              # y = x_c − ℓ(cos x4, sin x4), eq. (3)
            D_trailer = D_bar + r_trailer * d4
            D_hitch = abs((s[2] - s[3]) - (x2 - x3))
            # "proven" written with > so that a NaN reads as not proven
            if (c_tank > S_tank and c_trailer > S_trailer and c_bar > S_bar and w_tank > S_tank
                    and w_trailer > S_trailer and m_hitch > S_hitch and c_tank - D_tank > 0.0
                    and c_trailer - D_trailer > 0.0 and c_bar - D_bar > 0.0 and w_tank - D_tank > 0.0
                    and w_trailer - D_trailer > 0.0 and m_hitch - D_hitch > 0.0):
                if last:
                    c[0], c[1], c[2] = c_tank - D_tank, c_trailer - D_trailer, c_bar - D_bar
                    c[3], c[4], c[5] = w_tank - D_tank, w_trailer - D_trailer, m_hitch - D_hitch
                    s[2] = model.wrap_angle_row(s[2])
                    s[3] = model.wrap_angle_row(s[3])
                continue
            fast = False
            # L_{j−1} of the exact solution after the fast substeps 1 … j − 1: c⁰ − S_{j−1}
            L0, L1, L2 = c_tank - Sp_tank, c_trailer - Sp_trailer, c_bar - Sp_bar
            L3, L4, L5 = w_tank - Sp_tank, w_trailer - Sp_trailer, m_hitch - Sp_hitch
        # measured path: the RK4 state's clearances and its pose defect at t1
        if last:
            s[2] = model.wrap_angle_row(s[2])
            s[3] = model.wrap_angle_row(s[3])
        while t_y < t1 - 0.5 * dt:                                  # the exact y, substep by substep
            ye0, ye1 = exact_flat_pose(ye0, ye1, z3, z4, z5, z6, a1, a2, t_y, t_y + dt)
            t_y += dt
        z3e = z3 + t1 * (z4 + 0.5 * a1 * t1)
        z6e = z6 + a2 * t1
        x4e = z5 + t1 * (z6 + 0.5 * a2 * t1)
        de = math.atan2(hitch * z6e, z3e) if s[4] >= 0.0 else math.atan2(-hitch * z6e, -z3e)   # eq. (5)
        ey = math.hypot(s[0] - hitch * math.cos(s[3]) - ye0, s[1] - hitch * math.sin(s[3]) - ye1)   # eq. (3)
        ec = math.hypot(s[0] - ye0 - hitch * math.cos(x4e), s[1] - ye1 - hitch * math.sin(x4e))
        dx4 = abs(model.wrap_angle_row(s[3] - x4e))
        dx3 = abs(model.wrap_angle_row(s[2] - x4e - de))
        e_trailer = ey + r_trailer * dx4 + POSE_SLACK
        e_tank = ec + r_tank * dx3 + POSE_SLACK
        e_bar = max(ey, ec) + POSE_SLACK
        e_hitch = abs(model.wrap_angle_row(s[2] - s[3] - de)) + POSE_SLACK
        clearance_row(s[0], s[1], s[2], s[3], body, pad, pts, nrm, starts, bboxes, hb, P, Pn, cn)
        if (not last) or check_last:
            collision |= min(cn[0], cn[1], cn[2]) < 0.0
            workspace |= min(cn[3], cn[4]) < 0.0
            hitch_v |= cn[5] < 0.0
        N0 = max(c_tank - S_tank, cn[0] - e_tank)               # L_j
        N1 = max(c_trailer - S_trailer, cn[1] - e_trailer)
        N2 = max(c_bar - S_bar, cn[2] - e_bar)
        N3 = max(w_tank - S_tank, cn[3] - e_tank)
        N4 = max(w_trailer - S_trailer, cn[4] - e_trailer)
        N5 = max(m_hitch - S_hitch, cn[5] - e_hitch)
        if not (L0 + N0 > s_tank and L1 + N1 > s_trailer and L2 + N2 > s_bar and L3 + N3 > s_tank
                and L4 + N4 > s_trailer and L5 + N5 > d_hitch):
            swept = True
        L0, L1, L2, L3, L4, L5 = N0, N1, N2, N3, N4, N5
        if last:
            for k in range(6):
                c[k] = cn[k]
    return sing, collision, workspace, hitch_v, swept or sing


@numba.njit(**_JIT)
def single_step(s, z, act, a_in, flat_mode, params, goal, dirs, n_tank, points, obs7, body=None, pts=None,
                nrm=None, starts=None, bboxes=None, clear=None, work=None, skip_clearance=0.0):
    """One env step's arithmetic for one robot, in place.

    s (6,) state, z (6,) flat state φ(s) (both updated), act (2,) the raw action
    (clipped to [-1, 1] in place), a_in (2,) the flat input when not ``flat_mode``
    (applied as given: the velocity mode's is already through the envelope,
    :func:`trailer_env.dynamics.flat_input`), params: the :data:`STEP_PARAMS` record
    (:func:`step_params`), goal (2,) centre, dirs (R, 2) ray directions
    (:func:`trailer_env.geometry.ray_directions`), points (2 + R, 2) output (tank centre,
    trailer centre, ray ends), obs7 (7,) output (observation entries 0-6, before clipping).

    With ``body`` (:func:`check_body`), the pieces pts, nrm, starts, bboxes (:class:`RobotGeometry`),
    ``clear`` (2, 6) (row 0: clearance lower bounds of s, :func:`clearance_row`, updated to the new
    state's) and ``work`` (20, 2), the period runs through :func:`checked_period` (every substep end
    checked except the last, which the env judges with pymunk; ``swept``), and the period end needs
    pymunk only where the new state's clearance lower bounds are ≤ ``skip_clearance`` [m]. Without them
    (the default), the RK4 substeps run unchecked and pymunk is always asked. (Plain arrays, not a
    :class:`RobotGeometry`: a tuple argument costs ~3 µs per call in numba's dispatcher, the env's whole
    step ~20 µs.)

    Returns (ok, singular, distance to the goal, hitch angle, |act|², flags); flags: the bits
    :data:`MID_COLLISION` … :data:`ASK_WORKSPACE`. ``ok`` is False (and nothing is changed) if the action
    is not finite.
    """
    if not (math.isfinite(act[0]) and math.isfinite(act[1])):
        return False, False, 0.0, 0.0, 0.0, 0
    p = params[0]
    c0 = min(max(act[0], -1.0), 1.0)
    c1 = min(max(act[1], -1.0), 1.0)
    act[0] = c0
    act[1] = c1
    if flat_mode:
        a1, a2 = envelope_row(z[2], z[3], z[5], c0 * p.max_jerk, c1 * p.max_turn_accel, p.min_speed, p.max_speed,
                              p.max_accel, p.max_turn_rate, p.envelope_gain)
    else:
        a1, a2 = a_in[0], a_in[1]
    hitch = p.hitch
    if body is None:
        sing = model.advance_row(s, a1, a2, hitch, p.dt, p.substeps, p.sim_min_speed, p.stall_accel,
                                 True)                                                # RK4, eq. (2) + (4)
        flags = ASK_COLLISION | ASK_WORKSPACE
    else:
        c = clear[0]
        sing, coll, wsv, hv, swept = checked_period(s, z, a1, a2, p, body, pts, nrm, starts, bboxes, c, clear[1],
                                                    False, work[0:10], work[10:20])    # RK4, eq. (2) + (4)
        flags = ((MID_COLLISION if coll else 0) | (MID_WORKSPACE if wsv else 0) | (MID_HITCH if hv else 0)
                 | (SWEPT if swept else 0)
                 | (0 if min(c[0], c[1], c[2]) > skip_clearance else ASK_COLLISION)
                 | (0 if min(c[3], c[4]) > skip_clearance else ASK_WORKSPACE))
    z[0], z[1], z[2], z[3], z[4], z[5] = model.flat_coordinates_row(s[0], s[1], s[2], s[3], s[4], s[5],
                                                                    hitch)          # eq. (5)
    points[0, 0], points[0, 1] = s[0], s[1]
    points[1, 0], points[1, 1] = z[0], z[1]
    ray_ends(points, s[2], s[3], dirs, n_tank, p.lidar_range)
    obs_row(s, z, goal[0], goal[1], obs7)
    return True, sing, math.hypot(z[0] - goal[0], z[1] - goal[1]), obs7[4], c0 * c0 + c1 * c1, flags


@numba.njit(**_JIT)
def finish_observation(obs7, info, alpha_col, max_range, low, high, ranges, obs):
    """ranges[k] = info[k, alpha_col]·max_range (pymunk's segment-query fraction; 1 = no hit);
    obs = clip((obs7, ranges), low, high) as float32."""
    n = obs7.shape[0]
    for i in range(n):
        obs[i] = _clip_f32(obs7[i], low[i], high[i])
    for k in range(ranges.shape[0]):
        r = info[k, alpha_col] * max_range
        ranges[k] = r
        obs[n + k] = _clip_f32(r, low[n + k], high[n + k])


@numba.njit(**_JIT)
def vector_step(s, z, act, a_in, flat_mode, params, goal, goal_r, live, dist, ranges, rw, robot, lidar,
                terms, costs, flags, clear):
    """The native vector env's step for N robots, in place on the live rows.

    s, z (N, 6), dist (N,), ranges (N, R), clear (N, 6) (clearance lower bounds of s, NaN rows: not known
    yet, :func:`checked_period`): committed where
    ``live``; act (N, 2) raw actions (clipped here), a_in (N, 2) flat inputs when not ``flat_mode``
    (applied as given, :func:`trailer_env.dynamics.flat_input`). Every substep end is checked
    (:func:`checked_period`, with the compiled geometry at the period end too); params: the
    :data:`STEP_PARAMS` record; goal (N, 2), goal_r (N,); rw = :func:`trailer_env.rewards.reward_weights`;
    robot: :class:`RobotGeometry`, lidar: :class:`LidarGeometry`. Outputs (0 on rows not live):
    terms (4, N) (:data:`~trailer_env.rewards.REWARD_TERMS`), costs (4, N) (:data:`COST_ROWS`),
    flags (4, N) (:data:`FLAG_ROWS`).
    Returns (ok, reward (N,)); ``ok`` False (nothing changed) if an action is not finite.
    """
    N = s.shape[0]
    reward = np.zeros(N)
    for i in range(N):
        if not (math.isfinite(act[i, 0]) and math.isfinite(act[i, 1])):
            return False, reward
    p = params[0]
    # the named fields once, out of the loop: each read of an array field of a tuple costs a
    # reference-count update (~0.1 µs per robot and step when read inside the loop)
    footprint, reach, points, normals = robot.footprint, robot.reach, robot.points, robot.normals
    offsets, starts, bboxes, workspace_box = robot.offsets, robot.starts, robot.bboxes, robot.workspace
    segs, lengths, dirs, n_tank = lidar.segments, lidar.lengths, lidar.dirs, lidar.n_tank
    q = np.empty(6)
    work = np.empty((6, segs.shape[0]))
    near = np.empty((2, 1 + segs.shape[0]), dtype=np.int64)
    P = np.empty((10, 2))
    Pn = np.empty((10, 2))
    cn = np.empty(6)
    body = np.empty(12)                                   # check_body
    for j in range(5):
        body[j] = footprint[j]
    body[5] = reach
    for j in range(4):
        body[6 + j] = workspace_box[j]
    body[10] = math.hypot(0.5 * footprint[1], 0.5 * footprint[2])
    body[11] = math.hypot(0.5 * footprint[3], 0.5 * footprint[4])
    hitch = p.hitch
    terminate = p.terminate_on_violation != 0
    for i in range(N):
        for j in range(terms.shape[0]):
            terms[j, i] = 0.0
        for j in range(costs.shape[0]):
            costs[j, i] = 0.0
        for j in range(flags.shape[0]):
            flags[j, i] = False
        if not live[i]:
            continue
        c0 = min(max(act[i, 0], -1.0), 1.0)
        c1 = min(max(act[i, 1], -1.0), 1.0)
        if flat_mode:
            a1, a2 = envelope_row(z[i, 2], z[i, 3], z[i, 5], c0 * p.max_jerk, c1 * p.max_turn_accel, p.min_speed,
                                  p.max_speed, p.max_accel, p.max_turn_rate, p.envelope_gain)
        else:
            a1, a2 = a_in[i, 0], a_in[i, 1]
        for j in range(6):
            q[j] = s[i, j]
        # RK4, eq. (2) + (4), every substep end checked (clear[i] becomes the new state's clearances)
        sing, collision, workspace, hitch_v, swept = checked_period(q, z[i], a1, a2, p, body, points, normals,
                                                                    starts, bboxes, clear[i], cn, True, P, Pn)
        for j in range(6):
            s[i, j] = q[j]
        z[i, 0], z[i, 1], z[i, 2], z[i, 3], z[i, 4], z[i, 5] = model.flat_coordinates_row(
            q[0], q[1], q[2], q[3], q[4], q[5], hitch)                              # eq. (5)
        geometry.lidar_row(q[0], q[1], q[2], q[3], hitch, dirs, n_tank, segs, lengths, p.lidar_range, normals,
                           offsets, starts, ranges[i], work, near)
        d = math.hypot(z[i, 0] - goal[i, 0], z[i, 1] - goal[i, 1])
        success = d <= goal_r[i]
        violation = collision or hitch_v or workspace
        t0, t1, t2, t3 = rewards.reward_row(rw, dist[i], d, success, violation, c0 * c0 + c1 * c1)
        dist[i] = d
        terms[0, i], terms[1, i], terms[2, i], terms[3, i] = t0, t1, t2, t3
        reward[i] = t0 + t1 + t2 + t3
        costs[0, i] = 1.0 if collision else 0.0                 # COST_ROWS
        costs[1, i] = 1.0 if hitch_v else 0.0
        costs[2, i] = 1.0 if workspace else 0.0
        costs[3, i] = 1.0 if violation else 0.0
        flags[0, i] = success                                   # FLAG_ROWS
        flags[1, i] = sing
        flags[2, i] = success or (violation and terminate)
        flags[3, i] = swept
    return True, reward
