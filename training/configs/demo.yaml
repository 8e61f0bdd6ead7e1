# python -m training.demo: PPO with and without the follow-set shield on the default map, same
# seed and budget, then both evaluated (deterministic policy, fixed seeds) and compared in
# runs/demo/report.md. Command-line flags (--steps, --episodes, --seed, --jobs, --set) win.
base_config: ppo.yaml      # hyperparameters of both runs (relative to training/configs/)
map: paper                 # the default map of TankTrailer-v0
seed: 0
total_timesteps: 600000    # per run (--steps); see the measured figures in training/demo.py
eval_episodes: 100         # per run (--episodes)
jobs: 2                    # trainings in parallel processes (one per core; 1 = one after the other)
overrides: {}              # config keys for both runs, as with --set, e.g. {learning_rate: 3.0e-4}
quick:                     # --quick: a smoke version of the whole pipeline (well under a minute)
  total_timesteps: 2048
  eval_episodes: 4
  # the quick smoke shields with the map's own certificate only (its backup family takes minutes to certify
  # the first time; the full demo uses the family, whose proved members carry the shield): paper's own backup
  # does not prove its tail, hence the explicit opt-in proved_only: false (an unverified smoke run)
  overrides: {n_envs: 4, n_steps: 128, batch_size: 128, max_episode_steps: 150,
              shield_kwargs: {family: false, proved_only: false}}
