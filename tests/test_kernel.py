"""The one compiled step against the independent numpy/scipy oracle
(tests/oracle.py), its matrix exponential against scipy's, and the schema it
derives its layout from."""

from __future__ import annotations

import math
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
import scipy.linalg

import platoon_gym  # noqa: F401  (registers the ids)
from platoon_gym import dynamics, kernel, reset_kernel, schema
from platoon_gym.actions import ACTION_BOUND, action_to_command, command_to_action
from platoon_gym.env import PlatoonEnv
from platoon_gym.leader import leader_gains_from_poles
from platoon_gym.rewards import REWARD_TERMS

import oracle


def brake(depth, duration, start):
    return lambda t: -depth if start <= t < start + duration else 0.0


def stop_and_go(depth, period, cycles, start):
    def w(t):
        k, phase = divmod(t - start, period)
        if t < start or k >= cycles:
            return 0.0
        return -depth if phase < period / 2 else depth

    return w


def sinusoid(amplitude, frequency, start):
    return lambda t: amplitude * math.sin(2 * math.pi * frequency * (t - start)) if t >= start else 0.0


CASES = [
    # the thesis brake ends at t = 2 s, inside the step [1.8, 2.1)
    (dict(dt=0.3), brake(1.0, 2.0, 0.0), [2.0], "total", 0.3),
    (dict(tau=[0.5, 0.9, 1.2, 0.7], u_max=1.3, u_min=-4.0, leader_saturation="controller", scenario="brake",
          scenario_params=dict(depth=3.0, duration=2.02, start=1.05)), brake(3.0, 2.02, 1.05), [1.05, 3.07],
     "controller", 0.5),
    (dict(n_trucks=5, tau=[0.4, 1.0, 0.6, 1.5, 0.8], h=[0.8, 0.5, 0.6, 0.7, 0.4], dt=0.25, leader_saturation="none",
          scenario="stop_and_go", scenario_params=dict(depth=0.7, period=1.3, cycles=3, start=0.4)),
     stop_and_go(0.7, 1.3, 3, 0.4), [0.4 + 0.65 * k for k in range(7)], "none", 0.3),
    (dict(n_trucks=6, u_max=0.3, u_min=-0.4, scenario="sinusoid", scenario_params=dict(amplitude=0.8, frequency=0.2)),
     sinusoid(0.8, 0.2, 0.0), [0.0], "total", 0.2),
]  # fmt: skip


@pytest.mark.parametrize("kwargs,w,switching,mode,amplitude", CASES)
def test_step_equals_the_oracle(kwargs, w, switching, mode, amplitude):
    env = PlatoonEnv(duration=20.0, **kwargs)
    obs, info = env.reset(seed=0)
    params = {name: info[name] for name in ("tau", "h", "r", "L", "u_min", "u_max")}
    gains = leader_gains_from_poles(params["tau"][0], params["h"][0])
    m = params["tau"].size
    followers = np.arange(1, m)
    p = oracle.Platoon(info["position"].copy(), info["speed"].copy(), info["acceleration"].copy(), 0.0, np.zeros(m))
    np.testing.assert_allclose(obs, oracle.observation(p, params, followers).astype(np.float32), rtol=1e-6)
    rng = np.random.default_rng(1)
    weights = env.config.reward_weights
    dt, steps = env.dt, 0
    for k in range(int(20.0 / dt)):
        action = amplitude * rng.uniform(-1, 1, m - 1)
        commands = np.where(action >= 0, action * params["u_max"][1:], -action * params["u_min"][1:])
        p, report = oracle.platoon_step(p, commands, params, gains, 20.0, w, np.asarray(switching), k * dt, dt, mode)
        obs, reward, terminated, truncated, info = env.step(action)
        scale = np.abs(p.s).max()
        np.testing.assert_allclose(info["position"], p.s, rtol=0, atol=1e-11 * scale)
        np.testing.assert_allclose(info["speed"], p.v, rtol=0, atol=1e-11 * scale)
        np.testing.assert_allclose(info["acceleration"], p.a, rtol=0, atol=1e-11 * scale)
        np.testing.assert_allclose(info["u_applied"], report["applied"], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(info["u_commanded"][1:], commands, rtol=1e-15)
        assert info["disturbance"] == pytest.approx(report["disturbance"], abs=1e-15)
        np.testing.assert_allclose(info["gap"][1:], oracle.gaps(p, params)[1:], rtol=0, atol=1e-11 * scale)
        np.testing.assert_allclose(obs, oracle.observation(p, params, followers).astype(np.float32), rtol=2e-6,
                                   atol=1e-6)  # fmt: skip
        terms = oracle.reward_terms(p, report["a_before"], report["applied"], params, followers, dt)
        for name in REWARD_TERMS:
            assert info["rewards"][name] == pytest.approx(terms[name], rel=1e-9, abs=1e-12), name
        assert reward == pytest.approx(sum(weights[n] * terms[n] for n in REWARD_TERMS), rel=1e-9, abs=1e-12)
        steps += 1
        if terminated or truncated:
            break
    assert steps >= 20


def test_every_observation_column_is_written():
    env = PlatoonEnv(n_trucks=5, control="all")
    env.reset(seed=0)
    env.task.last_obs[:] = np.nan
    obs, *_ = env.step(np.full(4, 0.2))
    assert obs.shape == (4, schema.N_OBSERVATION_COLUMNS) and np.all(np.isfinite(obs))
    table = {c.name: c for c in schema.OBSERVATION_COLUMNS}
    info = env.task.info(0)
    for j, name in enumerate(schema.OBSERVATION_NAMES):  # each column holds what its source names
        column = table[name]
        if column.source == "parameter":
            np.testing.assert_allclose(obs[:, j], info[column.field][1:].astype(np.float32))
        elif column.source == "own":
            np.testing.assert_allclose(obs[:, j], info[column.field][1:].astype(np.float32))


@pytest.mark.parametrize("dt", [0.01, 0.1, 1.3, 10.0])
def test_matrix_exponential_matches_scipy(dt):
    rng = np.random.default_rng(0)
    for _ in range(12):
        tau, h = rng.uniform(0.05, 3), rng.uniform(0.05, 2)
        poles = -rng.uniform(0.1, 5, size=3)
        k = leader_gains_from_poles(tau, h, poles)
        for mode in (0.0, 1.0):
            g = dynamics.leader_generator(*k, tau, h, mode) * dt
            want = scipy.linalg.expm(g)
            np.testing.assert_allclose(dynamics.expm(g), want, rtol=0, atol=1e-12 * max(1.0, np.abs(want).max()))
    random = rng.normal(size=(5, 5)) * 3
    np.testing.assert_allclose(dynamics.expm(random), scipy.linalg.expm(random), rtol=1e-11)


def test_batched_leader_transitions_are_the_exponentials():
    rng = np.random.default_rng(1)
    tau, h = rng.uniform(0.1, 3, 9), rng.uniform(0.2, 2, 9)
    gains = np.array([leader_gains_from_poles(t, hh) for t, hh in zip(tau, h)])
    got = dynamics.leader_transitions(gains, tau, h, 0.1)
    for i in range(9):
        for mode in (0, 1):
            want = scipy.linalg.expm(dynamics.leader_generator(*gains[i], tau[i], h[i], float(mode)) * 0.1)[:4, 1:]
            np.testing.assert_allclose(got[i, mode], want, rtol=0, atol=1e-13 * np.abs(want).max())


@pytest.mark.parametrize("dt", [0.01, 0.1, 0.5, 2.0])
def test_the_leader_transition_moves_the_position_by_itself_exactly(dt):
    """What lets the batch leave out phi's first column (dynamics.STORED_TRANSITION_COLUMNS): the
    position feeds back into nothing, and the compiled exponential keeps that exactly."""
    rng = np.random.default_rng(2)
    for tau, h in zip(rng.uniform(0.05, 5, 200), rng.uniform(0.1, 3, 200)):
        gains = leader_gains_from_poles(tau, h)
        for mode in (0.0, 1.0):
            column = dynamics.expm(dynamics.leader_generator(*gains, tau, h, mode) * dt)[:4, 0]
            assert column.tolist() == [1.0, 0.0, 0.0, 0.0]


def test_discrete_truck_matrices_are_the_exponential():
    tau = np.array([0.05, 0.4, 1.0, 7.0])
    a_d, b_d = dynamics.truck_discrete_matrices(tau, 0.3)
    for i, t in enumerate(tau):
        a, b = dynamics.truck_state_matrices(t)
        m = np.zeros((4, 4))
        m[:3, :3], m[:3, 3] = a, b
        e = scipy.linalg.expm(m * 0.3)
        np.testing.assert_allclose(a_d[i], e[:3, :3], rtol=0, atol=1e-14)
        np.testing.assert_allclose(b_d[i], e[:3, 3], rtol=0, atol=1e-14)


def test_action_map_is_piecewise_linear_and_bounded():
    u_min, u_max = np.array([-4.0, -4.0, -4.0, -4.0]), np.array([1.3, 1.3, 1.3, 1.3])
    action = np.array([0.5, -0.5, 0.0, 2.0])
    np.testing.assert_allclose(action_to_command(action, u_min, u_max), [0.65, -2.0, 0.0, 2.6])
    np.testing.assert_allclose(command_to_action(action_to_command(action, u_min, u_max), u_min, u_max), action)
    huge = action_to_command(np.array([1e308, -3e38]), u_min[:2], u_max[:2])
    np.testing.assert_allclose(huge, [ACTION_BOUND * 1.3, -ACTION_BOUND * 4.0])


def test_vector_infos_an_earlier_step_returned_are_never_overwritten():
    envs = gym.make_vec("PlatoonGym/Heterogeneous-v1", num_envs=4, duration=1.0, vectorization_mode="vector_entry_point")
    obs, info = envs.reset(seed=0)
    held = [(obs, info)]
    copies = [(obs.copy(), {k: np.copy(v) for k, v in info.items() if not isinstance(v, dict)})]
    rng = np.random.default_rng(0)
    for k in range(25):  # 10-step episodes: autoresets at steps 11 and 22 rewrite parameters and state
        obs, _, _, _, info = envs.step(rng.uniform(-1, 1, (4, 3)))
        held.append((obs, info))
        copies.append((obs.copy(), {k: np.copy(v) for k, v in info.items() if not isinstance(v, dict)}))
        if k == 15:
            envs.reset(seed=3, options={"reset_mask": np.array([True, False, True, False])})
    for (obs, info), (obs_copy, info_copy) in zip(held, copies):
        np.testing.assert_array_equal(obs, obs_copy)
        for key, value in info_copy.items():
            np.testing.assert_array_equal(info[key], value, err_msg=key)
    assert not np.array_equal(held[1][1]["tau"], held[-1][1]["tau"])  # parameters did change meanwhile


def test_a_pooled_buffer_is_reused_only_once_nothing_sees_it():
    from platoon_gym.buffers import BufferPool

    pool = BufferPool(keep=2)
    first = pool.empty((64, 256))
    first[:] = 1.0
    part = first[3:7].T.reshape(-1)[::3]  # views of views keep the buffer
    del first
    second = pool.empty((64, 256))
    second[:] = 2.0
    assert np.all(part == 1.0) and not np.shares_memory(part, second)
    del part
    third = pool.empty((64, 256))  # the first buffer is free again: no new allocation
    assert not np.shares_memory(third, second)
    assert len(pool._buffers) == 2


def test_row_tracked_copies_equal_their_source_and_never_change_what_is_held():
    from platoon_gym.buffers import RowTrackedCopies

    rng = np.random.default_rng(0)
    copies = RowTrackedCopies(keep=3)
    current, generation = rng.normal(size=(5, 200, 3)), 0
    held: list[tuple[np.ndarray, np.ndarray]] = []  # (a block handed out, what it held then)
    for k in range(60):
        current = copies.copy(current, generation)  # the published block is renewed before a write
        generation += 1
        np.testing.assert_array_equal(current, held[-1][1] if held else current)
        rows = rng.choice(200, size=rng.integers(1, 120), replace=False)  # a few rows, or most
        current[:, rows] = rng.normal(size=(5, rows.size, 3))
        copies.written(generation, rows)
        held.append((current, current.copy()))
        if k % 7 != 3:  # the caller lets go of older blocks, except a few it keeps for long
            held = [h for j, h in enumerate(held) if j >= len(held) - 2 or j % 5 == 0]
    for block, snapshot in held:
        np.testing.assert_array_equal(block, snapshot)
    assert len(copies._buffers) <= 3 and all(g > min(b[2] for b in copies._buffers) for g, _ in copies._log)


def test_a_block_that_is_never_copied_keeps_no_log_of_its_writes():
    """The single env never publishes its parameters: a million resets must not leave a
    million entries behind."""
    env = gym.make("PlatoonGym/Heterogeneous-v1")
    env.reset(seed=0)
    for _ in range(50):
        env.reset()
    assert env.unwrapped.task.batch._trucks_copies._log == []


_THREADED_RESET_ONLY = """
import numba, platoon_gym
from platoon_gym import reset_kernel
from platoon_gym.vector_env import PlatoonVectorEnv
envs = PlatoonVectorEnv(reset_kernel.PARALLEL_RESETS, **platoon_gym.ENV_IDS["PlatoonGym/Heterogeneous-v1"])
envs.reset(seed=0)  # one reset of PARALLEL_RESETS rows: the threaded start, and nothing else threaded
print(numba.threading_layer())  # raises where no threaded code ran
"""


def test_the_threaded_reset_is_compiled_and_cached_apart_from_the_one_thread_reset():
    """numba names a cache entry after the function and keys it by signature alone, not by
    ``parallel``: compiled from one function, the two resets shared one entry on disk, and
    whichever was cached first served both (threads for one row, or none for hundreds)."""
    serial, threaded = reset_kernel.start_rows, reset_kernel.start_rows_parallel
    assert threaded.py_func.__code__ is serial.py_func.__code__  # one source
    assert threaded.py_func.__qualname__ != serial.py_func.__qualname__  # two cache entries
    assert threaded.targetoptions.get("parallel") and not serial.targetoptions.get("parallel")
    env = gym.make("PlatoonGym/Heterogeneous-v1")
    env.reset(seed=0)  # the one-thread reset, compiled or loaded, is in the cache now
    done = subprocess.run([sys.executable, "-c", _THREADED_RESET_ONLY], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr[-2000:]


@pytest.mark.parametrize("scale", [1e-3, 0.1, 0.5, 1.5, 4.0, 30.0])  # each Pade degree and the squarings
def test_matrix_exponential_matches_scipy_at_every_degree(scale):
    rng = np.random.default_rng(int(scale * 1000))
    for _ in range(5):
        a = rng.normal(size=(6, 6))
        a *= scale / np.abs(a).sum(axis=0).max()  # 1-norm = scale
        want = scipy.linalg.expm(a)
        np.testing.assert_allclose(dynamics.expm(a), want, rtol=1e-12, atol=1e-13 * np.abs(want).max())


_CACHE_PATH = """
from numba.core import caching
from platoon_gym import kernel
print(caching.CompileResultCacheImpl(kernel.step.py_func).locator.get_cache_path())
"""


def test_compiled_code_is_cached_where_numba_cache_dir_says(tmp_path):
    """The locators that stamp an entry with every compiled module keep numba's order:
    NUMBA_CACHE_DIR first (a read-only install sets it), then beside the source."""
    import os

    where = {}
    for name, extra in (("set", {"NUMBA_CACHE_DIR": str(tmp_path)}), ("unset", {})):
        env = {k: v for k, v in os.environ.items() if k != "NUMBA_CACHE_DIR"} | extra
        done = subprocess.run([sys.executable, "-c", _CACHE_PATH], capture_output=True, text=True, env=env)
        assert done.returncode == 0, done.stderr[-2000:]
        where[name] = done.stdout.strip()
    assert where["set"].startswith(str(tmp_path))
    assert where["unset"] == os.path.join(os.path.dirname(kernel.__file__), "__pycache__")


MEMORY_CASES = [  # (env kwargs, whether it holds the link rows)
    ({}, False),
    (dict(sensor_noise={"gap": 0.1}), False),  # the sensors' errors live in the step's scratch, not in memory
    (dict(v2v_delay=0.2), True),
    (dict(v2v_loss=0.3, v2v_loss_model="gilbert_elliott", v2v_burst_length=3.0, sensor_noise={"speed": 0.1}), True),
]  # fmt: skip


@pytest.mark.parametrize("kwargs,links", MEMORY_CASES)
def test_a_batch_holds_only_the_memory_rows_its_config_uses_and_steps_as_with_all(kwargs, links):
    from platoon_gym.batch import PlatoonBatch
    from platoon_gym.vector_env import PlatoonVectorEnv

    config = {**platoon_gym.ENV_IDS["PlatoonGym/Heterogeneous-v1"], "duration": 2.0, **kwargs}  # autoresets
    sized, full = PlatoonVectorEnv(5, **config), PlatoonVectorEnv(5, **config)
    batch = sized.task.batch
    assert batch.memory.shape[0] == schema.memory_rows(links)
    assert batch.memory.shape[0] == 2 + 8 * links
    assert (batch.messages.shape[0] > 0) == links
    old = full.task.batch  # the same batch with every memory row and a deep history
    full.task.batch = PlatoonBatch(5, old.n_trucks, old.dt, old.leader_saturation, message_depth=4, links=True)
    outs = [env.reset(seed=7) for env in (sized, full)]
    rng = np.random.default_rng(0)
    for _ in range(45):
        action = 0.5 * rng.uniform(-1, 1, sized.action_space.shape)
        outs = [env.step(action) for env in (sized, full)]
        (obs, reward, *_, info), (obs_full, reward_full, *_, info_full) = outs
        np.testing.assert_array_equal(obs, obs_full)
        np.testing.assert_array_equal(reward, reward_full)
        for key in ("gap", "speed", "acceleration", "v2v_delivered", "v2v_message_age", *schema.TRUCK_PARAMETER_NAMES):
            np.testing.assert_array_equal(info[key], info_full[key], err_msg=key)


LINK_PARAMETER_CASES = [  # (env kwargs, the links' parameters every row gets, or None: each row holds its own)
    ({}, [0.0, 0.0, 1.0]),
    (dict(v2v_burst_length=4.0), [0.0, 0.0, 4.0]),  # ideal (nothing lost) yet not the defaults
    (dict(v2v_burst_length=[1.0, 2.0, 3.0, 4.0]), None),  # differ between trucks, which the order shuffles
    (dict(randomize={"tau": (0.2, 1.0), "v2v_burst_length": (1.0, 3.0)}), None),  # drawn
    (dict(v2v_delay=0.2), None),  # links that delay: the step reads their rows
]


@pytest.mark.parametrize("kwargs,shared", LINK_PARAMETER_CASES)
def test_a_batch_holds_the_links_parameters_once_where_every_row_gets_the_same(kwargs, shared):
    """Held once, the links' parameters are not rows of the parameter block (which the
    infos publish and a reset copies), yet every view of them shows each row's values:
    the vector env's infos (read-only), the single env's (new arrays) and ``params``."""
    from platoon_gym.vector_env import PlatoonVectorEnv

    config = {**platoon_gym.ENV_IDS["PlatoonGym/Heterogeneous-v1"], "n_trucks": 4, "duration": 2.0, **kwargs}
    envs = PlatoonVectorEnv(3, **config)
    batch = envs.task.batch
    rows = len(schema.TRUCK_PARAMETERS) - (len(schema.LINK_PARAMETER_NAMES) if shared is not None else 0)
    assert batch.trucks.shape[0] == rows == schema.truck_parameter_rows(shared is None)
    singles = [PlatoonEnv(**config) for _ in range(3)]
    assert singles[0].task.batch.link_parameters is None  # one platoon saves nothing by holding them once
    _, info = envs.reset(seed=3)
    infos = [env.reset(seed=3 + k)[1] for k, env in enumerate(singles)]
    ended = [False] * 3
    for _ in range(25):  # through autoresets (duration 2 s), which come a step after the end
        _, _, _, _, info = envs.step(np.zeros(envs.action_space.shape))
        for k, env in enumerate(singles):
            if ended[k]:
                ended[k], infos[k] = False, env.reset()[1]
            else:
                _, _, terminated, truncated, infos[k] = env.step(np.zeros(env.action_space.shape))
                ended[k] = terminated or truncated
        for name in schema.TRUCK_PARAMETER_NAMES:
            np.testing.assert_array_equal(info[name], np.stack([single[name] for single in infos]), err_msg=name)
            assert not info[name].flags.writeable
            assert all(single[name].flags.writeable for single in infos)
    for k, name in enumerate(schema.LINK_PARAMETER_NAMES):
        if shared is not None:
            np.testing.assert_array_equal(info[name], np.full((3, 4), shared[k]), err_msg=name)
        np.testing.assert_array_equal(batch.params[1].values[name], info[name][1], err_msg=name)
        np.testing.assert_array_equal(batch.field(name), info[name], err_msg=name)


def test_a_reset_with_other_link_parameters_than_its_batch_holds_raises():
    """A batch that holds the links' parameters once refuses a row that has others
    (it would report the held ones in its infos)."""
    from platoon_gym.batch import PlatoonBatch
    from platoon_gym.params import realise_rows
    from platoon_gym.scenarios import make_scenario

    config = PlatoonEnv(**platoon_gym.ENV_IDS["PlatoonGym/Heterogeneous-v1"], v2v_burst_length=4.0).config
    rng = np.random.default_rng(0)
    realised = realise_rows(config.platoon, [rng])
    disturbance = make_scenario(config.scenario, config.scenario_params, rng)
    start = (np.zeros(1), realised, np.full(1, 20.0), disturbance, np.zeros((1, config.platoon.n_trucks)))
    m, held = config.platoon.n_trucks, np.array([[0.0], [0.0], [1.0]])
    batch = PlatoonBatch(1, m, config.dt, links=False, link_parameters=np.repeat(held, m, axis=1))
    with pytest.raises(ValueError, match="other parameters than the link_parameters"):
        batch.set_rows(*start)
    batch = PlatoonBatch(1, m, config.dt, links=False, link_parameters=config.constant_link_parameters)
    batch.set_rows(*start)  # its own
    with pytest.raises(ValueError, match=r"link_parameters must have shape \(3, 4\)"):
        PlatoonBatch(1, m, config.dt, links=False, link_parameters=held)
    with pytest.raises(ValueError, match="holds each row's own"):
        PlatoonBatch(1, m, config.dt, links=True, link_parameters=config.constant_link_parameters)


def test_a_reset_that_needs_memory_rows_its_batch_lacks_raises():
    """A batch built without link rows refuses a row whose links delay, rather than writing
    past its memory block; noisy sensors need no rows of it."""
    from platoon_gym.batch import PlatoonBatch
    from platoon_gym.params import realise_rows
    from platoon_gym.scenarios import make_scenario

    config = PlatoonEnv(**platoon_gym.ENV_IDS["PlatoonGym/Heterogeneous-v1"], v2v_delay=0.3).config
    rng = np.random.default_rng(0)
    realised = realise_rows(config.platoon, [rng])
    disturbance = make_scenario(config.scenario, config.scenario_params, rng)
    start = (np.zeros(1), realised, np.full(1, 20.0), disturbance, np.zeros((1, config.platoon.n_trucks)))
    batch = PlatoonBatch(1, config.platoon.n_trucks, config.dt, links=False)
    with pytest.raises(ValueError, match="without their memory rows"):
        batch.set_rows(*start)
    assert batch.counters[kernel.IDEAL_V2V, 0] == 1  # so that no step touches the missing rows
    exact = realise_rows(PlatoonEnv(**platoon_gym.ENV_IDS["PlatoonGym/Heterogeneous-v1"]).config.platoon, [rng])
    batch = PlatoonBatch(1, config.platoon.n_trucks, config.dt, links=False)
    batch.set_rows(np.zeros(1), exact, *start[2:], noise_std=np.array([0.0, 0.1, 0.0, 0.0]))
    noise_std = batch.platoon[list(schema.PLATOON_FIELDS.index(f"noise_{q}") for q in schema.NOISY_MEASUREMENTS), 0]
    np.testing.assert_array_equal(noise_std, [0.0, 0.1, 0.0, 0.0])


def test_a_frozen_row_keeps_its_observation_while_the_others_step():
    """batch_rollout freezes the rows whose episode ended: their state and observation
    (sensor errors included, which are drawn anew only for rows that step) stay as they were."""
    from platoon_gym.task import PlatoonTask

    config = PlatoonEnv(**platoon_gym.ENV_IDS["PlatoonGym/Heterogeneous-v1"], v2v_delay=0.2, v2v_loss=0.2,
                        sensor_noise={"gap": 0.1, "speed": 0.1}).config  # fmt: skip
    task = PlatoonTask(config, n_platoons=3)
    task.reset_rows(np.arange(3), [np.random.default_rng(k) for k in range(3)], None)
    rng = np.random.default_rng(1)
    for _ in range(5):
        task.advance(0.3 * rng.uniform(-1, 1, (3, task.n_controlled)))
    task.batch.active[1] = 0
    frozen_obs, frozen_state = task.last_obs.copy(), task.batch.state.copy()
    for _ in range(5):
        task.advance(0.3 * rng.uniform(-1, 1, (3, task.n_controlled)))
        np.testing.assert_array_equal(task.last_obs[1], frozen_obs[1])
        np.testing.assert_array_equal(task.batch.state[:, 1], frozen_state[:, 1])
        assert not np.array_equal(task.last_obs[[0, 2]], frozen_obs[[0, 2]])
