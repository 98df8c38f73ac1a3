# PPO hyperparameters for the stage environments, in the layout of the RL Baselines3 Zoo
# (hyperparams/<algo>.yml, keyed by environment id), so the same file runs under the zoo's trainer:
#   python -m rl_zoo3.train --algo ppo --env stage_env/FlexureStage-v5 --gym-packages stage_env \
#     --conf-file tuning/rl/hyperparams/ppo.yml \
#     --env-kwargs task:"'circle-200hz'" truth:"{'preset': 'nominal'}"
# `stage-ilc tune TASK --method rl --algo ppo` reads the same entry (n_envs, n_timesteps, policy,
# normalize, policy_kwargs and the algorithm's own arguments). Every episode of FlexureStage-v5 is
# one step (one learning iteration), so the problem is a contextual bandit: gamma and gae_lambda
# do not matter; what matters is the policy's starting spread (log_std_init) and the batch size.
stage_env/FlexureStage-v5:
  n_envs: 16
  # 6-10 min on two cores (345 s on circle-200hz, 596 s on square;
  # benchmarks/README.md#rl-tuner); the issue's limit is 10 min on circle-200hz
  n_timesteps: !!float 5e5
  policy: 'MlpPolicy'
  normalize: "{'norm_obs': True, 'norm_reward': False}"
  n_steps: 64
  batch_size: 256
  n_epochs: 10
  learning_rate: !!float 3e-4
  gamma: 0.0
  gae_lambda: 0.0
  ent_coef: 0.0
  clip_range: 0.2
  max_grad_norm: 0.5
  vf_coef: 0.5
  policy_kwargs: "dict(log_std_init=-1.5, net_arch=dict(pi=[64, 64], vf=[64, 64]))"

# One episode = one learning run (30 steps), for credit assignment across iterations.
stage_env/FlexureStageRun-v5:
  n_envs: 16
  n_timesteps: !!float 2e5
  policy: 'MlpPolicy'
  normalize: "{'norm_obs': True, 'norm_reward': False}"
  n_steps: 64
  batch_size: 256
  n_epochs: 10
  learning_rate: !!float 3e-4
  gamma: 0.95
  gae_lambda: 0.95
  ent_coef: 0.0
  clip_range: 0.2
  policy_kwargs: "dict(log_std_init=-1.5, net_arch=dict(pi=[64, 64], vf=[64, 64]))"
