# rl-zoo3 hyperparameters for TankTrailer-v0 (PPO), the same as training/configs/ppo.yaml:
#   python -m rl_zoo3.train --algo ppo --env TankTrailer-v0 --gym-packages trailer_env \
#       -conf training/configs/rlzoo3/ppo.yml [--env-kwargs map:"'harbor'" shield:True] -n 150000
# rl-zoo3 reads this file with yaml.safe_load; keys are PPO's constructor arguments plus rl-zoo3's own
# (n_envs, n_timesteps, policy, normalize, env_wrapper). The shield is an env argument (--env-kwargs
# shield:True), the follow-set reward term an env_wrapper (see ppo_followset_reward.yml).
TankTrailer-v0:
  n_envs: 8
  n_timesteps: 150000
  policy: MlpPolicy
  normalize: {norm_obs: true, norm_reward: true, clip_obs: 10.0}   # VecNormalize (gamma from below)
  env_wrapper: null                  # none; e.g. trailer_env.reward_wrappers.FollowSetReward
  learning_rate: 3.0e-4
  n_steps: 256
  batch_size: 256
  n_epochs: 5
  gamma: 0.99
  gae_lambda: 0.95
  clip_range: 0.2
  ent_coef: 0.0
  vf_coef: 0.5
  max_grad_norm: 0.5
