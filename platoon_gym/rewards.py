"""Reward terms, returned by name and weighted by config keys of the same names.

Each term is a non-positive number per step, averaged over the controlled
followers; the reward is sum(weight[name] * term[name]). ``info["rewards"]``
holds the unweighted terms, so a user can re-weight offline.

    spacing_error   -e_i^2                        [m^2]
    relative_speed  -(V_{i-1} - V_i)^2            [(m/s)^2]
    control_effort  -u_applied,i^2                [(m/s^2)^2]
    jerk            -((a_i(t+dt) - a_i(t))/dt)^2  [(m/s^3)^2]
    energy          -max(P_i, 0) dt / 1000        [kJ], weight 0 by default
    collision       -1 on the step a gap closes (the platoon's, not averaged)

``energy`` is the drive energy of the step, P_i the power at the wheels at the
step's end (V_i, a_i and both gaps, which take air drag off it) under the
default :class:`platoon_gym.energy.EnergyModel` (docs/energy.md): a rectangle
rule per step, where :func:`platoon_gym.energy.tractive_energy` integrates a
whole run by the trapezoid rule.
"""

from __future__ import annotations

import math
from typing import Mapping

from platoon_gym._jit import inline
from platoon_gym.energy import DEFAULT_MODEL, GRAVITY
from platoon_gym.schema import Bounds, check_number

#: Default weights. Spacing error dominates (the task); collision must outweigh
#: any run of per-step penalties so that crashing early never pays: a 30 s
#: episode at dt = 0.1 with a 2 m spacing error costs 300 * 4 = 1200.
DEFAULT_REWARD_WEIGHTS: dict[str, float] = {
    "spacing_error": 1.0,  # per m^2
    "relative_speed": 0.1,  # per (m/s)^2
    "control_effort": 0.01,  # per (m/s^2)^2
    "jerk": 0.001,  # per (m/s^3)^2
    "energy": 0.0,  # per kJ: off unless asked for (a 40 t truck cruising at 20 m/s uses ~110 kW, 11 kJ per 0.1 s)
    "collision": 2000.0,  # once, when a gap closes
}
REWARD_TERMS: tuple[str, ...] = tuple(DEFAULT_REWARD_WEIGHTS)
#: The terms each follower adds (:func:`follower_costs`), in this order (the rest of REWARD_TERMS: collision).
FOLLOWER_TERMS: tuple[str, ...] = REWARD_TERMS[:5]
#: The follower terms that are quadratic in the states and inputs: what a QP (the MPC, the
#: clairvoyant optimum, platoon_gym.qp) can optimise exactly.
QUADRATIC_TERMS: tuple[str, ...] = FOLLOWER_TERMS[:4]
# the default energy model's road load, as the compiled step's constants (a scalar model: one truck's values)
_MASS = float(DEFAULT_MODEL.mass)
_ROLLING = _MASS * GRAVITY * float(DEFAULT_MODEL.rolling_resistance)
_AIR = 0.5 * DEFAULT_MODEL.air_density * float(DEFAULT_MODEL.frontal_area) * float(DEFAULT_MODEL.drag_coefficient)
_C_AHEAD, _C_BEHIND, _GAP_SCALE = (DEFAULT_MODEL.drag_reduction_ahead, DEFAULT_MODEL.drag_reduction_behind,
                                   DEFAULT_MODEL.drag_gap_scale)
#: A weight above this would let one step's terms overflow float64 for finite states.
WEIGHT_BOUNDS = Bounds(0.0, 1e6)


def resolve_reward_weights(weights: Mapping[str, float] | None) -> dict[str, float]:
    """Defaults overridden by ``weights``; unknown names and bad values are rejected."""
    resolved = dict(DEFAULT_REWARD_WEIGHTS)
    if weights is not None and not isinstance(weights, Mapping):
        raise ValueError(f"reward_weights must be a dict {{term: weight}} with terms {', '.join(REWARD_TERMS)}, got {weights!r}")
    for name, value in (weights or {}).items():
        if name not in DEFAULT_REWARD_WEIGHTS:
            raise ValueError(f"reward_weights has unknown term {name!r}; terms: {', '.join(REWARD_TERMS)}")
        resolved[name] = check_number(f"reward_weights[{name!r}]", value, WEIGHT_BOUNDS)
    return resolved


@inline
def _reduction(c, gap):
    """One neighbour's share of platoon_gym.energy.drag_ratio: 1 - c g_s / (g_s + d), d >= 0 (NaN: alone)."""
    if not gap >= 0.0:
        gap = 0.0 if gap < 0.0 else math.inf
    return 1.0 - c * _GAP_SCALE / (_GAP_SCALE + gap)


@inline
def drive_energy_kj(speed, acceleration, gap_ahead, gap_behind, dt):
    """max(P, 0) dt / 1000 [kJ] for the default energy model: platoon_gym.energy.tractive_power."""
    drag = _reduction(_C_AHEAD, gap_ahead) * _reduction(_C_BEHIND, gap_behind)
    sign = 1.0 if speed > 0.0 else (-1.0 if speed < 0.0 else 0.0)
    power = (_MASS * acceleration + sign * (_ROLLING + _AIR * drag * speed * speed)) * speed
    return max(power, 0.0) * (dt / 1000.0)  # (one division per step, not per truck: see follower_costs)


@inline
def follower_costs(spacing_error, relative_speed, u_applied, acceleration_change, drive_energy, dt):
    """One follower's unweighted costs, the negatives of :data:`FOLLOWER_TERMS` in that order:
    (e^2, dV^2, u^2, jerk^2, drive energy [kJ]), as a tuple of floats; ``drive_energy`` is
    :func:`drive_energy_kj`'s (which the step computes for all followers of a platoon at once)."""
    # times 1 / dt, which the compiler computes once per step (a division per truck takes the
    # processor as long as a dozen other operations: four of them made the terms a third of the step)
    jerk = acceleration_change * (1.0 / dt)
    return (spacing_error * spacing_error, relative_speed * relative_speed, u_applied * u_applied, jerk * jerk,
            drive_energy)


#: The terms of no follower, to which :func:`less` subtracts each follower's costs.
NO_TERMS = (0.0,) * len(FOLLOWER_TERMS)


@inline
def less(terms, costs):
    """``terms`` minus ``costs``, term by term (tuples of :func:`follower_costs`' length). The
    step's sums are tuples so that they stay in registers: an array's would be stored and
    reloaded for every follower, since the compiler cannot tell them apart from the blocks
    the step writes."""
    return (terms[0] - costs[0], terms[1] - costs[1], terms[2] - costs[2], terms[3] - costs[3],
            terms[4] - costs[4])


if len(FOLLOWER_TERMS) != 5:  # pragma: no cover - a developer's reminder
    raise ImportError("rewards.follower_costs and rewards.less handle five follower terms: update them with FOLLOWER_TERMS")
