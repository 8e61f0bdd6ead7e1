"""training/: smoke runs of PPO and SAC in the shield, evaluation, reproducibility, CLI errors, demo.

Budgets are tiny (a few hundred steps, short episodes): these check the pipeline and
its bookkeeping, not learning. The shielded runs need the certificate of the ``paper``
map (cached after its first build, ~15 s).
"""

from __future__ import annotations

import csv
import json
import re

import gymnasium as gym
import numpy as np
import pytest
import yaml

from followset.mapspec import load_map
from training import config as tconfig
from training import demo as tdemo
from training import evaluate as tevaluate
from training import train as ttrain
from training.callbacks import METRIC_COLUMNS, SafetyMetricsCallback
from training.common import EVAL_SEED_BASE

TINY_PPO = ["n_envs=2", "n_steps=64", "batch_size=64", "n_epochs=1", "max_episode_steps=40"]
TINY_SAC = ["learning_starts=64", "batch_size=32", "buffer_size=2000", "max_episode_steps=40",
            "policy_kwargs.net_arch=[32,32]"]


def tiny_config(algo: str, overrides, steps: int, shield: bool = True, seed: int = 0) -> dict:
    cfg = tconfig.apply_overrides(tconfig.load_config(algo), overrides)
    cfg.update(shield=shield, total_timesteps=steps, seed=seed)
    return tconfig.validate(cfg)


def read_rows(path):
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


@pytest.fixture(scope="module")
def ppo_run(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("runs") / "ppo"
    cfg = tiny_config("ppo", TINY_PPO, steps=384)
    info = ttrain.train(cfg, run_dir=run_dir, progress=False)
    return run_dir, cfg, info


@pytest.fixture(scope="module")
def sac_run(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("runs") / "sac"
    cfg = tiny_config("sac", TINY_SAC, steps=200)
    info = ttrain.train(cfg, run_dir=run_dir, progress=False)
    return run_dir, cfg, info


# ------------------------------------------------------------------ training
@pytest.mark.parametrize("fixture", ["ppo_run", "sac_run"])
def test_run_folder_holds_model_config_git_and_metrics(fixture, request):
    run_dir, cfg, info = request.getfixturevalue(fixture)
    for f in ("model.zip", "vecnormalize.npz", "config.yaml", "run_info.yaml", "metrics.csv", "train.log",
              "sb3/progress.csv"):
        assert (run_dir / f).is_file(), f
    assert yaml.safe_load((run_dir / "config.yaml").read_text()) == cfg
    run_info = yaml.safe_load((run_dir / "run_info.yaml").read_text())
    assert run_info["status"] == "finished"
    assert re.fullmatch(r"[0-9a-f]{40}", run_info["git"]["revision"])
    assert isinstance(run_info["git"]["dirty"], bool)
    assert run_info["timesteps"] >= cfg["total_timesteps"]

    rows = read_rows(run_dir / "metrics.csv")
    assert tuple(rows[0].keys()) == METRIC_COLUMNS
    assert len(rows) >= 3                                    # episodes of <= 40 steps in >= 200 steps
    lengths = [int(r["length"]) for r in rows]
    assert all(1 <= n <= cfg["max_episode_steps"] for n in lengths)
    timesteps = [int(r["timestep"]) for r in rows]
    assert timesteps == sorted(timesteps) and timesteps[-1] <= run_info["timesteps"]
    assert all(0 <= int(r["interventions"]) <= int(r["length"]) for r in rows)
    # the totals in run_info are the sums of the rows, and the shield was seen (interventions measured)
    tot = run_info["training"]
    assert tot["episodes"] == len(rows) and tot["steps"] == sum(lengths)
    assert tot["interventions"] == sum(int(r["interventions"]) for r in rows)
    assert tot["shield_seen"] is True
    # shielded: no violation during training, in any cost channel
    assert tot["violation_steps"] == 0
    assert all(float(r["cost"]) == 0 and float(r["cost_collision"]) == 0 for r in rows)


def test_overrides_reach_the_model(ppo_run):
    run_dir, cfg, _ = ppo_run
    from stable_baselines3 import PPO
    model = PPO.load(run_dir / "model.zip", device="cpu")
    assert model.n_steps == 64 and model.batch_size == 64 and model.n_epochs == 1
    assert model.n_envs == 2


def test_rerun_with_same_seed_reproduces_metrics(tmp_path):
    overrides = [*TINY_PPO, "max_episode_steps=25"]
    paths = []
    for name, seed in (("a", 3), ("b", 3), ("c", 4)):
        ttrain.train(tiny_config("ppo", overrides, steps=256, seed=seed), run_dir=tmp_path / name, progress=False)
        paths.append(tmp_path / name / "metrics.csv")
    a, b, c = (p.read_bytes() for p in paths)
    assert len(read_rows(paths[0])) >= 8
    assert a == b
    assert a != c                                            # the seed matters: the check can fail


# ------------------------------------------------------------------ callback bookkeeping
class ScriptedEnv(gym.Env):
    """Episodes of 5 steps, reward 0.5, a violation (cost 1, collision) on step 3, shield interventions on
    steps 2 and 4, success at the end."""

    observation_space = gym.spaces.Box(-1, 1, (1,), np.float32)
    action_space = gym.spaces.Box(-1, 1, (2,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return np.zeros(1, np.float32), {"goal_index": 2}

    def step(self, action):
        self.t += 1
        info = {"cost": 1.0 if self.t == 3 else 0.0,
                "costs": {"collision": 1.0 if self.t == 3 else 0.0, "hitch": 0.0, "workspace": 0.0},
                "shield": {"intervened": self.t in (2, 4), "verified": self.t != 4}, "is_success": self.t == 5}
        return np.zeros(1, np.float32), 0.5, self.t == 5, False, info


def test_callback_counts_cost_violations_and_interventions(tmp_path):
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_util import make_vec_env
    venv = make_vec_env(ScriptedEnv, n_envs=2, seed=0)
    model = PPO("MlpPolicy", venv, n_steps=20, batch_size=20, n_epochs=1, seed=0, device="cpu")
    cb = SafetyMetricsCallback(tmp_path / "m.csv", expect_shield=True)
    model.learn(40, callback=cb)
    rows = read_rows(tmp_path / "m.csv")
    assert len(rows) == 8
    assert [int(r["timestep"]) for r in rows] == [10, 10, 20, 20, 30, 30, 40, 40]
    assert [int(r["env"]) for r in rows] == [0, 1] * 4
    for r in rows:
        assert (int(r["length"]), float(r["return"]), int(r["success"])) == (5, 2.5, 1)
        assert (float(r["cost"]), int(r["violations"]), float(r["cost_collision"])) == (1.0, 1, 1.0)
        assert int(r["interventions"]) == 2 and int(r["goal"]) == 2 and int(r["unverified"]) == 1
    assert cb.totals["violation_steps"] == 8 and cb.totals["violation_episodes"] == 8
    assert cb.totals["interventions"] == 16 and cb.totals["successes"] == 8 and cb.totals["unverified"] == 8


# ------------------------------------------------------------------ evaluation
def test_evaluate_defaults_to_the_training_shield(ppo_run):
    run_dir, cfg, _ = ppo_run
    res = tevaluate.evaluate(run_dir, episodes=3, max_episode_steps=30)
    assert res["shield"] is True
    assert res["seeds"] == [EVAL_SEED_BASE, EVAL_SEED_BASE + 2]
    assert EVAL_SEED_BASE > cfg["seed"] + cfg["n_envs"]     # disjoint from the training seeds
    saved = json.loads((run_dir / "eval_shield.json").read_text())
    eps, s = saved["episodes"], saved["summary"]
    assert [e["seed"] for e in eps] == list(range(EVAL_SEED_BASE, EVAL_SEED_BASE + 3))
    assert s["episodes"] == 3
    assert s["success_rate"] == np.mean([e["success"] for e in eps])
    assert s["length"]["mean"] == pytest.approx(np.mean([e["length"] for e in eps]))
    assert s["intervention_rate"] == pytest.approx(sum(e["interventions"] for e in eps) / sum(e["length"] for e in eps))
    assert 0 <= s["intervention_rate"] <= 1
    assert s["violation_steps"] == 0 and s["cost"]["mean"] == 0      # shielded
    # the default shield (paper's family, the members that prove their tail): every step verified
    assert s["unverified_steps"] == sum(e["unverified"] for e in eps) == 0
    assert all(int(r["unverified"]) == 0 for r in read_rows(run_dir / "metrics.csv"))
    table = (run_dir / "eval_shield.md").read_text()
    assert "| success rate |" in table and "| shield intervention rate (steps) |" in table
    trajs = tevaluate.load_trajectories(run_dir / "eval_shield_trajectories.npz")
    assert [len(t) for t in trajs] == [e["length"] + 1 for e in eps]
    (x0, x1), (y0, y1) = load_map("paper").start.box
    for t in trajs:
        assert x0 <= t[0, 0] <= x1 and y0 <= t[0, 1] <= y1    # starts in the start box
        assert np.all(np.linalg.norm(np.diff(t, axis=0), axis=1) < 1.0)  # <= 3 m/s x 0.1 s per step
    # same seeds, same deterministic policy: the same episodes again
    again = tevaluate.evaluate(run_dir, episodes=3, max_episode_steps=30)
    assert again["episodes"] == res["episodes"]


def test_evaluate_cli_without_shield_and_video(ppo_run):
    run_dir, _, _ = ppo_run
    assert tevaluate.main([str(run_dir), "--episodes", "2", "--no-shield", "--max-episode-steps", "15",
                           "--video", "--video-episodes", "1"]) == 0
    res = json.loads((run_dir / "eval_noshield.json").read_text())
    assert res["shield"] is False and res["trained_with_shield"] is True
    assert res["summary"]["interventions_total"] == 0
    videos = list((run_dir / "videos" / "noshield").glob("*.mp4"))
    assert len(videos) == 1 and videos[0].stat().st_size > 1000


def test_sac_evaluates(sac_run):
    run_dir, _, _ = sac_run
    res = tevaluate.evaluate(run_dir, episodes=2, max_episode_steps=20)
    assert res["algo"] == "sac" and res["summary"]["episodes"] == 2
    assert res["summary"]["violation_steps"] == 0


# ------------------------------------------------------------------ command-line errors
@pytest.mark.parametrize("argv, expected", [
    (["--algo", "dqn"], ["--algo", "'dqn'"]),
    (["--algo", "ppo", "--set", "learnin_rate=1e-4"], ["'learnin_rate'", "did you mean 'learning_rate'"]),
    (["--algo", "ppo", "--set", "n_envs=abc"], ["'n_envs'", "'abc'"]),
    (["--algo", "ppo", "--set", "n_envs"], ["'n_envs'", "key=value"]),
    (["--algo", "sac", "--set", "model.n_epochs=3"], ["'n_epochs'", "SAC"]),
    (["--algo", "ppo", "--steps", "0"], ["'total_timesteps' (--steps)", "0"]),
    (["--algo", "ppo", "--seed", str(EVAL_SEED_BASE)], ["'seed'", str(EVAL_SEED_BASE)]),
    (["--algo", "ppo", "--map", "atlantis"], ["--map", "'atlantis'"]),
])
def test_train_cli_errors_name_the_bad_argument(argv, expected, capsys, tmp_path):
    with pytest.raises(SystemExit) as exc:
        ttrain.main([*argv, "--runs-dir", str(tmp_path)])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    for s in expected:
        assert s in err, (s, err)
    assert not any(tmp_path.iterdir())                      # nothing was trained


def test_evaluate_cli_error_names_the_run_dir(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        tevaluate.main([str(tmp_path / "nope")])
    assert exc.value.code == 2
    assert "run_dir" in capsys.readouterr().err


def test_overrides_types_and_dotted_keys():
    cfg = tconfig.apply_overrides(tconfig.load_config("ppo"), ["learning_rate=1e-4", "n_envs=4", "shield=true",
                                                               "model.policy_kwargs.net_arch=[32,32]",
                                                               "shield_kwargs.intervention_penalty=0.5"])
    assert cfg["model"]["learning_rate"] == 1e-4 and isinstance(cfg["model"]["learning_rate"], float)
    assert cfg["n_envs"] == 4 and cfg["shield"] is True
    assert cfg["model"]["policy_kwargs"] == {"net_arch": [32, 32]}
    assert cfg["shield_kwargs"] == {"intervention_penalty": 0.5}
    assert tconfig.run_name(cfg) == "ppo-paper-shield-s0"
    with pytest.raises(tconfig.ConfigError, match="'shield' must be true or false, got 'maybe'"):
        tconfig.apply_overrides(cfg, ["shield=maybe"])


def test_optional_keys_default_for_old_run_configs_and_are_checked():
    """maps / lagrangian / follow_set_reward: absent in older config.yaml files (filled with defaults), checked
    when given; unknown keys are refused with a suggestion."""
    cfg = tconfig.load_config("ppo")
    old = {k: v for k, v in cfg.items() if k not in tconfig.OPTIONAL_KEYS}
    filled = tconfig.validate(old)
    assert (filled["maps"], filled["lagrangian"], filled["follow_set_reward"]) == ([], {}, 0.0)
    with pytest.raises(tconfig.ConfigError, match="unknown key 'lagrangain'.*did you mean 'lagrangian'"):
        tconfig.validate({**cfg, "lagrangain": {}})
    with pytest.raises(tconfig.ConfigError, match="'map' must be one of 'maps'"):
        tconfig.validate({**cfg, "maps": ["islands:0", "islands:1"]})
    with pytest.raises(tconfig.ConfigError, match=r"'maps'\[1\]"):
        tconfig.validate({**cfg, "map": "islands:0", "maps": ["islands:0", 3]})
    with pytest.raises(tconfig.ConfigError, match="'follow_set_reward' must be >= 0"):
        tconfig.apply_overrides(cfg, ["follow_set_reward=-0.1"])
    with pytest.raises(tconfig.ConfigError, match="shield adds the follow_set term"):
        tconfig.apply_overrides(cfg, ["follow_set_reward=0.1", "shield=true"])
    multi = tconfig.validate({**cfg, "map": "islands:0", "maps": ["islands:0", "islands:1", "islands:2"]})
    assert tconfig.run_name(multi) == "ppo-islands_0+2-noshield-s0"


def test_multimap_env_picks_the_map_from_the_seed():
    from training.common import make_env
    from training.multimap import MultiMapEnv
    env = make_env("islands:0", maps=["islands:0", "islands:1", "islands:2"], max_episode_steps=5)
    assert isinstance(env, MultiMapEnv)
    names = []
    for seed in (3, 4, 5):
        _, info = env.reset(seed=seed)
        names.append(info["map_name"])
        assert env.unwrapped.map_spec.name == info["map_name"]
    assert names == ["islands:0", "islands:1", "islands:2"]          # seed mod K
    env.reset(seed=7)
    seq = [env.reset()[1]["map_name"] for _ in range(12)]            # auto-resets: drawn, from the seed only
    env.reset(seed=7)
    assert [env.reset()[1]["map_name"] for _ in range(12)] == seq and len(set(seq)) > 1
    _, _, _, _, info = env.step(np.zeros(2, np.float32))
    assert info["map_name"] == env.map_names[env.current]
    env.close()
    with pytest.raises(ValueError, match="share their spaces"):
        MultiMapEnv([make_env("paper"), make_env("paper", env_kwargs={"lidar": {"tank_rays": 4}})], ["a", "b"])


# ------------------------------------------------------------------ demo
def test_demo_quick_writes_the_report(tmp_path):
    out = tmp_path / "demo"
    assert tdemo.main(["--quick", "--out", str(out), "--no-progress", "--jobs", "2"]) == 0
    report = (out / "report.md").read_text()
    for s in ("| **violations during training** (steps with cost > 0) |", "| **evaluation success rate** |",
              "PPO + shield", "PPO (no shield)", "![learning curves](learning_curves.png)",
              "![follow set](followset.png)", "INSIDE boxes"):
        assert s in report, s
    import matplotlib.image as mpimg
    for png in ("learning_curves.png", "followset.png"):
        img = mpimg.imread(out / png)
        assert img.ndim == 3 and img.shape[0] > 400 and img.std() > 0.05     # a drawn figure, not blank
    summary = json.loads((out / "summary.json").read_text())
    assert summary["shield"]["training"]["violation_steps"] == 0
    assert summary["shield"]["evaluation"]["violation_steps"] == 0
    assert summary["targets"][0]["met"] is True and summary["targets"][1]["met"] is True
    for tag, name in (("shield", "ppo-paper-shield-s0"), ("noshield", "ppo-paper-noshield-s0")):
        assert (out / name / f"eval_{tag}.json").is_file()
        assert json.loads((out / name / f"eval_{tag}.json").read_text())["summary"]["episodes"] == 4


def test_train_cli_writes_the_named_run_folder(tmp_path):
    argv = ["--algo", "ppo", "--shield", "--steps", "128", "--seed", "1", "--runs-dir", str(tmp_path),
            "--no-progress", "--set", *TINY_PPO]
    assert ttrain.main(argv) == 0
    run_dir = tmp_path / "ppo-paper-shield-s1"
    cfg = yaml.safe_load((run_dir / "config.yaml").read_text())
    assert (cfg["shield"], cfg["total_timesteps"], cfg["seed"], cfg["n_envs"]) == (True, 128, 1, 2)
    info = yaml.safe_load((run_dir / "run_info.yaml").read_text())
    assert info["command"][3:] == argv
