"""One env over several maps: a map per episode, chosen from the seed (the islands generalization task).

``TankTrailer-v0`` holds one map for its lifetime; :class:`MultiMapEnv` holds one env per map (each
built as usual, shielded or not, with its own certificate) and, on every reset, picks the map of the
episode:

* ``reset(seed=s)``: map ``s mod K`` (so the evaluation seeds 1 000 000 + k visit the maps in turn, and
  env i of a training ``make_vec_env(seed=s0)`` starts on map ``(s0 + i) mod K``); that env is reset with
  seed s, and this env's generator is seeded with s;
* ``reset()`` (the auto-resets of a vector env): a map drawn uniformly by this env's generator, the env
  reset with a seed drawn from the same generator — the sequence of maps and episodes is a function of
  the first seed only (deterministic, as ``training.train`` promises).

Every info (reset and step) gets ``map_index`` and ``map_name``. All maps must give the same observation
and action spaces (the islands maps share their size, so their lidar and goal bounds agree).
"""

from __future__ import annotations

import logging
from typing import Any, Sequence

import gymnasium as gym

__all__ = ["MultiMapEnv"]

logger = logging.getLogger(__name__)


class MultiMapEnv(gym.Env):
    """A map per episode among ``envs`` (see the module docstring).

    :param envs: one env per map (e.g. :func:`training.common.make_env` for each), at least one.
    :param names: the map names, one per env (reported in the infos).
    """

    def __init__(self, envs: Sequence[gym.Env], names: Sequence[str]):
        envs, names = list(envs), [str(n) for n in names]
        if not envs:
            raise ValueError("MultiMapEnv: parameter 'envs' must hold at least one env, got none")
        if len(names) != len(envs):
            raise ValueError(f"MultiMapEnv: parameter 'names' must name each of the {len(envs)} envs, "
                             f"got {len(names)} names")
        for env, name in zip(envs[1:], names[1:]):
            for attr in ("observation_space", "action_space"):
                if getattr(env, attr) != getattr(envs[0], attr):
                    raise ValueError(f"MultiMapEnv: map {name!r} has {attr} {getattr(env, attr)}, map {names[0]!r} "
                                     f"{getattr(envs[0], attr)}: the maps of one run must share their spaces "
                                     f"(same workspace size and lidar)")
        self.envs = envs
        self.map_names = names
        self.observation_space = envs[0].observation_space
        self.action_space = envs[0].action_space
        self.render_mode = getattr(envs[0], "render_mode", None)
        self.metadata = dict(getattr(envs[0], "metadata", {}))
        self.current = 0

    @property
    def unwrapped(self):
        """The base env of the current episode's map (``TankTrailerEnv``)."""
        return self.envs[self.current].unwrapped

    @property
    def env(self) -> gym.Env:
        """The env of the current episode's map."""
        return self.envs[self.current]

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        k = len(self.envs)
        if seed is not None:
            self.current = int(seed) % k
            sub_seed = int(seed)
        else:
            self.current = int(self.np_random.integers(k))
            sub_seed = int(self.np_random.integers(2**31 - 1))
        obs, info = self.envs[self.current].reset(seed=sub_seed, options=options)
        info = dict(info)
        info.update(map_index=self.current, map_name=self.map_names[self.current])
        return obs, info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.envs[self.current].step(action)
        info = dict(info)
        info.update(map_index=self.current, map_name=self.map_names[self.current])
        return obs, reward, terminated, truncated, info

    def render(self):
        return self.envs[self.current].render()

    def close(self):
        for env in self.envs:
            env.close()
        super().close()
