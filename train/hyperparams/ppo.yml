# PPO hyperparameters, rl-baselines3-zoo style: one entry per env id, merged
# over `default` key by key (the command line's -params override both).
# Read with yaml.safe_load; unknown keys are rejected. Besides PPO's own
# constructor arguments: n_envs, policy, n_timesteps, normalize (false, true or
# a VecNormalize mapping), policy_io (train/policies.py: obs_scaling, action,
# action_scale, residual), scenario_randomization (null, suite or
# {scenario: weight}), env_kwargs. policy_kwargs.activation_fn is a name:
# tanh, relu, elu, leaky_relu, gelu, silu, sigmoid.
default:
  n_envs: 8
  policy: MlpPolicy
  learning_rate: 3.0e-4
  n_steps: 512
  batch_size: 256
  n_epochs: 10
  gamma: 0.99
  gae_lambda: 0.95
  clip_range: 0.2
  ent_coef: 0.0
  max_grad_norm: 0.5
  policy_kwargs:
    net_arch: [64, 64]
    activation_fn: tanh
    log_std_init: -1.5
  normalize: {norm_obs: false, norm_reward: true}
  policy_io: {obs_scaling: physical, action: physical, action_scale: 4.0, residual: null}

# The shipped local policy (pretrained/ppo_local_heterogeneous, train/PRETRAINED.md):
# one ego follower at a random position, tau in [0.4, 1.2] s, limits drawn per
# truck, a random scenario every episode; the network learns a residual on top
# of the static feedback, zero inside a deadzone. For a pure learned policy
# (no residual, measured far worse, see PRETRAINED.md) pass
# -params "policy_io:{'action_scale':4.0}" "policy_kwargs:{'net_arch':[64,64],'activation_fn':'tanh','log_std_init':-1.5}"
PlatoonGym/HeterogeneousEgo-v1:
  n_timesteps: 600000
  policy_kwargs:
    net_arch: [64, 64]
    activation_fn: tanh
    log_std_init: -2.0
  policy_io: {obs_scaling: physical, action: physical, action_scale: 1.0, residual: static_feedback, deadzone: 0.3}
  scenario_randomization: suite
  env_kwargs:
    randomize: {tau: [0.4, 1.2], u_max: [1.0, 5.0], u_min: [-5.0, -2.0]}
    u_max: null  # drawn by randomize, not the id's fixed +1.3
    u_min: null  # nor its -4
    initial_spacing_error_std: 0.3
