"""trailer_env: Gymnasium environments of a tank towing a trailer (composes :mod:`followset`).

Importing the package registers ``TankTrailer-v0``:

>>> import gymnasium as gym, trailer_env
>>> env = gym.make("TankTrailer-v0", map="harbor", action_mode="flat", render_mode="rgb_array")

``gym.make_vec("TankTrailer-v0", num_envs=N)`` uses the native batched
:class:`~trailer_env.vector.TankTrailerVectorEnv`; ``vectorization_mode="sync"``
the standard ``SyncVectorEnv``. ``gym.make("TankTrailer-v0", shield=True)`` wraps the env in
:class:`~trailer_env.shield.FollowSetShield` (the map's certificate comes from the cache).
"""

from gymnasium.envs.registration import register, registry

from .config import ActionLimits, LidarConfig, RewardConfig, ShieldConfig, SimConfig
from .env import TankTrailerEnv

__all__ = ["TankTrailerEnv", "TankTrailerVectorEnv", "FollowSetShield", "SimConfig", "ActionLimits",
           "RewardConfig", "LidarConfig", "ShieldConfig", "MAX_EPISODE_STEPS"]

#: 60 s at the default 10 Hz control rate
MAX_EPISODE_STEPS = 600

if "TankTrailer-v0" not in registry:
    register(id="TankTrailer-v0", entry_point="trailer_env.shield:make_env",
             vector_entry_point="trailer_env.vector:TankTrailerVectorEnv",
             max_episode_steps=MAX_EPISODE_STEPS)


def __getattr__(name):
    if name == "TankTrailerVectorEnv":
        from .vector import TankTrailerVectorEnv
        return TankTrailerVectorEnv
    if name == "FollowSetShield":
        from .shield import FollowSetShield
        return FollowSetShield
    raise AttributeError(name)
