"""Empirical string gains (platoon_gym.frequency_response) against the analytic
|Gamma(j omega)| of the linear baselines (baselines.design, docs/model.md sections 4-5).

Tolerance. The analytic gains are those of the continuous-time controllers;
the baselines are sampled-data controllers that read their inputs once per
control period and hold the command, which is close to a delay of dt/2 in every
loop: a phase error of about omega dt / 2, so a gain error of first order in
omega dt. We therefore require

    |measured / analytic - 1| <= 0.4 omega dt      (dt = 0.01 s, omega <= 5 rad/s)

Measured at these settings: at most 0.33 omega dt (CACC and static feedback
at 2 rad/s), i.e. 0.65 % at 2 rad/s and 1.3 % at 5 rad/s, and the deviation
halves when dt halves (checked below), so it is the sampling of the controller
and not a bias of the estimator, whose own error (transients, fit) is below
1e-4 here (the ``settling`` diagnostic reads ~1e-5). 0.4 omega dt leaves a
20 % margin over the measured worst case and is still ten times tighter than
the gain differences between the controllers compared in the report.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import gymnasium as gym
import numpy as np
import pytest

import platoon_gym  # noqa: F401  (registers the ids)
from platoon_gym.baselines import make_baseline
from platoon_gym.baselines.design import (
    cacc_string_gain,
    static_acceleration_string_gain,
    static_input_amplifies,
    static_input_string_gain,
)
from platoon_gym.frequency_response import FrequencyResponse, empirical_string_gain, fit_sinusoid

DT = 0.01
OMEGAS = np.array([0.5, 2.0, 5.0])  # rad/s
UNSATURATED = {"u_max": 50.0}


def _tolerance(omega: np.ndarray, dt: float = DT) -> np.ndarray:
    return 0.4 * omega * dt


def test_cacc_matches_analytic_gain_for_a_and_u():
    response = empirical_string_gain(
        {"n_trucks": 5, "tau": 1.0, "h": 0.5, **UNSATURATED}, make_baseline("cacc", dt=DT), OMEGAS,
        dt=DT, settle_time=20.0, n_periods=2,
    )
    assert response.pairs == ((1, 2), (2, 3), (3, 4), (4, 5))
    assert np.all(response.saturation == 0) and not response.collided.any()
    assert np.all(response.settling < 1e-3)
    analytic = cacc_string_gain(OMEGAS, 0.5)[:, None]
    for quantity in ("a", "u"):
        ratios = response.ratio(quantity)  # pairs i >= 3
        assert ratios.shape == (3, 3)
        error = np.abs(ratios / analytic - 1)
        assert np.all(error <= _tolerance(OMEGAS)[:, None]), (quantity, error)
    # the gain is really measured: at 5 rad/s the string attenuates to ~0.37
    assert np.all(response.ratio("a")[2] < 0.4)


def test_cacc_deviation_is_first_order_in_dt():
    omega = np.array([2.0])
    errors = []
    for dt in (0.02, 0.01):
        response = empirical_string_gain({"n_trucks": 4, "tau": 1.0, "h": 0.5, **UNSATURATED},
                                         make_baseline("cacc", dt=dt), omega, dt=dt, settle_time=20.0, n_periods=2)
        errors.append(float(response.ratio("a")[0, -1] / cacc_string_gain(omega, 0.5)[0] - 1))
    assert errors[1] > 0
    assert 1.7 < errors[0] / errors[1] < 2.3


def test_static_feedback_matches_analytic_gains_on_heterogeneous_pairs():
    tau = [1.0, 0.6, 1.2, 0.5]  # pair (2, 3): 0.6 -> 1.2 amplifies the input; pair (3, 4) attenuates it
    assert static_input_amplifies(1.2, 0.6, 0.5) and not static_input_amplifies(0.5, 1.2, 0.5)
    response = empirical_string_gain({"n_trucks": 4, "tau": tau, "h": 0.5, **UNSATURATED},
                                     make_baseline("static_feedback", dt=DT), OMEGAS, dt=DT, settle_time=20.0,
                                     n_periods=2)
    assert np.all(response.saturation == 0) and np.all(response.settling < 1e-3)
    np.testing.assert_allclose(response.tau, tau)
    tol = _tolerance(OMEGAS)
    a_analytic = static_acceleration_string_gain(OMEGAS, 0.5)
    for j, i in enumerate((2, 3)):  # 0-based follower index of pairs (2, 3), (3, 4)
        a_error = np.abs(response.ratio("a")[:, j] / a_analytic - 1)
        u_analytic = static_input_string_gain(OMEGAS, tau[i], tau[i - 1], 0.5)
        u_error = np.abs(response.ratio("u")[:, j] / u_analytic - 1)
        assert np.all(a_error <= tol), (i, a_error)
        assert np.all(u_error <= tol), (i, u_error)
    assert response.ratio("u")[0, 0] > 1.05  # measured amplification of the sluggish follower's demand


def test_fit_sinusoid_recovers_amplitude_phase_and_ignores_offset():
    t = np.linspace(10.0, 10.0 + 2 * 2 * math.pi / 1.3, 400)
    x = np.column_stack([0.7 * np.sin(1.3 * t + 0.4) + 2.0, 1e-3 * np.cos(1.3 * t)])
    amplitude, phase = fit_sinusoid(t, x, 1.3)
    np.testing.assert_allclose(amplitude, [0.7, 1e-3], rtol=1e-10)
    np.testing.assert_allclose(phase, [0.4, math.pi / 2], atol=1e-9)


def test_unsettled_runs_are_flagged_and_extended():
    # ACC: slow string-unstable loops; at 2 rad/s each truck attenuates ~5x, so the switch-on transient
    # dominates the tail of the string for a long time
    kwargs = {"n_trucks": 5, "tau": 1.0, "h": 0.5, **UNSATURATED}
    policy = make_baseline("acc", dt=0.1)
    short = empirical_string_gain(kwargs, policy, [2.0], settle_time=5.0, max_settle_time=None)
    assert short.settle_time[0] == 5.0 and short.settling[0] > 1e-2
    extended = empirical_string_gain(kwargs, policy, [2.0], settle_time=5.0, max_settle_time=400.0)
    assert extended.settle_time[0] > 5.0 and extended.settling[0] <= extended.settle_tolerance


def test_env_factory_and_mapping_agree():
    policy = make_baseline("static_feedback", dt=0.1)
    by_kwargs = empirical_string_gain({"n_trucks": 4}, policy, [1.0], settle_time=15.0, n_periods=2)
    by_factory = empirical_string_gain(functools.partial(gym.make, "PlatoonGym/Thesis-v1"), policy, [1.0],
                                       settle_time=15.0, n_periods=2)
    np.testing.assert_allclose(by_kwargs.a_ratio, by_factory.a_ratio, rtol=1e-12)
    assert by_kwargs.to_dict()["pairs"] == [[1, 2], [2, 3], [3, 4]]


def test_a_response_comes_back_from_its_strict_json_form():
    """to_dict, written as the report writes it (NaN as null), read back by from_dict: every field
    equal, NaN where it was NaN (n_periods=1 leaves ``settling`` NaN)."""
    import json

    from platoon_gym.train.report import json_safe

    policy = make_baseline("static_feedback", dt=0.1)
    response = empirical_string_gain({"n_trucks": 4}, policy, [0.5, 1.0], settle_time=10.0, n_periods=1)
    back = FrequencyResponse.from_dict(json.loads(json.dumps(json_safe(response.to_dict()))))
    assert np.isnan(response.settling).all()
    for field in dataclasses.fields(FrequencyResponse):
        mine, theirs = getattr(response, field.name), getattr(back, field.name)
        if isinstance(mine, np.ndarray):
            assert theirs.dtype == mine.dtype, field.name
            np.testing.assert_array_equal(theirs, mine, err_msg=field.name)  # NaN equals NaN here
        else:
            assert theirs == mine, field.name


@pytest.mark.parametrize(
    "kwargs, match",
    [({"omegas": [-1.0]}, "omegas"), ({"omegas": [1.0], "amplitude": 0.0}, "amplitude"),
     ({"omegas": [1.0], "n_periods": 0}, "n_periods"), ({"omegas": [1.0], "env": {"scenario": "brake"}}, "scenario")],
)
def test_bad_arguments_raise(kwargs, match):
    env = kwargs.pop("env", {"n_trucks": 3})
    with pytest.raises(ValueError, match=match):
        empirical_string_gain(env, make_baseline("acc"), **kwargs)


def _assert_same_response(batched, sequential) -> None:
    for field in dataclasses.fields(sequential):
        a, b = getattr(batched, field.name), getattr(sequential, field.name)
        if isinstance(b, np.ndarray):
            assert a.dtype == b.dtype and np.array_equal(a, b, equal_nan=b.dtype.kind == "f"), field.name
        else:
            assert a == b, field.name


@pytest.mark.parametrize(
    "kwargs, policy, omegas, options",
    [
        # linear (nothing saturates): ACC's slow loops leave every run unsettled after 10 s, so they run again as
        # later batches of fewer rows: 0.3 rad/s settles at 40 s, the others at 80 s, where 4 rad/s stops unsettled
        ({"n_trucks": 5, "tau": 1.0, "h": 0.5, **UNSATURATED}, "acc", [0.3, 1.0, 2.0, 4.0],
         dict(settle_time=10.0, max_settle_time=80.0)),
        # saturating: +-0.4 m/s^2 followers behind a 1 m/s^2 sinusoid, heterogeneous tau, another dt
        ({"n_trucks": 4, "tau": [0.5, 0.9, 0.6, 1.2], "h": 0.5, "u_max": 0.4, "u_min": -0.4}, "static_feedback",
         [0.2, 0.7, 1.5, 3.0], dict(amplitude=1.0, settle_time=10.0, n_periods=3, dt=0.05)),
    ],
)
def test_batched_frequencies_equal_one_env_per_frequency(kwargs, policy, omegas, options):
    """A mapping env runs the frequencies as rows of batches; a callable env building the same PlatoonEnv runs one
    env per frequency and settle time (the sequential path): every field of the result is the same, bit for bit."""
    from platoon_gym.env import PlatoonEnv

    dt = options.get("dt", 0.1)
    baseline = make_baseline(policy, dt=dt)
    batched = empirical_string_gain(kwargs, baseline, omegas, label=policy, **options)
    sequential = empirical_string_gain(functools.partial(PlatoonEnv, **kwargs), baseline, omegas, label=policy,
                                       **options)
    _assert_same_response(batched, sequential)
    if policy == "acc":  # the re-runs differed per frequency, and one point is left unsettled
        np.testing.assert_array_equal(batched.settle_time, [40.0, 80.0, 80.0, 80.0])
        assert batched.settling[-1] > batched.settle_tolerance
    else:
        assert batched.saturation.max() > 0.1 and batched.dt == 0.05


def test_several_platoons_in_the_same_batches_equal_each_alone():
    """empirical_string_gains: three platoons (two of 5 trucks, which share batches, and one of 4, which gets its
    own) give what each gives alone, sequentially; re-runs differ per platoon and frequency."""
    from platoon_gym.env import PlatoonEnv
    from platoon_gym.frequency_response import empirical_string_gains

    envs = [{"n_trucks": 5, "tau": 1.0, "h": 0.5, **UNSATURATED},
            {"n_trucks": 5, "tau": [0.4, 0.6, 1.2, 0.5, 0.9], "h": 0.5, "u_max": 0.6, "u_min": -0.6},
            {"n_trucks": 4, "tau": 0.8, "h": 0.3, **UNSATURATED}]
    policy = make_baseline("acc", dt=0.1)
    options = dict(amplitude=0.8, settle_time=10.0, max_settle_time=40.0, label="acc")
    together = empirical_string_gains(envs, policy, [0.3, 1.0, 2.0], **options)
    assert len(together) == 3
    for env, response in zip(envs, together):
        _assert_same_response(response, empirical_string_gain(functools.partial(PlatoonEnv, **env), policy,
                                                              [0.3, 1.0, 2.0], **options))
    assert len({tuple(r.settle_time) for r in together}) > 1 and together[1].saturation.max() > 0
    with pytest.raises(ValueError, match="envs must be mappings"):
        empirical_string_gains([envs[0], functools.partial(PlatoonEnv, n_trucks=4)], policy, [1.0])
    with pytest.raises(ValueError, match="must not set duration"):
        empirical_string_gains([{**envs[0], "duration": 3.0}], policy, [1.0])
