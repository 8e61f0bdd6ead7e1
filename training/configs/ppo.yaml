# PPO on TankTrailer-v0 (python -m training.train --algo ppo). Versioned with the code: a run
# folder holds the resolved copy (config.yaml) and the git revision. Override any key with
#   --set key=value ...      e.g.  --set learning_rate=1e-4 n_envs=4
# Run keys are documented in training/config.py (RUN_KEYS); `model` holds the keyword
# arguments of stable_baselines3.PPO. Defaults = the runs of benchmarks/compare_action_modes.py
# (PPO, 8 envs, n_steps 256, batch 256, n_epochs 5, VecNormalize): 100% success on `paper` in 150k steps.
algo: ppo
map: paper                 # --map
shield: false              # --shield / --no-shield
shield_kwargs: {}          # trailer_env.config.ShieldConfig fields, e.g. {intervention_penalty: 0.1}
total_timesteps: 150000    # --steps
seed: 0                    # --seed
n_envs: 8
vec_env: dummy
action_mode: flat
max_episode_steps: 600     # 60 s at 10 Hz (the registered limit)
env_kwargs: {}
norm_obs: true
norm_reward: true
clip_obs: 10.0
torch_threads: 1
eval_episodes: 100
model:
  policy: MlpPolicy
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
