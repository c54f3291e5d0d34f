"""Regression tests of the issue "hostile-input hardening": each test feeds one
reproduction from it, exactly as reported, and asserts either the clear error
(a ValueError or TypeError whose message names the field and its allowed
range) or the correct, finite result."""

from __future__ import annotations

import time
import warnings

import gymnasium as gym
import numpy as np
import pytest

import platoon_gym  # registers the ids
from platoon_gym.actions import ACTION_BOUND

THESIS, HETEROGENEOUS = "PlatoonGym/Thesis-v1", "PlatoonGym/Heterogeneous-v1"
TAU_RANGE = r"tau must be a finite number in \[0\.05, 100\] \[s\]"
#: the shortest driveline lag a reset may draw: the schema's lower bound of tau
TAU_MIN = 0.05


def make_vec(env_id: str = THESIS, num_envs: int = 2, **kwargs):
    return gym.make_vec(env_id, num_envs=num_envs, vectorization_mode="vector_entry_point", **kwargs)


def steps_finite(env: gym.Env, action: np.ndarray, n: int = 300) -> list[dict]:
    """Step ``n`` times (resetting when an episode ends); assert every observation and reward is finite."""
    obs, info = env.reset(seed=0)
    infos = []
    for _ in range(n):
        obs, reward, terminated, truncated, info = env.step(action)
        assert np.all(np.isfinite(obs)) and np.isfinite(reward)
        infos.append(info)
        if terminated or truncated:
            env.reset()
    return infos


# --- a driveline lag too short for the leader's loop ---------------------------------------


@pytest.mark.parametrize("tau", [1e-9, 1e-3])
def test_make_with_tiny_tau_names_tau_and_its_range(tau):
    """gym.make("PlatoonGym/Thesis-v1", tau=1e-9) (and 1e-3) gave -inf observations and a
    leader going from 20 to 170 m/s; now it is refused at make."""
    with pytest.raises(ValueError, match=TAU_RANGE):
        gym.make(THESIS, tau=tau)


def test_randomized_tiny_tau_names_randomize_tau_and_its_range():
    """gym.make("PlatoonGym/Thesis-v1", randomize={"tau": (1e-9, 1e-8)})."""
    with pytest.raises(ValueError, match=r"randomize\['tau'\] must be a finite number in \[0\.05, 100\]"):
        gym.make(THESIS, randomize={"tau": (1e-9, 1e-8)})


@pytest.mark.parametrize(
    "kwargs,message",
    [({"tau": 1e-9}, TAU_RANGE), ({"tau": 1e-3}, TAU_RANGE),
     ({"randomize": {"tau": (1e-9, 1e-8)}}, r"randomize\['tau'\] must be a finite number in \[0\.05, 100\]")],
)  # fmt: skip
def test_vector_env_with_tiny_tau_names_tau_and_its_range(kwargs, message):
    """gym.make_vec("PlatoonGym/Thesis-v1", num_envs=2, vectorization_mode="vector_entry_point", tau=1e-9)."""
    with pytest.raises(ValueError, match=message):
        make_vec(**kwargs)


def test_the_shortest_allowed_tau_stays_finite():
    """The boundary of the fix above. Followers at tau = 0.05 s run a whole episode with the
    leader at its speed; a leader at 0.05 s with the default gains winds up, as documented
    (docs/model.md section 3): the episode ends with info["leader_diverged"] long before
    anything overflows, and never with a non-finite observation."""
    infos = steps_finite(gym.make(THESIS, tau=[1.0] + [TAU_MIN] * 3), np.zeros(3), n=300)
    assert not any(info["leader_diverged"] or info["collision"] for info in infos)
    assert max(abs(info["speed"][0] - 20.0) for info in infos) < 2.0  # the thesis case dips by about 1 m/s
    env = gym.make(THESIS, tau=TAU_MIN)
    with pytest.warns(UserWarning, match="right-half-plane zero"):
        env.reset(seed=0)
    infos = steps_finite(env, np.zeros(3), n=100)
    assert infos[-1]["time"] < 30.0 and any(info["leader_diverged"] for info in infos)
    assert max(abs(info["speed"][0] - 20.0) for info in infos) < 5.0


# --- leader poles ---------------------------------------------------------------------------

POLES_RANGE = r"leader_poles must be stable, real part <= -0\.001 rad/s, with \|p\| <= 50 rad/s"


@pytest.mark.parametrize(
    "poles,message",
    [((-1e6,) * 3, POLES_RANGE),
     ((0, 0, 0), POLES_RANGE),
     (None, r"leader_poles must be a sequence of 3 numbers"),
     ("abc", r"leader_poles must be a sequence of 3 numbers")],
)  # fmt: skip
def test_bad_leader_poles_name_leader_poles(poles, message):
    """gym.make("PlatoonGym/Thesis-v1", leader_poles=...) with (-1e6,)*3, (0,0,0), None, 'abc'."""
    with pytest.raises(ValueError, match=message):
        gym.make(THESIS, leader_poles=poles)


# --- an explicit value against the registered randomisation ----------------------------------


def test_explicit_tau_conflicts_loudly_with_the_registered_randomisation():
    """gym.make("PlatoonGym/Heterogeneous-v1", tau=0.5): the id draws tau, so which should win?"""
    with pytest.raises(ValueError, match=r"tau given a value and also randomised .*randomize=\{\} for none"):
        gym.make(HETEROGENEOUS, tau=0.5)


def test_explicit_tau_with_randomisation_switched_off_is_that_tau_for_every_truck():
    """gym.make("PlatoonGym/Heterogeneous-v1", tau=0.5, randomize={})."""
    env = gym.make(HETEROGENEOUS, tau=0.5, randomize={})
    for seed in range(3):
        _, info = env.reset(seed=seed)
        np.testing.assert_array_equal(info["tau"], 0.5)
    assert np.all(env.step(np.zeros(3))[4]["tau"] == 0.5)


# --- finite but huge actions ----------------------------------------------------------------

HUGE_ACTIONS = [2.6e38, float(np.finfo(np.float32).max), 1e308, -1e308]


@pytest.mark.parametrize("value", HUGE_ACTIONS)
@pytest.mark.parametrize("env_id", [THESIS, HETEROGENEOUS, "PlatoonGym/ThesisEgo-v1"])
def test_huge_finite_actions_saturate_with_finite_observation_and_reward(env_id, value):
    """env.step(np.full(n, a)) for a in 2.6e38, float32 max, 1e308, -1e308: the documented
    behaviour (platoon_gym.actions) is saturation, the demand recorded at ACTION_BOUND x the limit."""
    env = gym.make(env_id)
    shape = env.action_space.shape
    for action in (np.full(shape, value), np.full(shape, value, dtype=np.float32) if abs(value) < 3.5e38 else None):
        if action is None:
            continue
        info = steps_finite(env, action, n=60)[0]
        controlled = [info["ego"] - 1] if "ego" in info else slice(1, None)
        limit = info["u_max"] if value > 0 else info["u_min"]
        np.testing.assert_array_equal(info["u_commanded"][controlled], ACTION_BOUND * limit[controlled])
        np.testing.assert_array_equal(info["u_applied"][controlled], limit[controlled])


@pytest.mark.parametrize("value", HUGE_ACTIONS)
def test_huge_finite_actions_in_the_vector_env_saturate(value):
    """The same actions through gym.make_vec(..., vectorization_mode="vector_entry_point")."""
    envs = make_vec(HETEROGENEOUS, num_envs=3)
    envs.reset(seed=0)
    for _ in range(300):  # through the autoresets of NEXT_STEP
        obs, reward, _, _, info = envs.step(np.full((3, 3), value))
        assert np.all(np.isfinite(obs)) and np.all(np.isfinite(reward))
    limit = info["u_max"] if value > 0 else info["u_min"]
    np.testing.assert_array_equal(info["u_commanded"][:, 1:], ACTION_BOUND * limit[:, 1:])


# --- reward weights, duration, scenario parameters --------------------------------------------


def test_huge_reward_weight_names_reward_weights_and_its_range():
    """gym.make("PlatoonGym/Thesis-v1", reward_weights={"spacing_error": 1e308})."""
    with pytest.raises(ValueError, match=r"reward_weights\['spacing_error'\] must be a finite number in \[0, 1e\+06\]"):
        gym.make(THESIS, reward_weights={"spacing_error": 1e308})


def test_huge_duration_names_duration_and_its_range():
    """gym.make("PlatoonGym/Thesis-v1", duration=1e300)."""
    with pytest.raises(ValueError, match=r"duration must be a finite number in \(0, 1e\+07\] \[s\]"):
        gym.make(THESIS, duration=1e300)


START_RANGE = r"scenario parameter start must be a finite number in \[0, 1e\+07\] \[s\], got 1e\+308"


def test_huge_brake_start_at_make_names_start_and_its_range():
    """gym.make("PlatoonGym/Thesis-v1", scenario="brake", scenario_params={"start": 1e308})."""
    with pytest.raises(ValueError, match=START_RANGE):
        gym.make(THESIS, scenario="brake", scenario_params={"start": 1e308})


@pytest.mark.parametrize("vector", [False, True])
def test_huge_brake_start_in_reset_options_names_start_and_leaves_the_env_usable(vector):
    """env.reset(options={"scenario": "brake", "scenario_params": {"start": 1e308}})."""
    env = make_vec() if vector else gym.make(THESIS)
    with pytest.raises(ValueError, match=START_RANGE):
        env.reset(seed=0, options={"scenario": "brake", "scenario_params": {"start": 1e308}})
    with pytest.raises(RuntimeError, match="reset"):
        env.step(env.action_space.sample() * 0)  # the failed reset started nothing
    env.reset(seed=0, options={"scenario": "brake", "scenario_params": {"start": 1e7}})  # the bound itself is fine
    obs = env.step(env.action_space.sample() * 0)[0]
    assert np.all(np.isfinite(obs))


def test_text_brake_depth_names_depth_and_its_range():
    """gym.make("PlatoonGym/Thesis-v1", scenario="brake", scenario_params={"depth": "abc"})."""
    with pytest.raises(ValueError, match=r"scenario parameter depth must be a finite number in \(0, 50\] .*'abc'"):
        gym.make(THESIS, scenario="brake", scenario_params={"depth": "abc"})


@pytest.mark.parametrize(
    "scenario,params,message",
    [("stop_and_go", {"cycles": 10**7}, r"scenario parameter cycles must be an integer in 1\.\.500, got 10000000"),
     ("random", {"n_components": 10**7}, r"scenario parameter n_components must be an integer in 1\.\.1000")],
)  # fmt: skip
@pytest.mark.parametrize("where", ["make", "reset"])
def test_a_huge_term_count_is_refused_promptly(scenario, params, message, where):
    """scenario="stop_and_go", scenario_params={"cycles": 10**7} and scenario="random",
    scenario_params={"n_components": 10**7}: a hang guard (not a speed goal), at make and at reset."""
    start = time.perf_counter()
    with pytest.raises(ValueError, match=message):
        if where == "make":
            gym.make(THESIS, scenario=scenario, scenario_params=params)
        else:
            gym.make(THESIS).reset(seed=0, options={"scenario": scenario, "scenario_params": params})
    assert time.perf_counter() - start < 5.0


def test_stop_and_go_cycles_error_gives_the_range_cycles_really_has():
    """cycles=501 is 1002 pulses: the message must not claim 1..1000."""
    with pytest.raises(ValueError, match=r"cycles must be an integer in 1\.\.500, got 501"):
        gym.make(THESIS, scenario="stop_and_go", scenario_params={"cycles": 501})
    gym.make(THESIS, scenario="stop_and_go", scenario_params={"cycles": 500}).reset(seed=0)


# --- the vector env's per-sub-env arguments --------------------------------------------------


def test_per_env_kwargs_of_strings_names_per_env_kwargs():
    """gym.make_vec("PlatoonGym/Thesis-v1", num_envs=2, vectorization_mode="vector_entry_point",
    per_env_kwargs=["a", "b"])."""
    with pytest.raises(ValueError, match=r"per_env_kwargs\[0\] must be a dict of PlatoonEnv arguments"):
        make_vec(per_env_kwargs=["a", "b"])


@pytest.mark.parametrize("per_env_kwargs", [5, "ab", {"a": {}, "b": {}}])
def test_per_env_kwargs_that_is_no_list_names_per_env_kwargs(per_env_kwargs):
    """per_env_kwargs=5 raised "object of type 'int' has no len()"; a str or dict was read entry by entry."""
    with pytest.raises(ValueError, match=r"per_env_kwargs must be a list of num_envs = 2 dicts"):
        make_vec(per_env_kwargs=per_env_kwargs)


@pytest.mark.parametrize(
    "entry,error,message",
    [({"tau": 1e-9}, ValueError, r"per_env_kwargs\[1\]: " + TAU_RANGE),
     ({"tau_max": 2.0}, TypeError, r"per_env_kwargs\[1\]: unknown argument\(s\) tau_max")],
)  # fmt: skip
def test_a_bad_sub_env_argument_names_its_entry(entry, error, message):
    with pytest.raises(error, match=message):
        make_vec(per_env_kwargs=[{}, entry])


# --- a failed first reset under gym.make's defaults ------------------------------------------


def test_a_failed_first_reset_through_make_leaves_the_env_usable():
    """e = gym.make("PlatoonGym/Thesis-v1"); e.reset(seed=0, options={"scenario": "nope"}) raises;
    then e.reset(seed=0); e.step(np.zeros(3)) crashed in Gymnasium's PassiveEnvChecker with
    "cannot unpack non-iterable NoneType" (it records its one reset check before the reset
    has returned). The ids are registered without it (platoon_gym.registration)."""
    e = gym.make(THESIS)
    with pytest.raises(ValueError, match="unknown scenario 'nope'"):
        e.reset(seed=0, options={"scenario": "nope"})
    obs, _ = e.reset(seed=0)
    obs2, reward, terminated, truncated, info = e.step(np.zeros(3))
    assert obs2.shape == obs.shape and np.isfinite(reward) and not (terminated or truncated)
    assert info["disturbance"] == -1.0  # the registered scenario, not the refused one


def test_the_env_itself_refuses_step_after_a_failed_reset_and_recovers():
    env = gym.make(THESIS).unwrapped
    for first in (True, False):  # a failed first reset, and a failed reset mid-episode
        with pytest.raises(ValueError, match="unknown scenario 'nope'"):
            env.reset(seed=0, options={"scenario": "nope"})
        with pytest.raises(RuntimeError, match="call reset"):
            env.step(np.zeros(3))
        env.reset(seed=0)
        env.step(np.zeros(3))


@pytest.mark.parametrize("mode", ["vector_entry_point", "sync"])
def test_a_failed_first_reset_of_make_vec_leaves_it_usable(mode):
    envs = gym.make_vec(THESIS, num_envs=2, vectorization_mode=mode)
    with pytest.raises(ValueError, match="unknown scenario 'nope'"):
        envs.reset(seed=0, options={"scenario": "nope"})
    envs.reset(seed=0)
    _, reward, _, _, _ = envs.step(np.zeros((2, 3)))
    assert reward.shape == (2,) and np.all(np.isfinite(reward))
    envs.close()


def test_the_ids_leave_the_passive_checker_to_the_test_suite():
    """tests/test_env.py runs check_env on every id instead. The checker stays available on
    request; the skip says when Gymnasium has fixed it, so the ids may turn it back on."""
    for env_id in platoon_gym.ENV_IDS:
        assert gym.spec(env_id).disable_env_checker is True
        assert not _wrapped_in(gym.make(env_id), gym.wrappers.PassiveEnvChecker)
    checked = gym.make(THESIS, disable_env_checker=False)
    assert _wrapped_in(checked, gym.wrappers.PassiveEnvChecker)
    with pytest.raises(ValueError, match="nope"):
        checked.reset(seed=0, options={"scenario": "nope"})
    checked.reset(seed=0)
    try:
        checked.step(np.zeros(3))
    except TypeError as exc:
        assert "cannot unpack non-iterable NoneType" in str(exc)
    else:
        pytest.skip("Gymnasium's PassiveEnvChecker survives a failed first reset now: the ids may use it again")


def _wrapped_in(env: gym.Env, wrapper: type) -> bool:
    while isinstance(env, gym.Wrapper):
        if isinstance(env, wrapper):
            return True
        env = env.env
    return False


# --- found by tests/test_properties.py -------------------------------------------------------


def test_a_subnormal_input_limit_is_refused_naming_it_and_its_range():
    """Hypothesis: gym.make(THESIS, n_trucks=2, tau=None, u_max=[1.0, 5e-324], randomize={"h": (1.0, 2.0)},
    control="ego", dt=1.0, duration=1.0) was accepted, and the ego baseline's normalised action
    u / u_max overflowed ("overflow encountered in command_to_action") on the first step."""
    with pytest.raises(ValueError, match=r"u_max\[1\] must be a finite number in \[0\.001, 1000\] \[m/s\^2\], got 5e-324"):
        gym.make(THESIS, n_trucks=2, tau=None, u_max=[1.0, 5e-324], randomize={"h": (1.0, 2.0)}, control="ego",
                 dt=1.0, duration=1.0)  # fmt: skip
    with pytest.raises(ValueError, match=r"u_min must be a finite number in \[-1000, -0\.001\]"):
        gym.make(THESIS, u_min=-5e-324)
    with pytest.raises(ValueError, match=r"randomize\['u_max'\] must be a finite number in \[0\.001, 1000\]"):
        gym.make(THESIS, randomize={"u_max": (0.0005, 1.0)})


@pytest.mark.parametrize("baseline", ["cacc", "acc", "static_feedback"])
def test_the_smallest_input_limit_runs_the_ego_baselines_without_overflow(baseline):
    env = gym.make(THESIS, n_trucks=3, u_max=[1.0, 1e-3, 1e-3], u_min=-1e-3, control="ego", ego=2,
                   follower_baseline=baseline, dt=1.0, duration=30.0)  # fmt: skip
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        steps_finite(env, np.array([1e308]), n=60)


@pytest.mark.parametrize(
    "value", [["1.0", "1.0", "1.0", "1.0"], True, [True, 1.0, 1.0, 1.0], np.array([1, 0, 1, 1], dtype=bool), [1j] * 4,
              [1.0, None, 1.0, 1.0]],
)  # fmt: skip
def test_per_truck_values_must_be_real_numbers(value):
    """Hypothesis: u_max=['1.0', '1.0'] was accepted (numpy's cast read the strings), as was tau=True (1 s)."""
    with pytest.raises(ValueError, match=r"tau must be a number or a sequence of 4 numbers"):
        gym.make(THESIS, tau=value)


def test_per_truck_values_of_other_real_types_still_work():
    from fractions import Fraction

    info = gym.make(THESIS, tau=[Fraction(1, 2), 1, np.float32(0.75), np.int64(2)]).reset(seed=0)[1]
    np.testing.assert_array_equal(info["tau"], [0.5, 1.0, 0.75, 2.0])


@pytest.mark.parametrize(
    "poles",
    [(-1e-323, -0.4161468365471424 + 0.9092974268256817j, -0.4161468365471424 - 0.9092974268256817j),
     (-1e-300,) * 3, (-1e-4, -1.0, -1.0), (-1.0, -1e-9 + 1j, -1e-9 - 1j)],
)  # fmt: skip
def test_a_pole_too_slow_to_settle_is_refused_naming_leader_poles(poles):
    """Hypothesis: gym.make(THESIS, n_trucks=2, tau=0.5, leader_poles=(-1e-323, -0.416+0.909j,
    -0.416-0.909j), dt=1.0, duration=1.0).reset(seed=0) raised ZeroDivisionError in
    platoon_gym/leader.py: the pole underflowed the leader's integral gain k1 to 0."""
    with pytest.raises(ValueError, match=POLES_RANGE):
        gym.make(THESIS, n_trucks=2, tau=0.5, leader_poles=poles, dt=1.0, duration=1.0)


def test_the_slowest_allowed_leader_poles_run():
    env = gym.make(THESIS, n_trucks=2, tau=0.5, leader_poles=(-1e-3, -1e-3, -1e-3), dt=1.0, duration=30.0)
    steps_finite(env, np.zeros(1), n=60)


# --- the vector env's seeds, options and actions -----------------------------------------------


@pytest.mark.parametrize("seed", ["ab", [1, "x"], 2.5, True, {1: 2}, [True, 1]])
def test_vector_env_seed_of_a_wrong_type_names_seed(seed):
    """seed="ab" raised "invalid literal for int()", seed=2.5 "'float' object is not iterable"."""
    with pytest.raises(ValueError, match=r"seed must be None, an int or a list of num_envs = 2 ints"):
        make_vec().reset(seed=seed)


def test_vector_env_options_of_a_wrong_type_name_options():
    """options=5 raised "'int' object is not iterable"."""
    with pytest.raises(ValueError, match=r"options must be a dict or a list of num_envs = 2 dicts, got 5"):
        make_vec().reset(seed=0, options=5)


@pytest.mark.parametrize("actions", [[[0, 0, 0], [0, 0, "a"]], "x", np.zeros((2, 3), dtype=complex)])
def test_vector_env_non_real_actions_name_actions(actions):
    """[[0, 0, 0], [0, 0, "a"]] raised numpy's "could not convert string to float"; complex actions
    lost their imaginary part with only a warning."""
    envs = make_vec()
    envs.reset(seed=0)
    with pytest.raises(ValueError, match=r"actions must be real numbers with shape \(2, 3\)"):
        envs.step(actions)
    assert np.all(envs.step(np.zeros((2, 3)))[4]["time"] == pytest.approx(0.1))  # the refusal changed nothing


@pytest.mark.parametrize("action", [np.array([1j, 0, 0]), [1j, 0, 0]])
def test_complex_actions_are_refused(action):
    env = gym.make(THESIS)
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"action must be real numbers with shape \(3,\)"):
        env.step(action)

