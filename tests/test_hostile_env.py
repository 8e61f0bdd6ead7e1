"""TankTrailer-v0 under hostile input (issue #10): reset states, constructor arguments, copies.

Before: ``reset(options={"state": [0, 0, 0, 0, 1e300]})`` then ``step`` returned
a NaN observation and reward with cost 0; ``render_width=-5`` and
``terminate_on_violation="no"`` were accepted; ``copy.deepcopy`` / ``pickle``
of a reset env failed on a pymunk cffi object.
"""

import copy
import logging
import math
import pickle
import warnings

import gymnasium as gym
import numpy as np
import pytest

import trailer_env  # noqa: F401  (registers TankTrailer-v0)
from followset.mapspec import load_map
from trailer_env import TankTrailerEnv
from trailer_env.vector import TankTrailerVectorEnv


@pytest.fixture(scope="module")
def env():
    return TankTrailerEnv()


# ---------------------------------------------------------------- reset states
@pytest.mark.parametrize("state, words", [
    ([0.0, 0.0, 0.0, 0.0, 1e300], ["options['state'][4]", "1e+300", "tank speed"]),
    ([0.0, 0.0, 0.0, 0.0, math.inf], ["options['state'][4]", "inf", "finite"]),
    ([0.0, 0.0, math.nan, 0.0, 1.0], ["options['state'][2]", "nan", "finite"]),
    ([-math.inf, 0.0, 0.0, 0.0, 1.0], ["options['state'][0]", "-inf"]),
    ([1e300, 0.0, 0.0, 0.0, 1.0], ["options['state'][0]", "1e+300", "workspace"]),
    ([0.0, -1e20, 0.0, 0.0, 1.0], ["options['state'][1]", "-1e+20", "workspace"]),
    ([0.0, 0.0, 0.0, 0.0, -1.0], ["options['state'][4]", "-1.0", "tank speed"]),
    ([0.0, 0.0, 0.0, 0.0, 1.0, 1e9], ["options['state'][5]", "1000000000.0", "v1"]),
    ([0.0, 0.0, 0.0, math.pi, 1.0], ["options['state'][2:4]", "hitch angle", "180.0"]),
    ([0.0, 0.0, 2.0, 0.0, 1.0], ["options['state'][2:4]", "hitch angle", "114.6"]),
    (np.zeros((1, 5)), ["options['state']", "shape (1, 5)"]),
    ([0.0, 0.0, 0.0], ["options['state']", "shape (3,)"]),
    ([0.0] * 7, ["options['state']", "shape (7,)"]),
    ("abcde", ["options['state']", "numbers", "'abcde'"]),
    ([0.0, 0.0, 0.0, "x", 1.0], ["options['state']", "numbers"]),
    ([True, False, False, False, True], ["options['state']", "numbers"]),
    ([[0.0, 0.0], 0.0, 0.0, 0.0], ["options['state']"]),
    (None, ["options['state']", "None"]),
])
def test_absurd_reset_states_refused(env, state, words):
    env.reset(seed=0)
    before = env.full_state
    with pytest.raises(ValueError) as exc:
        env.reset(seed=0, options={"state": state})
    msg = str(exc.value)
    for w in words:
        assert w in msg, f"{w!r} not in {msg!r}"
    np.testing.assert_array_equal(env.full_state, before)     # a refused reset changes nothing


def test_the_reported_nan_case_never_steps(env):
    with pytest.raises(ValueError, match=r"options\['state'\]\[4\] = 1e\+300"):
        env.reset(seed=0, options={"state": [0, 0, 0, 0, 1e300]})


def test_valid_reset_states_still_accepted(env):
    # the states the existing tests and the shield tests start from
    for s in ([6.0, 0.0, 0.0, 0.0, 2.0], [-10.0, 0.0, math.radians(80), 0.0, 1.0], [29.6, 0.0, 0.0, 0.0, 2.0],
              [-10.0, 0.0, 0.0, 0.0, 0.0], [8.0, 0.0, 0.0, 1.2, 3.0, 0.0], np.array([1, 2, 0, 0, 1])):
        obs, _ = env.reset(seed=0, options={"state": s})
        assert np.all(np.isfinite(obs)) and env.observation_space.contains(obs)
        np.testing.assert_array_equal(env.state, np.asarray(s, dtype=float)[:5])


def test_reset_headings_are_wrapped(env):
    env.reset(seed=0, options={"state": [0.0, 0.0, 2 * math.pi + 0.5, 2 * math.pi + 0.25, 1.0]})
    np.testing.assert_allclose(env.state[2:4], [0.5, 0.25], atol=1e-12)


def test_bad_options_type(env):
    with pytest.raises(ValueError, match="options"):
        env.reset(seed=0, options=[("state", [0, 0, 0, 0, 1])])
    with pytest.raises(ValueError, match=r"unknown option\(s\) \['x', 1\]"):
        env.reset(seed=0, options={1: 0, "x": 0})


def test_non_finite_step_is_a_terminating_violation(caplog):
    """Second line of defence: a step that produces a non-finite state never returns NaN with cost 0."""
    env = TankTrailerEnv(terminate_on_violation=False)
    env.reset(seed=0)
    env._s[4] = 1e300          # past reset's checks: stands for a model that left its domain mid-episode
    with caplog.at_level(logging.ERROR, logger="trailer_env.env"):
        obs, r, te, tr, info = env.step(np.zeros(2))
    assert np.all(np.isfinite(obs)) and env.observation_space.contains(obs)
    assert math.isfinite(r) and r <= -env.reward_config.collision
    assert te and not tr
    assert info["cost"] == 1.0 and info["non_finite"] and set(info["costs"].values()) == {1.0}
    assert "non-finite state" in caplog.text
    with pytest.raises(gym.error.ResetNeeded, match="non-finite"):
        env.step(np.zeros(2))
    obs, _ = env.reset(seed=0)     # a reset recovers
    assert np.all(np.isfinite(env.step(np.zeros(2))[0]))


# ---------------------------------------------------------------- constructor arguments
@pytest.mark.parametrize("kwargs, words", [
    ({"render_width": -5}, ["render_width", "-5"]),
    ({"render_width": 0}, ["render_width", "0"]),
    ({"render_width": 10**9}, ["render_width", "1000000000"]),
    ({"render_width": 600.5}, ["render_width", "600.5"]),
    ({"render_width": True}, ["render_width", "True"]),
    ({"terminate_on_violation": "no"}, ["terminate_on_violation", "'no'"]),
    ({"terminate_on_violation": 0}, ["terminate_on_violation", "0"]),
    ({"terminate_on_violation": None}, ["terminate_on_violation", "None"]),
    ({"trace_length": -1}, ["trace_length", "-1"]),
    ({"trace_length": "long"}, ["trace_length", "'long'"]),
    ({"rewards": {"progress_gamma": "1"}}, ["progress_gamma", "'1'"]),
    ({"lidar": {"tank_rays": 10**9}}, ["tank_rays", "1000000000"]),
    ({"sim": {3: 1, "dt": 0.1}}, ["sim", "unknown key", "3", "dt"]),   # mixed key types: sorted() failed
])
def test_bad_arguments_name_the_parameter(kwargs, words):
    with pytest.raises(ValueError) as exc:
        TankTrailerEnv(**kwargs)
    for w in words:
        assert w in str(exc.value), f"{w!r} not in {exc.value}"


def test_vector_env_checks_the_same_arguments():
    with pytest.raises(ValueError, match="render_width"):
        TankTrailerVectorEnv(2, render_width=-5)
    with pytest.raises(ValueError, match="terminate_on_violation"):
        TankTrailerVectorEnv(2, terminate_on_violation="no")


def test_frame_height_is_bounded():
    d = load_map("paper").to_dict()
    d["workspace"] = [[-1.0, 1.0], [-1000.0, 1000.0]]
    d["start"]["box"] = [[-0.5, 0.5], [-0.5, 0.5]]
    d["goals"] = [{"center": [0.0, 500.0], "radius": 1.0}]
    d["obstacles"] = []
    with pytest.raises(ValueError, match=r"render_width.*px high"):
        TankTrailerEnv(map=d, render_mode="rgb_array")
    TankTrailerEnv(map=d)       # without rendering the aspect ratio does not matter


# ---------------------------------------------------------------- copies
def _trajectory(e, actions):
    out = []
    for a in actions:
        obs, r, te, tr, info = e.step(a)
        out.append(np.concatenate([obs, [r, te, tr, info["cost"]], e.unwrapped.state]))
    return np.array(out)


@pytest.mark.parametrize("mode, map_name, n_before", [("flat", "harbor", 0), ("flat", "paper", 25),
                                                      ("velocity", "harbor", 25)])
def test_deepcopy_and_pickle_give_identical_trajectories(mode, map_name, n_before):
    env = gym.make("TankTrailer-v0", map=map_name, action_mode=mode, render_mode="rgb_array")
    env.reset(seed=4)
    rng = np.random.default_rng(1)
    _trajectory(env, rng.uniform(-1, 1, (n_before, 2)))
    env.render()                       # a renderer exists: it is dropped from the copy, rebuilt on demand
    copies = [copy.deepcopy(env), pickle.loads(pickle.dumps(env))]
    actions = rng.uniform(-1, 1, (40, 2)).astype(np.float32)
    ref = _trajectory(env, actions)
    for c in copies:
        np.testing.assert_array_equal(_trajectory(c, actions), ref)
        assert c.render().shape == env.render().shape
    # the copies are independent: the original's world is not shared
    assert copies[0].unwrapped._world is not env.unwrapped._world


def test_copy_before_reset_and_vector_env():
    env = TankTrailerEnv()
    c = copy.deepcopy(env)
    obs_c, _ = c.reset(seed=2)
    obs, _ = env.reset(seed=2)
    np.testing.assert_array_equal(obs, obs_c)
    venv = TankTrailerVectorEnv(3)
    venv.reset(seed=0)
    v2 = pickle.loads(pickle.dumps(venv))
    a = np.full((3, 2), 0.3)
    np.testing.assert_array_equal(venv.step(a)[0], v2.step(a)[0])


def test_check_env_still_passes():
    from gymnasium.utils.env_checker import check_env
    env = gym.make("TankTrailer-v0").unwrapped
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(env)
