!!python/object/apply:collections.OrderedDict
- - - learning_starts
    - 5000
  - - n_timesteps
    - 1000000.0
  - - policy
    - MlpPolicy
  - - policy_kwargs
    - dict(net_arch=dict(pi=[256, 256], qf=[256, 256]))
