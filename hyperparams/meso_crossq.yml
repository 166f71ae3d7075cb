# MeSOCrossQ hyperparameters in RL Zoo format (`python -m sb3_meso.train --algo meso_crossq --env <env id>`).
#
# Every entry is the zoo's crossq.yml entry for that task, plus MeSO's parameters: beta 0.7 and, for the paper's
# MuJoCo tasks, the paper's Table IV weight w (`alpha_prime_weight`). The zoo's crossq.yml lists MuJoCo under v4
# ids only; the v5 ids here take the same settings as their v4 counterparts.

# Used for any environment not listed below (the zoo's crossq.yml `default`, plus MeSO's parameters)
default: &meso-defaults
  n_timesteps: !!float 1e6
  policy: 'MlpPolicy'
  beta: 0.7
  alpha_prime_weight: 1.0
  alpha_prime_schedule: 'linear'
  n_ratio_samples: 2

# === Paper environments (MuJoCo): the zoo's CrossQ MuJoCo settings, Table IV's w ===

HalfCheetah-v5: &mujoco-defaults
  <<: *meso-defaults
  buffer_size: 1_000_000
  learning_rate: !!float 1e-3
  learning_starts: 5000
  n_timesteps: !!float 5e6
  policy: 'MlpPolicy'
  policy_delay: 3
  policy_kwargs: "dict(net_arch=dict(pi=[256, 256], qf=[2048, 2048]))"
  alpha_prime_weight: 1.0

Humanoid-v5:
  <<: *mujoco-defaults
  alpha_prime_weight: 7.0

Ant-v5:
  <<: *mujoco-defaults
  alpha_prime_weight: 7.0

Walker2d-v5:
  <<: *mujoco-defaults
  alpha_prime_weight: 1.0

Hopper-v5:
  <<: *mujoco-defaults
  alpha_prime_weight: 1.0

Swimmer-v5:
  <<: *mujoco-defaults
  gamma: 0.999
  alpha_prime_weight: 1.0

HalfCheetah-v4:
  <<: *mujoco-defaults
  alpha_prime_weight: 1.0

Humanoid-v4:
  <<: *mujoco-defaults
  alpha_prime_weight: 7.0

Ant-v4:
  <<: *mujoco-defaults
  alpha_prime_weight: 7.0

Walker2d-v4:
  <<: *mujoco-defaults
  alpha_prime_weight: 1.0

Hopper-v4:
  <<: *mujoco-defaults
  alpha_prime_weight: 1.0

Swimmer-v4:
  <<: *mujoco-defaults
  gamma: 0.999
  alpha_prime_weight: 1.0

# === Other environments: the zoo's crossq.yml settings, plus MeSO's ===

Pendulum-v1:
  <<: *meso-defaults
  n_timesteps: 20000
  policy: 'MlpPolicy'
  policy_delay: 2
  policy_kwargs: "dict(net_arch=[256, 256])"

MountainCarContinuous-v0:
  <<: *meso-defaults
  n_timesteps: !!float 50000
  policy: 'MlpPolicy'
  learning_rate: !!float 7e-4
  buffer_size: 50000
  train_freq: 32
  gradient_steps: 32
  gamma: 0.9999
  learning_starts: 100
  use_sde: True
  policy_delay: 2
  policy_kwargs: "dict(use_expln=True, log_std_init=-1, net_arch=[64, 64])"

# Box2D tasks need `pip install 'gymnasium[box2d]'`
LunarLanderContinuous-v3:
  <<: *meso-defaults
  n_timesteps: !!float 2e5
  policy: 'MlpPolicy'
  buffer_size: 1000000
  learning_starts: 10000

BipedalWalker-v3:
  <<: *meso-defaults
  n_timesteps: !!float 2e5
  policy: 'MlpPolicy'
  buffer_size: 300000
  gamma: 0.98
  learning_starts: 10000
  policy_kwargs: "dict(net_arch=dict(pi=[256, 256], qf=[1024, 1024]))"
