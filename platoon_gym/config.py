"""The task's settings: declared (with their defaults) and validated here once.

:data:`TASK_DEFAULTS` holds every task argument a user can pass and its default;
the platoon's arguments and defaults are :class:`~platoon_gym.params.PlatoonConfig`'s.
:func:`make_task_config` validates a full set of arguments into a frozen
:class:`TaskConfig`, with errors that name the argument and its allowed range;
everything downstream trusts it.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any, Mapping

import numpy as np

from platoon_gym.params import PlatoonConfig
from platoon_gym.rewards import resolve_reward_weights
from platoon_gym.scenarios import check_scenario
from platoon_gym.schema import (LINK_PARAMETER_NAMES, LOSS_MODELS, NOISY_MEASUREMENTS, SENSOR_NOISE_BOUNDS,
                                 SENSOR_NOISE_UNITS, Bounds, check_number)

CONTROL_MODES = ("all", "ego")
#: Task arguments and their defaults (PlatoonEnv's signature reads them from here).
TASK_DEFAULTS: dict[str, Any] = {
    "dt": 0.1,  # [s] control period: 10 Hz, the usual V2V beacon rate
    "duration": 30.0,  # [s] episode length (the thesis's horizon)
    "scenario": "thesis",
    "scenario_params": None,
    "control": "all",
    "ego": 2,
    "follower_baseline": "static_feedback",
    "reward_weights": None,
    "initial_spacing_error_std": 0.0,  # [m]
    "v2v_loss_model": "bernoulli",  # how v2v_loss is drawn: platoon_gym.schema.LOSS_MODELS
    "sensor_noise": None,  # {quantity: std} over platoon_gym.schema.NOISY_MEASUREMENTS; None: exact sensors
}
PLATOON_ARGUMENTS: tuple[str, ...] = tuple(f.name for f in dataclasses.fields(PlatoonConfig))
#: A control period beyond 2 s lets the fastest allowed truck loop (tau, h >= 0.05 s)
#: grow by more than float64 can hold within one period.
DT_BOUNDS = Bounds(1e-3, 2.0)
DURATION_BOUNDS = Bounds(0.0, 1e7, low_inclusive=False)  # [s], about four months: the step count stays an int64
SPACING_STD_BOUNDS = Bounds(0.0, 10.0)  # [m]
RESET_OPTIONS = ("scenario", "scenario_params")
#: What may differ between the rows of one batch (everything else must agree).
ROW_SHARED = ("n_trucks", "leader_saturation", "dt", "control", "follower_baseline")


@dataclasses.dataclass(frozen=True)
class TaskConfig:
    """Validated settings of the task (the platoon itself is in ``platoon``)."""

    platoon: PlatoonConfig
    dt: float  # [s] control period
    duration: float  # [s] episode length before truncation
    scenario: str
    scenario_params: Mapping[str, Any]
    control: str
    ego: int | str  # 0-based truck index of the ego follower, or "random"
    follower_baseline: str
    reward_weights: Mapping[str, float]
    initial_spacing_error_std: float  # [m]
    v2v_loss_model: str = "bernoulli"
    sensor_noise: Mapping[str, float] = dataclasses.field(
        default_factory=lambda: dict.fromkeys(NOISY_MEASUREMENTS, 0.0))  # std per quantity, its unit

    @property
    def n_steps(self) -> int:
        return int(math.ceil(self.duration / self.dt - 1e-9))

    @functools.cached_property  # read at every reset; the config never changes
    def max_delay_steps(self) -> int:
        """The most control periods a message can wait (platoon_gym.comm.delay_steps)."""
        from platoon_gym.comm import delay_steps

        return delay_steps(self.platoon.extremes("v2v_delay")[1], self.dt)

    @functools.cached_property
    def draws_while_stepping(self) -> bool:
        """Whether a step can draw random numbers (lost messages, sensor noise)."""
        return self.platoon.extremes("v2v_loss")[1] > 0 or any(v > 0 for v in self.sensor_noise.values())

    @functools.cached_property
    def draws_only_compiled(self) -> bool:
        """Whether a reset draws nothing in Python but its scenario's numbers: no initial
        spacing errors (platoon_gym.reset_kernel)."""
        return self.initial_spacing_error_std == 0

    @functools.cached_property
    def ideal_v2v(self) -> bool:
        """Whether every link delivers every message at once (no delay, no loss)."""
        return self.max_delay_steps == 0 and self.platoon.extremes("v2v_loss")[1] == 0

    @functools.cached_property
    def constant_link_parameters(self) -> np.ndarray | None:
        """Where every episode's links are ideal and get the same parameters, those
        (schema.LINK_PARAMETER_NAMES, n_trucks), read-only: none of them drawn, each the same
        for every truck (so no ordering moves them); else None."""
        if not self.ideal_v2v or set(LINK_PARAMETER_NAMES) & set(self.platoon.randomize or {}):
            return None
        fixed = self.platoon._draw_plan[0][-len(LINK_PARAMETER_NAMES):, 0]  # type: ignore[attr-defined]
        if not (fixed == fixed[:, :1]).all():
            return None
        values = fixed.copy()
        values.flags.writeable = False
        return values

    @functools.cached_property
    def sensor_noise_std(self) -> np.ndarray:
        """The sensor noise stds in schema.NOISY_MEASUREMENTS order. Not to be written:
        it stays writable because numba compiles a read-only array argument anew."""
        return np.array([self.sensor_noise[q] for q in NOISY_MEASUREMENTS], dtype=np.float64)

    @functools.cached_property
    def loss_model_index(self) -> int:
        """The index of v2v_loss_model in schema.LOSS_MODELS."""
        return LOSS_MODELS.index(self.v2v_loss_model)

    def shared(self) -> tuple:
        """The settings all rows of one batch must agree on (:data:`ROW_SHARED`)."""
        return (self.platoon.n_trucks, self.platoon.leader_saturation, self.dt, self.control, self.follower_baseline)


def make_task_config(**arguments: Any) -> TaskConfig:
    """Validate PlatoonEnv's arguments (defaults filled in); errors name the argument."""
    unknown = sorted(set(arguments) - set(TASK_DEFAULTS) - set(PLATOON_ARGUMENTS))
    if unknown:
        raise TypeError(f"unknown argument(s) {', '.join(unknown)}; "
                        f"allowed: {', '.join(PLATOON_ARGUMENTS + tuple(TASK_DEFAULTS))}")
    task = {**TASK_DEFAULTS, **{k: v for k, v in arguments.items() if k in TASK_DEFAULTS}}
    platoon = PlatoonConfig(**{k: v for k, v in arguments.items() if k in PLATOON_ARGUMENTS})
    m = platoon.n_trucks
    dt = check_number("dt", task["dt"], DT_BOUNDS, "s")
    duration = check_number("duration", task["duration"], DURATION_BOUNDS, "s")
    if duration < dt:
        raise ValueError(f"duration must be >= dt, got duration={duration} < dt={dt}")
    scenario, scenario_params = task["scenario"], task["scenario_params"]
    if not isinstance(scenario, str):
        raise ValueError(f"scenario must be a scenario name (str), got {scenario!r}")
    if scenario_params is not None and not isinstance(scenario_params, Mapping):
        raise ValueError(f"scenario_params must be a dict of the scenario's parameters, got {scenario_params!r}")
    check_scenario(scenario, dict(scenario_params or {}))
    control, ego = task["control"], task["ego"]
    if control not in CONTROL_MODES:
        raise ValueError(f"control must be one of {', '.join(map(repr, CONTROL_MODES))}, got {control!r}")
    if ego != "random":
        if isinstance(ego, bool) or not isinstance(ego, (int, np.integer)) or not 2 <= ego <= m:
            raise ValueError(f"ego must be a follower's truck number in 2..{m} (the leader is 1) or 'random', got {ego!r}")
        ego = int(ego) - 1
    from platoon_gym.baselines import BASELINE_NAMES  # the baselines build on this package: import late

    follower_baseline = task["follower_baseline"]
    if follower_baseline not in BASELINE_NAMES:
        raise ValueError(f"follower_baseline must be one of {', '.join(BASELINE_NAMES)}, got {follower_baseline!r}")
    std = check_number("initial_spacing_error_std", task["initial_spacing_error_std"], SPACING_STD_BOUNDS, "m")
    loss_model = task["v2v_loss_model"]
    if not isinstance(loss_model, str) or loss_model not in LOSS_MODELS:
        raise ValueError(f"v2v_loss_model must be one of {', '.join(map(repr, LOSS_MODELS))}, got {loss_model!r}")
    if loss_model == "gilbert_elliott":
        _check_bursts_can_give_the_loss(platoon)
    return TaskConfig(
        platoon=platoon, dt=dt, duration=duration, scenario=scenario, scenario_params=dict(scenario_params or {}),
        control=control, ego=ego, follower_baseline=follower_baseline,
        reward_weights=resolve_reward_weights(task["reward_weights"]), initial_spacing_error_std=std,
        v2v_loss_model=loss_model, sensor_noise=check_sensor_noise(task["sensor_noise"]),
    )


def check_sensor_noise(noise: Any) -> dict[str, float]:
    """``sensor_noise`` as a std per quantity of NOISY_MEASUREMENTS (0 where not given)."""
    if noise is None:
        return dict.fromkeys(NOISY_MEASUREMENTS, 0.0)
    if not isinstance(noise, Mapping):
        raise ValueError(f"sensor_noise must be a dict {{quantity: std}} over {', '.join(NOISY_MEASUREMENTS)}, "
                         f"got {noise!r}")
    unknown = sorted(set(noise) - set(NOISY_MEASUREMENTS))
    if unknown:
        raise ValueError(f"sensor_noise has unknown quantity {', '.join(map(str, unknown))}; "
                         f"allowed: {', '.join(NOISY_MEASUREMENTS)}")
    return {name: check_number(f"sensor_noise[{name!r}]", noise.get(name, 0.0), SENSOR_NOISE_BOUNDS,
                               SENSOR_NOISE_UNITS[name]) for name in NOISY_MEASUREMENTS}


def _check_bursts_can_give_the_loss(platoon: PlatoonConfig) -> None:
    """Bursts of mean length B lose at most B / (B + 1) of the messages (the link must
    recover between bursts): platoon_gym.comm.burst_transitions, per follower where both
    values are fixed, else for the worst pair the ranges allow."""
    from platoon_gym.comm import burst_transitions
    from platoon_gym.schema import TRUCK_PARAMETER_NAMES

    if platoon.draws and {"v2v_loss", "v2v_burst_length"} & set(platoon.randomize or {}):
        pairs = [(platoon.extremes("v2v_loss")[1], platoon.extremes("v2v_burst_length")[0])]
    else:
        fixed = platoon._draw_plan[0]  # type: ignore[attr-defined]
        loss, burst = (fixed[TRUCK_PARAMETER_NAMES.index(n), 0, 1:] for n in ("v2v_loss", "v2v_burst_length"))
        pairs = list(zip(loss.tolist(), burst.tolist()))
    for rate, burst in pairs:
        try:
            burst_transitions(rate, burst)
        except ValueError as exc:
            raise ValueError(f"v2v_loss_model='gilbert_elliott': {exc}") from None


def check_reset_options(options: Mapping[str, Any] | None) -> tuple[str | None, dict[str, Any] | None]:
    """Validate ``reset(options=...)``; returns (scenario, scenario_params) overrides."""
    if options is None:
        return None, None
    if not isinstance(options, Mapping):
        raise ValueError(f"options must be a dict with keys among {', '.join(RESET_OPTIONS)}, got {options!r}")
    unknown = sorted(set(options) - set(RESET_OPTIONS))
    if unknown:
        raise ValueError(f"reset options has unknown key(s) {', '.join(unknown)}; allowed: {', '.join(RESET_OPTIONS)}")
    scenario = options.get("scenario")
    params = options.get("scenario_params")
    if scenario is not None and not isinstance(scenario, str):
        raise ValueError(f"options['scenario'] must be a scenario name (str), got {scenario!r}")
    if params is not None and not isinstance(params, Mapping):
        raise ValueError(f"options['scenario_params'] must be a dict, got {params!r}")
    return scenario, (dict(params) if params is not None else None)
