# SAC on TankTrailer-v0 (python -m training.train --algo sac). Versioned with the code: a run
# folder holds the resolved copy (config.yaml) and the git revision. Override any key with
#   --set key=value ...      e.g.  --set learning_starts=1000 batch_size=128
# Run keys are documented in training/config.py (RUN_KEYS); `model` holds the keyword
# arguments of stable_baselines3.SAC. Rewards are not normalized (off-policy replay).
algo: sac
map: paper                 # --map
shield: false              # --shield / --no-shield
shield_kwargs: {}          # trailer_env.config.ShieldConfig fields, e.g. {intervention_penalty: 0.1}
total_timesteps: 100000    # --steps
seed: 0                    # --seed
n_envs: 1
vec_env: dummy
action_mode: flat
max_episode_steps: 600
env_kwargs: {}
norm_obs: true
norm_reward: false
clip_obs: 10.0
torch_threads: 1
eval_episodes: 100
model:
  policy: MlpPolicy
  learning_rate: 3.0e-4
  buffer_size: 300000
  learning_starts: 5000
  batch_size: 256
  tau: 0.005
  gamma: 0.99
  train_freq: 1
  gradient_steps: 1
  ent_coef: auto
  policy_kwargs:
    net_arch: [256, 256]
