# python -m training.benchmark training/configs/benchmark_small.yaml --jobs 2
# The default safe-RL benchmark (issue #14): small enough to finish in <= 30 min on 2 cores (measured:
# see benchmarks/results/safe_rl/COMMANDS.md). PPO in four variants, three tasks, three seeds = 36 cells.
# Budget from a measurement on this machine while another job shared the 2 cores: 470-580 steps/s per
# process for shielded PPO, about 30 s per cell for spawn, imports, env set-up and evaluation; 24 cells x
# 50k steps on 2 processes then take about 20-25 min.
# SAC + shield is only in benchmark_large.yaml (SAC does one gradient step of batch 256 per env step).
# Keys: training/benchmark.py (module docstring). Budgets are small: these numbers say how the algorithms
# compare early in training, not where they converge (the demo needs 600k steps for 100% on paper).
name: small
description: >-
  Default grid: PPO, PPO-Lagrangian, PPO + follow-set reward and PPO + shield on `paper`, `harbor` and on the
  islands generalization task (train on islands seeds 0-2, one map per episode; evaluate on the held-out seeds 3, 4),
  50k steps per cell, 3 seeds, 20 evaluation episodes per cell.
seeds: [0, 1, 2]
algorithms: [ppo, ppo_lagrangian, ppo_followset_reward, ppo_shield]
total_timesteps: 50000
eval_episodes: 20
jobs: 2
tasks:
  paper:
    map: paper
  harbor:
    map: harbor
  islands:
    train_maps: ["islands:0", "islands:1", "islands:2"]
    eval_maps: ["islands:3", "islands:4"]
lagrangian:                # PPO-Lagrangian (training/lagrangian.py)
  cost_limit: 0.0          # no violation allowed: lambda only grows while episodes violate
  lambda_lr: 5.0           # per rollout (2048 steps, ~24 updates in 50k steps); the episodic cost is 0 or 1
                           # (episodes end on a violation), so with 20% violating episodes lambda gains 1
                           # per rollout and passes the env's collision penalty (10) within ~10 rollouts
  lambda_init: 0.0
  lambda_max: 100.0
follow_set_penalty: 0.05   # ppo_followset_reward: the shield's default follow_set_penalty
base_configs: {ppo: ppo.yaml, sac: sac.yaml}
overrides: {}
algorithm_overrides: {}
