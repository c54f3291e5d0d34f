"""The recipe of :mod:`platoon_gym.train.imitation` (train/hyperparams/imitation.yml):
its sections and keys, validated with errors that name the key, and the
platoons and disturbances the DAgger rollouts draw from it.

A recipe file is keyed by env id with a ``default`` entry, like the
algorithms' files; the env id's entry is merged over ``default`` section by
section (so an entry may override one key of ``fit`` and keep the rest).
Sections (every key is listed in :data:`RECIPE_KEYS`):

* ``expert``: the MPC that labels every visited observation row
  (``make_baseline("mpc", ...)`` options: layout, horizon, prediction,
  margin, reward_weights);
* ``network``: the SB3 PPO MlpPolicy's ``policy_kwargs`` (net_arch,
  activation_fn, log_std_init), so PPO can fine-tune the clone and
  :func:`platoon_gym.train.policies.load_policy` rebuilds it from config.yaml;
* ``policy_io``: :class:`~platoon_gym.train.policy_io.PolicyIO` (action
  ``physical`` only, no residual, no deadzone: the network commands u itself);
* ``dagger``: iterations, platoons per iteration, platoon lengths, the share of
  followers the expert drives per iteration (``beta``), episode length, the
  wall-time cap;
* ``fit``: the torch loop (epochs, batch size, learning rates);
* ``platoons``: the training distribution of lags, headways, orderings and
  input limits;
* ``scenarios``: {scenario: weight} of the leader's disturbance, and
  ``brake_depth``, the range brakes are drawn from (the curriculum over brake
  depths: iteration k draws up to the k-th of ``brake_depth_schedule``).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from platoon_gym.train.envs import draw_scenario
from platoon_gym.train.hyperparameter_types import HyperparameterError
from platoon_gym.train.safe_yaml import read_yaml
from platoon_gym.train.suites import LIMITS

RECIPE_FILE = Path(__file__).resolve().parent / "hyperparams" / "imitation.yml"
#: section -> allowed keys (each with its meaning, for the error messages and the docs)
RECIPE_KEYS: dict[str, dict[str, str]] = {
    "expert": {"layout": "centralised or local", "horizon": "periods", "prediction": "hold, hold_command, worst_case",
               "margin": "m", "reward_weights": "{term: weight} of the MPC's cost"},
    "network": {"net_arch": "layer widths", "activation_fn": "tanh, relu, ...", "log_std_init": "PPO's initial log std"},
    "policy_io": {"action_scale": "m/s^2 per unit of network output", "columns": "observation columns read"},
    "dagger": {"iterations": "rollout + fit rounds", "platoons": "platoons per round", "n_trucks": "lengths, cycled",
               "beta": "share of followers the expert drives, per round (the last repeats)",
               "duration": "episode length [s]", "dt": "control period [s]", "time_budget_s": "wall-time cap [s]"},
    "fit": {"epochs_per_iteration": "passes over the aggregate data after each round", "final_epochs": "passes at the end",
            "batch_size": "rows per step", "learning_rate": "Adam's first rate", "final_learning_rate": "its last rate",
            "max_steps_per_iteration": "cap on optimiser steps per round"},
    "platoons": {"tau": "[low, high] s", "h": "[low, high] s", "orderings": "{ordering: weight}",
                 "limits": "{level: weight}: levels of train/suites.py LIMITS, or 'random'",
                 "random_limits": "{u_max: [low, high], u_min: [low, high]} per truck for 'random'",
                 "weak_leader_u_min": "[low, high]: the leader's braking limit under weak_followers",
                 "initial_spacing_error_std": "list of stds [m], one drawn per platoon"},
    "scenarios": {"weights": "{scenario: weight}", "brake_depth": "[low, high] m/s^2",
                  "brake_depth_schedule": "highest depth per round (the last repeats); null: brake_depth's"},
}
ORDERINGS = ("random", "ascending", "descending", "followers_ascending", "homogeneous")
SCENARIO_NAMES = ("brake", "sinusoid", "random", "stop_and_go", "step")
LIMIT_LEVELS = (*LIMITS, "random")


def _error(where: str, message: str) -> HyperparameterError:
    return HyperparameterError(f"{where}: {message}")


def _number(where: str, value: Any, low: float = -math.inf, high: float = math.inf, integer: bool = False) -> float:
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    if not ok or not (low <= value <= high) or (integer and int(value) != value):
        kind = "an integer" if integer else "a number"
        raise _error(where, f"must be {kind} in [{low:g}, {high:g}], got {value!r}")
    return int(value) if integer else float(value)


def _range(where: str, value: Any, low: float, high: float) -> tuple[float, float]:
    if not isinstance(value, (list, tuple)) or len(value) != 2:
        raise _error(where, f"must be a [low, high] pair, got {value!r}")
    lo, hi = (_number(where, v, low, high) for v in value)
    if lo > hi:
        raise _error(where, f"needs low <= high, got {value!r}")
    return lo, hi


def _weights(where: str, value: Any, allowed: tuple[str, ...]) -> dict[str, float]:
    if not isinstance(value, dict) or not value:
        raise _error(where, f"must be a non-empty mapping {{name: weight}} over {', '.join(allowed)}, got {value!r}")
    for name, weight in value.items():
        if name not in allowed:
            raise _error(where, f"unknown name {name!r}; known: {', '.join(allowed)}")
        _number(f"{where}.{name}", weight, 0.0)
    if sum(value.values()) <= 0:
        raise _error(where, "weights sum to 0")
    return {k: float(v) for k, v in value.items()}


def validate_recipe(recipe: Mapping[str, Any], where: str) -> dict[str, Any]:
    """``recipe`` checked key by key (HyperparameterError naming the first bad one)."""
    if not isinstance(recipe, dict):
        raise _error(where, f"expected a mapping of sections, got {recipe!r}")
    for section, entry in recipe.items():
        if section not in RECIPE_KEYS:
            raise _error(where, f"unknown section {section!r}; sections: {', '.join(RECIPE_KEYS)}")
        if not isinstance(entry, dict):
            raise _error(f"{where}: {section}", f"must be a mapping, got {entry!r}")
        for key in entry:
            if key not in RECIPE_KEYS[section]:
                raise _error(where, f"unknown key {section}.{key}; allowed: {', '.join(RECIPE_KEYS[section])}")
    missing = [s for s in RECIPE_KEYS if s not in recipe]
    if missing:
        raise _error(where, f"missing section(s) {', '.join(missing)}")
    d, f, p, s = recipe["dagger"], recipe["fit"], recipe["platoons"], recipe["scenarios"]
    at = lambda name: f"{where}: {name}"  # noqa: E731
    for key, low in (("iterations", 1), ("platoons", 1)):
        _number(at(f"dagger.{key}"), d.get(key), low, 10**6, integer=True)
    lengths = d.get("n_trucks")
    if not isinstance(lengths, list) or not lengths:
        raise _error(at("dagger.n_trucks"), f"must be a non-empty list of platoon lengths, got {lengths!r}")
    for n in lengths:
        _number(at("dagger.n_trucks"), n, 2, 100, integer=True)
    beta = d.get("beta")
    if not isinstance(beta, list) or not beta:
        raise _error(at("dagger.beta"), f"must be a non-empty list of shares in [0, 1], got {beta!r}")
    for b in beta:
        _number(at("dagger.beta"), b, 0.0, 1.0)
    _number(at("dagger.duration"), d.get("duration"), 0.1, 3600.0)
    _number(at("dagger.dt"), d.get("dt"), 1e-3, 1.0)
    _number(at("dagger.time_budget_s"), d.get("time_budget_s"), 1.0, 86400.0)
    for key in ("epochs_per_iteration", "final_epochs"):
        _number(at(f"fit.{key}"), f.get(key), 0, 10**6, integer=True)
    _number(at("fit.batch_size"), f.get("batch_size"), 1, 10**7, integer=True)
    _number(at("fit.max_steps_per_iteration"), f.get("max_steps_per_iteration"), 1, 10**9, integer=True)
    for key in ("learning_rate", "final_learning_rate"):
        _number(at(f"fit.{key}"), f.get(key), 1e-9, 1.0)
    _range(at("platoons.tau"), p.get("tau"), 0.05, 100.0)
    _range(at("platoons.h"), p.get("h"), 0.05, 10.0)
    _weights(at("platoons.orderings"), p.get("orderings"), ORDERINGS)
    _weights(at("platoons.limits"), p.get("limits"), LIMIT_LEVELS)
    limits = p.get("random_limits")
    if not isinstance(limits, dict) or set(limits) != {"u_max", "u_min"}:
        raise _error(at("platoons.random_limits"), f"must be {{u_max: [low, high], u_min: [low, high]}}, got {limits!r}")
    _range(at("platoons.random_limits.u_max"), limits["u_max"], 1e-3, 1000.0)
    _range(at("platoons.random_limits.u_min"), limits["u_min"], -1000.0, -1e-3)
    _range(at("platoons.weak_leader_u_min"), p.get("weak_leader_u_min"), -1000.0, -1e-3)
    stds = p.get("initial_spacing_error_std")
    if not isinstance(stds, list) or not stds:
        raise _error(at("platoons.initial_spacing_error_std"), f"must be a non-empty list of stds [m], got {stds!r}")
    for std in stds:
        _number(at("platoons.initial_spacing_error_std"), std, 0.0, 10.0)
    _weights(at("scenarios.weights"), s.get("weights"), SCENARIO_NAMES)
    _range(at("scenarios.brake_depth"), s.get("brake_depth"), 0.0, 50.0)
    schedule = s.get("brake_depth_schedule")
    if schedule is not None:
        if not isinstance(schedule, list) or not schedule:
            raise _error(at("scenarios.brake_depth_schedule"), f"must be null or a non-empty list, got {schedule!r}")
        for depth in schedule:
            _number(at("scenarios.brake_depth_schedule"), depth, 0.0, 50.0)
    try:
        from platoon_gym.train.policy_io import PolicyIO

        PolicyIO.from_config({**recipe["policy_io"], "action": "physical"}, where=at("policy_io"))
    except ValueError as exc:
        raise HyperparameterError(str(exc)) from None
    return dict(recipe)


def resolve_recipe(env_id: str, path: Path | None = None,
                   overrides: Mapping[str, Mapping[str, Any]] | None = None) -> tuple[dict[str, Any], str]:
    """(recipe, source): ``default`` merged with the env id's entry and ``overrides``,
    section by section, validated. ``source`` names the file and entry without a machine path
    for the built-in file."""
    path = Path(path) if path is not None else RECIPE_FILE
    try:
        data = read_yaml(path)
    except ValueError as exc:
        raise HyperparameterError(str(exc)) from None
    if not isinstance(data, dict) or ("default" not in data and env_id not in data):
        raise HyperparameterError(f"{path}: expected a mapping with a 'default' or {env_id!r} entry")
    recipe: dict[str, Any] = {}
    for entry in (data.get("default") or {}, data.get(env_id) or {}, overrides or {}):
        if not isinstance(entry, dict):
            raise HyperparameterError(f"{path}: every entry must be a mapping of sections, got {entry!r}")
        for section, values in entry.items():
            if isinstance(values, dict) and isinstance(recipe.get(section), dict):
                recipe[section] = {**recipe[section], **values}
            else:
                recipe[section] = values
    entry_name = env_id if env_id in data else "default"
    name = "platoon_gym.train/hyperparams/imitation.yml" if path.resolve() == RECIPE_FILE else path.as_posix()
    source = f"{name} [{entry_name}]"
    return validate_recipe(recipe, source), source


# --- the platoons of one DAgger round -----------------------------------------------------------


def _choice(rng: np.random.Generator, weights: Mapping[str, float]) -> str:
    names = list(weights)
    p = np.asarray([weights[n] for n in names], dtype=np.float64)
    return names[int(rng.choice(len(names), p=p / p.sum()))]


def draw_limits(rng: np.random.Generator, level: str, n_trucks: int, platoons: Mapping[str, Any]) -> dict[str, list[float]]:
    """Per-truck u_min, u_max (leader first) of a limit level."""
    if level == "random":
        r = platoons["random_limits"]
        return {"u_max": rng.uniform(*r["u_max"], n_trucks).tolist(), "u_min": rng.uniform(*r["u_min"], n_trucks).tolist()}
    values = dict(LIMITS[level])
    leader = values.pop("leader_u_min", None)
    u_min = [float(values["u_min"])] * n_trucks
    if leader is not None:  # weak followers: the leader out-brakes them, by a drawn margin
        u_min[0] = float(rng.uniform(*platoons["weak_leader_u_min"]))
    return {"u_max": [float(values["u_max"])] * n_trucks, "u_min": u_min}


def draw_tau(rng: np.random.Generator, ordering: str, n_trucks: int, low: float, high: float) -> list[float]:
    if ordering == "homogeneous":  # one drawn lag for every truck (the thesis's 1 s is never drawn exactly)
        return [float(rng.uniform(low, high))] * n_trucks
    tau = rng.uniform(low, high, n_trucks)
    if ordering == "ascending":
        tau = np.sort(tau)
    elif ordering == "descending":
        tau = np.sort(tau)[::-1]
    elif ordering == "followers_ascending":
        tau[1:] = np.sort(tau[1:])
    return tau.tolist()


def max_brake_depth(recipe: Mapping[str, Any], iteration: int) -> float:
    s = recipe["scenarios"]
    schedule = s.get("brake_depth_schedule")
    return float(s["brake_depth"][1] if not schedule else schedule[min(iteration, len(schedule) - 1)])


def draw_platoon(rng: np.random.Generator, recipe: Mapping[str, Any], n_trucks: int, iteration: int) -> dict[str, Any]:
    """PlatoonEnv keyword arguments of one training platoon and its disturbance."""
    p, s = recipe["platoons"], recipe["scenarios"]
    ordering, level = _choice(rng, p["orderings"]), _choice(rng, p["limits"])
    scenario = draw_scenario(_choice(rng, s["weights"]), rng)
    if scenario["scenario"] == "brake":
        low = s["brake_depth"][0]
        scenario["scenario_params"]["depth"] = float(rng.uniform(low, max(low, max_brake_depth(recipe, iteration))))
    stds = p["initial_spacing_error_std"]
    return {"n_trucks": n_trucks, "tau": draw_tau(rng, ordering, n_trucks, *p["tau"]),
            "h": float(rng.uniform(*p["h"])), **draw_limits(rng, level, n_trucks, p),
            "initial_spacing_error_std": float(stds[int(rng.integers(len(stds)))]), **scenario,
            "duration": float(recipe["dagger"]["duration"]), "dt": float(recipe["dagger"]["dt"])}
