"""PPO-Lagrangian (training.lagrangian): the dual ascent, the reward shaping and its order with VecNormalize.

Fast: a scripted env for the bookkeeping, one real TankTrailer step for r - lambda*c, and one tiny training
run (256 steps, unshielded: no certificate) for the run folder, the callback and the logs.
"""

from __future__ import annotations

import csv

import gymnasium as gym
import numpy as np
import pytest
import yaml
from stable_baselines3 import PPO
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

from training import config as tconfig
from training import train as ttrain
from training.common import make_env, tensorboard_available
from training.lagrangian import (LagrangianCallback, LagrangianConfig, LagrangianVecEnv, dual_update,
                                 find_lagrangian)


class CostlyEnv(gym.Env):
    """Episodes of 5 steps, reward 0.5 per step, cost 1 on step 3 (episodic cost 1)."""

    observation_space = gym.spaces.Box(-1, 1, (1,), np.float32)
    action_space = gym.spaces.Box(-1, 1, (2,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return np.zeros(1, np.float32), {}

    def step(self, action):
        self.t += 1
        return np.zeros(1, np.float32), 0.5, self.t >= 5, False, {"cost": 1.0 if self.t == 3 else 0.0}


# ------------------------------------------------------------------ dual ascent
def test_dual_update_grows_shrinks_projects_and_caps():
    assert dual_update(1.0, mean_cost=0.5, cost_limit=0.0, lr=2.0, lambda_max=100.0) == pytest.approx(2.0)
    assert dual_update(1.0, mean_cost=0.0, cost_limit=0.25, lr=2.0, lambda_max=100.0) == pytest.approx(0.5)
    assert dual_update(0.3, mean_cost=0.0, cost_limit=0.25, lr=2.0, lambda_max=100.0) == 0.0     # projected at 0
    assert dual_update(0.0, mean_cost=0.0, cost_limit=0.5, lr=1.0, lambda_max=100.0) == 0.0
    assert dual_update(99.0, mean_cost=1.0, cost_limit=0.0, lr=5.0, lambda_max=100.0) == 100.0    # capped
    lam = 0.0
    for mean in (1.0, 1.0) + (0.0,) * 10:           # grows (+0.8 twice) while above the limit, then -0.2 down to 0
        lam = dual_update(lam, mean, cost_limit=0.2, lr=1.0, lambda_max=10.0)
    assert lam == 0.0
    with pytest.raises(ValueError, match="mean_cost"):
        dual_update(0.0, float("nan"), 0.0, 1.0, 1.0)


@pytest.mark.parametrize("bad, match", [({"lambda_lr": 0.0}, "lambda_lr"), ({"lambda_lr": "fast"}, "lambda_lr"),
                                        ({"cost_limit": -1}, "cost_limit"), ({"lambda_max": float("inf")}, "lambda_max"),
                                        ({"lambda_init": 5.0, "lambda_max": 1.0}, "lambda_init"),
                                        ({"enabled": "yes"}, "enabled"), ({"lamda_lr": 1.0}, "lamda_lr")])
def test_config_errors_name_the_parameter(bad, match):
    with pytest.raises(ValueError, match=match):
        LagrangianConfig.from_dict(bad)


def test_run_config_checks_lagrangian_keys_and_algorithm():
    cfg = tconfig.load_config("ppo")
    with pytest.raises(tconfig.ConfigError, match="lambda_lr"):
        tconfig.apply_overrides(cfg, ["lagrangian.lambda_lr=-1"])
    on = tconfig.apply_overrides(cfg, ["lagrangian.enabled=true"])
    assert on["lagrangian"] == {**LagrangianConfig().to_dict(), "enabled": True}
    sac = tconfig.load_config("sac")
    with pytest.raises(tconfig.ConfigError, match="algo 'ppo'"):
        tconfig.apply_overrides(sac, ["lagrangian.enabled=true"])


# ------------------------------------------------------------------ shaping
def test_shaped_reward_on_a_real_env_step():
    """r - lambda*c on a TankTrailer step that violates (tank across the workspace wall), raw values kept."""
    lam = 2.5
    venv = LagrangianVecEnv(DummyVecEnv([lambda: make_env("paper")]), lam=lam)
    venv.env_method("reset", seed=0, options={"state": [29.9, 0.0, 0.0, 0.0, 1.0]})
    raw = gym.make("TankTrailer-v0", map="paper")
    raw.reset(seed=0, options={"state": [29.9, 0.0, 0.0, 0.0, 1.0]})
    _, r_raw, *_ , info_raw = raw.step(np.zeros(2, np.float32))
    assert info_raw["cost"] == 1.0
    venv.step_async(np.zeros((1, 2), np.float32))
    _, rew, done, infos = venv.step_wait()
    assert infos[0]["cost"] == 1.0 and infos[0]["raw_reward"] == pytest.approx(r_raw)
    assert rew[0] == pytest.approx(r_raw - lam * 1.0, rel=1e-6)
    assert infos[0]["lagrangian_lambda"] == lam
    assert done[0] and venv.pop_episode_costs() == [1.0]
    # a cost-free step: the reward is untouched
    venv.reset()
    venv.step_async(np.zeros((1, 2), np.float32))
    _, rew, _, infos = venv.step_wait()
    assert infos[0]["cost"] == 0.0 and rew[0] == pytest.approx(infos[0]["raw_reward"], rel=1e-6)
    venv.close()
    raw.close()
    with pytest.raises(ValueError, match="'lam'"):
        venv.set_lambda(-1.0)


def test_shaping_is_applied_before_vecnormalize_normalizes():
    """VecNormalize(LagrangianVecEnv(...)): the reward statistics see r - lambda*c, not r."""
    lam = 3.0
    norm = VecNormalize(LagrangianVecEnv(DummyVecEnv([CostlyEnv]), lam=lam), norm_obs=False, norm_reward=True)
    norm.reset()
    originals = []
    for _ in range(5):
        _, _, _, infos = norm.step(np.zeros((1, 2), np.float32))
        originals.append(float(norm.get_original_reward()[0]))
    assert originals == pytest.approx([0.5, 0.5, 0.5 - lam, 0.5, 0.5])
    # the training env of a config with lagrangian.enabled has exactly this order
    cfg = tconfig.apply_overrides(tconfig.load_config("ppo"), ["lagrangian.enabled=true", "n_envs=1"])
    venv = ttrain.make_training_env(cfg)
    try:
        assert isinstance(venv, VecNormalize) and isinstance(venv.venv, LagrangianVecEnv)
        assert find_lagrangian(venv) is venv.venv
    finally:
        venv.close()


def test_callback_updates_lambda_after_each_rollout(tmp_path):
    cfg = LagrangianConfig(enabled=True, cost_limit=0.25, lambda_lr=0.5, lambda_max=1.2)
    venv = VecNormalize(LagrangianVecEnv(DummyVecEnv([lambda: Monitor(CostlyEnv())]), lam=0.0))
    model = PPO("MlpPolicy", venv, n_steps=20, batch_size=20, n_epochs=1, seed=0, device="cpu")
    cb = LagrangianCallback(cfg, tmp_path / "lagrangian.csv")
    model.learn(total_timesteps=100, callback=cb)
    lams = [h["lambda"] for h in cb.history]
    assert [h["episodes"] for h in cb.history] == [4] * 5 and all(h["mean_cost"] == 1.0 for h in cb.history)
    assert lams == pytest.approx([0.375, 0.75, 1.125, 1.2, 1.2])     # += 0.5 * (1 - 0.25), capped at 1.2
    rows = list(csv.DictReader(open(tmp_path / "lagrangian.csv")))
    assert [float(r["lambda"]) for r in rows] == pytest.approx(lams)
    assert venv.venv.lam == pytest.approx(1.2)


def test_training_run_saves_and_logs_lambda(tmp_path):
    cfg = tconfig.apply_overrides(tconfig.load_config("ppo"),
                                  ["n_envs=2", "n_steps=64", "batch_size=64", "n_epochs=1", "max_episode_steps=40",
                                   "lagrangian.enabled=true", "lagrangian.lambda_lr=2.0"])
    cfg.update(total_timesteps=256)
    info = ttrain.train(cfg, run_dir=tmp_path / "run", progress=False)
    run = tmp_path / "run"
    rows = list(csv.DictReader(open(run / "lagrangian.csv")))
    assert len(rows) == 2 and info["lagrangian"]["updates"] == 2
    assert float(rows[-1]["lambda"]) == pytest.approx(info["lagrangian"]["lambda_final"])
    assert yaml.safe_load((run / "run_info.yaml").read_text())["lagrangian"]["lambda_final"] == \
        pytest.approx(info["lagrangian"]["lambda_final"])
    header = open(run / "sb3" / "progress.csv").readline().strip().split(",")
    assert "lagrangian/lambda" in header
    events = list((run / "sb3").glob("events.out.tfevents.*"))
    assert info["tensorboard"] is tensorboard_available()
    assert bool(events) is tensorboard_available()          # TensorBoard logs exactly when it is installed
