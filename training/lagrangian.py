"""PPO-Lagrangian on stable-baselines3: a reward-shaping VecEnv wrapper and a dual-ascent callback.

The constrained problem max_π J_r(π) s.t. J_c(π) ≤ d (J_c the expected episodic cost, d the cost limit) is
solved through its Lagrangian min_{λ≥0} max_π J_r(π) − λ·(J_c(π) − d):

* the policy step is plain PPO on the shaped reward r − λ·c (c = ``info["cost"]``), done by
  :class:`LagrangianVecEnv` (the raw reward and cost stay in ``info["raw_reward"]`` / ``info["cost"]``);
* the dual step, after every rollout (:class:`LagrangianCallback`), is projected gradient ascent on λ:

      λ ← min(λ_max, max(0, λ + lr_λ · (Ĵ_c − d)))

  with Ĵ_c the mean episodic cost of the episodes that ended during the rollout (no update when none did).

This is the PPO-Lagrangian baseline of Ray, Achiam, Amodei (2019), *Benchmarking Safe Exploration in Deep
Reinforcement Learning* (Safety Gym), the one Safety-Gymnasium and OmniSafe report; Stooke, Achiam, Abbeel
(2020), *Responsive Safety in Reinforcement Learning by PID Lagrangian Methods*, add proportional and
derivative terms to this (integral-only) update — not implemented here.

**Order with VecNormalize** (``training.train.make_training_env``)::

    VecNormalize( LagrangianVecEnv( DummyVecEnv([Monitor(env), ...]) ) )

The shaping sits *inside* VecNormalize, so VecNormalize's return statistics and the reward PPO learns from
are those of r − λ·c: the cost term is normalized with the task reward, on the same scale, and λ keeps its
meaning in units of the raw reward. (Wrapped the other way round, λ would multiply a cost against an already
normalized reward whose scale drifts with the statistics.) Monitor, innermost, still records the raw return
in ``info["episode"]``, so ``metrics.csv`` returns are unshaped.

Off-policy algorithms (SAC) are not supported: their replay buffer would keep rewards shaped with old λ.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import logging
import math
from pathlib import Path
from typing import Any

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper

from followset.atomic import atomic_write_text

__all__ = ["LagrangianConfig", "LagrangianVecEnv", "LagrangianCallback", "dual_update", "find_lagrangian",
           "LAGRANGIAN_FILE"]

logger = logging.getLogger(__name__)

#: the per-update history of λ in a run folder
LAGRANGIAN_FILE = "lagrangian.csv"


@dataclasses.dataclass(frozen=True)
class LagrangianConfig:
    """Settings of PPO-Lagrangian (the ``lagrangian`` mapping of a run config, :mod:`training.config`).

    :param enabled: shape the reward and update λ (False: plain PPO).
    :param cost_limit: d, the allowed mean episodic cost (>= 0; 0: no violation allowed).
    :param lambda_lr: lr_λ, step of the dual ascent per rollout (> 0) [reward units per unit of cost].
    :param lambda_init: λ at the start (in [0, lambda_max]).
    :param lambda_max: cap of λ (> 0, finite): bounds the shaped reward.
    """

    enabled: bool = False
    cost_limit: float = 0.0
    lambda_lr: float = 1.0
    lambda_init: float = 0.0
    lambda_max: float = 100.0

    @classmethod
    def from_dict(cls, d: dict[str, Any] | None, where: str = "lagrangian") -> "LagrangianConfig":
        """The config of mapping ``d`` (None or {}: the defaults, disabled); ValueError naming ``where.key``."""
        d = dict(d or {})
        names = [f.name for f in dataclasses.fields(cls)]
        unknown = sorted(set(d) - set(names))
        if unknown:
            raise ValueError(f"{where}: unknown key {unknown[0]!r}; known: {names}")
        out: dict[str, Any] = {}
        for k, v in d.items():
            if k == "enabled":
                if not isinstance(v, bool):
                    raise ValueError(f"{where}.enabled must be true or false, got {v!r}")
                out[k] = v
                continue
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ValueError(f"{where}.{k} must be a finite number, got {v!r}")
            out[k] = float(v)
        cfg = cls(**out)
        if cfg.cost_limit < 0:
            raise ValueError(f"{where}.cost_limit must be >= 0, got {cfg.cost_limit!r}")
        if cfg.lambda_lr <= 0:
            raise ValueError(f"{where}.lambda_lr must be > 0, got {cfg.lambda_lr!r}")
        if cfg.lambda_max <= 0:
            raise ValueError(f"{where}.lambda_max must be > 0, got {cfg.lambda_max!r}")
        if not 0 <= cfg.lambda_init <= cfg.lambda_max:
            raise ValueError(f"{where}.lambda_init must be in [0, lambda_max = {cfg.lambda_max!r}], "
                             f"got {cfg.lambda_init!r}")
        return cfg

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def dual_update(lam: float, mean_cost: float, cost_limit: float, lr: float, lambda_max: float) -> float:
    """One projected dual-ascent step: min(lambda_max, max(0, lam + lr·(mean_cost − cost_limit)))."""
    if not math.isfinite(mean_cost):
        raise ValueError(f"dual_update: parameter 'mean_cost' must be finite, got {mean_cost!r}")
    return float(min(lambda_max, max(0.0, lam + lr * (mean_cost - cost_limit))))


class LagrangianVecEnv(VecEnvWrapper):
    """Replace each reward r by r − λ·c, c = ``info["cost"]`` (0 when absent); put VecNormalize *outside*.

    Every step's info gets ``raw_reward`` (r) and ``lagrangian_lambda`` (λ used); ``info["cost"]`` is kept.
    Finished episodes' costs are collected for :class:`LagrangianCallback` (:meth:`pop_episode_costs`).

    :param venv: the vectorized env (not normalized).
    :param lam: the initial λ (>= 0).
    """

    def __init__(self, venv: VecEnv, lam: float = 0.0):
        super().__init__(venv)
        self.lam = 0.0
        self.set_lambda(lam)
        self._ep_cost = np.zeros(self.num_envs)
        self._finished: list[float] = []

    def set_lambda(self, lam: float) -> None:
        """Use λ = ``lam`` from the next step on (a finite number >= 0)."""
        if isinstance(lam, bool) or not isinstance(lam, (int, float, np.floating)) or not math.isfinite(lam) \
                or lam < 0:
            raise ValueError(f"LagrangianVecEnv: parameter 'lam' must be a finite number >= 0, got {lam!r}")
        self.lam = float(lam)

    def pop_episode_costs(self) -> list[float]:
        """Episodic costs of the episodes that ended since the last call (and forget them)."""
        out, self._finished = self._finished, []
        return out

    def reset(self):
        self._ep_cost[:] = 0.0
        return self.venv.reset()

    def step_wait(self):
        obs, rewards, dones, infos = self.venv.step_wait()
        costs = np.array([float(info.get("cost", 0.0)) for info in infos])
        shaped = np.asarray(rewards, dtype=np.float64) - self.lam * costs
        self._ep_cost += costs
        for i, info in enumerate(infos):
            info["raw_reward"] = float(rewards[i])
            info["lagrangian_lambda"] = self.lam
            if dones[i]:
                self._finished.append(float(self._ep_cost[i]))
                self._ep_cost[i] = 0.0
        return obs, shaped.astype(np.asarray(rewards).dtype, copy=False), dones, infos


def find_lagrangian(venv) -> LagrangianVecEnv | None:
    """The :class:`LagrangianVecEnv` in a chain of VecEnv wrappers, or None."""
    v = venv
    while v is not None:
        if isinstance(v, LagrangianVecEnv):
            return v
        v = getattr(v, "venv", None)
    return None


class LagrangianCallback(BaseCallback):
    """Dual ascent on λ after every rollout; logs ``lagrangian/*`` to the SB3 logger (TensorBoard) and
    writes the history to ``csv_path`` (columns update, timestep, episodes, mean_cost, lambda), atomically.

    :param config: the :class:`LagrangianConfig` (``lambda_init`` must equal the wrapper's λ at the start).
    :param csv_path: the history file (``RUN/lagrangian.csv``); None: keep it in memory only.
    """

    def __init__(self, config: LagrangianConfig, csv_path: str | Path | None = None, verbose: int = 0):
        super().__init__(verbose)
        self.config = config
        self.csv_path = Path(csv_path) if csv_path is not None else None
        self.history: list[dict[str, Any]] = []
        self.wrapper: LagrangianVecEnv | None = None

    @property
    def lam(self) -> float:
        """The current λ."""
        return self.wrapper.lam if self.wrapper is not None else self.config.lambda_init

    def _on_training_start(self) -> None:
        self.wrapper = find_lagrangian(self.training_env)
        if self.wrapper is None:
            raise ValueError("LagrangianCallback: the training env has no LagrangianVecEnv (build it with "
                             "training.train.make_training_env and a config with lagrangian.enabled: true)")
        self.wrapper.pop_episode_costs()
        self.logger.record("lagrangian/lambda", self.wrapper.lam)

    def _on_step(self) -> bool:
        return True

    def _on_rollout_end(self) -> None:
        costs = self.wrapper.pop_episode_costs()
        cfg = self.config
        lam = self.wrapper.lam
        if costs:
            mean = float(np.mean(costs))
            lam = dual_update(lam, mean, cfg.cost_limit, cfg.lambda_lr, cfg.lambda_max)
            self.wrapper.set_lambda(lam)
            self.logger.record("lagrangian/ep_cost", mean)
        else:
            mean = float("nan")
        self.logger.record("lagrangian/lambda", lam)
        self.history.append({"update": len(self.history), "timestep": int(self.num_timesteps),
                             "episodes": len(costs), "mean_cost": mean, "lambda": lam})

    def _on_training_end(self) -> None:
        self.save()
        logger.info("PPO-Lagrangian: lambda %.4g after %d updates (cost limit %g)", self.lam, len(self.history),
                    self.config.cost_limit)

    def save(self) -> Path | None:
        """Write the history CSV (atomically); returns its path (None without one)."""
        if self.csv_path is None:
            return None
        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        w.writerow(["update", "timestep", "episodes", "mean_cost", "lambda"])
        for h in self.history:
            w.writerow([h["update"], h["timestep"], h["episodes"], repr(h["mean_cost"]), repr(h["lambda"])])
        return atomic_write_text(self.csv_path, buf.getvalue())
