"""The physics kernel against independent references: scipy's expm and
scipy's ODE integrator."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg
from scipy.integrate import solve_ivp

import gymnasium as gym
import platoon_gym  # noqa: F401  (registers the ids)
from platoon_gym import dynamics
from platoon_gym.leader import leader_closed_loop_matrices, leader_gains_from_poles
from platoon_gym.scenarios import make_scenario


def zoh_by_expm(x0: np.ndarray, u: float, tau: float, dt: float) -> np.ndarray:
    a, b = dynamics.truck_state_matrices(tau)
    m = np.zeros((4, 4))
    m[:3, :3], m[:3, 3] = a, b
    return (scipy.linalg.expm(m * dt) @ np.append(x0, u))[:3]


@pytest.mark.parametrize("dt", [1e-3, 0.01, 0.1, 0.5, 3.0])  # 3.0 > 2 tau: where Euler diverges
def test_truck_step_equals_matrix_exponential(dt):
    rng = np.random.default_rng(1)
    tau = rng.uniform(0.1, 3.0, size=20)
    s, v, a, u = (rng.normal(scale=k, size=20) for k in (100.0, 20.0, 2.0, 3.0))
    aa, au, va, vu, sa, su = dynamics.zoh_coefficients(tau, dynamics.one_minus_decay(tau, dt), dt)
    got = np.stack(dynamics.truck_zoh(s, v, a, u, dt, sa, su, va, vu, aa, au), axis=1)
    want = np.stack([zoh_by_expm(np.array([s[i], v[i], a[i]]), u[i], tau[i], dt) for i in range(20)])
    # Relative to the state's scale (|s| ~ 100 m): both are exact up to round-off.
    np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-9)


def leader_reference(tau: float, h: float, v_ref: float, w_of_t, breakpoints, t_eval: np.ndarray) -> np.ndarray:
    """(s, V, a, u_1) of the unsaturated leader by a tight-tolerance ODE solve,
    restarted at each discontinuity of w."""
    k1, k2, k3 = leader_gains_from_poles(tau, h)

    def rhs(t, x):
        s, v, a, u = x
        q = k1 * (v - v_ref) + k2 * a + k3 * u
        return [v, a, (-a + u + w_of_t(t)) / tau, (-u + q) / h]

    edges = [0.0, *[b for b in breakpoints if 0 < b < t_eval[-1]], t_eval[-1]]
    x = np.array([0.0, v_ref, 0.0, 0.0])
    out = np.empty((t_eval.size, 4))
    for lo, hi in zip(edges[:-1], edges[1:]):
        inside = (t_eval >= lo) & (t_eval <= hi)
        sol = solve_ivp(rhs, (lo, hi), x, method="DOP853", rtol=1e-12, atol=1e-12, t_eval=t_eval[inside], dense_output=True)
        out[inside] = sol.y.T
        x = sol.sol(hi)
    return out


@pytest.mark.parametrize("dt", [0.01, 0.1, 0.3, 0.7, 1.3])  # 0.3, 0.7, 1.3 put t = 2 s inside a step
def test_leader_trajectory_is_exact_at_any_dt(dt):
    env = gym.make("PlatoonGym/Thesis-v1", dt=dt, duration=12.0).unwrapped
    _, info = env.reset(seed=0)
    rows = [[0.0, info["speed"][0], info["acceleration"][0]]]
    u1 = [0.0]
    done = False
    while not done:
        _, _, terminated, truncated, info = env.step(np.zeros(3))
        rows.append([info["position"][0], info["speed"][0], info["acceleration"][0]])
        u1.append(float(env.task.batch.leader_command[0]))
        done = terminated or truncated
    t = np.arange(len(rows)) * dt
    got = np.column_stack([np.array(rows), u1])
    want = leader_reference(1.0, 0.5, 20.0, lambda t: -1.0 if t < 2.0 else 0.0, [2.0], t)
    # The ODE reference is good to ~1e-10 (rtol 1e-12 over a few hundred metres).
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-8)


def test_leader_speed_matches_reference_for_heterogeneous_gains():
    stop_and_go = dict(depth=0.5, period=3.3, cycles=1, start=0.4)
    env = gym.make("PlatoonGym/Thesis-v1", tau=[0.4, 1, 1, 1], h=[0.8, 0.5, 0.5, 0.5], dt=0.25, duration=10.0,
                   scenario="stop_and_go", scenario_params=stop_and_go).unwrapped  # fmt: skip
    env.reset(seed=0)
    speeds = [20.0]
    for _ in range(40):
        speeds.append(env.step(np.zeros(3))[4]["speed"][0])
    t = np.arange(41) * 0.25
    w = make_scenario("stop_and_go", stop_and_go, np.random.default_rng(0))
    want = leader_reference(0.4, 0.8, 20.0, lambda s: float(w(s)), list(w.switching_times), t)
    np.testing.assert_allclose(speeds, want[:, 1], rtol=0, atol=1e-8)


@pytest.mark.parametrize("tau,h", [(1.0, 0.5), (0.4, 0.8), (2.5, 1.2)])
def test_leader_poles_at_minus_one(tau, h):
    a, _ = leader_closed_loop_matrices(leader_gains_from_poles(tau, h), tau, h)
    eig = np.linalg.eigvals(a)
    # A triple (defective) eigenvalue is perturbed by ~eps^(1/3) * ||A|| ~ 1e-5.
    np.testing.assert_allclose(eig, -1.0, atol=1e-4)


def test_leader_poles_anywhere():
    poles = (-0.5, -1.5 + 0.5j, -1.5 - 0.5j)
    a, _ = leader_closed_loop_matrices(leader_gains_from_poles(0.7, 0.6, poles), 0.7, 0.6)
    np.testing.assert_allclose(np.sort_complex(np.linalg.eigvals(a)), np.sort_complex(np.array(poles)), atol=1e-9)


def test_follower_saturation_clips_the_applied_input():
    env = gym.make("PlatoonGym/Thesis-v1", u_max=[5, 1.0, 2.0, 3.0], u_min=[-5, -1.5, -2.5, -0.5]).unwrapped
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.array([2.0, -3.0, 0.5]))  # demands beyond the limits
    np.testing.assert_allclose(info["u_commanded"][1:], [2.0, -7.5, 1.5])
    np.testing.assert_allclose(info["u_applied"][1:], [1.0, -2.5, 1.5])
    assert (dynamics.saturate(9.0, -1.0, 1.0), dynamics.saturate(-9.0, -2.0, 2.0), dynamics.saturate(0.5, -1, 1)) == (1.0, -2.0, 0.5)


@pytest.mark.parametrize("mode", ["total", "controller"])
def test_saturated_leader_stays_within_its_limits(mode):
    env = gym.make("PlatoonGym/Thesis-v1", u_max=0.5, leader_saturation=mode).unwrapped
    env.reset(seed=0)
    drives = []  # the saturated part of the leader's input
    for _ in range(300):
        _, _, terminated, truncated, info = env.step(np.zeros(3))
        drives.append(info["u_applied"][0] - (info["disturbance"] if mode == "controller" else 0.0))
        if terminated or truncated:
            break
    assert min(drives) >= -0.5 - 1e-12 and max(drives) <= 0.5 + 1e-12
    # The thesis brake drives the demand into a limit (u_1 + w down to -1, or u_1 up to 0.63).
    assert max(-min(drives), max(drives)) == pytest.approx(0.5)
    assert not info["leader_diverged"]


def test_wound_up_leader_is_flagged_not_overflowed():
    # tau_1 = 0.1 makes the default gains non-minimum-phase (docs/model.md section 3):
    # the leader wants u_1 ~ 20 m/s^2; a 2 m/s^2 limit lets its controller wind up.
    with pytest.warns(UserWarning, match="right-half-plane zero"):
        env = gym.make("PlatoonGym/Thesis-v1", tau=[0.1, 1, 1, 1], u_max=2.0)
        env.reset(seed=0)
    with np.errstate(all="raise"):  # no overflow anywhere on the way
        for _ in range(300):
            obs, reward, terminated, truncated, info = env.step(np.zeros(3))
            if terminated or truncated:
                break
    assert terminated and info["leader_diverged"] and not info["collision"]
    assert np.all(np.isfinite(obs)) and np.isfinite(reward)
