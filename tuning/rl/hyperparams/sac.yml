# SAC hyperparameters for the stage environments, in the RL Baselines3 Zoo layout (see ppo.yml).
stage_env/FlexureStage-v5:
  n_envs: 8
  n_timesteps: !!float 5e4
  policy: 'MlpPolicy'
  normalize: "{'norm_obs': True, 'norm_reward': False}"
  learning_rate: !!float 1e-3
  buffer_size: 100000
  batch_size: 256
  learning_starts: 1000
  train_freq: 1
  gradient_steps: 1
  gamma: 0.0
  tau: 0.02
  ent_coef: 'auto'
  policy_kwargs: "dict(log_std_init=-1.5, net_arch=[64, 64])"

stage_env/FlexureStageRun-v5:
  n_envs: 8
  n_timesteps: !!float 5e4
  policy: 'MlpPolicy'
  normalize: "{'norm_obs': True, 'norm_reward': False}"
  learning_rate: !!float 1e-3
  buffer_size: 100000
  batch_size: 256
  learning_starts: 1000
  gamma: 0.95
  tau: 0.02
  policy_kwargs: "dict(log_std_init=-1.5, net_arch=[64, 64])"
