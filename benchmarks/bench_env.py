"""Throughput of TankTrailer-v0 against CartPole-v1, measured in one run; plus a learnability proxy.

    .venv/bin/python benchmarks/bench_env.py            # ~1 min on 2 cores
    .venv/bin/python benchmarks/bench_env.py --steps 3000 --no-proxy

Prints steps/s for CartPole-v1 (gym.make), the single TankTrailer-v0 with
lidar (16 pymunk rays, default flat mode), the sync vector env and the
native vector env (64 envs each, env-steps/s), the ratios against the issue's
targets (single >= CartPole / 4, native >= 10 x single), a per-component
breakdown of one single-env step, and the learnability proxy behind the
action modes (random and goal-seeking policies in both modes; PPO runs are in
compare_action_modes.py).
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import numpy as np

import trailer_env  # noqa: F401
from followset import model
from trailer_env import dynamics, kernels
from trailer_env.vector import TankTrailerVectorEnv


def _rate(env, steps: int, actions: np.ndarray, vector: bool = False) -> float:
    env.reset(seed=0)
    for i in range(min(50, steps)):                      # warm-up
        out = env.step(actions[i % len(actions)])
        if not vector and (out[2] or out[3]):
            env.reset()
    t = time.perf_counter()
    for i in range(steps):
        out = env.step(actions[i % len(actions)])
        if not vector and (out[2] or out[3]):
            env.reset()
    return steps / (time.perf_counter() - t)


def _us(fn, n: int = 2000) -> float:
    fn()
    t = time.perf_counter()
    for _ in range(n):
        fn()
    return (time.perf_counter() - t) / n * 1e6


def throughput(steps: int, vec_steps: int, n_envs: int) -> dict:
    rng = np.random.default_rng(0)
    res = {}
    cart = gym.make("CartPole-v1")
    res["CartPole-v1"] = _rate(cart, steps * 4, rng.integers(0, 2, 1000))
    single = gym.make("TankTrailer-v0")
    a1 = rng.uniform(-1, 1, (1000, 2)).astype(np.float32)
    res["TankTrailer-v0 (lidar 16 rays)"] = _rate(single, steps, a1)
    res["  same, action_mode=velocity"] = _rate(gym.make("TankTrailer-v0", action_mode="velocity"), steps, a1)
    aN = rng.uniform(-1, 1, (50, n_envs, 2)).astype(np.float32)
    sync = gym.make_vec("TankTrailer-v0", num_envs=n_envs, vectorization_mode="sync")
    res[f"sync vector x{n_envs}"] = n_envs * _rate(sync, max(vec_steps // 4, 20), aN, vector=True)
    native = gym.make_vec("TankTrailer-v0", num_envs=n_envs)
    res[f"native vector x{n_envs}"] = n_envs * _rate(native, vec_steps, aN, vector=True)
    return res


def breakdown() -> dict:
    env = gym.make("TankTrailer-v0")
    env.reset(seed=0)
    u = env.unwrapped
    s, z = u._s[None], u._z
    act = np.array([[0.3, 0.2]])
    a = dynamics.flat_input(s, act, "flat", u.limits, 1.0, z=z)
    w = u._world
    s1, z1, act1, obs7 = u._s.copy(), u._z1.copy(), act[0].copy(), u._obs7.copy()
    obs = np.empty(u._obs_lo.shape, dtype=np.float32)
    ranges = np.empty(u.lidar.n_rays)
    return {
        "whole step (gym.make wrappers)": _us(lambda: env.step(act[0]), 1000),
        "flat_input (velocity: TrackingController β)": _us(lambda: dynamics.flat_input(s, act, "velocity", u.limits, 1.0, z=z)),
        "flat_input (flat: envelope)": _us(lambda: dynamics.flat_input(s, act, "flat", u.limits, 1.0, z=z)),
        "advance (RK4 x substeps of followset.model)": _us(lambda: dynamics.advance(s, a, 1.0, u.sim)),
        "  one closed-loop RHS (feedback + eq. (2))": _us(lambda: dynamics.closed_loop_rhs(s, a, 1.0, u.sim)),
        "flat_from_state (eq. (5))": _us(lambda: model.flat_from_state(s[:, :5], s[:, 5], 1.0)),
        "pymunk set_state": _us(lambda: u._world.set_state(u._s, z[0, :2])),
        "pymunk collisions (3 shape_query)": _us(u._world.collides),
        "pymunk lidar (16 segment_query_first)": _us(u._world.lidar_ranges),
        "observation (numpy API)": _us(u._observe),
        "step path: kernels.single_step (clip, envelope, RK4, eq. (5), obs 0-6, rays)": _us(
            lambda: kernels.single_step(s1, z1, act1, u._zero2, True, u.step_params, u._goal_c, w.ray_dirs,
                                        w.n_tank_rays, w.points, obs7)),
        "step path: pymunk place (2 bodies + reindex)": _us(lambda: w.place(s1[2], s1[3])),
        "step path: pymunk collides + outside_workspace": _us(lambda: (w.collides(), w.outside_workspace())),
        "step path: pymunk cast_rays (16 cpSpaceSegmentQueryFirst)": _us(w.cast_rays),
        "step path: kernels.finish_observation": _us(
            lambda: kernels.finish_observation(obs7, w.query_info, w.alpha_col, 15.0, u._obs_lo, u._obs_hi,
                                               ranges, obs)),
    }


def _policy(kind: str, mode: str, obs: np.ndarray, rng, limits) -> np.ndarray:
    n = obs.shape[0]
    if kind == "random":
        return rng.uniform(-1, 1, (n, 2))
    bearing = np.arctan2(obs[:, 6], obs[:, 5])                 # goal direction in the trailer frame
    if mode == "velocity":
        return np.stack([np.zeros(n), np.clip(bearing / limits.max_heading_offset, -1, 1)], axis=1)
    z3, z4, z6 = obs[:, 0], obs[:, 1], obs[:, 2]               # flat: PD on speed and turn rate
    a1 = np.clip((1.0 * (1.75 - z3) - 2.0 * z4) / limits.max_jerk, -1, 1)
    a2 = np.clip(2.0 * (np.clip(0.6 * bearing, -0.5, 0.5) - z6) / limits.max_turn_accel, -1, 1)
    return np.stack([a1, a2], axis=1)


def proxy(episodes: int = 64, n_envs: int = 64) -> None:
    """Random / goal-seeking policies: mean return, success and violation rates per action mode."""
    print(f"\nlearnability proxy (paper map, {episodes} episodes each, no learning):")
    print(f"  {'mode':9s} {'policy':12s} {'return':>8s} {'success':>8s} {'violation':>9s} {'steps':>6s}")
    for mode in ("velocity", "flat"):
        for kind in ("random", "goal-seeking"):
            env = TankTrailerVectorEnv(n_envs, action_mode=mode, max_episode_steps=trailer_env.MAX_EPISODE_STEPS)
            rng = np.random.default_rng(1)
            obs, _ = env.reset(seed=123)
            ret, steps = np.zeros(n_envs), np.zeros(n_envs)
            done = np.zeros(n_envs, dtype=bool)
            rets, succ, viol, lens = [], [], [], []
            while len(rets) < episodes:
                obs, r, te, tr, info = env.step(_policy(kind, mode, obs, rng, env.limits))
                live = ~done
                ret += np.where(live, r, 0.0)
                steps += live
                for i in np.nonzero(live & (te | tr))[0]:
                    rets.append(ret[i]); lens.append(steps[i])
                    succ.append(bool(info["is_success"][i])); viol.append(info["cost"][i] > 0)
                    ret[i] = steps[i] = 0
                done = te | tr
            print(f"  {mode:9s} {kind:12s} {np.mean(rets):8.2f} {np.mean(succ):8.2f} {np.mean(viol):9.2f} "
                  f"{np.mean(lens):6.0f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=3000, help="single-env steps (CartPole: 4x)")
    ap.add_argument("--vec-steps", type=int, default=300, help="vector steps (x num_envs env-steps)")
    ap.add_argument("--num-envs", type=int, default=64)
    ap.add_argument("--no-proxy", action="store_true")
    args = ap.parse_args()

    res = throughput(args.steps, args.vec_steps, args.num_envs)
    print("throughput (env-steps/s):")
    for k, v in res.items():
        print(f"  {k:34s} {v:12,.0f}")
    cart, single = res["CartPole-v1"], res["TankTrailer-v0 (lidar 16 rays)"]
    sync, native = res[f"sync vector x{args.num_envs}"], res[f"native vector x{args.num_envs}"]
    print("ratios:")
    print(f"  single / CartPole   = {single / cart:7.3f}   (target >= 0.25: {'met' if single / cart >= 0.25 else 'NOT met'})")
    print(f"  native / single     = {native / single:7.1f}   (target >= 10: {'met' if native / single >= 10 else 'NOT met'})")
    print(f"  native / sync       = {native / sync:7.1f}")
    print("single-env step breakdown (µs per call):")
    for k, v in breakdown().items():
        print(f"  {k:78s} {v:8.1f}")
    if not args.no_proxy:
        proxy()


if __name__ == "__main__":
    main()
