# python -m training.benchmark training/configs/benchmark_harbor.yaml --jobs 2 \
#     --out benchmarks/results/safe_rl_harbor --runs-dir runs/benchmark_harbor
# Issue #13's harbor figure: shielded PPO (the map's backup family: by default the members that prove their
# tail) against PPO and PPO-Lagrangian with a 6x larger budget than the small grid (where 50k steps left every
# harbor algorithm below 80% success), and the shield that also admits the unproved members
# (ppo_shield_unproved: proved_only=False), the cost of the proof. 4 algorithms x 2 seeds = 8 cells; about 5 min
# on 2 cores (2026-12-24).
name: harbor
description: >-
  PPO, PPO-Lagrangian, PPO + shield (backup family, the members that prove their tail) and PPO + shield with
  the unproved members admitted (proved_only=False) on `harbor`, 300k steps per cell, 2 seeds, 30 evaluation
  episodes per cell.
seeds: [0, 1]
algorithms: [ppo, ppo_lagrangian, ppo_shield, ppo_shield_unproved]
total_timesteps: 300000
eval_episodes: 30
jobs: 2
tasks:
  harbor:
    map: harbor
lagrangian:
  cost_limit: 0.0
  lambda_lr: 5.0
  lambda_init: 0.0
  lambda_max: 100.0
follow_set_penalty: 0.05
base_configs: {ppo: ppo.yaml, sac: sac.yaml}
overrides: {}
algorithm_overrides: {}
