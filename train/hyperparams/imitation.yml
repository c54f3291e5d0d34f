# The recipe of python -m platoon_gym.train.imitation (DAgger from an MPC expert onto a
# pure local policy); sections and keys: train/imitation_recipe.py. An env id's entry is
# merged over `default` section by section; -params section.key:value overrides one key.
default:
  expert:  # the labeller: make_baseline("mpc", ...); why these: docs/learned_policy.md
    # local, not centralised: a local student sees one row, and the centralised MPC's label
    # of a row depends on the other followers' errors (it shares a deficit along the string:
    # one row state, e = +3.6 m behind, is labelled -5 m/s^2 in front and +1.3 at the tail),
    # so its clone averaged them and fell 40 m behind; fitted loss 0.62 vs 0.012 (m/s^2)^2
    layout: local
    horizon: 40
    prediction: hold
    margin: 0.5
    # tracking-heavy weights, not the env's (1, 0.1, 0.01, 0.001): the summed e^2 is what the
    # targets score; measured on the 4-truck hard brakes of seed 10, summed over orderings:
    # 955 m^2 (service) and 8333 (tight), static feedback 1597 and 7236
    reward_weights: {spacing_error: 1.0, relative_speed: 0.01, control_effort: 0.001, jerk: 1.0e-4}
  network: {net_arch: [128, 128], activation_fn: tanh, log_std_init: -3.0}
  policy_io: {action_scale: 8.0}
  dagger:
    iterations: 12
    platoons: 24
    n_trucks: [4, 6, 10]
    beta: [1.0, 0.5, 0.25, 0.0]
    duration: 30.0
    dt: 0.1
    time_budget_s: 1080  # 18 min: the issue's 20-minute cap, with room for the save
  fit:  # 10 passes per round and 80 at the end: with 3 and 20 the loss still fell ~5 % a round
    epochs_per_iteration: 10
    max_steps_per_iteration: 3000
    final_epochs: 80
    batch_size: 2048
    learning_rate: 1.0e-3
    final_learning_rate: 1.0e-5
  platoons:
    tau: [0.4, 1.2]
    h: [0.3, 0.6]
    orderings: {random: 2, ascending: 1, descending: 1, followers_ascending: 1, homogeneous: 1}
    limits: {unlimited: 1, service: 2, tight: 2, weak_followers: 1, thesis_v0: 0.5, random: 2}
    random_limits: {u_max: [1.0, 5.0], u_min: [-6.0, -2.0]}
    weak_leader_u_min: [-7.5, -5.0]
    initial_spacing_error_std: [0.0, 0.0, 0.3]
  scenarios:
    weights: {brake: 4, sinusoid: 2, random: 2, stop_and_go: 1, step: 0.5}
    brake_depth: [0.5, 7.5]
    brake_depth_schedule: null

PlatoonGym/HeterogeneousEgo-v1: {}
