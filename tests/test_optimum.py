"""The clairvoyant optimum (platoon_gym.optimum) and the episode cost it minimises:
against a least-squares solution computed here from the model alone, against the
static feedback on unsaturated cases, and as a lower bound of every baseline
(a property test over random platoons and disturbances)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import scipy.linalg
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

pytest.importorskip("osqp")

import platoon_gym  # noqa: E402,F401  (registers the ids)
from platoon_gym.baselines import make_baseline  # noqa: E402
from platoon_gym.env import PlatoonEnv  # noqa: E402
from platoon_gym.optimum import clairvoyant_optimum, episode_cost  # noqa: E402
from platoon_gym.rewards import DEFAULT_REWARD_WEIGHTS  # noqa: E402
from platoon_gym.rollout import rollout  # noqa: E402

#: The optimum is polished by OSQP (the exact solution of its active set, up to round-off) and
#: replayed through the env, whose positions of a few hundred metres carry ~1e-13 m of round-off;
#: measured, the replayed cost and the QP's objective agree to ~1e-9 relative. A policy's cost
#: below the optimum's by more than this is a real violation, not the solver's accuracy.
COST_RTOL = 1e-6
UNSATURATED = dict(u_max=20.0, u_min=-20.0)


def zoh(tau: float, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """The exact step of (s, V, a) under a held input, from scipy's expm of the continuous
    model (not from platoon_gym.dynamics): x(k+1) = F x(k) + g u."""
    generator = np.zeros((4, 4))
    generator[0, 1] = generator[1, 2] = 1.0
    generator[2, 2], generator[2, 3] = -1.0 / tau, 1.0 / tau
    step = scipy.linalg.expm(generator * dt)
    return step[:3, :3], step[:3, 3]


def residuals(inputs: np.ndarray, start: dict, leader_s: np.ndarray, leader_v: np.ndarray, dt: float) -> np.ndarray:
    """The cost's weighted residuals for follower inputs (steps, n): simulated truck by truck
    in absolute positions, e = s_{i-1} - s_i - L_i - r_i - h_i V_i, every term as the env's
    reward weighs it (averaged over the followers), so that cost = sum(residuals^2)."""
    steps, n = inputs.shape
    w = DEFAULT_REWARD_WEIGHTS
    out = []
    ahead_s, ahead_v = leader_s, leader_v
    for j in range(n):
        i = j + 1
        f, g = zoh(start["tau"][i], dt)
        x = np.array([start["position"][i], start["speed"][i], start["acceleration"][i]])
        s, v, a = [x[0]], [x[1]], [x[2]]
        for k in range(steps):
            x = f @ x + g * inputs[k, j]
            s.append(x[0]), v.append(x[1]), a.append(x[2])
        s, v, a = map(np.asarray, (s, v, a))
        e = ahead_s - s - start["L"][i] - start["r"][i] - start["h"][i] * v
        terms = [(w["spacing_error"], e[1:]), (w["relative_speed"], ahead_v[1:] - v[1:]),
                 (w["control_effort"], inputs[:, j]), (w["jerk"], np.diff(a) / dt)]  # fmt: skip
        out += [np.sqrt(weight / n) * term for weight, term in terms]
        ahead_s, ahead_v = s, v
    return np.concatenate(out)


def test_small_unconstrained_case_is_the_least_squares_solution() -> None:
    """3 trucks, 6 steps, nothing saturates and no gap comes near 0: the optimum's commands
    are the least-squares minimiser of the cost, computed from the model with numpy."""
    env = PlatoonEnv(n_trucks=3, tau=[0.5, 0.9, 0.6], h=[0.5, 0.6, 0.4], **UNSATURATED, scenario="brake",
                     scenario_params={"depth": 2.0, "duration": 0.3, "start": 0.1}, duration=0.6,
                     initial_spacing_error_std=0.5)  # fmt: skip
    optimum = clairvoyant_optimum(env, seed=3)
    start = {name: np.asarray(value) for name, value in env.reset(seed=3)[1].items() if name in
             ("position", "speed", "acceleration", "tau", "h", "r", "L")}  # fmt: skip
    # the leader does not read its followers: any inputs give the same leader
    leader = rollout(env, make_baseline("acc"), seed=3)
    np.testing.assert_array_equal(leader.position[:, 0], optimum.position[:, 0])
    steps, n = optimum.n_steps, 2
    leader_s, leader_v = leader.position[:, 0], leader.speed[:, 0]
    offset = residuals(np.zeros((steps, n)), start, leader_s, leader_v, env.dt)
    columns = []
    for index in range(steps * n):  # the residuals are affine in the inputs: their matrix, column by column
        unit = np.zeros(steps * n)
        unit[index] = 1.0
        columns.append(residuals(unit.reshape(steps, n), start, leader_s, leader_v, env.dt) - offset)
    matrix = np.stack(columns, axis=1)
    best = np.linalg.lstsq(matrix, -offset, rcond=None)[0].reshape(steps, n)
    np.testing.assert_allclose(optimum.u_commanded[:, 1:], best, rtol=0, atol=1e-6)
    assert np.all(np.abs(best) < 20.0) and optimum.gap[:, 1:].min() > 5.0  # nothing was active
    least = float(np.sum((offset + matrix @ best.ravel()) ** 2))
    assert episode_cost(optimum) == pytest.approx(least, rel=1e-9)


def test_episode_cost_is_minus_the_rewards_without_the_collision_term() -> None:
    env = PlatoonEnv(n_trucks=4, randomize={"tau": (0.4, 1.2)}, order="ascending", u_max=1.0, u_min=-3.5,
                     scenario="brake", scenario_params={"depth": 6.0, "duration": 3.0, "start": 1.0}, duration=8.0)
    kept = rollout(env, make_baseline("static_feedback"), seed=1)
    assert not kept.terminated
    assert episode_cost(kept) == pytest.approx(-kept.reward.sum(), rel=1e-12)
    weights = {"spacing_error": 2.0, "relative_speed": 0.0, "control_effort": 0.5, "jerk": 0.01}
    reweighted = PlatoonEnv(n_trucks=4, randomize={"tau": (0.4, 1.2)}, order="ascending", u_max=1.0, u_min=-3.5,
                            scenario="brake", scenario_params={"depth": 6.0, "duration": 3.0, "start": 1.0},
                            duration=8.0, reward_weights=weights)  # fmt: skip
    other = rollout(reweighted, make_baseline("static_feedback"), seed=1)
    assert episode_cost(other, weights) == pytest.approx(-other.reward.sum(), rel=1e-12)
    assert episode_cost(other, weights) != pytest.approx(episode_cost(other), rel=1e-3)
    crash = PlatoonEnv(n_trucks=4, tau=[0.4, 1.2, 0.9, 0.7], u_max=1.3, u_min=[-7.0, -2.5, -2.5, -2.5], h=0.3,
                       scenario="brake", scenario_params={"depth": 7.0, "duration": 3.0, "start": 1.0})
    crashed = rollout(crash, make_baseline("static_feedback"), seed=0)
    assert crashed.terminated
    assert episode_cost(crashed) == pytest.approx(-crashed.reward.sum() - DEFAULT_REWARD_WEIGHTS["collision"],
                                                  rel=1e-12)


@pytest.mark.parametrize("order", ["ascending", "descending", "random"])
def test_unsaturated_optimum_costs_no_more_than_the_static_feedback(order: str) -> None:
    env = PlatoonEnv(n_trucks=4, randomize={"tau": (0.4, 1.2)}, order=order, **UNSATURATED, scenario="brake",
                     scenario_params={"depth": 3.0, "duration": 2.0, "start": 1.0}, duration=10.0)
    for seed in (0, 1):
        static = rollout(env, make_baseline("static_feedback"), seed=seed)
        optimum = clairvoyant_optimum(env, seed=seed)
        assert not static.terminated and not optimum.terminated
        assert np.max(np.abs(static.u_commanded[:, 1:])) < 20.0  # unsaturated indeed
        assert episode_cost(optimum) <= episode_cost(static) * (1 + COST_RTOL)
        assert episode_cost(optimum) < 0.9 * episode_cost(static)  # and not by a hair: it knows the leader


def test_optimum_through_gym_make_and_without_a_seed() -> None:
    """A gym.make wrapper works, and seed=None replays the episode the env's own generator draws."""
    env = gym.make("PlatoonGym/Heterogeneous-v1", duration=5.0)
    env.reset(seed=5)  # the generator now stands somewhere inside its stream
    traj = clairvoyant_optimum(env)
    assert traj.n_steps == 50 and traj.label == "optimum"
    again = gym.make("PlatoonGym/Heterogeneous-v1", duration=5.0)
    again.reset(seed=5)
    np.testing.assert_array_equal(rollout(again, make_baseline("acc")).position[:, 0], traj.position[:, 0])


def test_optimum_episode_ends_where_the_env_ends_it() -> None:
    """A TimeLimit wrapper's steps, and a leader whose controller winds up (tau_1 = 0.1 s under
    limits of 1 m/s^2, docs/model.md section 3): the episode ends there whatever the followers do."""
    assert clairvoyant_optimum(gym.make("PlatoonGym/Heterogeneous-v1", max_episode_steps=30), seed=0).n_steps == 30
    with pytest.warns(UserWarning, match="right-half-plane zero"):
        env = PlatoonEnv(n_trucks=4, tau=[0.1, 1.0, 1.0, 1.0], u_max=1.0, u_min=-1.0, scenario="thesis")
        static = rollout(env, make_baseline("static_feedback"), seed=0)
    optimum = clairvoyant_optimum(env, seed=0)
    assert optimum.n_steps == static.n_steps < 300 and optimum.terminated and static.terminated
    assert episode_cost(optimum) <= episode_cost(static)


def test_optimum_needs_control_all_and_a_platoon_env() -> None:
    with pytest.raises(ValueError, match="control='all'"):
        clairvoyant_optimum(PlatoonEnv(control="ego"), seed=0)
    with pytest.raises(ValueError, match="PlatoonEnv"):
        clairvoyant_optimum(gym.make("CartPole-v1"), seed=0)
    with pytest.raises(ValueError, match="margin"):
        clairvoyant_optimum(PlatoonEnv(), seed=0, margin=-1.0)


def test_ten_trucks_thirty_seconds_in_seconds() -> None:
    """The brief's size: 9 followers x 300 steps, one QP of 13,500 variables."""
    import time

    env = PlatoonEnv(n_trucks=10, randomize={"tau": (0.4, 1.2)}, order="random", u_max=1.0, u_min=-3.5,
                     scenario="brake", scenario_params={"depth": 6.0, "duration": 3.0, "start": 1.0})
    start = time.perf_counter()
    traj = clairvoyant_optimum(env, seed=0)
    assert traj.n_steps == 300 and not traj.terminated
    assert time.perf_counter() - start < 20.0  # ~1-2 s measured on a 2-core machine


POLICIES = ("static_feedback", "cacc", "acc", "mpc")


@st.composite
def cases(draw) -> tuple[dict, int]:
    n = draw(st.integers(3, 5))
    scenario = draw(st.sampled_from(["brake", "sinusoid", "thesis"]))
    if scenario == "brake":
        params = {"depth": draw(st.floats(1.0, 7.0)), "duration": draw(st.floats(0.5, 3.0)),
                  "start": draw(st.floats(0.0, 1.5))}  # fmt: skip
    elif scenario == "sinusoid":
        params = {"amplitude": draw(st.floats(0.3, 2.0)), "frequency": draw(st.floats(0.1, 0.6)), "start": 0.0}
    else:
        params = {}
    follower_u_min = draw(st.sampled_from([-2.5, -3.5, -6.0]))
    # a leader that can brake harder than its followers (weak_followers) makes some policies collide
    leader_u_min = draw(st.sampled_from([follower_u_min, -7.0]))
    kwargs = dict(n_trucks=n, randomize={"tau": (0.4, 1.2)}, order=draw(st.sampled_from(["ascending", "descending",
                  "random"])), order_scope="followers", u_max=draw(st.sampled_from([1.0, 1.3, 5.0])),
                  u_min=[leader_u_min] + [follower_u_min] * (n - 1), h=draw(st.sampled_from([0.3, 0.5, 0.8])),
                  scenario=scenario, scenario_params=params, duration=draw(st.sampled_from([3.0, 5.0])))  # fmt: skip
    return kwargs, draw(st.integers(0, 10_000))


#: the default suite's emergency brake, cut at 5 s: -7 m/s^2 ahead of followers limited to -2.5,
#: where the static feedback, the CACC and the MPC collide and the optimum does not
EMERGENCY = (dict(n_trucks=4, tau=[1.2, 0.9333, 0.6667, 0.4], h=0.3, u_max=1.3, u_min=[-7.0, -2.5, -2.5, -2.5],
                  scenario="brake", scenario_params={"depth": 7.0, "duration": 3.0, "start": 1.0}, duration=5.0), 0)


@settings(max_examples=25, deadline=None, derandomize=True, database=None,
          suppress_health_check=[HealthCheck.too_slow])  # fmt: skip
@given(cases())
@example(EMERGENCY)
def test_no_baseline_beats_the_optimum(case: tuple[dict, int]) -> None:
    """The optimum's cost is never above a policy's that finishes its episode without a
    collision (a colliding episode is shorter, so its cost is not comparable), and when one
    policy keeps every gap, so does the optimum."""
    kwargs, seed = case
    env = PlatoonEnv(**kwargs)
    optimum = clairvoyant_optimum(env, seed=seed)
    best = episode_cost(optimum)
    collided = []
    for name in POLICIES:
        traj = rollout(env, make_baseline(name, dt=env.dt), seed=seed)
        if traj.terminated:
            collided.append(name)
            continue
        assert best <= episode_cost(traj) * (1 + COST_RTOL), name
    if len(collided) < len(POLICIES):
        assert not optimum.terminated
    if case is EMERGENCY:  # the example exercises the other branch: policies that collide
        assert {"static_feedback", "cacc", "mpc"} <= set(collided) and not optimum.terminated
