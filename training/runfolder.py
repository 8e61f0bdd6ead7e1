"""Reading and writing run folders: the one place that loads ``model.zip`` and the normalization statistics.

Run folders are shared between users like maps and certificates, so everything read here is
untrusted and nothing read here is ever evaluated as code:

* ``vecnormalize.npz`` — the ``VecNormalize`` statistics as plain arrays
  (``obs_mean``, ``obs_var``, ``obs_count``, ``ret_mean``, ``ret_var``, ``ret_count``) and a JSON
  manifest (``meta``, uint8 bytes: ``format``, ``clip_obs``, ``clip_reward``, ``gamma``, ``epsilon``,
  ``norm_obs``, ``norm_reward``), read with ``allow_pickle=False`` after every array header was
  checked, and restored into a fresh ``VecNormalize`` built around the caller's env.
  The ``vecnormalize.pkl`` of older runs (a pickled ``VecNormalize``) is refused, never unpickled.
* ``model.zip`` — stable-baselines3's archive. Its ``data`` entry is JSON in which SB3 stores
  some attributes cloudpickled (entries ``{":serialized:": base64 pickle}``: the policy class, the
  spaces, schedules, buffer classes, ...); SB3's ``load`` unpickles those unless ``custom_objects``
  supplies them. :func:`load_model` hands SB3 a rewritten ``data`` instead: every attribute is
  rebuilt from the run's ``config.yaml`` and the caller's env (exactly as ``PPO(...)``/``SAC(...)``
  would build a new model), only a few progress counters are taken from the file (checked numbers),
  and it checks that no ``":serialized:"`` entry is left before SB3 sees it. The weights
  (``*.pth``) are read by SB3 with ``torch.load(..., weights_only=True)`` (stable-baselines3 >= 2.3,
  the project's minimum; ``tests/test_training_untrusted.py`` plants a pickled ``policy.pth`` to
  check it), which refuses pickled code. Any failure is a :class:`RunFolderError` naming the file.

All writes are atomic (:mod:`followset.atomic`).
"""

from __future__ import annotations

import io
import json
import logging
import math
import numbers
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from followset.atomic import atomic_write, atomic_write_bytes
from followset.jsoncheck import brief
from followset.npzfile import read_checked_member

from .common import algo_class, make_env, read_yaml
from .config import ConfigError, validate

__all__ = ["RunFolderError", "MODEL_FILE", "VECNORM_FILE", "LEGACY_VECNORM_FILE", "CONFIG_FILE", "VECNORM_FORMAT",
           "MAX_MODEL_BYTES", "MAX_VECNORM_BYTES", "load_run_config", "save_model", "load_model",
           "save_vecnormalize", "load_vecnormalize"]

logger = logging.getLogger(__name__)

MODEL_FILE = "model.zip"
VECNORM_FILE = "vecnormalize.npz"
LEGACY_VECNORM_FILE = "vecnormalize.pkl"
CONFIG_FILE = "config.yaml"
VECNORM_FORMAT = "training.vecnormalize/1"

#: size limits of what is read (a policy of this project is well under 10 MB; the limits stop
#: a hostile file from exhausting memory, including through declared zip member sizes)
MAX_MODEL_BYTES = 256 * 2**20          # model.zip on disk
MAX_MODEL_UNPACKED = 1024 * 2**20      # sum of the declared sizes of its members
MAX_DATA_BYTES = 16 * 2**20            # its JSON "data" member
MAX_VECNORM_BYTES = 64 * 2**20         # vecnormalize.npz on disk
MAX_META_BYTES = 64 * 2**10            # its JSON manifest
MAX_COUNT = 2**62                      # integer counters (timesteps, updates, episodes)

#: progress counters of ``model.zip``'s data taken from the file (everything else comes from the config);
#: name -> kind. They only inform (num_timesteps, logs); none sizes an allocation.
_FILE_COUNTERS = {"num_timesteps": "int", "_total_timesteps": "int", "_num_timesteps_at_start": "int",
                  "_n_updates": "int", "_episode_num": "int", "_current_progress_remaining": "float"}

_VECNORM_ARRAYS = ("obs_mean", "obs_var", "obs_count", "ret_mean", "ret_var", "ret_count")


class RunFolderError(ValueError):
    """A run folder file that is missing, malformed or unsafe to load; the message names the file."""


# ------------------------------------------------------------------ config
def load_run_config(run_dir: str | Path) -> dict[str, Any]:
    """The validated ``config.yaml`` of a finished run folder; :class:`RunFolderError` naming what is missing.

    A folder that only has the pickled ``vecnormalize.pkl`` of older versions is refused with the
    way out (re-train, or convert a file you wrote yourself).
    """
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise RunFolderError(f"parameter 'run_dir': no such folder {str(run_dir)!r}")
    for f in (CONFIG_FILE, MODEL_FILE):
        if not (run_dir / f).is_file():
            raise RunFolderError(f"parameter 'run_dir': {str(run_dir)!r} has no {f} (not a finished training run)")
    if not (run_dir / VECNORM_FILE).is_file():
        raise RunFolderError(_missing_vecnorm_message(run_dir))
    try:
        return validate(read_yaml(run_dir / CONFIG_FILE), source=str(run_dir / CONFIG_FILE))
    except (ConfigError, ValueError, OSError) as exc:
        raise RunFolderError(str(exc)) from None


def _missing_vecnorm_message(run_dir: Path) -> str:
    if (run_dir / LEGACY_VECNORM_FILE).exists():
        pkl, npz = run_dir / LEGACY_VECNORM_FILE, run_dir / VECNORM_FILE
        return (f"{pkl}: pickled VecNormalize statistics are not loaded (unpickling a file runs code from it); "
                f"re-train the run, or convert a file you wrote yourself with: python -c \"import pickle; "
                f"from training.runfolder import save_vecnormalize; "
                f"save_vecnormalize(pickle.load(open('{pkl}', 'rb')), '{npz}')\"")
    return (f"parameter 'run_dir': {str(run_dir)!r} has no {VECNORM_FILE} (not a finished training run)")


# ------------------------------------------------------------------ bounded reads
def _read_bounded(path: Path, limit: int) -> bytes:
    """The bytes of ``path``, refusing a file larger than ``limit`` before reading it."""
    try:
        size = path.stat().st_size
        if size > limit:
            raise RunFolderError(f"{path}: {size} bytes, more than the {limit} a run folder file may have")
        with open(path, "rb") as fh:
            data = fh.read(limit + 1)
    except OSError as exc:
        raise RunFolderError(f"{path}: cannot read it: {exc.strerror or exc}") from None
    if len(data) > limit:                       # grew between stat and read
        raise RunFolderError(f"{path}: more than the {limit} bytes a run folder file may have")
    return data


# ------------------------------------------------------------------ VecNormalize statistics
def save_vecnormalize(vec_normalize, path: str | Path) -> Path:
    """Write the statistics and settings of a ``VecNormalize`` (or of an object with its attributes)
    to ``path`` (``.npz``, see the module docstring), atomically. Dict observation spaces are not supported."""
    def arr(x, what: str) -> np.ndarray:
        a = np.asarray(x, dtype=np.float64)
        if not np.all(np.isfinite(a)):
            raise ValueError(f"VecNormalize {what} is not finite: {brief(a)}")
        return a

    arrays: dict[str, np.ndarray] = {}
    if vec_normalize.norm_obs:
        rms = vec_normalize.obs_rms
        if isinstance(rms, dict):
            raise ValueError("save_vecnormalize: VecNormalize of a Dict observation space is not supported")
        arrays.update(obs_mean=arr(rms.mean, "obs_rms.mean"), obs_var=arr(rms.var, "obs_rms.var"),
                      obs_count=arr(rms.count, "obs_rms.count"))
    ret = vec_normalize.ret_rms
    arrays.update(ret_mean=arr(ret.mean, "ret_rms.mean"), ret_var=arr(ret.var, "ret_rms.var"),
                  ret_count=arr(ret.count, "ret_rms.count"))
    meta = {"format": VECNORM_FORMAT, "clip_obs": float(vec_normalize.clip_obs),
            "clip_reward": float(vec_normalize.clip_reward), "gamma": float(vec_normalize.gamma),
            "epsilon": float(vec_normalize.epsilon), "norm_obs": bool(vec_normalize.norm_obs),
            "norm_reward": bool(vec_normalize.norm_reward)}
    arrays["meta"] = np.frombuffer(json.dumps(meta).encode("utf-8"), dtype=np.uint8)
    return atomic_write(path, lambda fh: np.savez(fh, allow_pickle=False, **arrays))


def _read_npz_checked(path: Path, raw: bytes, expected: dict[str, tuple[np.dtype, tuple[int, ...] | None]]
                      ) -> dict[str, np.ndarray]:
    """The arrays of an ``.npz`` in ``raw``; each header (dtype, shape) is checked before its data is read.

    ``expected``: name -> (dtype, shape); shape ``None`` = 1-D of at most :data:`MAX_META_BYTES`.
    Members that are not expected are an error, missing ones too.
    """
    try:
        zf = zipfile.ZipFile(io.BytesIO(raw))
    except zipfile.BadZipFile:
        raise RunFolderError(f"{path}: not an .npz archive (expected {VECNORM_FORMAT})") from None
    with zf:
        members = set(zf.namelist())
        names = {f"{k}.npy" for k in expected}
        if members - names:
            raise RunFolderError(f"{path}: unexpected member(s) {sorted(members - names)}; expected "
                                 f"{sorted(names)}")
        if names - members:
            raise RunFolderError(f"{path}: missing {sorted(k[:-4] for k in names - members)}")
        def check_header(k, got_shape, got_dtype):
            dtype, shape = expected[k]
            ok_shape = (len(got_shape) == 1 and got_shape[0] <= MAX_META_BYTES) if shape is None \
                else got_shape == shape
            if got_dtype != dtype or not ok_shape:
                raise ValueError(f"expected {np.dtype(dtype)} "
                                 f"{'(n <= %d,)' % MAX_META_BYTES if shape is None else shape}, "
                                 f"got {got_dtype} {got_shape}")

        out = {}
        for k in expected:
            try:
                out[k] = read_checked_member(zf, k, check_header)
            except (ValueError, OSError, EOFError, zipfile.BadZipFile) as exc:
                raise RunFolderError(f"{path}: {k}: {exc}") from None
    return out


def _meta_number(meta: dict, key: str, path: Path, lo: float, hi: float, lo_open: bool = False) -> float:
    v = meta.get(key)
    if (not isinstance(v, numbers.Real) or isinstance(v, bool) or not math.isfinite(v)
            or not (v > lo if lo_open else v >= lo) or v > hi):
        raise RunFolderError(f"{path}: meta: {key!r} must be a number in {'(' if lo_open else '['}{lo}, {hi}], "
                             f"got {brief(v)}")
    return float(v)


def load_vecnormalize(path: str | Path, venv, training: bool = False):
    """A fresh ``VecNormalize`` around ``venv`` with the statistics of ``path`` (written by
    :func:`save_vecnormalize`); never unpickles. :class:`RunFolderError` naming the file and the value
    if it is not a valid statistics file for ``venv``'s observation space.

    :param path: the ``vecnormalize.npz``; a ``.pkl`` is refused.
    :param venv: the ``VecEnv`` to wrap (its observation space fixes the statistics' shape).
    :param training: keep updating the statistics (``False``: frozen, as for evaluation).
    """
    from stable_baselines3.common.vec_env import VecNormalize

    path = Path(path)
    if path.suffix == ".pkl":
        raise RunFolderError(_missing_vecnorm_message(path.parent) if path.name == LEGACY_VECNORM_FILE else
                             f"{path}: pickled VecNormalize statistics are not loaded (unpickling runs code from "
                             f"the file); expected a {VECNORM_FILE} written by training.runfolder.save_vecnormalize")
    raw = _read_bounded(path, MAX_VECNORM_BYTES)
    obs_shape = tuple(venv.observation_space.shape or ())
    f64 = np.dtype(np.float64)
    try:
        with zipfile.ZipFile(io.BytesIO(raw)) as zf:
            has_obs = "obs_mean.npy" in zf.namelist()
    except zipfile.BadZipFile:
        raise RunFolderError(f"{path}: not an .npz archive (expected {VECNORM_FORMAT})") from None
    expected: dict[str, tuple[np.dtype, tuple[int, ...] | None]] = {
        "meta": (np.dtype(np.uint8), None), "ret_mean": (f64, ()), "ret_var": (f64, ()), "ret_count": (f64, ())}
    if has_obs:
        expected.update(obs_mean=(f64, obs_shape), obs_var=(f64, obs_shape), obs_count=(f64, ()))
    arrays = _read_npz_checked(path, raw, expected)
    try:
        meta = json.loads(bytes(arrays.pop("meta")).decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as exc:
        raise RunFolderError(f"{path}: meta: not JSON ({exc})") from None
    if not isinstance(meta, dict):
        raise RunFolderError(f"{path}: meta: expected a JSON object, got {brief(meta)}")
    if meta.get("format") != VECNORM_FORMAT:
        raise RunFolderError(f"{path}: meta: 'format' must be {VECNORM_FORMAT!r}, got {brief(meta.get('format'))}")
    unknown = set(meta) - {"format", "clip_obs", "clip_reward", "gamma", "epsilon", "norm_obs", "norm_reward"}
    if unknown:
        raise RunFolderError(f"{path}: meta: unknown key(s) {sorted(map(str, unknown))[:5]}")
    for k in ("norm_obs", "norm_reward"):
        if not isinstance(meta.get(k), bool):
            raise RunFolderError(f"{path}: meta: {k!r} must be true or false, got {brief(meta.get(k))}")
    if meta["norm_obs"] != has_obs:
        raise RunFolderError(f"{path}: meta: 'norm_obs' is {meta['norm_obs']} but the observation statistics "
                             f"are {'present' if has_obs else 'missing'}")
    settings = dict(clip_obs=_meta_number(meta, "clip_obs", path, 0.0, 1e9, lo_open=True),
                    clip_reward=_meta_number(meta, "clip_reward", path, 0.0, 1e9, lo_open=True),
                    gamma=_meta_number(meta, "gamma", path, 0.0, 1.0),
                    epsilon=_meta_number(meta, "epsilon", path, 0.0, 1.0, lo_open=True))
    for k, a in arrays.items():
        if not np.all(np.isfinite(a)):
            raise RunFolderError(f"{path}: {k}: must be finite, got {brief(a)}")
        if k.endswith("_var") and np.any(a < 0):
            raise RunFolderError(f"{path}: {k}: a variance must be >= 0, got {brief(a)}")
        if k.endswith("_count") and not a > 0:
            raise RunFolderError(f"{path}: {k}: a count must be > 0, got {brief(a)}")
    try:
        norm = VecNormalize(venv, training=training, norm_obs=meta["norm_obs"], norm_reward=meta["norm_reward"],
                            **settings)
    except (AssertionError, ValueError, TypeError) as exc:
        raise RunFolderError(f"{path}: does not fit the env: {exc}") from None
    if has_obs:
        norm.obs_rms.mean, norm.obs_rms.var = arrays["obs_mean"], arrays["obs_var"]
        norm.obs_rms.count = float(arrays["obs_count"])
    norm.ret_rms.mean, norm.ret_rms.var = arrays["ret_mean"], arrays["ret_var"]
    norm.ret_rms.count = float(arrays["ret_count"])
    return norm


# ------------------------------------------------------------------ the model
def save_model(model, path: str | Path) -> Path:
    """``model.save`` (stable-baselines3's zip) written atomically to ``path``."""
    buf = io.BytesIO()
    model.save(buf)
    return atomic_write_bytes(path, buf.getvalue())


def _is_serialized(value: Any) -> bool:
    # the test SB3's json_to_data applies (top-level values only)
    return isinstance(value, dict) and ":serialized:" in value


def _file_counter(data: dict, key: str, kind: str, where: str) -> int | float:
    v = data[key]
    if kind == "int":
        if isinstance(v, bool) or not isinstance(v, int) or not 0 <= v <= MAX_COUNT:
            raise RunFolderError(f"{where}: data[{key!r}] must be an integer in [0, {MAX_COUNT}], got {brief(v)}")
        return v
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or abs(v) > 1e6:
        raise RunFolderError(f"{where}: data[{key!r}] must be a finite number, got {brief(v)}")
    return float(v)


def _read_model_archive(path: Path) -> tuple[dict[str, Any], dict[str, bytes]]:
    """(the parsed ``data`` JSON, every other member's bytes) of a ``model.zip``, within the size limits."""
    raw = _read_bounded(path, MAX_MODEL_BYTES)
    try:
        with zipfile.ZipFile(io.BytesIO(raw)) as zf:
            infos = zf.infolist()
            total = sum(i.file_size for i in infos)
            if total > MAX_MODEL_UNPACKED:
                raise RunFolderError(f"{path}: members declare {total} bytes unpacked, more than {MAX_MODEL_UNPACKED}")
            names = [i.filename for i in infos]
            if len(set(names)) != len(names):
                raise RunFolderError(f"{path}: duplicate member names")
            if "data" not in names:
                raise RunFolderError(f"{path}: not a stable-baselines3 model (no 'data' member)")
            if zf.getinfo("data").file_size > MAX_DATA_BYTES:
                raise RunFolderError(f"{path}: its 'data' member is larger than {MAX_DATA_BYTES} bytes")
            members = {i.filename: zf.read(i) for i in infos}
    except (zipfile.BadZipFile, zipfile.LargeZipFile, NotImplementedError, EOFError, OSError) as exc:
        raise RunFolderError(f"{path}: not a readable stable-baselines3 model archive ({exc})") from None
    try:
        data = json.loads(members.pop("data").decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as exc:
        raise RunFolderError(f"{path}: 'data' is not JSON ({str(exc)[:200]})") from None
    if not isinstance(data, dict):
        raise RunFolderError(f"{path}: 'data' must be a JSON object, got {brief(data)}")
    return data, members


def load_model(run_dir: str | Path, env=None, cfg: dict[str, Any] | None = None, device: str = "cpu"):
    """The stable-baselines3 model of a run folder, loaded without unpickling anything (see the module docstring).

    :param run_dir: the run folder (its ``model.zip``; ``config.yaml`` unless ``cfg`` is given).
    :param env: a (Vec)Env of the run: the model gets its observation and action spaces and keeps it
        (``model.get_env()``, wrapped by SB3); default: one built from the config (:func:`training.common.make_env`).
    :param cfg: the run's validated config (default :func:`load_run_config` of ``run_dir``).
    :param device: torch device of the policy.
    :returns: the model (``PPO`` / ``SAC``), with the weights of ``model.zip``; its hyperparameters are
        those of the config (a warning lists those the file disagrees with).
    :raises RunFolderError: naming the file, for anything that cannot be loaded safely.
    """
    run_dir = Path(run_dir)
    cfg = load_run_config(run_dir) if cfg is None else cfg
    path = run_dir / MODEL_FILE
    data, members = _read_model_archive(path)
    own_env = env is None
    if own_env:
        env = make_env(cfg["map"], cfg["action_mode"], cfg["max_episode_steps"], cfg["shield"], cfg["env_kwargs"],
                       None, cfg["shield_kwargs"])
    try:
        return _load_with_config(path, data, members, env, cfg, device)
    except BaseException:
        if own_env:
            env.close()
        raise


def _load_with_config(path: Path, data: dict, members: dict[str, bytes], env, cfg: dict[str, Any], device: str):
    from stable_baselines3.common.utils import FloatSchedule

    cls = algo_class(cfg["algo"])
    where = str(path)
    model_kwargs = dict(cfg["model"])
    policy = model_kwargs.pop("policy")
    try:
        # a model built from the config, its networks not yet created: every attribute SB3 would save, from
        # our own config and env (the attributes its _setup_model derives, e.g. lr_schedule, it recomputes)
        fresh = cls(policy, env, seed=cfg["seed"], device=device, verbose=0, _init_setup_model=False, **model_kwargs)
    except Exception as exc:  # noqa: BLE001 - SB3 raises anything on a bad config; report it as the config's
        raise RunFolderError(f"{path.parent / CONFIG_FILE}: {cls.__name__} rejected the model config "
                             f"{brief(cfg['model'], 200)}: {type(exc).__name__}: {exc}") from None
    # what SB3 itself leaves out of a save (env, device, policy, buffers, loggers, networks): SB3's own list
    excluded = set(fresh._excluded_save_params())
    ours = {k: v for k, v in vars(fresh).items() if k not in excluded}
    ours["lr_schedule"] = FloatSchedule(fresh.learning_rate)
    for key, kind in _FILE_COUNTERS.items():
        if key in data:
            ours[key] = _file_counter(data, key, kind, where)

    replaced = sorted(k for k in data if k in ours and _is_serialized(data[k]))
    if replaced:
        logger.debug("%s: pickled entries %s not loaded; rebuilt from the config", where, replaced)

    # SB3's json_to_data takes a key's value from custom_objects when given, so the data handed to it holds
    # placeholders for ours and the checked counters. The guard checks the very JSON SB3 gets: any
    # ":serialized:" entry in it not replaced by custom_objects would be unpickled
    sanitized = {k: (v if k in _FILE_COUNTERS else None) for k, v in ours.items()}
    custom = {k: v for k, v in ours.items() if k not in _FILE_COUNTERS}
    data_json = json.dumps(sanitized)
    leftover = [k for k, v in json.loads(data_json).items() if _is_serialized(v) and k not in custom]
    if leftover:                                         # cannot happen by construction; the guard of the claim
        raise RunFolderError(f"{where}: pickled entries {leftover} would be decoded")
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_STORED) as zf:      # in memory only: no need to compress
        zf.writestr("data", data_json)
        for name, blob in members.items():
            zf.writestr(name, blob)
    buf.seek(0)
    try:
        # with the env: SAC's setup reads its action space, and SB3 checks the spaces against it
        model = cls.load(buf, env=env, device=device, custom_objects=custom)
    except Exception as exc:  # noqa: BLE001 - a hostile archive can make SB3/torch fail anywhere; name the file
        msg = str(exc).splitlines()[0][:300] if str(exc) else ""
        raise RunFolderError(f"{where}: cannot load the {cls.__name__} weights: {type(exc).__name__}: {msg}") \
            from None
    _report_disagreements(where, data, model)
    return model


def _report_disagreements(where: str, data: dict, model) -> None:
    """Warn about entries of the file's ``data`` that were ignored or that the config contradicts
    (a ``config.yaml`` that does not belong to the ``model.zip``, or an edited file)."""
    ignored, differ = [], []
    for k, v in data.items():
        if k in _FILE_COUNTERS or k in ("n_envs", "start_time") or _is_serialized(v):
            continue                                    # taken from the file / the env / replaced, as documented
        if k not in vars(model):
            ignored.append(k)
            continue
        try:
            same = bool(_jsonable(vars(model)[k]) == v)
        except Exception:  # noqa: BLE001 - comparing our value with a hostile one may fail in any way
            same = False
        if not same:
            differ.append(k)
    if ignored:
        logger.warning("%s: data entries %s ignored (not attributes of a %s)", where,
                       [brief(k, 40) for k in ignored[:10]], type(model).__name__)
    if differ:
        logger.warning("%s: the file's %s differ from config.yaml's; config.yaml's are used", where,
                       [brief(k, 40) for k in differ[:10]])


def _jsonable(value: Any) -> Any:
    """``value`` as SB3 would write it to JSON (tuples become lists), for comparing with the file's."""
    try:
        return json.loads(json.dumps(value))
    except (TypeError, ValueError):
        return value
