"""Platoon parameters: validated once here, trusted everywhere downstream.

A :class:`PlatoonConfig` describes a platoon as the user asks for it: per-truck
values (a scalar for all trucks or one per truck, leader first), optional
randomisation ranges drawn at every reset, and a tau ordering. The per-truck
parameters, their units, ranges and defaults are those of
:data:`platoon_gym.schema.TRUCK_PARAMETERS`. :func:`realise_rows` turns a
config into the concrete per-truck arrays of a batch of episodes, drawing from
each episode's own generator (the env's), so a batch of N equals N single
resets.

Defaults are the thesis's case (tau = 1 s, h = 0.5 s, V0 = 20 m/s), with a
truck length of 16.5 m and a standstill distance of 2.5 m (docs/parameters.md);
neither affects the error dynamics.
"""

from __future__ import annotations

import dataclasses
import numbers
import reprlib
from typing import Any, Mapping, NamedTuple, Sequence, Union

import numpy as np

from platoon_gym._jit import jit
from platoon_gym.draws import HANDLE_COLUMNS, generator_handles, random_into, shuffle
from platoon_gym.leader import LeaderGains, gains_matching, monic_polynomial_from_poles
from platoon_gym.schema import TRUCK_PARAMETER, TRUCK_PARAMETER_NAMES, TRUCK_PARAMETERS, Bounds, check_number

PerTruck = Union[float, Sequence[float], np.ndarray]

ORDERS = ("as_given", "ascending", "descending", "random")
ORDER_SCOPES = ("platoon", "followers")
LEADER_SATURATION_MODES = ("total", "controller", "none")
#: The parameters a reset can draw, in the order it draws them (the same seed draws the same numbers).
RANDOMIZABLE = TRUCK_PARAMETER_NAMES
#: A platoon of more trucks than this is not a platoon (and would make the
#: per-step cost unbounded).
N_TRUCKS_BOUNDS = Bounds(2, 1000)
V_REF_BOUNDS = Bounds(0.0, 70.0)  # [m/s], 252 km/h
#: Leader poles [rad/s]: stable, and no faster than this, beyond which the exact
#: transition's entries (k1/h grows as |p|^3) cancel to noise within one period.
POLE_MAGNITUDE_MAX = 50.0
#: ... and decaying at least this fast [rad/s] (real part <= -POLE_DECAY_MIN): a slower pole
#: settles in hours, not within any episode, and a tiny one (1e-300) underflows the leader's
#: integral gain k1 to 0, whose steady speed error is then a division by zero.
POLE_DECAY_MIN = 1e-3


def _per_truck(name: str, value: Any, n_trucks: int) -> np.ndarray:
    """Broadcast a scalar or check a per-truck sequence, then range-check every value."""
    parameter = TRUCK_PARAMETER[name]
    refusal = f"{name} must be a number or a sequence of {n_trucks} numbers, got {reprlib.repr(value)}"
    if isinstance(value, (str, bytes, Mapping)):
        raise ValueError(refusal)
    try:
        array = np.asarray(value)  # no cast yet: a cast to float would read "1.0" and True as numbers
    except (TypeError, ValueError):
        raise ValueError(refusal) from None
    if array.dtype.kind == "O" and all(isinstance(x, numbers.Real) and not isinstance(x, bool) for x in array.flat):
        try:
            array = array.astype(np.float64)  # e.g. Fractions, or numbers of mixed types
        except OverflowError:
            raise ValueError(f"{refusal}: beyond the range of a float; each value must be "
                             f"{parameter.bounds.describe(parameter.unit)}") from None
    if array.dtype.kind not in "iuf":  # bools, strings, complex, None
        raise ValueError(refusal)
    if (array.ndim and not isinstance(value, np.ndarray)  # a list: numpy reads [True, 1.0] as floats
            and any(isinstance(x, (bool, np.bool_)) for x in np.asarray(value, dtype=object).ravel())):
        raise ValueError(refusal)
    try:
        array = array.astype(np.float64)
    except OverflowError:  # an int beyond float's range, e.g. 10**400
        raise ValueError(f"{refusal}: beyond the range of a float; each value must be "
                         f"{parameter.bounds.describe(parameter.unit)}") from None
    if array.ndim == 0:
        array = np.full(n_trucks, float(array))
    elif array.ndim != 1 or array.size != n_trucks:
        raise ValueError(
            f"{name} has {array.size} values (shape {array.shape}) but n_trucks = {n_trucks}: "
            f"give one number for all trucks or exactly {n_trucks}, leader first"
        )
    for k, item in enumerate(array):
        if not parameter.bounds.contains(float(item)):
            where = name if np.ndim(value) == 0 else f"{name}[{k}]"
            raise ValueError(f"{where} must be {parameter.bounds.describe(parameter.unit)}, got {float(item)!r}")
    return array


def check_leader_poles(poles: Any) -> tuple[complex, ...]:
    """Three finite, stable poles (conjugate pairs) within POLE_MAGNITUDE_MAX, or a named error."""
    if isinstance(poles, (str, bytes)) or poles is None:
        raise ValueError(f"leader_poles must be a sequence of 3 numbers (complex ones in conjugate pairs), got {poles!r}")
    try:
        array = np.asarray(poles, dtype=complex).ravel()
    except (TypeError, ValueError, OverflowError):
        raise ValueError(f"leader_poles must be a sequence of 3 finite numbers, got {reprlib.repr(poles)}") from None
    if array.size != 3 or not np.all(np.isfinite(array)):
        raise ValueError(f"leader_poles must be 3 finite numbers, got {poles!r}")
    if not np.all(array.real <= -POLE_DECAY_MIN) or np.any(np.abs(array) > POLE_MAGNITUDE_MAX):
        raise ValueError(f"leader_poles must be stable, real part <= -{POLE_DECAY_MIN:g} rad/s, with "
                         f"|p| <= {POLE_MAGNITUDE_MAX:g} rad/s, got {poles!r}")
    monic_polynomial_from_poles(array, 3, what="leader_poles")  # conjugate pairs
    return tuple(complex(p) if p.imag else float(p.real) for p in array)


@dataclasses.dataclass(frozen=True)
class PlatoonParams:
    """Realised parameters of one episode's platoon, per truck, leader first.

    ``values`` maps every name of schema.TRUCK_PARAMETERS to its (n_trucks,)
    array, also readable as an attribute (``params.tau``)."""

    values: Mapping[str, np.ndarray]
    v_ref: float  # [m/s] reference speed V0 of the leader
    leader_gains: LeaderGains
    leader_saturation: str
    permutation: np.ndarray  # truck i of this episode is truck permutation[i] of the config

    def __getattr__(self, name: str) -> np.ndarray:
        if name != "values" and name in TRUCK_PARAMETER_NAMES:
            return self.values[name]
        raise AttributeError(name)

    @property
    def n_trucks(self) -> int:
        return int(self.values["tau"].size)


@dataclasses.dataclass(frozen=True)
class PlatoonConfig:
    """What a platoon should look like; validated on construction.

    Arguments (each per-truck value is a scalar for all trucks or a sequence of
    ``n_trucks`` values, leader first; units and ranges in
    :data:`platoon_gym.schema.TRUCK_PARAMETERS`):
        n_trucks: number of trucks including the leader, 2..1000.
        tau, h, r, L, u_max: driveline lag [s], time headway [s], standstill
            distance [m], length [m], upper input limit [m/s^2]; None takes
            the schema's default.
        u_min: lower input limit [m/s^2] (< 0); None means -u_max.
        v2v_delay, v2v_loss, v2v_burst_length: the link from truck i - 1 to
            truck i, truck i's value (the leader's is unused): latency [s],
            long-run loss fraction, mean loss burst [messages]
            (:mod:`platoon_gym.comm`); default ideal V2V (0, 0, 1).
        randomize: ranges ``{name: (low, high)}`` for any per-truck parameter,
            drawn uniformly per truck at every reset. A parameter given
            explicitly AND randomised is an error (which one should win?).
        order: tau ordering applied after drawing: "as_given", "ascending",
            "descending" or "random". All per-truck parameters travel with their truck.
        order_scope: "platoon" sorts every truck; "followers" keeps truck 1 as
            the leader and sorts only the followers behind it.
        v_ref: the leader's reference speed V0 [m/s], 0..70.
        leader_poles: the three closed-loop poles of the leader's speed
            controller (default -1, the thesis's (18)).
        leader_saturation: "total" saturates the leader's whole demand
            f_1(u_1 + w) (default), "controller" only its controller output
            (f_1(u_1) + w), "none" leaves the leader unsaturated.
    """

    n_trucks: int = 4
    tau: PerTruck | None = None
    h: PerTruck | None = None
    r: PerTruck | None = None
    L: PerTruck | None = None
    u_min: PerTruck | None = None
    u_max: PerTruck | None = None
    v2v_delay: PerTruck | None = None
    v2v_loss: PerTruck | None = None
    v2v_burst_length: PerTruck | None = None
    randomize: Mapping[str, Sequence[float]] | None = None
    order: str = "as_given"
    order_scope: str = "platoon"
    v_ref: float = 20.0
    leader_poles: Sequence[complex] = (-1.0, -1.0, -1.0)
    leader_saturation: str = "total"

    def __post_init__(self) -> None:
        n = self.n_trucks
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or not N_TRUCKS_BOUNDS.contains(n):
            raise ValueError(f"n_trucks must be an integer in 2..1000 (a leader and at least one follower), got {n!r}")
        m = int(n)
        explicit = {p.name for p in TRUCK_PARAMETERS if getattr(self, p.name) is not None}
        fixed = {p.name: _per_truck(p.name, getattr(self, p.name) if p.name in explicit else p.default, m)
                 for p in TRUCK_PARAMETERS if p.name in explicit or p.default is not None}
        fixed.setdefault("u_min", -fixed["u_max"])
        _choice("order", self.order, ORDERS)
        _choice("order_scope", self.order_scope, ORDER_SCOPES)
        _choice("leader_saturation", self.leader_saturation, LEADER_SATURATION_MODES)
        # stored as a float: a Fraction or a numpy scalar would reach the compiled step as its own type
        object.__setattr__(self, "v_ref", check_number("v_ref", self.v_ref, V_REF_BOUNDS, "m/s"))
        object.__setattr__(self, "leader_poles", check_leader_poles(self.leader_poles))
        ranges = self._check_randomize()
        conflicts = sorted(set(ranges) & explicit)
        if conflicts:
            raise ValueError(
                f"{', '.join(conflicts)} given a value and also randomised (randomize={dict(self.randomize or {})!r}); "
                "a registered id may set either. To fix the value, pass a randomize without that key (randomize={} "
                f"for none); to draw it, pass {'=None, '.join(conflicts)}=None"
            )
        object.__setattr__(self, "_ranges", ranges)
        object.__setattr__(self, "_leader_polynomial", monic_polynomial_from_poles(self.leader_poles, 3, "leader_poles"))
        # what every reset reads, as arrays the compiled draw takes
        drawn = [k for k, name in enumerate(TRUCK_PARAMETER_NAMES) if name in ranges]
        object.__setattr__(self, "_draw_plan", (
            np.stack([fixed[name] for name in TRUCK_PARAMETER_NAMES])[:, None, :],  # (P, 1, m)
            np.array(drawn, dtype=np.int64),
            np.array([ranges[TRUCK_PARAMETER_NAMES[k]] for k in drawn], dtype=np.float64).reshape(-1, 2),
            self.order == "random", ORDERS.index(self.order), 1 if self.order_scope == "followers" else 0,
            self.u_min is None and "u_min" not in ranges, *self._leader_polynomial[1:],
        ))  # fmt: skip

    def _check_randomize(self) -> dict[str, tuple[float, float]]:
        if self.randomize is not None and not isinstance(self.randomize, Mapping):
            raise ValueError(f"randomize must be a dict {{name: (low, high)}} over {', '.join(RANDOMIZABLE)}, got {self.randomize!r}")
        ranges = {}
        for name, bounds in (self.randomize or {}).items():
            if name not in RANDOMIZABLE:
                raise ValueError(f"randomize has unknown key {name!r}; allowed: {', '.join(RANDOMIZABLE)}")
            if isinstance(bounds, (str, bytes, Mapping)) or not hasattr(bounds, "__len__") or len(bounds) != 2:
                raise ValueError(f"randomize[{name!r}] must be a (low, high) pair, got {bounds!r}")
            parameter = TRUCK_PARAMETER[name]
            low, high = (parameter.check(b, f"randomize[{name!r}]") for b in bounds)
            if low > high:
                raise ValueError(f"randomize[{name!r}] needs low <= high, got ({low}, {high})")
            ranges[name] = (low, high)
        return ranges

    def extremes(self, name: str) -> tuple[float, float]:
        """The smallest and largest value parameter ``name`` can take on a follower (drawn or given)."""
        k = TRUCK_PARAMETER_NAMES.index(name)
        if name in self._ranges:  # type: ignore[attr-defined]
            return self._ranges[name]  # type: ignore[attr-defined]
        followers = self._draw_plan[0][k, 0, 1:]  # type: ignore[attr-defined]
        return float(followers.min()), float(followers.max())

    @property
    def draws(self) -> bool:
        """Whether a reset draws from the generator (else every episode's platoon is the same)."""
        return bool(self._ranges) or self.order == "random"  # type: ignore[attr-defined]

    def realise(self, rng: np.random.Generator) -> PlatoonParams:
        """Draw (where randomised) and order the per-truck parameters of one episode."""
        r = realise_rows(self, [rng])
        return PlatoonParams(values={name: r.values[k, 0] for k, name in enumerate(TRUCK_PARAMETER_NAMES)},
                             v_ref=float(self.v_ref), leader_gains=LeaderGains(*r.gains[0].tolist()),
                             leader_saturation=self.leader_saturation, permutation=r.permutation[0])


class RealisedRows(NamedTuple):
    """The per-truck parameters of a batch of episodes of one config (a NamedTuple: every
    reset builds one, and a frozen dataclass took three times as long)."""

    values: np.ndarray  # (len(TRUCK_PARAMETERS), n, m), rows in schema order
    permutation: np.ndarray  # (n, m)
    gains: np.ndarray  # (n, 3) leader gains (k1, k2, k3)


def realise_rows(config: PlatoonConfig, rngs: Sequence[np.random.Generator] | None,
                 handles: np.ndarray | None = None) -> RealisedRows:  # fmt: skip
    """Draw and order the parameters of ``len(rngs)`` episodes of ``config``, episode
    k from ``rngs[k]`` only: per randomised parameter (schema order) the numbers of
    one ``uniform(low, high, m)``, then for order="random" one ``permutation``.
    ``handles``: the generators' :func:`platoon_gym.draws.generator_handles`, if the
    caller keeps them (they cost about a microsecond each to read); ``rngs`` may then
    be None."""
    if rngs is None and handles is None:
        raise ValueError("realise_rows needs the generators or their handles")
    m, n = int(config.n_trucks), (len(rngs) if handles is None else handles.shape[0])
    if not config.draws:  # the same platoon every episode: realised once
        one = config.__dict__.get("_realised")
        if one is None:
            one = _realise(config, np.zeros((1, len(HANDLE_COLUMNS)), dtype=np.int64))
            object.__setattr__(config, "_realised", one)
        return RealisedRows(values=np.broadcast_to(one.values, (one.values.shape[0], n, m)),
                            permutation=np.broadcast_to(one.permutation, (n, m)),
                            gains=np.broadcast_to(one.gains, (n, 3)))  # fmt: skip
    return _realise(config, generator_handles(rngs) if handles is None else handles)


def _realise(config: PlatoonConfig, handles: np.ndarray) -> RealisedRows:
    return RealisedRows(*draw_rows(handles, *config._draw_plan))  # type: ignore[attr-defined]


_TAU, _H, _U_MIN, _U_MAX = (TRUCK_PARAMETER_NAMES.index(name) for name in ("tau", "h", "u_min", "u_max"))
_AS_GIVEN, _ASCENDING, _DESCENDING = (ORDERS.index(name) for name in ("as_given", "ascending", "descending"))


@jit
def draw_rows(handles, fixed, drawn, bounds, shuffle_order, order, first, mirror, c2, c1, c0):
    """(values, permutation, gains) of len(handles) episodes, as RealisedRows holds them, from a
    config's draw plan (PlatoonConfig._draw_plan): the ``fixed`` values, the drawn ones
    overwritten, ordered and the leader's gains matched (:func:`_draw_and_order`)."""
    n, m = handles.shape[0], fixed.shape[2]
    values = np.empty((fixed.shape[0], n, m))
    for p in range(fixed.shape[0]):
        for k in range(n):
            for i in range(m):
                values[p, k, i] = fixed[p, 0, i]
    permutation = np.empty((n, m), dtype=np.int64)
    gains = _draw_and_order(handles, values, permutation, drawn, bounds, shuffle_order, order, first, mirror, c2, c1,
                            c0)  # fmt: skip
    return values, permutation, gains


@jit
def _draw_and_order(handles, values, permutation, drawn, bounds, shuffle_order, order, first, mirror, c2, c1, c0):
    """In place, per row: draw the randomised parameters ``drawn`` (rows of ``values``)
    uniformly in ``bounds`` from the row's generator, as one ``uniform(low, high, m)``
    each would (low + (high - low) u); shuffle the trucks behind ``first`` if asked (as
    ``permutation`` would); u_min = -u_max if ``mirror``; sort by tau where asked
    (stable: trucks with equal tau keep their given order); every parameter to its
    truck's new place; then the gains of the truck now leading. Returns them (n, 3)."""
    n, m = permutation.shape
    gains = np.empty((n, 3))
    unit = np.empty(drawn.size * m)
    key, column = np.empty(m - first), np.empty(m)  # scratch: allocated once, not per row and parameter
    for row in range(n):
        for i in range(m):
            permutation[row, i] = i
        if drawn.size:
            random_into(handles[row], unit)
            for j in range(drawn.size):
                low, high = bounds[j, 0], bounds[j, 1]
                for i in range(m):
                    values[drawn[j], row, i] = low + (high - low) * unit[j * m + i]
        if shuffle_order:
            shuffle(handles[row], permutation[row, first:])
        if mirror:
            for i in range(m):
                values[_U_MIN, row, i] = -values[_U_MAX, row, i]
        if order == _ASCENDING or order == _DESCENDING:
            sign = -1.0 if order == _DESCENDING else 1.0
            for i in range(m - first):
                key[i] = sign * values[_TAU, row, first + i]
            sorted_index = np.argsort(key, kind="mergesort")
            for i in range(m - first):
                permutation[row, first + i] = first + sorted_index[i]
        if order != _AS_GIVEN:
            for p in range(values.shape[0]):
                column[:] = values[p, row]
                for i in range(m):
                    values[p, row, i] = column[permutation[row, i]]
        gains[row, 0], gains[row, 1], gains[row, 2] = gains_matching(values[_TAU, row, 0], values[_H, row, 0], c2, c1, c0)
    return gains


def _choice(name: str, value: Any, allowed: Sequence[str]) -> None:
    if not isinstance(value, str) or value not in allowed:
        raise ValueError(f"{name} must be one of {', '.join(map(repr, allowed))}, got {value!r}")
