# TD3 hyperparameters (format: see ppo.yml).
default:
  n_envs: 1
  policy: MlpPolicy
  learning_rate: 1.0e-3
  buffer_size: 300000
  learning_starts: 1000
  batch_size: 256
  tau: 0.005
  gamma: 0.99
  train_freq: 1
  gradient_steps: 1
  policy_delay: 2
  noise_type: normal
  noise_std: 0.1
  policy_kwargs:
    net_arch: [64, 64]
    activation_fn: relu
  normalize: {norm_obs: false, norm_reward: false}
  policy_io: {obs_scaling: physical, action: physical, action_scale: 4.0, residual: null}

PlatoonGym/HeterogeneousEgo-v1:
  scenario_randomization: suite
  env_kwargs:
    randomize: {tau: [0.4, 1.2], u_max: [1.0, 5.0], u_min: [-5.0, -2.0]}
    u_max: null  # drawn by randomize, not the id's fixed +1.3
    u_min: null  # nor its -4
    initial_spacing_error_std: 0.3
