"""Run configurations: versioned YAML files in ``training/configs/`` plus ``--set key=value`` overrides.

A config is a mapping of run keys (:data:`RUN_KEYS`) and ``model``, the keyword
arguments of the stable-baselines3 algorithm (``policy`` included)::

    algo: ppo
    n_envs: 8
    model:
      policy: MlpPolicy
      learning_rate: 3.0e-4

``--set`` resolves a key among the run keys first, then among ``model``'s keys and
the algorithm's constructor arguments, so ``--set learning_rate=1e-4 n_envs=4``
works; dotted keys reach into mappings (``--set model.policy_kwargs.net_arch=[128,128]``,
``--set env_kwargs.terminate_on_violation=false``). Values are YAML (``1e-4``, ``true``,
``[64, 64]``, ``null``). Every error is a :class:`ConfigError` naming the key and the value.

Optional run keys (:data:`OPTIONAL_KEYS`; filled with their defaults when absent, so the ``config.yaml`` of
older run folders still validates): ``maps`` (train on several maps, one per episode:
:class:`training.multimap.MultiMapEnv`), ``lagrangian`` (PPO-Lagrangian, :mod:`training.lagrangian`) and
``follow_set_reward`` (the follow-set reward term without the shield,
:class:`trailer_env.reward_wrappers.FollowSetReward`).
"""

from __future__ import annotations

import copy
import difflib
import inspect
import math
from pathlib import Path
from typing import Any, Iterable

import yaml

from .common import EVAL_SEED_BASE, algo_class, read_yaml

__all__ = ["ConfigError", "CONFIG_DIR", "ALGOS", "RUN_KEYS", "OPTIONAL_KEYS", "load_config", "apply_overrides", "parse_value",
           "validate", "run_name"]

CONFIG_DIR = Path(__file__).parent / "configs"
ALGOS = ("ppo", "sac")

#: run keys: name -> (type, meaning); ``model`` holds the algorithm's arguments
RUN_KEYS: dict[str, tuple[type | tuple[type, ...], str]] = {
    "algo": (str, "stable-baselines3 algorithm: ppo or sac"),
    "map": (str, "TankTrailer-v0 map (built-in name or JSON path)"),
    "shield": (bool, "wrap the env in the follow-set shield (trailer_env.shield.FollowSetShield)"),
    "shield_kwargs": (dict, "ShieldConfig fields (trailer_env.config.ShieldConfig) used when shield is on"),
    "total_timesteps": (int, "training budget [env steps, all envs together]"),
    "seed": (int, "seed of the envs (env i: seed + i), the model and torch"),
    "n_envs": (int, "number of vectorized envs"),
    "vec_env": (str, "dummy (DummyVecEnv, one process) or subproc (SubprocVecEnv)"),
    "action_mode": (str, "TankTrailer-v0 action mode: flat or velocity"),
    "max_episode_steps": (int, "episode truncation [steps]"),
    "env_kwargs": (dict, "further keyword arguments of gym.make('TankTrailer-v0', ...)"),
    "norm_obs": (bool, "VecNormalize: normalize observations"),
    "norm_reward": (bool, "VecNormalize: normalize rewards (by the discounted return's std)"),
    "clip_obs": ((int, float), "VecNormalize: clip normalized observations to ±clip_obs"),
    "torch_threads": (int, "torch.set_num_threads (1: reproducible and fastest for small MLPs)"),
    "eval_episodes": (int, "default number of evaluation episodes (training.evaluate)"),
}
#: optional run keys: name -> (type, default, meaning); absent keys take the default
OPTIONAL_KEYS: dict[str, tuple[type | tuple[type, ...], Any, str]] = {
    "maps": (list, [], "training maps, one per episode chosen from the seed (training.multimap.MultiMapEnv); "
                       "empty: train on 'map' only. 'map' must be one of them (it names the run)"),
    "lagrangian": (dict, {}, "PPO-Lagrangian (training.lagrangian.LagrangianConfig): enabled, cost_limit, "
                             "lambda_lr, lambda_init, lambda_max; {} or enabled: false = off"),
    "follow_set_reward": ((int, float), 0.0, "penalty of the follow-set reward term without the shield "
                                             "(trailer_env.reward_wrappers.FollowSetReward); 0 = off"),
}
_NOT_MODEL_KEYS = {"self", "env", "seed", "device", "verbose", "tensorboard_log", "_init_setup_model"}


class ConfigError(ValueError):
    """A bad configuration file, key or value; the message names it."""


def _suggest(key: str, known: Iterable[str]) -> str:
    close = difflib.get_close_matches(key, list(known), n=1)
    return f"; did you mean {close[0]!r}?" if close else ""


def model_keys(algo: str) -> list[str]:
    """Constructor arguments of ``algo``'s class that a config may set under ``model``."""
    params = inspect.signature(algo_class(algo).__init__).parameters
    return [k for k in params if k not in _NOT_MODEL_KEYS]


def load_config(algo: str, path: str | Path | None = None) -> dict[str, Any]:
    """The config of ``algo`` from ``path`` (default ``training/configs/<algo>.yaml``), validated."""
    if algo not in ALGOS:
        raise ConfigError(f"parameter 'algo' must be one of {list(ALGOS)}, got {algo!r}")
    path = Path(path) if path is not None else CONFIG_DIR / f"{algo}.yaml"
    if not path.is_file():
        raise ConfigError(f"parameter 'config': no such file {str(path)!r}")
    try:
        cfg = read_yaml(path)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    known = [*RUN_KEYS, *OPTIONAL_KEYS, "model"]
    unknown = set(cfg) - set(known)
    if unknown:
        k = sorted(unknown)[0]
        raise ConfigError(f"{path}: unknown key {k!r}{_suggest(k, known)}; known: {sorted(known)}")
    if cfg.get("algo", algo) != algo:
        raise ConfigError(f"{path}: is a config for algo {cfg['algo']!r}, but --algo is {algo!r}")
    cfg["algo"] = algo
    return validate(cfg, source=str(path))


def parse_value(raw: str) -> Any:
    """A ``--set`` value: YAML (``true``, ``[64, 64]``, ``null``), with ``1e-4`` read as a float."""
    try:
        value = yaml.safe_load(raw)
    except yaml.YAMLError:
        return raw
    if isinstance(value, str):
        try:
            return float(value) if value.strip().lower() not in ("nan", "inf", "-inf", "+inf") else value
        except ValueError:
            return value
    return value


def apply_overrides(cfg: dict[str, Any], items: Iterable[str]) -> dict[str, Any]:
    """A copy of ``cfg`` with the ``key=value`` items applied (see the module docstring), validated."""
    cfg = copy.deepcopy(cfg)
    algo = cfg["algo"]
    allowed_model = set(model_keys(algo))
    for item in items:
        key, sep, raw = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise ConfigError(f"--set {item!r}: expected key=value (e.g. learning_rate=1e-4)")
        value = parse_value(raw)
        path = key.split(".")
        if path[0] == "model":
            path = path[1:]
            if not path:
                raise ConfigError(f"--set {item!r}: name a key inside model (e.g. model.learning_rate=1e-4)")
            target = cfg["model"]
        elif path[0] in RUN_KEYS or path[0] in OPTIONAL_KEYS:
            target = cfg
        elif path[0] in cfg["model"] or path[0] in allowed_model:
            target = cfg["model"]
        else:
            known = sorted(set(RUN_KEYS) | set(OPTIONAL_KEYS) | allowed_model)
            raise ConfigError(f"--set: unknown key {path[0]!r} for algo {algo!r}{_suggest(path[0], known)}; "
                              f"known keys: {known}")
        if target is cfg["model"] and path[0] not in allowed_model:
            raise ConfigError(f"--set: {path[0]!r} is not an argument of {algo_class(algo).__name__}"
                              f"{_suggest(path[0], allowed_model)}")
        for i, part in enumerate(path[:-1]):
            nxt = target.get(part)
            if nxt is None:
                nxt = target[part] = {}
            if not isinstance(nxt, dict):
                raise ConfigError(f"--set {item!r}: {'.'.join(path[:i + 1])!r} is {nxt!r}, not a mapping")
            target = nxt
        old = target.get(path[-1])
        target[path[-1]] = value if old is None else _like(key, value, old)
    return validate(cfg, source="--set")


def _like(key: str, value: Any, old: Any) -> Any:
    """``value`` checked against the type of the value it replaces (a number for a number, ...)."""
    if value is None:
        return value
    if isinstance(old, bool):
        return _check_type(key, value, bool, "--set")
    if isinstance(old, int):
        return _check_type(key, value, int, "--set")
    if isinstance(old, float):
        return _check_type(key, value, (int, float), "--set")
    for typ in (str, list, dict):
        if isinstance(old, typ) and not isinstance(value, typ):
            raise ConfigError(f"--set: {key!r} must be a {typ.__name__} like {old!r}, got {value!r}")
    return value


def _check_type(name: str, value: Any, typ, source: str) -> Any:
    if typ is list:
        if value is None:
            return []
        if not isinstance(value, list):
            raise ConfigError(f"{source}: {name!r} must be a list, got {value!r}")
        return value
    if typ is dict:
        if value is None:
            return {}
        if not isinstance(value, dict):
            raise ConfigError(f"{source}: {name!r} must be a mapping, got {value!r}")
        return value
    if typ is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{source}: {name!r} must be true or false, got {value!r}")
        return value
    if typ is int:
        if isinstance(value, float) and value.is_integer():
            value = int(value)
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{source}: {name!r} must be an integer, got {value!r}")
        return value
    if typ == (int, float):
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise ConfigError(f"{source}: {name!r} must be a finite number, got {value!r}")
        return float(value)
    if not isinstance(value, typ):
        raise ConfigError(f"{source}: {name!r} must be a {typ.__name__}, got {value!r}")
    return value


def validate(cfg: dict[str, Any], source: str = "config") -> dict[str, Any]:
    """Check types and ranges of the run keys and that ``model`` holds only arguments of the algorithm."""
    missing = [k for k in (*RUN_KEYS, "model") if k not in cfg]
    if missing:
        raise ConfigError(f"{source}: missing key(s) {missing}")
    for k, (typ, _) in RUN_KEYS.items():
        cfg[k] = _check_type(k, cfg[k], typ, source)
    for k, (typ, default, _) in OPTIONAL_KEYS.items():
        cfg[k] = _check_type(k, cfg.get(k, copy.deepcopy(default)), typ, source)
    unknown = sorted(set(cfg) - set(RUN_KEYS) - set(OPTIONAL_KEYS) - {"model"})
    if unknown:
        known = [*RUN_KEYS, *OPTIONAL_KEYS, "model"]
        raise ConfigError(f"{source}: unknown key {unknown[0]!r}{_suggest(unknown[0], known)}")
    _validate_optional(cfg, source)
    if cfg["algo"] not in ALGOS:
        raise ConfigError(f"{source}: 'algo' must be one of {list(ALGOS)}, got {cfg['algo']!r}")
    for k in ("total_timesteps", "n_envs", "max_episode_steps", "torch_threads", "eval_episodes"):
        if cfg[k] < 1:
            raise ConfigError(f"{source}: {k!r} must be >= 1, got {cfg[k]!r}")
    if cfg["clip_obs"] <= 0:
        raise ConfigError(f"{source}: 'clip_obs' must be > 0, got {cfg['clip_obs']!r}")
    if not 0 <= cfg["seed"] <= EVAL_SEED_BASE - cfg["n_envs"]:
        raise ConfigError(f"{source}: 'seed' must be in [0, {EVAL_SEED_BASE - cfg['n_envs']}] so that the training "
                          f"seeds seed..seed+n_envs-1 stay below the evaluation seeds ({EVAL_SEED_BASE}+), "
                          f"got {cfg['seed']!r}")
    if cfg["vec_env"] not in ("dummy", "subproc"):
        raise ConfigError(f"{source}: 'vec_env' must be 'dummy' or 'subproc', got {cfg['vec_env']!r}")
    model = _check_type("model", cfg["model"], dict, source)
    allowed = model_keys(cfg["algo"])
    bad = [k for k in model if k not in allowed]
    if bad:
        raise ConfigError(f"{source}: model key {bad[0]!r} is not an argument of "
                          f"{algo_class(cfg['algo']).__name__}{_suggest(bad[0], allowed)}")
    if "policy" not in model:
        raise ConfigError(f"{source}: model must name a 'policy' (e.g. MlpPolicy)")
    return cfg


def _validate_optional(cfg: dict[str, Any], source: str) -> None:
    """Check ``maps``, ``lagrangian`` and ``follow_set_reward`` (see :data:`OPTIONAL_KEYS`)."""
    from .lagrangian import LagrangianConfig
    maps = cfg["maps"]
    for i, m in enumerate(maps):
        if not isinstance(m, str) or not m:
            raise ConfigError(f"{source}: 'maps'[{i}] must be a map name or path, got {m!r}")
    if len(set(maps)) != len(maps):
        raise ConfigError(f"{source}: 'maps' must not repeat a map, got {maps!r}")
    if maps and cfg["map"] not in maps:
        raise ConfigError(f"{source}: 'map' must be one of 'maps' {maps!r} (it names the run), got {cfg['map']!r}")
    try:
        lag = LagrangianConfig.from_dict(cfg["lagrangian"], where=f"{source}: 'lagrangian'")
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    if lag.enabled and cfg["algo"] != "ppo":
        raise ConfigError(f"{source}: 'lagrangian'.enabled needs algo 'ppo' (on-policy), got algo {cfg['algo']!r}: "
                          f"an off-policy replay buffer would keep rewards shaped with old lambdas")
    cfg["lagrangian"] = lag.to_dict() if cfg["lagrangian"] else {}
    if cfg["follow_set_reward"] < 0:
        raise ConfigError(f"{source}: 'follow_set_reward' must be >= 0, got {cfg['follow_set_reward']!r}")
    if cfg["follow_set_reward"] > 0 and cfg["shield"]:
        raise ConfigError(f"{source}: 'follow_set_reward' = {cfg['follow_set_reward']!r} with shield: true: the shield "
                          f"adds the follow_set term already (shield_kwargs.follow_set_penalty)")


def run_name(cfg: dict[str, Any]) -> str:
    """``<algo>-<map>-<shield|noshield>-s<seed>`` (the map name made path-safe; ``<map>+<K-1>`` for K ``maps``)."""
    map_name = Path(str(cfg["map"])).stem.replace(":", "_") or "map"
    if len(cfg.get("maps") or []) > 1:
        map_name += f"+{len(cfg['maps']) - 1}"
    return f"{cfg['algo']}-{map_name}-{'shield' if cfg['shield'] else 'noshield'}-s{cfg['seed']}"
