"""training.benchmark: config validation, grid expansion, statistics, a tiny end-to-end run and a crashed cell.

The end-to-end runs are tiny (256 steps per cell, 2 evaluation episodes) on ``paper``, whose certificate
is in the cache already (the shield tests use it): no certification from scratch.
"""

from __future__ import annotations

import csv
import json
import math

import pytest
import yaml

from training import benchmark as tb
from training.config import ConfigError

TINY = {"n_envs": 2, "n_steps": 64, "batch_size": 64, "n_epochs": 1, "max_episode_steps": 40}


def write(tmp_path, d, name="bench.yaml"):
    p = tmp_path / name
    p.write_text(yaml.safe_dump(d, sort_keys=False))
    return p


def base(**kw):
    d = {"name": "t", "seeds": [0, 1], "algorithms": ["ppo", "ppo_lagrangian"], "total_timesteps": 256,
         "eval_episodes": 2, "tasks": {"paper": {"map": "paper"}}, "overrides": dict(TINY)}
    d.update(kw)
    return d


# ------------------------------------------------------------------ config and grid
def test_grid_expansion_sets_what_each_algorithm_is(tmp_path):
    d = base(algorithms=["ppo", "ppo_lagrangian", "ppo_followset_reward", "ppo_shield", "sac_shield",
                         "ppo_shield_unproved"],
             tasks={"paper": {"map": "paper"},
                    "islands": {"train_maps": ["islands:0", "islands:1"], "eval_maps": ["islands:3"],
                                "overrides": {"total_timesteps": 512}}},
             lagrangian={"cost_limit": 0.1, "lambda_lr": 0.5}, follow_set_penalty=0.2,
             overrides={"max_episode_steps": 40},
             algorithm_overrides={"ppo": {"n_steps": 32, "total_timesteps": 128},
                                  "sac_shield": {"learning_starts": 10}})
    bench = tb.load_benchmark_config(write(tmp_path, d))
    cells = tb.expand_grid(bench)
    assert len(cells) == 2 * 6 * 2
    assert [c.name for c in cells[:4]] == ["paper-ppo-s0", "paper-ppo-s1", "paper-ppo_lagrangian-s0",
                                           "paper-ppo_lagrangian-s1"]
    by = {c.name: c for c in cells}
    ppo, lag = by["paper-ppo-s1"].cfg, by["paper-ppo_lagrangian-s0"].cfg
    assert ppo["seed"] == 1 and not ppo["shield"] and ppo["lagrangian"] == {} and ppo["follow_set_reward"] == 0
    assert ppo["model"]["n_steps"] == 32 and ppo["total_timesteps"] == 128          # algorithm overrides win
    assert lag["lagrangian"] == {"enabled": True, "cost_limit": 0.1, "lambda_lr": 0.5, "lambda_init": 0.0,
                                 "lambda_max": 100.0}
    assert lag["total_timesteps"] == 256 and lag["max_episode_steps"] == 40
    assert by["paper-ppo_followset_reward-s0"].cfg["follow_set_reward"] == 0.2
    assert by["paper-ppo_shield-s0"].cfg["shield"] and by["paper-sac_shield-s0"].cfg["algo"] == "sac"
    assert by["paper-sac_shield-s0"].cfg["model"]["learning_starts"] == 10
    # the default shield proves its tails; the unproved variant is the explicit opt-in, on the same shield otherwise
    assert "proved_only" not in (by["paper-ppo_shield-s0"].cfg.get("shield_kwargs") or {})
    unproved = by["paper-ppo_shield_unproved-s1"].cfg
    assert unproved["shield"] and unproved["shield_kwargs"]["proved_only"] is False and unproved["seed"] == 1
    isl = by["islands-ppo_shield-s0"]
    assert isl.cfg["maps"] == ["islands:0", "islands:1"] and isl.cfg["map"] == "islands:0"
    assert isl.cfg["total_timesteps"] == 512                                         # task override
    assert isl.eval_maps == ["islands:3"] and isl.eval_name == tb.HELDOUT
    assert by["paper-ppo-s0"].eval_maps is None and by["paper-ppo-s0"].eval_name is None


@pytest.mark.parametrize("change, match", [
    ({"seeds": [0, "one"]}, r"'seeds'\[1\]"),
    ({"seeds": [0, 0]}, "repeat"),
    ({"algorithms": ["ppo", "trpo"]}, r"'algorithms'\[1\].*'trpo'"),
    ({"total_timesteps": 0}, "'total_timesteps'"),
    ({"eval_episode": 3}, "unknown key 'eval_episode'.*did you mean 'eval_episodes'"),
    ({"tasks": {"paper": {"map": "paper", "train_maps": ["paper"]}}}, "either 'map' or 'train_maps'"),
    ({"tasks": {"p": {"map": "islands:x"}}}, "tasks.p: map 'islands:x'"),
    ({"tasks": {"i": {"train_maps": ["islands:0"], "eval_maps": ["islands:0"]}}}, "also training maps"),
    ({"tasks": {"bad-name": {"map": "paper"}}}, "task name 'bad-name'"),
    ({"tasks": {"p": {"map": "paper", "seeds": [1]}}}, "tasks.p: unknown key 'seeds'"),
    ({"lagrangian": {"lambda_lr": -1}}, "lambda_lr"),
    ({"lagrangian": {"enabled": False}}, "'lagrangian'"),
    ({"follow_set_penalty": 0}, "'follow_set_penalty'"),
    ({"overrides": {"shield": True}}, "'shield' cannot be overridden"),
    ({"algorithm_overrides": {"ppo": {"n_stepz": 3}}}, "cell paper-ppo-s0.*n_stepz"),
    ({"algorithm_overrides": {"dqn": {}}}, "unknown algorithm 'dqn'"),
    ({"overrides": {"n_envs": 0}}, "'n_envs' must be >= 1"),
])
def test_bad_config_names_the_parameter(tmp_path, change, match):
    with pytest.raises(ConfigError, match=match):
        tb.load_benchmark_config(write(tmp_path, base(**change)))


def test_missing_file_and_missing_keys(tmp_path):
    with pytest.raises(ConfigError, match="no such file"):
        tb.load_benchmark_config(tmp_path / "nope.yaml")
    d = base()
    del d["seeds"]
    with pytest.raises(ConfigError, match=r"missing key\(s\) \['seeds'\]"):
        tb.load_benchmark_config(write(tmp_path, d))
    (tmp_path / "code.yaml").write_text("!!python/object/apply:os.system ['true']\n")
    with pytest.raises(ConfigError, match="invalid YAML"):        # safe_load: no object is built from a tag
        tb.load_benchmark_config(tmp_path / "code.yaml")


def test_shipped_configs_validate():
    for name in ("benchmark_small.yaml", "benchmark_large.yaml", "benchmark_harbor.yaml"):
        bench = tb.load_benchmark_config(tb.CONFIG_DIR / name)
        cells = tb.expand_grid(bench)
        assert len(cells) == len(bench["tasks"]) * len(bench["algorithms"]) * len(bench["seeds"])
    small = tb.load_benchmark_config(tb.CONFIG_DIR / "benchmark_small.yaml")
    assert "sac_shield" not in small["algorithms"] and small["jobs"] == 2


def test_t_interval():
    s = tb.t_interval([1.0, 2.0, 3.0])
    assert s["mean"] == 2.0 and s["n"] == 3
    assert s["half"] == pytest.approx(4.303 * 1.0 / math.sqrt(3))
    assert math.isnan(tb.t_interval([5.0])["half"]) and tb.t_interval([5.0])["mean"] == 5.0
    assert tb.t_interval([])["n"] == 0
    assert tb.t_interval([2.0, float("nan"), 2.0])["half"] == 0.0


# ------------------------------------------------------------------ end to end
def _rows(path):
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def test_tiny_benchmark_end_to_end_jobs_1_and_2(tmp_path):
    cfg = write(tmp_path, base(seeds=[0], algorithms=["ppo", "ppo_shield"]))
    numbers = {}
    for jobs in (1, 2):
        out = tmp_path / f"out{jobs}"
        report = tb.benchmark(cfg, out, jobs=jobs, progress=False)
        text = report.read_text()
        assert "### `paper`" in text and "| PPO + shield | 1/1 |" in text and "| PPO | 1/1 |" in text
        assert "## Reading" in text and "Failed cells" in text and "None." in text
        for f in ("eval.png", "training_violations.png", "cost_rate.png", "results.json", "results.csv",
                  "COMMANDS.md"):
            assert (out / f).is_file(), f
        assert "python -m training.benchmark" in (out / "COMMANDS.md").read_text()
        rows = _rows(out / "results.csv")
        assert [(r["task"], r["algorithm"], r["ok"]) for r in rows] == [("paper", "ppo", "1"), ("paper", "ppo_shield", "1")]
        assert float(rows[1]["train_violation_steps"]) == 0.0                        # shielded
        # the default shield (paper's proved members): every shielded step verified; no shield, no count
        assert float(rows[1]["train_unverified_steps"]) == float(rows[1]["eval_unverified_steps"]) == 0.0
        assert "unverified shielded steps (train / eval)" in text and "| 0 / 0 |" in text
        assert "episode length of successes [steps]" in text
        for r in rows:      # mean length of the successful evaluation episodes; NaN when none succeeded
            n = float(r["eval_success_length"])
            assert (1 <= n <= 600) if float(r["eval_success"]) > 0 else math.isnan(n)
        doc = json.loads((out / "results.json").read_text())
        assert doc["aggregate"]["paper"]["ppo"]["seeds_ok"] == 1
        for r in rows:
            run = out / "runs" / f"{r['task']}-{r['algorithm']}-s0"
            assert (run / "model.zip").is_file() and (run / "metrics.csv").is_file()
        numbers[jobs] = [{k: v for k, v in r.items() if k not in ("train_s", "wall_s")} for r in rows]
    assert numbers[1] == numbers[2]                  # a cell's result does not depend on where it ran


def test_crashed_cell_is_reported_and_the_others_finish(tmp_path):
    # the env rejects this keyword in the worker, after validation: the ppo_lagrangian cell crashes
    d = base(seeds=[0], algorithms=["ppo", "ppo_lagrangian"],
             algorithm_overrides={"ppo_lagrangian": {"env_kwargs": {"no_such_argument": 1}}})
    out = tmp_path / "out"
    report = tb.benchmark(write(tmp_path, d), out, jobs=1, progress=False)
    rows = _rows(out / "results.csv")
    assert [(r["algorithm"], r["ok"]) for r in rows] == [("ppo", "1"), ("ppo_lagrangian", "0")]
    text = report.read_text()
    assert "| PPO | 1/1 |" in text and "| PPO-Lagrangian | 0/1 |" in text
    failed = text.split("## Failed cells")[1]
    assert "### paper-ppo_lagrangian-s0" in failed and "no_such_argument" in failed
    assert "tail of" in failed and "train.log" in failed                   # the cell's log tail
    doc = json.loads((out / "results.json").read_text())
    bad = [c for c in doc["cells"] if not c["ok"]]
    assert len(bad) == 1 and "no_such_argument" in bad[0]["error_tail"]


# ------------------------------------------------------------------ rl-zoo3 hyperparameter files
#: rl-zoo3's own hyperparameter keys (rl_zoo3.exp_manager.ExperimentManager._preprocess_hyperparams); every
#: other key is passed to the algorithm's constructor
ZOO_KEYS = {"n_timesteps", "policy", "n_envs", "normalize", "env_wrapper", "vec_env_wrapper", "frame_stack",
            "callback", "monitor_kwargs"}


@pytest.mark.parametrize("name, algo", [("ppo.yml", "ppo"), ("ppo_followset_reward.yml", "ppo"),
                                        ("sac.yml", "sac")])
def test_rlzoo3_hyperparameter_files_follow_the_schema(name, algo):
    import importlib
    import inspect

    import gymnasium as gym
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    from training.common import algo_class, make_env
    from training.config import model_keys

    doc = yaml.safe_load((tb.CONFIG_DIR / "rlzoo3" / name).read_text())
    assert list(doc) == ["TankTrailer-v0"]
    hp = dict(doc["TankTrailer-v0"])
    unknown = set(hp) - ZOO_KEYS - set(model_keys(algo))
    assert not unknown, f"{name}: keys that are neither rl-zoo3's nor {algo}'s: {unknown}"
    assert isinstance(hp["n_timesteps"], int) and hp["n_timesteps"] > 0 and isinstance(hp["n_envs"], int)
    assert isinstance(hp["policy"], str)
    norm = hp.pop("normalize")
    assert isinstance(norm, (bool, dict))
    if isinstance(norm, dict):
        assert set(norm) <= set(inspect.signature(VecNormalize.__init__).parameters)
    wrappers = hp.pop("env_wrapper", None) or []
    env = make_env("paper")
    for w in wrappers if isinstance(wrappers, list) else [wrappers]:
        (path, kwargs), = (w.items() if isinstance(w, dict) else [(w, {})])
        mod, _, cls_name = path.rpartition(".")
        cls = getattr(importlib.import_module(mod), cls_name)
        assert issubclass(cls, gym.Wrapper)
        env = cls(env, **kwargs)                                # rl-zoo3 calls wrapper_class(env, **kwargs)
    for k in ("n_timesteps", "n_envs"):
        hp.pop(k)
    if algo == "sac":
        hp["buffer_size"] = 1000                                # the value is checked; the memory is not needed
    venv = VecNormalize(DummyVecEnv([lambda: env]), **(norm if isinstance(norm, dict) else {}))
    model = algo_class(algo)(env=venv, device="cpu", **hp)   # every value is accepted by the constructor
    assert model.gamma == hp["gamma"]
    venv.close()
