"""The PettingZoo env (platoon_gym.multi_agent): PettingZoo's own API and seed
tests, the single env's trajectory bit for bit, the reward relation, copies,
bad inputs, and the shipped local policy driving every agent."""

from __future__ import annotations

import copy
import pickle
import re
from functools import reduce
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("pettingzoo")

from gymnasium.utils.env_checker import data_equivalence  # noqa: E402
from pettingzoo.test import parallel_api_test, parallel_seed_test  # noqa: E402

from platoon_gym import kernel  # noqa: E402
from platoon_gym.env import PlatoonEnv  # noqa: E402
from platoon_gym.multi_agent import parallel_env  # noqa: E402
from platoon_gym.observation import N_FEATURES  # noqa: E402
from platoon_gym.registration import HETEROGENEOUS  # noqa: E402
from platoon_gym.rewards import FOLLOWER_TERMS, REWARD_TERMS  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
HET = "PlatoonGym/Heterogeneous-v1"
#: tight gaps and strong limits: random actions collide within an episode
CRASHY = dict(r=0.0, h=0.05, u_max=5.0, u_min=-5.0)


def step_both(single: PlatoonEnv, multi, action: np.ndarray) -> tuple:
    """Step both envs with one action per follower; assert every output agrees."""
    obs, reward, terminated, truncated, info = single.step(action)
    agents = list(multi.agents)
    m_obs, m_rewards, m_term, m_trunc, m_infos = multi.step({a: action[k:k + 1] for k, a in enumerate(agents)})
    assert list(m_obs) == agents and m_term == dict.fromkeys(agents, terminated)
    assert m_trunc == dict.fromkeys(agents, truncated)
    check_rewards(single, multi, reward, info, [m_rewards[a] for a in agents], [m_infos[a] for a in agents])
    same_observation_and_info(obs, info, m_obs, m_infos)
    assert multi.agents == ([] if terminated or truncated else agents)
    return terminated or truncated, obs


def same_observation_and_info(obs, info, m_obs, m_infos) -> None:
    for k, (agent, row) in enumerate(m_obs.items()):
        assert row.shape == (N_FEATURES,) and row.dtype == np.float32
        np.testing.assert_array_equal(row, obs[k])
        assert not m_infos[agent]["gap"].flags.writeable  # shared by the agents
        assert m_infos[agent]["truck"] == k + 2 == int(agent.split("_")[1])
        assert data_equivalence({**m_infos[agent], "rewards": None, "truck": None},
                                {**info, "rewards": None, "truck": None})  # fmt: skip


def check_rewards(single, multi, reward, info, rewards, infos) -> None:
    """The reward relation of the module docstring, exactly where it is exact."""
    weights = single.config.reward_weights
    n = len(rewards)
    for agent_reward, agent_info in zip(rewards, infos):  # each agent: its own weighted terms
        assert agent_reward == reduce(lambda s, k: s + weights[k] * agent_info["rewards"][k], REWARD_TERMS, 0.0)
    means = {}  # the single env's terms: the agents' summed front to back, over n
    for name in FOLLOWER_TERMS:
        means[name] = reduce(lambda s, i: s + i["rewards"][name], infos, 0.0) / n
        assert means[name] == info["rewards"][name]
    assert all(i["rewards"]["collision"] == info["rewards"]["collision"] for i in infos)
    # the kernel's order of operations gives the single env's reward bit for bit ...
    platoon = reduce(lambda s, k: s + weights[k] * means[k], FOLLOWER_TERMS, 0.0)
    assert reward == platoon + weights["collision"] * info["rewards"]["collision"]
    # ... and, up to rounding, it is the mean of the agents' rewards
    assert np.mean(rewards) == pytest.approx(reward, rel=1e-12, abs=1e-12)


@pytest.mark.parametrize(("kwargs", "n_trucks"), [
    (dict(HETEROGENEOUS, duration=4.0), 4),  # random actions to truncation, then a drawn scenario
    (dict(HETEROGENEOUS, n_trucks=6, initial_spacing_error_std=0.5, **CRASHY), 6),  # to a collision
])  # fmt: skip
def test_same_seed_same_actions_same_trajectory_as_the_single_env(kwargs, n_trucks):
    single, multi = PlatoonEnv(**kwargs), parallel_env(**kwargs)
    assert multi.possible_agents == [f"truck_{i}" for i in range(2, n_trucks + 1)]
    rng = np.random.default_rng(1)
    ends = []
    for episode, (seed, options) in enumerate([(7, None), (None, {"scenario": "random"})]):
        obs, info = single.reset(seed=seed, options=options)
        m_obs, m_infos = multi.reset(seed=seed, options=options)
        assert multi.agents == multi.possible_agents
        same_observation_and_info(obs, info, m_obs, m_infos)
        np.testing.assert_array_equal(multi.state(), obs)
        for t in range(400):
            done, obs = step_both(single, multi, rng.uniform(-1.5, 1.5, n_trucks - 1))  # some beyond the limits
            if done:
                break
        assert done
        ends.append((bool(single.task.flags[kernel.COLLIDED, 0]), t))
    if "r" in kwargs:
        assert all(collided for collided, _ in ends)
    else:
        assert ends[0] == (False, 39)  # truncated at duration / dt


def test_a_wound_up_leader_terminates_every_agent_as_the_single_env():
    kwargs = dict(n_trucks=4, tau=[0.1, 1, 1, 1], u_max=2.0)  # as tests/test_dynamics.py
    single, multi = PlatoonEnv(**kwargs), parallel_env(**kwargs)
    with pytest.warns(UserWarning, match="right-half-plane zero"):
        single.reset(seed=0)
    with pytest.warns(UserWarning, match="right-half-plane zero"):
        multi.reset(seed=0)
    for _ in range(300):
        done, _ = step_both(single, multi, np.zeros(3))
        if done:
            break
    assert single.task.flags[kernel.DIVERGED, 0] and not single.task.flags[kernel.COLLIDED, 0]
    assert multi.agents == []


def test_pettingzoo_parallel_api_test_to_truncation_and_to_collision():
    with pytest.warns(UserWarning, match="reset options options ignored"):
        parallel_api_test(parallel_env(env_id=HET, duration=2.0), num_cycles=50)
    env = parallel_env(env_id=HET, **CRASHY)
    with pytest.warns(UserWarning, match="ignored"):
        parallel_api_test(env, num_cycles=400)
    assert env.agents == [] and env.task.flags[kernel.COLLIDED, 0]  # the last episode ended by a collision


def test_pettingzoo_parallel_seed_test():
    parallel_seed_test(lambda: parallel_env(env_id=HET, duration=3.0), num_cycles=40)


def test_spaces_are_one_object_per_agent():
    env = parallel_env(env_id=HET)
    for agent in env.possible_agents:
        assert env.observation_space(agent) is env.observation_space(agent)
        assert env.action_space(agent) is env.action_space(agent)
        assert env.observation_space(agent).shape == (N_FEATURES,) and env.action_space(agent).shape == (1,)
        assert env.action_space(agent).low[0] == -1 and env.action_space(agent).high[0] == 1
    assert env.action_space("truck_2") is not env.action_space("truck_3")
    with pytest.raises(KeyError, match="truck_1"):
        env.action_space("truck_1")


def test_copies_continue_identically():
    env = parallel_env(env_id=HET)
    env.reset(seed=3)
    rng = np.random.default_rng(0)
    for _ in range(10):
        env.step({a: rng.uniform(-1, 1, 1) for a in env.agents})
    copies = [copy.deepcopy(env), pickle.loads(pickle.dumps(env))]
    for t in range(25):
        actions = {a: rng.uniform(-1, 1, 1) for a in env.agents}
        expected = env.step(actions)
        for other in copies:
            assert data_equivalence(other.step(actions), expected)
    expected = env.reset()  # the generator carries on in every copy
    assert all(data_equivalence(other.reset(), expected) for other in copies)


def test_bad_constructor_arguments():
    for kwargs in (dict(env_id="PlatoonGym/ThesisEgo-v1"), dict(control="ego")):
        with pytest.raises(ValueError, match="control"):
            parallel_env(**kwargs)
    with pytest.raises(ValueError, match="render_mode"):
        parallel_env(render_mode="human")
    with pytest.raises(TypeError, match="unknown argument"):
        parallel_env(n_truck=4)
    with pytest.raises(ValueError, match="tau"):
        parallel_env(tau=-1.0)


def test_bad_actions_name_the_agent_and_change_nothing():
    env = parallel_env(env_id=HET)
    with pytest.raises(RuntimeError, match="reset"):
        env.step({})
    env.reset(seed=0)
    before = copy.deepcopy(env)
    zeros = dict.fromkeys(env.agents, 0.0)
    bad = [
        ({k: v for k, v in zeros.items() if k != "truck_3"}, "missing.*truck_3"),
        ({**zeros, "truck_9": 0.0}, "unknown.*truck_9"),
        ({**zeros, "truck_1": 0.0}, "unknown.*truck_1"),
        ({**zeros, "truck_4": np.nan}, "finite.*truck_4"),
        ({**zeros, "truck_2": np.array([0.0, np.inf])}, "truck_2.*shape"),
        ({**zeros, "truck_2": "fast"}, "truck_2.*number"),
        ([0.0, 0.0, 0.0], "dict"),
    ]
    for actions, message in bad:
        with pytest.raises(ValueError, match=message):
            env.step(actions)
    assert data_equivalence(env.step(zeros), before.step(zeros))
    with pytest.warns(UserWarning, match="other"), pytest.raises(ValueError, match="scenario_params"):
        env.reset(options={"scenario_params": 3, "other": 1})  # the known keys are still validated


def test_render_rgb_array():
    env = parallel_env(env_id=HET, render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert frame.ndim == 3 and frame.shape[2] == 3 and frame.dtype == np.uint8
    env.close()
    with pytest.warns(UserWarning, match="render_mode"):
        assert parallel_env(env_id=HET).render() is None


def test_shipped_local_policy_drives_every_agent_as_it_drives_the_single_env():
    pytest.importorskip("stable_baselines3")
    from platoon_gym.train.policies import load_policy

    kwargs = dict(HETEROGENEOUS, duration=10.0)  # the brake and its saturation
    multi, single, batched = parallel_env(**kwargs), PlatoonEnv(**kwargs), PlatoonEnv(**kwargs)
    policy = load_policy(str(ROOT / "pretrained" / "ppo_local_heterogeneous"), dt=multi.dt)
    obs, _ = multi.reset(seed=5)
    single_obs, _ = single.reset(seed=5)
    batched_obs, _ = batched.reset(seed=5)
    while multi.agents:
        actions = {agent: policy.predict(obs[agent][None], deterministic=True)[0] for agent in multi.agents}
        obs, rewards, terminations, truncations, _ = multi.step(actions)
        # the single env, the policy applied to each row: the same actions, bit for bit
        rows = np.concatenate([policy.predict(row[None], deterministic=True)[0] for row in single_obs])
        np.testing.assert_array_equal(rows, np.concatenate(list(actions.values())))
        single_obs, reward, terminated, truncated, _ = single.step(rows)
        np.testing.assert_array_equal(np.stack(list(obs.values())), single_obs)
        assert np.mean(list(rewards.values())) == pytest.approx(reward, rel=1e-12, abs=1e-12)
        assert set(terminations.values()) == {terminated} and set(truncations.values()) == {truncated}
        # all rows in one call: torch's float32 matmul rounds differently for 3 rows than for 1,
        # so the actions agree to round-off only
        batched_obs, *_ = batched.step(policy.predict(batched_obs, deterministic=True)[0])
        np.testing.assert_allclose(batched_obs, single_obs, rtol=1e-4, atol=1e-4)
    assert truncated and not terminated


def test_readme_example_runs(monkeypatch):
    pytest.importorskip("stable_baselines3")
    readme = (ROOT / "README.md").read_text()
    section = readme.split("### Multi-agent (PettingZoo)", 1)[1].split("\n## ", 1)[0]
    code = re.search(r"```python\n(.*?)```", section, re.S).group(1)
    monkeypatch.chdir(ROOT)  # the example loads the policy by its path in the repo
    namespace: dict = {}
    exec(compile(code, "README.md", "exec"), namespace)
    env = namespace["env"]
    assert env.agents == [] and all(namespace["truncations"].values())
