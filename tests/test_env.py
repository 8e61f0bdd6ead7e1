"""TankTrailer-v0: API checkers, determinism, rewards/costs/termination, errors, rendering."""

import math
import warnings

import gymnasium as gym
import numpy as np
import pytest

import trailer_env  # noqa: F401  (registers TankTrailer-v0)
from followset import model
from trailer_env import TankTrailerEnv


def test_registered_and_default():
    env = gym.make("TankTrailer-v0")
    assert env.spec.max_episode_steps == trailer_env.MAX_EPISODE_STEPS
    obs, info = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    obs, r, terminated, truncated, info = env.step(env.action_space.sample())
    assert env.observation_space.contains(obs) and isinstance(r, float)
    u = env.unwrapped
    assert u.map_spec.name == "paper" and u.action_mode == "flat"
    assert u.state.shape == (5,)
    assert env.metadata["render_fps"] == 10


def test_gymnasium_check_env_no_warnings():
    from gymnasium.utils.env_checker import check_env
    for kwargs in ({}, {"map": "harbor", "action_mode": "velocity", "render_mode": "rgb_array"}):
        env = gym.make("TankTrailer-v0", **kwargs).unwrapped
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            check_env(env)


def test_sb3_check_env_no_warnings():
    from stable_baselines3.common.env_checker import check_env
    env = gym.make("TankTrailer-v0")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(env, warn=True)


def _rollout(env, seed, n=120):
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    out = [obs]
    for _ in range(n):
        obs, r, te, tr, info = env.step(rng.uniform(-1, 1, 2).astype(np.float32))
        out.append(np.concatenate([obs, [r, te, tr, info["cost"]], env.unwrapped.state]))
        if te or tr:
            obs, _ = env.reset()
            out.append(obs)
    return out


@pytest.mark.parametrize("mode", ["velocity", "flat"])
def test_determinism(mode):
    a = _rollout(gym.make("TankTrailer-v0", map="harbor", action_mode=mode), 5)
    b = _rollout(gym.make("TankTrailer-v0", map="harbor", action_mode=mode), 5)
    c = _rollout(gym.make("TankTrailer-v0", map="harbor", action_mode=mode), 6)
    assert len(a) == len(b) and all(np.array_equal(p, q) for p, q in zip(a, b))
    assert not np.array_equal(a[0], c[0])


def test_fresh_space_each_reset():
    env = TankTrailerEnv()
    env.reset(seed=0)
    s1 = env._world.space
    env.reset(seed=0)
    assert env._world.space is not s1


def test_rewards_info_and_observation_entries():
    env = TankTrailerEnv(goal="east")
    obs, info = env.reset(seed=1)
    assert info["goal_name"] == "east"
    table = env.observation_table()
    assert len(table) == env.observation_space.shape[0] == 7 + 16
    assert [r[1] for r in table[:7]] == ["trailer_speed", "trailer_accel", "trailer_turn_rate",
                                         "tank_speed", "hitch_angle", "goal_forward", "goal_left"]
    # goal in the trailer frame, by hand
    x = env.state
    y = model.output(x, 1.0)
    d = np.array(env.map_spec.goals[0].center) - y
    c, s = math.cos(x[3]), math.sin(x[3])
    np.testing.assert_allclose(obs[5:7], [c * d[0] + s * d[1], -s * d[0] + c * d[1]], rtol=1e-5)
    assert obs[3] == pytest.approx(1.0) and obs[4] == pytest.approx(0.0)
    d0 = info["distance"]
    obs, r, te, tr, info = env.step(np.array([1.0, 0.0]))
    assert set(info["rewards"]) == {"progress", "success", "collision", "effort"}
    assert r == pytest.approx(sum(info["rewards"].values()))
    assert info["rewards"]["progress"] == pytest.approx(d0 - info["distance"])
    assert info["rewards"]["effort"] == pytest.approx(-0.01)
    assert set(info["costs"]) == {"collision", "hitch", "workspace"} and info["cost"] == 0.0


def _near_goal_state(env, offset):
    g = env.map_spec.goals[env.goal_index]
    y = np.array(g.center) + [offset, 0.0]
    return np.array([y[0] + 1.0, y[1], 0.0, 0.0, 2.0])      # heading +x, trailer at y


def test_success_terminates_with_bonus():
    env = TankTrailerEnv(goal=0)
    env.reset(seed=0)
    env.reset(seed=0, options={"state": _near_goal_state(env, -3.1)})
    obs, r, te, tr, info = env.step(np.array([0.0, 0.0]))
    assert te and not tr and info["is_success"]
    assert info["rewards"]["success"] == 10.0


def test_violations_and_costs():
    env = TankTrailerEnv()
    env.reset(seed=0)
    # drive into the pentagon: tank just left of the edge x ≈ 6.4 at y = 0
    env.reset(seed=0, options={"state": [6.0, 0.0, 0.0, 0.0, 2.0]})
    _, r, te, _, info = env.step(np.zeros(2))
    assert te and info["costs"]["collision"] == 1.0 and info["cost"] == 1.0
    assert info["rewards"]["collision"] == -10.0
    # hitch angle beyond 70°
    env.reset(seed=0, options={"state": [-10.0, 0.0, math.radians(80), 0.0, 1.0]})
    _, _, te, _, info = env.step(np.zeros(2))
    assert te and info["costs"]["hitch"] == 1.0 and info["costs"]["collision"] == 0.0
    # leaving the workspace
    env.reset(seed=0, options={"state": [29.6, 0.0, 0.0, 0.0, 2.0]})
    _, _, te, _, info = env.step(np.zeros(2))
    assert te and info["costs"]["workspace"] == 1.0
    # not terminating on violation, still costed
    env2 = TankTrailerEnv(terminate_on_violation=False)
    env2.reset(seed=0, options={"state": [6.0, 0.0, 0.0, 0.0, 2.0]})
    _, _, te, _, info = env2.step(np.zeros(2))
    assert not te and info["cost"] == 1.0


def test_truncation_by_time_limit():
    env = gym.make("TankTrailer-v0", max_episode_steps=3)
    env.reset(seed=0)
    flags = [env.step(np.zeros(2, dtype=np.float32))[3] for _ in range(3)]
    assert flags == [False, False, True]


@pytest.mark.parametrize("bad", [np.array([np.nan, 0.0]), np.array([0.0, np.inf]), np.zeros(3), [[0.0, 0.0]], "go"])
def test_bad_actions_raise_and_keep_state(bad):
    env = TankTrailerEnv()
    env.reset(seed=0)
    s = env.full_state
    with pytest.raises(ValueError, match="action"):
        env.step(bad)
    np.testing.assert_array_equal(env.full_state, s)


@pytest.mark.parametrize("dtype", [np.float16, np.float32, np.float64, np.longdouble, np.int64, object])
def test_check_action_gives_clipped_float64_for_every_dtype(dtype):
    """check_action's fast path (float arrays) and its general path give the same clipped float64 array."""
    from trailer_env.env import check_action
    x = np.array([4.0, -0.75]).astype(dtype)
    a = check_action(x, (2,))
    assert a.dtype == np.float64
    np.testing.assert_array_equal(a, np.clip(x.astype(np.float64), -1.0, 1.0))
    with pytest.raises(ValueError, match="action must be finite"):
        check_action(np.array([np.inf, 0.0], dtype=np.longdouble), (2,))


def test_out_of_range_actions_are_clipped():
    a, b = TankTrailerEnv(), TankTrailerEnv()
    a.reset(seed=0)
    b.reset(seed=0)
    oa = a.step(np.array([5.0, -7.0]))[0]
    ob = b.step(np.array([1.0, -1.0]))[0]
    np.testing.assert_array_equal(oa, ob)


def test_singular_start_is_finite():
    env = TankTrailerEnv()
    env.reset(seed=0, options={"state": [-10.0, 0.0, 0.0, 0.0, 0.0]})
    obs, r, te, tr, info = env.step(np.array([0.0, 0.3]))
    assert np.all(np.isfinite(obs)) and math.isfinite(r) and info["singular"]
    assert env.state[4] > 0


@pytest.mark.parametrize("kwargs, match", [
    ({"action_mode": "jerk"}, "action_mode"),
    ({"render_mode": "ascii"}, "render_mode"),
    ({"map": "atlantis"}, "atlantis"),
    ({"sim": {"substeps": 0}}, "substeps"),
    ({"sim": {"dt": 0.1}}, "sim"),
    ({"limits": {"min_speed": 4.0}}, "min_speed"),
    ({"goal": "moon"}, "goal"),
    ({"lidar": {"tank_rays": -1}}, "tank_rays"),
])
def test_bad_kwargs_name_the_parameter(kwargs, match):
    with pytest.raises(ValueError, match=match):
        TankTrailerEnv(**kwargs)


def test_custom_map_file_and_config(tmp_path):
    from followset.mapspec import load_map
    path = tmp_path / "mine.json"
    load_map("islands:2").to_json(path)
    env = gym.make("TankTrailer-v0", map=str(path), sim={"control_period": 0.05, "substeps": 2},
                   lidar={"tank_rays": 4, "trailer_rays": 0})
    obs, _ = env.reset(seed=0)
    assert obs.shape == (7 + 4,) and env.metadata["render_fps"] == 20


@pytest.mark.parametrize("map_name", ["paper", "harbor"])
def test_rgb_array_frames(map_name):
    env = gym.make("TankTrailer-v0", map=map_name, render_mode="rgb_array")
    env.reset(seed=0)
    for _ in range(3):
        env.step(env.action_space.sample())
    f = env.render()
    u = env.unwrapped
    assert f.dtype == np.uint8 and f.ndim == 3 and f.shape[2] == 3
    assert f.shape[1] == 600 and f.shape[0] == u._renderer.height
    assert len(np.unique(f.reshape(-1, 3), axis=0)) > 5     # more than background


def test_human_mode_headless():
    env = gym.make("TankTrailer-v0", render_mode="human")
    env.reset(seed=0)
    env.step(env.action_space.sample())
    assert env.render() is None
    env.close()


def test_record_video(tmp_path):
    from gymnasium.wrappers import RecordVideo
    env = RecordVideo(gym.make("TankTrailer-v0", render_mode="rgb_array", max_episode_steps=12),
                      str(tmp_path / "videos"), episode_trigger=lambda e: True, disable_logger=True)
    env.reset(seed=0)
    done = False
    while not done:
        _, _, te, tr, _ = env.step(env.action_space.sample())
        done = te or tr
    env.close()
    videos = list((tmp_path / "videos").glob("*.mp4"))
    assert videos and videos[0].stat().st_size > 1000


def test_overlay_hook():
    env = TankTrailerEnv(render_mode="rgb_array")
    env.reset(seed=0)
    plain = env.render()
    env._renderer.add_overlay(np.array([[[-30, 0], [-30, 0]]]), (0, 200, 0, 120))
    assert not np.array_equal(plain, env.render())


def test_env_integrates_followsets_eq2():
    """One implementation of the dynamics: a step of the env is followset.model.advance (the compiled
    RK4 kernel of eq. (2) under feedback (4)) bit for bit, and that kernel is rk4_step of
    model.closed_loop_dynamics, whose ẋ is model.dynamics (test_model)."""
    from trailer_env import dynamics
    env = TankTrailerEnv(sim={"substeps": 3})
    env.reset(seed=0)
    s0 = env.full_state
    act = np.array([0.3, -0.2])
    a = dynamics.flat_input(s0[None], act[None], "flat", env.limits, env.hitch)[0]
    env.step(act)
    sim = env.sim
    expect, _ = model.advance(s0, a, env.hitch, sim.dt, 3, sim.min_speed, sim.stall_accel)
    np.testing.assert_array_equal(env.full_state, expect)
    rhs = lambda q: model.closed_loop_dynamics(q, a, env.hitch, sim.min_speed)  # noqa: E731
    q = s0
    for _ in range(3):
        q = model.rk4_step(rhs, q, sim.dt)
    q[2:4] = model.wrap_angle(q[2:4])
    np.testing.assert_allclose(env.full_state, q, rtol=0, atol=1e-12)
