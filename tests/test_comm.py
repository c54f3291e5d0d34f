"""V2V delay, packet loss and sensor noise (platoon_gym.comm): ideal settings
change nothing, a delayed run equals the ideal platoon fed the delayed messages
by hand, loss rates and burst lengths match their settings statistically,
noise has its std and only the observation sees it."""

from __future__ import annotations

import math

import gymnasium as gym
import numba
import numpy as np
import pytest

import platoon_gym  # noqa: F401
from platoon_gym import comm
from platoon_gym.baselines import make_baseline
from platoon_gym.env import PlatoonEnv
from platoon_gym.observation import column_index
from platoon_gym.rollout import rollout

HET = dict(n_trucks=5, tau=[0.6, 0.9, 0.5, 1.1, 0.7], h=0.5, u_max=2.0, u_min=-4.0, scenario="brake",
           scenario_params={"depth": 3.0, "duration": 3.0, "start": 1.0}, duration=12.0)
PRED_ACC, PRED_CMD, AGE = (column_index(c) for c in ("predecessor_acceleration", "predecessor_command", "message_age"))
GAP, ERROR, REL, SPEED, ACC = (column_index(c) for c in ("gap", "spacing_error", "relative_speed", "speed",
                                                         "acceleration"))


def run(env: gym.Env, policy, seed: int = 0):
    """(observations, infos) of one episode of ``policy`` (a callable obs -> action)."""
    obs, info = env.reset(seed=seed)
    observations, infos = [obs], [info]
    while True:
        obs, _, terminated, truncated, info = env.step(policy(obs))
        observations.append(obs)
        infos.append(info)
        if terminated or truncated:
            return np.array(observations), infos


def test_ideal_settings_given_explicitly_change_no_bit():
    cacc = make_baseline("cacc", dt=0.1)

    def policy(obs):
        return cacc.predict(obs)[0] + 0.3 * np.sin(obs[:, GAP])  # exercises every column

    ideal = dict(v2v_delay=0.0, v2v_loss=0.0, v2v_burst_length=1.0, v2v_loss_model="bernoulli",
                 sensor_noise={"gap": 0.0, "relative_speed": 0.0, "speed": 0.0, "acceleration": 0.0})
    a_obs, a_info = run(PlatoonEnv(**HET, initial_spacing_error_std=0.3), policy, seed=4)
    b_obs, b_info = run(PlatoonEnv(**HET, initial_spacing_error_std=0.3, **ideal), policy, seed=4)
    assert a_obs.tobytes() == b_obs.tobytes()
    for x, y in zip(a_info, b_info):
        assert x["position"].tobytes() == y["position"].tobytes()
        assert np.all(y["v2v_delivered"]) and np.all(y["v2v_message_age"] == 0.0)


@pytest.mark.parametrize("noise", [None, {"gap": 0.1, "speed": 0.05}])
def test_the_ideal_link_shortcut_equals_the_message_history(noise):
    # ideal V2V skips the history and reads the predecessor's state (comm.relays); the same
    # platoon forced through broadcast and deliver must give every bit of the observation
    from platoon_gym import kernel

    from platoon_gym.batch import PlatoonBatch

    cacc = make_baseline("cacc", dt=0.1)
    runs = []
    for shortcut in (True, False):
        env = PlatoonEnv(**HET, initial_spacing_error_std=0.3, sensor_noise=noise)
        old = env.task.batch  # an ideal platoon's batch holds no link rows: give it all of them
        env.task.batch = PlatoonBatch(1, old.n_trucks, old.dt, old.leader_saturation, links=True)
        obs, _ = env.reset(seed=9)
        batch = env.task.batch
        assert batch.counters[kernel.IDEAL_V2V, 0] == 1
        batch.counters[kernel.IDEAL_V2V, 0] = int(shortcut)
        seen = [obs]
        for _ in range(150):
            obs, _, terminated, truncated, info = env.step(cacc.predict(obs)[0] + 0.3 * np.sin(obs[:, GAP]))
            seen.append(obs)
            assert np.all(info["v2v_delivered"]) and np.all(info["v2v_message_age"] == 0.0)
            if terminated or truncated:
                break
        runs.append(np.array(seen))
    assert runs[0].shape == runs[1].shape and runs[0].tobytes() == runs[1].tobytes()


@pytest.mark.parametrize("dt, delay", [(0.1, 0.1), (0.1, 0.25), (0.05, [0.0, 0.12, 0.3, 0.0, 0.05])])
def test_a_delayed_run_equals_the_ideal_platoon_fed_the_delayed_messages_by_hand(dt, delay):
    """The CACC reads its predecessor's acceleration and command by V2V. With a delay D
    each follower acts on the message sent ceil(D / dt) periods ago: the ideal platoon
    driven by a CACC that is handed those messages by hand (equilibrium ones before the
    start) must move identically."""
    cacc = make_baseline("cacc", dt=dt)
    steps = np.array([math.ceil(d / dt - 1e-9) for d in np.broadcast_to(delay, (5,))])[1:]  # per follower
    delayed_obs, delayed_info = run(PlatoonEnv(**HET, dt=dt, v2v_delay=delay), lambda o: cacc.predict(o)[0])

    history: list[np.ndarray] = []

    def by_hand(obs):
        history.append(obs[:, [PRED_ACC, PRED_CMD]].copy())
        fed = obs.copy()
        for j, d in enumerate(steps):
            k = len(history) - 1 - d
            fed[j, [PRED_ACC, PRED_CMD]] = history[k][j] if k >= 0 else 0.0  # equilibrium: a = u = 0
            fed[j, AGE] = np.float32(d * dt)
        by_hand.fed.append(fed)
        return cacc.predict(fed)[0]

    by_hand.fed = []
    ideal_obs, ideal_info = run(PlatoonEnv(**HET, dt=dt), by_hand)
    assert len(ideal_info) == len(delayed_info)
    for x, y in zip(delayed_info, ideal_info):
        np.testing.assert_allclose(x["position"], y["position"], rtol=0, atol=1e-9)
        np.testing.assert_allclose(x["speed"], y["speed"], rtol=0, atol=1e-9)
    np.testing.assert_allclose(delayed_obs[:-1], np.array(by_hand.fed), rtol=0, atol=1e-6)  # float32 columns
    assert not np.allclose(delayed_obs[:, :, PRED_ACC], ideal_obs[:, :, PRED_ACC])  # the delay did something


def _links(n_envs: int, n_steps: int, **kwargs) -> np.ndarray:
    """delivered flags (steps, envs, followers) of a vector env run without resets."""
    venv = gym.make_vec("PlatoonGym/Thesis-v1", num_envs=n_envs, vectorization_mode="vector_entry_point",
                        n_trucks=10, duration=n_steps * 0.1 + 1.0, scenario="thesis", **kwargs)
    venv.reset(seed=11)
    flags = []
    for _ in range(n_steps):
        *_, info = venv.step(np.zeros(venv.action_space.shape))
        flags.append(info["v2v_delivered"][:, 1:])
    venv.close()
    return np.array(flags)


def test_bernoulli_losses_have_the_set_rate_and_no_memory():
    p = 0.3
    lost = ~_links(128, 100, v2v_loss=p)  # 115200 messages
    n = lost.size
    assert abs(lost.mean() - p) < 3 * math.sqrt(p * (1 - p) / n)
    after_loss = lost[1:][lost[:-1]]  # independent: a loss says nothing about the next message
    assert abs(after_loss.mean() - p) < 3 * math.sqrt(p * (1 - p) / after_loss.size)


def _burst_lengths(lost: np.ndarray) -> np.ndarray:
    """Lengths of the runs of losses per link that start and end inside the record."""
    lengths = []
    series = lost.reshape(lost.shape[0], -1).T
    for s in series:
        edges = np.flatnonzero(np.diff(s.astype(np.int8)))
        starts, ends = edges[s[edges + 1]] + 1, edges[~s[edges + 1]] + 1
        if starts.size and ends.size:
            ends = ends[ends > starts[0]]
            lengths.extend((ends - starts[: ends.size]).tolist())
    return np.array(lengths)


def test_gilbert_elliott_bursts_have_the_set_mean_length_and_rate():
    p, burst = 0.3, 5.0
    lost = ~_links(128, 300, v2v_loss=p, v2v_loss_model="gilbert_elliott", v2v_burst_length=burst)
    lengths = _burst_lengths(lost)
    assert lengths.size > 5000 and abs(lengths.mean() / burst - 1) < 0.05
    fail, recover = comm.burst_transitions(p, burst)
    rho = 1 - fail - recover  # the chain's lag-one correlation widens the rate's standard error
    n = lost.size
    assert abs(lost.mean() - p) < 3 * math.sqrt(p * (1 - p) / n * (1 + rho) / (1 - rho))
    bernoulli = _burst_lengths(~_links(128, 300, v2v_loss=p))
    assert abs(bernoulli.mean() - 1 / (1 - p)) < 0.05 / (1 - p)  # geometric: the special case B = 1/(1-p)


def test_a_follower_keeps_the_last_message_and_its_age_grows():
    env = PlatoonEnv(**HET, v2v_delay=0.2, v2v_loss=0.5, v2v_loss_model="gilbert_elliott", v2v_burst_length=3)
    cacc = make_baseline("cacc", dt=0.1)
    obs, info = env.reset(seed=2)
    previous = obs
    seen_loss = 0
    while True:
        obs, _, terminated, truncated, info = env.step(cacc.predict(obs)[0])
        for j in range(obs.shape[0]):
            if info["v2v_delivered"][j + 1]:
                assert obs[j, AGE] == np.float32(0.2)
            else:
                seen_loss += 1
                assert obs[j, AGE] == np.float32(previous[j, AGE] + np.float32(0.1)) or \
                    abs(obs[j, AGE] - previous[j, AGE] - 0.1) < 1e-6
                assert obs[j, PRED_ACC] == previous[j, PRED_ACC] and obs[j, PRED_CMD] == previous[j, PRED_CMD]
        np.testing.assert_allclose(info["v2v_message_age"][1:], obs[:, AGE], atol=1e-6)
        previous = obs
        if terminated or truncated:
            break
    assert seen_loss > 50


def test_a_link_that_loses_everything_holds_the_equilibrium_message():
    env = PlatoonEnv(**HET, v2v_loss=[0.0, 1.0, 0.0, 1.0, 0.0])
    obs, _ = env.reset(seed=0)
    for k in range(1, 30):
        obs, *_, info = env.step(np.full(4, -0.3))  # every follower brakes: its messages change
        assert obs[0, PRED_ACC] == 0.0 and obs[2, PRED_CMD] == 0.0  # never received anything new
        assert obs[0, AGE] == pytest.approx(0.1 * k) and obs[1, AGE] == 0.0
    assert obs[1, PRED_ACC] < 0.0 and obs[1, AGE] == 0.0  # a good link tells the brake


def test_sensor_noise_has_its_std_and_reaches_only_the_observation():
    std = {"gap": 0.5, "relative_speed": 0.2, "speed": 0.1, "acceleration": 0.05}
    calm = {**HET, "duration": 60.0, "scenario": "thesis", "scenario_params": None}
    noisy, exact = PlatoonEnv(**calm, sensor_noise=std), PlatoonEnv(**calm)
    rng = np.random.default_rng(0)
    actions = rng.uniform(-0.05, 0.05, (599, 4))  # small: no gap closes in 60 s
    o1, i1 = noisy.reset(seed=5)
    o2, i2 = exact.reset(seed=5)
    errors = {name: [] for name in std}
    combined = []
    for a in actions:
        for name, column in (("gap", GAP), ("relative_speed", REL), ("speed", SPEED), ("acceleration", ACC)):
            errors[name].append(o1[:, column].astype(np.float64) - o2[:, column])
        combined.append((o1[:, ERROR] - o2[:, ERROR]) - (errors["gap"][-1] - 0.5 * errors["speed"][-1]))
        o1, r1, *_, i1 = noisy.step(a)
        o2, r2, *_, i2 = exact.step(a)
        assert r1 == r2 and i1["position"].tobytes() == i2["position"].tobytes()  # the trucks never notice
    n = actions.shape[0] * 4
    for name, e in errors.items():
        e = np.array(e).ravel()
        assert abs(e.mean()) < 4 * std[name] / math.sqrt(n), name
        assert abs(e.std() / std[name] - 1) < 4 / math.sqrt(2 * n), name  # the sample std's relative SE
    assert np.max(np.abs(combined)) < 1e-5  # the observed e is the noisy gap minus h times the noisy speed
    gaps = np.array(errors["gap"])
    assert abs(np.corrcoef(gaps[1:, 0], gaps[:-1, 0])[0, 1]) < 0.15  # fresh noise every instant


def test_the_ziggurat_layers_each_hold_the_same_area_and_tile_the_curve():
    """Closed forms: layer 0 is the rectangle [0, R] x [0, f(R)] plus the tail, R f(R) + sqrt(pi/2)
    erfc(R / sqrt 2); each layer above it is x_{i-1} (f(x_i) - f(x_{i-1})); the top one reaches f = 1.
    The published R and V carry 12 digits, so the recursion over 254 layers drifts by about 1e-9."""
    from scipy.special import erfc

    r, v = comm._ZIGGURAT_R, comm._ZIGGURAT_V
    edges, tops, bottoms = comm.ZIGGURAT_INNER, comm.ZIGGURAT_TOP, comm.ZIGGURAT_BOTTOM
    assert r * math.exp(-r * r / 2) + math.sqrt(math.pi / 2) * erfc(r / math.sqrt(2)) == pytest.approx(v, rel=1e-11)
    assert comm.ZIGGURAT_SCALE[0] * 2.0**52 * math.exp(-r * r / 2) == pytest.approx(v, rel=1e-14)
    areas = edges[:-1] * (tops[1:] - bottoms[1:])  # layers 1 .. 255 span [0, x_{i-1}]
    np.testing.assert_allclose(areas, v, rtol=2e-9)
    np.testing.assert_allclose(comm.ZIGGURAT_SCALE[1:] * 2.0**52, edges[:-1], rtol=1e-15)
    assert edges[-1] == 0.0 and tops[-1] == 1.0 and np.all(np.diff(edges) < 0)
    np.testing.assert_allclose(bottoms[1:], tops[:-1], rtol=0)  # the layers stack without gaps


def test_the_ziggurat_draws_standard_normals():
    """2 million draws against the normal CDF (Kolmogorov-Smirnov), the first four moments, the density
    beside the inner edges (the wedges), and the tail beyond R, each within the spread a correct sampler
    shows: the stream is seeded, so the test is deterministic, and the bounds are 4-5 standard errors
    wide (a KS p-value above 1e-3). A tail drawn as R + Exp(R) without Marsaglia's rejection differs
    from the normal tail by a KS distance of 0.037: 13 000 tail draws make that p < 1e-12."""
    from scipy import stats

    @numba.njit
    def draw(n, seed):
        state, out = np.uint64(np.array([seed], dtype=np.int64)[0]), np.empty(n)  # as the step reads a row's
        for k in range(n):
            out[k], state = comm.standard_normal(state)
        return out

    @numba.njit
    def tail_excess(n, seed):
        state, out = np.uint64(np.array([seed], dtype=np.int64)[0]), []
        for _ in range(n):
            x, state = comm.standard_normal(state)
            x = abs(x)
            if x > comm._ZIGGURAT_R:
                out.append(x - comm._ZIGGURAT_R)
        return np.array(out)

    n = 2_000_000
    z = draw(n, 12345)
    assert stats.kstest(z, "norm").pvalue > 1e-3
    assert abs(z.mean()) < 4 / math.sqrt(n)
    assert abs(z.var() - 1) < 4 * math.sqrt(2 / n)
    assert abs(stats.skew(z)) < 4 * math.sqrt(6 / n) and abs(stats.kurtosis(z)) < 4 * math.sqrt(24 / n)
    # the tail beyond R (2.6e-4 of the draws) from 50 million draws: how often, and its shape given |z| > R
    r, big = comm._ZIGGURAT_R, 50_000_000
    excess = tail_excess(big, 99)
    tail = 2 * stats.norm.sf(r)
    assert abs(excess.size / big - tail) < 5 * math.sqrt(tail / big)
    assert stats.kstest(excess, lambda t: 1 - stats.norm.sf(r + t) / stats.norm.sf(r)).pvalue > 1e-3
    # the wedges: the density just outside each layer's inner edge, where only the wedge test accepts
    width = 0.02
    for x in comm.ZIGGURAT_INNER[[1, 60, 200, 254]]:
        p = stats.norm.cdf(x + width) - stats.norm.cdf(x)
        assert abs(np.mean((z > x) & (z < x + width)) - p) < 5 * math.sqrt(p / n), x
    assert np.array_equal(draw(1000, 7), draw(1000, 7)) and not np.array_equal(draw(1000, 7), draw(1000, 8))


def test_lossy_noisy_runs_are_seeded_and_a_batch_equals_single_envs():
    kwargs = dict(HET, v2v_loss_model="gilbert_elliott", v2v_burst_length=4.0, v2v_delay=0.15,
                  sensor_noise={"gap": 0.2, "speed": 0.05}, randomize={"v2v_loss": (0.1, 0.5)})
    cacc = make_baseline("cacc", dt=0.1)
    a = rollout(PlatoonEnv(**kwargs), cacc, seed=3)
    b = rollout(PlatoonEnv(**kwargs), cacc, seed=3)
    c = rollout(PlatoonEnv(**kwargs), cacc, seed=4)
    assert a.position.tobytes() == b.position.tobytes() and a.position.tobytes() != c.position.tobytes()
    venv = gym.make_vec("PlatoonGym/Thesis-v1", num_envs=3, vectorization_mode="vector_entry_point", **kwargs)
    obs, _ = venv.reset(seed=[3, 4, 5])
    singles = [PlatoonEnv(**kwargs) for _ in range(3)]
    single_obs = [env.reset(seed=s)[0] for env, s in zip(singles, (3, 4, 5))]
    for _ in range(60):
        np.testing.assert_array_equal(obs, np.array(single_obs))
        actions = cacc.predict(obs)[0]
        obs, *_ = venv.step(actions)
        single_obs = [env.step(act)[0] for env, act in zip(singles, actions)]


def test_the_stream_is_splitmix64():
    """The compiled stream against the published algorithm, written out in Python integers."""

    @numba.njit
    def draws(seed, n):
        state, out = np.uint64(np.array([seed], dtype=np.int64)[0]), np.empty(n)  # as the step reads a row's
        for k in range(n):
            out[k], state = comm.uniform(state)
        return out

    def reference(seed, n):
        s, out = seed % 2**64, []
        for _ in range(n):
            s = (s + 0x9E3779B97F4A7C15) % 2**64
            z = ((s ^ (s >> 30)) * 0xBF58476D1CE4E5B9) % 2**64
            z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) % 2**64
            out.append(((z ^ (z >> 31)) >> 11) / 2**53)
        return out

    for seed in (0, 1, -1, 2**62, -(2**63)):
        assert draws(seed, 8).tolist() == reference(seed, 8)


@pytest.mark.parametrize("kwargs, message", [
    ({"v2v_delay": -0.1}, r"v2v_delay must be a finite number in \[0, 10\] \[s\], got -0.1"),
    ({"v2v_delay": [0.0, 0.1, float("nan"), 0.0]}, r"v2v_delay\[2\] must be a finite number"),
    ({"v2v_loss": 1.5}, r"v2v_loss must be a finite number in \[0, 1\]"),
    ({"v2v_loss": -0.01}, r"v2v_loss must be"),
    ({"randomize": {"v2v_loss": (0.2, 1.2)}}, r"randomize\['v2v_loss'\] must be a finite number in \[0, 1\]"),
    ({"v2v_burst_length": 0.5}, r"v2v_burst_length must be a finite number in \[1, 1e\+06\]"),
    ({"sensor_noise": {"gap": -1.0}}, r"sensor_noise\['gap'\] must be a finite number in \[0, 1000\] \[m\]"),
    ({"sensor_noise": {"speed": float("inf")}}, r"sensor_noise\['speed'\] must be a finite number"),
    ({"sensor_noise": {"radar": 0.1}}, r"sensor_noise has unknown quantity radar; allowed: gap"),
    ({"sensor_noise": 0.1}, r"sensor_noise must be a dict"),
    ({"v2v_loss_model": "markov"}, r"v2v_loss_model must be one of 'bernoulli', 'gilbert_elliott', got 'markov'"),
    ({"v2v_loss_model": "gilbert_elliott", "v2v_loss": 0.8, "v2v_burst_length": 2.0},
     r"v2v_loss_model='gilbert_elliott': a loss rate of 0.8 needs v2v_burst_length >= .* = 4 messages"),
])
def test_bad_communication_settings_are_named(kwargs, message):
    with pytest.raises(ValueError, match=message):
        PlatoonEnv(**kwargs)
