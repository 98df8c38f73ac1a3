"""The RL tuner: a stable-baselines3 agent learns the gains against the ILC baseline.

- ``tuning.rl.train.train``: training on ``stage_env/FlexureStage-v5`` (nominal model), resumable.
- ``tuning.rl.policy``: the saved policy directory (manifest with a schema, weights loaded
  without unpickling), ``rollout`` of a policy in the loop.
- ``tuning.rl.tuner.RLTuner``: the ``Tuner`` interface (``get_tuner("rl", out=DIR)``).
- ``tuning.rl.evaluate``: the policy on unseen seeds beside the ILC baseline and the noise floor.
- ``hyperparams/<algo>.yml``: hyperparameters in the RL Baselines3 Zoo layout.
"""
