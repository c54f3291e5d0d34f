"""String stability under a V2V delay (docs/string_stability_delay.md): the closed-form
string gains of the CACC (local layout) and of the static feedback (24) when the
predecessor's messages arrive D late (:mod:`platoon_gym.comm`), the minimum
string-stable headway h_min(D), its measured counterpart on the env, and the figure.

Derivation. Follower i >= 3 behind follower i - 1, both with lag tau, Laplace
variable s, P = A_{i-1}. Its spacing error comes from the radar, undelayed:
e' = v_{i-1} - v_i - h a_i, so E = (P - A_i)/s^2 - h A_i/s. By V2V it receives
a_{i-1} D_a late and (the CACC) u_{i-1} D_u late; delta is the hold of its own
command (0 in continuous time; "The env" below).

CACC (docs/model.md (4)-(8)), U_i = (tau s + 1) A_i, (h s + 1) U_i = e^{-s delta} Q,

    Q = kp E + kd s E + kdd (e^{-s D_a} P - A_i + (h/tau)(A_i - U_i)) + e^{-s D_u} (tau s + 1) P.

The A_i terms of kdd e3 sum to -(h s + 1) A_i, those of kp E + kd s E to
-(kp + kd s)(h s + 1) A_i / s^2, so h leaves through one factor:

    Gamma(s) = A_i/A_{i-1} = U_i/U_{i-1} = M(s)/(h s + 1),
    M(s) = [e^{-s delta} (kp + kd s + kdd s^2 e^{-s D_a}) + (tau s^3 + s^2) e^{-s (D_u + delta)}]
           / [tau s^3 + s^2 + e^{-s delta} (kdd s^2 + kd s + kp)].

At D_a = D_u = delta = 0, M = 1 (design.cacc_string_gain). The denominator holds
the follower loop's poles and no V2V delay: the received signals are inputs of
the loop, so a delay cannot destabilise a follower, only the string.

Static feedback (24) reads a_{i-1} D late. Its driveline still cancels,
h a_i' + a_i = a_{i-1}(t - D) + k1 e + k2 e', but e'' = a_{i-1} - a_i - h a_i' sees
the true a_{i-1}: e'' + k2 e' + k1 e = a_{i-1}(t) - a_{i-1}(t - D). With tau a' + a = u(t - delta),

    Gamma_a = (k1 + k2 s + s^2 e^{-s D}) / [(h s + 1)(s^2 + k2 s + k1) + (h/tau)(tau s + 1)(e^{s delta} - 1) s^2],
    |U_i/U_{i-1}| = |(tau s + 1)/(tau_{i-1} s + 1)| |Gamma_a|   (both inputs held alike),

at delta = 0 the CACC's form M/(h s + 1) with s^2 + k2 s + k1 for the loop.

Minimum headway. |Gamma(j w)| -> 1 as w -> 0; string stable iff sup_w |Gamma| <= 1.
Where Gamma = M/(h s + 1) (the CACC; the static at delta = 0) this is exactly
h^2 >= (|M(j w)|^2 - 1)/w^2 for every w, so h_min^2 = sup_w (|M|^2 - 1)/w^2. To first
order in D (delta = 0, D_a = D_u = D), M = 1 - D s^3 R(s)/L(s), L the loop polynomial,
R = tau s + 1 + kdd (CACC) or 1 (static), so h_min ~ kappa sqrt(D) with
kappa^2 = 2 sup_w (-w Im R/L (j w)): kappa = 1 for the static feedback with k1 = 1,
k2 = 2 (at w = 1), 1.54 for the CACC with poles at -1. With gains from poles, tau
cancels from M: h_min(D) is the same for every tau. :func:`minimum_string_stable_headway`
bisects on h (to ``h_tol``, 1e-6 s) the largest |Gamma| over a log grid 1e-3..1e2 rad/s
(4001 points), refined at the grid's maximum by a bounded search in log w; string
stable means sup |Gamma| <= 1 + 1e-12.

The env (dt > 0). The controllers act at t_k and hold their command, which is a
delay of dt/2 to first order in w dt. A message is used ceil(D/dt) periods after it
is sent (comm.delay_steps), so D_a = ceil(D/dt) dt. The local CACC broadcasts the
average of its filter output over the previous period (comm.py's "Broadcast"), i.e.
its output half a period before the message: D_u = D_a + dt/2; and its filter
integrates Q held over the period: delta = dt/2. So the command is D + dt late in
all, one period more than the acceleration; this alone gives h_min(0) = 0.10 s at
dt = 0.01 s (M - 1 ~ -dt s^3 (tau s + 1)/L: the law above with R = tau s + 1). The
static feedback's held command gives delta = dt/2. Against the env's sweeps at
dt = 0.01 this model is within 2e-4 up to 4 rad/s (an error of second order in
w dt); the continuous one is off by first order (1.8 % for the CACC at 4 rad/s).

ACC. The ACC reads no V2V, so the V2V delay does not enter. With an actuation
delay D and lag tau no gains make it string stable below h = 2 (D + tau)
(Xiao, Darbha and Gao, 2008; :func:`acc_headway_bound`).
"""

from __future__ import annotations

import argparse
import csv
import math
import sys
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
from scipy.optimize import minimize_scalar

from platoon_gym.baselines import make_baseline
from platoon_gym.baselines.design import CaccGains, StaticGains, cacc_gains_from_poles, cacc_is_stable, static_is_stable
from platoon_gym.comm import delay_steps
from platoon_gym.frequency_response import FrequencyResponse, empirical_string_gain
from platoon_gym.schema import POSITIVE, Bounds, check_number

#: The analytic controllers, and the registry names of the policies the env runs for them.
POLICY_NAMES = {"cacc": "cacc_v2v", "static_feedback": "static_feedback"}
CONTROLLERS = tuple(POLICY_NAMES)
_ALIASES = {"cacc_v2v": "cacc", "static": "static_feedback"}
DEFAULT_STATIC_GAINS = StaticGains(1.0, 2.0)  # the StaticFeedbackPolicy's
#: The grid of :func:`minimum_string_stable_headway`, and its string-stability margin on |Gamma|.
DENSE_OMEGAS = np.logspace(-3.0, 2.0, 4001)
GAIN_TOLERANCE = 1e-12
#: The env's smallest headway [s] (schema), the floor of the measured bisection.
ENV_MIN_HEADWAY = 0.05
_NON_NEGATIVE = Bounds(0.0, math.inf, high_inclusive=False)


class DelayedGains(NamedTuple):
    """|A_i/A_{i-1}| and |U_i/U_{i-1}| at each omega."""

    a: np.ndarray
    u: np.ndarray


class MinimumHeadway(NamedTuple):
    """h_min [s], and the frequency [rad/s] where |Gamma| exceeds 1 just below it (NaN when h_min = 0)."""

    h: float
    omega: float


def _controller(name: Any) -> str:
    key = _ALIASES.get(name, name) if isinstance(name, str) else None
    if key not in CONTROLLERS:
        raise ValueError(f"controller must be one of {CONTROLLERS + tuple(_ALIASES)}, got {name!r}")
    return key


def _s(omega: Any) -> np.ndarray:
    w = np.asarray(omega, dtype=float)
    if not np.all(np.isfinite(w)):
        raise ValueError(f"omega must be finite [rad/s], got {omega!r}")
    return 1j * w


def delays_seen(D: float, dt: float = 0.0) -> tuple[float, float, float]:
    """(D_a, D_u, delta) [s] of the module docstring: the received acceleration's and
    command's delays and the own command's hold. dt = 0: (D, D, 0), the continuous
    controller; dt > 0: the env's local layout at control period dt."""
    D = check_number("D", D, _NON_NEGATIVE, "s")
    dt = check_number("dt", dt, _NON_NEGATIVE, "s")
    if dt == 0.0:
        return D, D, 0.0
    d = delay_steps(D, dt) * dt
    return d, d + dt / 2, dt / 2


def cacc_string_gain_with_delay(omega: Any, tau: float, h: float, D: float, gains: CaccGains | None = None, *,
                                dt: float = 0.0) -> DelayedGains:
    """|Gamma(j omega)| = |M/(h s + 1)| of the CACC whose predecessor's acceleration and
    command arrive D late (module docstring; a = u for equal lags). ``gains``: None
    places them from poles at -1 with ``tau`` (the CaccPolicy's default). ``dt``: 0 for
    the continuous controller, else the env's period (the local layout's extra period)."""
    tau, h = check_number("tau", tau, POSITIVE, "s"), check_number("h", h, POSITIVE, "s")
    kp, kd, kdd = cacc_gains_from_poles(tau) if gains is None else CaccGains(*(float(g) for g in gains))
    if not cacc_is_stable(CaccGains(kp, kd, kdd), tau):
        raise ValueError(f"gains {gains!r} leave the follower loop unstable (no steady state)")
    d_a, d_u, delta = delays_seen(D, dt)
    s = _s(omega)
    hold = np.exp(-s * delta)
    m = (hold * (kp + kd * s + kdd * s**2 * np.exp(-s * d_a)) + (tau * s**3 + s**2) * np.exp(-s * (d_u + delta))) / (
        tau * s**3 + s**2 + hold * (kdd * s**2 + kd * s + kp))
    gain = np.abs(m / (h * s + 1.0))
    return DelayedGains(gain, gain.copy())


def static_string_gain_with_delay(omega: Any, tau: float, tau_predecessor: float, h: float, D: float,
                                  gains: StaticGains | None = None, *, dt: float = 0.0) -> DelayedGains:
    """|A_i/A_{i-1}| and |U_i/U_{i-1}| of the static feedback (24) whose predecessor's
    acceleration arrives D late (module docstring); ``dt`` as for the CACC."""
    tau, tau_p = check_number("tau", tau, POSITIVE, "s"), check_number("tau_predecessor", tau_predecessor, POSITIVE, "s")
    h = check_number("h", h, POSITIVE, "s")
    k1, k2 = DEFAULT_STATIC_GAINS if gains is None else StaticGains(*(float(g) for g in gains))
    if not static_is_stable(StaticGains(k1, k2)):
        raise ValueError(f"gains {gains!r} leave the error loop unstable (no steady state)")
    d_a, _, delta = delays_seen(D, dt)
    s = _s(omega)
    loop = s**2 + k2 * s + k1
    a = np.abs((k1 + k2 * s + s**2 * np.exp(-s * d_a))
               / ((h * s + 1.0) * loop + (h / tau) * (tau * s + 1.0) * np.expm1(s * delta) * s**2))
    return DelayedGains(a, a * np.abs((tau * s + 1.0) / (tau_p * s + 1.0)))


def string_gain_with_delay(controller: str, omega: Any, h: float, D: float, tau: float = 1.0, *,
                           tau_predecessor: float | None = None, gains: Any = None, dt: float = 0.0) -> np.ndarray:
    """max(|A_i/A_{i-1}|, |U_i/U_{i-1}|) per omega of "cacc" or "static_feedback"
    (``tau_predecessor``: None = tau; the CACC's closed form needs equal lags)."""
    controller = _controller(controller)
    if controller == "cacc":
        if tau_predecessor is not None and tau_predecessor != tau:
            raise ValueError("tau_predecessor: the CACC's closed form is for equal lags")
        return cacc_string_gain_with_delay(omega, tau, h, D, gains, dt=dt).a
    gains_ = static_string_gain_with_delay(omega, tau, tau if tau_predecessor is None else tau_predecessor, h, D,
                                           gains, dt=dt)
    return np.maximum(gains_.a, gains_.u)


def acc_headway_bound(D: float, tau: float = 1.0) -> float:
    """2 (D + tau) [s]: below it no ACC without V2V, with lag tau and actuation delay D,
    is string stable (Xiao, Darbha and Gao, 2008)."""
    return 2.0 * (check_number("D", D, _NON_NEGATIVE, "s") + check_number("tau", tau, POSITIVE, "s"))


def _peak(gain_of: Callable[[np.ndarray], np.ndarray], omegas: np.ndarray, refine: bool) -> tuple[float, float]:
    """(max |Gamma|, its omega) over ``omegas``, refined between the neighbours of the grid's maximum."""
    values = gain_of(omegas)
    k = int(np.argmax(values))
    best, where = float(values[k]), float(omegas[k])
    if refine and 0 < k < omegas.size - 1:
        found = minimize_scalar(lambda x: -float(gain_of(np.array([math.exp(x)]))[0]), method="bounded",
                                bounds=(math.log(omegas[k - 1]), math.log(omegas[k + 1])), options={"xatol": 1e-10})
        if -found.fun > best:
            best, where = -found.fun, math.exp(found.x)
    return best, where


def minimum_string_stable_headway(controller: str, D: float, tau: float = 1.0, *, tau_predecessor: float | None = None,
                                  gains: Any = None, dt: float = 0.0, omegas: Any = None, h_tol: float = 1e-6,
                                  h_max: float = 50.0) -> MinimumHeadway:
    """The smallest h with sup_omega |Gamma(j omega)| <= 1 (a and u), by bisection to
    ``h_tol`` [s] (the upper end is returned: a verified string-stable h). ``omegas``:
    None for the dense grid with refinement (the continuous sup), else exactly those
    frequencies (the h_min a sweep over them can see). h_min = 0 if h = h_tol passes."""
    controller = _controller(controller)
    h_tol = check_number("h_tol", h_tol, POSITIVE, "s")
    grid = DENSE_OMEGAS if omegas is None else np.sort(np.asarray(omegas, dtype=float).ravel())
    if grid.size == 0 or not np.all(np.isfinite(grid) & (grid > 0)):
        raise ValueError(f"omegas must be finite frequencies > 0 [rad/s], got {omegas!r}")

    def peak(h: float) -> tuple[float, float]:
        return _peak(lambda w: string_gain_with_delay(controller, w, h, D, tau, tau_predecessor=tau_predecessor,
                                                      gains=gains, dt=dt), grid, omegas is None)

    def stable(h: float) -> bool:
        return peak(h)[0] <= 1.0 + GAIN_TOLERANCE
    if stable(h_tol):
        return MinimumHeadway(0.0, math.nan)
    lo, hi = h_tol, 1.0
    while not stable(hi):
        lo, hi = hi, 2.0 * hi
        if hi > h_max:
            raise ValueError(f"no h <= h_max = {h_max:g} s is string stable")
    while hi - lo > h_tol:
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if stable(mid) else (mid, hi)
    return MinimumHeadway(hi, peak(lo)[1])  # where |Gamma| > 1 just below h_min


def sweep_frequencies(controller: str, D: float, tau: float = 1.0, *, dt: float = 0.0, n: int = 3,
                      points_per_octave: int = 4) -> np.ndarray:
    """The ``n`` frequencies of the grid 2^(k / points_per_octave) rad/s nearest the one
    where |Gamma| exceeds 1 just below h_min: few frequencies around the peak, that do
    not sit on it; 1 rad/s, the loops' bandwidth, if no h the env allows
    (>= :data:`ENV_MIN_HEADWAY`) is string unstable."""
    h_min, peak = minimum_string_stable_headway(controller, D, tau, dt=dt, h_tol=1e-4)
    centre = round(points_per_octave * math.log2(peak if h_min >= ENV_MIN_HEADWAY else 1.0))
    return 2.0 ** ((centre + np.arange(n) - (n - 1) // 2) / points_per_octave)


# --- the measured counterpart ------------------------------------------------------------------


def measure_delayed_gains(controller: str, D: float, h: float, omegas: Any, *, tau: float = 1.0, dt: float = 0.01,
                          n_trucks: int = 3, settle_time: float = 30.0, max_settle_time: float = 120.0
                          ) -> FrequencyResponse:
    """:func:`empirical_string_gain` of the controller's policy (:data:`POLICY_NAMES`) on
    n_trucks equal trucks with headway h and v2v_delay D (rounded up to whole periods
    by the env, as :func:`delays_seen` does), unsaturated (u_max = 50 m/s^2). 30 s of
    settling leave the fitted amplitudes within ~1e-6 of steady state (``settling``)."""
    controller = _controller(controller)
    env = {"n_trucks": n_trucks, "tau": tau, "h": h, "u_max": 50.0, "v2v_delay": check_number("D", D, _NON_NEGATIVE)}
    return empirical_string_gain(env, make_baseline(POLICY_NAMES[controller], dt=dt), omegas, dt=dt, n_periods=2,
                                 settle_time=settle_time, max_settle_time=max_settle_time, label=controller)


def measured_worst_gain(response: FrequencyResponse) -> np.ndarray:
    """Per frequency, the largest a or u ratio over the follower pairs i >= 3; inf where
    none is defined (a collision or a vanishing predecessor: not string stable)."""
    worst = np.fmax(response.worst("a"), response.worst("u"))
    return np.where(np.isnan(worst), np.inf, worst)


def empirical_minimum_headway(controller: str, D: float, omegas: Any, *, tau: float = 1.0, dt: float = 0.01,
                              bracket: tuple[float, float] = (ENV_MIN_HEADWAY, 2.0), h_tol: float = 2e-3,
                              progress: Callable[[str], None] | None = None, **sweep: Any) -> float:
    """The smallest h whose measured worst gain over ``omegas`` is <= 1, by bisection on
    h to ``h_tol`` [s] (the midpoint of the last bracket: within h_tol/2). A bracket
    that does not straddle h_min is widened (its floor halved, its top doubled); 0.0
    if the env's smallest headway :data:`ENV_MIN_HEADWAY` passes (no smaller h is
    tried: the sampled loop needs h well above dt). ``sweep``: to :func:`measure_delayed_gains`."""
    h_tol = check_number("h_tol", h_tol, POSITIVE, "s")
    lo, hi = (check_number("bracket", b, POSITIVE, "s") for b in bracket)

    def stable(h: float) -> bool:
        worst = float(np.max(measured_worst_gain(measure_delayed_gains(controller, D, h, omegas, tau=tau, dt=dt,
                                                                       **sweep))))
        if progress is not None:
            progress(f"{controller} D={D:g} h={h:.4f}: measured max gain {worst:.5f}")
        return worst <= 1.0

    top_passes = False
    while stable(lo):
        if lo <= ENV_MIN_HEADWAY:
            return 0.0
        lo, hi, top_passes = max(ENV_MIN_HEADWAY, lo / 2.0), lo, True
    while not (top_passes or stable(hi)):
        lo, hi = hi, 2.0 * hi
    while hi - lo > h_tol:
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if stable(mid) else (mid, hi)
    return 0.5 * (lo + hi)


# --- table, figure, command line ---------------------------------------------------------------


def headway_rows(taus: Sequence[float], delays: Sequence[float], *, dt: float = 0.01, empirical: bool = True,
                 progress: Callable[[str], None] | None = None) -> Iterator[dict[str, Any]]:
    """One row per (tau, D, controller): h_min of the continuous controller, of the env
    model at dt (dense and on the sweep's frequencies), the measured one (NaN if not
    ``empirical``), the critical frequency, the sweep's frequencies and 2 (D + tau)."""
    for tau in taus:
        for D in delays:
            for controller in CONTROLLERS:
                model = minimum_string_stable_headway(controller, D, tau, dt=dt)
                omegas = sweep_frequencies(controller, D, tau, dt=dt)
                on_sweep = minimum_string_stable_headway(controller, D, tau, dt=dt, omegas=omegas).h
                measured = math.nan
                if empirical:
                    start = max(ENV_MIN_HEADWAY, on_sweep - 0.05)  # a narrow first bracket: fewer sweeps
                    measured = empirical_minimum_headway(controller, D, omegas, tau=tau, dt=dt, progress=progress,
                                                         bracket=(start, max(on_sweep + 0.05, 2 * start)))
                row = {"tau": tau, "D": D, "controller": controller,
                       "h_continuous": minimum_string_stable_headway(controller, D, tau).h, "h_env_model": model.h,
                       "h_env_model_on_sweep": on_sweep, "h_measured": measured, "omega_peak": model.omega,
                       "sweep_omegas": " ".join(f"{w:.4f}" for w in omegas), "acc_bound": acc_headway_bound(D, tau)}
                if progress is not None:
                    progress(", ".join(f"{k}={v:.4f}" if isinstance(v, float) else f"{k}={v}" for k, v in row.items()))
                yield row


def minimum_headway_figure(taus: Sequence[float] = (1.0,), *, dt: float = 0.0, measured: Sequence[Mapping[str, Any]] = (),
                           max_delay: float = 0.5, path: str | Path | None = None) -> Any:
    """h_min against D: the continuous analytic curves of both controllers (solid; the
    same for every tau with gains from poles), the env model at ``dt`` per tau
    (dotted, if dt > 0), the ``measured`` rows' points (:func:`headway_rows`) and
    the ACC bound 2 (D + tau) per tau (dashed). Returns the Figure (Agg)."""
    from platoon_gym.plotting import _finish, _new_figure

    figure = _new_figure(figsize=(7.0, 4.5))
    ax = figure.add_subplot()
    delays = np.linspace(0.0, max_delay, 41)
    markers = "osd^v"
    for colour, controller in zip(("C0", "C1"), CONTROLLERS):
        ax.plot(delays, [minimum_string_stable_headway(controller, D, h_tol=1e-4).h for D in delays], color=colour,
                label=f"{controller}, continuous")
        for k, tau in enumerate(taus):
            if dt > 0:
                ax.plot(delays, [minimum_string_stable_headway(controller, D, tau, dt=dt, h_tol=1e-4).h for D in delays],
                        color=colour, linestyle=(0, (1, 1 + 2 * k)), label=f"{controller}, env model dt={dt:g} s, tau={tau:g} s")
            points = [(r["D"], r["h_measured"]) for r in measured if r["controller"] == controller and r["tau"] == tau]
            if points:
                ax.plot(*zip(*points), linestyle="none", marker=markers[k % 5], color=colour, markerfacecolor="none",
                        label=f"{controller}, measured, tau={tau:g} s")
    for k, tau in enumerate(taus):
        ax.plot(delays, [acc_headway_bound(D, tau) for D in delays], color="0.4", linestyle="--", dashes=(2 + 2 * k, 2),
                label=f"ACC bound 2(D + tau), tau={tau:g} s")
    ax.set_xlabel("V2V delay D [s]")
    ax.set_ylabel("minimum string-stable headway h [s]")
    ax.set_xlim(0.0, max_delay)
    ax.set_ylim(0.0, None)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7, loc="upper left")
    figure.tight_layout()
    return _finish(figure, path)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m platoon_gym.delay_analysis", description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, required=True, help="folder for minimum_headway.csv and .png")
    parser.add_argument("--taus", type=float, nargs="+", default=[1.0, 0.5])
    parser.add_argument("--delays", type=float, nargs="+", default=[0.0, 0.1, 0.2, 0.3, 0.4, 0.5])
    parser.add_argument("--dt", type=float, default=0.01, help="the env's control period for the model and sweeps")
    parser.add_argument("--no-measure", action="store_true", help="analytic values only (seconds, not minutes)")
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    def say(text: str) -> None:
        print(text, file=sys.stderr, flush=True)
    rows: list[dict[str, Any]] = []
    interrupted = False
    with open(args.out / "minimum_headway.csv", "w", newline="") as file:
        writer = None
        try:
            for row in headway_rows(args.taus, args.delays, dt=args.dt, empirical=not args.no_measure, progress=say):
                if writer is None:
                    writer = csv.DictWriter(file, fieldnames=list(row))
                    writer.writeheader()
                writer.writerow(row)
                file.flush()  # an interrupted run keeps its finished rows
                rows.append(row)
        except KeyboardInterrupt:
            interrupted = True
            say(f"interrupted: {len(rows)} rows kept")
    minimum_headway_figure(args.taus, dt=args.dt, measured=rows, path=args.out / "minimum_headway.png")
    say(f"wrote {args.out / 'minimum_headway.csv'} and {args.out / 'minimum_headway.png'}")
    return 130 if interrupted else 0


if __name__ == "__main__":
    sys.exit(main())
