"""The native vector env, the SB3 adapter and batched rollouts, each against N
single envs step by step."""

from __future__ import annotations

import copy
import dataclasses
import functools
import pickle

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import data_equivalence
from gymnasium.vector import AutoresetMode, SyncVectorEnv
from gymnasium.vector.utils import batch_space

import platoon_gym  # noqa: F401  (registers the ids)
from platoon_gym.baselines import make_baseline
from platoon_gym.batch_rollout import batch_rollout, grid
from platoon_gym.energy import tractive_power
from platoon_gym.env import PlatoonEnv
from platoon_gym.observation import N_FEATURES
from platoon_gym.registration import ENV_IDS
from platoon_gym.rewards import REWARD_TERMS
from platoon_gym.rollout import rollout
from platoon_gym.vector_env import NumericActions, PlatoonVectorEnv

ALL_IDS = sorted(ENV_IDS)


def assert_same(a, b, what: str) -> None:
    assert data_equivalence(a, b), f"{what} differs"


def compare(ours, ref, steps: int, seed: int, scale: float = 1.0) -> tuple[int, int]:
    """Step both vector envs with the same actions; every output must be identical.
    Returns the numbers of terminations and truncations seen."""
    for x, y, what in zip(ours.reset(seed=seed), ref.reset(seed=seed), ("reset obs", "reset info")):
        assert_same(x, y, what)
    rng = np.random.default_rng(seed)
    ends = np.zeros(2, dtype=int)
    for t in range(steps):
        action = (scale * rng.uniform(-1, 1, ours.action_space.shape)).astype(np.float32)
        got, want = ours.step(action), ref.step(action)
        for x, y, what in zip(got, want, ("obs", "reward", "terminated", "truncated", "info")):
            assert_same(x, y, f"step {t} {what}")
        ends += [np.count_nonzero(got[2]), np.count_nonzero(got[3])]
    return int(ends[0]), int(ends[1])


def test_make_vec_returns_the_native_env_for_every_id():
    for env_id in ALL_IDS:
        envs = gym.make_vec(env_id, num_envs=3, vectorization_mode="vector_entry_point")
        assert isinstance(envs.unwrapped, PlatoonVectorEnv) and envs.num_envs == 3
        assert envs.metadata["autoreset_mode"] == AutoresetMode.NEXT_STEP
        assert isinstance(gym.make_vec(env_id, num_envs=2).unwrapped, PlatoonVectorEnv)  # the default mode


@pytest.mark.parametrize("env_id", ALL_IDS)
def test_vector_env_equals_single_envs_across_autoresets(env_id):
    kwargs = dict(duration=1.5)  # 15-step episodes: 60 steps cross three autoresets
    ours = gym.make_vec(env_id, num_envs=4, vectorization_mode="vector_entry_point", **kwargs)
    ref = gym.make_vec(env_id, num_envs=4, vectorization_mode="sync", **kwargs)
    _, truncations = compare(ours, ref, steps=60, seed=11)
    assert truncations >= 12


def test_staggered_autoresets_renew_the_parameters_row_by_row_like_single_envs():
    # episodes of different lengths: a step resets one or two of twelve rows, so a new parameter
    # block is a recycled one with only those rows copied in (buffers.RowTrackedCopies); the infos
    # compared every step are the parameters each single env reports
    per_env = [dict(duration=d) for d in (0.7, 1.1, 1.3, 1.7, 2.3, 2.9, 3.1, 3.7, 4.1, 4.3, 4.7, 5.3)]
    env_id = "PlatoonGym/Heterogeneous-v1"  # tau drawn at every reset
    ours = gym.make_vec(env_id, num_envs=len(per_env), vectorization_mode="vector_entry_point", per_env_kwargs=per_env)
    ref = SyncVectorEnv([functools.partial(gym.make, env_id, **kw) for kw in per_env],
                        autoreset_mode=AutoresetMode.NEXT_STEP)  # fmt: skip
    terminations, truncations = compare(ours, ref, steps=80, seed=4)
    assert terminations + truncations >= 30  # about 80 steps / each episode length


def test_collisions_end_episodes_at_different_steps_like_single_envs():
    kwargs = dict(u_max=5.0, initial_spacing_error_std=2.0, duration=20.0)
    ours = gym.make_vec("PlatoonGym/Thesis-v1", num_envs=6, vectorization_mode="vector_entry_point", **kwargs)
    ref = gym.make_vec("PlatoonGym/Thesis-v1", num_envs=6, vectorization_mode="sync", **kwargs)
    terminations, _ = compare(ours, ref, steps=120, seed=2, scale=3.0)
    assert terminations >= 6


PER_ENV = [
    dict(tau=[0.5, 0.9, 1.2, 0.7], order="descending", u_max=1.0, u_min=-3.0),
    dict(randomize={"tau": (0.4, 1.5), "h": (0.4, 0.9)}, order="random", scenario="sinusoid",
         scenario_params={"amplitude": 0.8, "frequency": 0.3}),
    dict(scenario="random", scenario_params={"n_components": 9}, initial_spacing_error_std=0.5, duration=2.3),
    dict(scenario="stop_and_go", scenario_params={"cycles": 5, "period": 1.0, "depth": 2.0},
         reward_weights={"jerk": 1.0}, v_ref=25.0, duration=1.7),
    dict(dt=0.1, tau=0.4, h=[0.5, 0.8, 0.6, 0.7], u_max=[2, 1, 3, 2], order="ascending", order_scope="followers"),
]  # fmt: skip


@pytest.mark.parametrize("control", ["all", "ego"])
def test_heterogeneous_per_env_parameters_equal_single_envs(control):
    common = dict(n_trucks=4, duration=3.0, control=control, ego="random", follower_baseline="cacc")
    ours = PlatoonVectorEnv(len(PER_ENV), per_env_kwargs=PER_ENV, **common)
    ref = SyncVectorEnv([functools.partial(PlatoonEnv, **{**common, **kw}) for kw in PER_ENV])
    compare(ours, ref, steps=70, seed=5, scale=0.5)
    assert ours.task.weights.shape == (len(PER_ENV), len(REWARD_TERMS))  # one row has its own
    assert PlatoonVectorEnv(3, **common).task.weights.shape == (1, len(REWARD_TERMS))  # held once
    with pytest.raises(ValueError, match="n_trucks"):
        PlatoonVectorEnv(2, per_env_kwargs=[{}, {"n_trucks": 5}])


def test_vector_env_contract():
    envs = PlatoonVectorEnv(3, **ENV_IDS["PlatoonGym/Heterogeneous-v1"], render_mode="rgb_array")
    assert envs.observation_space == batch_space(envs.single_observation_space, 3)
    assert envs.action_space == batch_space(envs.single_action_space, 3)
    obs, info = envs.reset(seed=1)
    assert obs.dtype == np.float32 and obs in envs.observation_space
    assert all(info["_" + k].shape == (3,) and info["_" + k].all() for k in info if not k.startswith("_"))
    assert set(info["rewards"]) == {*REWARD_TERMS, *("_" + t for t in REWARD_TERMS)}
    previous = obs
    for _ in range(3):
        obs, reward, terminated, truncated, info = envs.step(envs.action_space.sample())
        assert obs in envs.observation_space and reward.dtype == np.float64
        assert terminated.dtype == truncated.dtype == np.bool_ and reward.shape == (3,)
        assert not np.shares_memory(obs, previous)
        previous = obs
    # what an earlier step returned is never written over, also by a reset; infos are read-only
    kept = {k: np.copy(v) for k, v in info.items() if not isinstance(v, dict)}
    envs.step(envs.action_space.sample())
    envs.reset(seed=9, options={"reset_mask": np.array([True, False, True])})
    assert all(np.array_equal(info[k], v) for k, v in kept.items())
    with pytest.raises(ValueError, match="read-only"):
        info["speed"][0, 0] = 1.0
    frames = envs.render()
    assert len(frames) == 3 and frames[0].ndim == 3 and frames[0].dtype == np.uint8
    again = PlatoonVectorEnv(3, **ENV_IDS["PlatoonGym/Heterogeneous-v1"])
    assert data_equivalence(again.reset(seed=1)[1]["tau"], envs.reset(seed=1)[1]["tau"])
    assert not np.array_equal(again.reset(seed=2)[1]["tau"], envs.reset(seed=1)[1]["tau"])
    assert envs.np_random_seed == (1, 2, 3)
    with pytest.raises(ValueError, match="shape"):
        envs.step(np.zeros((2, 3)))
    with pytest.raises(ValueError, match="finite"):
        envs.step(np.full((3, 3), np.nan))
    with pytest.raises(RuntimeError, match="reset"):
        PlatoonVectorEnv(2).step(np.zeros((2, 3)))
    with pytest.raises(TypeError, match="tau_max"):
        PlatoonVectorEnv(2, tau_max=1.0)
    envs.close()


@pytest.mark.parametrize("make_copy", [lambda envs: pickle.loads(pickle.dumps(envs)), copy.deepcopy], ids=["pickle", "deepcopy"])
def test_a_copy_continues_through_autoresets_as_the_original(make_copy):
    """A copy's sub-envs draw their new episodes from generators of their own: the task
    keeps each row's generator, and the addresses its compiled draws read are the copy's."""
    envs = PlatoonVectorEnv(6, **ENV_IDS["PlatoonGym/Heterogeneous-v1"], duration=0.8, v2v_loss=0.2)
    envs.reset(seed=3)
    for _ in range(5):
        envs.step(np.zeros(envs.action_space.shape))
    clone = make_copy(envs)
    rng = np.random.default_rng(0)
    for t in range(40):  # 8-step episodes: every sub-env resets several times
        action = 0.5 * rng.uniform(-1, 1, envs.action_space.shape)
        for x, y, what in zip(envs.step(action), clone.step(action), ("obs", "reward", "terminated", "truncated", "info")):
            assert_same(x, y, f"step {t} {what}")
    assert all(a is not b for a, b in zip(envs.np_random, clone.np_random))


def test_an_autoreset_needs_the_rows_generators():
    task = PlatoonVectorEnv(2).task
    with pytest.raises(ValueError, match="reset with one before"):
        task.reset_rows([0, 1])


def test_partial_reset_and_per_env_options_equal_single_envs():
    ours = PlatoonVectorEnv(3, duration=5.0)
    ref = SyncVectorEnv([functools.partial(PlatoonEnv, duration=5.0) for _ in range(3)])
    compare(ours, ref, steps=7, seed=0)
    mask = np.array([True, False, True])
    option = {"scenario": "step", "scenario_params": {"magnitude": 0.5, "start": 0.0}}
    got = ours.reset(seed=[8, None, 9], options={"reset_mask": mask, **option})
    want = ref.reset(seed=[8, None, 9], options={"reset_mask": mask, **option})
    assert_same(got, want, "partial reset")
    assert got[1]["_time"].tolist() == [True, False, True]
    per_env = [option, None, {"scenario": "brake"}]
    obs, info = ours.reset(seed=0, options=per_env)
    for i, kw in enumerate(per_env):
        o, single = PlatoonEnv(duration=5.0).reset(seed=i, options=kw)
        assert_same(obs[i], o, "per-env options obs")
    assert ours.step(np.zeros((3, 3)))[4]["disturbance"].tolist() == [0.5, -1.0, 0.0]


# --- stable-baselines3 ---------------------------------------------------------------------------


@pytest.mark.parametrize("env_id", ["PlatoonGym/Heterogeneous-v1", "PlatoonGym/ThesisEgo-v1"])
def test_sb3_adapter_equals_dummy_vec_env(env_id):
    pytest.importorskip("stable_baselines3")
    from stable_baselines3.common.vec_env import DummyVecEnv

    from platoon_gym.sb3_vec_env import PlatoonSB3VecEnv

    ours = PlatoonSB3VecEnv(4, env_id=env_id, duration=1.2)
    ref = DummyVecEnv([lambda: gym.make(env_id, duration=1.2) for _ in range(4)])
    assert ours.seed(7) == ref.seed(7)
    assert_same(ours.reset(), ref.reset(), "reset")
    rng = np.random.default_rng(1)
    ended = 0
    for t in range(40):
        action = rng.uniform(-1, 1, (4, *ours.action_space.shape)).astype(np.float32)
        got, want = ours.step(action), ref.step(action)
        for x, y, what in zip(got[:3], want[:3], ("obs", "rewards", "dones")):
            assert_same(x, y, f"step {t} {what}")
        for a, b in zip(got[3], want[3]):
            assert a.keys() == b.keys() and a["rewards"] == b["rewards"]
            assert all(data_equivalence(np.asarray(a[k]), np.asarray(b[k])) for k in a if k != "rewards")
        ended += int(got[2].sum())
    assert ended >= 8 and ours.get_attr("dt") == [0.1] * 4 and ours.env_is_wrapped(gym.Wrapper) == [False] * 4
    ours.set_attr("tag", 3, indices=1)
    assert ours.get_attr("tag", indices=[1]) == [3] and ours.env_method("get_wrapper_attr", "tag", indices=1) == [3]


def test_sb3_follower_agents_are_rewarded_by_their_own_terms():
    pytest.importorskip("stable_baselines3")
    from platoon_gym.sb3_vec_env import PlatoonSB3VecEnv

    venv = PlatoonSB3VecEnv(3, env_id="PlatoonGym/Heterogeneous-v1", agents="follower", n_trucks=5)
    assert venv.num_envs == 12 and venv.observation_space.shape == (1, N_FEATURES) and venv.action_space.shape == (1,)
    venv.seed(0)
    obs = venv.reset()
    before = [info["acceleration"] for info in venv.reset_infos]
    rng = np.random.default_rng(0)
    weights = np.array([venv.task.config.reward_weights[k] for k in REWARD_TERMS])
    for _ in range(20):
        action = rng.uniform(-1, 1, (12, 1))
        obs, rewards, dones, infos = venv.step(action)
        assert obs.shape == (12, 1, N_FEATURES)
        for k, info in enumerate(infos):
            i = info["truck"] - 1  # 0-based truck index of agent k
            gaps_behind = np.append(info["gap"][1:], np.inf)
            np.testing.assert_array_equal(obs[k, 0], venv.task.last_obs[k // 4, i - 1])
            limit = info["u_max"][i] if action[k, 0] >= 0 else -info["u_min"][i]
            assert info["u_commanded"][i] == pytest.approx(action[k, 0] * limit)
            terms = {"spacing_error": -info["spacing_error"][i] ** 2,
                     "relative_speed": -(info["speed"][i - 1] - info["speed"][i]) ** 2,
                     "control_effort": -info["u_applied"][i] ** 2,
                     "jerk": -((info["acceleration"][i] - before[k][i]) / 0.1) ** 2,
                     "energy": -max(float(tractive_power(info["speed"][i], info["acceleration"][i], info["gap"][i],
                                                         gaps_behind[i])), 0.0) * 0.1 / 1000,
                     "collision": -float(info["collision"])}  # fmt: skip
            expected = sum(weights[j] * terms[name] for j, name in enumerate(REWARD_TERMS))
            assert rewards[k] == pytest.approx(expected, rel=1e-6, abs=1e-9)
        before = [info["acceleration"] for info in infos]
        assert not dones.any()


@pytest.fixture
def one_torch_thread():
    torch = pytest.importorskip("torch")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # two threads on a shared 2-core machine make each optimiser step far slower
    yield
    torch.set_num_threads(threads)


def test_sb3_trains_through_the_adapter_as_through_dummy_vec_env(one_torch_thread):
    """The same seeds give the same rollouts, so PPO and SAC learn the same networks
    through the adapter and through DummyVecEnv over gym.make (up to float32 round-off:
    torch's kernels depend on how the input arrays are aligned)."""
    sb3 = pytest.importorskip("stable_baselines3")
    import torch
    from stable_baselines3.common.vec_env import DummyVecEnv

    from platoon_gym.sb3_vec_env import PlatoonSB3VecEnv

    env_id = "PlatoonGym/Heterogeneous-v1"
    for algo, settings, steps in (("PPO", dict(n_steps=32, batch_size=64, n_epochs=1), 256),
                                  ("SAC", dict(learning_starts=50, batch_size=32), 120)):  # fmt: skip
        models = []
        for venv in (PlatoonSB3VecEnv(4, env_id=env_id, duration=2.0),
                     DummyVecEnv([lambda: gym.make(env_id, duration=2.0) for _ in range(4)])):  # fmt: skip
            model = getattr(sb3, algo)("MlpPolicy", venv, seed=0, device="cpu", **settings)
            models.append(model.learn(steps))
        ours, ref = (m.policy.state_dict() for m in models)
        for k in ref:
            torch.testing.assert_close(ours[k], ref[k], rtol=1e-4, atol=1e-5, msg=f"{algo} {k}")
        assert models[0].num_timesteps == models[1].num_timesteps >= steps
    follower = sb3.PPO("MlpPolicy", PlatoonSB3VecEnv(4, env_id=env_id, agents="follower", infos="minimal"),
                       n_steps=32, batch_size=64, n_epochs=1, seed=0, device="cpu").learn(300)  # fmt: skip
    assert follower.num_timesteps >= 300 and follower.observation_space.shape == (1, N_FEATURES)


# --- batched baselines and rollouts ---------------------------------------------------------------


@pytest.mark.parametrize("name", ["cacc", "cacc_v2v", "static_feedback", "acc"])
def test_batched_baselines_equal_single_env_baselines(name):
    envs = PlatoonVectorEnv(6, **{**ENV_IDS["PlatoonGym/Heterogeneous-v1"], "n_trucks": 5})
    obs, _ = envs.reset(seed=0)
    policy = make_baseline(name, dt=0.1)
    state, singles = None, [None] * 6
    rng = np.random.default_rng(0)
    for _ in range(30):
        start = rng.random(6) < 0.2
        action, state = policy.predict(obs, state=state, episode_start=start)
        for i in range(6):
            a, singles[i] = policy.predict(obs[i], state=singles[i], episode_start=bool(start[i]))
            np.testing.assert_array_equal(action[i], a)
            if state is not None:
                np.testing.assert_array_equal(state[i], singles[i])
        obs = envs.step(action)[0]


def test_batch_rollout_equals_single_rollouts_row_by_row():
    per_env, seeds = grid(order=["ascending", "descending"], u_max=[0.6, 1.3], scenario=["brake", "thesis"], seed=[0, 1])
    common = {**ENV_IDS["PlatoonGym/Heterogeneous-v1"], "n_trucks": 6, "scenario_params": None}
    for name in ("cacc", "acc"):
        policy = make_baseline(name, dt=0.1)
        result = batch_rollout(policy, per_env_kwargs=per_env, seeds=seeds, label=name, **common)
        assert len(result) == 16 and result.trajectory.gap.shape == (16, int(result.lengths.max()) + 1, 6)
        for i, (kw, seed) in enumerate(zip(per_env, seeds)):
            single = rollout(PlatoonEnv(**{**common, **kw}), policy, seed=seed, label=name)
            episode = result.episode(i)
            for field in dataclasses.fields(single):
                a, b = getattr(single, field.name), getattr(episode, field.name)
                assert data_equivalence(a, b) if not isinstance(a, np.ndarray) else np.array_equal(a, b), (name, i, field.name)
            k = int(result.lengths[i])
            assert np.isnan(result.trajectory.reward[i, k:]).all()
    assert result.trajectory.terminated.any() and len(set(result.lengths.tolist())) > 1  # early ends are masked


def test_actions_of_every_real_dtype_step_as_their_float64_values():
    """float32 (a Box's samples), integer and boolean actions are converted into a buffer the
    env reuses: each steps as the same values in float64, across autoresets, and the caller's
    array is left as it was."""
    envs = [PlatoonVectorEnv(6, **ENV_IDS["PlatoonGym/Heterogeneous-v1"]) for _ in range(2)]
    for e in envs:
        e.reset(seed=4)
    rng = np.random.default_rng(0)
    ends = 0
    for k in range(80):
        given = [(rng.uniform(-1, 1, envs[0].action_space.shape) * 0.9).astype(np.float32),
                 rng.integers(-1, 2, envs[0].action_space.shape), np.ones(envs[0].action_space.shape, dtype=bool)][k % 3]
        kept = given.copy()
        outs = [e.step(a) for e, a in zip(envs, (given, given.astype(np.float64)))]
        np.testing.assert_array_equal(given, kept)
        for one, other in zip(*outs):
            assert data_equivalence(one, other)
        ends += int(np.count_nonzero(outs[0][2] | outs[0][3]))
    assert ends > 0  # (6 here)
    assert not np.shares_memory(envs[0]._numeric_actions._buffer, outs[0][0])


def test_numeric_actions_make_their_buffer_only_for_another_dtype():
    """float64 actions pass through as they are and no buffer is made (one made up front raised
    the peak memory of a float64 caller); float32 ones are converted into one buffer, reused."""
    convert = NumericActions((3, 2))
    given = np.arange(6.0).reshape(3, 2)
    assert convert(given) is given and convert._buffer is None
    np.testing.assert_array_equal(convert([[0, 1], [2, 3], [4, 5]]), given)
    assert convert._buffer is None  # a list is converted anew, not into the buffer
    first = convert(given.astype(np.float32))
    assert first.dtype == np.float64 and first is convert._buffer
    np.testing.assert_array_equal(first, given)
    assert convert(np.ones((3, 2), dtype=np.int8)) is first and (first == 1).all()
    with pytest.raises(ValueError, match=r"actions must be real numbers with shape \(3, 2\)"):
        convert(np.ones((3, 2), dtype=complex))
