algo: ppo
env_id: PlatoonGym/HeterogeneousEgo-v0
setup: local
env_kwargs: {}
seed: 0
hyperparams:
  policy: MlpPolicy
  policy_kwargs:
    net_arch:
    - 128
    - 128
    activation_fn: tanh
    log_std_init: -3.0
  normalize: false
hyperparams_source: platoon_gym.train/hyperparams/imitation.yml [PlatoonGym/HeterogeneousEgo-v0]
policy_io:
  obs_scaling: physical
  action: physical
  action_scale: 8.0
  residual: null
  deadzone: 0.0
  columns:
  - gap
  - spacing_error
  - relative_speed
  - speed
  - acceleration
  - last_command
  - predecessor_acceleration
  - predecessor_command
  - tau
  - h
  - u_min
  - u_max
  obs_offset:
  - 12.5
  - 0.0
  - 0.0
  - 20.0
  - 0.0
  - 0.0
  - 0.0
  - 0.0
  - 0.8
  - 0.5
  - -4.0
  - 2.0
  obs_scale:
  - 10.0
  - 0.5
  - 1.0
  - 5.0
  - 1.0
  - 2.0
  - 1.0
  - 2.0
  - 0.4
  - 0.25
  - 2.0
  - 2.0
normalize: false
dt: 0.1
n_controlled: 1
threads: 1
method: DAgger from an MPC expert (train/imitation.py)
recipe:
  expert:
    layout: local
    horizon: 40
    prediction: hold
    margin: 0.5
    reward_weights:
      spacing_error: 1.0
      relative_speed: 0.01
      control_effort: 0.001
      jerk: 0.0001
  network:
    net_arch:
    - 128
    - 128
    activation_fn: tanh
    log_std_init: -3.0
  policy_io:
    action_scale: 8.0
  dagger:
    iterations: 12
    platoons: 24
    n_trucks:
    - 4
    - 6
    - 10
    beta:
    - 1.0
    - 0.5
    - 0.25
    - 0.0
    duration: 30.0
    dt: 0.1
    time_budget_s: 1080
  fit:
    epochs_per_iteration: 10
    max_steps_per_iteration: 3000
    final_epochs: 80
    batch_size: 2048
    learning_rate: 0.001
    final_learning_rate: 1.0e-05
  platoons:
    tau:
    - 0.4
    - 1.2
    h:
    - 0.3
    - 0.6
    orderings:
      random: 2
      ascending: 1
      descending: 1
      followers_ascending: 1
      homogeneous: 1
    limits:
      unlimited: 1
      service: 2
      tight: 2
      weak_followers: 1
      thesis_v0: 0.5
      random: 2
    random_limits:
      u_max:
      - 1.0
      - 5.0
      u_min:
      - -6.0
      - -2.0
    weak_leader_u_min:
    - -7.5
    - -5.0
    initial_spacing_error_std:
    - 0.0
    - 0.0
    - 0.3
  scenarios:
    weights:
      brake: 4
      sinusoid: 2
      random: 2
      stop_and_go: 1
      step: 0.5
    brake_depth:
    - 0.5
    - 7.5
    brake_depth_schedule: null
versions:
  python: 3.11.7
  platoon_gym: 0.1.0
  stable_baselines3: 2.9.2
  torch: 2.13.0+cpu
  gymnasium: 1.4.0
  numpy: 2.4.6
created: '2026-12-15T06:06:32'
status: 'finished early: the time budget (1080 s) left no room for round 5'
name: dagger_mpc_local
wall_time_s: 927.6
rows: 177015
rounds: 5
