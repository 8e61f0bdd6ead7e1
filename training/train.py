"""Train a stable-baselines3 agent on TankTrailer-v0, shielded or not, into its own run folder.

    python -m training.train --algo ppo --map harbor --shield --steps 200000 --seed 0
    python -m training.train --algo sac --set learning_starts=1000 batch_size=128 --no-progress

Hyperparameters come from ``training/configs/<algo>.yaml`` (or ``--config``), then
``--set key=value`` (see :mod:`training.config`), then the explicit flags (``--map``,
``--shield``, ``--steps``, ``--seed``), which win. The envs are ``make_vec_env``
(``DummyVecEnv`` by default) under ``VecNormalize``. A run folder
(``runs/<algo>-<map>-<shield|noshield>-s<seed>/`` unless ``--run-dir``) gets:

* ``model.zip`` and ``vecnormalize.npz`` (the normalization statistics the policy needs, plain arrays:
  read back with :func:`training.runfolder.load_model` / :func:`~training.runfolder.load_vecnormalize`,
  which never unpickle);
* ``config.yaml`` — the resolved config (rerun it with ``--config RUN/config.yaml``);
* ``run_info.yaml`` — git revision and dirty flag, command, library versions, wall time,
  training totals (episodes, violations, interventions);
* ``metrics.csv`` — one row per training episode (:mod:`training.callbacks`);
* ``lagrangian.csv`` — with ``lagrangian.enabled`` (PPO-Lagrangian, :mod:`training.lagrangian`): λ and the
  mean episodic cost after every rollout (λ is also logged as ``lagrangian/lambda``; final value in
  ``run_info.yaml``);
* ``sb3/progress.csv`` (SB3's own log) and TensorBoard events there if ``tensorboard`` is installed;
* ``train.log``.

Reproducible: torch runs single-threaded (``torch_threads``), deterministic algorithms, and
Python, numpy, torch, the envs (env i is reset with seed + i) and the action spaces are
seeded, so a rerun with the same config and seed writes the same ``metrics.csv``.
"""

from __future__ import annotations

import argparse
import copy
import functools
import importlib.util
import logging
import shutil
import sys
import time
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Sequence

from .common import algo_class, git_info, make_config_env, setup_logging, tensorboard_available, versions, write_yaml
from .config import ALGOS, ConfigError, apply_overrides, load_config, run_name, validate
from .runfolder import CONFIG_FILE, LEGACY_VECNORM_FILE, MODEL_FILE, VECNORM_FILE, save_model, save_vecnormalize

__all__ = ["train", "make_training_env", "main"]

logger = logging.getLogger("training.train")

#: files of an earlier run in the same folder that a new run replaces
_STALE = (MODEL_FILE, VECNORM_FILE, LEGACY_VECNORM_FILE, "metrics.csv", "run_info.yaml", CONFIG_FILE, "train.log",
          "lagrangian.csv")
_STALE_GLOBS = ("eval_*.json", "eval_*.md", "eval_*.npz")
_STALE_DIRS = ("sb3", "videos")


def make_training_env(cfg: dict[str, Any]):
    """The vectorized, normalized training env of ``cfg``.

    ``VecNormalize(LagrangianVecEnv(make_vec_env(Monitor(env))))`` with PPO-Lagrangian
    (``lagrangian.enabled``), else ``VecNormalize(make_vec_env(...))``. The Lagrangian shaping r − λ·c sits
    *inside* VecNormalize on purpose: the reward statistics and the normalized reward PPO learns from are
    those of the shaped reward, and λ is in units of the raw reward (:mod:`training.lagrangian`). The env is
    :func:`training.common.make_config_env` (map or maps, shield, follow-set reward term).
    """
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecNormalize

    from .lagrangian import LagrangianConfig, LagrangianVecEnv
    factory = functools.partial(make_config_env, cfg)
    vec_cls = SubprocVecEnv if cfg["vec_env"] == "subproc" else DummyVecEnv
    venv = make_vec_env(factory, n_envs=cfg["n_envs"], seed=cfg["seed"], vec_env_cls=vec_cls)
    lag = LagrangianConfig.from_dict(cfg.get("lagrangian"))
    if lag.enabled:
        venv = LagrangianVecEnv(venv, lam=lag.lambda_init)     # 1. shape r - lambda*c on raw rewards ...
    # 2. ... then normalize the shaped reward (VecNormalize outside, see training.lagrangian)
    return VecNormalize(venv, norm_obs=cfg["norm_obs"], norm_reward=cfg["norm_reward"], clip_obs=cfg["clip_obs"],
                        gamma=float(cfg["model"].get("gamma", 0.99)))


def _seed_everything(cfg: dict[str, Any]) -> None:
    import torch
    from stable_baselines3.common.utils import set_random_seed
    torch.set_num_threads(cfg["torch_threads"])
    torch.use_deterministic_algorithms(True)
    set_random_seed(cfg["seed"])


def _clear_stale(run_dir: Path) -> None:
    old = [run_dir / f for f in _STALE if (run_dir / f).exists()]
    old += [p for g in _STALE_GLOBS for p in run_dir.glob(g)]
    old_dirs = [run_dir / d for d in _STALE_DIRS if (run_dir / d).is_dir()]
    if old or old_dirs:
        logger.warning("run folder %s holds an earlier run: replacing its %d file(s) and %d folder(s)", run_dir,
                       len(old), len(old_dirs))
    for p in old:
        p.unlink()
    for d in old_dirs:
        shutil.rmtree(d)


def _progress_callback(progress: bool):
    """(use SB3's progress bar, fallback callback or None)."""
    if not progress:
        return False, None
    if importlib.util.find_spec("rich") is not None and importlib.util.find_spec("tqdm") is not None:
        return True, None
    from .callbacks import TqdmCallback
    logger.info("SB3's progress bar needs tqdm and rich (pip install rich); using a plain tqdm bar")
    return False, TqdmCallback()


def train(cfg: dict[str, Any], run_dir: str | Path | None = None, runs_dir: str | Path = "runs",
          progress: bool = True, command: Sequence[str] | None = None,
          callbacks: Sequence[Any] = ()) -> dict[str, Any]:
    """Train ``cfg`` (a validated config, see :mod:`training.config`) and write its run folder.

    :param cfg: the resolved config (algo, map, shield, total_timesteps, seed, ..., model).
    :param run_dir: the run folder; default ``runs_dir / run_name(cfg)``. Files of an earlier
        run there are replaced.
    :param runs_dir: parent of the default run folder.
    :param progress: show a progress bar.
    :param command: the command line recorded in ``run_info.yaml`` (default ``sys.argv``).
    :param callbacks: further SB3 callbacks (they must not draw random numbers, or the run
        would differ from one without them).
    :returns: the ``run_info`` mapping, with ``run_dir``.
    """
    from stable_baselines3.common.logger import configure

    from .callbacks import SafetyMetricsCallback
    from .lagrangian import LAGRANGIAN_FILE, LagrangianCallback, LagrangianConfig

    cfg = validate(copy.deepcopy(dict(cfg)), source="train(cfg)")
    run_dir = Path(run_dir) if run_dir is not None else Path(runs_dir) / run_name(cfg)
    run_dir.mkdir(parents=True, exist_ok=True)
    _clear_stale(run_dir)
    handler = logging.FileHandler(run_dir / "train.log")
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    logging.getLogger().addHandler(handler)
    try:
        write_yaml(run_dir / CONFIG_FILE, cfg)
        info: dict[str, Any] = {
            "run_name": run_dir.name, "status": "running", "git": git_info(),
            "command": list(command if command is not None else sys.argv),
            "started_utc": datetime.now(timezone.utc).isoformat(timespec="seconds"), "versions": versions(),
        }
        write_yaml(run_dir / "run_info.yaml", info)
        if info["git"]["dirty"]:
            logger.warning("the working tree has uncommitted changes (git %s, dirty): recorded in run_info.yaml",
                           info["git"]["revision"][:12])
        logger.info("run %s: %s on %r, shield %s, %d steps, seed %d, %d envs", run_dir, cfg["algo"].upper(),
                    cfg["map"], cfg["shield"], cfg["total_timesteps"], cfg["seed"], cfg["n_envs"])

        _seed_everything(cfg)
        t_env = time.perf_counter()
        venv = make_training_env(cfg)
        info["env_setup_s"] = round(time.perf_counter() - t_env, 3)
        try:
            model_kwargs = copy.deepcopy(cfg["model"])   # SB3 edits policy_kwargs in place
            policy = model_kwargs.pop("policy")
            try:
                model = algo_class(cfg["algo"])(policy, venv, seed=cfg["seed"], device="cpu", verbose=0,
                                                **model_kwargs)
            except (TypeError, ValueError, AssertionError) as exc:
                raise ConfigError(f"model: {algo_class(cfg['algo']).__name__} rejected {cfg['model']}: {exc}") \
                    from exc
            formats = ["csv"]
            info["tensorboard"] = tensorboard_available()
            if info["tensorboard"]:
                formats.append("tensorboard")
                logger.info("TensorBoard logs in %s (tensorboard --logdir %s)", run_dir / "sb3", run_dir / "sb3")
            else:
                logger.info("tensorboard is not installed: TensorBoard logging off (SB3 log in %s)",
                            run_dir / "sb3" / "progress.csv")
            model.set_logger(configure(str(run_dir / "sb3"), formats))
            metrics = SafetyMetricsCallback(run_dir / "metrics.csv", expect_shield=cfg["shield"])
            lag_cfg = LagrangianConfig.from_dict(cfg["lagrangian"])
            lag_cb = LagrangianCallback(lag_cfg, run_dir / LAGRANGIAN_FILE) if lag_cfg.enabled else None
            sb3_bar, bar = _progress_callback(progress)
            t0 = time.perf_counter()
            try:
                model.learn(total_timesteps=cfg["total_timesteps"],
                            callback=[metrics, *([lag_cb] if lag_cb else []), *callbacks, *([bar] if bar else [])],
                            progress_bar=sb3_bar)
            finally:
                metrics.close()
            wall = time.perf_counter() - t0
            save_model(model, run_dir / MODEL_FILE)
            save_vecnormalize(venv, run_dir / VECNORM_FILE)
        finally:
            venv.close()
        info.update(status="finished", train_s=round(wall, 2), timesteps=int(model.num_timesteps),
                    steps_per_s=round(model.num_timesteps / wall, 1), training=dict(metrics.totals))
        if lag_cb is not None:
            info["lagrangian"] = {"lambda_final": float(lag_cb.lam), "updates": len(lag_cb.history),
                                  "cost_limit": lag_cfg.cost_limit, "file": LAGRANGIAN_FILE}
        write_yaml(run_dir / "run_info.yaml", info)
        t = metrics.totals
        logger.info("trained %d steps in %.1f s (%.0f steps/s): %d episodes, success %.2f, violations %d, "
                    "interventions %d -> %s", model.num_timesteps, wall, model.num_timesteps / wall, t["episodes"],
                    t["successes"] / max(t["episodes"], 1), t["violation_steps"], t["interventions"], run_dir)
        return {**info, "run_dir": str(run_dir)}
    finally:
        logging.getLogger().removeHandler(handler)
        handler.close()


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m training.train", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--algo", required=True, choices=ALGOS, help="stable-baselines3 algorithm")
    ap.add_argument("--config", type=Path, default=None,
                    help="YAML config (default training/configs/<algo>.yaml; a run's config.yaml reruns it)")
    ap.add_argument("--map", default=None, help="map: built-in name (paper, harbor, islands:<seed>) or JSON path")
    ap.add_argument("--shield", action=argparse.BooleanOptionalAction, default=None,
                    help="train inside the follow-set shield (default: the config's 'shield')")
    ap.add_argument("--steps", type=int, default=None, help="total timesteps (the config's 'total_timesteps')")
    ap.add_argument("--seed", type=int, default=None, help="seed (the config's 'seed')")
    ap.add_argument("--set", dest="overrides", nargs="+", action="extend", default=[], metavar="KEY=VALUE",
                    help="override config keys, e.g. --set learning_rate=1e-4 n_envs=4")
    ap.add_argument("--runs-dir", type=Path, default=Path("runs"), help="parent of the run folder (default runs/)")
    ap.add_argument("--run-dir", type=Path, default=None,
                    help="the run folder (default RUNS_DIR/<algo>-<map>-<shield|noshield>-s<seed>)")
    ap.add_argument("--progress", action=argparse.BooleanOptionalAction, default=True, help="progress bar")
    ap.add_argument("--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    return ap


def resolve_config(args: argparse.Namespace) -> dict[str, Any]:
    """The config of parsed CLI ``args``: file, then ``--set``, then the explicit flags."""
    cfg = load_config(args.algo, args.config)
    cfg = apply_overrides(cfg, args.overrides)
    for key, value in (("map", args.map), ("shield", args.shield), ("total_timesteps", args.steps),
                       ("seed", args.seed)):
        if value is not None:
            cfg[key] = value
    flag = {"total_timesteps": "--steps"}
    try:
        return validate(cfg, source="command line")
    except ConfigError as exc:
        for k, f in flag.items():
            exc = ConfigError(str(exc).replace(repr(k), f"{k!r} ({f})"))
        raise exc from None


def main(argv: Sequence[str] | None = None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    setup_logging(args.log_level)
    try:
        cfg = resolve_config(args)
    except ConfigError as exc:
        ap.error(str(exc))
    try:
        from followset.mapspec import load_map
        load_map(cfg["map"])
    except ValueError as exc:
        ap.error(f"--map: {exc}")
    try:
        train(cfg, run_dir=args.run_dir, runs_dir=args.runs_dir, progress=args.progress,
              command=["python", "-m", "training.train", *(argv if argv is not None else sys.argv[1:])])
    except ConfigError as exc:
        ap.error(str(exc))
    return 0


if __name__ == "__main__":
    sys.exit(main())
