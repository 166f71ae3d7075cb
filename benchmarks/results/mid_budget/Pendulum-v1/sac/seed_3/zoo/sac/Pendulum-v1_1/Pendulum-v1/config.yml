!!python/object/apply:collections.OrderedDict
- - - learning_rate
    - 0.001
  - - learning_starts
    - 1000
  - - n_timesteps
    - 20000
  - - policy
    - MlpPolicy
