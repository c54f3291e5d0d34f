"""Run metrics of a platoon rollout: spacing errors, string stability
(docs/model.md section 7), safety, saturation, effort, comfort and energy
(docs/energy.md).

Every function is pure and reads a :class:`~platoon_gym.trajectory.Trajectory`
(or raw arrays laid out like one: time axis -2, trucks axis -1 with the leader
first, any leading batch axes), so a batched rollout gives one result per item.
Truck numbers in names and docstrings are 1-based as in docs/model.md; truck i
follows truck i - 1. Units are SI: m, s, m/s, m/s^2, m/s^3.

Norms over a run of K samples x_k spaced dt apart (T = K dt):

    peak:  ||x||_inf = max_k |x_k|
    l2:    ||x||_2   = sqrt(sum_k x_k^2 dt) = sqrt(T) * rms(x),  rms(x) = sqrt(mean_k x_k^2)

(rectangle rule; exact for zero-order-held inputs, and within an O(1/K)
endpoint term of the trapezoid rule for sampled states). All trucks of a run
share K and dt, so an l2 *ratio* equals the ratio of RMS values and dt cancels.

Undefined ratios: a ratio whose denominator is below a noise floor is NaN,
never 0 or inf; for the l2 norm the floor is compared with the denominator's
RMS, so every floor is in the signal's own units. The defaults (1e-6 m for e,
1e-6 m/s^2 for a and u) sit far from both sides: float64 round-off is ~1e-16
relative per operation and, accumulated over the 3000 steps of a 30 s run at
dt = 0.01 on ~600 m positions (gaps are differences of positions), stays below
~1e-9 m, while the smallest physical effects measured here, e.g. the O(dt)
spacing errors of trucks 3-4 under a sampled controller (~9e-3 m at dt = 0.1,
docs/model.md section 6), are millimetres. So a signal that is zero in exact
arithmetic (e_3, e_4 of the thesis case) never becomes a denominator.
"""

from __future__ import annotations

import dataclasses
from typing import Mapping, Sequence

import numpy as np

from platoon_gym.energy import DEFAULT_MODEL, EnergyModel, energy_saving, fuel_litres_per_100km, tractive_energy
from platoon_gym.schema import INPUT_FIELDS, SAMPLED_FIELDS
from platoon_gym.trajectory import PER_STEP_FIELDS, Trajectory

NORMS = ("peak", "l2")
QUANTITIES = ("e", "a", "u")
#: default noise floors: e [m], a [m/s^2], u [m/s^2] (see the module docstring)
DEFAULT_NOISE_FLOORS: dict[str, float] = {"e": 1e-6, "a": 1e-6, "u": 1e-6}
#: first follower i of the pairs (i - 1, i) per quantity (docs/model.md section 7):
#: e_2 is driven by the leader's disturbance itself, so e pairs start at (2, 3);
#: the leader's u_1 is its speed controller's output, which leaves out the
#: disturbance w that also drives it, so u_2/u_1 compares a follower's whole
#: demand with part of the leader's (the thesis case has u_2 > u_1 while every
#: follower pair shrinks): u pairs start at (2, 3) too. Pass first_pairs={"u": 2}
#: to include it.
FIRST_PAIR: dict[str, int] = {"e": 3, "a": 2, "u": 3}
SATURATION_RTOL = 1e-12
INPUT_SIGNALS = ("commanded", "applied")
# array fields of a Trajectory: 0 = states (..., K + 1, m), 1 = inputs (..., K, m), 2 = per step (..., K)
_FIELD_GROUPS = {**{name: 0 for name in SAMPLED_FIELDS}, **{name: 1 for name in INPUT_FIELDS},
                 **{name: 2 for name in PER_STEP_FIELDS}}


def _time_array(x: np.ndarray, name: str) -> np.ndarray:
    arr = np.asarray(x, dtype=float)
    if arr.ndim < 2:
        raise ValueError(f"{name} must have shape (..., time, trucks), got shape {arr.shape}")
    if arr.shape[-2] < 1 or arr.shape[-1] < 1:
        raise ValueError(f"{name} is empty (shape {arr.shape}): need at least one sample and one truck")
    return arr


def _check_floor(value: float, name: str) -> float:
    value = float(value)
    if not (np.isfinite(value) and value > 0.0):
        raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
    return value


def peak(x: np.ndarray) -> np.ndarray:
    """max_k |x_k| over time (axis -2), per truck: shape (..., m), units of x."""
    return np.max(np.abs(_time_array(x, "x")), axis=-2)


def rms(x: np.ndarray) -> np.ndarray:
    """sqrt(mean_k x_k^2) over time (axis -2), per truck: shape (..., m), units of x."""
    return np.sqrt(np.mean(np.square(_time_array(x, "x")), axis=-2))


def _size(x: np.ndarray, norm: str) -> np.ndarray:
    if norm not in NORMS:
        raise ValueError(f"norm must be one of {NORMS}, got {norm!r}")
    return peak(x) if norm == "peak" else rms(x)


def pair_ratios(x: np.ndarray, norm: str = "peak", noise_floor: float = 1e-6, first_pair: int = 2) -> np.ndarray:
    """||x_i|| / ||x_{i-1}|| for the follower pairs (i - 1, i), i = first_pair..m.

    Args:
        x: (..., time, m) signal, leader first (e, a or u).
        norm: "peak" (inf-norm) or "l2" (energy, see the module docstring).
        noise_floor: the ratio is NaN (undefined) where the denominator's peak
            (norm "peak") or RMS (norm "l2") is below this, in x's units.
        first_pair: 1-based number i of the follower of the first pair (the
            defaults of :data:`FIRST_PAIR`: 3 for the spacing error e and the
            input u, 2 for the acceleration a).

    Returns:
        (..., m - first_pair + 1) ratios, pair (i - 1, i) at index i - first_pair
        (empty when first_pair > m).
    """
    floor = _check_floor(noise_floor, "noise_floor")
    if isinstance(first_pair, bool) or not isinstance(first_pair, (int, np.integer)) or first_pair < 2:
        raise ValueError(f"first_pair must be an integer >= 2 (the follower of pair (1, 2)), got {first_pair!r}")
    size = _size(x, norm)
    m = size.shape[-1]
    return _guarded_ratio(size[..., first_pair - 1 :], size[..., min(first_pair - 2, m) : m - 1], floor)


def _guarded_ratio(numerator: np.ndarray, denominator: np.ndarray, floor: float) -> np.ndarray:
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(denominator >= floor, numerator / denominator, np.nan)


def head_to_tail_ratio(x: np.ndarray, norm: str = "peak", noise_floor: float = 1e-6) -> np.ndarray:
    """||x_m|| / ||x_2||: last follower over the first follower (truck 2), for
    e, a and u alike; NaN where ||x_2|| is below noise_floor (peak or RMS as in
    :func:`pair_ratios`). Shape (...,); it is 1 (or NaN) for a two-truck platoon."""
    floor = _check_floor(noise_floor, "noise_floor")
    size = _size(x, norm)
    if size.shape[-1] < 2:
        raise ValueError(f"x must hold at least two trucks (a follower), got {size.shape[-1]}")
    return _guarded_ratio(size[..., -1], size[..., 1], floor)


def _check_trajectory(traj: Trajectory) -> tuple[int, int, tuple[int, ...]]:
    """Validate shapes; return (K, m, batch shape)."""
    if not isinstance(traj, Trajectory):
        raise ValueError(f"traj must be a Trajectory, got {type(traj).__name__}")
    time = np.asarray(traj.time)
    if time.ndim != 1 or time.size < 2:
        raise ValueError(f"traj.time must be 1-D with at least 2 samples (one control period), got shape {time.shape}")
    if not (np.isfinite(traj.dt) and traj.dt > 0):
        raise ValueError(f"traj.dt must be a finite number > 0, got {traj.dt!r}")
    k, gap = time.size - 1, np.asarray(traj.gap)
    if gap.ndim < 2 or gap.shape[-1] < 1:
        raise ValueError(f"traj.gap must have shape (..., K + 1, m) with m >= 1, got {gap.shape}")
    m, batch = gap.shape[-1], gap.shape[:-2]
    item_shapes = ((k + 1, m), (k, m), (k,))
    for name, group in _FIELD_GROUPS.items():
        shape = batch + item_shapes[group]
        got = np.shape(getattr(traj, name))
        if got != shape:
            raise ValueError(f"traj.{name} has shape {got}, expected {shape} (K = {k}, m = {m}, batch {batch})")
    return k, m, batch


def _check_unbatched(traj: Trajectory, what: str) -> int:
    _, m, batch = _check_trajectory(traj)
    if batch:
        raise ValueError(f"{what} takes one episode; traj is batched {batch}: use select_episode(traj, index)")
    return m


def select_episode(traj: Trajectory, index: int | tuple[int, ...]) -> Trajectory:
    """One item of a batched trajectory (index over the leading batch axes)."""
    _, _, batch = _check_trajectory(traj)
    idx = index if isinstance(index, tuple) else (index,)
    if not batch or len(idx) != len(batch):
        raise ValueError(f"index must address the batch shape {batch} of traj, got {index!r}")

    def pick(value: np.ndarray, item_ndim: int) -> np.ndarray:
        value = np.asarray(value)
        return value[idx] if value.ndim == len(batch) + item_ndim else value

    fields = {name: pick(getattr(traj, name), 1 if group == 2 else 2) for name, group in _FIELD_GROUPS.items()}
    return dataclasses.replace(traj, **fields, terminated=pick(traj.terminated, 0),
                               parameters={key: pick(v, 1) for key, v in traj.parameters.items()})


def spacing_error_peak(traj: Trajectory) -> np.ndarray:
    """max_t |e_i(t)| [m] per truck, (..., m); the leader's entry is 0."""
    _check_trajectory(traj)
    return peak(traj.spacing_error)


def spacing_error_rms(traj: Trajectory) -> np.ndarray:
    """sqrt(mean_t e_i(t)^2) [m] per truck over the K + 1 samples, (..., m)."""
    _check_trajectory(traj)
    return rms(traj.spacing_error)


def minimum_gap(traj: Trajectory) -> np.ndarray:
    """min over followers i >= 2 and samples of the gap d_i [m], (...,); +inf without followers."""
    _check_trajectory(traj)
    return np.min(np.asarray(traj.gap, dtype=float)[..., 1:], axis=(-2, -1), initial=np.inf)


def collided(traj: Trajectory) -> np.ndarray:
    """Whether any follower's sampled gap d_i reached 0 or less, (...,) bool."""
    return minimum_gap(traj) <= 0.0


def saturation_fraction(traj: Trajectory, rtol: float = SATURATION_RTOL) -> np.ndarray:
    """Per truck, the fraction of the K control periods in which the input was
    saturated, (..., m) in [0, 1].

    A period counts when |u_applied - u_ref| > rtol * max(|u_ref|, 1 m/s^2),
    i.e. relative for |u| >= 1 m/s^2 and an absolute rtol m/s^2 below, so that
    round-off never counts. u_ref is u_commanded for the followers and
    u_commanded + w for the leader, whose driveline is driven by f_1(u_1 + w):
    the undisturbed leader demand is u_1 + w, so a disturbance alone is not
    saturation.
    """
    _check_floor(rtol, "rtol")
    _check_trajectory(traj)
    reference = np.array(traj.u_commanded, dtype=float)
    reference[..., 0] += np.asarray(traj.disturbance, dtype=float)
    difference = np.abs(np.asarray(traj.u_applied, dtype=float) - reference)
    saturated = difference > rtol * np.maximum(np.abs(reference), 1.0)
    return np.mean(saturated, axis=-2)


def control_effort(traj: Trajectory) -> np.ndarray:
    """sqrt(mean_k u_applied,k^2) [m/s^2] per truck over the K periods, (..., m)."""
    _check_trajectory(traj)
    return rms(traj.u_applied)


def jerk_rms(traj: Trajectory) -> np.ndarray:
    """RMS of the jerk estimate (a_{k+1} - a_k) / dt [m/s^3] per truck over the
    K periods, (..., m)."""
    _check_trajectory(traj)
    return rms(np.diff(np.asarray(traj.acceleration, dtype=float), axis=-2) / traj.dt)


@dataclasses.dataclass(frozen=True)
class StringStabilityVerdict:
    """Outcome of :func:`string_stability` for one episode.

    Attributes:
        stable: every defined ratio is <= 1 + tolerance. True also when no ratio
            is defined, with ``vacuous`` set (nothing propagated that could grow).
        vacuous: no ratio was defined (all denominators below their noise floors,
            or no pairs, e.g. a leader alone); then ``worst_ratio`` is NaN.
        tolerance: the slack allowed above 1.
        ratios: "e_peak", "e_l2", "a_peak", "a_l2", "u_peak", "u_l2" -> the pair
            ratios (NaN = undefined), in the order of ``pairs[key]``.
        pairs: same keys -> 1-based truck pairs (i - 1, i) of the ratios.
        worst_ratio: the largest defined ratio (NaN if vacuous).
        worst_quantity: its key, e.g. "a_peak" (None if vacuous).
        worst_pair: its pair (i - 1, i) (None if vacuous).
        n_defined, n_undefined: counts of defined and undefined ratios.
        undefined: (key, pair) of every undefined ratio.
        noise_floors: the floors used per quantity e, a, u.
        input_signal: which input gave u: "commanded" or "applied".
    """

    stable: bool
    vacuous: bool
    tolerance: float
    ratios: dict[str, np.ndarray]
    pairs: dict[str, tuple[tuple[int, int], ...]]
    worst_ratio: float
    worst_quantity: str | None
    worst_pair: tuple[int, int] | None
    n_defined: int
    n_undefined: int
    undefined: tuple[tuple[str, tuple[int, int]], ...]
    noise_floors: dict[str, float]
    input_signal: str


def _per_quantity(defaults: Mapping[str, float], given: Mapping[str, float] | None, name: str) -> dict[str, float]:
    out = dict(defaults)
    for key, value in (given or {}).items():
        if key not in QUANTITIES:
            raise ValueError(f"{name} keys must be among {QUANTITIES}, got {key!r}")
        out[key] = _check_floor(value, f"{name}[{key!r}]") if name == "noise_floors" else value
    return out


def _signals(traj: Trajectory, input_signal: str) -> dict[str, np.ndarray]:
    if input_signal not in INPUT_SIGNALS:
        raise ValueError(f"input_signal must be one of {INPUT_SIGNALS}, got {input_signal!r}")
    u = traj.u_commanded if input_signal == "commanded" else traj.u_applied
    return {"e": np.asarray(traj.spacing_error, float), "a": np.asarray(traj.acceleration, float),
            "u": np.asarray(u, float)}


def string_stability(traj: Trajectory, tolerance: float = 1e-3, noise_floors: Mapping[str, float] | None = None,
                     input_signal: str = "commanded", first_pairs: Mapping[str, int] | None = None,
                     ) -> StringStabilityVerdict:
    """String stability of one run (docs/model.md section 7): stable iff every
    defined pair ratio ||x_i|| / ||x_{i-1}||, peak and l2, for x = e and u
    (pairs i >= 3) and a (pairs i >= 2), is <= 1 + tolerance (see :data:`FIRST_PAIR`).

    Args:
        traj: one (unbatched) episode; e, a and u must be finite.
        tolerance: slack >= 0 above 1 (the default 1e-3 absorbs quadrature and
            sampling effects on ratios that tend to 1, e.g. |1/(h s + 1)| -> 1).
        noise_floors: overrides of :data:`DEFAULT_NOISE_FLOORS` by quantity.
        input_signal: "commanded" (default: the demand u_i, whose growth along
            the string is what saturation then has to absorb, docs/model.md section 5)
            or "applied" (after saturation; the leader's is then f_1(u_1 + w)).
        first_pairs: overrides of :data:`FIRST_PAIR` by quantity, e.g.
            {"u": 2} to put back the pair (1, 2), whose "input" u_1 is the
            leader's speed-controller output without w: in the thesis case peak
            u_2 = 0.648 > peak u_1 = 0.632 (docs/model.md section 6), so with that
            pair the run is not string stable in u.
    """
    m = _check_unbatched(traj, "string_stability")
    tolerance = float(tolerance)
    if not (np.isfinite(tolerance) and tolerance >= 0.0):
        raise ValueError(f"tolerance must be a finite number >= 0, got {tolerance!r}")
    floors = _per_quantity(DEFAULT_NOISE_FLOORS, noise_floors, "noise_floors")
    starts = _per_quantity(FIRST_PAIR, first_pairs, "first_pairs")  # values checked by pair_ratios
    signals = _signals(traj, input_signal)
    for quantity, values in signals.items():
        if not np.all(np.isfinite(values)):
            raise ValueError(f"traj holds non-finite values of {quantity}; its string stability is undefined")
    ratios: dict[str, np.ndarray] = {}
    pairs: dict[str, tuple[tuple[int, int], ...]] = {}
    worst, worst_key, worst_pair = -np.inf, None, None
    undefined: list[tuple[str, tuple[int, int]]] = []
    for quantity in QUANTITIES:
        for norm in NORMS:
            key = f"{quantity}_{norm}"
            ratios[key] = pair_ratios(signals[quantity], norm, floors[quantity], starts[quantity])
            pairs[key] = tuple((i - 1, i) for i in range(int(starts[quantity]), m + 1))
            for pair, ratio in zip(pairs[key], ratios[key]):
                if np.isnan(ratio):
                    undefined.append((key, pair))
                elif ratio > worst:
                    worst, worst_key, worst_pair = float(ratio), key, pair
    n_defined = sum(r.size for r in ratios.values()) - len(undefined)
    vacuous = n_defined == 0
    return StringStabilityVerdict(
        stable=bool(vacuous or worst <= 1.0 + tolerance), vacuous=vacuous, tolerance=tolerance,
        ratios=ratios, pairs=pairs, worst_ratio=float("nan") if vacuous else worst,
        worst_quantity=worst_key, worst_pair=worst_pair, n_defined=n_defined, n_undefined=len(undefined),
        undefined=tuple(undefined), noise_floors=floors, input_signal=input_signal,
    )


def _floats(values: Sequence[float] | np.ndarray) -> list[float]:
    return np.asarray(values, dtype=float).ravel().tolist()


def _mean_defined(values: np.ndarray) -> float:
    """Mean of the finite entries; NaN when there are none (no warning)."""
    finite = values[np.isfinite(values)]
    return float(np.mean(finite)) if finite.size else float("nan")


def episode_metrics(traj: Trajectory, tolerance: float = 1e-3, noise_floors: Mapping[str, float] | None = None,
                    input_signal: str = "commanded", first_pairs: Mapping[str, int] | None = None,
                    energy_model: EnergyModel = DEFAULT_MODEL,
                    ) -> dict[str, float | int | bool | str | list[float]]:
    """One flat summary of one episode for tables, CSV and JSON.

    Scalars are float (bool for verdicts, int for counts, str for the label and
    the worst ratio's key); per-truck and per-pair values are lists of float,
    undefined ratios NaN. "*_max" keys take the maximum over the followers
    (the trucks a policy drives; the leader's values stay in the per-truck lists); "ratio_<q>_<norm>" lists
    follow the pairs of :func:`string_stability`, e.g. (2, 3), (3, 4) for e;
    the arguments are those of :func:`string_stability`. Energy (docs/energy.md,
    :mod:`platoon_gym.energy` with ``energy_model``): "energy_kJ" (tractive, per
    truck), "fuel_l_per_100km" per truck and its mean over the trucks that moved,
    "energy_saving" per truck (against driving alone) and its mean over the followers.
    """
    m = _check_unbatched(traj, "episode_metrics")
    verdict = string_stability(traj, tolerance, noise_floors, input_signal, first_pairs)
    signals = _signals(traj, input_signal)
    e_peak, e_rms = spacing_error_peak(traj), spacing_error_rms(traj)
    saturation, effort, jerk = saturation_fraction(traj), control_effort(traj), jerk_rms(traj)
    out: dict[str, float | int | bool | str | list[float]] = {
        "label": traj.label, "n_trucks": m, "n_steps": int(traj.n_steps), "dt": float(traj.dt),
        "spacing_error_peak_max": float(np.max(e_peak[1:], initial=0.0)),
        "spacing_error_rms_max": float(np.max(e_rms[1:], initial=0.0)),
        "spacing_error_peak": _floats(e_peak), "spacing_error_rms": _floats(e_rms),
        "acceleration_peak": _floats(peak(signals["a"])), "input_peak": _floats(peak(signals["u"])),
    }
    for key, ratio in verdict.ratios.items():
        out[f"ratio_{key}"] = _floats(ratio)
    for quantity in QUANTITIES:
        for norm in NORMS:
            out[f"head_to_tail_{quantity}_{norm}"] = float(
                head_to_tail_ratio(signals[quantity], norm, verdict.noise_floors[quantity]) if m >= 2 else np.nan
            )
    out.update({
        "string_stable": verdict.stable, "string_stability_vacuous": verdict.vacuous,
        "worst_ratio": verdict.worst_ratio, "worst_ratio_quantity": verdict.worst_quantity or "",
        "worst_ratio_pair": list(verdict.worst_pair or ()), "n_undefined_ratios": verdict.n_undefined,
        "minimum_gap": float(minimum_gap(traj)), "collided": bool(collided(traj)),
        "terminated": bool(np.asarray(traj.terminated)),
        "saturation_fraction_max": float(np.max(saturation[1:], initial=0.0)), "saturation_fraction": _floats(saturation),
        "control_effort_max": float(np.max(effort[1:], initial=0.0)), "control_effort": _floats(effort),
        "jerk_rms_max": float(np.max(jerk[1:], initial=0.0)), "jerk_rms": _floats(jerk),
        "return": float(np.sum(np.asarray(traj.reward, dtype=float))),
    })
    out.update(energy_record(energy_arrays(traj, energy_model)))
    return out


def energy_arrays(traj: Trajectory, energy_model: EnergyModel = DEFAULT_MODEL) -> dict[str, np.ndarray]:
    """The per-truck energy values of :func:`episode_metrics`, (..., m), for one episode or a batch."""
    return {"energy_kJ": tractive_energy(traj, energy_model) / 1e3,
            "fuel_l_per_100km": fuel_litres_per_100km(traj, energy_model),
            "energy_saving": energy_saving(traj, energy_model)}


def energy_record(arrays: Mapping[str, np.ndarray], row: int | tuple[()] = ()) -> dict[str, float | list[float]]:
    """:func:`episode_metrics`' energy keys from :func:`energy_arrays` (of one ``row`` of a batch)."""
    fuel, saving = arrays["fuel_l_per_100km"][row], arrays["energy_saving"][row]
    return {"energy_kJ": _floats(arrays["energy_kJ"][row]),
            "fuel_l_per_100km": _floats(fuel), "fuel_l_per_100km_mean": _mean_defined(fuel),
            "energy_saving": _floats(saving), "energy_saving_followers_mean": _mean_defined(saving[1:])}
