"""Pieces shared by training, evaluation and the demo: env factory, seeds, provenance, logging."""

from __future__ import annotations

import logging
import platform
import subprocess
import sys
from pathlib import Path
from typing import Any, Sequence

import gymnasium as gym
import yaml

from followset.atomic import atomic_write_text

import trailer_env  # noqa: F401  (registers TankTrailer-v0)

__all__ = ["ENV_ID", "EVAL_SEED_BASE", "REPO_ROOT", "algo_class", "make_env", "make_config_env", "git_info", "versions",
           "setup_logging", "write_yaml", "read_yaml", "tensorboard_available"]

logger = logging.getLogger(__name__)

ENV_ID = "TankTrailer-v0"
REPO_ROOT = Path(__file__).resolve().parents[1]

#: evaluation episode k is reset with seed EVAL_SEED_BASE + k; training seeds (seed .. seed + n_envs - 1,
#: one per vectorized env) must stay below it, so the two sets are disjoint by construction
EVAL_SEED_BASE = 1_000_000


def algo_class(algo: str):
    """The stable-baselines3 class of ``algo`` (``"ppo"`` or ``"sac"``)."""
    from stable_baselines3 import PPO, SAC
    classes = {"ppo": PPO, "sac": SAC}
    try:
        return classes[algo]
    except KeyError:
        raise ValueError(f"parameter 'algo' must be one of {sorted(classes)}, got {algo!r}") from None


def make_env(map: str, action_mode: str = "flat", max_episode_steps: int = 600, shield: bool = False,
             env_kwargs: dict[str, Any] | None = None, render_mode: str | None = None,
             shield_kwargs: dict[str, Any] | None = None, follow_set_reward: float = 0.0,
             maps: Sequence[str] | None = None) -> gym.Env:
    """``gym.make("TankTrailer-v0", ...)``, shielded by ``trailer_env.shield.FollowSetShield`` if ``shield``.

    ``shield=True`` builds or loads the map's certificate (cached, see
    :func:`followset.certificate.cached_certificate`); ``shield_kwargs`` are fields of
    ``trailer_env.config.ShieldConfig`` (ignored without the shield). ``follow_set_reward`` > 0 wraps the
    env in :class:`trailer_env.reward_wrappers.FollowSetReward` with that penalty (the follow-set reward
    term without the shield; its certificate comes through the same trusted path). ``maps`` (two or more):
    a :class:`training.multimap.MultiMapEnv` of one such env per map, a map per episode (``map`` is then
    ignored). A module-level function so that ``functools.partial(make_env, ...)`` pickles for
    ``SubprocVecEnv``.
    """
    if maps is not None and len(maps) > 1:
        from .multimap import MultiMapEnv
        envs = [make_env(m, action_mode, max_episode_steps, shield, env_kwargs, render_mode, shield_kwargs,
                         follow_set_reward) for m in maps]
        return MultiMapEnv(envs, list(maps))
    if maps:
        map = maps[0]
    kwargs = dict(env_kwargs or {})
    kwargs.update(map=map, action_mode=action_mode)
    if render_mode is not None:
        kwargs["render_mode"] = render_mode
    if shield:
        kwargs["shield"] = dict(shield_kwargs) if shield_kwargs else True
    try:
        env = gym.make(ENV_ID, max_episode_steps=int(max_episode_steps), **kwargs)
    except TypeError as exc:
        if shield and "shield" in str(exc):
            raise RuntimeError(f"parameter 'shield': this trailer_env does not accept shield=True "
                               f"(trailer_env.shield.FollowSetShield missing?): {exc}") from exc
        raise ValueError(f"parameter 'env_kwargs': TankTrailer-v0 rejected {kwargs}: {exc}") from exc
    if follow_set_reward:
        from trailer_env.reward_wrappers import FollowSetReward
        env = FollowSetReward(env, penalty=float(follow_set_reward))
    return env


def make_config_env(cfg: dict[str, Any], render_mode: str | None = None, shield: bool | None = None,
                    max_episode_steps: int | None = None, maps: Sequence[str] | None = None) -> gym.Env:
    """The env of a run config (:func:`make_env` with its map(s), action mode, limits, shield, reward terms).

    ``shield``, ``max_episode_steps`` and ``maps`` replace the config's when given (evaluation). A shielded
    env gets no :class:`~trailer_env.reward_wrappers.FollowSetReward` (the shield adds that term itself).
    """
    shield = cfg["shield"] if shield is None else bool(shield)
    return make_env(cfg["map"], cfg["action_mode"],
                    cfg["max_episode_steps"] if max_episode_steps is None else max_episode_steps,
                    shield, cfg["env_kwargs"], render_mode,
                    cfg["shield_kwargs"], 0.0 if shield else cfg.get("follow_set_reward", 0.0),
                    cfg.get("maps") or None if maps is None else maps)


def _git(*args: str) -> str:
    return subprocess.run(["git", "-C", str(REPO_ROOT), *args], capture_output=True, text=True, check=True,
                          timeout=30).stdout.strip()


def git_info() -> dict[str, Any]:
    """Revision of the code that ran: ``revision`` (HEAD), ``dirty`` (tracked files modified),
    ``untracked`` (number of untracked, non-ignored files); ``"unknown"`` outside a git checkout."""
    try:
        rev = _git("rev-parse", "HEAD")
        changed = [ln for ln in _git("status", "--porcelain").splitlines() if ln]
    except (OSError, subprocess.SubprocessError) as exc:
        logger.warning("git revision unknown (%s)", exc)
        return {"revision": "unknown", "dirty": None, "untracked": None}
    untracked = [ln for ln in changed if ln.startswith("??")]
    return {"revision": rev, "dirty": len(changed) > len(untracked), "untracked": len(untracked)}


def versions() -> dict[str, str]:
    """Versions of the interpreter and of the libraries a run's result depends on."""
    import numpy
    import stable_baselines3
    import torch
    return {"python": sys.version.split()[0], "platform": platform.platform(), "numpy": str(numpy.__version__),
            "torch": str(torch.__version__), "stable_baselines3": str(stable_baselines3.__version__),
            "gymnasium": str(gym.__version__)}


def tensorboard_available() -> bool:
    """True when torch's TensorBoard writer can be imported (the ``tensorboard`` package)."""
    try:
        from torch.utils.tensorboard import SummaryWriter  # noqa: F401
    except ImportError:
        return False
    return True


def setup_logging(level: int | str = logging.INFO) -> None:
    """Log to stderr with timestamps (no-op if the root logger is already configured)."""
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s",
                        datefmt="%H:%M:%S")


def write_yaml(path: Path, data: dict) -> Path:
    """``data`` as block-style YAML (keys in the given order) at ``path``, written atomically."""
    return atomic_write_text(path, yaml.safe_dump(data, sort_keys=False, default_flow_style=False))


def read_yaml(path: Path) -> dict:
    """A YAML mapping from ``path``; ValueError naming the file if it is not one."""
    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        raise ValueError(f"{path}: invalid YAML: {exc}") from None
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a YAML mapping, got {type(data).__name__}")
    return data
