"""Short PPO runs in both action modes: the evidence behind the default ``action_mode``.

    .venv/bin/python benchmarks/compare_action_modes.py --timesteps 150000

Trains SB3 PPO (8 envs, VecNormalize) on TankTrailer-v0 (``--map``, default paper) per mode
with the same seed and budget, then evaluates the deterministic policy on
50 episodes: mean return, success rate, violation rate. Needs the ``train``
extra (torch CPU, stable-baselines3).
"""

from __future__ import annotations

import argparse
import logging
import time

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import VecNormalize

import trailer_env  # noqa: F401

logger = logging.getLogger("compare_action_modes")


def run(mode: str, timesteps: int, seed: int, episodes: int, map_name: str = "paper") -> dict:
    venv = VecNormalize(make_vec_env("TankTrailer-v0", n_envs=8, seed=seed,
                                     env_kwargs={"action_mode": mode, "map": map_name}),
                        norm_obs=True, norm_reward=True, gamma=0.99)
    model = PPO("MlpPolicy", venv, n_steps=256, batch_size=256, n_epochs=5, gamma=0.99, seed=seed,
                device="cpu", verbose=0)
    t = time.perf_counter()
    model.learn(total_timesteps=timesteps)
    train_s = time.perf_counter() - t
    venv.training = False
    env = gym.make("TankTrailer-v0", action_mode=mode, map=map_name)
    rets, succ, viol = [], [], []
    for ep in range(episodes):
        obs, _ = env.reset(seed=10_000 + ep)
        done, ret = False, 0.0
        while not done:
            a, _ = model.predict(venv.normalize_obs(obs[None]), deterministic=True)
            obs, r, te, tr, info = env.step(a[0])
            ret += r
            done = te or tr
        rets.append(ret)
        succ.append(info["is_success"])
        viol.append(info["cost"] > 0)
    return {"mode": mode, "train_s": train_s, "return": float(np.mean(rets)), "success": float(np.mean(succ)),
            "violation": float(np.mean(viol))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--timesteps", type=int, default=150_000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--modes", nargs="+", default=["velocity", "flat"])
    ap.add_argument("--map", default="paper")
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    torch.set_num_threads(1)
    for mode in args.modes:
        r = run(mode, args.timesteps, args.seed, args.episodes, args.map)
        logger.info("map=%s seed=%d %-9s timesteps=%d train=%.0fs return=%.2f success=%.2f violation=%.2f", args.map, args.seed, r["mode"],
                    args.timesteps, r["train_s"], r["return"], r["success"], r["violation"])


if __name__ == "__main__":
    main()
