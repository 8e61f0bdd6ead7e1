# rl-zoo3 hyperparameters for TankTrailer-v0 (SAC), the same as training/configs/sac.yaml:
#   python -m rl_zoo3.train --algo sac --env TankTrailer-v0 --gym-packages trailer_env \
#       -conf training/configs/rlzoo3/sac.yml --env-kwargs shield:True -n 100000
# Observations normalized, rewards not (off-policy replay).
TankTrailer-v0:
  n_envs: 1
  n_timesteps: 100000
  policy: MlpPolicy
  normalize: {norm_obs: true, norm_reward: false, clip_obs: 10.0}
  env_wrapper: null
  learning_rate: 3.0e-4
  buffer_size: 300000
  learning_starts: 5000
  batch_size: 256
  tau: 0.005
  gamma: 0.99
  train_freq: 1
  gradient_steps: 1
  ent_coef: auto
  policy_kwargs: {net_arch: [256, 256]}
