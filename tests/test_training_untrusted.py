"""Run folders are untrusted files (issue #10): loading one never evaluates code from it.

The payloads are real: a pickle whose ``__reduce__`` creates a marker file in ``tmp_path``. Each
test that plants one first shows that the old loading path (SB3's ``PPO.load``,
``VecNormalize.load``, ``torch.load`` without ``weights_only``) runs it, then that
:mod:`training.runfolder` / :func:`training.evaluate.evaluate` do not. Budgets are the smallest of
``tests/test_training.py`` (one PPO rollout of 2 envs x 64 steps).
"""

from __future__ import annotations

import base64
import io
import json
import logging
import pickle
import shutil
import zipfile

import numpy as np
import pytest
import torch
import yaml
from stable_baselines3 import PPO, SAC
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

from training import config as tconfig
from training import evaluate as tevaluate
from training import report as treport
from training import runfolder
from training import train as ttrain
from training.common import make_env
from training.runfolder import RunFolderError, load_model, load_run_config, load_vecnormalize

TINY_PPO = ["n_envs=2", "n_steps=64", "batch_size=64", "n_epochs=1", "max_episode_steps=40"]


class Payload:
    """Unpickling this creates ``marker`` (the stand-in for arbitrary code)."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


class SavePickledStats(BaseCallback):
    """At the end of training, the VecNormalize as the old code saved it (a pickle): the reference."""

    def __init__(self, path):
        super().__init__()
        self.path = path

    def _on_step(self) -> bool:
        return True

    def _on_training_end(self) -> None:
        self.training_env.save(str(self.path))


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    base = tmp_path_factory.mktemp("untrusted")
    cfg = tconfig.apply_overrides(tconfig.load_config("ppo"), TINY_PPO)
    # member 0's certificate only: the backup family's would take minutes to build and is not the subject here;
    # paper's own backup does not prove its tail, so the shield takes it on the explicit opt-in
    cfg.update(shield=True, shield_kwargs={"family": False, "proved_only": False}, total_timesteps=128, seed=0)
    cfg = tconfig.validate(cfg)
    ref_pkl = base / "reference-vecnormalize.pkl"
    ttrain.train(cfg, run_dir=base / "run", progress=False, callbacks=[SavePickledStats(ref_pkl)])
    return base / "run", cfg, ref_pkl


@pytest.fixture(scope="module")
def venv(run):
    _, cfg, _ = run
    env = DummyVecEnv([lambda: make_env(cfg["map"], cfg["action_mode"], cfg["max_episode_steps"])])
    yield env
    env.close()


@pytest.fixture
def copy_run(run, tmp_path):
    """A private copy of the run folder (tests plant files in it)."""
    dst = tmp_path / "run"
    shutil.copytree(run[0], dst)
    return dst


def rewrite_model_zip(path, data=None, members=None):
    """Rewrite ``path``: ``data(dict) -> dict`` edits the data JSON, ``members`` replaces members' bytes."""
    with zipfile.ZipFile(path) as zf:
        content = {n: zf.read(n) for n in zf.namelist()}
    if data is not None:
        content["data"] = json.dumps(data(json.loads(content["data"]))).encode()
    content.update(members or {})
    with zipfile.ZipFile(path, "w") as zf:
        for name, blob in content.items():
            zf.writestr(name, blob)


def serialized(obj) -> dict:
    """An SB3 data entry holding ``obj`` cloudpickled, as SB3 writes one."""
    return {":type:": "<class 'x'>", ":serialized:": base64.b64encode(pickle.dumps(obj)).decode()}


def run_old_loader(load, *args, **kwargs) -> None:
    """Call one of the old (unpickling) loaders on a planted file; whatever it raises after running the
    payload does not matter, only whether the marker appeared."""
    try:
        load(*args, **kwargs)
    except Exception:  # noqa: BLE001 - the decoded payload is no valid object, so the loader may fail anywhere
        pass


def same_weights(a, b) -> bool:
    sa, sb = a.policy.state_dict(), b.policy.state_dict()
    return sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)


# ------------------------------------------------------------------ a genuine run folder
def test_training_writes_no_pickle(run):
    run_dir, _, _ = run
    assert (run_dir / "vecnormalize.npz").is_file()
    assert not (run_dir / "vecnormalize.pkl").exists()
    with np.load(run_dir / "vecnormalize.npz", allow_pickle=False) as d:
        assert all(d[k].dtype != object for k in d.files)
        assert set(d.files) == {"meta", "obs_mean", "obs_var", "obs_count", "ret_mean", "ret_var", "ret_count"}


def test_genuine_run_loads_the_same_model_and_statistics(run, venv):
    run_dir, cfg, ref_pkl = run
    model = load_model(run_dir, env=venv, cfg=cfg)
    ref = PPO.load(run_dir / "model.zip", device="cpu")           # the old (unpickling) path, on our own file
    assert same_weights(model, ref)
    assert (model.n_steps, model.batch_size, model.n_epochs, model.gamma) == (64, 64, 1, 0.99)
    assert model.clip_range(1.0) == ref.clip_range(1.0) == 0.2
    assert model.num_timesteps == ref.num_timesteps == 128
    assert model.observation_space == ref.observation_space and model.action_space == ref.action_space
    norm = load_vecnormalize(run_dir / "vecnormalize.npz", venv)
    old = VecNormalize.load(str(ref_pkl), venv)
    for attr in ("clip_obs", "clip_reward", "gamma", "epsilon", "norm_obs", "norm_reward"):
        assert getattr(norm, attr) == getattr(old, attr), attr
    for a, b in ((norm.obs_rms, old.obs_rms), (norm.ret_rms, old.ret_rms)):
        assert np.array_equal(a.mean, b.mean) and np.array_equal(a.var, b.var) and a.count == b.count
    obs = venv.reset()
    assert np.array_equal(norm.normalize_obs(obs), old.normalize_obs(obs))
    assert norm.training is False


def test_genuine_sac_run_loads_the_same_model(tmp_path):
    cfg = tconfig.apply_overrides(tconfig.load_config("sac"), ["learning_starts=64", "batch_size=32",
                                                               "buffer_size=2000", "max_episode_steps=40",
                                                               "policy_kwargs.net_arch=[32,32]"])
    cfg.update(shield=False, total_timesteps=100, seed=0)
    ttrain.train(tconfig.validate(cfg), run_dir=tmp_path / "sac", progress=False)
    model = load_model(tmp_path / "sac")
    ref = SAC.load(tmp_path / "sac" / "model.zip", device="cpu")
    assert same_weights(model, ref)
    assert model.target_entropy == ref.target_entropy == -2.0
    assert model.train_freq == ref.train_freq and model.policy_kwargs == ref.policy_kwargs
    assert torch.equal(model.log_ent_coef, ref.log_ent_coef)     # a pytorch variable, restored too
    model.get_env().close()


def test_genuine_run_evaluates_with_identical_results_as_before(run, monkeypatch):
    run_dir, _, ref_pkl = run
    new = tevaluate.evaluate(run_dir, episodes=2, max_episode_steps=20)

    def old_vecnormalize(path, venv, training=False):
        norm = VecNormalize.load(str(ref_pkl), venv)
        norm.training = training
        return norm

    with monkeypatch.context() as m:                 # the loaders of the code as it was
        m.setattr(tevaluate, "load_vecnormalize", old_vecnormalize)
        m.setattr(tevaluate, "load_model", lambda run_dir, env, cfg, device: PPO.load(run_dir / "model.zip",
                                                                                      device=device))
        old = tevaluate.evaluate(run_dir, episodes=2, max_episode_steps=20)
    assert new["episodes"] == old["episodes"]
    assert new["summary"] == old["summary"]
    assert sum(e["length"] for e in new["episodes"]) > 2          # the episodes did run


# ------------------------------------------------------------------ VecNormalize statistics
def test_legacy_pickle_is_refused_and_never_unpickled(copy_run, tmp_path, capsys):
    marker = tmp_path / "pwned"
    (copy_run / "vecnormalize.npz").unlink()
    (copy_run / "vecnormalize.pkl").write_bytes(pickle.dumps(Payload(marker)))
    with pytest.raises(RunFolderError, match=r"vecnormalize\.pkl: pickled VecNormalize statistics are not loaded.*"
                                             r"re-train the run, or convert"):
        tevaluate.evaluate(copy_run, episodes=1)
    with pytest.raises(RunFolderError, match="vecnormalize.pkl"):
        load_vecnormalize(copy_run / "vecnormalize.pkl", None)
    with pytest.raises(SystemExit) as exc:
        tevaluate.main([str(copy_run), "--episodes", "1"])
    assert exc.value.code == 2 and "re-train" in capsys.readouterr().err
    assert not marker.exists()
    run_old_loader(VecNormalize.load, str(copy_run / "vecnormalize.pkl"), None)
    assert marker.exists()                           # the payload is live: the old loader runs it


def test_planted_pickle_next_to_the_statistics_is_ignored(copy_run, tmp_path):
    marker = tmp_path / "pwned"
    (copy_run / "vecnormalize.pkl").write_bytes(pickle.dumps(Payload(marker)))
    res = tevaluate.evaluate(copy_run, episodes=1, max_episode_steps=5)
    assert res["summary"]["episodes"] == 1
    assert not marker.exists()


def _write_npz(path, **arrays):
    with open(path, "wb") as fh:
        np.savez(fh, **arrays)


def _genuine_arrays(run_dir) -> dict:
    with np.load(run_dir / "vecnormalize.npz", allow_pickle=False) as d:
        return {k: d[k] for k in d.files}


def _meta(**changes) -> np.ndarray:
    meta = {"format": runfolder.VECNORM_FORMAT, "clip_obs": 10.0, "clip_reward": 10.0, "gamma": 0.99,
            "epsilon": 1e-8, "norm_obs": True, "norm_reward": True, **changes}
    return np.frombuffer(json.dumps(meta).encode(), np.uint8)


def test_statistics_with_a_pickled_object_array_are_refused(run, venv, tmp_path):
    marker = tmp_path / "pwned"
    arrays = _genuine_arrays(run[0])
    arrays["obs_mean"] = np.array([Payload(marker)], dtype=object)
    path = tmp_path / "vecnormalize.npz"
    _write_npz(path, **arrays)                       # np.savez pickles object arrays
    with pytest.raises(RunFolderError, match=r"vecnormalize\.npz: obs_mean: expected float64"):
        load_vecnormalize(path, venv)
    assert not marker.exists()
    with np.load(path, allow_pickle=True) as d:      # the payload is live for a pickle-allowing reader
        d["obs_mean"]
    assert marker.exists()


@pytest.mark.parametrize("change, expected", [
    (lambda a: a.update(obs_var=-a["obs_var"] - 1), r"obs_var: a variance must be >= 0"),
    (lambda a: a.update(obs_mean=np.full_like(a["obs_mean"], np.nan)), r"obs_mean: must be finite"),
    (lambda a: a.update(obs_mean=a["obs_mean"][:3]), r"obs_mean: expected float64 \(\d+,\), got float64 \(3,\)"),
    (lambda a: a.update(ret_count=np.array(0.0)), r"ret_count: a count must be > 0"),
    (lambda a: a.pop("ret_var"), r"missing \['ret_var'\]"),
    (lambda a: a.update(extra=np.zeros(2)), r"unexpected member\(s\) \['extra.npy'\]"),
    (lambda a: a.update(meta=np.frombuffer(b"{not json", np.uint8)), r"meta: not JSON"),
    (lambda a: a.update(meta=_meta(gamma=2.0)), r"meta: 'gamma' must be a number in \[0.0, 1.0\], got 2.0"),
    (lambda a: a.update(meta=_meta(norm_obs="yes")), r"meta: 'norm_obs' must be true or false, got 'yes'"),
    (lambda a: a.update(meta=_meta(format="other/9")), r"meta: 'format' must be"),
    (lambda a: a.update(meta=_meta(clip_obs=float("inf"))), r"meta: 'clip_obs' must be a number"),
])
def test_hostile_statistics_get_an_error_naming_file_and_value(run, venv, tmp_path, change, expected):
    arrays = _genuine_arrays(run[0])
    change(arrays)
    path = tmp_path / "vecnormalize.npz"
    _write_npz(path, **arrays)
    with pytest.raises(RunFolderError, match=expected) as exc:
        load_vecnormalize(path, venv)
    assert str(path) in str(exc.value)


@pytest.mark.parametrize("norm_obs, norm_reward", [(False, False), (True, False), (False, True)])
def test_statistics_round_trip(venv, tmp_path, norm_obs, norm_reward):
    src = VecNormalize(venv, norm_obs=norm_obs, norm_reward=norm_reward, clip_obs=5.0, clip_reward=3.0, gamma=0.9,
                       epsilon=1e-6)
    rng = np.random.default_rng(0)
    if norm_obs:
        src.obs_rms.update(rng.normal(size=(50, *venv.observation_space.shape)))
    src.ret_rms.update(rng.normal(size=20))
    runfolder.save_vecnormalize(src, tmp_path / "v.npz")
    got = load_vecnormalize(tmp_path / "v.npz", venv, training=True)
    assert (got.norm_obs, got.norm_reward, got.clip_obs, got.clip_reward, got.gamma, got.epsilon, got.training) == \
        (norm_obs, norm_reward, 5.0, 3.0, 0.9, 1e-6, True)
    assert np.array_equal(got.ret_rms.var, src.ret_rms.var) and got.ret_rms.count == src.ret_rms.count
    if norm_obs:
        assert np.array_equal(got.obs_rms.mean, src.obs_rms.mean) and np.array_equal(got.obs_rms.var, src.obs_rms.var)
    obs = venv.reset()
    assert np.array_equal(got.normalize_obs(obs), src.normalize_obs(obs))


def test_statistics_that_are_not_an_archive_are_refused(venv, tmp_path):
    path = tmp_path / "vecnormalize.npz"
    path.write_bytes(b"\x00" * 100)
    with pytest.raises(RunFolderError, match=r"vecnormalize\.npz: not an \.npz archive"):
        load_vecnormalize(path, venv)


# ------------------------------------------------------------------ model.zip
@pytest.mark.parametrize("key", ["policy_class", "observation_space", "action_space", "lr_schedule", "clip_range",
                                 "_last_obs", "ep_info_buffer", "rollout_buffer_class", "n_steps", "planted_key"])
def test_planted_serialized_entry_in_model_data_is_never_decoded(run, venv, copy_run, tmp_path, key):
    marker = tmp_path / "pwned"
    rewrite_model_zip(copy_run / "model.zip", data=lambda d: {**d, key: serialized(Payload(marker))})
    model = load_model(copy_run, env=venv, cfg=run[1])
    assert not marker.exists()
    assert same_weights(model, load_model(run[0], env=venv, cfg=run[1]))
    assert model.n_steps == 64                       # from config.yaml, not from the file
    run_old_loader(PPO.load, copy_run / "model.zip", device="cpu")
    assert marker.exists()                           # the payload is live: SB3's own load decodes it


def test_evaluate_never_decodes_a_planted_entry(copy_run, tmp_path):
    marker = tmp_path / "pwned"
    rewrite_model_zip(copy_run / "model.zip", data=lambda d: {**d, "policy_class": serialized(Payload(marker))})
    res = tevaluate.evaluate(copy_run, episodes=1, max_episode_steps=5)
    assert res["summary"]["episodes"] == 1
    assert not marker.exists()


def test_planted_serialized_counter_is_refused(run, venv, copy_run, tmp_path):
    marker = tmp_path / "pwned"
    rewrite_model_zip(copy_run / "model.zip", data=lambda d: {**d, "num_timesteps": serialized(Payload(marker))})
    with pytest.raises(RunFolderError, match=r"model\.zip: data\['num_timesteps'\] must be an integer"):
        load_model(copy_run, env=venv, cfg=run[1])
    assert not marker.exists()


def test_pickled_weights_are_refused(run, venv, copy_run, tmp_path):
    marker = tmp_path / "pwned"
    buf = io.BytesIO()
    torch.save(Payload(marker), buf)
    rewrite_model_zip(copy_run / "model.zip", members={"policy.pth": buf.getvalue()})
    with pytest.raises(RunFolderError, match=r"model\.zip: cannot load the PPO weights: UnpicklingError"):
        load_model(copy_run, env=venv, cfg=run[1])
    assert not marker.exists()
    torch.load(io.BytesIO(buf.getvalue()), weights_only=False)    # the payload is live without weights_only
    assert marker.exists()


def test_hostile_plain_entries_are_ignored_or_overridden(run, venv, copy_run, caplog):
    # JSON values SB3 would set as attributes: a huge buffer, a method shadowed, an env id that imports a module
    rewrite_model_zip(copy_run / "model.zip",
                      data=lambda d: {**d, "n_steps": 10**12, "predict": 1, "env": "no_such_module_xyz:Env-v0",
                                      "device": "cuda:7"})
    with caplog.at_level(logging.WARNING, logger="training.runfolder"):
        model = load_model(copy_run, env=venv, cfg=run[1])
    assert model.n_steps == 64 and model.rollout_buffer.buffer_size == 64
    assert str(model.device) == "cpu"
    action, _ = model.predict(venv.reset(), deterministic=True)
    assert action.shape == (1, *venv.action_space.shape)
    text = caplog.text
    assert "'n_steps'" in text and "differ from config.yaml" in text
    assert "'predict'" in text and "ignored" in text


@pytest.mark.parametrize("make, expected", [
    (lambda p: p.write_bytes(b"not a zip at all"), r"model\.zip: not a readable stable-baselines3 model archive"),
    (lambda p: rewrite_model_zip(p, members={"data": b"\xff\xfe{"}), r"model\.zip: 'data' is not JSON"),
    (lambda p: rewrite_model_zip(p, data=lambda d: [1, 2]), r"model\.zip: 'data' must be a JSON object"),
    (lambda p: rewrite_model_zip(p, members={"data": b"[" * 100000}), r"model\.zip: 'data' is not JSON"),
    (lambda p: rewrite_model_zip(p, data=lambda d: {**d, "_n_updates": -1}),
     r"data\['_n_updates'\] must be an integer in \[0, \d+\], got -1"),
    (lambda p: rewrite_model_zip(p, members={"policy.pth": b"garbage"}), r"model\.zip: cannot load the PPO weights"),
    (lambda p: rewrite_model_zip(p, members={"evil.pth": b"garbage"}), r"model\.zip: cannot load the PPO weights"),
])
def test_hostile_model_archives_get_an_error_naming_the_file(run, venv, copy_run, make, expected):
    make(copy_run / "model.zip")
    with pytest.raises(RunFolderError, match=expected):
        load_model(copy_run, env=venv, cfg=run[1])


def test_model_size_limits(run, venv, copy_run, monkeypatch):
    monkeypatch.setattr(runfolder, "MAX_DATA_BYTES", 100)
    with pytest.raises(RunFolderError, match=r"'data' member is larger than 100 bytes"):
        load_model(copy_run, env=venv, cfg=run[1])
    monkeypatch.setattr(runfolder, "MAX_MODEL_BYTES", 1000)
    with pytest.raises(RunFolderError, match=r"model\.zip: \d+ bytes, more than the 1000"):
        load_model(copy_run, env=venv, cfg=run[1])


def test_missing_model_or_bad_config_name_the_file(copy_run):
    cfg = yaml.safe_load((copy_run / "config.yaml").read_text())
    cfg["n_envs"] = "many"
    (copy_run / "config.yaml").write_text(yaml.safe_dump(cfg))
    with pytest.raises(RunFolderError, match=r"config\.yaml: 'n_envs' must be an integer, got 'many'"):
        load_run_config(copy_run)
    (copy_run / "model.zip").unlink()
    with pytest.raises(RunFolderError, match=r"has no model\.zip"):
        load_run_config(copy_run)


def test_report_metrics_errors_name_the_file(tmp_path):
    path = tmp_path / "metrics.csv"
    path.write_text("episode,return\n0,1.5\n1,abc\n")
    with pytest.raises(ValueError, match=r"metrics\.csv: not a metrics file of numbers"):
        treport.read_metrics(path)
    path.write_text("episode,return\n0,1.5,7\n")
    with pytest.raises(ValueError, match=r"metrics\.csv: row 2 has 3 values, the header 2"):
        treport.read_metrics(path)
