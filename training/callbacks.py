"""SB3 callbacks: per-episode safety metrics (cost, violations, shield interventions) and a tqdm bar.

:class:`SafetyMetricsCallback` reads, at every step of every vectorized env,
``info["cost"]`` (a violation = a step with cost > 0), ``info["costs"]`` (per
channel), ``info["is_success"]`` and ``info["shield"]["intervened"]`` when the
env is shielded, and writes one CSV row per finished episode:

| column          | meaning                                                            |
|-----------------|--------------------------------------------------------------------|
| episode         | index of the episode in the order the episodes ended               |
| timestep        | ``model.num_timesteps`` when it ended (all envs together)          |
| env             | index of the vectorized env                                        |
| goal            | goal index of the episode (reset info ``goal_index``; -1 unknown)  |
| return          | undiscounted, unnormalized return (Monitor's ``info["episode"]``)   |
| length          | steps                                                              |
| success         | 1 if ``info["is_success"]`` on the last step                        |
| truncated       | 1 if the time limit ended it                                       |
| cost            | sum of ``info["cost"]``                                            |
| violations      | steps with ``info["cost"] > 0``                                     |
| interventions   | steps with ``info["shield"]["intervened"]``                         |
| unverified      | shielded steps with ``info["shield"]["verified"]`` False (0 unless the shield was built with ``proved_only=False`` or ``unverified=True``) |
| cost_<channel>  | sum of ``info["costs"][channel]`` (collision, hitch, workspace)     |

Nothing time-dependent goes into the file, so a rerun with the same seed writes
the same bytes. Totals are kept in :attr:`SafetyMetricsCallback.totals` and
recorded to the SB3 logger (TensorBoard) under ``safety/``.
"""

from __future__ import annotations

import csv
import logging
from pathlib import Path
from typing import Any

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.vec_env import VecEnvWrapper

__all__ = ["SafetyMetricsCallback", "TqdmCallback", "StepCounterCallback", "METRIC_COLUMNS", "COST_CHANNELS"]

logger = logging.getLogger(__name__)

#: the env's cost channels (``info["costs"]``), one CSV column each
COST_CHANNELS = ("collision", "hitch", "workspace")
METRIC_COLUMNS = ("episode", "timestep", "env", "goal", "return", "length", "success", "truncated", "cost", "violations",
                  "interventions", "unverified", *(f"cost_{c}" for c in COST_CHANNELS))


class SafetyMetricsCallback(BaseCallback):
    """Write one row per training episode to ``csv_path`` (see the module docstring).

    :param csv_path: the metrics CSV (overwritten).
    :param expect_shield: the env is meant to be shielded: warn once if an info has no ``"shield"``.
    """

    def __init__(self, csv_path: str | Path, expect_shield: bool = False, verbose: int = 0):
        super().__init__(verbose)
        self.csv_path = Path(csv_path)
        self.expect_shield = bool(expect_shield)
        self.totals: dict[str, Any] = {}
        self._file = None
        self._writer = None

    # ------------------------------------------------------------ SB3 hooks
    def _on_training_start(self) -> None:
        n = self.training_env.num_envs
        self._steps = np.zeros(n, int)
        self._cost = np.zeros(n)
        self._viol = np.zeros(n, int)
        self._interv = np.zeros(n, int)
        self._unver = np.zeros(n, int)
        self._chan = np.zeros((n, len(COST_CHANNELS)))
        self._base = self.training_env
        while isinstance(self._base, VecEnvWrapper):      # VecNormalize keeps its own (empty) reset_infos
            self._base = self._base.venv
        self._goal = [self._reset_goal(i) for i in range(n)]
        self.totals = {"episodes": 0, "steps": 0, "successes": 0, "violation_steps": 0, "violation_episodes": 0,
                       "interventions": 0, "unverified": 0, "cost": 0.0, "shield_seen": False}
        self._file = open(self.csv_path, "w", newline="")
        self._writer = csv.writer(self._file, lineterminator="\n")
        self._writer.writerow(METRIC_COLUMNS)
        self._warned = False

    def _on_step(self) -> bool:
        infos, dones = self.locals["infos"], self.locals["dones"]
        for i, info in enumerate(infos):
            self._steps[i] += 1
            cost = float(info.get("cost", 0.0))
            self._cost[i] += cost
            self._viol[i] += cost > 0
            costs = info.get("costs") or {}
            for j, c in enumerate(COST_CHANNELS):
                self._chan[i, j] += float(costs.get(c, 0.0))
            sh = info.get("shield")
            if sh is not None:
                self.totals["shield_seen"] = True
                self._interv[i] += bool(sh.get("intervened", False))
                self._unver[i] += not sh.get("verified", False)
            elif self.expect_shield and not self._warned:
                logger.warning("shielded run, but info has no 'shield' entry: interventions are not measured")
                self._warned = True
            if dones[i]:
                self._end_episode(i, info)
        return True

    def _on_rollout_end(self) -> None:
        t = self.totals
        self.logger.record("safety/violation_steps_total", t["violation_steps"])
        self.logger.record("safety/interventions_total", t["interventions"])
        self.logger.record("safety/unverified_total", t["unverified"])
        self.logger.record("safety/episodes_total", t["episodes"])

    def _on_training_end(self) -> None:
        self.close()
        t = self.totals
        logger.info("training episodes %d: success %d, violations %d steps in %d episodes, shield interventions "
                    "%d of %d steps (%d not verified)", t["episodes"], t["successes"], t["violation_steps"],
                    t["violation_episodes"], t["interventions"], t["steps"], t["unverified"])

    # ------------------------------------------------------------ helpers
    def _reset_goal(self, i: int) -> int:
        infos = getattr(self._base, "reset_infos", None)
        info = infos[i] if infos is not None and i < len(infos) else {}
        return int(info.get("goal_index", -1)) if isinstance(info, dict) else -1

    def _end_episode(self, i: int, info: dict) -> None:
        ep = info.get("episode") or {}
        length = int(ep.get("l", self._steps[i]))
        ret = float(ep.get("r", np.nan))
        success = bool(info.get("is_success", False))
        truncated = bool(info.get("TimeLimit.truncated", False))
        row = [self.totals["episodes"], self.num_timesteps, i, self._goal[i], ret, length, int(success), int(truncated),
               float(self._cost[i]), int(self._viol[i]), int(self._interv[i]), int(self._unver[i]),
               *map(float, self._chan[i])]
        self._writer.writerow(row)
        t = self.totals
        t["episodes"] += 1
        t["steps"] += length
        t["successes"] += int(success)
        t["violation_steps"] += int(self._viol[i])
        t["violation_episodes"] += int(self._viol[i] > 0)
        t["interventions"] += int(self._interv[i])
        t["unverified"] += int(self._unver[i])
        t["cost"] += float(self._cost[i])
        self.logger.record_mean("safety/ep_cost", float(self._cost[i]))
        self.logger.record_mean("safety/ep_interventions", int(self._interv[i]))
        self.logger.record_mean("safety/ep_success", float(success))
        self._goal[i] = self._reset_goal(i)               # the env was reset already (auto-reset)
        self._steps[i] = self._viol[i] = self._interv[i] = self._unver[i] = 0
        self._cost[i] = 0.0
        self._chan[i] = 0.0

    def close(self) -> None:
        """Flush and close the CSV (also done at the end of training)."""
        if self._file is not None:
            self._file.close()
            self._file = self._writer = None


class TqdmCallback(BaseCallback):
    """A plain tqdm progress bar, used when SB3's own bar (tqdm + rich) is unavailable."""

    def _on_training_start(self) -> None:
        from tqdm.auto import tqdm
        self.pbar = tqdm(total=self.locals["total_timesteps"] - self.model.num_timesteps, unit="step",
                         desc="training")

    def _on_step(self) -> bool:
        self.pbar.update(self.training_env.num_envs)
        return True

    def _on_training_end(self) -> None:
        self.pbar.close()


class StepCounterCallback(BaseCallback):
    """Add the env steps to ``counter.value`` (a ``multiprocessing.Value``): progress of a run in
    another process (:mod:`training.demo`). Draws no random numbers."""

    def __init__(self, counter):
        super().__init__()
        self.counter = counter

    def _on_step(self) -> bool:
        self.counter.value += self.training_env.num_envs
        return True
