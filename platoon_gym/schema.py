"""The declarations the rest of platoon_gym derives from.

Each concept is declared once here:

* :data:`TRUCK_PARAMETERS`: every per-truck parameter, with its unit, its
  allowed range and the reason for it, and its default. Validation
  (:mod:`platoon_gym.params`), the parameter rows of the batch and the
  compiled step's indices, ``info`` and the trajectory record read this tuple.
* :data:`STATE_FIELDS`: the per-truck quantities an episode records. A
  *sample* is taken at every control instant; an *input* is held over the
  period that follows it.
* :data:`MEASURED` and :data:`RECEIVED`: what a follower measures with its
  own sensors, and what its predecessor broadcasts by V2V
  (:mod:`platoon_gym.comm` decides what arrives).
* :data:`OBSERVATION_COLUMNS`: the observation, one column per entry, each
  naming where its value comes from and the offset and scale a learned policy
  subtracts and divides by (:mod:`platoon_gym.train.policies`).

Adding an observation column is one line here (and a version bump of the
registered ids); the compiled step writes columns by looping over this table.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from typing import Any


@dataclasses.dataclass(frozen=True)
class Bounds:
    """An interval of allowed values, open or closed at either end."""

    low: float
    high: float
    low_inclusive: bool = True
    high_inclusive: bool = True

    def contains(self, value: float) -> bool:
        above = value >= self.low if self.low_inclusive else value > self.low
        below = value <= self.high if self.high_inclusive else value < self.high
        return bool(math.isfinite(value) and above and below)

    def describe(self, unit: str = "") -> str:
        left, right = "[" if self.low_inclusive else "(", "]" if self.high_inclusive else ")"
        return f"a finite number in {left}{self.low:g}, {self.high:g}{right}" + (f" [{unit}]" if unit else "")


def check_number(name: str, value: Any, bounds: Bounds, unit: str = "") -> float:
    """``value`` as a float, or a ValueError naming ``name`` and the allowed range."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise ValueError(f"{name} must be {bounds.describe(unit)}, got {value!r} ({type(value).__name__})")
    try:
        number = float(value)
    except OverflowError:  # an int beyond float's range, e.g. 10**400
        raise ValueError(f"{name} must be {bounds.describe(unit)}, got an integer beyond the range of a float") from None
    if not bounds.contains(number):
        raise ValueError(f"{name} must be {bounds.describe(unit)}, got {value!r}")
    return number


POSITIVE = Bounds(0.0, math.inf, low_inclusive=False, high_inclusive=False)


def check_positive(**values: Any) -> None:
    """Each value a finite number > 0, or a ValueError naming it."""
    for name, value in values.items():
        check_number(name, value, POSITIVE)


@dataclasses.dataclass(frozen=True)
class TruckParameter:
    """A per-truck parameter: a scalar for all trucks or one value per truck, leader first."""

    name: str
    unit: str
    description: str
    bounds: Bounds
    #: None: derived from another parameter (u_min defaults to -u_max)
    default: float | None
    #: why the bounds are what they are
    reason: str

    def check(self, value: Any, where: str | None = None) -> float:
        return check_number(where or self.name, value, self.bounds, self.unit)


#: [m/s^2] the smallest |input limit|: no truck drives or brakes at less.
INPUT_LIMIT_MIN = 1e-3
TRUCK_PARAMETERS: tuple[TruckParameter, ...] = (
    TruckParameter(
        "tau", "s", "driveline time constant tau_i: a relaxes to the applied input as exp(-t/tau)",
        Bounds(0.05, 100.0), 1.0,
        "the exact step of a follower needs no lower bound, but any truck can be the leader, whose default "
        "gains (18) grow as h/tau: below 50 ms (no truck's driveline) they make the leader's loop so stiff "
        "that one control period overflows it",
    ),
    TruckParameter(
        "h", "s", "time headway h_i of the spacing policy d_r = r + h V (also the CACC's filter constant)",
        Bounds(0.05, 10.0), 0.5,
        "no platoon follows at under 50 ms (trials use 0.3-1.5 s, docs/parameters.md); h_1 is the time "
        "constant of the leader's controller, which a smaller one makes numerically stiff",
    ),
    TruckParameter("r", "m", "standstill distance r_i", Bounds(0.0, 100.0), 2.5,
                   "a gap kept at standstill; the default is SUMO's minGap"),
    TruckParameter("L", "m", "truck length L_i (the leader's is unused)", Bounds(0.0, 50.0), 16.5,
                   "the default is the EU maximum for an articulated truck (Directive 96/53/EC)"),
    TruckParameter("u_min", "m/s^2", "lower input limit (braking); default -u_max",
                   Bounds(-1000.0, -INPUT_LIMIT_MIN), None,
                   "braking must be possible, by at least 1 mm/s^2: the normalised action of a demand is u / |u_min|, "
                   "which a smaller (e.g. subnormal) limit overflows; a limit far beyond any brake stands for "
                   "'unlimited' (the thesis's unsaturated case), and 1000 m/s^2 keeps every recorded demand finite"),
    TruckParameter("u_max", "m/s^2", "upper input limit (driving)", Bounds(INPUT_LIMIT_MIN, 1000.0), 5.0,
                   "driving must be possible, by at least 1 mm/s^2 (below it the normalised action u / u_max of a "
                   "finite demand overflows); 1000 m/s^2 bounds 'unlimited' so every recorded demand stays finite"),
    # The link from truck i - 1 to truck i is truck i's (the leader's values are unused), and
    # travels with it when trucks are reordered: its radio, antenna and mounting.
    TruckParameter("v2v_delay", "s", "latency D_i of the messages truck i receives (platoon_gym.comm)",
                   Bounds(0.0, 10.0), 0.0,
                   "a message cannot arrive before it is sent; 10 s is 100 beacons at 10 Hz, far beyond any "
                   "link a platoon could still use (3GPP asks for 10-25 ms)"),
    TruckParameter("v2v_loss", "-", "long-run fraction of the messages to truck i that are lost",
                   Bounds(0.0, 1.0), 0.0, "a probability"),
    TruckParameter("v2v_burst_length", "messages", "mean length of a run of lost messages (v2v_loss_model="
                   "'gilbert_elliott'; unused by 'bernoulli')", Bounds(1.0, 1e6), 1.0,
                   "a burst holds at least one message; 1e6 beacons (a day at 10 Hz) stands for 'never recovers'"),
)
TRUCK_PARAMETER_NAMES: tuple[str, ...] = tuple(p.name for p in TRUCK_PARAMETERS)
TRUCK_PARAMETER: dict[str, TruckParameter] = {p.name: p for p in TRUCK_PARAMETERS}
#: The links' parameters, the last TRUCK_PARAMETERS. Only a reset reads them (platoon_gym.comm
#: derives the memory rows the step uses), so a batch whose every row gets the same values
#: holds them once instead of as rows of its parameter block (:func:`truck_parameter_rows`).
LINK_PARAMETER_NAMES: tuple[str, ...] = ("v2v_delay", "v2v_loss", "v2v_burst_length")
assert TRUCK_PARAMETER_NAMES[-len(LINK_PARAMETER_NAMES):] == LINK_PARAMETER_NAMES


def truck_parameter_rows(link_rows: bool) -> int:
    """How many leading TRUCK_PARAMETERS the parameter block of a batch holds: all of them
    where its rows' links can differ (``link_rows``), else all but the links'."""
    return len(TRUCK_PARAMETERS) - (0 if link_rows else len(LINK_PARAMETER_NAMES))


@dataclasses.dataclass(frozen=True)
class StateField:
    """A per-truck quantity recorded at every step (``info`` and :class:`~platoon_gym.trajectory.Trajectory`)."""

    name: str
    unit: str
    description: str
    #: "sample": the value at each control instant t_k; "input": held over [t_k, t_k + dt)
    kind: str


STATE_FIELDS: tuple[StateField, ...] = (
    StateField("position", "m", "s_i; the leader starts at 0", "sample"),
    StateField("gap", "m", "d_i = s_{i-1} - s_i - L_i; the leader's is +inf", "sample"),
    StateField("spacing_error", "m", "e_i = d_i - (r_i + h_i V_i); the leader's is 0", "sample"),
    StateField("speed", "m/s", "V_i, absolute", "sample"),
    StateField("acceleration", "m/s^2", "a_i", "sample"),
    StateField("u_commanded", "m/s^2", "the commanded input; the leader's: its controller output u_1", "input"),
    StateField("u_applied", "m/s^2", "the input that drove the driveline: f_i(u) = clip(u, u_min, u_max)", "input"),
)
STATE_FIELD_NAMES: tuple[str, ...] = tuple(f.name for f in STATE_FIELDS)
SAMPLED_FIELDS: tuple[str, ...] = tuple(f.name for f in STATE_FIELDS if f.kind == "sample")
INPUT_FIELDS: tuple[str, ...] = tuple(f.name for f in STATE_FIELDS if f.kind == "input")

#: What a follower's sensors measure with noise (``sensor_noise``: a standard deviation per
#: quantity, in its unit); the spacing error it observes follows from the noisy gap and speed.
NOISY_MEASUREMENTS: tuple[str, ...] = ("gap", "relative_speed", "speed", "acceleration")
SENSOR_NOISE_UNITS: dict[str, str] = {"gap": "m", "relative_speed": "m/s", "speed": "m/s", "acceleration": "m/s^2"}
#: A sensor noise std beyond this (in the quantity's unit) is no sensor.
SENSOR_NOISE_BOUNDS = Bounds(0.0, 1000.0)
#: How lost messages are drawn (platoon_gym.comm): each independently, or in bursts.
LOSS_MODELS: tuple[str, ...] = ("bernoulli", "gilbert_elliott")

#: Per-platoon quantities stored beside the per-truck state, in this order.
PLATOON_FIELDS: tuple[str, ...] = (
    "leader_command",  # [m/s^2] the leader's controller output u_1 now
    "v_ref",  # [m/s] the leader's reference speed V0
    "disturbance",  # [m/s^2] w at the middle of the last step
    "leader_k1", "leader_k2", "leader_k3",  # the gains of the leader's controller
    "loss_model",  # the index of the row's v2v_loss_model in LOSS_MODELS
    *(f"noise_{name}" for name in NOISY_MEASUREMENTS),  # the sensor noise std of each, in its unit
)

#: What a follower measures itself (radar and its own sensors), in this order.
MEASURED: tuple[str, ...] = ("gap", "spacing_error", "relative_speed", "speed", "acceleration")
#: What a follower holds about its predecessor by V2V (see platoon_gym.comm), in this order:
#: the predecessor's acceleration and latest command, its driveline lag and braking limit
#: (what a model-based controller needs to predict it), and the age of the message [s].
RECEIVED: tuple[str, ...] = ("acceleration", "command", "tau", "u_min", "age")
#: The part of a message that changes from step to step (the rest is the sender's constants).
SENT: tuple[str, ...] = ("acceleration", "command")

#: Rows of the ``memory`` block of a batch (platoon_gym.batch): what the step keeps per truck
#: besides the state fields, in two groups. A batch holds the second only where its configs
#: can use it (:func:`memory_rows`), so an ideal platoon keeps two rows, not ten.
#:
#: * every batch: the acceleration at the start of the last step (the jerk term), and
#:   1 - exp(-dt/tau), from which the exact step's coefficients follow;
#: * links that delay or lose (platoon_gym.comm): each receiving truck's delay in periods and
#:   its link's transition probabilities, the message it holds and its age [periods], the
#:   state of its link (1: in a loss burst) and whether this step's message arrived. What
#:   each truck sent is in the batch's message history.
#:
#: The sensors' errors are drawn and read within one row's observation (platoon_gym.kernel.observe),
#: so they live in a scratch array of that call, not here: as four rows of this block, they were
#: written to memory and read back every step.
#: The rows derived from the parameters live here, not beside them in ``trucks``: the
#: parameter block is handed out in infos and copied when a reset changes it, these never are.
MEMORY_EVERY_BATCH: tuple[str, ...] = ("acceleration_before", "one_minus_decay")
MEMORY_LINKS: tuple[str, ...] = ("delay_steps", "p_good_to_bad", "p_bad_to_good", *(f"held_{name}" for name in SENT),
                                 "held_age", "link_bad", "delivered")
MEMORY_ROWS: tuple[str, ...] = MEMORY_EVERY_BATCH + MEMORY_LINKS


def memory_rows(links: bool) -> int:
    """How many leading MEMORY_ROWS a batch holds: all where some link can delay or lose."""
    return len(MEMORY_ROWS) if links else len(MEMORY_EVERY_BATCH)


#: Where an observation column's value comes from.
SOURCES = ("measured", "received", "own", "parameter")


@dataclasses.dataclass(frozen=True)
class ObservationColumn:
    """One column of the observation's last axis."""

    name: str
    unit: str
    description: str
    #: "measured" (a name in MEASURED), "received" (a name in RECEIVED), "own" (a
    #: STATE_FIELDS name of the follower itself) or "parameter" (a TRUCK_PARAMETERS name)
    source: str
    field: str
    #: a learned policy sees (value - offset) / scale (typical value and spread)
    offset: float
    scale: float


OBSERVATION_COLUMNS: tuple[ObservationColumn, ...] = (
    ObservationColumn("gap", "m", "d_i = s_{i-1} - s_i - L_i", "measured", "gap", 12.5, 10.0),
    ObservationColumn("spacing_error", "m", "e_i = d_i - (r_i + h_i V_i)", "measured", "spacing_error", 0.0, 0.5),
    ObservationColumn("relative_speed", "m/s", "V_{i-1} - V_i", "measured", "relative_speed", 0.0, 1.0),
    ObservationColumn("speed", "m/s", "V_i (absolute)", "measured", "speed", 20.0, 5.0),
    ObservationColumn("acceleration", "m/s^2", "a_i", "measured", "acceleration", 0.0, 1.0),
    ObservationColumn("last_command", "m/s^2", "own command over the previous period", "own", "u_commanded", 0.0, 2.0),
    ObservationColumn("predecessor_acceleration", "m/s^2", "a_{i-1}, by V2V", "received", "acceleration", 0.0, 1.0),
    ObservationColumn("predecessor_command", "m/s^2", "u_{i-1}, by V2V (platoon_gym.comm says which)", "received",
                      "command", 0.0, 2.0),
    ObservationColumn("tau", "s", "own driveline time constant", "parameter", "tau", 0.8, 0.4),
    ObservationColumn("h", "s", "own time headway", "parameter", "h", 0.5, 0.25),
    ObservationColumn("u_min", "m/s^2", "own lower input limit (negative)", "parameter", "u_min", -4.0, 2.0),
    ObservationColumn("u_max", "m/s^2", "own upper input limit (positive)", "parameter", "u_max", 2.0, 2.0),
    ObservationColumn("predecessor_tau", "s", "tau_{i-1}, by V2V", "received", "tau", 0.8, 0.4),
    ObservationColumn("predecessor_u_min", "m/s^2", "u_min,i-1 (its braking limit), by V2V", "received", "u_min",
                      -4.0, 2.0),
    ObservationColumn("message_age", "s", "how old the predecessor's message is (0: ideal V2V)", "received", "age",
                      0.0, 0.2),
)
OBSERVATION_NAMES: tuple[str, ...] = tuple(c.name for c in OBSERVATION_COLUMNS)
N_OBSERVATION_COLUMNS: int = len(OBSERVATION_COLUMNS)

_FIELDS_OF_SOURCE: dict[str, tuple[str, ...]] = {
    "measured": MEASURED, "received": RECEIVED, "own": STATE_FIELD_NAMES,
    # not the links': a batch may hold those once, outside its parameter block (truck_parameter_rows)
    "parameter": TRUCK_PARAMETER_NAMES[: truck_parameter_rows(False)],
}


def column_index(name: str) -> int:
    """The position of a named column on the observation's last axis."""
    try:
        return OBSERVATION_NAMES.index(name)
    except ValueError:
        raise KeyError(f"unknown observation column {name!r}; columns: {', '.join(OBSERVATION_NAMES)}") from None


def source_table() -> tuple[tuple[int, ...], tuple[int, ...]]:
    """(source code, field index within that source) per column, for the compiled step."""
    for c in OBSERVATION_COLUMNS:
        if c.source not in SOURCES or c.field not in _FIELDS_OF_SOURCE[c.source]:
            raise ValueError(f"observation column {c.name!r}: source {c.source!r} has no field {c.field!r}")
    return (tuple(SOURCES.index(c.source) for c in OBSERVATION_COLUMNS),
            tuple(_FIELDS_OF_SOURCE[c.source].index(c.field) for c in OBSERVATION_COLUMNS))
