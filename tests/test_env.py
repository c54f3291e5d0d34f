"""The Gymnasium contract of every registered id, determinism, pickling and
input validation."""

from __future__ import annotations

import os
import pickle
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env, data_equivalence

import platoon_gym
from platoon_gym.observation import N_FEATURES
from platoon_gym.registration import ENV_IDS

ALL_IDS = sorted(ENV_IDS)


def run(env: gym.Env, seed: int, n: int = 60) -> list:
    obs, info = env.reset(seed=seed)
    out = [obs, info["tau"], info["gap"]]
    action_rng = np.random.default_rng(seed)
    for _ in range(n):
        obs, reward, terminated, truncated, info = env.step(action_rng.uniform(-0.3, 0.3, env.action_space.shape))
        out += [obs, reward, terminated, info["gap"], info["u_applied"]]
        if terminated or truncated:
            obs, info = env.reset()
    return out


def assert_same(a: list, b: list) -> None:
    assert len(a) == len(b)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)


def test_namespace_registered_once_with_the_vector_entry_point():
    ours = {k: v for k, v in gym.registry.items() if k.startswith("PlatoonGym/")}
    assert set(ours) == set(ENV_IDS)
    for env_id, spec in ours.items():
        assert spec.entry_point == "platoon_gym.env:PlatoonEnv"
        assert spec.vector_entry_point == "platoon_gym.vector_env:PlatoonVectorEnv"
        assert spec.kwargs == ENV_IDS[env_id]
    gym.register_envs(platoon_gym)  # the documented form: a no-op after import, never a second registration
    assert {k: v for k, v in gym.registry.items() if k.startswith("PlatoonGym/")} == ours


@pytest.mark.parametrize("env_id", ALL_IDS)
def test_gymnasium_check_env(env_id):
    env = gym.make(env_id)
    # check_env's render check opens every mode, "human" included, which needs a
    # display; tests/test_rendering.py checks rgb_array on every id headless.
    headless = not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))
    check_env(env.unwrapped, skip_render_check=headless)


@pytest.mark.parametrize("env_id", ALL_IDS)
def test_sb3_check_env_warns_only_about_the_row_per_follower_observation(env_id):
    sb3_checker = pytest.importorskip("stable_baselines3.common.env_checker")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        sb3_checker.check_env(gym.make(env_id).unwrapped, warn=True)
    messages = [str(w.message) for w in caught]
    # The observation is (followers, columns) by design (one row per follower, what a local policy reads);
    # SB3's MlpPolicy flattens it, and SB3 says so. Anything else it says is a finding.
    unexpected = [m for m in messages if "unconventional shape" not in m]
    assert not unexpected, unexpected
    assert any("unconventional shape" in m for m in messages)


@pytest.mark.parametrize("env_id", ALL_IDS)
def test_same_seed_same_trajectory_bit_for_bit(env_id):
    assert_same(run(gym.make(env_id), seed=3), run(gym.make(env_id), seed=3))


def test_different_seeds_draw_different_platoons():
    a = gym.make("PlatoonGym/Heterogeneous-v1").reset(seed=1)[1]["tau"]
    b = gym.make("PlatoonGym/Heterogeneous-v1").reset(seed=2)[1]["tau"]
    assert not np.array_equal(a, b)


@pytest.mark.parametrize("env_id", ALL_IDS)
def test_pickle_round_trip_continues_identically(env_id):
    env = gym.make(env_id)
    env.reset(seed=5)
    for _ in range(7):
        env.step(env.action_space.sample() * 0)
    clone = pickle.loads(pickle.dumps(env))
    action = np.full(env.action_space.shape, 0.2)
    for _ in range(5):
        a, b = env.step(action), clone.step(action)
        np.testing.assert_array_equal(a[0], b[0])
        assert a[1] == b[1]
        assert data_equivalence(a[4], b[4], exact=True)  # a copy must read its own blocks, not stale views


def test_every_parameter_overridable_through_make():
    env = gym.make("PlatoonGym/Thesis-v1", n_trucks=6, tau=[0.5, 0.6, 0.7, 0.8, 0.9, 1.0], h=0.8, r=5.0, L=12.0,
                   u_max=2.0, u_min=-6.0, order="descending", dt=0.05, duration=3.0, scenario="sinusoid",
                   scenario_params={"amplitude": 0.5, "frequency": 0.2})  # fmt: skip
    obs, info = env.reset(seed=0)
    assert obs.shape == (5, N_FEATURES)
    np.testing.assert_array_equal(info["tau"], [1.0, 0.9, 0.8, 0.7, 0.6, 0.5])
    np.testing.assert_array_equal(info["u_min"], -6.0)
    np.testing.assert_allclose(info["gap"][1:], 5.0 + 0.8 * 20.0)
    steps = 0
    while True:
        steps += 1
        if any(env.step(np.zeros(5))[2:4]):
            break
    assert steps == 60  # duration / dt


@pytest.mark.parametrize(
    "order,expected", [("ascending", [0.2, 0.4, 0.6, 0.8]), ("descending", [0.8, 0.6, 0.4, 0.2])]
)
def test_tau_orderings(order, expected):
    info = gym.make("PlatoonGym/Thesis-v1", tau=[0.6, 0.2, 0.8, 0.4], u_max=[1, 2, 3, 4], order=order).reset(seed=0)[1]
    np.testing.assert_array_equal(info["tau"], expected)
    # every per-truck parameter travels with its truck
    np.testing.assert_array_equal(info["u_max"], [{0.6: 1, 0.2: 2, 0.8: 3, 0.4: 4}[t] for t in expected])


def test_followers_only_ordering_keeps_the_leader():
    info = gym.make("PlatoonGym/Thesis-v1", tau=[0.6, 0.2, 0.8, 0.4], order="ascending", order_scope="followers").reset(seed=0)[1]
    np.testing.assert_array_equal(info["tau"], [0.6, 0.2, 0.4, 0.8])


def test_random_order_is_a_seeded_permutation():
    make = lambda: gym.make("PlatoonGym/Thesis-v1", tau=[0.1, 0.2, 0.3, 0.4, 0.5, 0.6], n_trucks=6, order="random")  # noqa: E731
    draws = [tuple(make().reset(seed=s)[1]["tau"]) for s in range(6)]
    assert all(sorted(d) == [0.1, 0.2, 0.3, 0.4, 0.5, 0.6] for d in draws)
    assert len(set(draws)) > 1
    assert draws[0] == tuple(make().reset(seed=0)[1]["tau"])


def test_randomized_parameters_within_ranges_and_in_info_and_unwrapped():
    env = gym.make("PlatoonGym/Thesis-v1", randomize={"tau": (0.3, 0.9), "h": (0.4, 0.7), "u_max": (1.0, 2.0)})
    _, info = env.reset(seed=11)
    assert np.all((info["tau"] >= 0.3) & (info["tau"] <= 0.9))
    assert np.all((info["h"] >= 0.4) & (info["h"] <= 0.7))
    np.testing.assert_array_equal(info["u_min"], -info["u_max"])
    np.testing.assert_array_equal(env.unwrapped.params.tau, info["tau"])


def test_scenario_by_reset_options_for_one_episode():
    env = gym.make("PlatoonGym/Thesis-v1")
    env.reset(seed=0, options={"scenario": "step", "scenario_params": {"magnitude": 0.5, "start": 0.0}})
    assert env.step(np.zeros(3))[4]["disturbance"] == 0.5
    env.reset(seed=0)
    assert env.step(np.zeros(3))[4]["disturbance"] == -1.0  # back to the thesis case


def test_collision_terminates_with_penalty():
    env = gym.make("PlatoonGym/Thesis-v1", u_max=5.0)
    env.reset(seed=0)
    for _ in range(200):
        _, reward, terminated, truncated, info = env.step(np.array([0.0, 1.0, 0.0]))  # truck 3 rams truck 2
        if terminated:
            break
    assert terminated and not truncated and info["collision"] and info["gap"][2] <= 0
    assert info["rewards"]["collision"] == -1.0 and reward < -1000


def test_reward_is_weighted_sum_of_named_terms():
    weights = {"spacing_error": 2.0, "relative_speed": 0.0, "control_effort": 3.0, "jerk": 0.5, "energy": 0.01,
               "collision": 7.0}
    env = gym.make("PlatoonGym/Thesis-v1", reward_weights=weights)
    env.reset(seed=0)
    for _ in range(5):
        _, reward, _, _, info = env.step(np.array([0.1, -0.2, 0.05]))
    assert set(info["rewards"]) == set(weights)
    assert reward == pytest.approx(sum(weights[k] * info["rewards"][k] for k in weights), rel=1e-12)
    e = info["spacing_error"][1:]
    assert info["rewards"]["spacing_error"] == pytest.approx(-np.mean(e**2))
    assert info["rewards"]["control_effort"] == pytest.approx(-np.mean(info["u_applied"][1:] ** 2))


def test_info_holds_per_truck_arrays_leader_first():
    _, info = gym.make("PlatoonGym/Heterogeneous-v1").reset(seed=0)
    for key in ("gap", "spacing_error", "speed", "acceleration", "u_commanded", "u_applied", "tau", "h", "r", "L", "u_min", "u_max"):
        assert np.shape(info[key]) == (4,), key
    assert info["gap"][0] == np.inf and info["time"] == 0.0


def test_ego_mode_controls_one_follower():
    env = gym.make("PlatoonGym/HeterogeneousEgo-v1")
    obs, info = env.reset(seed=4)
    assert obs.shape == (1, N_FEATURES) and env.action_space.shape == (1,)
    ego = info["ego"]
    assert 2 <= ego <= 4
    _, _, _, _, info = env.step(np.array([0.7]))
    assert info["u_commanded"][ego - 1] == pytest.approx(0.7 * info["u_max"][ego - 1])


# --- bad input ------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "kwargs,field",
    [
        (dict(tau=0.0), "tau"),
        (dict(tau=-1.0), "tau"),
        (dict(tau=[1.0, 1.0, np.nan, 1.0]), "tau"),
        (dict(h=0.0), "h"),
        (dict(h=[0.5, -0.5, 0.5, 0.5]), "h"),
        (dict(n_trucks=1), "n_trucks"),
        (dict(n_trucks=2.5), "n_trucks"),
        (dict(tau=[1.0, 1.0]), "tau"),
        (dict(L=[16.5] * 5), "L"),
        (dict(u_max=0.0), "u_max"),
        (dict(u_min=1.0), "u_min"),
        (dict(dt=0.0), "dt"),
        (dict(dt=float("inf")), "dt"),
        (dict(duration=-1.0), "duration"),
        (dict(scenario="meteor"), "scenario"),
        (dict(scenario="brake", scenario_params={"depht": 2.0}), "depht"),
        (dict(scenario="brake", scenario_params={"depth": -2.0}), "depth"),
        (dict(order="sideways"), "order"),
        (dict(order_scope="leader"), "order_scope"),
        (dict(randomize={"mass": (1, 2)}), "mass"),
        (dict(randomize={"tau": (1.0, 0.5)}), "tau"),
        (dict(reward_weights={"speed": 1.0}), "speed"),
        (dict(reward_weights={"jerk": -1.0}), "jerk"),
        (dict(control="some"), "control"),
        (dict(control="ego", ego=1), "ego"),
        (dict(follower_baseline="pid"), "follower_baseline"),
        (dict(leader_poles=(-1.0, -1.0)), "poles"),
        (dict(leader_saturation="soft"), "leader_saturation"),
        (dict(render_mode="ascii"), "render_mode"),
    ],
)
def test_bad_constructor_arguments_name_the_field(kwargs, field):
    with pytest.raises(ValueError, match=field):
        gym.make("PlatoonGym/Thesis-v1", **kwargs)


def test_unknown_kwarg_rejected():
    with pytest.raises(TypeError, match="tau_max"):
        gym.make("PlatoonGym/Thesis-v1", tau_max=2.0)


@pytest.mark.parametrize("action", [np.array([np.nan, 0, 0]), np.array([0, np.inf, 0])])
def test_non_finite_actions_rejected(action):
    env = gym.make("PlatoonGym/Thesis-v1")
    env.reset(seed=0)
    with pytest.raises(ValueError, match="action must be finite"):
        env.step(action)


@pytest.mark.parametrize("action", [np.zeros(2), np.zeros((3, 2)), "fast"])
def test_wrong_shaped_actions_rejected(action):
    env = gym.make("PlatoonGym/Thesis-v1")
    env.reset(seed=0)
    with pytest.raises(ValueError, match="action"):
        env.step(action)


def test_step_before_reset_rejected():
    with pytest.raises(RuntimeError, match="reset"):
        gym.make("PlatoonGym/Thesis-v1", disable_env_checker=True).unwrapped.step(np.zeros(3))


def test_bad_reset_options_rejected():
    env = gym.make("PlatoonGym/Thesis-v1")
    with pytest.raises(ValueError, match="sceanrio"):
        env.reset(options={"sceanrio": "brake"})
    with pytest.raises(ValueError, match="unknown scenario"):
        env.reset(options={"scenario": "meteor"})


def test_extreme_actions_never_produce_nan():
    env = gym.make("PlatoonGym/Heterogeneous-v1", duration=60.0)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    for _ in range(600):
        obs, reward, terminated, truncated, info = env.step(rng.choice([-1e6, 1e6], size=3))
        assert np.all(np.isfinite(obs)) and np.isfinite(reward)
        if terminated or truncated:
            env.reset()


@pytest.mark.parametrize("env_kwargs", [{}, dict(v2v_delay=0.2, v2v_loss=0.1)])
def test_every_info_array_of_a_step_is_new_and_stays_as_it_was(env_kwargs):
    """Gymnasium's checker refuses two calls' arrays that share memory, and a caller may keep an info."""
    env = gym.make("PlatoonGym/Heterogeneous-v1", **env_kwargs)
    _, info = env.reset(seed=0)
    infos = [info]
    for _ in range(3):
        infos.append(env.step(env.action_space.sample())[-1])
    arrays = [{k: v for k, v in info.items() if isinstance(v, np.ndarray)} for info in infos]
    kept = [{k: v.copy() for k, v in a.items()} for a in arrays]
    assert {"v2v_delivered", "v2v_message_age", "tau", "gap"} <= set(arrays[0])
    for earlier, later in zip(arrays, arrays[1:]):
        for key in earlier:
            assert not np.shares_memory(earlier[key], later[key]), key
    for a, copies in zip(arrays, kept):
        for key, value in copies.items():
            np.testing.assert_array_equal(a[key], value, err_msg=key)
