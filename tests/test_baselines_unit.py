"""Unit tests of the baseline policies on hand-built observations, plus a small
sampled-data simulation of docs/model.md section 6 written out here (not the env) to
check the CACC and static policies' sign conventions end to end."""

from __future__ import annotations

import re

import numpy as np
import pytest
from scipy.integrate import quad, solve_ivp

from platoon_gym import baselines
from platoon_gym.baselines import AccGains, AccPolicy, CaccGains, CaccPolicy, StaticFeedbackPolicy, StaticGains, make_baseline
from platoon_gym.baselines.design import DEFAULT_ACC_GAINS, leader_gains_from_poles
from platoon_gym import observation as ob
from platoon_gym.actions import action_to_command

DT = 0.1


def random_observation(rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
    """Observations of the right layout with plausible random values."""
    obs = np.empty(shape + (ob.N_FEATURES,))
    obs[..., ob.SPACING_ERROR] = rng.normal(0.0, 2.0, shape)
    obs[..., ob.RELATIVE_SPEED] = rng.normal(0.0, 1.0, shape)
    obs[..., ob.SPEED] = rng.uniform(15.0, 25.0, shape)
    obs[..., ob.ACCELERATION] = rng.normal(0.0, 1.0, shape)
    obs[..., ob.LAST_COMMAND] = rng.normal(0.0, 1.0, shape)
    obs[..., ob.PREDECESSOR_ACCELERATION] = rng.normal(0.0, 1.0, shape)
    obs[..., ob.PREDECESSOR_COMMAND] = rng.normal(0.0, 1.0, shape)
    obs[..., ob.TAU] = rng.uniform(0.1, 2.0, shape)
    obs[..., ob.H] = rng.uniform(0.3, 1.5, shape)
    obs[..., ob.U_MIN] = rng.uniform(-6.0, -1.0, shape)
    obs[..., ob.U_MAX] = rng.uniform(0.5, 3.0, shape)
    obs[..., ob.PREDECESSOR_TAU] = rng.uniform(0.1, 2.0, shape)
    obs[..., ob.PREDECESSOR_U_MIN] = rng.uniform(-6.0, -1.0, shape)
    obs[..., ob.MESSAGE_AGE] = 0.0
    obs[..., ob.GAP] = obs[..., ob.SPACING_ERROR] + 3.0 + obs[..., ob.H] * obs[..., ob.SPEED]
    return obs


def policies() -> list[baselines.BaselinePolicy]:
    return [CaccPolicy(dt=DT), StaticFeedbackPolicy(), AccPolicy()]


def command_of(policy: baselines.BaselinePolicy, obs: np.ndarray, state=None, episode_start=None) -> np.ndarray:
    action, _ = policy.predict(obs, state, episode_start)
    return action_to_command(action, obs[..., ob.U_MIN], obs[..., ob.U_MAX])


@pytest.mark.parametrize("shape", [(3,), (4, 3), (2, 4, 3)])
@pytest.mark.parametrize("policy", policies(), ids=lambda p: p.name)
def test_shapes_and_dtype(policy: baselines.BaselinePolicy, shape: tuple[int, ...]) -> None:
    obs = random_observation(np.random.default_rng(1), shape)
    action, state = policy.predict(obs)
    assert action.shape == shape and action.dtype == np.float64
    if policy.stateful:
        assert state is not None and state.shape == shape and state.dtype == np.float64
        action2, state2 = policy.predict(obs, state, episode_start=np.zeros(shape[:-1], dtype=bool) if len(shape) > 1 else False)
        assert action2.shape == shape and state2.shape == shape
    else:
        assert state is None


def test_command_to_action_round_trips_without_clipping() -> None:
    rng = np.random.default_rng(2)
    obs = random_observation(rng, (64, 3))
    obs[..., ob.SPACING_ERROR] *= 5.0  # large demands, beyond the limits
    for policy in policies():
        state = rng.normal(0.0, 3.0, (64, 3)) if policy.stateful else None
        action, _ = policy.predict(obs, state)
        u, _ = policy.command(obs, state)
        np.testing.assert_allclose(action_to_command(action, obs[..., ob.U_MIN], obs[..., ob.U_MAX]), u, rtol=1e-12)
        assert np.max(np.abs(action)) > 1.0  # not clipped to the action space


@pytest.mark.parametrize("margin", [0.0, 2.0])
def test_static_feedback_equals_formula_24(margin: float) -> None:
    rng = np.random.default_rng(3)
    obs = random_observation(rng, (5, 3))
    gains = StaticGains(0.7, 1.9)
    got = command_of(StaticFeedbackPolicy(gains, margin=margin), obs)
    for index in np.ndindex(obs.shape[:-1]):
        o = obs[index]
        tau, h, a = o[ob.TAU], o[ob.H], o[ob.ACCELERATION]
        e, dv, a_prev = o[ob.SPACING_ERROR] - margin, o[ob.RELATIVE_SPEED], o[ob.PREDECESSOR_ACCELERATION]
        expected = (tau / h) * (a_prev - a + (h / tau) * a + 0.7 * e + 1.9 * (dv - h * a))
        assert got[index] == pytest.approx(expected, rel=1e-12, abs=1e-12)
    # the default gains place both poles of e'' + k2 e' + k1 e at -1 (docs/model.md section 5)
    np.testing.assert_allclose(np.roots([1.0, StaticFeedbackPolicy().gains.k2, StaticFeedbackPolicy().gains.k1]),
                               [-1.0, -1.0], atol=1e-7)


def test_static_feedback_margin_holds_a_larger_gap_at_rest() -> None:
    """At rest, with the gap M m larger than r + h v (spacing error e = M), the margin policy commands
    nothing, while the plain static feedback closes the gap."""
    obs = random_observation(np.random.default_rng(12), (3,))
    for feature in (ob.RELATIVE_SPEED, ob.ACCELERATION, ob.PREDECESSOR_ACCELERATION):
        obs[:, feature] = 0.0
    obs[:, ob.SPACING_ERROR] = 2.0
    np.testing.assert_allclose(command_of(StaticFeedbackPolicy(margin=2.0), obs), 0.0, atol=1e-12)
    assert np.all(command_of(StaticFeedbackPolicy(), obs) > 0.0)
    policy = make_baseline("static_feedback", margin=2.5)
    assert (policy.name, policy.margin) == ("static_feedback+2.5m", 2.5) and "margin=2.5" in repr(policy)
    assert StaticFeedbackPolicy(margin=0.0).name == "static_feedback"
    omegas = np.array([0.3, 3.0])  # a constant offset leaves the string gains as they are
    for key in ("a", "u"):
        np.testing.assert_array_equal(policy.analytic_string_gain(omegas, [1.0, 0.5, 0.9], [0.5] * 3)[key],
                                      StaticFeedbackPolicy().analytic_string_gain(omegas, [1.0, 0.5, 0.9], [0.5] * 3)[key])
    for bad in (-1.0, float("nan"), True, "2"):
        with pytest.raises(ValueError, match="margin must be a number in \\[0, 1000\\]"):
            StaticFeedbackPolicy(margin=bad)


def test_parse_baseline_spec() -> None:
    parse = baselines.parse_baseline_spec
    assert parse("static_feedback") == ("static_feedback", {}) and parse("static") == ("static", {})
    assert parse("static_feedback:margin=2") == ("static_feedback", {"margin": 2})
    assert parse("cacc:layout=local,poles=(-1, -2, -3)") == ("cacc", {"layout": "local", "poles": (-1, -2, -3)})
    for other in ("pretrained/ppo_local_heterogeneous", "C:/runs/model.zip", "runs:1", ""):
        assert parse(other) is None
    for bad in ("static_feedback:margin", "static_feedback:2", "static_feedback:margin=2)", "acc:gains=open('f')"):
        with pytest.raises(ValueError, match=re.escape(f"policy {bad!r}")):
            parse(bad)
    name, options = parse("cacc:layout=local")
    assert make_baseline(name, dt=DT, **options).name == "cacc_v2v"


def test_acc_ignores_v2v_features() -> None:
    rng = np.random.default_rng(4)
    obs = random_observation(rng, (3, 4))
    policy = AccPolicy()
    base = command_of(policy, obs)
    np.testing.assert_allclose(base, 0.2 * obs[..., ob.SPACING_ERROR] + 0.7 * obs[..., ob.RELATIVE_SPEED], rtol=1e-12)
    changed = obs.copy()
    changed[..., ob.PREDECESSOR_ACCELERATION] = rng.normal(0.0, 5.0, obs.shape[:-1])
    changed[..., ob.PREDECESSOR_COMMAND] = rng.normal(0.0, 5.0, obs.shape[:-1])
    np.testing.assert_array_equal(command_of(policy, changed), base)


def test_cacc_state_update_is_the_exact_first_order_filter() -> None:
    rng = np.random.default_rng(5)
    obs = random_observation(rng, (2, 3))
    state = rng.normal(0.0, 1.0, (2, 3))
    gains = CaccGains(0.8, 2.1, 1.3)
    policy = CaccPolicy(gains, dt=DT, layout="local")
    action, new_state = policy.predict(obs, state)
    command = action_to_command(action, obs[..., ob.U_MIN], obs[..., ob.U_MAX])
    for index in np.ndindex(obs.shape[:-1]):
        o, u = obs[index], state[index]
        tau, h, a = o[ob.TAU], o[ob.H], o[ob.ACCELERATION]
        e3 = o[ob.PREDECESSOR_ACCELERATION] - a + (h / tau) * a - (h / tau) * u
        q = 0.8 * o[ob.SPACING_ERROR] + 2.1 * (o[ob.RELATIVE_SPEED] - h * a) + 1.3 * e3 + o[ob.PREDECESSOR_COMMAND]
        closed_form = np.exp(-DT / h) * u + (1.0 - np.exp(-DT / h)) * q
        assert new_state[index] == pytest.approx(closed_form, rel=1e-12, abs=1e-12)
        # independent reference: integrate h u' + u = q over one period
        ode = solve_ivp(lambda t, x: (q - x) / h, (0.0, DT), [u], rtol=1e-11, atol=1e-12, dense_output=True)
        assert new_state[index] == pytest.approx(ode.y[0, -1], rel=1e-8, abs=1e-9)
        # the command is the filter output's average over the period
        average = quad(lambda t: ode.sol(t)[0], 0.0, DT, epsabs=1e-13)[0] / DT
        assert command[index] == pytest.approx(average, rel=1e-8, abs=1e-9)


def test_cacc_centralised_layout_uses_the_predecessors_controller_state() -> None:
    rng = np.random.default_rng(6)
    obs = random_observation(rng, (2, 3))
    state = rng.normal(0.0, 1.0, (2, 3))
    centralised = CaccPolicy(dt=DT).predict(obs, state)[1]
    by_hand = obs.copy()
    by_hand[:, 1:, ob.PREDECESSOR_COMMAND] = state[:, :-1]  # row 0 keeps the observed (leader's) command
    np.testing.assert_array_equal(centralised, CaccPolicy(dt=DT, layout="local").predict(by_hand, state)[1])
    assert not np.array_equal(centralised, CaccPolicy(dt=DT, layout="local").predict(obs, state)[1])
    with pytest.raises(ValueError, match="layout must be one of 'centralised', 'local', got 'telepathy'"):
        CaccPolicy(dt=DT, layout="telepathy")


@pytest.mark.parametrize("name", baselines.BASELINE_NAMES)
def test_local_layout_computes_every_row_alone(name: str) -> None:
    """What the env's ego mode needs of its baseline followers: make_baseline(name, dt=dt,
    layout="local") for every name, and each row's action and state depend on that row only."""
    rng = np.random.default_rng(9)
    obs = random_observation(rng, (2, 4))
    state = rng.normal(0.0, 1.0, (2, 4))
    policy = make_baseline(name, dt=DT, layout="local")
    assert policy.layout == "local" and "layout='local'" in repr(policy)
    action, next_state = policy.predict(obs, state if policy.stateful else None)
    # the MPC solves a QP per row, warm-started from that row's last solution: a repeated
    # solve agrees to OSQP's tolerance (eps 1e-4 on normalised actions), not bit for bit
    tolerance = 1e-4 if name == "mpc" else 0.0
    for row in range(4):
        alone, alone_state = policy.predict(obs[:, row : row + 1], state[:, row : row + 1] if policy.stateful else None)
        np.testing.assert_allclose(action[:, row : row + 1], alone, rtol=0.0, atol=tolerance)
        if policy.stateful:
            np.testing.assert_array_equal(next_state[:, row : row + 1], alone_state)


@pytest.mark.parametrize("cls", [StaticFeedbackPolicy, AccPolicy])
def test_own_row_controllers_are_one_controller_in_both_layouts(cls) -> None:
    obs = random_observation(np.random.default_rng(10), (3, 5))
    local, centralised = cls(layout="local"), cls(layout="centralised")
    assert (local.layout, centralised.layout) == ("local", "centralised")
    np.testing.assert_array_equal(local.predict(obs)[0], centralised.predict(obs)[0])
    with pytest.raises(ValueError, match="layout must be one of 'centralised', 'local'"):
        cls(layout="ideal")


def test_cacc_default_gains_are_20_per_truck() -> None:
    rng = np.random.default_rng(6)
    obs = random_observation(rng, (4,))
    state = rng.normal(0.0, 1.0, (4,))
    _, per_truck = CaccPolicy(dt=DT, layout="local").predict(obs, state)
    for i in range(4):
        tau = obs[i, ob.TAU]
        fixed_gains = CaccGains(tau, 3 * tau, 3 * tau - 1)
        _, fixed = CaccPolicy(fixed_gains, dt=DT, layout="local").predict(obs[i : i + 1], state[i : i + 1])
        assert per_truck[i] == pytest.approx(fixed[0], rel=1e-12)


def test_episode_start_resets_rows_before_acting() -> None:
    rng = np.random.default_rng(7)
    obs = random_observation(rng, (3, 2))
    state = rng.normal(0.0, 1.0, (3, 2))
    kept = state.copy()
    policy = CaccPolicy(dt=DT)
    action, new_state = policy.predict(obs, state, episode_start=np.array([True, False, False]))
    np.testing.assert_array_equal(state, kept)  # caller's state not mutated
    fresh_action, fresh_state = policy.predict(obs)
    old_action, old_state = policy.predict(obs, state)
    for row, reset in enumerate([True, False, False]):
        ref_a, ref_s = (fresh_action, fresh_state) if reset else (old_action, old_state)
        np.testing.assert_array_equal(action[row], ref_a[row])
        np.testing.assert_array_equal(new_state[row], ref_s[row])
    np.testing.assert_array_equal(action[0], policy.predict(obs, np.zeros_like(state))[0][0])  # initial state: u = 0
    single = obs[0]
    np.testing.assert_array_equal(policy.predict(single, state[0], episode_start=True)[1], fresh_state[0])
    np.testing.assert_array_equal(policy.predict(single, state[0], episode_start=False)[1], old_state[0])
    with pytest.raises(ValueError, match="episode_start"):
        policy.predict(obs, state, episode_start=np.array([True, False]))
    with pytest.raises(ValueError, match="state"):
        policy.predict(obs, state[:2])


@pytest.mark.parametrize("policy", policies(), ids=lambda p: p.name)
def test_bad_observation_raises(policy: baselines.BaselinePolicy) -> None:
    obs = random_observation(np.random.default_rng(8), (2, 3))
    with pytest.raises(ValueError, match=f"observation.*{ob.N_FEATURES}"):
        policy.predict(obs[..., :11])
    with pytest.raises(ValueError, match="observation"):
        policy.predict(np.float64(1.0))
    for index, value in [(ob.SPEED, np.nan), (ob.GAP, np.inf), (ob.TAU, 0.0), (ob.H, -0.5), (ob.U_MAX, 0.0), (ob.U_MIN, 1.0)]:
        bad = obs.copy()
        bad[0, 1, index] = value
        with pytest.raises(ValueError, match="observation"):
            policy.predict(bad)


def test_registry_and_repr() -> None:
    assert baselines.BASELINE_NAMES == ("cacc", "cacc_v2v", "cacc_fallback", "static_feedback", "acc", "mpc")
    assert make_baseline("cacc", dt=0.05).layout == "centralised"
    v2v = make_baseline("cacc_v2v", dt=0.05)
    assert (v2v.layout, v2v.name) == ("local", "cacc_v2v")
    assert repr(make_baseline("cacc", dt=0.05, layout="local")) == repr(v2v)
    assert make_baseline("cacc_v2v", dt=0.05, layout="local").layout == "local"
    with pytest.raises(ValueError, match="layout: baseline 'cacc_v2v' is the CACC with layout='local'"):
        make_baseline("cacc_v2v", dt=0.05, layout="centralised")
    with pytest.raises(ValueError, match="layout must be one of 'centralised', 'local', got 'ring'"):
        make_baseline("acc", layout="ring")
    with pytest.raises(ValueError, match="unknown option.*gainz.*options: gains"):
        make_baseline("static_feedback", gainz=(1.0, 2.0))
    with pytest.raises(ValueError, match="dt"):
        make_baseline("cacc")
    assert isinstance(make_baseline("acc", dt=0.05), AccPolicy)  # dt is accepted and unused
    assert isinstance(make_baseline("static"), StaticFeedbackPolicy)
    assert isinstance(make_baseline("static_feedback", gains=StaticGains(2.0, 3.0)), StaticFeedbackPolicy)
    assert isinstance(make_baseline("acc"), AccPolicy)
    with pytest.raises(ValueError, match="cacc.*static_feedback.*acc"):
        make_baseline("pid")
    with pytest.raises(ValueError, match="dt"):
        CaccPolicy(dt=0.0)
    with pytest.raises(ValueError, match="poles"):
        CaccPolicy(poles=(-1.0, -2.0), dt=DT)
    assert [p.name for p in policies()] == ["cacc", "static_feedback", "acc"]
    assert "kp=0.5" in repr(CaccPolicy(CaccGains(0.5, 1.5, 0.5), dt=DT)) and "k1=2" in repr(StaticFeedbackPolicy(StaticGains(2, 3)))
    assert "k2=0.7" in repr(AccPolicy()) and repr(AccPolicy()).endswith("layout='centralised')")


# --- analytic string gains, against closed forms written out here ----------------------------------

OMEGAS = np.array([0.05, 0.3, 1.0, 2.5, 8.0])


def magnitude(numerator: list[float], denominator: list[float], omega: np.ndarray) -> np.ndarray:
    """|N(j omega)/D(j omega)| of polynomials given highest power first, by complex arithmetic."""
    s = 1j * omega
    return np.abs(sum(c * s ** (len(numerator) - 1 - k) for k, c in enumerate(numerator))
                  / sum(c * s ** (len(denominator) - 1 - k) for k, c in enumerate(denominator)))


def test_cacc_analytic_string_gain_is_first_order_in_h() -> None:
    tau, h = [1.2, 0.8, 0.8, 0.8, 0.8], [0.5, 0.6, 0.6, 0.6, 0.6]  # the leader's values must not enter
    gains = CaccPolicy(dt=DT).analytic_string_gain(OMEGAS, tau, h)
    expected = 1.0 / np.sqrt(1.0 + (OMEGAS * 0.6) ** 2)
    np.testing.assert_allclose(gains["a"], expected, rtol=1e-12)
    np.testing.assert_allclose(gains["u"], expected, rtol=1e-12)
    assert CaccPolicy(CaccGains(0.5, 1.5, 0.5), dt=DT).analytic_string_gain(OMEGAS, tau, h)["a"] == pytest.approx(expected)
    # no closed form: V2V latency, unequal followers, no pair i >= 3, gains that do not stabilise (kp < 0)
    assert CaccPolicy(dt=DT, layout="local").analytic_string_gain(OMEGAS, tau, h) is None
    assert CaccPolicy(dt=DT).analytic_string_gain(OMEGAS, [1.2, 0.8, 0.9, 0.8, 0.8], h) is None
    assert CaccPolicy(dt=DT).analytic_string_gain(OMEGAS, tau, [0.5, 0.6, 0.6, 0.7, 0.6]) is None
    assert CaccPolicy(dt=DT).analytic_string_gain(OMEGAS, tau[:2], h[:2]) is None
    assert CaccPolicy(CaccGains(-1.0, 3.0, 2.0), dt=DT).analytic_string_gain(OMEGAS, tau, h) is None


def test_static_analytic_string_gain_is_the_worst_pair_of_26() -> None:
    tau, h = [0.9, 0.4, 0.7, 1.2, 0.5], [0.5, 0.5, 0.4, 0.6, 0.5]
    gains = StaticFeedbackPolicy().analytic_string_gain(OMEGAS, tau, h)
    pairs = [(tau[i], tau[i - 1], h[i]) for i in (2, 3, 4)]
    a = [1.0 / np.sqrt(1.0 + (OMEGAS * h_i) ** 2) for _, _, h_i in pairs]
    u = [np.sqrt(1 + (OMEGAS * t) ** 2) / np.sqrt((1 + (OMEGAS * t_p) ** 2) * (1 + (OMEGAS * h_i) ** 2))
         for t, t_p, h_i in pairs]
    np.testing.assert_allclose(gains["a"], np.max(a, axis=0), rtol=1e-12)
    np.testing.assert_allclose(gains["u"], np.max(u, axis=0), rtol=1e-12)
    assert StaticFeedbackPolicy(StaticGains(1.0, -0.5)).analytic_string_gain(OMEGAS, tau, h) is None
    assert StaticFeedbackPolicy().analytic_string_gain(OMEGAS, [1.0, 1.0], [0.5, 0.5]) is None


def test_static_input_gain_is_one_at_low_frequency_and_amplifies_iff_tau_grows_enough() -> None:
    rng = np.random.default_rng(11)
    grid = np.logspace(-4, 2, 3000)
    seen = {True: 0, False: 0}
    for _ in range(60):
        tau_leader, tau_p, tau_i, h_i = rng.uniform(0.2, 2.0, size=4)
        if abs(tau_i**2 - tau_p**2 - h_i**2) < 0.05:  # too close to the boundary for a finite grid
            continue
        policy = StaticFeedbackPolicy()
        u = policy.analytic_string_gain(grid, [tau_leader, tau_p, tau_i], [0.5, 0.5, h_i])["u"]
        assert u[0] == pytest.approx(1.0, abs=1e-6)  # omega -> 0: the input is passed on unchanged
        amplifies = tau_i**2 > tau_p**2 + h_i**2
        assert bool(np.max(u) > 1.0) == amplifies, (tau_p, tau_i, h_i)
        seen[amplifies] += 1
    assert seen[True] >= 5 and seen[False] >= 5, seen


def test_acc_analytic_string_gain_is_the_worst_pair() -> None:
    tau, h = [1.0, 0.5, 0.9, 0.6], [0.5, 0.5, 0.7, 0.5]
    k1, k2 = 0.3, 0.8
    gains = AccPolicy(AccGains(k1, k2)).analytic_string_gain(OMEGAS, tau, h)
    a, u = [], []
    for i in (2, 3):
        ratio = magnitude([k2, k1], [tau[i], 1.0, k1 * h[i] + k2, k1], OMEGAS)  # A_i/A_{i-1}
        a.append(ratio)
        u.append(ratio * magnitude([tau[i], 1.0], [tau[i - 1], 1.0], OMEGAS))  # U = (tau s + 1) A per truck
    np.testing.assert_allclose(gains["a"], np.max(a, axis=0), rtol=1e-12)
    np.testing.assert_allclose(gains["u"], np.max(u, axis=0), rtol=1e-12)
    # default gains (0.2, 0.7) lose stability for tau > h + 3.5 s: no steady-state response, no gain
    assert AccPolicy().analytic_string_gain(OMEGAS, [1.0, 4.5, 1.0], [0.5, 0.5, 0.5]) is None
    assert AccPolicy().analytic_string_gain(OMEGAS, [1.0, 3.5, 1.0], [0.5, 0.5, 0.5]) is not None


def test_analytic_string_gain_checks_the_platoon_and_defaults_to_none() -> None:
    class Constant(baselines.BaselinePolicy):
        def command(self, observation, state):
            return np.zeros(observation.shape[:-1]), None

    assert Constant().analytic_string_gain(OMEGAS, [1.0] * 4, [0.5] * 4) is None
    for policy in policies():
        with pytest.raises(ValueError, match="tau must be"):
            policy.analytic_string_gain(OMEGAS, [1.0, -1.0, 1.0], [0.5] * 3)
        with pytest.raises(ValueError, match="h must be"):
            policy.analytic_string_gain(OMEGAS, [1.0] * 3, [[0.5] * 3])
        with pytest.raises(ValueError, match="one value per truck"):
            policy.analytic_string_gain(OMEGAS, [1.0] * 3, [0.5] * 4)


def simulate_thesis_case(policy: baselines.BaselinePolicy, dt: float, t_end: float = 30.0) -> dict[str, np.ndarray]:
    """docs/model.md section 6: four trucks, tau = 1, h = 0.5, leader (18) in continuous
    time disturbed by w = -1 on [0, 2) s; followers' commands held over dt (RK4 with
    4 substeps); truck 2 receives u_1(t_k), trucks 3-4 their predecessor's last command."""
    tau, h, v0, n = 1.0, 0.5, 20.0, 3
    k1, k2, k3 = leader_gains_from_poles(tau, h)
    lead = np.zeros(3)  # v1, a1, u1
    fol = np.zeros((n, 3))  # e, v, a of trucks 2..4
    held, state = np.zeros(n), None
    peaks = {"e": np.zeros(n), "a": np.zeros(n), "u": np.zeros(n), "t_e2": 0.0}

    def deriv(lead, fol, held, w):
        v1, a1, u1 = lead
        d_lead = np.array([a1, (-a1 + u1 + w) / tau, (-u1 + k1 * v1 + k2 * a1 + k3 * u1) / h])
        v_prev = np.concatenate([[v1], fol[:-1, 1]])
        d_fol = np.stack([v_prev - fol[:, 1] - h * fol[:, 2], fol[:, 2], (-fol[:, 2] + held) / tau], axis=1)
        return d_lead, d_fol

    for k in range(int(round(t_end / dt))):
        obs = np.zeros((n, ob.N_FEATURES))
        v_prev = np.concatenate([[lead[0]], fol[:-1, 1]])
        obs[:, ob.SPACING_ERROR], obs[:, ob.SPEED], obs[:, ob.ACCELERATION] = fol[:, 0], v0 + fol[:, 1], fol[:, 2]
        obs[:, ob.RELATIVE_SPEED] = v_prev - fol[:, 1]
        obs[:, ob.GAP] = fol[:, 0] + 3.0 + h * obs[:, ob.SPEED]
        obs[:, ob.LAST_COMMAND] = held
        obs[:, ob.PREDECESSOR_ACCELERATION] = np.concatenate([[lead[1]], fol[:-1, 2]])
        obs[:, ob.PREDECESSOR_COMMAND] = np.concatenate([[lead[2]], held[:-1]])
        obs[:, ob.TAU], obs[:, ob.H], obs[:, ob.U_MIN], obs[:, ob.U_MAX] = tau, h, -10.0, 10.0
        obs[:, ob.PREDECESSOR_TAU], obs[:, ob.PREDECESSOR_U_MIN] = tau, -10.0
        action, state = policy.predict(obs, state)
        held = action_to_command(action, obs[:, ob.U_MIN], obs[:, ob.U_MAX])
        w = -1.0 if k * dt < 2.0 - 1e-9 else 0.0
        sub = dt / 4
        for _ in range(4):
            k1l, k1f = deriv(lead, fol, held, w)
            k2l, k2f = deriv(lead + sub / 2 * k1l, fol + sub / 2 * k1f, held, w)
            k3l, k3f = deriv(lead + sub / 2 * k2l, fol + sub / 2 * k2f, held, w)
            k4l, k4f = deriv(lead + sub * k3l, fol + sub * k3f, held, w)
            lead = lead + sub / 6 * (k1l + 2 * k2l + 2 * k3l + k4l)
            fol = fol + sub / 6 * (k1f + 2 * k2f + 2 * k3f + k4f)
        if abs(fol[0, 0]) > peaks["e"][0]:
            peaks["t_e2"] = (k + 1) * dt
        peaks["e"] = np.maximum(peaks["e"], np.abs(fol[:, 0]))
        peaks["a"] = np.maximum(peaks["a"], np.abs(fol[:, 2]))
        peaks["u"] = np.maximum(peaks["u"], np.abs(held))
    return peaks


def test_cacc_reproduces_thesis_table_at_small_dt() -> None:
    peaks = simulate_thesis_case(CaccPolicy(dt=0.01), dt=0.01)
    # docs/model.md section 6 table (continuous time); the sampled controller departs by
    # O(dt), which at dt = 0.01 is within the 1 % (e) and 2 % (a, u) of the issue.
    assert peaks["e"][0] == pytest.approx(0.49973, rel=0.01)
    assert peaks["t_e2"] == pytest.approx(3.164, abs=0.05)
    np.testing.assert_allclose(peaks["a"], [0.488, 0.435, 0.391], rtol=0.02)
    np.testing.assert_allclose(peaks["u"], [0.648, 0.589, 0.527], rtol=0.02)
    assert np.all(peaks["e"][1:] < 0.01 * peaks["e"][0])  # identically 0 in continuous time


def test_static_feedback_keeps_spacing_error_near_zero_homogeneous() -> None:
    # (26): e'' + k2 e' + k1 e = 0 from rest, so e = 0 in continuous time; sampled: O(dt)
    peaks = simulate_thesis_case(StaticFeedbackPolicy(), dt=0.01)
    assert np.all(peaks["e"] < 2e-3) and np.all(peaks["a"] > 0.3)  # measured 8e-4 at dt = 0.01


def test_the_cacc_falls_back_to_an_acc_on_stale_rows_and_resumes_without_a_jump() -> None:
    """Rows whose message is older than max_message_age get the ACC command
    k1 (e - (h_fb - h) V) + k2 dV (with the filter state set to it); fresh rows get
    exactly the local CACC's command and state."""
    from platoon_gym.env import PlatoonEnv

    env = PlatoonEnv(n_trucks=4, scenario="brake", scenario_params={"depth": 3.0, "duration": 3.0, "start": 0.0})
    obs, _ = env.reset(seed=0)
    for _ in range(20):  # a braking platoon: every column moves
        obs, *_ = env.step(make_baseline("static_feedback").predict(obs)[0])
    obs = obs.astype(np.float64)
    plain, fallback = make_baseline("cacc_v2v", dt=0.1), make_baseline("cacc_fallback", dt=0.1, fallback_headway=1.5)
    assert fallback.name == "cacc_fallback" and fallback.layout == "local"
    state = np.array([0.3, -0.2, 0.1])
    stale = obs.copy()
    stale[1, ob.MESSAGE_AGE] = 0.6  # beyond the default 0.5 s
    u_plain, s_plain = plain.command(stale, state)
    u_fb, s_fb = fallback.command(stale, state)
    k1, k2 = DEFAULT_ACC_GAINS
    acc = k1 * (stale[1, ob.SPACING_ERROR] - (1.5 - stale[1, ob.H]) * stale[1, ob.SPEED]) + k2 * stale[1, ob.RELATIVE_SPEED]
    assert u_fb[1] == pytest.approx(acc, abs=1e-12) and s_fb[1] == u_fb[1]
    np.testing.assert_array_equal(u_fb[[0, 2]], u_plain[[0, 2]])
    np.testing.assert_array_equal(s_fb[[0, 2]], s_plain[[0, 2]])
    assert not np.isclose(u_fb[1], u_plain[1])
    # messages back: the CACC runs from the state the fallback left, the truck's last input
    resumed, _ = fallback.command(obs, s_fb)
    np.testing.assert_array_equal(resumed, plain.command(obs, s_fb)[0])
    with pytest.raises(ValueError, match="fallback must be one of"):
        make_baseline("cacc", dt=0.1, fallback="brake")
    with pytest.raises(ValueError, match="max_message_age must be a finite number >= 0"):
        make_baseline("cacc_fallback", dt=0.1, max_message_age=-1.0)


@pytest.mark.parametrize("column, value, message", [
    ("tau", 0.0, "tau must be > 0"), ("h", -0.1, "h must be > 0"), ("u_min", 0.5, "u_min must be < 0"),
    ("u_max", 0.0, "u_max must be > 0"), ("predecessor_tau", -1.0, "predecessor_tau must be > 0"),
    ("predecessor_u_min", 0.0, "predecessor_u_min must be < 0"), ("message_age", -0.1, "message_age must be >= 0"),
    ("gap", np.inf, "must be finite, got 1 NaN/inf"), ("speed", np.nan, "must be finite, got 1 NaN/inf"),
])
def test_every_baseline_names_the_observation_feature_that_is_out_of_range(column, value, message):
    env_obs = np.tile(np.array([10.0, 0.0, 0.0, 20.0, 0.0, 0.0, 0.0, 0.0, 0.6, 0.5, -4.0, 1.3, 0.6, -4.0, 0.0]),
                      (6, 3, 1))  # fmt: skip
    assert env_obs.shape[-1] == ob.N_FEATURES
    make_baseline("static_feedback").predict(env_obs)  # valid as it is
    bad = env_obs.copy()
    bad[4, 1, ob.column_index(column)] = value
    for name in ("static_feedback", "cacc", "acc"):
        with pytest.raises(ValueError, match=re.escape(message)):
            make_baseline(name, dt=0.1).predict(bad)


def test_a_non_finite_entry_is_named_before_a_sign_and_signs_in_their_order():
    from platoon_gym.baselines.policy import validate_observation

    obs = np.tile(np.array([10.0, 0.0, 0.0, 20.0, 0.0, 0.0, 0.0, 0.0, 0.6, 0.5, -4.0, 1.3, 0.6, -4.0, 0.0]), (5, 1))
    obs[0, ob.column_index("u_max")] = -1.0  # a sign, in the first row
    obs[3, ob.column_index("tau")] = -2.0  # an earlier check, in a later row
    with pytest.raises(ValueError, match="feature tau must be > 0"):
        validate_observation(obs)
    obs[4, 0] = np.nan
    with pytest.raises(ValueError, match="must be finite"):
        validate_observation(obs)
