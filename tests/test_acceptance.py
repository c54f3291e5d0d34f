"""docs/model.md's acceptance cases, run through the env with the baselines."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import platoon_gym  # noqa: F401
from platoon_gym.baselines import make_baseline
from platoon_gym import metrics
from platoon_gym.rollout import rollout

# docs/model.md section 6 (continuous time, 0..30 s), trucks 1..4
TABLE_PEAK_E2 = 0.49973
TABLE_PEAK_A = np.array([0.587, 0.488, 0.435, 0.391])
TABLE_PEAK_U = np.array([0.632, 0.648, 0.589, 0.527])
TABLE_MIN_SPEED = np.array([18.931, 19.055, 19.099, 19.137])


@pytest.fixture(scope="module")
def thesis_cacc_run():
    env = gym.make("PlatoonGym/Thesis-v1", dt=0.01)
    return rollout(env, make_baseline("cacc", dt=0.01), seed=0, label="cacc")


def closed_form_e2(t: np.ndarray) -> np.ndarray:
    """e_2(t) = -[F(t) - F(t - 2)], F(t) = 1 - e^{-t}(1 + t + t^2/2) for t >= 0 (docs/model.md section 6)."""

    def f(x):
        x = np.maximum(x, 0.0)
        return np.where(x > 0, 1.0 - np.exp(-x) * (1.0 + x + 0.5 * x**2), 0.0)

    return -(f(t) - f(t - 2.0))


def test_thesis_table_reproduced_with_cacc_at_dt_001(thesis_cacc_run):
    traj = thesis_cacc_run
    peak_e = np.max(np.abs(traj.spacing_error), axis=0)
    assert peak_e[1] == pytest.approx(TABLE_PEAK_E2, rel=0.01)
    assert np.all(peak_e[2:] < 1e-2)
    np.testing.assert_allclose(np.max(np.abs(traj.acceleration), axis=0), TABLE_PEAK_A, rtol=0.02)
    np.testing.assert_allclose(np.max(np.abs(traj.u_commanded), axis=0), TABLE_PEAK_U, rtol=0.02)
    # min speed: relative to the 1.07 m/s dip, within 2 %
    dip = 20.0 - np.min(traj.speed, axis=0)
    np.testing.assert_allclose(dip, 20.0 - TABLE_MIN_SPEED, rtol=0.02)
    assert traj.time[np.argmax(np.abs(traj.spacing_error[:, 1]))] == pytest.approx(3.164, abs=0.02)


def test_truck2_spacing_error_follows_the_closed_form(thesis_cacc_run):
    traj = thesis_cacc_run
    # A sampled controller is off by O(dt) in timing: at most one period times
    # max |e_2'| = 2 e^{-2} = 0.27 m/s, i.e. 2.7e-3 m at dt = 0.01.
    np.testing.assert_allclose(traj.spacing_error[:, 1], closed_form_e2(traj.time), atol=0.01 * 2 * np.exp(-2))


def test_thesis_case_is_string_stable(thesis_cacc_run):
    verdict = metrics.string_stability(thesis_cacc_run)
    assert verdict.stable and not verdict.vacuous
    assert verdict.worst_ratio < 1.0


def test_cacc_error_shrinks_with_dt():
    """Trucks 3-4 are exactly error-free in continuous time; sampled, O(dt)."""
    peaks = []
    for dt in (0.1, 0.05, 0.025):
        traj = rollout(gym.make("PlatoonGym/Thesis-v1", dt=dt), make_baseline("cacc", dt=dt), seed=0)
        peaks.append(np.max(np.abs(traj.spacing_error[:, 2:])))
    ratios = np.array(peaks[:-1]) / np.array(peaks[1:])
    assert np.all((ratios > 1.7) & (ratios < 2.3)), (peaks, ratios)  # first order: halving dt halves it


HETEROGENEOUS_TAU = [0.5, 1.2, 0.4, 0.9, 0.7, 1.1]


@pytest.mark.parametrize("order", ["ascending", "descending", "random"])
def test_unsaturated_static_controller_keeps_errors_order_dt(order):
    peaks = []
    for dt in (0.1, 0.05):
        env = gym.make("PlatoonGym/Thesis-v1", n_trucks=6, tau=HETEROGENEOUS_TAU, order=order, u_max=100.0, dt=dt)
        traj = rollout(env, make_baseline("static_feedback"), seed=1)
        assert metrics.saturation_fraction(traj)[1:].max() == 0.0
        peaks.append(np.max(metrics.spacing_error_peak(traj)[1:]))
    # Zero in continuous time whatever the order (docs/model.md section 5); sampled,
    # bounded by C dt (C ~ 0.2 m/s for this 3 m/s^2-scale brake) and first order in dt.
    assert peaks[0] < 0.2 * 0.1
    assert 1.6 < peaks[0] / peaks[1] < 2.4


# A nimble leader (tau 0.5) with the followers reordered behind it (docs/model.md
# section 5): descending puts the most sluggish truck right behind the leader.
FOLLOWERS_ONLY = dict(n_trucks=6, tau=HETEROGENEOUS_TAU, order_scope="followers", scenario="brake",
                      scenario_params=dict(depth=3.0, duration=3.0, start=1.0))  # fmt: skip


def run_static(order: str, u_max: float):
    env = gym.make("PlatoonGym/Thesis-v1", order=order, u_max=u_max, **FOLLOWERS_ONLY)
    return rollout(env, make_baseline("static"), seed=0)


def test_tight_saturation_breaks_the_static_controllers_cancellation():
    free, tight = run_static("descending", 100.0), run_static("descending", 2.0)
    free_e, tight_e = metrics.spacing_error_peak(free)[1:].max(), metrics.spacing_error_peak(tight)[1:].max()
    assert metrics.saturation_fraction(free)[1:].max() == 0.0
    assert metrics.saturation_fraction(tight)[1:].max() > 0.05
    assert tight_e > 10 * free_e and tight_e > 0.5
    assert metrics.minimum_gap(tight) < metrics.minimum_gap(free)


def test_descending_followers_demand_more_and_lose_more_under_saturation():
    """The thesis's conclusion, measured: ordered small-to-large tau behind the
    leader the demand stays smaller; in reverse order it grows and, bounded,
    the spacing error is no longer small."""
    free = {order: run_static(order, 100.0) for order in ("ascending", "descending")}
    peak_u = {order: np.max(np.abs(t.u_commanded[:, 1:])) for order, t in free.items()}
    assert peak_u["descending"] > 1.4 * peak_u["ascending"]
    tight = {order: run_static(order, 2.0) for order in ("ascending", "descending")}
    peak_e = {order: metrics.spacing_error_peak(t)[1:].max() for order, t in tight.items()}
    assert peak_e["descending"] > 10 * peak_e["ascending"]
