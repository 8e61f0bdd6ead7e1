"""TankTrailer-v0: a tank towing a trailer among polygonal obstacles (Tillet, Jaulin, Le Bars).

## Description

A tank (state x1, x2, x3, x5: position, heading, speed) tows a trailer on a
hitch of length ℓ (trailer heading x4); the trailer centre y (a towed sensor)
must reach a goal disc without any part of the robot touching an obstacle or
leaving the workspace, and without the hitch angle |x3 − x4| exceeding the
map's bound (70° by default: internal collision). The kinematics are eq. (2)
of the paper, integrated with RK4 under the flattened feedback (4) by
:mod:`followset.model`; pymunk holds the world and answers collision and lidar
queries.

## Action space

``Box(-1, 1, (2,), float32)``, values outside are clipped; NaN/inf or a wrong
shape raise ``ValueError`` and leave the state untouched.

* ``action_mode="flat"`` (default): the flat inputs of eq. (6) directly.

  | index | meaning                                           | scaling (ActionLimits defaults) |
  |-------|---------------------------------------------------|---------------------------------|
  | 0     | a1 = d²z3/dt², trailer jerk                       | ±max_jerk = ±2 m/s³             |
  | 1     | a2 = dz6/dt, trailer angular acceleration         | ±max_turn_accel = ±1 rad/s²     |

  then clipped by a (soft) envelope that keeps the trailer speed z3 in
  [min_speed, max_speed] = [0.5, 3] m/s, the trailer acceleration |z4| ≤ 1.5 m/s²
  and the trailer turn rate |z6| ≤ 1 rad/s (see ``ActionLimits``). The speed
  floor keeps the tank speed x5 ≥ z3 > 0, away from the singular x5 = 0.

* ``action_mode="velocity"``: the agent commands the trailer's velocity and the
  paper's tracking controller (ë + 2ė + e = 0, e = ẏ − v_cmd, via
  :class:`followset.controller.TrackingController`) realizes it through the
  flattened system (6). Its flat input β goes through the same envelope as flat
  mode, a = envelope(z, clip(β1, ±max_jerk), clip(β2, ±max_turn_accel))
  (:func:`trailer_env.dynamics.flat_input`): both modes apply only inputs the
  flat-mode agent could apply.

  | index | meaning                                         | scaling (ActionLimits defaults)                  |
  |-------|-------------------------------------------------|--------------------------------------------------|
  | 0     | commanded trailer speed                         | [-1, 1] -> [min_speed, max_speed] = [0.5, 3] m/s |
  | 1     | direction of the commanded velocity, left of x4 | [-1, 1] -> ±max_heading_offset_deg = ±45°        |

Why ``flat`` is the default: it learned at least as well in every PPO run we
made (``benchmarks/compare_action_modes.py``: SB3 PPO, 8 envs, VecNormalize,
same seed and budget; 50 deterministic evaluation episodes), and its steps are
cheaper (no tracking controller), so it trains 1.2-1.7x faster in wall-clock:

  | map, seed, timesteps | velocity: success / violation / return / train | flat: success / violation / return / train |
  |----------------------|------------------------------------------------|--------------------------------------------|
  | paper, 0, 150k       | 0.98 / 0.00 / 44.8 / 167 s                     | 1.00 / 0.00 / 46.1 / 145 s                 |
  | harbor, 0, 150k      | 0.96 / 0.04 / 55.7 / 157 s                     | 1.00 / 0.00 / 57.3 / 93 s                  |
  | paper, 1, 50k        | 1.00 / 0.00 / 45.2 / 58 s                      | 1.00 / 0.00 / 46.2 / 46 s                  |

(These runs predate the move of the ``paper`` map's third goal, see Version History.)
Both modes solve the default task; the envelope is what makes the
third-order flat interface learnable (without it random jerks drift through
the singular speed and jackknife). ``velocity`` remains the interface for
set-point commands: its hitch angle stays small under random actions (max 21°
against 58° in flat mode over 64 x 600 random steps) and a constant action
gives a steady motion.

## Observation space

``Box`` float32 of shape (7 + R,), R = ``tank_rays + trailer_rays`` (8 + 8 by
default); values are clipped into the bounds. D = workspace diagonal [m].

| index        | name              | meaning                                           | unit  | bounds          |
|--------------|-------------------|---------------------------------------------------|-------|-----------------|
| 0            | trailer_speed     | z3 = x5 cos(x3 − x4), trailer centre speed        | m/s   | [-10, 10]       |
| 1            | trailer_accel     | z4 = v1, trailer acceleration (controller state)  | m/s²  | [-10, 10]       |
| 2            | trailer_turn_rate | z6 = ẋ4 = (x5/ℓ) sin(x3 − x4)                      | rad/s | [-10, 10]       |
| 3            | tank_speed        | x5                                                | m/s   | [-10, 10]       |
| 4            | hitch_angle       | x3 − x4 wrapped to [−π, π)                         | rad   | [-π, π]         |
| 5            | goal_forward      | goal centre − trailer centre, along x4            | m     | [-D, D]         |
| 6            | goal_left         | goal centre − trailer centre, left of x4          | m     | [-D, D]         |
| 7 … 6+Rt     | lidar_tank_k      | range along x3 + 360°·k/Rt from the tank centre   | m     | [0, max_range]  |
| 7+Rt … 6+R   | lidar_trailer_k   | range along x4 + 360°·k/Rr from the trailer centre| m     | [0, max_range]  |

Lidar rays stop at obstacles and at the workspace walls (pymunk
``segment_query_first``; max_range = 15 m). ``env.unwrapped.observation_table()``
returns the rows for the configured lidar. Units are physical: normalize
(e.g. SB3 ``VecNormalize``) before learning.

## Rewards

Named terms, weighted by :class:`~trailer_env.config.RewardConfig` and
returned in ``info["rewards"]``: ``progress`` (potential-based, Φ = −distance
from the trailer centre to the goal centre, 1 per metre), ``success`` (+10),
``collision`` (−10 on a step with a violation), ``effort`` (−0.01·|a|²).
Safety cost: ``info["cost"]`` = 1.0 on a step with a violation, channels in
``info["costs"]``: ``collision``, ``hitch``, ``workspace``. A violation is judged
at every RK4 substep end of the period (``SimConfig.substeps``): the period end
by pymunk, the intermediate ends by the compiled float geometry
(:mod:`trailer_env.geometry`, kept consistent with pymunk by the tests).

## Starting state

Trailer centre uniform in the map's start box, trailer heading uniform in its
heading range, hitch angle 0, tank speed = the start region's speed (1 m/s),
v1 = 0; resampled until collision-free. The goal disc is drawn uniformly
among the map's goals (or fixed by ``goal`` / ``options["goal"]``).

``reset(options={"state": s})`` starts from s = x (5,) or (x, v1) (6,) instead
(:func:`check_reset_state`); it is refused with a ``ValueError`` naming
``options['state']``, the index and the value unless every entry is a finite
number and

* the tank centre (x1, x2) lies in the workspace grown by the robot's bounding
  radius (a start across a wall is allowed: it is costed on the first step);
* the hitch angle x3 − x4 (wrapped) is within ±90° (the forward branch of the
  flat outputs, trailer speed z3 = x5·cos(x3 − x4) ≥ 0); x3, x4 are wrapped to [−π, π);
* 0 ≤ x5 ≤ max_speed / cos(hitch bound) (the speed envelope of ``ActionLimits``
  at the map's largest hitch angle: 8.8 m/s at the defaults);
* |v1| ≤ 10 m/s² (the observation's trailer_accel range).

Should a step still produce a non-finite state (a model that left its domain),
the episode ends there as a violation: every cost channel 1, ``info["non_finite"]
= True``, an all-zero observation, an error logged; the next ``step`` raises
``ResetNeeded``. The env never returns NaN.

## Episode end

* termination: the trailer centre is in the goal disc (``info["is_success"]``),
  or a violation (any cost channel) if ``terminate_on_violation`` (default);
* truncation: ``max_episode_steps`` = 600 at registration (60 s at 10 Hz).

``info`` of a step: ``rewards``, ``cost``, ``costs`` (above), ``is_success``,
``distance`` (trailer centre to goal centre [m]), ``singular`` (the feedback
touched x5 ≈ 0 in the period) and ``swept`` (bool): the env **cannot exclude a
violation of the continuous-time motion between two of its checks**. It is True
when, for some substep and some part (tank, trailer, hitch bar, the walls, the
hitch angle), the clearances at the two ends of the substep do not exceed the
substep's motion bound (:func:`trailer_env.motion.substep_motion_row`: path length
of every point, change of the hitch angle, from the exact flat solution with
the input held) plus the RK4 pose defect, or when the feedback was singular
(:func:`trailer_env.kernels.checked_period` states the argument). It is not a
cost channel (costs keep their meaning) and it is conservative, never blind: a
64-substep re-integration of random, adversarial and jackknife episodes at
``control_period`` 0.1 and 0.5 s finds no violation on a step with cost 0 and
``swept`` False (``tests/test_env_continuous.py``). A step with a violation at a
check is (in practice) swept too; on cost-free steps it is rare: 0.06-0.3% of
them for random and adversarial agents at ``control_period`` 0.1 s, 2-4% at
0.5 s (13% for the adversary on ``islands:3``).

## Arguments

```python
gym.make("TankTrailer-v0", map="paper", action_mode="flat", render_mode=None,
         sim=SimConfig(control_period=0.1, substeps=1), limits=ActionLimits(),
         rewards=RewardConfig(), lidar=LidarConfig(tank_rays=8, trailer_rays=8, max_range=15.0),
         goal=None, terminate_on_violation=True)
```

* ``map``: a built-in name (``paper``, ``harbor``, ``islands`` / ``islands:<seed>``),
  a path to a JSON map (schema in :mod:`followset.mapspec`), a dict or a ``MapSpec``.
* ``action_mode``: ``"flat"`` or ``"velocity"`` (see Action space).
* ``render_mode``: None, ``"rgb_array"`` (uint8 (H, W, 3) frames, W = ``render_width``
  = 600 px) or ``"human"`` (matplotlib window; headless-safe).
* ``sim``: :class:`~trailer_env.config.SimConfig` — ``control_period`` = 0.1 s
  (render_fps = 10), ``substeps`` = 1 RK4 step per period (9e-5 m drift over
  30 s against a 32-substep reference), ``min_speed`` = 1e-3 m/s (singular
  set of the feedback), ``stall_accel`` = 1 m/s² (forward restart from it).
* ``limits``: :class:`~trailer_env.config.ActionLimits` — action scaling, speed
  band [0.5, 3] m/s, envelope, tracking gains k1 = 2 /s, k0 = 1 /s².
* ``rewards``: :class:`~trailer_env.config.RewardConfig` — term weights.
* ``lidar``: :class:`~trailer_env.config.LidarConfig` — rays per body and range.
* ``goal``: None (uniform per episode), a goal index or a goal name.
* ``terminate_on_violation``: end the episode on a step with cost > 0 (True or False).
* ``trace_length``: trailer positions kept for the rendered trace (an int in [1, 10⁶]).
* ``render_width``: frame width [px], an int in [64, 4096]; the frame height follows the
  workspace's aspect ratio and must stay within 4096 px.

The env after ``reset`` can be copied (``copy.deepcopy``) and pickled: the
pymunk space is rebuilt from the map and the robot's pose, and a copy stepped
with the same actions returns the same observations as the original.

Arguments of ``gym.make`` only (the registered entry point :func:`trailer_env.shield.make_env`):

* ``shield``: False (default), True or a :class:`~trailer_env.config.ShieldConfig` / dict —
  wrap the env in :class:`trailer_env.shield.FollowSetShield` (inside ``TimeLimit``): every
  action is checked by model-predictive shielding against the map's certificate, and
  ``info["shield"]`` plus the reward terms ``intervention`` and ``follow_set`` are added;
* ``certificate``: the map's :class:`followset.certificate.Certificate` or its path (default:
  the cache, built with a progress bar when missing; a stale or altered file is rebuilt);
* ``shield_cache``: the cache folder (default ``$FOLLOWSET_CACHE`` or ``~/.cache/followset``).

Config arguments accept dicts (``sim={"substeps": 4}``); every bad value
raises ``ValueError`` naming the parameter. ``env.unwrapped.state`` is x (5,);
``full_state`` is (x, v1). The pure step is :func:`trailer_env.dynamics.advance`
(batched, no pymunk), the pure-numpy geometry :class:`trailer_env.geometry.MapGeometry`.

## Version History

* v0.2 (still registered as ``TankTrailer-v0``; the env itself is unchanged): ``shield=True`` uses only the
  backups whose certificate proves the tail (``ShieldConfig.proved_only`` now defaults to True), so
  ``info["shield"]["verified"]`` is True at every step; a shield with no such backup (e.g. ``family=False``
  on ``paper``) is refused unless ``shield={"proved_only": False}``. On ``paper`` the Van der Pol backup
  (member ``main``) is then left out and its proved loiters carry the shield.

* v0.1 (still registered as ``TankTrailer-v0``): velocity-mode inputs are clipped by the flat
  envelope (before, about 7% of random velocity actions applied |a2| up to 2.2 rad/s² > max_turn_accel;
  the goal-seeking reference policy is unchanged: 0.69 success on 128 paper episodes before and
  after); the cost channels are judged at every RK4 substep end, not only at the period end
  (identical with the default ``substeps=1``); ``info["swept"]``, the continuous-time flag.

* v0: initial version (with ``shield=True``; the ``paper`` map's third goal ``south-east`` is at
  (24, −12), no longer (16, −18): that disc lay outside the certified viable set V, and a
  trial at (0, −18), inside V but reached from the start only against the Van der Pol
  circulation, was never reached by a deterministic shielded policy. The goals now lie in V
  along the backup field's clockwise flow).
"""

from __future__ import annotations

import collections
import logging
import math
from typing import Any, Mapping

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from followset import model
from followset.mapspec import MapSpec, load_map

from . import dynamics, kernels, rewards
from .rewards import reward_weights
from .config import ACTION_MODES, ActionLimits, LidarConfig, RewardConfig, SimConfig, check_flag, check_int, coerce
from .geometry import MapGeometry
from .observation import OBS_STATE, observation_space, observation_table, observe
from .render import Renderer
from .world import World

__all__ = ["TankTrailerEnv", "check_action", "check_reset_state", "check_render_width", "resolve_goal",
           "RESET_MAX_ACCEL", "RENDER_WIDTH_RANGE"]

logger = logging.getLogger(__name__)

_MAX_START_TRIES = 200

RESET_MAX_ACCEL = 10.0          # [m/s²] largest |v1| of options["state"] (the trailer_accel observation range)
#: [m] pymunk judges the period end unless the compiled geometry's clearance lower bound of every part
#: (obstacles; workspace walls) exceeds this (kernels.clearance_row: same verdicts as pymunk, kept so by
#: tests/test_env_geometry.py; 1 mm is 10¹² times their float disagreement)
PYMUNK_SKIP_CLEARANCE = 1e-3
_MID_COLLISION, _MID_WORKSPACE, _MID_HITCH, _SWEPT, _ASK_COLLISION, _ASK_WORKSPACE = (
    kernels.MID_COLLISION, kernels.MID_WORKSPACE, kernels.MID_HITCH, kernels.SWEPT, kernels.ASK_COLLISION,
    kernels.ASK_WORKSPACE)
RENDER_WIDTH_RANGE = (64, 4096)  # [px] frame width; the height is bounded by the same maximum


def check_action(action, shape: tuple[int, ...]) -> np.ndarray:
    """``action`` as a float64 array of ``shape`` clipped to [-1, 1]; ValueError on a bad shape or NaN/inf."""
    if type(action) is np.ndarray and action.dtype.kind == "f":
        a = action                                           # a policy's float array: read as is, no conversion
    else:
        try:
            a = np.asarray(action, dtype=float)
        except (TypeError, ValueError):
            raise ValueError(f"action must be numbers of shape {shape}, got {action!r}") from None
    if a.shape != shape:
        raise ValueError(f"action must have shape {shape}, got {a.shape}: {action!r}")
    if shape == (2,):
        # one robot, on every step: two scalar tests on Python floats (tolist: no numpy scalar boxing) instead
        # of numpy's isfinite/all/clip (~12 µs); float64 whatever the float dtype
        a0, a1 = a.tolist()
        if not (math.isfinite(a0) and math.isfinite(a1)):
            raise ValueError(f"action must be finite, got {[a0, a1]!r}; the state was not changed")
        return np.array((min(max(a0, -1.0), 1.0), min(max(a1, -1.0), 1.0)), dtype=float)
    a = np.asarray(a, dtype=float)
    if not np.all(np.isfinite(a)):
        raise ValueError(f"action must be finite, got {a.tolist()!r}; the state was not changed")
    return np.clip(a, -1.0, 1.0)


def resolve_goal(spec: MapSpec, goal: int | str | None) -> int | None:
    """Goal index for an index, a goal name or None (random per episode)."""
    if goal is None:
        return None
    names = [g.name for g in spec.goals]
    if isinstance(goal, str):
        if goal not in names:
            raise ValueError(f"parameter 'goal': map {spec.name!r} has no goal {goal!r}; goals: {names}")
        return names.index(goal)
    if isinstance(goal, (int, np.integer)) and not isinstance(goal, bool) and 0 <= goal < len(spec.goals):
        return int(goal)
    raise ValueError(f"parameter 'goal' must be a goal name, an index in [0, {len(spec.goals)}) or None, got {goal!r}")


def check_reset_state(value, spec: MapSpec, limits: ActionLimits, name: str = "options['state']") -> np.ndarray:
    """``value`` (x (5,) or (x, v1) (6,)) as a state s (6,) the env can start from; ValueError otherwise.

    The bounds are listed under "Starting state" in :class:`TankTrailerEnv`;
    messages name ``name``, the index and the bad value. The headings of the
    result are wrapped to [−π, π).
    """
    def fail(msg: str):
        raise ValueError(f"reset: {name}{msg}")

    try:
        a = np.asarray(value) if not isinstance(value, (str, bytes)) else np.asarray(None)
    except ValueError:                # ragged nested lists
        a = np.asarray(None)
    if a.dtype.kind not in "iuf":     # bools, strings, ragged lists (object arrays) are not states
        fail(f" must be numbers x (5,) or (x, v1) (6,), got {type(value).__name__}: {value!r:.100}")
    if a.shape not in ((5,), (6,)):
        fail(f" must have shape (5,) (x) or (6,) (x, v1), got shape {a.shape}")
    s = np.zeros(6)
    s[:a.shape[0]] = a
    for i, v in enumerate(s[:a.shape[0]]):
        if not np.isfinite(v):
            fail(f"[{i}] = {float(v)!r} must be finite")
    (x0, x1), (y0, y1) = spec.workspace
    m = spec.robot.bounding_radius
    for i, lo, hi in ((0, x0 - m, x1 + m), (1, y0 - m, y1 + m)):
        if not lo <= s[i] <= hi:
            fail(f"[{i}] = {float(s[i])!r}: the tank centre must lie in the workspace {spec.workspace} grown "
                 f"by the robot's bounding radius {m:.3g} m, i.e. in [{lo:g}, {hi:g}]")
    out = (s[2:4] < -np.pi) | (s[2:4] >= np.pi)
    s[2:4] = np.where(out, model.wrap_angle(s[2:4]), s[2:4])   # wrapping is not exact: only where needed
    hitch = float(model.wrap_angle(s[2] - s[3]))
    if not abs(hitch) < np.pi / 2:
        fail(f"[2:4] = {float(a[2])!r}, {float(a[3])!r}: the hitch angle x3 - x4 = {np.degrees(hitch):.1f} deg "
             f"must be within (-90, 90) deg")
    vmax = limits.max_speed / np.cos(spec.hitch_bound)
    if not 0.0 <= s[4] <= vmax:
        fail(f"[4] = {float(s[4])!r}: the tank speed x5 must be in [0, {vmax:.3g}] m/s (limits.max_speed "
             f"{limits.max_speed:g} m/s at the map's hitch bound {spec.hitch_bound_deg:g} deg)")
    if not abs(s[5]) <= RESET_MAX_ACCEL:
        fail(f"[5] = {float(s[5])!r}: v1 (trailer acceleration) must be in [-{RESET_MAX_ACCEL:g}, "
             f"{RESET_MAX_ACCEL:g}] m/s²")
    return s


def check_render_width(width, spec: MapSpec, rendering: bool = True) -> int:
    """``render_width`` as an int in :data:`RENDER_WIDTH_RANGE`; if ``rendering``, the frame height
    (from the workspace's aspect ratio) must be within the same maximum. ValueError naming the parameter."""
    lo, hi = RENDER_WIDTH_RANGE
    w = check_int("render_width", width, lo, hi)
    (x0, x1), (y0, y1) = spec.workspace
    height = (y1 - y0) / (x1 - x0) * w
    if rendering and height > hi:
        raise ValueError(f"parameter 'render_width' = {w}: the frames of map {spec.name!r} (workspace "
                         f"{spec.workspace}) would be {height:.0f} px high, more than {hi}; use a smaller width")
    return w


def sample_start(spec: MapSpec, rng: np.random.Generator, ok) -> np.ndarray:
    """Draw s (6,) from the start region until ``ok(s)``; the draw order is shared with the vector env."""
    for _ in range(_MAX_START_TRIES):
        y, heading = spec.start.sample(rng)
        s = dynamics.initial_state(y, heading, spec.start.speed, spec.hitch)
        if ok(s):
            return s
    raise RuntimeError(f"map {spec.name!r}: no collision-free start found in {_MAX_START_TRIES} draws "
                       f"from start region {spec.start}")


def configure(env, map, action_mode, sim, limits, rewards, lidar, goal, terminate_on_violation) -> None:
    """Parse and store the arguments shared by the single and the vector env (errors name them)."""
    if action_mode not in ACTION_MODES:
        raise ValueError(f"parameter 'action_mode' must be one of {ACTION_MODES}, got {action_mode!r}")
    env.map_spec = load_map(map)
    env.action_mode = action_mode
    env.sim = coerce(SimConfig, sim, "sim")
    env.limits = coerce(ActionLimits, limits, "limits")
    env.reward_config = coerce(RewardConfig, rewards, "rewards")
    env.lidar = coerce(LidarConfig, lidar, "lidar")
    env.goal_choice = resolve_goal(env.map_spec, goal)
    env.terminate_on_violation = check_flag("terminate_on_violation", terminate_on_violation)
    env.hitch = env.map_spec.hitch
    env.metadata = {**type(env).metadata, "render_fps": env.sim.render_fps}


class TankTrailerEnv(gym.Env[np.ndarray, np.ndarray]):
    __doc__ = __doc__

    metadata = {"render_modes": ["human", "rgb_array"], "render_fps": 10}

    def __init__(self, map: str | MapSpec | dict = "paper", action_mode: str = "flat",
                 render_mode: str | None = None, *, sim: SimConfig | dict | None = None,
                 limits: ActionLimits | dict | None = None, rewards: RewardConfig | dict | None = None,
                 lidar: LidarConfig | dict | None = None, goal: int | str | None = None,
                 terminate_on_violation: bool = True, trace_length: int = 3000, render_width: int = 600):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"parameter 'render_mode' must be None or one of "
                             f"{self.metadata['render_modes']}, got {render_mode!r}")
        configure(self, map, action_mode, sim, limits, rewards, lidar, goal, terminate_on_violation)
        self.render_mode = render_mode

        self.action_space = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
        self.observation_space = observation_space(self.map_spec.diameter, self.lidar)
        self._obs_lo, self._obs_hi = self.observation_space.low, self.observation_space.high
        self._goal_centers = np.array([g.center for g in self.map_spec.goals])
        self._world: World | None = None
        self._s: np.ndarray | None = None
        self._ranges: np.ndarray | None = None
        self._trace = collections.deque(maxlen=check_int("trace_length", trace_length, 1, 10**6))
        self._renderer: Renderer | None = None
        self._render_width = check_render_width(render_width, self.map_spec, render_mode is not None)
        self._failure: str | None = None     # set when a step produced a non-finite state
        self._hitch_bound = float(self.map_spec.hitch_bound)
        self._params = kernels.step_params(self.limits, self.sim, self.hitch, self.lidar.max_range,
                                           self._hitch_bound, self.terminate_on_violation)
        self._lidar_range = float(self.lidar.max_range)
        self._flat_mode = action_mode == "flat"
        self._obs7 = np.zeros(len(OBS_STATE))
        self._zero2 = np.zeros(2)
        self._rw = reward_weights(self.reward_config)
        # the continuous-time checks (kernels.checked_period): compiled geometry of the robot and the map,
        # the clearance lower bounds of the current state (row 0, NaN = not measured yet; row 1 scratch)
        # and a work array
        rg = kernels.robot_geometry(MapGeometry(self.map_spec, self.lidar))
        self._body = kernels.check_body(rg)
        self._pieces = (rg.points, rg.normals, rg.starts, rg.bboxes)
        self._clear = np.zeros((2, len(kernels.CLEAR_ROWS)))
        self._cwork = np.zeros((20, 2))
        self._override: np.ndarray | None = None
        self._overlays: list[tuple[np.ndarray, tuple]] = []
        self.render_marks: list[tuple[float, float]] = []   # trailer positions marked on frames (interventions)
        self.render_alert = False                          # frame drawn with a red border (an intervention)

    # ------------------------------------------------------------ public state
    @property
    def state(self) -> np.ndarray:
        """x = (x1, x2, x3, x4, x5) (copy): tank position [m], tank heading, trailer heading [rad], tank speed [m/s]."""
        return self._placed_state()[:5].copy()

    @property
    def full_state(self) -> np.ndarray:
        """s = (x, v1) (copy), the integrator's state."""
        return self._placed_state().copy()

    def _placed_state(self) -> np.ndarray:
        if self._s is None:
            raise gym.error.ResetNeeded("call reset() before reading the state")
        return self._s

    @property
    def state_array(self) -> np.ndarray:
        """s = (x, v1) (6,), the integrator's own array (no copy, unlike :attr:`full_state`): ``step`` updates it in
        place and ``reset`` replaces it. For per-step readers that only read it before the next step (the
        shield's decision kernel, which copies it before simulating); do not modify it."""
        return self._placed_state()

    @property
    def flat_array(self) -> np.ndarray:
        """z = φ(s) (6,), the env's own array (no copy, unlike :attr:`flat_state`; same contract as
        :attr:`state_array`): z1, z2 = the trailer centre y."""
        self._placed_state()
        return self._z1

    @property
    def has_state(self) -> bool:
        """True once ``reset`` has placed the robot (before that there is no state to read or step)."""
        return self._s is not None

    @property
    def flat_state(self) -> np.ndarray:
        """z = φ(s) (6,) (copy), the flat coordinates of eq. (5): z1, z2 = the trailer centre y."""
        self._placed_state()
        return self._z1.copy()

    @property
    def hitch_bound(self) -> float:
        """[rad] the map's largest hitch angle |x3 − x4| (the ``hitch`` cost channel beyond it)."""
        return self._hitch_bound

    @property
    def flat_mode(self) -> bool:
        """``action_mode == "flat"``: actions are scaled flat inputs through the envelope."""
        return self._flat_mode

    @property
    def step_params(self) -> np.ndarray:
        """The :data:`trailer_env.kernels.STEP_PARAMS` record of this env (:func:`trailer_env.kernels.step_params`):
        the numbers its compiled step uses, for kernels that simulate it (the shield). The env's own
        array, fixed for its lifetime: read it, do not modify it."""
        return self._params

    @property
    def goal_index(self) -> int:
        return self._goal

    @property
    def trailer_position(self) -> np.ndarray:
        """y (2,) [m], eq. (3)."""
        return model.output(self._s[:5], self.hitch)

    def set_flat_override(self, a) -> None:
        """Apply the flat input ``a`` = (a1, a2) of eq. (6) on the next ``step`` instead of the action's.

        The hook of :class:`trailer_env.shield.FollowSetShield`: its backup input
        bypasses the action scaling and the envelope. The step's action is still
        checked, and counts in the ``effort`` term. Used once, then cleared.
        """
        a = np.asarray(a, dtype=float)
        # math.isfinite on the two entries: the shield calls this on every intervention (np.isfinite costs µs)
        if a.shape != (2,) or not (math.isfinite(a[0]) and math.isfinite(a[1])):
            raise ValueError(f"set_flat_override: parameter 'a' must be a finite (2,) flat input, got {a!r}")
        self._override = a.copy()

    def add_render_overlay(self, boxes, rgba=(0, 200, 0, 80)) -> None:
        """Boxes (K, 2, 2) drawn translucent under the robot on every frame (e.g. a follow set)."""
        self._overlays.append((np.asarray(boxes, dtype=float).reshape(-1, 2, 2), tuple(rgba)))
        if self._renderer is not None:
            self._renderer.add_overlay(*self._overlays[-1])

    def observation_table(self):
        """(index, name, meaning, unit, low, high) rows of the observation."""
        return observation_table(self.map_spec.diameter, self.lidar)

    # ------------------------------------------------------------ gym API
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        # options first: a refused reset changes nothing (not even the generator)
        if options is not None and not isinstance(options, Mapping):
            raise ValueError(f"reset: parameter 'options' must be a dict or None, got {type(options).__name__}")
        options = dict(options or {})
        unknown = [k for k in options if k not in ("goal", "state")]
        if unknown:
            raise ValueError(f"reset: unknown option(s) {sorted(unknown, key=repr)}; known: goal, state")
        state = check_reset_state(options["state"], self.map_spec, self.limits) if "state" in options else None
        super().reset(seed=seed)
        self._world = World(self.map_spec, self.lidar)       # fresh Space: no cached contacts
        self._failure = None
        self._override = None
        self.render_marks.clear()
        self.render_alert = False
        goal = resolve_goal(self.map_spec, options.get("goal", self.goal_choice))
        self._goal = int(self.np_random.integers(len(self.map_spec.goals))) if goal is None else goal
        s = state if state is not None else sample_start(self.map_spec, self.np_random, self._start_ok)
        self._s = s = np.array(s, dtype=float)            # owned: step() updates it in place
        self._z = model.flat_from_state(s[None, :5], s[None, 5], self.hitch)     # eq. (5), (1, 6)
        self._z1 = self._z[0]
        self._goal_c = np.array(self._goal_centers[self._goal], dtype=float)
        self._goal_r = float(self.map_spec.goals[self._goal].radius)
        y = self._z[0, :2]
        self._world.set_state(s, y)
        self._clear[0] = np.nan                  # the start's clearances: measured on the first step
        logger.debug("reset: map %s, goal %d, start x = %s", self.map_spec.name, self._goal, s[:5])
        self._dist = float(self.map_spec.goals[self._goal].distance(y))
        self._trace.clear()
        self._trace.append((float(y[0]), float(y[1])))
        self._ranges = self._world.lidar_ranges()
        info = {"goal_index": self._goal, "goal_name": self.map_spec.goals[self._goal].name,
                "distance": self._dist}
        if self.render_mode == "human":
            self.render()
        return self._observe(), info

    def _start_ok(self, s) -> bool:
        self._world.set_state(s)
        return not (self._world.collides() or self._world.outside_workspace())

    def observation(self) -> np.ndarray:
        """The observation of the current state (what the last reset/step returned), a new array."""
        if self._s is None:
            raise gym.error.ResetNeeded("call reset() before observation()")
        return self._observe()

    def _observe(self) -> np.ndarray:
        return observe(self._s[None], self._goal_centers[self._goal][None], self._ranges[None], self.hitch,
                       self._obs_lo, self._obs_hi, z=self._z)[0]

    def step(self, action):
        s = self._s
        if s is None:
            raise gym.error.ResetNeeded("call reset() before step()")
        if self._failure is not None:
            raise gym.error.ResetNeeded(f"{self._failure}; call reset()")
        flat_mode = self._flat_mode
        override, self._override = self._override, None
        if override is not None:                             # the shield's backup input (set_flat_override)
            act = check_action(action, (2,))
            a_in, flat_mode = override, False
        elif flat_mode:
            try:
                act = np.array(action, dtype=float)          # copy: single_step clips it in place
            except (TypeError, ValueError):
                act = None
            if act is None or act.shape != (2,):
                check_action(action, (2,))                   # raises the documented ValueError
            a_in = self._zero2
        else:
            act = check_action(action, (2,))
            a_in = dynamics.flat_input(s[None], act[None], self.action_mode, self.limits, self.hitch,
                                       z=self._z)[0]
        world = self._world
        pts, nrm, starts, bboxes = self._pieces
        # action clip, flat input, RK4 (followset.model.advance_row) with every intermediate substep end
        # checked and the continuous-time flag (kernels.checked_period), eq. (5), observation 0-6, rays
        ok, singular, d, hitch_angle, act_sq, flags = kernels.single_step(
            s, self._z1, act, a_in, flat_mode, self._params, self._goal_c, world.ray_dirs, world.n_tank_rays,
            world.points, self._obs7, self._body, pts, nrm, starts, bboxes, self._clear, self._cwork,
            PYMUNK_SKIP_CLEARANCE)
        if not ok:
            check_action(action, (2,))                       # non-finite: raises, the state is unchanged
        # second line of defence (reset refuses absurd states): one finite sum covers x and v1 —
        # d needs x1, x2, x4; the hitch angle x3; obs7[3] is x5, obs7[1] is v1
        if not math.isfinite(d + hitch_angle + self._obs7[1] + self._obs7[3]):
            return self._non_finite_step(action, act_sq, singular)
        world.place(s[2], s[3])
        # the period end by pymunk, the intermediate substep ends by the compiled geometry; pymunk is not
        # asked where the new state's clearance lower bounds already prove it clear (kernels.ASK_*)
        collision = bool(flags & _MID_COLLISION) or (bool(flags & _ASK_COLLISION) and world.collides())
        workspace = bool(flags & _MID_WORKSPACE) or (bool(flags & _ASK_WORKSPACE) and world.outside_workspace())
        hitch = abs(hitch_angle) > self._hitch_bound or bool(flags & _MID_HITCH)
        world.cast_rays()
        obs = np.empty(self._obs_lo.shape, dtype=np.float32)
        kernels.finish_observation(self._obs7, world.query_info, world.alpha_col, self._lidar_range,
                                   self._obs_lo, self._obs_hi, self._ranges, obs)
        z = self._z1
        self._trace.append((z[0], z[1]))
        success = d <= self._goal_r
        c = rewards.costs(collision, hitch, workspace)
        violation = c["cost"] > 0
        terms = dict(zip(rewards.REWARD_TERMS, rewards.reward_row(self._rw, self._dist, d, success, violation,
                                                                  act_sq)))
        self._dist = d
        reward = sum(terms.values())
        terminated = bool(success or (violation and self.terminate_on_violation))
        c_total = c.pop("cost")
        info = {"rewards": terms, "cost": c_total, "costs": c,
                "is_success": success, "distance": d, "singular": singular, "swept": bool(flags & _SWEPT)}
        if self.render_mode == "human":
            self.render()
        return obs, reward, terminated, False, info

    def _non_finite_step(self, action, act_sq: float, singular: bool):
        """End the episode as a violation of every channel: the state is not a state any more."""
        self._failure = (f"step: the simulation produced a non-finite state x = {self._s.tolist()} "
                         f"(action {np.asarray(action).tolist()!r:.60})")
        logger.error("%s; the episode ends as a violation", self._failure)
        # the distance did not change: no progress term; no success; the collision penalty applies
        terms = dict(zip(rewards.REWARD_TERMS, rewards.reward_row(self._rw, self._dist, self._dist, False, True,
                                                                  act_sq)))
        c = rewards.costs(True, True, True)    # no constraint can be shown to hold on a non-finite state
        cost = c.pop("cost")
        info = {"rewards": terms, "cost": cost, "costs": c, "is_success": False, "distance": self._dist,
                "singular": singular, "swept": True, "non_finite": True}
        return np.zeros(self._obs_lo.shape, dtype=np.float32), sum(terms.values()), True, False, info

    # ------------------------------------------------------------ copy / pickle
    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_renderer"] = None    # may hold a matplotlib window; rebuilt on the next render()
        state.pop("_z1", None)       # a view of _z: re-made below, or the copy's step would update a stray array
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        if getattr(self, "_z", None) is not None:
            self._z1 = self._z[0]

    # ------------------------------------------------------------ rendering
    def render(self):
        if self.render_mode is None:
            gym.logger.warn("render() called without a render_mode; pass render_mode='rgb_array' or 'human'")
            return None
        if self._s is None:
            raise gym.error.ResetNeeded("call reset() before render()")
        if self._renderer is None:
            self._renderer = Renderer(self.map_spec, width=self._render_width)
            for boxes, rgba in self._overlays:
                self._renderer.add_overlay(boxes, rgba)
        parts = self.map_spec.robot.parts(self._s[:5])
        rays = self._world.ray_endpoints(self._ranges) if self.lidar.n_rays else None
        frame = self._renderer.frame(parts, self._goal, rays, np.array(self._trace),
                                     marks=np.array(self.render_marks).reshape(-1, 2), alert=self.render_alert)
        if self.render_mode == "human":
            self._renderer.show(frame, self.metadata["render_fps"])
            return None
        return frame

    def close(self):
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
