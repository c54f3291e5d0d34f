"""The metrics of a batch of episodes: :func:`platoon_gym.metrics.episode_metrics` of every
episode, computed with the batched metric functions on the rows of the same length at once."""

from __future__ import annotations

import inspect
from typing import Any

import numpy as np

from platoon_gym.batch_rollout import BatchRollout
from platoon_gym.metrics import (DEFAULT_NOISE_FLOORS, FIRST_PAIR, NORMS, QUANTITIES, collided, control_effort,
                                  energy_arrays, energy_record, episode_metrics, head_to_tail_ratio, jerk_rms,
                                  minimum_gap, pair_ratios, peak, saturation_fraction, spacing_error_peak,
                                  spacing_error_rms)
from platoon_gym.schema import INPUT_FIELDS, SAMPLED_FIELDS
from platoon_gym.trajectory import PER_STEP_FIELDS, Trajectory


def batch_episode_metrics(result: BatchRollout) -> list[dict[str, Any] | None]:
    """:func:`platoon_gym.metrics.episode_metrics` of every episode of a batch, the same numbers computed
    with the batched metric functions on the rows that ran the same number of steps at once (one call per
    length instead of ~40 small ones per episode). None for an episode whose e, a or u is not finite
    (its own episode_metrics raises the error)."""
    t = result.trajectory
    out: list[dict[str, Any] | None] = [None] * len(result)
    lengths = np.asarray(result.lengths)
    for k in np.unique(lengths):
        rows = np.flatnonzero(lengths == k)
        k = int(k)
        sub = Trajectory(  # the rows of length k, cut as BatchRollout.episode cuts each of them
            time=t.time[: k + 1], **{f: getattr(t, f)[rows, : k + 1] for f in SAMPLED_FIELDS},
            **{f: getattr(t, f)[rows, :k] for f in (*INPUT_FIELDS, *PER_STEP_FIELDS)},
            terminated=np.asarray(t.terminated)[rows], parameters={n: v[rows] for n, v in t.parameters.items()},
            dt=t.dt, label=t.label)
        for i, record in zip(rows, _same_length_metrics(sub, k)):
            out[i] = record
    return out


#: episode_metrics' default string-stability tolerance, read from its signature so the two cannot part
STRING_STABILITY_TOLERANCE = inspect.signature(episode_metrics).parameters["tolerance"].default


def _same_length_metrics(traj: Trajectory, k: int) -> list[dict[str, Any] | None]:
    """episode_metrics (default arguments) of each row of a batch whose rows all ran ``k`` steps."""
    m = traj.gap.shape[-1]
    signals = {"e": np.asarray(traj.spacing_error, float), "a": np.asarray(traj.acceleration, float),
               "u": np.asarray(traj.u_commanded, float)}
    finite = np.logical_and.reduce([np.all(np.isfinite(x), axis=(-2, -1)) for x in signals.values()])
    ratios, pair_lists = {}, {}
    for quantity in QUANTITIES:
        for norm in NORMS:
            key = f"{quantity}_{norm}"
            ratios[key] = pair_ratios(signals[quantity], norm, DEFAULT_NOISE_FLOORS[quantity], FIRST_PAIR[quantity])
            pair_lists[key] = [(i - 1, i) for i in range(FIRST_PAIR[quantity], m + 1)]
    # string_stability's verdict: the first largest defined ratio in its order (quantity, norm, pair)
    keys = [key for key in ratios for _ in pair_lists[key]]
    pairs = [pair for key in ratios for pair in pair_lists[key]]
    every = np.concatenate([ratios[key] for key in ratios], axis=-1)
    undefined = np.isnan(every)
    n_undefined = undefined.sum(axis=-1)
    worst_index = np.argmax(np.where(undefined, -np.inf, every), axis=-1) if every.shape[-1] else None
    e_peak, e_rms = spacing_error_peak(traj), spacing_error_rms(traj)
    saturation, effort, jerk = saturation_fraction(traj), control_effort(traj), jerk_rms(traj)
    a_peak, u_peak = peak(signals["a"]), peak(signals["u"])
    tails = {f"head_to_tail_{q}_{norm}": head_to_tail_ratio(signals[q], norm, DEFAULT_NOISE_FLOORS[q]) if m >= 2
             else np.full(len(finite), np.nan) for q in QUANTITIES for norm in NORMS}
    gap, collision = minimum_gap(traj), collided(traj)
    returns = np.sum(np.asarray(traj.reward, dtype=float), axis=-1)
    energy = energy_arrays(traj)
    out: list[dict[str, Any] | None] = []
    for r in range(len(finite)):
        if not finite[r]:
            out.append(None)
            continue
        vacuous = every.shape[-1] == int(n_undefined[r])
        worst = float("nan") if vacuous else float(every[r, worst_index[r]])
        record: dict[str, Any] = {
            "label": traj.label, "n_trucks": m, "n_steps": k, "dt": float(traj.dt),
            "spacing_error_peak_max": float(np.max(e_peak[r, 1:], initial=0.0)),
            "spacing_error_rms_max": float(np.max(e_rms[r, 1:], initial=0.0)),
            "spacing_error_peak": e_peak[r].tolist(), "spacing_error_rms": e_rms[r].tolist(),
            "acceleration_peak": a_peak[r].tolist(), "input_peak": u_peak[r].tolist(),
        }
        record.update({f"ratio_{key}": ratio[r].tolist() for key, ratio in ratios.items()})
        record.update({key: float(tail[r]) for key, tail in tails.items()})
        record.update({
            "string_stable": bool(vacuous or worst <= 1.0 + STRING_STABILITY_TOLERANCE), "string_stability_vacuous":
            vacuous, "worst_ratio": worst, "worst_ratio_quantity": "" if vacuous else keys[worst_index[r]],
            "worst_ratio_pair": [] if vacuous else list(pairs[worst_index[r]]),
            "n_undefined_ratios": int(n_undefined[r]), "minimum_gap": float(gap[r]), "collided": bool(collision[r]),
            "terminated": bool(np.asarray(traj.terminated)[r]),
            "saturation_fraction_max": float(np.max(saturation[r, 1:], initial=0.0)),
            "saturation_fraction": saturation[r].tolist(),
            "control_effort_max": float(np.max(effort[r, 1:], initial=0.0)), "control_effort": effort[r].tolist(),
            "jerk_rms_max": float(np.max(jerk[r, 1:], initial=0.0)), "jerk_rms": jerk[r].tolist(),
            "return": float(returns[r]),
        })
        record.update(energy_record(energy, r))
        out.append(record)
    return out
