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

from . import geometry, rewards
from .config import ActionLimits, SimConfig

__all__ = ["envelope_row", "envelope_kernel", "ray_ends", "single_step", "finish_observation", "STEP_PARAMS",
           "step_params", "RobotGeometry", "robot_geometry", "LidarGeometry", "lidar_geometry", "COST_ROWS",
           "FLAG_ROWS", "obs_row", "observe_kernel", "vector_step"]

_JIT = dict(cache=True, nogil=True)

#: The step parameters (numpy record dtype; build them with :func:`step_params`), field by field:
#: the flat-mode action scaling and envelope (:class:`~trailer_env.config.ActionLimits`:
#: ``max_jerk`` [m/s³], ``max_turn_accel`` [rad/s²], ``min_speed``, ``max_speed`` [m/s],
#: ``max_accel`` [m/s²], ``max_turn_rate`` [rad/s], ``envelope_gain`` [1/s]), the hitch length
#: ``hitch`` ℓ [m], the integrator (:class:`~trailer_env.config.SimConfig`: RK4 step ``dt`` [s],
#: ``substeps`` per control period, ``sim_min_speed`` [m/s] singular |x5|, ``stall_accel`` [m/s²]),
#: ``lidar_range`` [m], the map's ``hitch_bound`` [rad] and ``terminate_on_violation``.
STEP_PARAMS = np.dtype([("max_jerk", np.float64), ("max_turn_accel", np.float64), ("min_speed", np.float64),
                        ("max_speed", np.float64), ("max_accel", np.float64), ("max_turn_rate", np.float64),
                        ("envelope_gain", np.float64), ("hitch", np.float64), ("dt", np.float64),
                        ("sim_min_speed", np.float64), ("stall_accel", np.float64), ("lidar_range", np.float64),
                        ("hitch_bound", np.float64), ("substeps", np.int64), ("terminate_on_violation", np.int64)],
                       align=True)

#: rows of the ``costs`` output of :func:`vector_step`: the cost channels, then their sum (0/1)
COST_ROWS = (*rewards.COST_CHANNELS, "cost")
#: rows of the ``flags`` output of :func:`vector_step`
FLAG_ROWS = ("is_success", "singular", "terminated")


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


@numba.njit(**_JIT)
def single_step(s, z, act, a_in, flat_mode, params, goal, dirs, n_tank, points, obs7):
    """One env step's arithmetic for one robot, in place.

    s (6,) state, z (6,) flat state φ(s) (both updated), act (2,) the raw action
    (clipped to [-1, 1] in place), a_in (2,) the flat input when not ``flat_mode``,
    params: the :data:`STEP_PARAMS` record (:func:`step_params`), goal (2,) centre,
    dirs (R, 2) ray directions (:func:`trailer_env.geometry.ray_directions`), points
    (2 + R, 2) output (tank centre, trailer centre, ray ends), obs7 (7,) output
    (observation entries 0-6, before clipping).

    Returns (ok, singular, distance to the goal, hitch angle, |act|²); ``ok`` is
    False (and nothing is changed) if the action is not finite.
    """
    if not (math.isfinite(act[0]) and math.isfinite(act[1])):
        return False, False, 0.0, 0.0, 0.0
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
    sing = model.advance_row(s, a1, a2, hitch, p.dt, p.substeps, p.sim_min_speed, p.stall_accel,
                             True)                                                    # RK4, eq. (2) + (4)
    z[0], z[1], z[2], z[3], z[4], z[5] = model.flat_coordinates_row(s[0], s[1], s[2], s[3], s[4], s[5],
                                                                    hitch)          # eq. (5)
    points[0, 0], points[0, 1] = s[0], s[1]
    points[1, 0], points[1, 1] = z[0], z[1]
    ray_ends(points, s[2], s[3], dirs, n_tank, p.lidar_range)
    obs_row(s, z, goal[0], goal[1], obs7)
    return True, sing, math.hypot(z[0] - goal[0], z[1] - goal[1]), obs7[4], c0 * c0 + c1 * c1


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
                terms, costs, flags):
    """The native vector env's step for N robots, in place on the live rows.

    s, z (N, 6), dist (N,), ranges (N, R): committed where ``live``; act (N, 2) raw
    actions (clipped here), a_in (N, 2) flat inputs when not ``flat_mode``; params: the
    :data:`STEP_PARAMS` record; goal (N, 2), goal_r (N,); rw = :func:`trailer_env.rewards.reward_weights`;
    robot: :class:`RobotGeometry`, lidar: :class:`LidarGeometry`. Outputs (0 on rows not live):
    terms (4, N) (:data:`~trailer_env.rewards.REWARD_TERMS`), costs (4, N) (:data:`COST_ROWS`),
    flags (3, N) (:data:`FLAG_ROWS`).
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
        sing = model.advance_row(q, a1, a2, hitch, p.dt, p.substeps, p.sim_min_speed, p.stall_accel,
                                 True)                                                # RK4, eq. (2) + (4)
        for j in range(6):
            s[i, j] = q[j]
        z[i, 0], z[i, 1], z[i, 2], z[i, 3], z[i, 4], z[i, 5] = model.flat_coordinates_row(
            q[0], q[1], q[2], q[3], q[4], q[5], hitch)                              # eq. (5)
        depth = geometry.collision_row(q[0], q[1], q[2], q[3], footprint, reach, points, normals, starts, bboxes,
                                       P, Pn)
        collision = depth < 0.0
        workspace = geometry.workspace_row(P, workspace_box)
        hitch_v = abs(model.wrap_angle_row(q[2] - q[3])) > p.hitch_bound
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
    return True, reward
