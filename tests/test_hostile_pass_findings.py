"""Regression tests for what benchmarks/hostile_pass.py found after issue 10's first round:
integers beyond float's range, Fractions reaching the compiled step, the SB3 vector env's
unchecked actions, seeds and options, and baseline options without an upper bound."""

from __future__ import annotations

from fractions import Fraction

import gymnasium as gym
import numpy as np
import pytest

import platoon_gym  # noqa: F401
from platoon_gym.baselines import make_baseline
from platoon_gym.env import PlatoonEnv
from platoon_gym.sb3_vec_env import PlatoonSB3VecEnv

HUGE = 10**400  # a Python int no float holds


@pytest.mark.parametrize("field, value", [
    ("tau", HUGE), ("h", HUGE), ("u_max", HUGE), ("v2v_delay", HUGE), ("dt", HUGE), ("duration", HUGE),
    ("v_ref", HUGE), ("initial_spacing_error_std", HUGE), ("leader_poles", (HUGE,) * 3),
    ("reward_weights", {"spacing_error": HUGE}),
])
def test_an_integer_beyond_floats_range_names_its_field(field, value):
    with pytest.raises(ValueError, match=field) as error:
        PlatoonEnv(**{field: value})
    assert len(str(error.value)) < 400  # the 400 digits are not repeated


def test_a_huge_integer_action_names_action():
    env = PlatoonEnv()
    env.reset(seed=0)
    with pytest.raises(ValueError, match="action must be real numbers"):
        env.step([HUGE] * 3)


def test_a_fraction_v_ref_drives_the_same_episode_as_its_float():
    by_fraction, by_float = PlatoonEnv(v_ref=Fraction(41, 2)), PlatoonEnv(v_ref=20.5)
    a, _ = by_fraction.reset(seed=3)
    b, _ = by_float.reset(seed=3)
    for _ in range(5):
        a = by_fraction.step(np.full(3, 0.1))[0]
        b = by_float.step(np.full(3, 0.1))[0]
    np.testing.assert_array_equal(a, b)


@pytest.fixture
def sb3_vec():
    return PlatoonSB3VecEnv(2, env_id="PlatoonGym/Thesis-v1")


@pytest.mark.parametrize("actions, message", [
    (np.zeros(3), r"shape \(2, 3\).*got shape \(3,\)"),
    (np.zeros(9), r"shape \(2, 3\).*got shape \(9,\)"),
    (None, r"shape \(2, 3\)"),
    (["a"] * 6, "real numbers"),
    ([[1.0], [1.0, 2.0]], "real numbers"),
    (np.zeros((2, 3)) + 1j, "real numbers"),
])
def test_sb3_vec_env_bad_actions_name_actions_and_shape(sb3_vec, actions, message):
    sb3_vec.reset()
    with pytest.raises(ValueError, match="actions must .*" + message):
        sb3_vec.step_async(actions)


def test_sb3_vec_env_takes_flat_actions_of_the_right_size(sb3_vec):
    sb3_vec.seed(0)
    sb3_vec.reset()
    sb3_vec.step_async(np.zeros(6))
    flat = sb3_vec.step_wait()[0]
    other = PlatoonSB3VecEnv(2, env_id="PlatoonGym/Thesis-v1")
    other.seed(0)
    other.reset()
    other.step_async(np.zeros((2, 3)))
    np.testing.assert_array_equal(flat, other.step_wait()[0])


def test_sb3_vec_env_refuses_a_step_before_reset(sb3_vec):
    sb3_vec.step_async(np.zeros((2, 3)))
    with pytest.raises(RuntimeError, match=r"reset\(\)"):
        sb3_vec.step_wait()


@pytest.mark.parametrize("seed", ["x", -1, 1.5, True])
def test_sb3_vec_env_seed_must_be_a_non_negative_integer(sb3_vec, seed):
    with pytest.raises(ValueError, match="seed must be None or an integer >= 0"):
        sb3_vec.seed(seed)


@pytest.mark.parametrize("options", ["abc", [{}], 3])
def test_sb3_vec_env_options_must_be_mappings(sb3_vec, options):
    with pytest.raises(ValueError, match="options must be None, a mapping, or a list of 2 mappings"):
        sb3_vec.set_options(options)


def test_sb3_vec_env_options_per_sub_env_reach_the_reset(sb3_vec):
    sb3_vec.seed(0)
    sb3_vec.set_options([{"scenario": "brake", "scenario_params": {"start": 0.0, "depth": 3.0}}, None])
    sb3_vec.reset()
    sb3_vec.step_async(np.zeros((2, 3)))
    obs = sb3_vec.step_wait()[0]
    assert not np.array_equal(obs[0], obs[1])  # only the first platoon's leader brakes


@pytest.mark.parametrize("spec, message", [
    ({"name": "static_feedback", "margin": 1e308}, r"margin must be a number in \[0, 1000\]"),
    ({"name": "static_feedback", "margin": -1.0}, r"margin must be a number in \[0, 1000\]"),
    ({"name": "cacc", "poles": (1.0, 1.0, 1.0)}, r"poles must be stable"),
    ({"name": "cacc", "poles": (-1.0, 0.0, -1.0)}, r"poles must be stable"),
    ({"name": "mpc", "horizon": 100_000}, r"horizon must be an integer in 1\.\.1000"),
])
def test_baseline_options_out_of_range_are_named(spec, message):
    name = spec.pop("name")
    with pytest.raises(ValueError, match=message):
        make_baseline(name, dt=0.1, **spec)


def test_the_largest_allowed_margin_still_gives_finite_actions():
    env = gym.make("PlatoonGym/Thesis-v1")
    obs, _ = env.reset(seed=0)
    action, _ = make_baseline("static_feedback", dt=0.1, margin=1e3).predict(obs)
    assert np.all(np.isfinite(action))


@pytest.mark.parametrize("seeds", [[-1], [2**40]])
def test_evaluate_seeds_out_of_range_are_named(seeds):
    from platoon_gym.train import suites

    with pytest.raises(ValueError, match=r"seeds must be integers in \[0, 2\*\*32 - 1\]"):
        suites.get_suite("quick", seeds=seeds)


def test_ppo_refuses_sacs_automatic_entropy_coefficient():
    from platoon_gym.train.hyperparameter_types import HyperparameterError
    from platoon_gym.train.hyperparameters import validate_hyperparams

    with pytest.raises(HyperparameterError, match="ent_coef 'auto'.*SAC's; ppo takes a number"):
        validate_hyperparams("ppo", {"ent_coef": "auto"}, "test")
    validate_hyperparams("sac", {"ent_coef": "auto"}, "test")  # SAC's own
