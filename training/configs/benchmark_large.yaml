# python -m training.benchmark training/configs/benchmark_large.yaml --jobs 16   (or --ray auto)
# The full grid of issue #14 for machines with more cores: 3 tasks x 5 algorithms x 5 seeds = 75 cells.
# PPO cells: 600k steps (the demo's budget for 100% success on paper), islands 1M. SAC + shield: 200k steps
# (one gradient step of batch 256 per env step: far fewer steps per second than PPO). Certificates of
# islands:0..11 are built once (about 70 s each on this machine, then cached).
name: large
description: >-
  Full grid: PPO, PPO-Lagrangian, PPO + follow-set reward, PPO + shield and SAC + shield on `paper`, `harbor`
  and the islands generalization task (train on islands seeds 0-7, one map per episode; evaluate on the
  held-out seeds 8-11); 5 seeds, 100 evaluation episodes per cell.
seeds: [0, 1, 2, 3, 4]
algorithms: [ppo, ppo_lagrangian, ppo_followset_reward, ppo_shield, sac_shield]
total_timesteps: 600000
eval_episodes: 100
jobs: 16
tasks:
  paper:
    map: paper
  harbor:
    map: harbor
  islands:
    train_maps: ["islands:0", "islands:1", "islands:2", "islands:3", "islands:4", "islands:5", "islands:6",
                 "islands:7"]
    eval_maps: ["islands:8", "islands:9", "islands:10", "islands:11"]
    overrides: {total_timesteps: 1000000}
lagrangian:
  cost_limit: 0.0
  lambda_lr: 2.0            # per rollout; ~290 updates in 600k steps
  lambda_init: 0.0
  lambda_max: 100.0
follow_set_penalty: 0.05
base_configs: {ppo: ppo.yaml, sac: sac.yaml}
overrides: {}
algorithm_overrides:
  sac_shield: {total_timesteps: 200000}
