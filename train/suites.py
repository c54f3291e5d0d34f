"""The evaluation suites of :mod:`train.evaluate`, as data.

A suite (:data:`SUITES`) names scenarios, orderings and limit levels (the
tables :data:`SCENARIOS`, :data:`ORDERINGS`, :data:`LIMITS`), the platoon
lengths, the seeds, and the frequency sweeps; :func:`suite_cases` expands it
into :class:`Case` rows, every one a set of PlatoonEnv keyword arguments
(:func:`case_env_kwargs`). Besides the cross product of its axes a suite can
hold *case groups* (:class:`CaseGroup`): cross products of their own, at their
own lengths and seeds, which the report aggregates into one row each. The
default suite's group is the case beyond the analytic controllers,
``emergency_brake/descending_even_h0.3/weak_followers`` (a leader that brakes
harder than its followers can; train/BEYOND_BASELINES.md); the ``beyond_*``
suites hold the rows of that write-up's tables (:data:`BEYOND_ROWS`,
:data:`BEYOND_NEIGHBOURHOOD`), and ``beyond`` runs the case's neighbourhood.

This module holds no code that runs a policy, so the runner
(:mod:`train.evaluate`) and the report (:mod:`train.report`,
:mod:`train.safety`) both read it without importing each other.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from platoon_gym.train.envs import draw_scenario

#: tau range [s] drawn per truck for the heterogeneous orderings (as PlatoonGym/Heterogeneous-v1;
#: an assumption, docs/parameters.md: no measured range was found). Above 1/3 s, so no leader is non-minimum phase.
TAU_RANGE = (0.4, 1.2)
#: what every case shares: the thesis's headway and speed, realistic truck length and
#: standstill gap (docs/parameters.md), 10 Hz control, the thesis's 30 s horizon.
BASE_ENV: dict[str, Any] = dict(h=0.5, r=2.5, L=16.5, v_ref=20.0, duration=30.0)


@dataclasses.dataclass(frozen=True)
class ScenarioSpec:
    """A leader disturbance of :mod:`platoon_gym.scenarios` and the episode it runs in."""

    scenario: str  # a name of platoon_gym.scenarios
    params: Mapping[str, Any] = dataclasses.field(default_factory=dict)  # its scenario_params
    duration: float | None = None  # episode length [s]; None: BASE_ENV's
    # scenario_params drawn for the case's seed, instead of ``params``: a disturbance that differs per episode
    draw: Callable[[int], Mapping[str, Any]] | None = None

    def env_kwargs(self, seed: int) -> dict[str, Any]:
        """The PlatoonEnv keyword arguments of this disturbance for a case with ``seed``."""
        params = self.draw(seed) if self.draw is not None else self.params
        kwargs: dict[str, Any] = {"scenario": self.scenario, "scenario_params": dict(params)}
        if self.duration is not None:
            kwargs["duration"] = float(self.duration)
        return kwargs

    def as_dict(self) -> dict[str, Any]:
        """A JSON-safe description (metrics.json): the draw by its function's name."""
        out: dict[str, Any] = {"scenario": self.scenario, "params": dict(self.params)}
        if self.duration is not None:
            out["duration"] = self.duration
        if self.draw is not None:
            out["draw"] = f"{self.draw.__module__}.{self.draw.__qualname__}"
        return out


def brake_name(depth: float, start: float) -> str:
    """The name in :data:`SCENARIOS` of the brake w = -depth [m/s^2] for 3 s from ``start`` [s]."""
    return f"brake{depth:g}_at{start:g}s"


#: brake depths [m/s^2] x start times [s] around the beyond case (train/BEYOND_BASELINES.md rows C, E, G)
BRAKE_DEPTHS = (6.0, 6.5, 7.0, 7.5)
BRAKE_STARTS = (1.0, 2.0, 3.0, 5.0)
#: late brakes (row M): 10-20 s into the episode, once a policy's opening transient is over; the
#: episode is then LATE_BRAKE_EPISODE s long, so that the platoon recovers before it ends
LATE_BRAKE_DEPTHS = (6.5, 7.0, 7.5)
LATE_BRAKE_STARTS = (10.0, 15.0, 20.0)
LATE_BRAKE_EPISODE = 40.0
#: seeds of the training-mix brakes (rows I, J): the case with seed TRAINING_BRAKE_SEEDS[k] gets draw k
TRAINING_BRAKE_SEEDS = tuple(range(1000, 1100))
#: seed of the one generator the training-mix brakes are drawn from, one after another
TRAINING_BRAKE_GENERATOR_SEED = 12345


@functools.lru_cache(maxsize=1)
def _training_brakes() -> tuple[dict[str, Any], ...]:
    rng = np.random.default_rng(TRAINING_BRAKE_GENERATOR_SEED)
    return tuple(draw_scenario("brake", rng)["scenario_params"] for _ in TRAINING_BRAKE_SEEDS)


def training_brake(seed: int) -> dict[str, Any]:
    """The brake of case seed ``seed`` in the training mix of runs 2 and 3 of
    train/BEYOND_BASELINES.md: the brakes a training run draws at its resets
    (:func:`train.envs.draw_scenario`: depth 0.5-6 m/s^2, 0.5-4 s, from 0-3 s),
    drawn in a row from one generator; seed TRAINING_BRAKE_SEEDS[k] gets the k-th."""
    if seed not in TRAINING_BRAKE_SEEDS:
        raise ValueError(f"seed: the training-mix brakes belong to the seeds {TRAINING_BRAKE_SEEDS[0]}.."
                         f"{TRAINING_BRAKE_SEEDS[-1]}, got {seed!r}")
    return dict(_training_brakes()[seed - TRAINING_BRAKE_SEEDS[0]])


#: name -> leader disturbance and episode
SCENARIOS: dict[str, ScenarioSpec] = {
    "thesis": ScenarioSpec("thesis"),  # w = -1 m/s^2 for 2 s (docs/model.md section 6)
    "hard_brake": ScenarioSpec("brake", {"depth": 6.0, "duration": 3.0, "start": 1.0}),  # beyond every braking limit below
    "sinusoid": ScenarioSpec("sinusoid", {"amplitude": 1.0, "frequency": 0.1, "start": 0.0}),  # 0.63 rad/s
    "random": ScenarioSpec("random", {"std": 0.7}),  # seeded random traffic (the case's seed)
    # the leader brakes at its emergency limit (weak_followers: -7 m/s^2), beyond what its followers can
    "emergency_brake": ScenarioSpec("brake", {"depth": 7.0, "duration": 3.0, "start": 1.0}),
    # the beyond case's brake varied in depth and time (the 1 s starts of 6 and 7 m/s^2 repeat hard_brake and
    # emergency_brake under their grid names), a milder brake, and late brakes in longer episodes
    **{brake_name(d, s): ScenarioSpec("brake", {"depth": d, "duration": 3.0, "start": s})
       for d in BRAKE_DEPTHS for s in BRAKE_STARTS},
    brake_name(5.0, 1.0): ScenarioSpec("brake", {"depth": 5.0, "duration": 3.0, "start": 1.0}),
    **{brake_name(d, s): ScenarioSpec("brake", {"depth": d, "duration": 3.0, "start": s}, duration=LATE_BRAKE_EPISODE)
       for d in LATE_BRAKE_DEPTHS for s in LATE_BRAKE_STARTS},
    # the brakes of a training run's resets, one per case seed (training_brake)
    "training_brakes": ScenarioSpec("brake", draw=training_brake),
}
#: name -> PlatoonEnv kwargs of the platoon: its tau (drawn and ordered, or fixed) and what else sets one
#: platoon apart (h, initial spacing errors, the leader's poles). The heterogeneous ones draw tau in
#: TAU_RANGE from the case's seed, so every ordering of one seed orders the same trucks.
#: ``tau_span: (first, last)`` (not a PlatoonEnv argument; :func:`case_env_kwargs` expands it)
#: fixes tau evenly spaced from the leader's to the last truck's, nothing drawn, nothing sorted:
#: use it with per-truck limits (``leader_u_min``), which a sort would move to another truck.
ORDERINGS: dict[str, dict[str, Any]] = {
    "homogeneous": {"tau": 1.0},  # the thesis's platoon
    "ascending": {"randomize": {"tau": TAU_RANGE}, "order": "ascending"},
    "descending": {"randomize": {"tau": TAU_RANGE}, "order": "descending"},
    "random": {"randomize": {"tau": TAU_RANGE}, "order": "random"},
    # the thesis's recommended order behind a leader that cannot be chosen
    "followers_ascending": {"randomize": {"tau": TAU_RANGE}, "order": "ascending", "order_scope": "followers"},
    # fixed descending platoons, tau = 1.2 ... 0.4 s evenly (4 trucks: 1.2, 0.933, 0.667, 0.4), at the
    # base headway and following closer (h = 0.4 s, 0.3 s)
    "descending_even": {"tau_span": (1.2, 0.4)},
    "descending_even_h0.4": {"tau_span": (1.2, 0.4), "h": 0.4},
    "descending_even_h0.3": {"tau_span": (1.2, 0.4), "h": 0.3},
    # the same from perturbed starts: initial spacing errors of std 0.3 m, drawn from the case's seed
    "descending_even_h0.3_perturbed": {"tau_span": (1.2, 0.4), "h": 0.3, "initial_spacing_error_std": 0.3},
    # ... behind a leader whose speed loop has its poles at -0.5: it fights w less, so the same w brakes it
    # harder (the training env of runs 2 and 3 of train/BEYOND_BASELINES.md)
    "descending_even_h0.3_perturbed_slow_leader": {"tau_span": (1.2, 0.4), "h": 0.3, "initial_spacing_error_std": 0.3,
                                                   "leader_poles": (-0.5, -0.5, -0.5)},
}
#: name -> input limits [m/s^2] of every truck (leader included); ``leader_u_min`` (expanded by
#: :func:`case_env_kwargs`) gives the leader its own braking limit, u_min then holds for the followers
LIMITS: dict[str, dict[str, float]] = {
    "unlimited": {"u_max": 20.0, "u_min": -20.0},  # never reached by these scenarios: no saturation
    "service": {"u_max": 1.3, "u_min": -5.0},  # SUMO truck acceleration, UN R13 minimum service braking
    # an emergency-braking leader (-7 m/s^2) ahead of loaded followers that can brake -2.5 m/s^2: with equal
    # limits the leader's own saturation protects the string, with these it can out-brake its followers
    "weak_followers": {"u_max": 1.3, "u_min": -2.5, "leader_u_min": -7.0},
    "tight": {"u_max": 1.0, "u_min": -3.5},  # semitrailer acceleration, ENSEMBLE deceleration cap
    # PlatoonGym/Thesis-v1's symmetric limit, never reached by its thesis case (peak |u| 0.65 m/s^2); a learned
    # policy observes the limits, so for it this is not the same as "unlimited"
    "thesis_v0": {"u_max": 5.0, "u_min": -5.0},
}


@dataclasses.dataclass(frozen=True)
class Sweep:
    """A frequency sweep (:func:`platoon_gym.frequency_response.empirical_string_gain`)."""

    name: str
    env: Mapping[str, Any]  # PlatoonEnv kwargs (no scenario / duration)
    omegas: tuple[float, ...]  # [rad/s]
    amplitude: float = 0.5  # [m/s^2]
    settle_time: float = 40.0  # [s] (doubled while unsettled, up to max_settle_time)
    n_periods: int = 4
    max_settle_time: float = 320.0  # [s]


@dataclasses.dataclass(frozen=True)
class CaseGroup:
    """Cases the report aggregates into one row of its group tables (e.g. a row of
    train/BEYOND_BASELINES.md): the cross product of its scenarios, orderings and
    limits at its lengths and seeds (None: the suite's)."""

    label: str
    scenarios: tuple[str, ...]
    orderings: tuple[str, ...]
    limits: tuple[str, ...]
    n_trucks: tuple[int, ...] | None = None
    seeds: tuple[int, ...] | None = None


@dataclasses.dataclass(frozen=True)
class Suite:
    """A declarative evaluation suite: the cross product of its axes (names in the tables above)."""

    scenarios: tuple[str, ...]
    orderings: tuple[str, ...]
    limits: tuple[str, ...]  # loosest first: the report reads the last one as the tightest
    n_trucks: tuple[int, ...]
    seeds: tuple[int, ...]
    sweeps: tuple[Sweep, ...] = ()
    dt: float = 0.1
    figure_cases: tuple[str, ...] = ()  # case ids with a time-series figure per policy
    gif_case: str | None = None  # case id animated per policy
    # Case groups, run besides the cross product. Their names are on the axes above as well (the report's
    # tables read the axes), but enter no other combination: the cross product runs over the axes without
    # the names that the groups use.
    groups: tuple[CaseGroup, ...] = ()


@dataclasses.dataclass(frozen=True)
class Case:
    scenario: str
    ordering: str
    limits: str
    n_trucks: int
    seed: int

    @property
    def id(self) -> str:
        return f"{self.scenario}/{self.ordering}/{self.limits}/n{self.n_trucks}/s{self.seed}"


def suite_of_groups(groups: Sequence[CaseGroup], **fields: Any) -> Suite:
    """A suite of ``groups`` alone: its axes are the groups' names in order of first
    use (so its cross product is empty); ``fields`` are further Suite fields."""
    def names(axis: str) -> tuple[str, ...]:
        return tuple(dict.fromkeys(name for group in groups for name in getattr(group, axis)))

    lengths = sorted({n for group in groups for n in (group.n_trucks or ())}) or [4]
    return Suite(scenarios=names("scenarios"), orderings=names("orderings"), limits=names("limits"),
                 n_trucks=tuple(lengths), seeds=(0,), groups=tuple(groups), **fields)


_SWEEP_OMEGAS = (0.2, 0.5, 1.0, 2.0, 4.0)
SWEEPS = (
    Sweep("homogeneous", {"n_trucks": 6, "tau": 1.0, "h": 0.5, "u_max": 5.0}, _SWEEP_OMEGAS),
    # tau rising along the string: the static feedback's input amplifies (tau_i^2 > tau_{i-1}^2 + h^2, docs/model.md 5)
    Sweep("heterogeneous_ascending", {"n_trucks": 6, "tau": [0.4, 0.45, 0.6, 0.85, 1.05, 1.2], "h": 0.5,
                                      "u_max": 5.0}, _SWEEP_OMEGAS),
)
#: the case beyond the analytic controllers (train/BEYOND_BASELINES.md): every baseline collides (truck 2)
BEYOND_CASE = ("emergency_brake", "descending_even_h0.3", "weak_followers")

_WEAK = ("weak_followers",)
_H03, _H05 = ("descending_even_h0.3",), ("descending_even",)
_GRID = tuple(brake_name(d, s) for d in BRAKE_DEPTHS for s in BRAKE_STARTS)
_LATE = tuple(brake_name(d, s) for d in LATE_BRAKE_DEPTHS for s in LATE_BRAKE_STARTS)
#: the rows of train/BEYOND_BASELINES.md's safety and cost tables, by their letter
BEYOND_ROWS: dict[str, CaseGroup] = {
    "A": CaseGroup("A target: n4 h0.3 depth 7 start 1", ("emergency_brake",), _H03, _WEAK, (4,), (0,)),
    "B": CaseGroup("B target, initial e std 0.3, seeds 0-9", ("emergency_brake",),
                   ("descending_even_h0.3_perturbed",), _WEAK, (4,), tuple(range(10))),
    "C": CaseGroup("C n4 h0.3 depth 6/6.5/7/7.5 x start 1/2/3/5", _GRID, _H03, _WEAK, (4,), (0,)),
    "D": CaseGroup("D n4 h0.5 depth 7 start 1", ("emergency_brake",), _H05, _WEAK, (4,), (0,)),
    "E": CaseGroup("E n4 h0.5 depth 6-7.5 x start 1-5", _GRID, _H05, _WEAK, (4,), (0,)),
    "F": CaseGroup("F n6 h0.3 depth 7 start 1", ("emergency_brake",), _H03, _WEAK, (6,), (0,)),
    "G": CaseGroup("G n6 h0.3 depth 6-7.5 x start 1-5", _GRID, _H03, _WEAK, (6,), (0,)),
    "H": CaseGroup("H n6 h0.5 depth 7 start 1", ("emergency_brake",), _H05, _WEAK, (6,), (0,)),
    "I": CaseGroup("I runs 2/3 training mix: leader poles -0.5, 100 random brakes", ("training_brakes",),
                   ("descending_even_h0.3_perturbed_slow_leader",), _WEAK, (4,), TRAINING_BRAKE_SEEDS),
    "J": CaseGroup("J same, leader poles -1 (the target's leader)", ("training_brakes",),
                   ("descending_even_h0.3_perturbed",), _WEAK, (4,), TRAINING_BRAKE_SEEDS),
    "K": CaseGroup("K cost: same platoon, thesis w (-1 m/s^2, 2 s)", ("thesis",), _H03, _WEAK, (4,), (0,)),
    "L": CaseGroup("L cost: Thesis-v1 (tau 1, h 0.5, +-5 m/s^2)", ("thesis",), ("homogeneous",), ("thesis_v0",),
                   (4,), (0,)),
    "M": CaseGroup("M n4 h0.3 depth 6.5/7/7.5 x start 10/15/20 (40 s)", _LATE, _H03, _WEAK, (4,), (0,)),
}
#: the rows of train/BEYOND_BASELINES.md's step 1 table: the beyond platoon at 4 / 6 trucks, h = 0.3 / 0.4 /
#: 0.5 s, a brake of 5 / 6 / 7 m/s^2 for 3 s from t = 1 s
BEYOND_NEIGHBOURHOOD: tuple[CaseGroup, ...] = tuple(
    CaseGroup(f"n{n} h{h:g} depth {d:g}", (brake_name(d, 1.0),), (ordering,), _WEAK, (n,), (0,))
    for n in (4, 6)
    for h, ordering in ((0.3, "descending_even_h0.3"), (0.4, "descending_even_h0.4"), (0.5, "descending_even"))
    for d in (5.0, 6.0, 7.0)
)
_BEYOND_FIGURE = "/".join(BEYOND_CASE) + "/n4/s0"
SUITES: dict[str, Suite] = {
    "default": Suite(
        scenarios=("thesis", "hard_brake", "sinusoid", "random", "emergency_brake"),
        orderings=("homogeneous", "ascending", "descending", "random", "followers_ascending", "descending_even_h0.3"),
        limits=("unlimited", "service", "weak_followers", "tight"), n_trucks=(4, 10), seeds=(0, 1), sweeps=SWEEPS,
        figure_cases=("thesis/homogeneous/unlimited/n4/s0", "hard_brake/descending/tight/n4/s0", _BEYOND_FIGURE),
        gif_case="hard_brake/descending/service/n4/s0",
        groups=(CaseGroup("beyond case (train/BEYOND_BASELINES.md)", *((name,) for name in BEYOND_CASE)),),
    ),
    # the beyond case's neighbourhood: brake depth 6 / 7 m/s^2 and the thesis's mild brake (what a safety
    # margin costs), h = 0.3 / 0.5 s, 4 / 6 trucks; nothing is drawn, so one seed
    "beyond": Suite(
        scenarios=("thesis", "hard_brake", "emergency_brake"), orderings=("descending_even_h0.3", "descending_even"),
        limits=("weak_followers",), n_trucks=(4, 6), seeds=(0,),
        figure_cases=(_BEYOND_FIGURE,),
    ),
    # train/BEYOND_BASELINES.md's tables, one group per row: step 1, then the safety and cost tables (all of
    # their rows, and three parts of them on their own)
    "beyond_neighbourhood": suite_of_groups(BEYOND_NEIGHBOURHOOD),
    # figures: the target case, and the mild brake after which a policy's standing margin shows
    "beyond_tables": suite_of_groups(tuple(BEYOND_ROWS.values()), figure_cases=(
        _BEYOND_FIGURE, "thesis/descending_even_h0.3/weak_followers/n4/s0")),
    "beyond_perturbed": suite_of_groups((BEYOND_ROWS["B"],)),
    "beyond_brake_variants": suite_of_groups(tuple(BEYOND_ROWS[k] for k in "ACDEFGH")),
    "beyond_late_brakes": suite_of_groups((BEYOND_ROWS["M"],)),
    "quick": Suite(
        scenarios=("thesis", "hard_brake"), orderings=("homogeneous", "descending"), limits=("unlimited", "tight"),
        n_trucks=(4,), seeds=(0,),
        sweeps=(Sweep("homogeneous", {"n_trucks": 4, "tau": 1.0, "h": 0.5, "u_max": 5.0}, (0.5, 2.0),
                      settle_time=15.0, n_periods=2, max_settle_time=30.0),),
        figure_cases=("thesis/homogeneous/unlimited/n4/s0",), gif_case="hard_brake/descending/tight/n4/s0",
    ),
}


def _integers(name: str, values: Sequence[int]) -> tuple[int, ...]:
    values = tuple(values)
    if not values or not all(isinstance(v, (int, np.integer)) and not isinstance(v, bool) for v in values):
        raise ValueError(f"{name} must be a non-empty list of integers, got {values!r}")
    if name == "seeds" and not all(0 <= v < 2**32 for v in values):  # the range a Gymnasium seed has
        raise ValueError(f"seeds must be integers in [0, 2**32 - 1], got {values!r}")
    return tuple(int(v) for v in values)


def get_suite(suite: str | Suite, seeds: Sequence[int] | None = None, n_trucks: Sequence[int] | None = None) -> Suite:
    """A suite by name (or as given), checked, with seeds / lengths overridden when given
    (for the cross product and every group alike)."""
    if isinstance(suite, str):
        if suite not in SUITES:
            raise ValueError(f"unknown suite {suite!r}; known suites: {', '.join(SUITES)}")
        suite = SUITES[suite]
    if not isinstance(suite, Suite):
        raise ValueError(f"suite must be a name or a Suite, got {suite!r}")
    for name, table in (("scenarios", SCENARIOS), ("orderings", ORDERINGS), ("limits", LIMITS)):
        unknown = sorted(set(getattr(suite, name)) - set(table))
        if unknown:
            raise ValueError(f"suite {name} {unknown} unknown; known: {', '.join(table)}")
    for group in suite.groups:
        if not isinstance(group, CaseGroup) or not group.label:
            raise ValueError(f"groups: every group must be a CaseGroup with a label, got {group!r}")
        missing = [f"{axis} {value!r}" for axis in ("scenarios", "orderings", "limits")
                   for value in getattr(group, axis) if value not in getattr(suite, axis)]
        if missing or not all(getattr(group, axis) for axis in ("scenarios", "orderings", "limits")):
            raise ValueError(f"group {group.label!r} must name scenarios, orderings and limits on the suite's axes"
                             + (f"; missing from {', '.join(missing)}" if missing else ""))
    changes: dict[str, Any] = {}
    overrides = {"seeds": seeds, "n_trucks": n_trucks}
    for name, values in overrides.items():
        if values is not None:
            changes[name] = _integers(name, values)
    groups = tuple(dataclasses.replace(g, **{k: None for k, v in overrides.items() if v is not None})
                   for g in suite.groups)
    for group in groups:
        for name in ("seeds", "n_trucks"):
            if getattr(group, name) is not None:
                _integers(f"group {group.label!r} {name}", getattr(group, name))
    lengths = [*changes.get("n_trucks", suite.n_trucks), *(n for g in groups for n in (g.n_trucks or ()))]
    if any(n < 2 for n in lengths):
        raise ValueError("n_trucks must be >= 2 (a leader and a follower)")
    return dataclasses.replace(suite, **changes, groups=groups)


def group_cases(suite: Suite, group: CaseGroup) -> list[Case]:
    """The cases of one group of ``suite``, in a fixed order."""
    lengths = group.n_trucks if group.n_trucks is not None else suite.n_trucks
    seeds = group.seeds if group.seeds is not None else suite.seeds
    return [Case(s, o, lim, n, seed) for s in group.scenarios for o in group.orderings for lim in group.limits
            for n in lengths for seed in seeds]


def suite_cases(suite: Suite) -> list[Case]:
    """Every case of the suite once, in a fixed order: the cross product of the axes (without
    the names that groups use), each at every length and seed, then the groups' cases."""
    grouped = {name for group in suite.groups for axis in (group.scenarios, group.orderings, group.limits)
               for name in axis}
    scenarios, orderings, limits = ([v for v in axis if v not in grouped]
                                    for axis in (suite.scenarios, suite.orderings, suite.limits))
    cases = [Case(s, o, lim, n, seed) for s in scenarios for o in orderings for lim in limits
             for n in suite.n_trucks for seed in suite.seeds]
    for group in suite.groups:
        cases += group_cases(suite, group)
    return list(dict.fromkeys(cases))


def case_env_kwargs(case: Case, dt: float) -> dict[str, Any]:
    """The PlatoonEnv keyword arguments of one case (``tau_span`` and ``leader_u_min`` of the
    tables expanded into per-truck lists of ``n_trucks`` values, leader first)."""
    kwargs = {**BASE_ENV, **ORDERINGS[case.ordering], **LIMITS[case.limits], "n_trucks": case.n_trucks, "dt": dt,
              **SCENARIOS[case.scenario].env_kwargs(case.seed)}
    if "tau_span" in kwargs:
        first, last = kwargs.pop("tau_span")
        kwargs["tau"] = [float(t) for t in np.linspace(first, last, case.n_trucks)]
    if "leader_u_min" in kwargs:
        kwargs["u_min"] = [float(kwargs.pop("leader_u_min"))] + [float(kwargs["u_min"])] * (case.n_trucks - 1)
    return kwargs
