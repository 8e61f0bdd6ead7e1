"""training: reproducible SB3 runs on TankTrailer-v0, with and without the follow-set shield.

Command line (each has ``--help``)::

    python -m training.train --algo ppo --map harbor --shield --steps 200000 --seed 0 \\
        --set learning_rate=1e-4 n_envs=4
    python -m training.evaluate runs/ppo-harbor-shield-s0 --episodes 100 [--no-shield] [--video]
    python -m training.demo [--quick] [--steps N]
    python -m training.benchmark training/configs/benchmark_small.yaml --jobs 2 [--ray ADDRESS] [--out DIR]

* :mod:`training.config` — hyperparameters in versioned YAML (``training/configs/*.yaml``),
  ``--set key=value`` overrides, validation (errors name the key and the value).
* :mod:`training.train` — vectorized envs (``make_vec_env`` + ``VecNormalize``), seeded and
  single-threaded so that a rerun with the same seed writes the same ``metrics.csv``; one
  run folder per run (model, VecNormalize stats, resolved config, git revision, metrics).
* :mod:`training.callbacks` — :class:`~training.callbacks.SafetyMetricsCallback`: one CSV row per
  training episode with its return, length, success, cost, violations and shield interventions.
* :mod:`training.runfolder` — the one reader of run folders (shared files, untrusted):
  ``model.zip`` loaded without unpickling (attributes rebuilt from ``config.yaml``, weights with
  ``torch.load(weights_only=True)``), ``VecNormalize`` statistics as plain arrays
  (``vecnormalize.npz``); the pickled ``vecnormalize.pkl`` of older runs is refused.
* :mod:`training.evaluate` — deterministic evaluation on fixed seeds disjoint from the
  training seeds; JSON + markdown table + trailer trajectories (+ optional videos).
* :mod:`training.report` / :mod:`training.demo` — shielded vs unshielded PPO on the default map,
  ``runs/demo/report.md`` with the table, learning curves and the follow set with the
  evaluation trajectories on top.
* :mod:`training.lagrangian` — PPO-Lagrangian: reward r − λ·c (a VecEnv wrapper inside VecNormalize) and
  λ by projected dual ascent after each rollout (a callback), Ray, Achiam, Amodei (2019).
* :mod:`training.multimap` — :class:`~training.multimap.MultiMapEnv`, a map per episode (islands
  generalization: config key ``maps``).
* :mod:`training.benchmark` — the safe-RL benchmark: tasks × algorithms × seeds in parallel
  (:func:`followset.parallel.run_tasks`, local processes or Ray), one ``report.md`` with figures.

Needs the ``train`` extra (torch CPU, stable-baselines3, pyyaml).
"""

__all__ = ["config", "train", "evaluate", "runfolder", "callbacks", "report", "demo", "lagrangian", "multimap",
           "benchmark"]
