"""Native batched TankTrailer-v0: numpy over all sub-envs at once (``gym.make_vec`` default).

The step is one compiled call, :func:`trailer_env.kernels.vector_step`, over an
(N, 6) state array: the same per-robot kernels as the single env (flat-mode
envelope, :func:`followset.model.advance_row` RK4, eq. (5), observation,
:func:`trailer_env.rewards.reward_row`); collisions, workspace and lidar come from
the compiled rows of :class:`~trailer_env.geometry.MapGeometry` (kept consistent
with pymunk by the tests) instead of one pymunk space per sub-env.

Sub-env i is seeded with ``seed + i`` and draws its goal and start exactly as
``TankTrailerEnv`` does, so this env reproduces ``vectorization_mode="sync"``
(``AutoresetMode.NEXT_STEP``: the step after an episode ends returns the reset
observation with reward 0 and ``terminated = truncated = False``).

Every RK4 substep end is judged (collision, workspace, hitch: the cost channels) and
``info["swept"]`` is the single env's continuous-time flag (:func:`trailer_env.kernels.checked_period`).

``info`` holds arrays (and ``_key`` masks, Gymnasium's vector convention):
``rewards`` (dict of terms), ``cost``, ``costs`` (dict of channels),
``is_success``, ``distance``, ``singular``, ``swept``; on autoreset rows ``goal_index``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from followset import model
from followset.mapspec import MapSpec

from . import dynamics, kernels, rewards
from .rewards import reward_weights
from .config import ActionLimits, LidarConfig, RewardConfig, SimConfig
from .env import check_action, check_render_width, configure, resolve_goal, sample_start
from .geometry import MapGeometry
from .observation import observation_space
from .render import Renderer

__all__ = ["TankTrailerVectorEnv"]

#: rows of the step's "_key" mask array (one allocation per step, one row per mask): the reward
#: terms', "_rewards", "_cost", the cost channels' (keyed "_<channel>_cost" here: two names are shared
#: with the reward terms), "_costs", "_is_success", "_singular", all the live rows; "_distance": all True
_MASK_ROWS = (*("_" + k for k in rewards.REWARD_TERMS), "_rewards", "_cost",
              *("_" + k + "_cost" for k in rewards.COST_CHANNELS), "_costs", "_is_success", "_singular", "_swept",
              "_distance")
_MASK = {k: i for i, k in enumerate(_MASK_ROWS)}
_COST = {k: i for i, k in enumerate(kernels.COST_ROWS)}
_FLAG = {k: i for i, k in enumerate(kernels.FLAG_ROWS)}
#: (mask key, mask row) of the reward terms; (channel, mask key, mask row, costs row) of the cost channels
_TERM_KEYS = tuple(("_" + k, _MASK["_" + k]) for k in rewards.REWARD_TERMS)
_CHANNEL_KEYS = tuple((k, "_" + k, _MASK["_" + k + "_cost"], _COST[k]) for k in rewards.COST_CHANNELS)


class TankTrailerVectorEnv(VectorEnv):
    """N tank-trailers on one map, stepped together. Arguments as :class:`~trailer_env.env.TankTrailerEnv`,
    plus ``num_envs`` and ``max_episode_steps`` (truncation; None = never)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10, "autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(self, num_envs: int = 1, map: str | MapSpec | dict = "paper", action_mode: str = "flat",
                 render_mode: str | None = None, *, sim: SimConfig | dict | None = None,
                 limits: ActionLimits | dict | None = None, rewards: RewardConfig | dict | None = None,
                 lidar: LidarConfig | dict | None = None, goal: int | str | None = None,
                 terminate_on_violation: bool = True, max_episode_steps: int | None = None,
                 render_width: int = 400, shield: bool = False):
        if shield:
            raise ValueError("parameter 'shield': the native vector env has no shield; use "
                             "gym.make_vec('TankTrailer-v0', num_envs=N, vectorization_mode='sync', shield=True) "
                             "(one FollowSetShield per env)")
        if isinstance(num_envs, bool) or not isinstance(num_envs, int) or num_envs < 1:
            raise ValueError(f"parameter 'num_envs' must be an int >= 1, got {num_envs!r}")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"parameter 'render_mode' must be None or 'rgb_array', got {render_mode!r}")
        if max_episode_steps is not None and not (isinstance(max_episode_steps, int) and max_episode_steps > 0):
            raise ValueError(f"parameter 'max_episode_steps' must be an int > 0 or None, got {max_episode_steps!r}")
        self.num_envs = num_envs
        configure(self, map, action_mode, sim, limits, rewards, lidar, goal, terminate_on_violation)
        self.render_mode = render_mode
        self.max_episode_steps = max_episode_steps
        self.geometry = MapGeometry(self.map_spec, self.lidar)

        self.single_action_space = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
        self.single_observation_space = observation_space(self.map_spec.diameter, self.lidar)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self._lo, self._hi = self.single_observation_space.low, self.single_observation_space.high
        self._goal_centers = np.array([g.center for g in self.map_spec.goals])
        self._goal_radii = np.array([g.radius for g in self.map_spec.goals])

        N = num_envs
        self._rngs: list[np.random.Generator | None] = [None] * N
        self._s = np.zeros((N, 6))
        self._z = np.zeros((N, 6))
        self._goal = np.zeros(N, dtype=int)
        self._dist = np.zeros(N)
        self._steps = np.zeros(N, dtype=int)
        self._ranges = np.zeros((N, self.lidar.n_rays))
        self._needs_reset = np.zeros(N, dtype=bool)
        self._started = False
        self._renderer: Renderer | None = None
        self._render_width = check_render_width(render_width, self.map_spec, render_mode is not None)
        self._params = kernels.step_params(self.limits, self.sim, self.hitch, self.lidar.max_range,
                                           float(self.map_spec.hitch_bound), self.terminate_on_violation)
        self._robot_geometry = kernels.robot_geometry(self.geometry)
        self._body = kernels.check_body(self._robot_geometry)
        self._clear = np.full((N, len(kernels.CLEAR_ROWS)), np.nan)   # clearance lower bounds of each state
        self._lidar_geometry = kernels.lidar_geometry(self.geometry)
        self._rw = reward_weights(self.reward_config)
        self._zero_a = np.zeros((N, 2))

    # ------------------------------------------------------------ state
    @property
    def state(self) -> np.ndarray:
        """x (N, 5) (copy)."""
        return self._s[:, :5].copy()

    def _start_ok(self, s: np.ndarray) -> bool:
        g = self.geometry
        return not (g.collides(s[None, :5])[0] or g.outside_workspace(s[None, :5])[0])

    def _reset_rows(self, rows: np.ndarray, goal_opt) -> None:
        for i in rows:
            rng = self._rngs[i]
            goal = resolve_goal(self.map_spec, goal_opt)
            self._goal[i] = int(rng.integers(len(self.map_spec.goals))) if goal is None else goal
            self._s[i] = sample_start(self.map_spec, rng, self._start_ok)
        self._steps[rows] = 0
        self._gc = np.ascontiguousarray(self._goal_centers[self._goal])    # (N, 2) goal centres
        self._gr = np.ascontiguousarray(self._goal_radii[self._goal], dtype=float)
        s = self._s[rows]
        z = model.flat_from_state(s[:, :5], s[:, 5], self.hitch)          # eq. (5)
        self._z[rows] = z
        self._dist[rows] = np.hypot(*(z[:, :2] - self._goal_centers[self._goal[rows]]).T)
        self._ranges[rows] = self.geometry.lidar_ranges(s[:, :5])
        self._clear[rows] = np.nan                 # measured on the next step (kernels.checked_period)

    def _obs(self) -> np.ndarray:
        out = np.empty((self.num_envs, self._lo.shape[0]), dtype=np.float32)
        kernels.observe_kernel(self._s, self._z, self._gc, self._ranges, self._lo, self._hi, out)   # = observe()
        return out

    # ------------------------------------------------------------ gym API
    def reset(self, *, seed: int | list[int | None] | None = None, options: dict[str, Any] | None = None):
        N = self.num_envs
        if seed is None:
            seeds = [None] * N
        elif isinstance(seed, (int, np.integer)):
            seeds = [int(seed) + i for i in range(N)]
        else:
            seeds = list(seed)
            if len(seeds) != N:
                raise ValueError(f"reset: parameter 'seed' must be an int or {N} seeds, got {len(seeds)}")
        options = dict(options or {})
        unknown = set(options) - {"goal", "reset_mask"}
        if unknown:
            raise ValueError(f"reset: unknown option(s) {sorted(unknown)}; known: goal, reset_mask")
        mask = np.asarray(options.get("reset_mask", np.ones(N, dtype=bool)), dtype=bool)
        if mask.shape != (N,):
            raise ValueError(f"reset: option 'reset_mask' must have shape ({N},), got {mask.shape}")
        for i in range(N):
            if mask[i] and (seeds[i] is not None or self._rngs[i] is None):
                self._rngs[i], _ = seeding.np_random(seeds[i])
        rows = np.nonzero(mask)[0]
        self._reset_rows(rows, options.get("goal", self.goal_choice))
        self._needs_reset[rows] = False
        self._started = True
        info = {"goal_index": self._goal.copy(), "_goal_index": mask.copy(),
                "distance": self._dist.copy(), "_distance": mask.copy()}
        return self._obs(), info

    def step(self, actions):
        if not self._started:
            raise RuntimeError("TankTrailerVectorEnv: call reset() before step()")
        N = self.num_envs
        try:
            act = np.array(actions, dtype=float)
        except (TypeError, ValueError):
            act = None
        if act is None or act.shape != (N, 2):
            check_action(actions, (N, 2))                 # raises the documented ValueError
        done = self._needs_reset.copy()
        live = ~done
        if self.action_mode == "flat":
            a_in = self._zero_a
        else:
            a_in = dynamics.flat_input(self._s, np.clip(act, -1.0, 1.0), self.action_mode, self.limits, self.hitch,
                                       z=self._z)
        terms = np.empty((len(rewards.REWARD_TERMS), N))       # fresh: their rows go into info
        costs = np.empty((len(kernels.COST_ROWS), N))
        flags = np.empty((len(kernels.FLAG_ROWS), N), dtype=bool)
        # commits the live rows of s, z, ranges, dist in place (kernels.vector_step: the single env's
        # arithmetic per robot, with the numpy geometry's compiled rows instead of pymunk)
        ok, reward = kernels.vector_step(
            self._s, self._z, act, a_in, self.action_mode == "flat", self._params, self._gc, self._gr, live,
            self._dist, self._ranges, self._rw, self._robot_geometry, self._lidar_geometry, terms, costs, flags,
            self._clear)
        if not ok:
            check_action(actions, (N, 2))                 # non-finite: raises, nothing was changed
        steps = self._steps + 1
        truncated = ((steps >= self.max_episode_steps) & live) if self.max_episode_steps else np.zeros(N, dtype=bool)
        self._steps = np.where(live, steps, self._steps)
        terminated = flags[_FLAG["terminated"]]
        rows = np.nonzero(done)[0]
        if rows.size:
            self._reset_rows(rows, self.goal_choice)
        self._needs_reset = terminated | truncated

        m = np.empty((len(_MASK_ROWS), N), dtype=bool)           # the "_key" masks (_MASK_ROWS)
        m[:-1] = live
        m[_MASK["_distance"]] = True                             # every row has a distance
        info = {"rewards": {**{k: terms[j] for j, k in enumerate(rewards.REWARD_TERMS)},
                            **{key: m[row] for key, row in _TERM_KEYS}}, "_rewards": m[_MASK["_rewards"]],
                "cost": costs[_COST["cost"]], "_cost": m[_MASK["_cost"]],
                "costs": {**{k: costs[c] for k, _, _, c in _CHANNEL_KEYS},
                          **{key: m[row] for _, key, row, _ in _CHANNEL_KEYS}}, "_costs": m[_MASK["_costs"]],
                "is_success": flags[_FLAG["is_success"]], "_is_success": m[_MASK["_is_success"]],
                "distance": self._dist.copy(), "_distance": m[_MASK["_distance"]],
                "singular": flags[_FLAG["singular"]], "_singular": m[_MASK["_singular"]],
                "swept": flags[_FLAG["swept"]], "_swept": m[_MASK["_swept"]]}
        if rows.size:
            info["goal_index"] = self._goal.copy()
            info["_goal_index"] = done.copy()
        return self._obs(), reward, terminated, truncated, info

    def render(self):
        if self.render_mode is None:
            return None
        if self._renderer is None:
            self._renderer = Renderer(self.map_spec, width=self._render_width)
        parts = self.map_spec.robot.parts(self._s[:, :5])
        org, d = self.geometry.rays(self._s[:, :5])
        ends = org + self._ranges[..., None] * d
        frames = []
        for i in range(self.num_envs):
            p = {k: v[i] for k, v in parts.items()}
            rays = np.stack([org[i], ends[i]], axis=1) if self.lidar.n_rays else None
            frames.append(self._renderer.frame(p, int(self._goal[i]), rays, None))
        return tuple(frames)

    def close_extras(self, **kwargs):
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
