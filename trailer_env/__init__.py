"""trailer_env: Gymnasium environments of a tank towing a trailer (composes :mod:`followset`).

Importing the package registers ``TankTrailer-v0``:

>>> import gymnasium as gym, trailer_env
>>> env = gym.make("TankTrailer-v0", map="harbor", action_mode="flat", render_mode="rgb_array")

``gym.make_vec("TankTrailer-v0", num_envs=N)`` uses the native batched
:class:`~trailer_env.vector.TankTrailerVectorEnv`; ``vectorization_mode="sync"``
the standard ``SyncVectorEnv``.
"""

from gymnasium.envs.registration import register, registry

from .config import ActionLimits, LidarConfig, RewardConfig, SimConfig
from .env import TankTrailerEnv

__all__ = ["TankTrailerEnv", "TankTrailerVectorEnv", "SimConfig", "ActionLimits", "RewardConfig",
           "LidarConfig", "MAX_EPISODE_STEPS"]

#: 60 s at the default 10 Hz control rate
MAX_EPISODE_STEPS = 600

if "TankTrailer-v0" not in registry:
    register(id="TankTrailer-v0", entry_point="trailer_env.env:TankTrailerEnv",
             vector_entry_point="trailer_env.vector:TankTrailerVectorEnv",
             max_episode_steps=MAX_EPISODE_STEPS)


def __getattr__(name):
    if name == "TankTrailerVectorEnv":
        from .vector import TankTrailerVectorEnv
        return TankTrailerVectorEnv
    raise AttributeError(name)
