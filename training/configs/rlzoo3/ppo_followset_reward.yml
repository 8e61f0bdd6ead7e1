# rl-zoo3: PPO with the follow-set reward term and no shield (the benchmark's ppo_followset_reward):
#   python -m rl_zoo3.train --algo ppo --env TankTrailer-v0 --gym-packages trailer_env \
#       -conf training/configs/rlzoo3/ppo_followset_reward.yml -n 150000
# The wrapper takes the map's certificate from the cache (followset.trust.trusted_certificate).
TankTrailer-v0:
  n_envs: 8
  n_timesteps: 150000
  policy: MlpPolicy
  normalize: {norm_obs: true, norm_reward: true, clip_obs: 10.0}
  env_wrapper:
    - trailer_env.reward_wrappers.FollowSetReward:
        penalty: 0.05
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
