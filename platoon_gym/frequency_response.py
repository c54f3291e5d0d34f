"""Empirical string gains |Gamma(j omega)| of any policy (docs/model.md section 7).

For each excitation frequency omega [rad/s] the leader is disturbed by the
``sinusoid`` scenario, w(t) = amplitude sin(omega t) from t = 0 (the
scenario's ``frequency`` is in Hz: omega / (2 pi) is passed), the policy drives
the followers through :func:`platoon_gym.rollout.rollout`, and the steady-state
amplitude of every truck's acceleration a_i and commanded input u_i is
measured. The string gain of pair (i-1, i) is the ratio of those amplitudes,
|A_i / A_{i-1}| and |U_i / U_{i-1}|, to set beside the analytic curves of
:mod:`platoon_gym.baselines.design` (e.g. ``cacc_string_gain``).

Steady state and transients. Each run lasts ``settle_time`` + ``n_periods``
whole periods 2 pi / omega. Samples before ``settle_time`` are discarded: the
platoon starts at equilibrium and the sinusoid switches on at t = 0, so the
response is the steady-state sinusoid plus transients that decay with the
closed loop's slowest pole. The default ``settle_time`` (40 s) is about 13
time constants of the slowest pole of any baseline (ACC with its default gains:
-0.325 1/s; the leader, CACC and static-feedback loops have poles at -1 and
-1/h). Along a string the followers' loops are in cascade, so truck i's
transient carries the repeated pole with a t^(i-2) factor, and where the
steady state is strongly attenuated (ACC above 1 rad/s: 0.19 per truck at
2 rad/s) what is left of the transient can still dominate the last trucks.
Hence the ``settling`` diagnostic, which works for any policy (a learned one
has no known poles): the amplitudes are also fitted separately over the first
and the last ``n_periods // 2`` periods of the window, and the largest relative
difference is reported. While it exceeds ``settle_tolerance`` the run is
repeated with the settle time doubled, up to ``max_settle_time``; the settle
time used is returned per frequency, and a final ``settling`` above the
tolerance says the point did not settle.

Batches. With ``env`` a mapping of PlatoonEnv kwargs, the frequencies of one
call run as rows of one batch (:func:`platoon_gym.batch_rollout.batch_rollout`,
each row its own duration and scenario_params), and the unsettled ones run
again, with their settle times doubled, as further batches; a row equals the
single-env run at its frequency, so the result is that of a callable ``env``
building the same envs, which runs one env per frequency and settle time.
:func:`empirical_string_gains` measures several platoons with the same policy
and settings in the same batches.

Amplitude. Over the window the samples are fitted by linear least squares onto
[sin(omega t), cos(omega t), 1] (a constant allows a policy with an offset);
the amplitude is the norm of the (sin, cos) coefficients. Accelerations are
states sampled exactly at t_k; inputs are zero-order-held over [t_k, t_k + dt)
and are fitted at the period midpoints t_k + dt / 2. The held step's
fundamental is sinc(omega dt / 2) times its samples' amplitude, the same
factor for every truck, so it cancels in the ratios; what remains of sampling
is the controller's own O(omega dt) departure from continuous time (a sampled
controller reads its inputs once per period), which is why the analytic
comparison in the tests uses a small dt.

Undefined ratios: where the predecessor's amplitude is below the noise floor of
:data:`platoon_gym.metrics.DEFAULT_NOISE_FLOORS` the ratio is NaN. A run that
ends in a collision before the window is complete gives NaN amplitudes and is
flagged in ``collided``.

Pairs: index j of a ratio array is the pair (j + 1, j + 2), i.e. truck j + 2
behind truck j + 1, 1-based as in docs/model.md. Pair (1, 2) is reported but is not
a follower-follower gain: the leader's a_1 is driven by w too, and its u_1 is
its speed controller's output without w. The analytic CACC and static-feedback
gains hold for pairs i >= 3.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Callable, Mapping, Sequence

import gymnasium as gym
import numpy as np

from platoon_gym.batch_rollout import batch_rollout
from platoon_gym.config import ROW_SHARED
from platoon_gym.metrics import DEFAULT_NOISE_FLOORS, saturation_fraction
from platoon_gym.rollout import Policy, rollout
from platoon_gym.schema import POSITIVE, check_number
from platoon_gym.trajectory import Trajectory
from platoon_gym.vector_env import env_config

#: default settle time [s]; see the module docstring
DEFAULT_SETTLE_TIME = 40.0
#: default number of whole periods in the fit window
DEFAULT_N_PERIODS = 4
#: default largest accepted settling diagnostic, and the settle time [s] doubling stops at
DEFAULT_SETTLE_TOLERANCE = 1e-3
DEFAULT_MAX_SETTLE_TIME = 320.0

EnvSpec = Mapping[str, Any] | Callable[..., gym.Env]


@dataclasses.dataclass(frozen=True)
class FrequencyResponse:
    """Measured steady-state response of one policy on one platoon.

    Attributes:
        omegas: excitation frequencies [rad/s], (n_freq,).
        pairs: 1-based truck pairs (i - 1, i), i = 2..m, in the order of the ratio columns.
        a_ratio, u_ratio: |A_i / A_{i-1}| and |U_i / U_{i-1}| per frequency and pair, (n_freq, m - 1).
        a_amplitude, u_amplitude: steady-state amplitudes [m/s^2] per frequency and truck, (n_freq, m).
        a_phase, u_phase: phases [rad] of the fitted sinusoids (relative to sin(omega t)), (n_freq, m).
        settling: largest relative amplitude change between the first and last
            half of the fit window, per frequency (NaN with fewer than 2 periods).
        settle_time: the settle time [s] used per frequency, (n_freq,).
        saturation: largest follower saturation fraction of each run, (n_freq,).
        collided: whether the run ended in a collision, (n_freq,).
        tau, h: realised per-truck parameters of the platoon (leader first), (m,).
        amplitude: disturbance amplitude [m/s^2]; dt [s]; n_periods; settle_tolerance.
        label: free text (policy name).
    """

    omegas: np.ndarray
    pairs: tuple[tuple[int, int], ...]
    a_ratio: np.ndarray
    u_ratio: np.ndarray
    a_amplitude: np.ndarray
    u_amplitude: np.ndarray
    a_phase: np.ndarray
    u_phase: np.ndarray
    settling: np.ndarray
    saturation: np.ndarray
    collided: np.ndarray
    tau: np.ndarray
    h: np.ndarray
    settle_time: np.ndarray
    amplitude: float
    dt: float
    n_periods: int
    settle_tolerance: float
    label: str = ""

    def ratio(self, quantity: str, first_pair: int = 3) -> np.ndarray:
        """Ratios of ``quantity`` ("a" or "u") for pairs i >= first_pair, (n_freq, m - first_pair + 1)."""
        if quantity not in ("a", "u"):
            raise ValueError(f"quantity must be 'a' or 'u', got {quantity!r}")
        if isinstance(first_pair, bool) or not isinstance(first_pair, (int, np.integer)) or first_pair < 2:
            raise ValueError(f"first_pair must be an integer >= 2, got {first_pair!r}")
        return (self.a_ratio if quantity == "a" else self.u_ratio)[:, first_pair - 2 :]

    def worst(self, quantity: str, first_pair: int = 3) -> np.ndarray:
        """max over pairs i >= first_pair of the ratio, per frequency (NaN where none is defined)."""
        values = self.ratio(quantity, first_pair)
        out = np.full(values.shape[0], np.nan)
        defined = ~np.all(np.isnan(values), axis=1) if values.shape[1] else np.zeros(values.shape[0], bool)
        out[defined] = np.nanmax(values[defined], axis=1)
        return out

    def to_dict(self) -> dict[str, Any]:
        """Plain lists, for JSON (NaN stays NaN)."""
        out: dict[str, Any] = {}
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            out[field.name] = value.tolist() if isinstance(value, np.ndarray) else value
        out["pairs"] = [list(p) for p in self.pairs]
        return out

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "FrequencyResponse":
        """The response back from :meth:`to_dict`'s form, also as read from strict JSON, where NaN
        was written as null (``np.asarray(..., float)`` reads null as NaN, nested lists included)."""
        values = {f.name: data[f.name] for f in dataclasses.fields(cls) if f.name in data}
        for key, value in values.items():
            if isinstance(value, list) and key not in ("pairs", "collided"):
                values[key] = np.asarray(value, dtype=float)
        values["collided"] = np.asarray(values["collided"], dtype=bool)
        values["pairs"] = tuple(tuple(p) for p in data["pairs"])
        return cls(**values)


def fit_sinusoid(t: np.ndarray, x: np.ndarray, omega: float) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares fit x(t) ~ c_s sin(omega t) + c_c cos(omega t) + c_0 per column.

    Args:
        t: (n,) sample times [s]; x: (n,) or (n, k) samples; omega [rad/s].

    Returns:
        (amplitude, phase): sqrt(c_s^2 + c_c^2) and atan2(c_c, c_s), shaped like x's columns.
    """
    t = np.asarray(t, dtype=float)
    x = np.asarray(x, dtype=float)
    if t.ndim != 1 or x.shape[0] != t.size or t.size < 3:
        raise ValueError(f"need >= 3 samples with t (n,) and x (n, ...), got {t.shape} and {x.shape}")
    design = np.column_stack([np.sin(omega * t), np.cos(omega * t), np.ones_like(t)])
    coefficients, *_ = np.linalg.lstsq(design, x.reshape(t.size, -1), rcond=None)
    amplitude = np.hypot(coefficients[0], coefficients[1]).reshape(x.shape[1:])
    phase = np.arctan2(coefficients[1], coefficients[0]).reshape(x.shape[1:])
    return amplitude, phase


def _ratios(amplitude: np.ndarray, floor: float) -> np.ndarray:
    numerator, denominator = amplitude[..., 1:], amplitude[..., :-1]
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(denominator >= floor, numerator / denominator, np.nan)


def _check_env(env: EnvSpec) -> None:
    if isinstance(env, Mapping):
        clash = sorted(set(env) & {"scenario", "scenario_params", "duration"})
        if clash:
            raise ValueError(f"env kwargs must not set {', '.join(clash)}: the frequency sweep chooses them")
    elif not callable(env):
        raise ValueError(f"env must be a mapping of PlatoonEnv kwargs or a callable taking keyword overrides, got {env!r}")


def _make_env(env: EnvSpec, overrides: dict[str, Any]) -> gym.Env:
    _check_env(env)
    if isinstance(env, Mapping):
        from platoon_gym.env import PlatoonEnv

        return PlatoonEnv(**{**env, **overrides})
    return env(**overrides)


def empirical_string_gain(
    env: EnvSpec,
    policy: Policy,
    omegas: Sequence[float] | np.ndarray,
    *,
    amplitude: float = 0.5,
    settle_time: float = DEFAULT_SETTLE_TIME,
    n_periods: int = DEFAULT_N_PERIODS,
    settle_tolerance: float = DEFAULT_SETTLE_TOLERANCE,
    max_settle_time: float | None = DEFAULT_MAX_SETTLE_TIME,
    dt: float | None = None,
    seed: int = 0,
    label: str = "",
) -> FrequencyResponse:
    """Measure the steady-state string gains of ``policy`` (see the module docstring).

    Args:
        env: PlatoonEnv keyword arguments (a mapping; it must not set scenario,
            scenario_params or duration), or a callable that builds an env from
            keyword overrides, e.g. ``functools.partial(gym.make, "PlatoonGym/Thesis-v1")``.
        policy: anything with SB3's ``predict``; built for the env's dt.
        omegas: excitation frequencies in rad/s (> 0).
        amplitude: disturbance amplitude [m/s^2] (> 0); keep it small enough that
            nothing saturates if the linear gain is wanted (``saturation`` tells).
        settle_time: seconds discarded before the fit window (>= 0).
        n_periods: whole periods in the fit window (>= 1; >= 2 gives ``settling``).
        settle_tolerance: largest accepted ``settling`` (> 0).
        max_settle_time: while ``settling`` exceeds the tolerance, the run is
            repeated with twice the settle time until it would exceed this [s];
            None: no repetition.
        dt: control period [s] passed to the env (None: the env's own).
        seed: reset seed, the same for every frequency (so a randomised platoon
            is the same platoon at every frequency).
        label: stored in the result.
    """
    _check_env(env)
    return _gains([env], policy, omegas, amplitude, settle_time, n_periods, settle_tolerance, max_settle_time, dt,
                  seed, label)[0]


def empirical_string_gains(
    envs: Sequence[Mapping[str, Any]],
    policy: Policy,
    omegas: Sequence[float] | np.ndarray,
    *,
    amplitude: float = 0.5,
    settle_time: float = DEFAULT_SETTLE_TIME,
    n_periods: int = DEFAULT_N_PERIODS,
    settle_tolerance: float = DEFAULT_SETTLE_TOLERANCE,
    max_settle_time: float | None = DEFAULT_MAX_SETTLE_TIME,
    dt: float | None = None,
    seed: int = 0,
    label: str = "",
) -> list[FrequencyResponse]:
    """:func:`empirical_string_gain` of ``policy`` on each of ``envs`` (mappings of PlatoonEnv kwargs) with
    the same settings, one response per env: the frequencies of every env run as rows of the same batches
    (envs that cannot share a batch, e.g. of another length, in batches of their own), so two platoons cost
    about the steps of one."""
    if isinstance(envs, Mapping) or not isinstance(envs, Sequence) or not envs:
        raise ValueError(f"envs must be a non-empty list of mappings of PlatoonEnv kwargs, got {envs!r}")
    for env in envs:
        if not isinstance(env, Mapping):
            raise ValueError(f"envs must be mappings of PlatoonEnv kwargs (a callable env: empirical_string_gain), "
                             f"got {env!r}")
        _check_env(env)
    return _gains(list(envs), policy, omegas, amplitude, settle_time, n_periods, settle_tolerance, max_settle_time,
                  dt, seed, label)


def _gains(envs: list[EnvSpec], policy: Policy, omegas: Sequence[float] | np.ndarray, amplitude: float,
           settle_time: float, n_periods: int, settle_tolerance: float, max_settle_time: float | None,
           dt: float | None, seed: int, label: str) -> list[FrequencyResponse]:
    """The responses on ``envs`` (all mappings, or one callable); arguments as :func:`empirical_string_gain`'s."""
    w = np.asarray(omegas, dtype=float)
    if w.ndim != 1 or w.size < 1 or not np.all(np.isfinite(w) & (w > 0)):
        raise ValueError(f"omegas must be a non-empty 1-D sequence of finite frequencies > 0 [rad/s], got {omegas!r}")
    amplitude = check_number("amplitude", amplitude, POSITIVE)
    settle_time = float(settle_time)
    if not (math.isfinite(settle_time) and settle_time >= 0):
        raise ValueError(f"settle_time must be a finite number >= 0 [s], got {settle_time!r}")
    if isinstance(n_periods, bool) or not isinstance(n_periods, (int, np.integer)) or n_periods < 1:
        raise ValueError(f"n_periods must be an integer >= 1, got {n_periods!r}")
    extra = {} if dt is None else {"dt": check_number("dt", dt, POSITIVE)}
    settle_tolerance = check_number("settle_tolerance", settle_tolerance, POSITIVE)
    limit = settle_time if max_settle_time is None else float(max_settle_time)
    measure = _measure_batch if isinstance(envs[0], Mapping) else _measure_each
    # A run is (env, frequency). Every run goes at settle_time; those whose settling exceeds the tolerance go
    # again with the settle time doubled (NaN compares False: a collided run is not repeated) until the next
    # doubling would pass the limit.
    keys = [(e, j) for e in range(len(envs)) for j in range(w.size)]
    settles = dict.fromkeys(keys, settle_time)
    runs: dict[tuple[int, int], dict[str, Any]] = {}
    pending = keys
    while pending:
        measured = measure([(envs[e], float(w[j]), settles[e, j]) for e, j in pending], policy, amplitude, n_periods,
                           extra, seed, label)
        again = []
        for key, run in zip(pending, measured):
            runs[key] = {**run, "settle_time": settles[key]}
            if run["settling"] > settle_tolerance and 2 * max(settles[key], 1.0) <= limit:
                settles[key] = 2 * max(settles[key], 1.0)
                again.append(key)
        pending = again
    return [_response(w, [runs[e, j] for j in range(w.size)], amplitude, n_periods, settle_tolerance, label)
            for e in range(len(envs))]


def _response(w: np.ndarray, runs: list[dict[str, Any]], amplitude: float, n_periods: int, settle_tolerance: float,
              label: str) -> FrequencyResponse:
    a_amp = np.stack([r["a_amp"] for r in runs])
    u_amp = np.stack([r["u_amp"] for r in runs])
    m = a_amp.shape[1]
    column = lambda key, dtype=float: np.asarray([r[key] for r in runs], dtype=dtype)  # noqa: E731
    return FrequencyResponse(
        omegas=w, pairs=tuple((i - 1, i) for i in range(2, m + 1)),
        a_ratio=_ratios(a_amp, DEFAULT_NOISE_FLOORS["a"]), u_ratio=_ratios(u_amp, DEFAULT_NOISE_FLOORS["u"]),
        a_amplitude=a_amp, u_amplitude=u_amp, a_phase=np.stack([r["a_ph"] for r in runs]),
        u_phase=np.stack([r["u_ph"] for r in runs]), settling=column("settling"), saturation=column("saturation"),
        collided=column("collided", bool), tau=runs[0]["tau"], h=runs[0]["h"], settle_time=column("settle_time"),
        amplitude=amplitude, dt=runs[0]["dt"], n_periods=int(n_periods), settle_tolerance=settle_tolerance, label=label,
    )


def _overrides(omega: float, amplitude: float, settle_time: float, n_periods: int) -> dict[str, Any]:
    """The env arguments of the run at ``omega``: the sinusoid, and settle_time + n_periods periods."""
    period = 2 * math.pi / omega
    return {"scenario": "sinusoid", "duration": settle_time + n_periods * period,
            "scenario_params": {"amplitude": amplitude, "frequency": omega / (2 * math.pi), "start": 0.0}}


Run = tuple[EnvSpec, float, float]  # (env, omega [rad/s], settle time [s])


def _measure_each(runs: Sequence[Run], policy: Policy, amplitude: float, n_periods: int, extra: dict[str, Any],
                  seed: int, label: str) -> list[dict[str, Any]]:
    """One env per run (any ``env``): :func:`_analyse` of each."""
    out = []
    for env, omega, settle in runs:
        overrides = _overrides(omega, amplitude, settle, n_periods)
        run_env = _make_env(env, {**overrides, **extra})
        try:
            traj = rollout(run_env, policy, seed=seed, label=label)
        finally:
            run_env.close()
        out.append(_analyse(traj, omega, overrides["duration"], n_periods))
    return out


#: rows of one sweep batch at most: a batch records every row for as many steps as its longest run, and
#: the low frequencies run long (4 periods at 0.01 rad/s are 2,500 s)
MAX_BATCH_ROWS = 64


def _measure_batch(runs: Sequence[Run], policy: Policy, amplitude: float, n_periods: int, extra: dict[str, Any],
                   seed: int, label: str) -> list[dict[str, Any]]:
    """The runs (mapping envs) as rows of batches, those whose envs share the settings of one batch
    (:data:`platoon_gym.config.ROW_SHARED`) together: :func:`_analyse` of each row's episode, which equals the
    single env's run (:func:`platoon_gym.batch_rollout.batch_rollout`)."""
    # each row: the env's arguments with the run's (extra, the dt, as in the single env's {**env, **overrides})
    rows = [{**env, **_overrides(omega, amplitude, settle, n_periods), **extra} for env, omega, settle in runs]
    groups: dict[tuple, list[int]] = {}
    for i, kwargs in enumerate(rows):
        groups.setdefault(env_config(kwargs).shared(), []).append(i)
    out: list[dict[str, Any]] = [{} for _ in runs]
    for shared, members in groups.items():
        for start in range(0, len(members), MAX_BATCH_ROWS):
            batch = members[start : start + MAX_BATCH_ROWS]
            result = batch_rollout(policy, per_env_kwargs=[rows[i] for i in batch], seeds=[seed] * len(batch),
                                   label=label, **dict(zip(ROW_SHARED, shared)))
            for k, i in enumerate(batch):
                out[i] = _analyse(result.episode(k), runs[i][1], rows[i]["duration"], n_periods)
    return out


def _analyse(traj: Trajectory, omega: float, duration: float, n_periods: int) -> dict[str, Any]:
    """One run at one frequency: fitted amplitudes and phases (NaN after a collision) and diagnostics."""
    period = 2 * math.pi / omega
    m = traj.n_trucks
    out: dict[str, Any] = {"tau": np.asarray(traj.parameters["tau"]), "h": np.asarray(traj.parameters["h"]),
                           "dt": float(traj.dt), "collided": bool(np.asarray(traj.terminated)),
                           "saturation": float(np.max(saturation_fraction(traj)[1:], initial=0.0))}
    # window: the last n_periods whole periods of the run (it ends at t_K >= duration)
    t_state = np.asarray(traj.time, dtype=float)
    t_input = t_state[:-1] + traj.dt / 2
    t_end = float(t_state[-1])
    in_state = t_state >= t_end - n_periods * period - 1e-9
    in_input = t_input >= t_end - n_periods * period
    if out["collided"] or t_end < duration - traj.dt or in_input.sum() < 3:
        nan = np.full(m, np.nan)
        return {**out, "a_amp": nan, "u_amp": nan, "a_ph": nan, "u_ph": nan, "settling": np.nan}
    a = np.asarray(traj.acceleration, dtype=float)
    u = np.asarray(traj.u_commanded, dtype=float)
    a_amp, a_ph = fit_sinusoid(t_state[in_state], a[in_state], omega)
    u_amp, u_ph = fit_sinusoid(t_input[in_input], u[in_input], omega)
    settling = _settling(t_state[in_state], a[in_state], t_input[in_input], u[in_input], omega, period, n_periods)
    return {**out, "a_amp": a_amp, "u_amp": u_amp, "a_ph": a_ph, "u_ph": u_ph, "settling": settling}


def _settling(t_a: np.ndarray, a: np.ndarray, t_u: np.ndarray, u: np.ndarray, omega: float, period: float,
              n_periods: int) -> float:
    """Largest relative change of the fitted amplitudes (a and u, every truck) between
    the first and the last n_periods // 2 periods of the window; NaN if n_periods < 2."""
    half = n_periods // 2
    if half < 1:
        return float("nan")
    worst = 0.0
    for t, x, floor in ((t_a, a, DEFAULT_NOISE_FLOORS["a"]), (t_u, u, DEFAULT_NOISE_FLOORS["u"])):
        early = t < t[0] + half * period - 1e-9
        late = t >= t[-1] - half * period + 1e-9
        if early.sum() < 3 or late.sum() < 3:
            return float("nan")
        first, _ = fit_sinusoid(t[early], x[early], omega)
        last, _ = fit_sinusoid(t[late], x[late], omega)
        scale = np.maximum(np.maximum(first, last), floor)
        worst = max(worst, float(np.max(np.abs(first - last) / scale)))
    return worst
