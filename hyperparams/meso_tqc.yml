# MeSOTQC hyperparameters in RL Zoo format (`python -m sb3_meso.train --algo meso_tqc --env <env id>`).
#
# Every entry is the zoo's tqc.yml entry for that task, plus MeSO's parameters: beta 0.7 and, for the paper's
# MuJoCo tasks, the paper's Table IV weight w (`alpha_prime_weight`). The zoo's tqc.yml lists MuJoCo under v4 ids
# only; the v5 ids here take the same settings as their v4 counterparts.

# Used for any environment not listed below (the zoo's tqc.yml `default`, plus MeSO's parameters)
default: &meso-defaults
  n_timesteps: !!float 1e6
  policy: 'MlpPolicy'
  beta: 0.7
  alpha_prime_weight: 1.0
  alpha_prime_schedule: 'linear'
  n_ratio_samples: 2

# === Paper environments (MuJoCo): the zoo's TQC MuJoCo settings, Table IV's w ===

HalfCheetah-v5: &mujoco-defaults
  <<: *meso-defaults
  n_timesteps: !!float 1e6
  policy: 'MlpPolicy'
  learning_starts: 10000
  alpha_prime_weight: 1.0

Humanoid-v5:
  <<: *mujoco-defaults
  n_timesteps: !!float 2e6
  alpha_prime_weight: 7.0

Ant-v5:
  <<: *mujoco-defaults
  alpha_prime_weight: 7.0

Walker2d-v5:
  <<: *mujoco-defaults
  alpha_prime_weight: 1.0

Hopper-v5:
  <<: *mujoco-defaults
  top_quantiles_to_drop_per_net: 5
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
  n_timesteps: !!float 2e6
  alpha_prime_weight: 7.0

Ant-v4:
  <<: *mujoco-defaults
  alpha_prime_weight: 7.0

Walker2d-v4:
  <<: *mujoco-defaults
  alpha_prime_weight: 1.0

Hopper-v4:
  <<: *mujoco-defaults
  top_quantiles_to_drop_per_net: 5
  alpha_prime_weight: 1.0

Swimmer-v4:
  <<: *mujoco-defaults
  gamma: 0.999
  alpha_prime_weight: 1.0

# === Other environments: the zoo's tqc.yml settings, plus MeSO's ===

Pendulum-v1:
  <<: *meso-defaults
  n_timesteps: 20000
  policy: 'MlpPolicy'
  learning_rate: !!float 1e-3

MountainCarContinuous-v0:
  <<: *meso-defaults
  n_timesteps: !!float 50000
  policy: 'MlpPolicy'
  learning_rate: !!float 3e-4
  buffer_size: 50000
  batch_size: 512
  ent_coef: 0.1
  train_freq: 32
  gradient_steps: 32
  gamma: 0.9999
  tau: 0.01
  learning_starts: 0
  use_sde: True
  policy_kwargs: "dict(log_std_init=-3.67, net_arch=[64, 64], use_expln=True)"

# Box2D tasks need `pip install 'gymnasium[box2d]'`
LunarLanderContinuous-v3:
  <<: *meso-defaults
  n_timesteps: !!float 5e5
  policy: 'MlpPolicy'
  learning_rate: lin_7.3e-4
  buffer_size: 1000000
  batch_size: 256
  ent_coef: 'auto'
  gamma: 0.99
  tau: 0.01
  train_freq: 1
  gradient_steps: 1
  learning_starts: 10000
  policy_kwargs: "dict(net_arch=[400, 300])"

BipedalWalker-v3:
  <<: *meso-defaults
  n_timesteps: !!float 5e5
  policy: 'MlpPolicy'
  learning_rate: !!float 7.3e-4
  buffer_size: 300000
  batch_size: 256
  ent_coef: 'auto'
  gamma: 0.98
  tau: 0.02
  train_freq: 64
  gradient_steps: 64
  learning_starts: 10000
  use_sde: True
  policy_kwargs: "dict(log_std_init=-3, net_arch=[400, 300], use_expln=True)"
