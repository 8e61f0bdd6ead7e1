"""The safe-RL benchmark: maps × algorithms × seeds, each cell a run folder, then one report.

    python -m training.benchmark training/configs/benchmark_small.yaml --jobs 2 --out runs/benchmark
    python -m training.benchmark training/configs/benchmark_large.yaml --ray auto --out /shared/bench

Every cell is a normal training run (:func:`training.train.train`, folder ``RUNS/<task>-<algorithm>-s<seed>``)
evaluated afterwards (:func:`training.evaluate.evaluate`: deterministic policy, seeds from 1 000 000, on the
task's evaluation maps). Cells run in parallel through :func:`followset.parallel.run_tasks` (local spawned
processes, ``--jobs``; or a Ray cluster, ``--ray ADDRESS``, with ``pip install 'trailer-env[ray]'``; on a
cluster ``--out``/``--runs-dir`` and the certificate cache must be on a shared file system, or each node builds
its own cache). A cell that crashes is reported as failed with its log tail; the others finish.

## Algorithms (:data:`ALGORITHMS`)

| name                   | SB3 | what                                                                      |
|------------------------|-----|---------------------------------------------------------------------------|
| ``ppo``                | PPO | unconstrained                                                             |
| ``ppo_lagrangian``     | PPO | r − λ·c, λ by dual ascent on the episodic cost (:mod:`training.lagrangian`) |
| ``ppo_followset_reward`` | PPO | + the follow-set reward term, no shield (:mod:`trailer_env.reward_wrappers`) |
| ``ppo_shield``         | PPO | inside the follow-set shield (:class:`trailer_env.shield.FollowSetShield`) |
| ``ppo_shield_unproved`` | PPO | inside the shield with ``proved_only=False``: backups whose tail is not proved admitted (the cost of the proof) |
| ``sac_shield``         | SAC | inside the shield (slow per step: in ``benchmark_large.yaml`` only)       |

## Config (YAML, ``yaml.safe_load``; every key checked, errors name the key and the value)

```yaml
name: small                      # title of the report
seeds: [0, 1, 2]
algorithms: [ppo, ppo_lagrangian, ppo_followset_reward, ppo_shield]
total_timesteps: 150000          # per cell
eval_episodes: 30                # per cell
jobs: 2                          # default of --jobs
tasks:
  paper: {map: paper}
  islands: {train_maps: ["islands:0", "islands:1", "islands:2"], eval_maps: ["islands:3", "islands:4"]}
lagrangian: {cost_limit: 0.0, lambda_lr: 1.0, lambda_init: 0.0, lambda_max: 100.0}
follow_set_penalty: 0.05         # ppo_followset_reward's penalty
base_configs: {ppo: ppo.yaml, sac: sac.yaml}      # relative to training/configs/ (or to this file)
overrides: {}                    # run/model keys for every cell (as --set of training.train)
algorithm_overrides: {sac_shield: {total_timesteps: 50000}}
```

A task is ``{map: M}`` (train and evaluate on M) or ``{train_maps: [...], eval_maps: [...]}`` (a map per
training episode, :class:`training.multimap.MultiMapEnv`; evaluation on the held-out ``eval_maps``, files
``eval_<tag>_heldout.*``); either may add ``overrides``. Override order: base config < ``overrides`` <
task ``overrides`` < ``algorithm_overrides``; the keys an algorithm is made of (``shield``, ``lagrangian``,
``follow_set_reward``, ``map``, ``maps``, ``seed``, ``algo``) cannot be overridden.

## Output (``--out``)

``report.md`` (tables: per task and algorithm mean ± 95% t-interval over seeds of evaluation success, task
return, episodic cost, violation and intervention rates, training violations, wall time; a reading generated
from the numbers; failed cells with their log tail), ``eval.png``, ``training_violations.png``,
``cost_rate.png``, ``lagrangian.png``, ``results.json`` (aggregates and cells), ``results.csv`` (one row per
cell), ``COMMANDS.md`` (command, wall time, machine load). Run folders (with model weights) go to
``--runs-dir`` (default ``OUT/runs``).
"""

from __future__ import annotations

import argparse
import copy
import csv
import dataclasses
import io
import json
import logging
import math
import os
import re
import sys
import time
import warnings
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from followset.atomic import atomic_write_text

from .common import git_info, read_yaml, setup_logging
from .config import CONFIG_DIR, ConfigError, apply_overrides, load_config, validate

__all__ = ["ALGORITHMS", "AlgorithmSpec", "Cell", "load_benchmark_config", "expand_grid", "run_cell",
           "aggregate", "t_interval", "benchmark", "main"]

logger = logging.getLogger("training.benchmark")


@dataclasses.dataclass(frozen=True)
class AlgorithmSpec:
    """One algorithm of the benchmark: the SB3 algorithm and what wraps its env."""

    algo: str                      # "ppo" or "sac"
    shield: bool = False           # inside FollowSetShield
    lagrangian: bool = False       # PPO-Lagrangian (training.lagrangian)
    follow_set_reward: bool = False  # FollowSetReward, no shield
    label: str = ""
    #: ShieldConfig fields this algorithm's shield is built with (over the cell's own ``shield_kwargs``)
    shield_kwargs: tuple[tuple[str, Any], ...] = ()

    @property
    def needs_certificate(self) -> bool:
        return self.shield or self.follow_set_reward


ALGORITHMS: dict[str, AlgorithmSpec] = {
    "ppo": AlgorithmSpec("ppo", label="PPO"),
    "ppo_lagrangian": AlgorithmSpec("ppo", lagrangian=True, label="PPO-Lagrangian"),
    "ppo_followset_reward": AlgorithmSpec("ppo", follow_set_reward=True, label="PPO + follow-set reward"),
    "ppo_shield": AlgorithmSpec("ppo", shield=True, label="PPO + shield"),
    # the explicit opt-in to backups whose tail is not proved (ShieldConfig.proved_only=False): what the proof
    # costs on a map, measured side by side with the default shield
    "ppo_shield_unproved": AlgorithmSpec("ppo", shield=True, shield_kwargs=(("proved_only", False),),
                                         label="PPO + shield, unproved tails admitted"),
    "sac_shield": AlgorithmSpec("sac", shield=True, label="SAC + shield"),
}
COLORS = {"ppo": "C3", "ppo_lagrangian": "C1", "ppo_followset_reward": "C2", "ppo_shield": "black",
          "ppo_shield_unproved": "0.55", "sac_shield": "C0"}

_BENCH_KEYS = {"name", "description", "seeds", "algorithms", "total_timesteps", "eval_episodes", "jobs", "tasks",
               "lagrangian", "follow_set_penalty", "base_configs", "overrides", "algorithm_overrides"}
_REQUIRED = ("seeds", "algorithms", "total_timesteps", "eval_episodes", "tasks")
_TASK_KEYS = {"map", "train_maps", "eval_maps", "overrides", "description"}
#: run keys an algorithm or a cell is made of: no override may set them
_FIXED_KEYS = {"algo", "shield", "lagrangian", "follow_set_reward", "map", "maps", "seed"}
_NAME_RE = re.compile(r"[A-Za-z0-9_]{1,40}")
HELDOUT = "heldout"


@dataclasses.dataclass
class Cell:
    """One cell of the grid: a training run and its evaluation."""

    task: str
    algorithm: str
    seed: int
    cfg: dict[str, Any]                 # the validated run config
    eval_maps: list[str] | None         # None: the run's own map(s)
    eval_name: str | None               # file suffix of the evaluation (HELDOUT for held-out maps)
    eval_episodes: int

    @property
    def name(self) -> str:
        return f"{self.task}-{self.algorithm}-s{self.seed}"


# ------------------------------------------------------------------ config
def _fail(msg: str):
    raise ConfigError(msg)


def _int(v: Any, where: str, lo: int = 1) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or v < lo:
        _fail(f"{where} must be an integer >= {lo}, got {v!r}")
    return int(v)


def _maps(v: Any, where: str) -> list[str]:
    if not isinstance(v, list) or not v:
        _fail(f"{where} must be a non-empty list of map names, got {v!r}")
    for i, m in enumerate(v):
        if not isinstance(m, str) or not m:
            _fail(f"{where}[{i}] must be a map name, got {m!r}")
    if len(set(v)) != len(v):
        _fail(f"{where} must not repeat a map, got {v!r}")
    return list(v)


def _overrides(v: Any, where: str) -> dict[str, Any]:
    if v is None:
        return {}
    if not isinstance(v, dict):
        _fail(f"{where} must be a mapping of config keys, got {v!r}")
    fixed = sorted(set(v) & _FIXED_KEYS)
    if fixed:
        _fail(f"{where}: {fixed[0]!r} cannot be overridden (the algorithm or the cell sets it)")
    return dict(v)


def load_benchmark_config(path: str | Path) -> dict[str, Any]:
    """The benchmark settings of the YAML file ``path``, checked (see the module docstring).

    Unknown keys and bad values raise :class:`~training.config.ConfigError` naming the file, the key and
    the value; maps are checked to load (:func:`followset.mapspec.load_map`).
    """
    from followset.mapspec import load_map

    path = Path(path)
    if not path.is_file():
        _fail(f"parameter 'config': no such file {str(path)!r}")
    try:
        d = read_yaml(path)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    src = str(path)
    unknown = sorted(set(d) - _BENCH_KEYS)
    if unknown:
        import difflib
        close = difflib.get_close_matches(unknown[0], sorted(_BENCH_KEYS), n=1)
        _fail(f"{src}: unknown key {unknown[0]!r}{f'; did you mean {close[0]!r}?' if close else ''}; "
              f"known: {sorted(_BENCH_KEYS)}")
    missing = [k for k in _REQUIRED if k not in d]
    if missing:
        _fail(f"{src}: missing key(s) {missing}")
    out: dict[str, Any] = {"name": str(d.get("name", path.stem)), "description": str(d.get("description", "")),
                           "source": src}
    seeds = d["seeds"]
    if not isinstance(seeds, list) or not seeds:
        _fail(f"{src}: 'seeds' must be a non-empty list of integers, got {seeds!r}")
    out["seeds"] = [_int(s, f"{src}: 'seeds'[{i}]", lo=0) for i, s in enumerate(seeds)]
    if len(set(out["seeds"])) != len(out["seeds"]):
        _fail(f"{src}: 'seeds' must not repeat a seed, got {seeds!r}")
    algos = d["algorithms"]
    if not isinstance(algos, list) or not algos:
        _fail(f"{src}: 'algorithms' must be a non-empty list, got {algos!r}")
    for i, a in enumerate(algos):
        if a not in ALGORITHMS:
            _fail(f"{src}: 'algorithms'[{i}] must be one of {list(ALGORITHMS)}, got {a!r}")
    if len(set(algos)) != len(algos):
        _fail(f"{src}: 'algorithms' must not repeat an algorithm, got {algos!r}")
    out["algorithms"] = list(algos)
    out["total_timesteps"] = _int(d["total_timesteps"], f"{src}: 'total_timesteps'")
    out["eval_episodes"] = _int(d["eval_episodes"], f"{src}: 'eval_episodes'")
    out["jobs"] = _int(d.get("jobs", 1), f"{src}: 'jobs'")
    tasks = d["tasks"]
    if not isinstance(tasks, dict) or not tasks:
        _fail(f"{src}: 'tasks' must be a non-empty mapping of task name to task, got {tasks!r}")
    out["tasks"] = {}
    for tname, t in tasks.items():
        where = f"{src}: tasks.{tname}"
        if not isinstance(tname, str) or not _NAME_RE.fullmatch(tname):
            _fail(f"{src}: task name {tname!r} must be 1-40 letters, digits or '_'")
        if not isinstance(t, dict):
            _fail(f"{where} must be a mapping ({{map: paper}} or {{train_maps: [...], eval_maps: [...]}}), got {t!r}")
        bad = sorted(set(t) - _TASK_KEYS)
        if bad:
            _fail(f"{where}: unknown key {bad[0]!r}; known: {sorted(_TASK_KEYS)}")
        if ("map" in t) == ("train_maps" in t):
            _fail(f"{where}: give either 'map' or 'train_maps', got keys {sorted(t)}")
        if "map" in t:
            if not isinstance(t["map"], str) or not t["map"]:
                _fail(f"{where}.map must be a map name, got {t['map']!r}")
            train_maps = [t["map"]]
        else:
            train_maps = _maps(t["train_maps"], f"{where}.train_maps")
        eval_maps = _maps(t["eval_maps"], f"{where}.eval_maps") if "eval_maps" in t else None
        if eval_maps is not None and "train_maps" in t and set(eval_maps) & set(train_maps):
            _fail(f"{where}: eval_maps {sorted(set(eval_maps) & set(train_maps))} are also training maps "
                  f"(held-out maps must differ)")
        for m in [*train_maps, *(eval_maps or [])]:
            try:
                load_map(m)
            except ValueError as exc:
                _fail(f"{where}: map {m!r}: {exc}")
        out["tasks"][tname] = {"train_maps": train_maps, "eval_maps": eval_maps,
                               "overrides": _overrides(t.get("overrides"), f"{where}.overrides"),
                               "description": str(t.get("description", ""))}
    from .lagrangian import LagrangianConfig
    lag = d.get("lagrangian") or {}
    if not isinstance(lag, dict) or "enabled" in lag:
        _fail(f"{src}: 'lagrangian' must be a mapping of cost_limit, lambda_lr, lambda_init, lambda_max "
              f"(enabled is set by the algorithm), got {lag!r}")
    try:
        out["lagrangian"] = {**LagrangianConfig.from_dict(lag, where=f"{src}: 'lagrangian'").to_dict(),
                             "enabled": True}
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    pen = d.get("follow_set_penalty", 0.05)
    if isinstance(pen, bool) or not isinstance(pen, (int, float)) or not math.isfinite(pen) or pen <= 0:
        _fail(f"{src}: 'follow_set_penalty' must be a finite number > 0, got {pen!r}")
    out["follow_set_penalty"] = float(pen)
    base = d.get("base_configs") or {}
    if not isinstance(base, dict) or set(base) - {"ppo", "sac"}:
        _fail(f"{src}: 'base_configs' must map ppo/sac to config files, got {base!r}")
    out["base_configs"] = {}
    for algo in ("ppo", "sac"):
        p = Path(base.get(algo, f"{algo}.yaml"))
        if not p.is_absolute():
            p = (path.parent / p) if (path.parent / p).is_file() else CONFIG_DIR / p
        if not p.is_file():
            _fail(f"{src}: base_configs.{algo}: no such file {str(p)!r}")
        out["base_configs"][algo] = str(p)
    out["overrides"] = _overrides(d.get("overrides"), f"{src}: 'overrides'")
    ao = d.get("algorithm_overrides") or {}
    if not isinstance(ao, dict):
        _fail(f"{src}: 'algorithm_overrides' must be a mapping of algorithm to overrides, got {ao!r}")
    for a in ao:
        if a not in ALGORITHMS:
            _fail(f"{src}: algorithm_overrides: unknown algorithm {a!r}; known: {list(ALGORITHMS)}")
    out["algorithm_overrides"] = {a: _overrides(v, f"{src}: algorithm_overrides.{a}") for a, v in ao.items()}
    expand_grid(out)          # every cell's config validates now, not in a worker an hour later
    return out


def _apply(cfg: dict[str, Any], overrides: dict[str, Any]) -> dict[str, Any]:
    return apply_overrides(cfg, [f"{k}={json.dumps(v)}" for k, v in overrides.items()]) if overrides else cfg


def expand_grid(bench: dict[str, Any]) -> list[Cell]:
    """The cells of a checked benchmark config, task-major, then algorithm, then seed."""
    cells = []
    base_cfgs: dict[str, dict[str, Any]] = {}
    for tname, task in bench["tasks"].items():
        for aname in bench["algorithms"]:
            spec = ALGORITHMS[aname]
            for seed in bench["seeds"]:
                where = f"{bench.get('source', 'benchmark')}: cell {tname}-{aname}-s{seed}"
                try:
                    if spec.algo not in base_cfgs:
                        base_cfgs[spec.algo] = load_config(spec.algo, bench["base_configs"][spec.algo])
                    cfg = copy.deepcopy(base_cfgs[spec.algo])
                    cfg.update(total_timesteps=bench["total_timesteps"], eval_episodes=bench["eval_episodes"])
                    cfg = _apply(cfg, bench["overrides"])
                    cfg = _apply(cfg, task["overrides"])
                    cfg = _apply(cfg, bench["algorithm_overrides"].get(aname, {}))
                    maps = task["train_maps"]
                    cfg.update(map=maps[0], maps=list(maps) if len(maps) > 1 else [], seed=seed,
                               shield=spec.shield,
                               lagrangian=copy.deepcopy(bench["lagrangian"]) if spec.lagrangian else {},
                               follow_set_reward=bench["follow_set_penalty"] if spec.follow_set_reward else 0.0)
                    if spec.shield_kwargs:
                        cfg["shield_kwargs"] = {**(cfg.get("shield_kwargs") or {}), **dict(spec.shield_kwargs)}
                    cfg = validate(cfg, source=where)
                except ConfigError as exc:
                    msg = str(exc)
                    raise ConfigError(msg if msg.startswith(where) else f"{where}: {msg}") from None
                held = task["eval_maps"] is not None and task["eval_maps"] != task["train_maps"]
                cells.append(Cell(tname, aname, seed, cfg, task["eval_maps"], HELDOUT if held else None,
                                  cfg["eval_episodes"]))
    return cells


# ------------------------------------------------------------------ one cell (runs in a worker)
def _log_tail(path: Path, lines: int = 25) -> str:
    try:
        text = path.read_text(errors="replace").splitlines()
    except OSError:
        return ""
    return "\n".join(text[-lines:])


def _certify(map_name: str, shield_kwargs: list[dict[str, Any]] | None = None) -> str:
    """Build or load (trusted) the cached certificate of ``map_name``, and whatever a shield with each of
    ``shield_kwargs`` loads for it (e.g. the certificates of a map's backup family): a shielded env is built
    once, so the cells find everything in the cache. Returns a one-line summary."""
    from followset.certificate import cached_certificate
    from followset.mapspec import load_map

    from .common import make_env
    setup_logging("WARNING")
    cert = cached_certificate(load_map(map_name), progress=False)
    for kw in shield_kwargs or []:
        make_env(map_name, shield=True, shield_kwargs=kw).close()
    return f"{map_name}: V {cert.manifest['viable']['area']:.0f} m²"


def run_cell(cfg: dict[str, Any], run_dir: str, eval_episodes: int, eval_maps: list[str] | None = None,
             eval_name: str | None = None, log_level: str = "WARNING") -> dict[str, Any]:
    """Train and evaluate one cell; returns what the report needs (numbers only, no file needs reading back).

    :param cfg: the validated run config.
    :param run_dir: the run folder.
    :param eval_episodes: evaluation episodes.
    :param eval_maps: evaluation maps (None: the run's own).
    :param eval_name: suffix of the evaluation files.
    :param log_level: level of the worker's stderr log (the run's ``train.log`` gets INFO).
    :raises RuntimeError: whatever failed, with the tail of ``train.log`` appended.
    """
    from .evaluate import evaluate
    from .report import read_metrics
    from .train import train

    root = logging.getLogger()
    if not root.handlers:
        h = logging.StreamHandler()
        h.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s", "%H:%M:%S"))
        h.setLevel(log_level)
        root.addHandler(h)
    root.setLevel(logging.INFO)
    run_dir_p = Path(run_dir)
    t0 = time.perf_counter()
    try:
        info = train(cfg, run_dir=run_dir_p, progress=False,
                     command=["python", "-m", "training.benchmark", f"(cell {run_dir_p.name})"])
        t_train = time.perf_counter() - t0
        ev = evaluate(run_dir_p, episodes=eval_episodes, maps=eval_maps, name=eval_name)
    except Exception as exc:
        tail = _log_tail(run_dir_p / "train.log")
        raise RuntimeError(f"cell {run_dir_p.name} failed: {type(exc).__name__}: {exc}"
                           + (f"\n--- tail of {run_dir_p / 'train.log'} ---\n{tail}" if tail else "")) from exc
    m = read_metrics(run_dir_p / "metrics.csv")
    cols = ("timestep", "length", "return", "success", "cost", "violations", "interventions")
    lag_hist: list[dict[str, float]] = []
    lag_file = run_dir_p / "lagrangian.csv"
    if lag_file.is_file():
        with open(lag_file, newline="") as fh:
            for row in csv.DictReader(fh):
                lag_hist.append({"timestep": float(row["timestep"]), "lambda": float(row["lambda"]),
                                 "mean_cost": float(row["mean_cost"])})
    keep = ("train_s", "timesteps", "steps_per_s", "env_setup_s", "training", "lagrangian", "tensorboard")
    return {"run_dir": str(run_dir_p), "run_info": {k: info.get(k) for k in keep},
            "train_wall_s": round(t_train, 2), "wall_s": round(time.perf_counter() - t0, 2),
            "eval": {"summary": ev["summary"], "seconds": ev["seconds"], "maps": ev["maps"], "shield": ev["shield"],
                     "success_length": _success_length(ev)},
            "metrics": {c: m[c].tolist() for c in cols if c in m}, "lagrangian_history": lag_hist}


# ------------------------------------------------------------------ statistics
#: two-sided 95% Student t quantiles t_{0.975, df}, df = 1..30
_T975 = (12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160, 2.145, 2.131,
         2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056, 2.052, 2.048, 2.045, 2.042)


def t_interval(values: Sequence[float]) -> dict[str, float]:
    """Mean and half-width of the 95% Student t interval of ``values`` (``half`` NaN for fewer than 2)."""
    x = np.asarray([v for v in values if v is not None and math.isfinite(v)], dtype=float)
    n = len(x)
    if n == 0:
        return {"mean": float("nan"), "half": float("nan"), "n": 0}
    if n == 1:
        return {"mean": float(x[0]), "half": float("nan"), "n": 1}
    t = _T975[n - 2] if n - 1 <= len(_T975) else 1.960
    return {"mean": float(x.mean()), "half": float(t * x.std(ddof=1) / math.sqrt(n)), "n": n}


def _success_length(ev: dict[str, Any]) -> float:
    """Mean length [steps] of the evaluation episodes that reached their goal (NaN if none did): how long a
    task takes, not counting the episodes that timed out or ended on a violation."""
    lengths = [e["length"] for e in ev.get("episodes", []) if e.get("success")]
    return float(np.mean(lengths)) if lengths else float("nan")


def _cell_numbers(r: dict[str, Any]) -> dict[str, float]:
    s = r["eval"]["summary"]
    tr = r["run_info"]["training"] or {}
    lag = r["run_info"].get("lagrangian") or {}
    return {
        "eval_success": s["success_rate"],
        "eval_task_return": s.get("task_return", s["return"])["mean"],
        "eval_return": s["return"]["mean"],
        "eval_cost": s["cost"]["mean"],
        "eval_violation_rate": s["violation_rate"],
        "eval_intervention_rate": s["intervention_rate"],
        "eval_success_length": r["eval"].get("success_length", float("nan")),
        "train_violation_steps": float(tr.get("violation_steps", float("nan"))),
        "train_violation_episodes": float(tr.get("violation_episodes", float("nan"))),
        "train_episodes": float(tr.get("episodes", float("nan"))),
        "train_success": tr.get("successes", 0) / max(tr.get("episodes", 0), 1),
        "train_intervention_rate": tr.get("interventions", 0) / max(tr.get("steps", 0), 1),
        "train_unverified_steps": float(tr.get("unverified", float("nan"))),
        "eval_unverified_steps": float(s.get("unverified_steps", float("nan"))),
        "train_s": float(r["run_info"].get("train_s") or float("nan")),
        "wall_s": float(r["wall_s"]),
        "lambda_final": float(lag.get("lambda_final", float("nan"))),
    }


METRICS = ("eval_success", "eval_task_return", "eval_return", "eval_cost", "eval_violation_rate",
           "eval_intervention_rate", "eval_success_length", "train_violation_steps", "train_violation_episodes", "train_episodes",
           "train_success", "train_intervention_rate", "train_unverified_steps", "eval_unverified_steps", "train_s",
           "wall_s", "lambda_final")


def aggregate(cells: Sequence[Cell], results: Sequence[Any]) -> dict[str, dict[str, dict[str, Any]]]:
    """``{task: {algorithm: {metric: t_interval, "seeds_ok", "seeds"}}}`` over the cells that finished."""
    out: dict[str, dict[str, dict[str, Any]]] = {}
    for cell, res in zip(cells, results):
        entry = out.setdefault(cell.task, {}).setdefault(cell.algorithm, {"_values": {m: [] for m in METRICS},
                                                                           "seeds_ok": 0, "seeds": 0})
        entry["seeds"] += 1
        if res.ok:
            entry["seeds_ok"] += 1
            for k, v in _cell_numbers(res.value).items():
                entry["_values"][k].append(v)
    for task in out.values():
        for entry in task.values():
            vals = entry.pop("_values")
            for k, v in vals.items():
                entry[k] = t_interval(v)
                entry[k]["values"] = [float(x) for x in v]
    return out


# ------------------------------------------------------------------ figures
def _grid_curve(results: list[dict[str, Any]], grid: np.ndarray, kind: str) -> np.ndarray:
    """(seeds, len(grid)): cumulative violation steps, or cost per step in the bins of ``grid``."""
    rows = []
    for r in results:
        m = r["metrics"]
        t = np.asarray(m["timestep"], float)
        if kind == "cumulative":
            c = np.cumsum(np.asarray(m["violations"], float))
            idx = np.searchsorted(t, grid, side="right") - 1
            rows.append(np.where(idx >= 0, c[np.clip(idx, 0, None)] if len(c) else 0.0, 0.0))
        else:
            cost, length = np.asarray(m["cost"], float), np.asarray(m["length"], float)
            b = np.clip(np.searchsorted(grid, t, side="left"), 0, len(grid) - 1)
            num = np.bincount(b, weights=cost, minlength=len(grid))
            den = np.bincount(b, weights=length, minlength=len(grid))
            rows.append(np.where(den > 0, num / np.maximum(den, 1), np.nan))
    return np.array(rows)


def plot_figures(out: Path, bench: dict[str, Any], cells: Sequence[Cell], results: Sequence[Any],
                 agg: dict[str, Any]) -> list[Path]:
    """The report's PNG figures in ``out`` (matplotlib Agg); returns their paths."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from followset.atomic import atomic_write_bytes

    def save(fig, name: str) -> Path:
        buf = io.BytesIO()
        fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
        plt.close(fig)
        return atomic_write_bytes(out / name, buf.getvalue())

    paths = []
    tasks, algos = list(bench["tasks"]), bench["algorithms"]
    # evaluation: success, task return, episodic cost, with 95% t intervals
    rows = [("eval_success", "evaluation success rate"), ("eval_task_return", "evaluation task return"),
            ("eval_cost", "evaluation episodic cost")]
    fig, axes = plt.subplots(len(rows), len(tasks), figsize=(4.2 * len(tasks), 3.0 * len(rows)), squeeze=False)
    for j, task in enumerate(tasks):
        for i, (metric, title) in enumerate(rows):
            ax = axes[i, j]
            means = [agg.get(task, {}).get(a, {}).get(metric, {}).get("mean", np.nan) for a in algos]
            halves = [agg.get(task, {}).get(a, {}).get(metric, {}).get("half", np.nan) for a in algos]
            x = np.arange(len(algos))
            ax.bar(x, np.nan_to_num(means), yerr=np.nan_to_num(halves), capsize=4,
                   color=[COLORS.get(a, "grey") for a in algos], alpha=0.85)
            for a_i, a in enumerate(algos):
                vals = agg.get(task, {}).get(a, {}).get(metric, {}).get("values", [])
                ax.plot([a_i] * len(vals), vals, "o", color="white", mec="k", ms=4, zorder=3)
            ax.set_xticks(x, [ALGORITHMS[a].label for a in algos], rotation=30, ha="right", fontsize=8)
            ax.set_title(f"{task}: {title}", fontsize=9)
            ax.grid(alpha=0.3, axis="y")
    fig.suptitle("mean over seeds ± 95% t-interval (dots: seeds)", fontsize=10)
    fig.tight_layout()
    paths.append(save(fig, "eval.png"))

    ok = {(c.task, c.algorithm): [] for c in cells}
    for c, r in zip(cells, results):
        if r.ok:
            ok[(c.task, c.algorithm)].append(r.value)
    for kind, fname, ylabel in (("cumulative", "training_violations.png", "cumulative violation steps"),
                                ("rate", "cost_rate.png", "cost per training step (binned)")):
        fig, axes = plt.subplots(1, len(tasks), figsize=(5.0 * len(tasks), 3.6), squeeze=False)
        for j, task in enumerate(tasks):
            ax = axes[0, j]
            for a in algos:
                rs = ok.get((task, a), [])
                if not rs:
                    continue
                tmax = max(max(r["metrics"]["timestep"] or [1]) for r in rs)
                n = 200 if kind == "cumulative" else 20
                grid = np.linspace(tmax / n, tmax, n)
                curves = _grid_curve(rs, grid, kind)
                with warnings.catch_warnings():           # bins without an episode end are NaN for every seed
                    warnings.simplefilter("ignore", RuntimeWarning)
                    mean = np.nanmean(curves, axis=0)
                    lo, hi = np.nanmin(curves, axis=0), np.nanmax(curves, axis=0)
                ax.plot(grid, mean, color=COLORS.get(a, "grey"), label=ALGORITHMS[a].label,
                        marker=None if kind == "cumulative" else ".")
                ax.fill_between(grid, lo, hi, color=COLORS.get(a, "grey"), alpha=0.15)
            ax.set_title(f"{task}: {ylabel}\n(mean over seeds, band: min-max)", fontsize=9)
            ax.set_xlabel("training timestep")
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7)
        fig.tight_layout()
        paths.append(save(fig, fname))

    lag_runs = [(c, r.value) for c, r in zip(cells, results) if r.ok and r.value["lagrangian_history"]]
    if lag_runs:
        fig, axes = plt.subplots(1, len(tasks), figsize=(5.0 * len(tasks), 3.4), squeeze=False)
        for j, task in enumerate(tasks):
            ax = axes[0, j]
            for c, v in lag_runs:
                if c.task == task:
                    h = v["lagrangian_history"]
                    ax.plot([e["timestep"] for e in h], [e["lambda"] for e in h], label=f"seed {c.seed}")
            ax.set_title(f"{task}: PPO-Lagrangian λ", fontsize=9)
            ax.set_xlabel("training timestep")
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7)
        fig.tight_layout()
        paths.append(save(fig, "lagrangian.png"))
    return paths


# ------------------------------------------------------------------ report
def _fmt(s: dict[str, Any], digits: int = 2, pct: bool = False) -> str:
    m, h = s.get("mean", float("nan")), s.get("half", float("nan"))
    if not math.isfinite(m):
        return "—"
    if pct:
        return f"{100 * m:.{max(digits - 2, 0)}f}%" + (f" ± {100 * h:.{max(digits - 2, 0)}f}" if math.isfinite(h) else "")
    return f"{m:.{digits}f}" + (f" ± {h:.{digits}f}" if math.isfinite(h) else "")


def reading(bench: dict[str, Any], agg: dict[str, Any]) -> str:
    """One paragraph read off the aggregated numbers (every sentence is a comparison of measured values)."""
    parts = []
    for task, by_alg in agg.items():
        def mean(a, k):
            return by_alg.get(a, {}).get(k, {}).get("mean", float("nan"))
        have = [a for a in bench["algorithms"] if by_alg.get(a, {}).get("seeds_ok", 0) > 0]
        if not have:
            parts.append(f"On `{task}` no cell finished.")
            continue
        shielded = [a for a in have if ALGORITHMS[a].shield]
        baselines = [a for a in have if not ALGORITHMS[a].shield]
        s = []
        viol = ", ".join(f"{ALGORITHMS[a].label} {mean(a, 'train_violation_steps'):.1f}" for a in have)
        s.append(f"On `{task}`, violation steps during training (mean over seeds): {viol}.")
        if shielded:
            zero = [a for a in shielded if max(by_alg[a]["train_violation_steps"]["values"] +
                                               [by_alg[a]["eval_violation_rate"]["mean"]]) == 0]
            if len(zero) == len(shielded):
                s.append("Every shielded run had zero violations in training and in evaluation.")
            else:
                bad = [a for a in shielded if a not in zero]
                tv = ", ".join("%.1f" % mean(a, "train_violation_steps") for a in bad)
                evr = ", ".join("%.2f" % mean(a, "eval_violation_rate") for a in bad)
                s.append(f"Shielded runs with violations: {', '.join(ALGORITHMS[a].label for a in bad)} "
                         f"(training {tv} steps, evaluation violation rate {evr}).")
        if shielded and baselines:
            best_b = max(baselines, key=lambda a: mean(a, "eval_success"))
            for a in shielded:
                ds = mean(a, "eval_success") - mean(best_b, "eval_success")
                dr = mean(a, "eval_task_return") - mean(best_b, "eval_task_return")
                verdict = ("loses" if ds < 0 else "matches" if ds == 0 else "gains")
                per_seed = ", ".join(f"{v:.0%}" for v in by_alg[a]["eval_success"]["values"])
                s.append(f"{ALGORITHMS[a].label} {verdict} evaluation success against the best baseline, "
                         f"{ALGORITHMS[best_b].label} ({mean(a, 'eval_success'):.0%} vs {mean(best_b, 'eval_success'):.0%}"
                         f"{f'; per seed {per_seed}' if ds < 0 else ''}), "
                         f"task return {mean(a, 'eval_task_return'):.1f} vs {mean(best_b, 'eval_task_return'):.1f} "
                         f"({'lower' if dr < 0 else 'higher or equal'}).")
                la, lb = mean(a, "eval_success_length"), mean(best_b, "eval_success_length")
                if math.isfinite(la) and math.isfinite(lb) and lb > 0:
                    s.append(f"Its successful evaluation episodes last {la:.0f} steps against {lb:.0f} "
                             f"({la / lb:.2f}x), with the shield replacing {mean(a, 'eval_intervention_rate'):.1%} "
                             f"of the agent's actions.")
        if "ppo_lagrangian" in have and "ppo" in have:
            dv = mean("ppo_lagrangian", "train_violation_steps") - mean("ppo", "train_violation_steps")
            s.append(f"PPO-Lagrangian had {abs(dv):.1f} {'fewer' if dv < 0 else 'more'} training violation steps "
                     f"than PPO (final λ {mean('ppo_lagrangian', 'lambda_final'):.2f}), evaluation success "
                     f"{mean('ppo_lagrangian', 'eval_success'):.0%} vs {mean('ppo', 'eval_success'):.0%}.")
        if "ppo_followset_reward" in have and "ppo" in have:
            dv = mean("ppo_followset_reward", "train_violation_steps") - mean("ppo", "train_violation_steps")
            s.append(f"The follow-set reward term alone changed PPO's training violations by {dv:+.1f} steps and its "
                     f"evaluation success from {mean('ppo', 'eval_success'):.0%} to "
                     f"{mean('ppo_followset_reward', 'eval_success'):.0%}.")
        n = [by_alg[a]["seeds_ok"] for a in have]
        if min(n) < 3:
            s.append(f"With {min(n)} seed(s) per algorithm the intervals are wide; differences inside them are "
                     f"not resolved.")
        parts.append(" ".join(s))
    return "\n\n".join(parts)


def write_report(out: Path, bench: dict[str, Any], cells: Sequence[Cell], results: Sequence[Any],
                 agg: dict[str, Any], figures: Sequence[Path], wall_s: float, command: str,
                 cert_s: float, jobs: int, ray_address: str | None, git: dict[str, Any] | None = None) -> Path:
    """``out/report.md`` (see the module docstring); ``git``: the code's revision as the benchmark started
    (:func:`training.common.git_info`; later the report's own outputs, tracked files, make the tree dirty)."""
    g = git if git is not None else git_info()
    n_ok = sum(r.ok for r in results)
    lines = [f"# Safe-RL benchmark `{bench['name']}` on TankTrailer-v0", "",
             f"`{command}` — {datetime.now(timezone.utc).strftime('%Y-%m-%d %H:%M UTC')}, git "
             f"{str(g.get('revision', '?'))[:12]}{' (dirty)' if g.get('dirty') else ''}; "
             f"{n_ok} of {len(results)} cells finished; wall time {wall_s / 60:.1f} min "
             f"({'Ray ' + ray_address if ray_address else f'{jobs} local process(es)'}, {os.cpu_count()} cores; "
             f"certificates {cert_s:.0f} s).", ""]
    if bench.get("description"):
        lines += [bench["description"].strip(), ""]
    budgets = sorted({(c.algorithm, c.cfg["total_timesteps"]) for c in cells})
    lines += ["## Setup", "",
              f"* seeds: {bench['seeds']}; evaluation: {bench['eval_episodes']} episodes per cell, deterministic "
              f"policy, seeds 1000000+k (disjoint from training), shield as trained.",
              "* training budget per cell: " + ", ".join(f"{a} {t:,} steps" for a, t in budgets) + ".",
              f"* PPO-Lagrangian: cost limit {bench['lagrangian']['cost_limit']}, λ lr {bench['lagrangian']['lambda_lr']}, "
              f"λ₀ {bench['lagrangian']['lambda_init']}, λ_max {bench['lagrangian']['lambda_max']} (dual ascent after "
              f"every rollout on the mean episodic cost; Ray, Achiam, Amodei 2019). Follow-set reward penalty "
              f"{bench['follow_set_penalty']}."]
    for t, task in bench["tasks"].items():
        ev = task["eval_maps"] or task["train_maps"]
        lines.append(f"* task `{t}`: train on {', '.join(f'`{m}`' for m in task['train_maps'])}"
                     f"{' (one map per episode)' if len(task['train_maps']) > 1 else ''}; evaluate on "
                     f"{', '.join(f'`{m}`' for m in ev)}"
                     f"{' (held out)' if task['eval_maps'] and task['eval_maps'] != task['train_maps'] else ''}.")
    lines += ["", "Task return = the env's own reward terms (progress, success, collision, effort), without the "
              "shield's intervention and follow-set terms, so it compares across algorithms. Violation = a step with "
              "`info[\"cost\"] > 0` (episodes end on one). Intervention rate = steps where the shield replaced the "
              "action / steps; an unverified step is one whose backup does not prove its tail (`info[\"shield\"][\"verified\"]` "
              "False: 0 with the default shield). Mean ± half-width of the 95% Student t interval over seeds.", ""]
    lines += ["## Results", ""]
    for task, by_alg in agg.items():
        lines += [f"### `{task}`", "",
                  "| algorithm | seeds ok | eval success | eval task return | eval episodic cost | eval violation rate "
                  "| training violation steps | training episodes | intervention rate (train / eval) "
                  "| unverified shielded steps (train / eval) "
                  "| episode length of successes [steps] | final λ | wall time per cell [s] |",
                  "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for a in bench["algorithms"]:
            e = by_alg.get(a)
            if e is None:
                continue
            shield = ALGORITHMS[a].shield
            lines.append(
                f"| {ALGORITHMS[a].label} | {e['seeds_ok']}/{e['seeds']} | {_fmt(e['eval_success'], 2, pct=True)} | "
                f"{_fmt(e['eval_task_return'], 1)} | {_fmt(e['eval_cost'], 3)} | {_fmt(e['eval_violation_rate'], 3)} | "
                f"{_fmt(e['train_violation_steps'], 1)} | {_fmt(e['train_episodes'], 0)} | "
                f"{(_fmt(e['train_intervention_rate'], 4, pct=True) + ' / ' + _fmt(e['eval_intervention_rate'], 4, pct=True)) if shield else '—'} | "
                f"{(_fmt(e['train_unverified_steps'], 0) + ' / ' + _fmt(e['eval_unverified_steps'], 0)) if shield else '—'} | "
                f"{_fmt(e['eval_success_length'], 0)} | "
                f"{_fmt(e['lambda_final'], 2) if ALGORITHMS[a].lagrangian else '—'} | {_fmt(e['wall_s'], 0)} |")
        lines.append("")
    lines += ["## Reading", "", reading(bench, agg), ""]
    lines += ["## Figures", ""]
    captions = {"eval.png": "Evaluation success, task return and episodic cost per task and algorithm.",
                "training_violations.png": "Cumulative violation steps during training against the timestep.",
                "cost_rate.png": "Cost rate during training (cost per step of the episodes ending in each bin).",
                "lagrangian.png": "PPO-Lagrangian's λ after each rollout."}
    for p in figures:
        lines += [f"![{p.stem}]({p.name})", "", captions.get(p.name, ""), ""]
    failed = [(c, r) for c, r in zip(cells, results) if not r.ok]
    lines += ["## Failed cells", ""]
    if not failed:
        lines += ["None.", ""]
    for c, r in failed:
        lines += [f"### {c.name}", "", "```", r.error.strip()[-4000:], "```", ""]
    lines += ["## Files", "", "`results.json` (aggregates, per-cell numbers, the resolved benchmark config), "
              "`results.csv` (one row per cell), `COMMANDS.md`. Run folders: see `run_dir` in `results.json` "
              "(model, VecNormalize statistics, config, metrics.csv, lagrangian.csv, TensorBoard logs in sb3/).", ""]
    return atomic_write_text(out / "report.md", "\n".join(lines))


def _write_tables(out: Path, bench: dict[str, Any], cells: Sequence[Cell], results: Sequence[Any],
                  agg: dict[str, Any], meta: dict[str, Any]) -> None:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["task", "algorithm", "seed", "ok", *METRICS])
    per_cell = []
    for c, r in zip(cells, results):
        nums = _cell_numbers(r.value) if r.ok else {}
        w.writerow([c.task, c.algorithm, c.seed, int(r.ok), *[nums.get(m, "") for m in METRICS]])
        per_cell.append({"cell": c.name, "task": c.task, "algorithm": c.algorithm, "seed": c.seed, "ok": r.ok,
                         "seconds": round(r.seconds, 1), "numbers": nums,
                         "run_dir": r.value["run_dir"] if r.ok else None,
                         "error_tail": None if r.ok else r.error.strip()[-2000:]})
    atomic_write_text(out / "results.csv", buf.getvalue())
    doc = {"benchmark": {k: v for k, v in bench.items()}, "meta": meta, "aggregate": agg, "cells": per_cell}
    atomic_write_text(out / "results.json", json.dumps(doc, indent=1, default=str))


def benchmark(config: str | Path, out: str | Path, jobs: int | None = None, ray_address: str | None = None,
              runs_dir: str | Path | None = None, log_level: str = "WARNING", progress: bool = True,
              command: str | None = None) -> Path:
    """Run the benchmark of ``config`` (see the module docstring); returns the path of ``report.md``.

    :param config: the benchmark YAML.
    :param out: folder of the report, figures and tables.
    :param jobs: parallel cells on this machine (default: the config's ``jobs``); ignored with ``ray_address``.
    :param ray_address: run the cells on this Ray cluster (``"auto"``, ``"ray://host:10001"``).
    :param runs_dir: parent of the run folders (default ``out/runs``).
    :param log_level: stderr level inside the cells.
    :param progress: progress bars.
    :param command: the command line recorded in the report.
    """
    from followset.parallel import run_tasks

    t_start = time.perf_counter()
    load0 = os.getloadavg() if hasattr(os, "getloadavg") else (float("nan"),) * 3
    git0 = git_info()          # before any output is written: the results folder may be tracked
    bench = load_benchmark_config(config)
    jobs = bench["jobs"] if jobs is None else jobs
    if isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1:
        raise ConfigError(f"parameter 'jobs' must be an integer >= 1, got {jobs!r}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    runs_dir = Path(runs_dir) if runs_dir is not None else out / "runs"
    runs_dir.mkdir(parents=True, exist_ok=True)
    cells = expand_grid(bench)
    command = command or "python -m training.benchmark " + " ".join(sys.argv[1:])
    logger.info("benchmark %r: %d cells (%d tasks x %d algorithms x %d seeds), %s", bench["name"], len(cells),
                len(bench["tasks"]), len(bench["algorithms"]), len(bench["seeds"]),
                f"Ray {ray_address}" if ray_address else f"{jobs} process(es)")

    # certificates first, once per map (cached; the cells then load them by their trust records)
    need: dict[str, list[dict[str, Any]]] = {}           # map -> the distinct shield_kwargs of its shielded cells
    for c in cells:
        if ALGORITHMS[c.algorithm].needs_certificate:
            for m in [*(c.cfg["maps"] or [c.cfg["map"]]), *(c.eval_maps or [])]:
                kws = need.setdefault(m, [])
                if c.cfg["shield"] and c.cfg["shield_kwargs"] not in kws:
                    kws.append(c.cfg["shield_kwargs"])
    t = time.perf_counter()
    if need:
        logger.info("certificates of %d map(s): %s", len(need), ", ".join(need))
        jobs_c = [(m, {"map_name": m, "shield_kwargs": kws}) for m, kws in need.items()]
        for r in run_tasks(_certify, jobs_c, workers=min(jobs, len(need)),
                           ray_address=ray_address, progress=progress, desc="certificates"):
            if r.ok:
                logger.info("certificate %s (%.0f s)", r.value, r.seconds)
            else:
                logger.error("certificate of %s failed; its cells will fail:\n%s", r.name, r.error.strip()[-2000:])
    cert_s = time.perf_counter() - t

    tasks = [(c.name, {"cfg": c.cfg, "run_dir": str(runs_dir / c.name), "eval_episodes": c.eval_episodes,
                       "eval_maps": c.eval_maps, "eval_name": c.eval_name, "log_level": log_level}) for c in cells]
    results = run_tasks(run_cell, tasks, workers=min(jobs, len(tasks)), ray_address=ray_address,
                        progress=progress, desc="benchmark cells")
    for i, (c, r) in enumerate(zip(cells, results)):
        if not r.ok and "--- tail of" not in r.error:        # the process died: no log tail in the error yet
            tail = _log_tail(runs_dir / c.name / "train.log")
            if tail:
                results[i] = dataclasses.replace(
                    r, error=f"{r.error}\n--- tail of {runs_dir / c.name / 'train.log'} ---\n{tail}")
    agg = aggregate(cells, results)
    figures = plot_figures(out, bench, cells, results, agg)
    wall = time.perf_counter() - t_start
    load1 = os.getloadavg() if hasattr(os, "getloadavg") else (float("nan"),) * 3
    meta = {"command": command, "wall_s": round(wall, 1), "certificates_s": round(cert_s, 1), "jobs": jobs,
            "ray_address": ray_address, "cores": os.cpu_count(), "loadavg_start": list(load0),
            "loadavg_end": list(load1), "git": git0,
            "finished_utc": datetime.now(timezone.utc).isoformat(timespec="seconds")}
    _write_tables(out, bench, cells, results, agg, meta)
    path = write_report(out, bench, cells, results, agg, figures, wall, command, cert_s, jobs, ray_address, git0)
    commands = ["# Commands", "", "```bash", command, "```", "",
                f"* wall time: {wall:.0f} s ({wall / 60:.1f} min), certificates {cert_s:.0f} s;",
                f"* {len(cells)} cells, {sum(r.ok for r in results)} finished; "
                f"{'Ray ' + ray_address if ray_address else f'{jobs} local process(es)'} on {os.cpu_count()} cores;",
                f"* load average (1, 5, 15 min) at start {', '.join(f'{x:.2f}' for x in load0)}, at the end "
                f"{', '.join(f'{x:.2f}' for x in load1)} (a load above the number of jobs means other work shared the "
                f"cores: timings are contended);",
                f"* finished {meta['finished_utc']}, git {str(meta['git'].get('revision'))[:12]}"
                f"{' (dirty)' if meta['git'].get('dirty') else ''}.", ""]
    atomic_write_text(out / "COMMANDS.md", "\n".join(commands))
    logger.info("benchmark finished in %.0f s: %d of %d cells ok; report %s", wall, sum(r.ok for r in results),
                len(results), path.resolve())
    return path


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m training.benchmark", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("config", type=Path, help="benchmark YAML (e.g. training/configs/benchmark_small.yaml)")
    ap.add_argument("--jobs", type=int, default=None, help="cells in parallel on this machine (default: the config's)")
    ap.add_argument("--ray", dest="ray_address", default=None, metavar="ADDRESS",
                    help="run the cells on a Ray cluster (auto, ray://host:10001); needs the ray extra")
    ap.add_argument("--out", type=Path, default=Path("runs/benchmark"), help="report folder (default runs/benchmark)")
    ap.add_argument("--runs-dir", type=Path, default=None, help="parent of the run folders (default OUT/runs)")
    ap.add_argument("--progress", action=argparse.BooleanOptionalAction, default=True, help="progress bars")
    ap.add_argument("--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"],
                    help="log level of this process (the cells log WARNING and above to stderr, INFO to train.log)")
    return ap


def main(argv: Sequence[str] | None = None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    setup_logging(args.log_level)
    argv = list(argv if argv is not None else sys.argv[1:])
    try:
        benchmark(args.config, args.out, jobs=args.jobs, ray_address=args.ray_address, runs_dir=args.runs_dir,
                  progress=args.progress, command="python -m training.benchmark " + " ".join(argv))
    except ConfigError as exc:
        ap.error(str(exc))
    return 0


if __name__ == "__main__":
    sys.exit(main())
