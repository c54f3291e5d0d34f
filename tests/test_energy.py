"""Tests of platoon_gym.energy against closed forms, the facts its drag law is
fitted to, and scipy's adaptive quadrature on smooth profiles."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy import integrate, optimize

from platoon_gym import energy as en
from platoon_gym import metrics as mt
from platoon_gym.trajectory import Trajectory

MODEL = en.EnergyModel()
M, G, CR = MODEL.mass, en.GRAVITY, MODEL.rolling_resistance
AIR = 0.5 * MODEL.air_density * MODEL.frontal_area * MODEL.drag_coefficient  # [N s^2/m^2]
NO_RESISTANCE = en.EnergyModel(drag_coefficient=0.0, rolling_resistance=0.0)


def q_closed(ahead: float, behind: float = math.inf) -> float:
    """docs/energy.md: q = (1 - c_a g_s / (g_s + d_ahead)) (1 - c_b g_s / (g_s + d_behind))."""
    gs, ca, cb = MODEL.drag_gap_scale, MODEL.drag_reduction_ahead, MODEL.drag_reduction_behind
    return (1 - ca * gs / (gs + ahead)) * (1 - cb * gs / (gs + behind))


def make_trajectory(speed: np.ndarray, acceleration: np.ndarray, gap: np.ndarray, dt: float) -> Trajectory:
    """A Trajectory holding the given (..., K + 1, m) speed, acceleration and gap
    (the leader's gap forced to +inf); the fields energy does not read are zero."""
    speed, acceleration, gap = (np.array(np.broadcast_to(x, np.shape(speed)), dtype=float)
                                for x in (speed, acceleration, gap))
    gap[..., 0] = np.inf
    batch, (k1, m) = speed.shape[:-2], speed.shape[-2:]
    zeros_in, zeros_step = np.zeros(batch + (k1 - 1, m)), np.zeros(batch + (k1 - 1,))
    return Trajectory(time=np.arange(k1) * dt, position=np.zeros_like(speed), gap=gap,
                      spacing_error=np.zeros_like(speed), speed=speed, acceleration=acceleration,
                      u_commanded=zeros_in, u_applied=zeros_in, disturbance=zeros_step, reward=zeros_step,
                      terminated=np.zeros(batch, dtype=bool), parameters={}, dt=dt)


def cruise(v: float, gaps: list[float], duration: float = 20.0, dt: float = 0.1) -> Trajectory:
    """Constant speed v, trucks at the given gaps (leader first, its entry ignored)."""
    k1 = int(round(duration / dt)) + 1
    return make_trajectory(np.full((k1, len(gaps)), v), np.zeros((k1, len(gaps))), np.asarray(gaps), dt)


# --- closed forms ---------------------------------------------------------------

def test_constant_speed_alone_is_rolling_plus_drag_times_speed():
    for v in (5.0, 20.0, 27.8):
        expected = (M * G * CR + AIR * v**2) * v
        assert en.tractive_power(v, 0.0) == pytest.approx(expected, rel=1e-15)
        assert en.tractive_power(v, 0.0, np.inf, np.inf) == pytest.approx(expected, rel=1e-15)


def test_energy_at_constant_speed_is_power_times_duration():
    v, duration, gaps = 20.0, 30.0, [np.inf, 12.5, 8.0, 20.0]
    traj = cruise(v, gaps, duration)
    behind = gaps[1:] + [np.inf]
    expected = [(M * G * CR + AIR * q_closed(a, b) * v**2) * v * duration for a, b in zip(gaps, behind)]
    # K = 300 equal terms: round-off stays below 1e-13 relative
    np.testing.assert_allclose(en.tractive_energy(traj), expected, rtol=1e-13)
    # fuel: F * 100 km / (efficiency * heating value * density), the distance v T cancels
    force = np.array(expected) / (v * duration)
    litres = force * 1e5 / (MODEL.efficiency * MODEL.fuel_heating_value * MODEL.fuel_density)
    np.testing.assert_allclose(en.fuel_litres_per_100km(traj), litres, rtol=1e-13)
    alone = (M * G * CR + AIR * v**2) * v * duration
    np.testing.assert_allclose(en.energy_saving(traj), 1 - np.array(expected) / alone, rtol=1e-12)


def test_constant_acceleration_without_resistance_gives_the_kinetic_energy_change():
    # P = m a (v0 + a t) is linear in t and the trapezoid rule is exact for it: only
    # round-off remains, ~K eps relative over K = 1000 terms
    v0, v1, duration, dt = 10.0, 25.0, 100.0, 0.1
    t = np.arange(int(round(duration / dt)) + 1) * dt
    a = (v1 - v0) / duration
    v = (v0 + a * t)[:, None]
    traj = make_trajectory(v, np.full_like(v, a), np.inf, dt)
    assert en.tractive_energy(traj, NO_RESISTANCE)[0] == pytest.approx(0.5 * M * (v1**2 - v0**2), rel=1e-12)
    # braking back down: nothing is recovered by default, all or a fraction with regeneration
    down = make_trajectory(v[::-1], np.full_like(v, -a), np.inf, dt)
    assert en.tractive_energy(down, NO_RESISTANCE)[0] == 0.0
    for fraction in (1.0, 0.3):
        model = en.EnergyModel(drag_coefficient=0.0, rolling_resistance=0.0, regeneration=fraction)
        assert en.tractive_energy(down, model)[0] == pytest.approx(-fraction * 0.5 * M * (v1**2 - v0**2),
                                                                    rel=1e-12)


def test_braking_contributes_nothing_without_regeneration():
    power = np.array([-3e5, -1.0, 0.0, 2.0, 4e5])
    np.testing.assert_array_equal(en.drive_power(power), [0.0, 0.0, 0.0, 2.0, 4e5])
    np.testing.assert_allclose(en.drive_power(power, 0.25), [-7.5e4, -0.25, 0.0, 2.0, 4e5])
    # a hard brake from cruise: below -F/m the wheel power is negative and costs nothing
    v = 20.0
    braking = -2.0 * (M * G * CR + AIR * v**2) / M
    assert en.tractive_power(v, braking) < 0 and en.drive_power(en.tractive_power(v, braking)) == 0.0


def test_heterogeneous_masses_and_speeds_broadcast_per_truck():
    masses = (30000.0, 40000.0, 20000.0)
    model = en.EnergyModel(mass=masses, efficiency=(0.4, 0.35, 0.45))
    v = np.array([20.0, 22.0, 18.0])
    expected = [(m * G * CR + AIR * vi**2) * vi for m, vi in zip(masses, v)]
    np.testing.assert_allclose(en.tractive_power(v, 0.0, model=model), expected, rtol=1e-15)
    traj = cruise(20.0, [np.inf, np.inf, np.inf])
    fuel = en.fuel_litres_per_100km(traj, model)
    force = np.array([m * G * CR + AIR * 400.0 for m in masses])
    np.testing.assert_allclose(fuel, force * 1e5 / (np.array([0.4, 0.35, 0.45]) * 43e6 * 0.832), rtol=1e-13)


# --- the drag law ----------------------------------------------------------------

def test_drag_law_reproduces_the_facts_within_the_fits_residual():
    # the facts (FACTS; docs/energy.md) as fuel savings at 100 km/h cruise; the
    # fit's stated residual is within 0.5 points of fuel saving
    v, residual = en.FIT_SPEED, 0.005
    for gap in (40 * 0.3048, 45 * 0.3048, 50 * 0.3048):  # 40-50 ft
        follower, leader = en.energy_saving(cruise(v, [np.inf, gap]))[::-1]
        assert abs(follower - 0.10) <= residual  # NREL; NACFE: ~10 %
        assert 0.04 - residual <= leader <= 0.05 + residual  # NREL; NACFE: 4-5 %
    pair = en.energy_saving(cruise(v, [np.inf, 0.5 * v]))  # Hussein and Rakha: 7 % at 0.5 s x 100 km/h
    assert abs(pair.mean() - 0.07) <= residual
    c_ahead, c_behind, residuals = en.fit_drag_law()
    assert np.max(np.abs(residuals)) <= residual and residuals.shape == (len(en.FACTS),)
    # the defaults are the fit, rounded to 4 digits
    assert MODEL.drag_reduction_ahead == pytest.approx(c_ahead, abs=5e-5)
    assert MODEL.drag_reduction_behind == pytest.approx(c_behind, abs=5e-5)


def test_drag_ratio_is_monotone_bounded_and_tends_to_one():
    gaps = np.concatenate([[0.0], np.logspace(-2, 6, 400)])
    for q in (en.drag_ratio(gaps), en.drag_ratio(np.inf, gaps), en.drag_ratio(gaps, gaps)):
        assert np.all(np.diff(q) > 0) and np.all((q > 0) & (q <= 1))
    # 1 - q <= c_a g_s / d + c_b g_s / d: the reduction falls off as 1 / d
    far = 1e6
    bound = (MODEL.drag_reduction_ahead + MODEL.drag_reduction_behind) * MODEL.drag_gap_scale / far
    assert 0 < 1 - en.drag_ratio(far, far) <= bound
    assert en.drag_ratio(np.inf) == 1.0 and en.drag_ratio(np.inf, np.inf) == 1.0
    # the closed form, at zero gap and at the gap scale (where the reduction halves)
    assert en.drag_ratio(0.0) == pytest.approx(1 - MODEL.drag_reduction_ahead, rel=1e-15)
    assert en.drag_ratio(MODEL.drag_gap_scale) == pytest.approx(1 - MODEL.drag_reduction_ahead / 2, rel=1e-15)
    assert en.drag_ratio(13.9, 8.0) == pytest.approx(q_closed(13.9, 8.0), rel=1e-15)


def test_collision_and_unknown_gaps_never_give_nan():
    q = en.drag_ratio(np.array([-5.0, -np.inf, np.nan, np.inf, 0.0]))
    assert np.all(np.isfinite(q))
    assert q[0] == q[1] == q[4] == en.drag_ratio(0.0)  # overlap counts as contact
    assert q[2] == q[3] == 1.0  # an unknown gap claims no saving
    gap = np.full((11, 2), 10.0)
    gap[5, 1] = -1.0  # a collision sample
    traj = make_trajectory(np.full((11, 2), 20.0), np.zeros((11, 2)), gap, 0.1)
    assert np.all(np.isfinite(en.tractive_energy(traj))) and np.all(np.isfinite(en.energy_saving(traj)))


# --- quadrature against scipy ---------------------------------------------------

def _sine_profile(amplitude: float, omega: float, gap: float):
    """v = 20 + A sin(w t) behind a truck at a constant gap: v, a and the power
    P = (m a + m g c_r + AIR q v^2) v with its first two derivatives, in closed form."""
    k, rolling = AIR * q_closed(gap), M * G * CR

    def derivatives(t):
        s, c = np.sin(omega * t), np.cos(omega * t)
        v, v1 = 20.0 + amplitude * s, amplitude * omega * c
        v2, v3 = -amplitude * omega**2 * s, -amplitude * omega**3 * c
        p = (M * v1 + rolling + k * v**2) * v
        p1 = M * (v2 * v + v1**2) + rolling * v1 + 3 * k * v**2 * v1
        p2 = M * (v3 * v + 3 * v2 * v1) + rolling * v2 + 3 * k * (2 * v * v1**2 + v**2 * v2)
        return v, v1, p, p1, p2

    return derivatives


@pytest.mark.parametrize("amplitude, omega", [(1.0, 0.08), (2.0, 0.5)])
def test_trapezoid_energy_matches_scipy_quad_on_a_smooth_profile(amplitude, omega):
    """(1.0, 0.08): P > 0 throughout; (2.0, 0.5): braking phases, where P_drive = max(P, 0) has kinks.

    Tolerance: the trapezoid error of a C^2 integrand over [0, T] is at most
    T dt^2 max|P''| / 12. A step holding a zero t* of P adds, for the linear part
    of P about t*, at most |P'| dt^2 / 8 (the positive part of s (t - t*) on a step
    split theta : 1 - theta is integrated exactly as s theta^2 dt^2 / 2 and by the
    trapezoid as s theta dt^2 / 2, an error s dt^2 theta (1 - theta) / 2 <= s dt^2 / 8),
    and for the remainder (at most max|P''| dt^2 / 2 over the step) at most
    dt^3 max|P''|; plus quad's own error estimate."""
    duration, dt, gap = 47.3, 0.1, 13.0  # T not a whole number of periods: P'(T) != P'(0)
    profile = _sine_profile(amplitude, omega, gap)
    t = np.arange(int(round(duration / dt)) + 1) * dt
    v, a, *_ = profile(t)
    traj = make_trajectory(np.stack([v, v], -1), np.stack([a, a], -1), gap, dt)
    trapezoid = en.tractive_energy(traj)[1]

    dense = np.linspace(0.0, t[-1], 200001)
    _, _, p_dense, p1_dense, p2_dense = profile(dense)
    sign_change = np.nonzero(np.diff(np.sign(p_dense)))[0]
    zeros = [optimize.brentq(lambda s: profile(s)[2], dense[i], dense[i + 1]) for i in sign_change]
    reference, quad_error = integrate.quad(lambda s: max(profile(s)[2], 0.0), 0.0, t[-1], points=zeros or None,
                                           limit=500, epsabs=1e-6, epsrel=1e-13)
    p1_max, p2_max = np.max(np.abs(p1_dense)), np.max(np.abs(p2_dense))
    bound = t[-1] * dt**2 * p2_max / 12 + len(zeros) * (dt**2 * p1_max / 8 + dt**3 * p2_max) + quad_error
    assert abs(trapezoid - reference) <= bound
    if not zeros:
        # Euler-Maclaurin: the error is dt^2 / 12 (P'(T) - P'(0)) to O(dt^4): it is the trapezoid rule
        p1_ends = profile(np.array([0.0, t[-1]]))[3]
        leading = dt**2 / 12 * (p1_ends[1] - p1_ends[0])
        assert trapezoid - reference == pytest.approx(leading, rel=1e-2)


# --- batches, bad input, the summary -------------------------------------------------

def test_batched_results_equal_item_by_item():
    rng = np.random.default_rng(0)
    shape = (2, 3, 51, 4)
    v = 20.0 + rng.normal(0, 1, shape)
    a = rng.normal(0, 0.5, shape)
    gap = 12.0 + rng.normal(0, 3, shape)
    batch = make_trajectory(v, a, gap, 0.1)
    for fn in (en.tractive_energy, en.fuel_litres_per_100km, en.energy_saving):
        out = fn(batch)
        assert out.shape == (2, 3, 4)
        for i in range(2):
            for j in range(3):
                np.testing.assert_allclose(out[i, j], fn(make_trajectory(v[i, j], a[i, j], gap[i, j], 0.1)),
                                           rtol=1e-14)
    assert en.tractive_power(v, a, gap).shape == shape


def test_a_truck_that_did_not_move_has_undefined_fuel_and_saving():
    traj = make_trajectory(np.zeros((11, 2)), np.zeros((11, 2)), 5.0, 0.1)
    assert np.all(en.tractive_energy(traj) == 0.0)
    assert np.all(np.isnan(en.fuel_litres_per_100km(traj))) and np.all(np.isnan(en.energy_saving(traj)))


def test_bad_input_raises_value_error_naming_the_field():
    for field, value in (("mass", -1.0), ("mass", math.nan), ("frontal_area", 0.0), ("drag_coefficient", 3.0),
                         ("rolling_resistance", -0.01), ("air_density", 0.0), ("efficiency", 0.0),
                         ("efficiency", 1.5), ("regeneration", 2.0), ("fuel_heating_value", 0.0),
                         ("fuel_density", -1.0), ("drag_reduction_ahead", 1.0), ("drag_reduction_behind", -0.1),
                         ("drag_gap_scale", 0.0), ("mass", True), ("mass", "heavy")):
        with pytest.raises(ValueError, match=rf"EnergyModel\.{field} must be a finite number in"):
            en.EnergyModel(**{field: value})
    with pytest.raises(ValueError, match=r"EnergyModel\.mass\[1\] must be a finite number in \[1000, 100000\]"):
        en.EnergyModel(mass=(40000.0, 0.0))
    with pytest.raises(ValueError, match=r"EnergyModel\.air_density must be a number"):
        en.EnergyModel(air_density=(1.2, 1.2))
    with pytest.raises(ValueError, match=r"EnergyModel\.mass must be a number or one number per truck"):
        en.EnergyModel(mass=())
    with pytest.raises(ValueError, match=r"EnergyModel\.mass holds 3 values, the arrays 2 trucks"):
        en.tractive_energy(cruise(20.0, [np.inf, 10.0]), en.EnergyModel(mass=(4e4, 4e4, 4e4)))
    with pytest.raises(ValueError, match="traj must be a Trajectory"):
        en.tractive_energy("not a trajectory")  # type: ignore[arg-type]
    good = cruise(20.0, [np.inf, 10.0])
    with pytest.raises(ValueError, match="traj.speed"):
        en.energy_saving(dataclasses.replace(good, speed=good.speed[:-1]))
    with pytest.raises(ValueError, match="fit_drag_law needs a model with one value per field"):
        en.fit_drag_law(model=en.EnergyModel(mass=(4e4, 3e4)))
    with pytest.raises(ValueError, match="gap_scale"):
        en.fit_drag_law(gap_scale=-1.0)


def test_episode_metrics_report_the_energy_of_the_episode():
    traj = cruise(20.0, [np.inf, 12.5, 12.5, 12.5], duration=10.0)
    out = mt.episode_metrics(traj)
    np.testing.assert_allclose(out["energy_kJ"], en.tractive_energy(traj) / 1e3, rtol=1e-15)
    np.testing.assert_allclose(out["fuel_l_per_100km"], en.fuel_litres_per_100km(traj), rtol=1e-15)
    assert out["fuel_l_per_100km_mean"] == pytest.approx(np.mean(en.fuel_litres_per_100km(traj)), rel=1e-15)
    saving = en.energy_saving(traj)
    assert out["energy_saving"] == pytest.approx(list(saving), rel=1e-15)
    assert out["energy_saving_followers_mean"] == pytest.approx(np.mean(saving[1:]), rel=1e-15)
    # the middle trucks gain from both neighbours, the last only from the truck ahead
    assert saving[1] == saving[2] > saving[3] > saving[0] > 0
    alone = mt.episode_metrics(cruise(20.0, [np.inf], duration=10.0))
    assert math.isnan(alone["energy_saving_followers_mean"]) and alone["energy_saving"] == [0.0]


def test_the_energy_reward_term_is_the_drive_energy_of_each_step():
    """info["rewards"]["energy"] = -mean over the followers of max(P_i, 0) dt / 1000 [kJ], P from
    tractive_power at the step's end state (gaps ahead and behind); its weight scales the reward."""
    import gymnasium as gym

    import platoon_gym  # noqa: F401
    from platoon_gym.baselines import make_baseline
    from platoon_gym.energy import tractive_power

    weighted = gym.make("PlatoonGym/Heterogeneous-v1", reward_weights={"energy": 0.5})
    plain = gym.make("PlatoonGym/Heterogeneous-v1")
    policy = make_baseline("static_feedback")
    obs, _ = weighted.reset(seed=1)
    plain.reset(seed=1)
    for _ in range(60):  # through the brake: accelerating, cruising and braking followers
        action = policy.predict(obs)[0]
        obs, reward, _, _, info = weighted.step(action)
        _, reference_reward, _, _, _ = plain.step(action)
        gaps = np.append(info["gap"], np.inf)
        power = tractive_power(info["speed"][1:], info["acceleration"][1:], gaps[1:-1], gaps[2:])
        expected = -np.mean(np.maximum(power, 0.0)) * 0.1 / 1000
        assert info["rewards"]["energy"] == pytest.approx(expected, rel=1e-12, abs=1e-12)
        assert reward == pytest.approx(reference_reward + 0.5 * expected, rel=1e-12, abs=1e-9)
