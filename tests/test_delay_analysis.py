"""String gains and minimum headways under a V2V delay (platoon_gym.delay_analysis).

References. (a) At D = 0 the closed forms are design.py's. (b) Independently of
their algebra, the follower's loop is solved numerically as a linear system at
each s = j omega, its control law read off the baselines' own code (the
coefficients of CaccPolicy.filter_input and StaticFeedbackPolicy.command on the
observation's columns), with e^{-sD} on the received signals and the timing rules
of the env written out here. (c), (d) The env's sweeps (empirical_string_gain).

Tolerance of the sweeps. The env model replaces each zero-order hold by a delay
of dt/2, its first-order equivalent; what it leaves out is of second order in
omega dt (measured: up to 0.1 (omega dt)^2, 1.5e-4 for the CACC at 4 rad/s and dt = 0.01,
1e-5 for the static feedback). The estimator's own error is ~1e-6 (``settling``,
checked below 1e-5). Hence

    |measured / model - 1| <= 1e-4 + 0.25 (omega dt)^2,

a 2.5x margin. For h_min it maps through d ln|Gamma| / dh = -h omega^2 / (1 + (h omega)^2)
at the critical frequency (h enters the CACC's Gamma only through 1/(h s + 1)), plus
half the bisection's step. The continuous model is off by first order, which these
tolerances reject (checked: the extra period of the local layout matters).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from platoon_gym.baselines import CaccPolicy, StaticFeedbackPolicy
from platoon_gym.baselines.design import (
    AccGains,
    CaccGains,
    StaticGains,
    acc_is_stable,
    acc_string_gain,
    cacc_string_gain,
    static_acceleration_string_gain,
    static_input_amplifies,
    static_input_string_gain,
)

from platoon_gym import delay_analysis as da
from platoon_gym.observation import (
    ACCELERATION,
    N_FEATURES,
    PREDECESSOR_ACCELERATION,
    PREDECESSOR_COMMAND,
    PREDECESSOR_TAU,
    RELATIVE_SPEED,
    SPACING_ERROR,
    TAU,
    H,
)

OMEGAS = np.logspace(-2, 1.5, 60)
SIGNALS = (SPACING_ERROR, RELATIVE_SPEED, ACCELERATION, PREDECESSOR_ACCELERATION, PREDECESSOR_COMMAND)


def _gain_tolerance(omega, dt):
    return 1e-4 + 0.25 * (np.asarray(omega) * dt) ** 2


# --- (a) D = 0 is design.py's ------------------------------------------------------------------


@pytest.mark.parametrize("h", [0.1, 0.5, 1.3])
def test_zero_delay_reproduces_design_closed_forms(h):
    cacc = da.cacc_string_gain_with_delay(OMEGAS, 1.0, h, 0.0)
    np.testing.assert_allclose(cacc.a, cacc_string_gain(OMEGAS, h), rtol=1e-12)
    np.testing.assert_array_equal(cacc.a, cacc.u)
    for tau, tau_p in ((1.0, 1.0), (1.2, 0.6), (0.5, 1.2)):
        static = da.static_string_gain_with_delay(OMEGAS, tau, tau_p, h, 0.0)
        np.testing.assert_allclose(static.a, static_acceleration_string_gain(OMEGAS, h), rtol=1e-12)
        np.testing.assert_allclose(static.u, static_input_string_gain(OMEGAS, tau, tau_p, h), rtol=1e-12)


# --- (b) an independent reference: the loop solved as a linear system ------------------------------


def _law(function, tau, h):
    """(constant part, coefficient per column of SIGNALS, coefficient on the controller state)."""
    def at(column=None, state=0.0):
        obs = np.zeros((1, N_FEATURES))
        obs[0, TAU], obs[0, H], obs[0, PREDECESSOR_TAU] = tau, h, tau
        if column is not None:
            obs[0, column] = 1.0
        return float(np.ravel(function(obs, np.array([state])))[0])
    zero = at()
    return zero, np.array([at(c) - zero for c in SIGNALS]), at(state=1.0) - zero


def _timing(D, dt):
    """(D_a, D_u, hold) of the env's rules (comm.py, cacc.py) written out: a message is used
    ceil(D/dt) periods on; the broadcast command averages the filter output over the
    previous period (half a period older); every held command acts half a period late."""
    if dt == 0:
        return D, D, 0.0
    d = math.ceil(D / dt - 1e-9) * dt
    return d, d + dt / 2, dt / 2


def _reference(controller, omega, tau, tau_p, h, D, dt, gains=None):
    """|A_i/A_{i-1}|, |U_i/U_{i-1}| from the follower's equations behind a follower
    predecessor with A_{i-1} = 1 (so V_{i-1} = 1/s, its driveline input (tau_p s + 1))."""
    d_a, d_u, hold = _timing(D, dt)
    if controller == "cacc":
        policy = CaccPolicy(gains, dt=0.1, layout="local")
        _, c, c_state = _law(policy.filter_input, tau, h)
    else:
        policy = StaticFeedbackPolicy(gains)
        _, c, c_state = _law(lambda obs, state: policy.command(obs, None)[0], tau, h)
    out = []
    for w in np.atleast_1d(omega):
        s = 1j * w
        p, v_p, u_p = 1.0, 1.0 / s, tau_p * s + 1.0
        c_e, c_rel, c_a, c_pa, c_pc = c
        # unknowns: E, V, A and (CACC) the filter state U; the law's received terms are known inputs
        law = np.array([c_e, -c_rel, c_a], complex)
        known = c_rel * v_p + c_pa * np.exp(-s * d_a) * p + c_pc * np.exp(-s * d_u) * u_p
        delay = np.exp(-s * hold)
        rows = [[s, 1.0, h], [0.0, s, -1.0]]  # e' = v_{i-1} - v - h a;  v' = a
        if controller == "cacc":  # tau a' + a = u;  h u' + u = q (held: delta late)
            m = np.array([r + [0.0] for r in rows] + [[0.0, 0.0, tau * s + 1.0, -1.0],
                                                      list(-delay * law) + [h * s + 1.0 - delay * c_state]])
            x = np.linalg.solve(m, np.array([v_p, 0.0, 0.0, delay * known]))
            u = x[3]
        else:  # tau a' + a = u(t - delta), u the law
            m = np.array(rows + [list(-delay * law + np.array([0.0, 0.0, tau * s + 1.0]))])
            x = np.linalg.solve(m, np.array([v_p, 0.0, delay * known]))
            u = law @ x + known
        out.append((abs(x[2] / p), abs(u) / abs(u_p)))  # inputs held alike: |e^{-s delta}| = 1 cancels
    return np.array(out).T


@pytest.mark.parametrize("D, h, tau, dt", [(0.1, 0.5, 1.0, 0.0), (0.35, 0.3, 0.5, 0.0), (0.2, 0.8, 1.0, 0.01),
                                           (0.13, 0.6, 2.0, 0.05)])
def test_cacc_closed_form_matches_the_loop_solved_numerically(D, h, tau, dt):
    closed = da.cacc_string_gain_with_delay(OMEGAS, tau, h, D, dt=dt)
    a, u = _reference("cacc", OMEGAS, tau, tau, h, D, dt)
    np.testing.assert_allclose(closed.a, a, rtol=1e-10)
    np.testing.assert_allclose(closed.u, u, rtol=1e-10)
    gains = CaccGains(2.0, 4.0, 1.5)
    np.testing.assert_allclose(da.cacc_string_gain_with_delay(OMEGAS, tau, h, D, gains, dt=dt).a,
                               _reference("cacc", OMEGAS, tau, tau, h, D, dt, gains)[0], rtol=1e-10)


@pytest.mark.parametrize("D, h, tau, tau_p, dt", [(0.1, 0.5, 1.0, 1.0, 0.0), (0.3, 0.3, 1.2, 0.6, 0.0),
                                                  (0.2, 0.8, 0.5, 1.1, 0.02), (0.07, 0.4, 1.0, 1.0, 0.05)])
def test_static_closed_form_matches_the_loop_solved_numerically(D, h, tau, tau_p, dt):
    closed = da.static_string_gain_with_delay(OMEGAS, tau, tau_p, h, D, dt=dt)
    a, u = _reference("static_feedback", OMEGAS, tau, tau_p, h, D, dt)
    np.testing.assert_allclose(closed.a, a, rtol=1e-10)
    np.testing.assert_allclose(closed.u, u, rtol=1e-10)
    gains = StaticGains(0.5, 1.5)
    np.testing.assert_allclose(da.static_string_gain_with_delay(OMEGAS, tau, tau_p, h, D, gains, dt=dt).a,
                               _reference("static_feedback", OMEGAS, tau, tau_p, h, D, dt, gains)[0], rtol=1e-10)


def test_delays_seen_follow_the_env_rules():
    assert da.delays_seen(0.2) == (0.2, 0.2, 0.0)
    np.testing.assert_allclose(da.delays_seen(0.2, 0.01), (0.2, 0.205, 0.005), rtol=1e-12)
    np.testing.assert_allclose(da.delays_seen(0.25, 0.1), (0.3, 0.35, 0.05), rtol=1e-12)  # rounded up to periods
    np.testing.assert_allclose(da.delays_seen(0.0, 0.1), (0.0, 0.05, 0.05), rtol=1e-12)


# --- (c) the env's sweeps ---------------------------------------------------------------------


@pytest.mark.parametrize("controller, D, h", [("cacc", 0.1, 0.5), ("cacc", 0.3, 0.7), ("static_feedback", 0.1, 0.3),
                                              ("static_feedback", 0.3, 0.5)])
def test_measured_gains_match_the_env_model(controller, D, h):
    dt, omegas = 0.01, np.array([0.7, 1.4, 4.0])
    response = da.measure_delayed_gains(controller, D, h, omegas, dt=dt)
    assert np.all(response.saturation == 0) and not response.collided.any()
    assert np.all(response.settling < 1e-5)  # the estimator's error is far below the 1e-4 floor
    tolerance = _gain_tolerance(omegas, dt)
    model = da.string_gain_with_delay(controller, omegas, h, D, dt=dt)
    for quantity in ("a", "u"):
        error = np.abs(response.worst(quantity) / model - 1)
        assert np.all(error <= tolerance), (quantity, error, tolerance)
    continuous = da.string_gain_with_delay(controller, omegas, h, D)
    assert np.abs(response.worst("a")[-1] / continuous[-1] - 1) > 3 * tolerance[-1]  # the hold matters at 4 rad/s
    if controller == "cacc" and D == 0.1:
        assert response.worst("a")[0] > 1.0  # at h = 0.5 s a 0.1 s delay makes the CACC string unstable


# --- (d) h_min(D) ----------------------------------------------------------------------------------


def test_minimum_headway_grows_with_delay_from_zero():
    delays = np.linspace(0.0, 0.5, 11)
    for controller in da.CONTROLLERS:
        for dt in (0.0, 0.01):
            h = [da.minimum_string_stable_headway(controller, D, dt=dt, h_tol=1e-5).h for D in delays]
            assert np.all(np.diff(h) > 0), (controller, dt, h)
        at_zero = da.minimum_string_stable_headway(controller, 0.0)
        assert at_zero.h == 0.0 and math.isnan(at_zero.omega)  # string stable for any h > 0 (design.py)
    # the local layout's extra period alone: M - 1 ~ -dt s^3 (s + 1)/(s + 1)^3 at tau = 1, so h_min ~ sqrt(dt)
    assert da.minimum_string_stable_headway("cacc", 0.0, dt=0.01).h == pytest.approx(0.1, rel=0.01)
    # small delays: h_min ~ kappa sqrt(D), kappa = 1 for the static feedback's default gains
    assert da.minimum_string_stable_headway("static_feedback", 1e-4).h == pytest.approx(1e-2, rel=1e-3)
    # gains from poles: the same h_min for every tau
    assert da.minimum_string_stable_headway("cacc", 0.3, 0.5).h == pytest.approx(
        da.minimum_string_stable_headway("cacc", 0.3, 2.0).h, abs=2e-6)


def test_bisection_agrees_with_the_exact_sup():
    """Where Gamma = M/(h s + 1), h_min^2 = sup (|M|^2 - 1)/omega^2 (module docstring): |M| is
    |Gamma| at any h times |1 + j omega h|."""
    w = np.logspace(-3, 2, 400001)
    for controller, D in (("cacc", 0.1), ("cacc", 0.4), ("static_feedback", 0.25)):
        m2 = (da.string_gain_with_delay(controller, w, 1.0, D) ** 2) * (1 + w**2)
        exact = math.sqrt(np.max((m2 - 1) / w**2))
        assert da.minimum_string_stable_headway(controller, D).h == pytest.approx(exact, abs=2e-6)


def test_static_input_bound_at_zero_delay_is_the_design_condition():
    # |U_i/U_{i-1}| <= 1 iff tau^2 <= tau_{i-1}^2 + h^2 (design.static_input_amplifies)
    h = da.minimum_string_stable_headway("static_feedback", 0.0, 1.2, tau_predecessor=0.6).h
    assert h == pytest.approx(math.sqrt(1.2**2 - 0.6**2), abs=2e-6)
    assert static_input_amplifies(1.2, 0.6, h - 1e-4) and not static_input_amplifies(1.2, 0.6, h + 1e-4)


def test_acc_bound_and_no_gains_beat_it_at_zero_delay():
    assert da.acc_headway_bound(0.2, 1.0) == pytest.approx(2.4)
    rng = np.random.default_rng(0)
    w = np.logspace(-3, 1, 2000)
    tried = 0
    for k1, k2 in rng.uniform([0.01, 0.01], [3.0, 5.0], size=(300, 2)):
        if acc_is_stable(AccGains(k1, k2), 1.0, 1.9):
            tried += 1
            assert np.max(acc_string_gain(w, AccGains(k1, k2), 1.0, 1.9)) > 1.0  # h = 1.9 < 2 tau
    assert tried > 100


@pytest.mark.parametrize("controller, D", [("cacc", 0.1), ("cacc", 0.3), ("static_feedback", 0.1),
                                           ("static_feedback", 0.3)])
def test_measured_minimum_headway_matches_the_model_on_the_same_frequencies(controller, D):
    dt, h_tol = 0.02, 2e-3
    omegas = da.sweep_frequencies(controller, D, dt=dt)
    assert omegas.size == 3
    on_sweep = da.minimum_string_stable_headway(controller, D, dt=dt, omegas=omegas).h
    dense = da.minimum_string_stable_headway(controller, D, dt=dt)
    assert -2e-6 <= dense.h - on_sweep < 0.01 * dense.h  # three frequencies around the peak see nearly all of it
    measured = da.empirical_minimum_headway(controller, D, omegas, dt=dt, h_tol=h_tol,
                                            bracket=(on_sweep - 0.04, on_sweep + 0.02))
    w = dense.omega
    slope = on_sweep * w**2 / (1 + (on_sweep * w) ** 2)  # -d ln|Gamma| / dh
    tolerance = h_tol / 2 + _gain_tolerance(w, dt) / slope
    assert abs(measured - on_sweep) <= tolerance, (measured, on_sweep, tolerance)
    assert abs(measured - da.minimum_string_stable_headway(controller, D).h) > tolerance  # the hold matters


# --- figure and command line -----------------------------------------------------------------------


def test_figure_draws_curves_points_and_the_acc_bound(tmp_path):
    rows = [{"controller": "cacc", "tau": 1.0, "D": 0.1, "h_measured": 0.5},
            {"controller": "static_feedback", "tau": 1.0, "D": 0.1, "h_measured": 0.32}]
    figure = da.minimum_headway_figure((1.0,), measured=rows, max_delay=0.2, path=tmp_path / "f.png")
    labels = [line.get_label() for line in figure.axes[0].lines]
    assert "ACC bound 2(D + tau), tau=1 s" in labels and "cacc, measured, tau=1 s" in labels
    assert "static_feedback, continuous" in labels and (tmp_path / "f.png").stat().st_size > 0


def test_command_line_writes_table_and_figure(tmp_path):
    assert da.main(["--out", str(tmp_path), "--taus", "1", "--delays", "0", "0.2", "--no-measure"]) == 0
    lines = (tmp_path / "minimum_headway.csv").read_text().splitlines()
    assert len(lines) == 5 and lines[0].startswith("tau,D,controller,h_continuous")
    assert (tmp_path / "minimum_headway.png").exists()


# --- (e) bad input ---------------------------------------------------------------------------------


@pytest.mark.parametrize("call, match", [
    (lambda: da.cacc_string_gain_with_delay(OMEGAS, 1.0, 0.5, -0.1), "D must be"),
    (lambda: da.cacc_string_gain_with_delay(OMEGAS, 1.0, 0.5, math.nan), "D must be"),
    (lambda: da.static_string_gain_with_delay(OMEGAS, 1.0, 1.0, 0.5, math.inf), "D must be"),
    (lambda: da.static_string_gain_with_delay(OMEGAS, 1.0, 1.0, 0.5, True), "D must be"),
    (lambda: da.cacc_string_gain_with_delay(OMEGAS, 1.0, 0.5, 0.1, dt=-0.01), "dt must be"),
    (lambda: da.cacc_string_gain_with_delay([1.0, math.nan], 1.0, 0.5, 0.1), "omega must be finite"),
    (lambda: da.cacc_string_gain_with_delay(OMEGAS, 1.0, 0.0, 0.1), "h must be"),
    (lambda: da.static_string_gain_with_delay(OMEGAS, 1.0, -1.0, 0.5, 0.1), "tau_predecessor must be"),
    (lambda: da.cacc_string_gain_with_delay(OMEGAS, 1.0, 0.5, 0.1, CaccGains(1.0, 0.1, 0.0)), "unstable"),
    (lambda: da.static_string_gain_with_delay(OMEGAS, 1.0, 1.0, 0.5, 0.1, StaticGains(1.0, -1.0)), "unstable"),
    (lambda: da.minimum_string_stable_headway("acc", 0.1), "controller must be"),
    (lambda: da.minimum_string_stable_headway("cacc", -1.0), "D must be"),
    (lambda: da.minimum_string_stable_headway("cacc", 0.1, omegas=[]), "omegas must be"),
    (lambda: da.minimum_string_stable_headway("cacc", 0.1, h_tol=0.0), "h_tol must be"),
    (lambda: da.string_gain_with_delay("cacc", OMEGAS, 0.5, 0.1, tau_predecessor=0.5), "tau_predecessor"),
    (lambda: da.acc_headway_bound(-0.1), "D must be"),
    (lambda: da.empirical_minimum_headway("cacc", math.nan, [1.0]), "D must be"),
])
def test_bad_input_raises_naming_it(call, match):
    with pytest.raises(ValueError, match=match):
        call()
