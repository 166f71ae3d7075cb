# MeSO hyperparameters in RL Zoo format (`python -m sb3_meso.train --algo meso --env <env id>`).
#
# Paper environments: Table III settings, which equal SB3 SAC's defaults (Adam, lr 3e-4, gamma 0.99,
# buffer 1e6, 2x256 ReLU, batch 256, tau 0.005, one gradient step per env step), 1e6 timesteps,
# beta 0.7 everywhere, and the Table IV weight w (`alpha_prime_weight`) per environment.
# `learning_starts` is the one the zoo's sac.yml uses for MuJoCo (10000).
# Other environments: the zoo's sac.yml settings for that task, plus MeSO's parameters.

# Used for any environment not listed below (the zoo's sac.yml `default`, plus MeSO's parameters)
default: &meso-defaults
  n_timesteps: !!float 1e6
  policy: 'MlpPolicy'
  beta: 0.7
  alpha_prime_weight: 1.0
  alpha_prime_schedule: 'linear'
  n_ratio_samples: 2

# === Paper environments (Table III / Table IV) ===

HalfCheetah-v5: &paper-defaults
  <<: *meso-defaults
  n_timesteps: !!float 1e6
  policy: 'MlpPolicy'
  learning_rate: !!float 3e-4
  buffer_size: 1000000
  batch_size: 256
  gamma: 0.99
  tau: 0.005
  train_freq: 1
  gradient_steps: 1
  ent_coef: 'auto'
  learning_starts: 10000
  policy_kwargs: "dict(net_arch=[256, 256], activation_fn=nn.ReLU)"
  beta: 0.7
  alpha_prime_weight: 1.0

Humanoid-v5:
  <<: *paper-defaults
  alpha_prime_weight: 7.0

Ant-v5:
  <<: *paper-defaults
  alpha_prime_weight: 7.0

Walker2d-v5:
  <<: *paper-defaults
  alpha_prime_weight: 1.0

Hopper-v5:
  <<: *paper-defaults
  alpha_prime_weight: 1.0

# Table III keeps gamma 0.99 (the zoo's sac.yml uses 0.999 for Swimmer)
Swimmer-v5:
  <<: *paper-defaults
  alpha_prime_weight: 1.0

# Roboschool Flagrun tasks, from pybullet-envs-gymnasium (pip install '.[pybullet]' in a clone of this repository)
HumanoidFlagrunBulletEnv-v0:
  <<: *paper-defaults
  alpha_prime_weight: 0.0

HumanoidFlagrunHarderBulletEnv-v0:
  <<: *paper-defaults
  alpha_prime_weight: 0.0

# === MuJoCo v4 ids: same settings as their v5 counterparts ===

HalfCheetah-v4:
  <<: *paper-defaults
  alpha_prime_weight: 1.0

Humanoid-v4:
  <<: *paper-defaults
  alpha_prime_weight: 7.0

Ant-v4:
  <<: *paper-defaults
  alpha_prime_weight: 7.0

Walker2d-v4:
  <<: *paper-defaults
  alpha_prime_weight: 1.0

Hopper-v4:
  <<: *paper-defaults
  alpha_prime_weight: 1.0

Swimmer-v4:
  <<: *paper-defaults
  alpha_prime_weight: 1.0

# === Other environments: the zoo's sac.yml settings, plus MeSO's ===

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
  batch_size: 256
  learning_rate: lin_7.3e-4
  buffer_size: 1000000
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

# The zoo's sac.yml has no entry for these: it uses its `default` (1e6 steps, SB3 defaults)
InvertedPendulum-v5:
  <<: *meso-defaults

InvertedDoublePendulum-v5:
  <<: *meso-defaults

Reacher-v5:
  <<: *meso-defaults
