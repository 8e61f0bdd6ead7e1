"""Vector envs: sync via make_vec, the native batched env, and their equivalence."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.vector import AutoresetMode

import trailer_env  # noqa: F401
from trailer_env.vector import TankTrailerVectorEnv


def test_make_vec_sync_and_native():
    sync = gym.make_vec("TankTrailer-v0", num_envs=3, vectorization_mode="sync")
    native = gym.make_vec("TankTrailer-v0", num_envs=3)
    assert isinstance(native, TankTrailerVectorEnv)
    assert native.metadata["autoreset_mode"] is AutoresetMode.NEXT_STEP
    assert native.max_episode_steps == trailer_env.MAX_EPISODE_STEPS
    for env in (sync, native):
        obs, info = env.reset(seed=0)
        assert obs.shape == (3, 23) and env.observation_space.contains(obs)
        obs, r, te, tr, info = env.step(env.action_space.sample())
        assert r.shape == te.shape == tr.shape == (3,)
        assert info["cost"].shape == (3,) and info["rewards"]["progress"].shape == (3,)


@pytest.mark.parametrize("mode, map_name", [("velocity", "paper"), ("flat", "harbor")])
def test_native_reproduces_sync(mode, map_name):
    """Same seeds and actions: identical episodes, including autoresets (NEXT_STEP)."""
    N, kw = 4, {"map": map_name, "action_mode": mode, "max_episode_steps": 40}
    sync = gym.make_vec("TankTrailer-v0", num_envs=N, vectorization_mode="sync", **kw)
    native = gym.make_vec("TankTrailer-v0", num_envs=N, vectorization_mode="vector_entry_point", **kw)
    o1, _ = sync.reset(seed=11)
    o2, _ = native.reset(seed=11)
    np.testing.assert_allclose(o1, o2, atol=1e-5)
    rng = np.random.default_rng(0)
    ends = 0
    for _ in range(130):
        a = rng.uniform(-1, 1, (N, 2)).astype(np.float32)
        r1, r2 = sync.step(a), native.step(a)
        np.testing.assert_allclose(r1[0], r2[0], atol=1e-4)
        np.testing.assert_allclose(r1[1], r2[1], atol=1e-6)
        np.testing.assert_array_equal(r1[2], r2[2])
        np.testing.assert_array_equal(r1[3], r2[3])
        if "cost" in r1[4]:                   # absent when every sub-env just autoreset
            m = r1[4]["_cost"]
            np.testing.assert_array_equal(m, r2[4]["_cost"])
            np.testing.assert_allclose(r1[4]["cost"][m], r2[4]["cost"][m])
        ends += int(r1[2].sum() + r1[3].sum())
    assert ends >= N     # autoreset exercised


def test_native_bad_actions():
    env = TankTrailerVectorEnv(num_envs=2)
    env.reset(seed=0)
    s = env.state
    for bad in (np.zeros((3, 2)), np.array([[0.0, np.nan], [0.0, 0.0]])):
        with pytest.raises(ValueError, match="action"):
            env.step(bad)
    np.testing.assert_array_equal(env.state, s)
    with pytest.raises(ValueError, match="num_envs"):
        TankTrailerVectorEnv(num_envs=0)


def test_native_reset_mask_and_render():
    env = TankTrailerVectorEnv(num_envs=3, render_mode="rgb_array")
    env.reset(seed=0)
    for _ in range(5):
        env.step(np.zeros((3, 2)))
    before = env.state
    env.reset(options={"reset_mask": np.array([True, False, False])})
    after = env.state
    assert not np.array_equal(before[0], after[0]) and np.array_equal(before[1:], after[1:])
    frames = env.render()
    assert len(frames) == 3 and frames[0].dtype == np.uint8 and frames[0].shape[2] == 3
