"""Training hyperparameters: the zoo-style YAML per algorithm
(train/hyperparams/<algo>.yml, keyed by env id with a 'default' entry), every
key validated against the algorithm's constructor, and the constructor
arguments built from them (schedules, activation functions, action noise).
"""

from __future__ import annotations

import dataclasses
import difflib
import os
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from platoon_gym.train.envs import SUITE_WEIGHTS
from platoon_gym.train.hyperparameter_types import (HYPERPARAMETER_TYPES, NORMALIZE_TYPES, POLICY_KWARGS_TYPES,
                                                    HyperparameterError, check_types)
from platoon_gym.train.policy_io import PolicyIO
from platoon_gym.train.safe_yaml import read_yaml
from platoon_gym.train.serialization import ALGOS, algo_class

__all__ = ["HyperparameterError", "algo_kwargs", "check_algo", "policy_constructor_kwargs", "resolve_hyperparams",
           "scenario_weights", "validate_hyperparams"]

HYPERPARAMS_DIR = Path(__file__).resolve().parent / "hyperparams"
#: how a run records a built-in file: by the package and the data folder it is installed in
#: (pyproject.toml package-data), the same on every machine, never by the path it has on one
BUILTIN_HYPERPARAMS = "platoon_gym.train/hyperparams"

#: keys of a hyperparameter entry that are not constructor arguments of the algorithm
META_KEYS = {
    "n_envs": "number of parallel envs (one PlatoonSB3VecEnv batch; DummyVecEnv for other ids)",
    "policy": "SB3 policy name, e.g. MlpPolicy",
    "n_timesteps": "default number of timesteps when -n is not given",
    "normalize": "false, true, or a mapping of VecNormalize arguments (norm_obs, norm_reward, clip_obs, clip_reward, gamma)",
    "policy_io": "the fixed observation/action layer, see train.policies.PolicyIO",
    "scenario_randomization": "null, 'suite' or {scenario: weight}: draw a scenario at every training reset",
    "env_kwargs": "env arguments (the command line's --env-kwargs override them)",
    "noise_type": "TD3/SAC action noise: 'normal' or 'ornstein-uhlenbeck'",
    "noise_std": "std of the action noise",
}
#: constructor arguments we never take from YAML (set by train.train)
_RESERVED = {"self", "policy", "env", "verbose", "seed", "device", "_init_setup_model", "tensorboard_log",
             "action_noise", "rollout_buffer_class", "replay_buffer_class", "replay_buffer_kwargs", "rollout_buffer_kwargs"}


def activations() -> dict[str, Any]:
    """policy_kwargs.activation_fn name -> torch.nn class."""
    import torch.nn as nn

    return {"tanh": nn.Tanh, "relu": nn.ReLU, "elu": nn.ELU, "leaky_relu": nn.LeakyReLU,
            "gelu": nn.GELU, "silu": nn.SiLU, "sigmoid": nn.Sigmoid}


def check_algo(algo: str) -> str:
    if algo not in ALGOS:
        close = difflib.get_close_matches(str(algo).lower(), ALGOS, n=1, cutoff=0.3)
        hint = f"; did you mean {close[0]!r}?" if close else ""
        raise ValueError(f"unknown algorithm {algo!r}{hint} Known: {', '.join(ALGOS)}")
    return algo


def algo_keys(algo: str) -> set[str]:
    import inspect

    return set(inspect.signature(algo_class(algo).__init__).parameters) - _RESERVED


def read_hyperparams_file(path: Path) -> dict[str, Any]:
    """A zoo-style file {env id or 'default': {key: value}}, read as plain YAML data (no aliases)."""
    try:
        data = read_yaml(path)
    except ValueError as exc:
        raise HyperparameterError(str(exc)) from None
    if not isinstance(data, dict):
        raise HyperparameterError(f"{path}: expected a mapping of env id -> hyperparameters, got {type(data).__name__}")
    for key, entry in data.items():
        if not isinstance(entry, dict):
            raise HyperparameterError(f"{path}: entry {key!r} must be a mapping of hyperparameters, got {entry!r}")
    return data


@dataclasses.dataclass(frozen=True)
class HyperparamsSource:
    """The YAML file and the entry a run's hyperparameters come from."""

    path: Path
    entry: str  # the env id, or 'default'

    def __str__(self) -> str:
        """The file as it was opened and the entry, for messages to the user who named it."""
        return f"{self.path} [{self.entry}]"

    def recorded(self, run_dir: Path) -> str:
        """The form a run folder keeps (config.yaml's ``hyperparams_source``), which
        holds no machine path: ``platoon_gym.train/hyperparams/<file> [<entry>]``
        for a built-in file, else the file's path relative to ``run_dir``."""
        path = self.path.resolve()
        if path.is_relative_to(HYPERPARAMS_DIR):
            name = f"{BUILTIN_HYPERPARAMS}/{path.relative_to(HYPERPARAMS_DIR).as_posix()}"
        else:
            try:
                name = Path(os.path.relpath(path, Path(run_dir).resolve())).as_posix()
            except ValueError:  # another drive on Windows: no relative path exists; keep the user's own spelling
                name = self.path.as_posix()
        return f"{name} [{self.entry}]"


def resolve_hyperparams(algo: str, env_id: str, path: Path | None = None,
                        overrides: Mapping[str, Any] | None = None) -> tuple[dict[str, Any], HyperparamsSource]:
    """The 'default' entry updated with the env id's entry, then ``overrides``;
    every key validated. Returns (hyperparams, source); ``path`` None is the
    built-in train/hyperparams/<algo>.yml."""
    path = Path(path) if path is not None else HYPERPARAMS_DIR / f"{algo}.yml"
    data = read_hyperparams_file(path)
    if "default" not in data and env_id not in data:
        raise HyperparameterError(f"{path}: no entry for {env_id!r} and no 'default' entry")
    hyper = dict(data.get("default") or {})
    hyper.update(data.get(env_id) or {})
    hyper.update(dict(overrides or {}))
    source = HyperparamsSource(path, env_id if env_id in data else "default")
    validate_hyperparams(algo, hyper, str(source))
    return hyper, source


def validate_hyperparams(algo: str, hyper: Mapping[str, Any], where: str) -> None:
    allowed = algo_keys(algo) | set(META_KEYS)
    for key, value in hyper.items():
        if key not in allowed:
            close = difflib.get_close_matches(key, sorted(allowed), n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise HyperparameterError(f"{where}: unknown key {key!r} for {algo}{hint}")
    check_types(hyper, HYPERPARAMETER_TYPES, where)
    if isinstance(hyper.get("ent_coef"), str) and algo != "sac":  # only SAC learns its entropy coefficient
        raise HyperparameterError(f"{where}: ent_coef {hyper['ent_coef']!r} ('auto') is SAC's; {algo} takes a "
                                  "number >= 0")
    pk = hyper.get("policy_kwargs") or {}
    if not isinstance(pk, dict):
        raise HyperparameterError(f"{where}: policy_kwargs must be a mapping, got {pk!r}")
    for key in pk:
        if key not in POLICY_KWARGS_TYPES:
            raise HyperparameterError(f"{where}: unknown key policy_kwargs.{key}; allowed: {', '.join(POLICY_KWARGS_TYPES)}")
    check_types(pk, POLICY_KWARGS_TYPES, where, "policy_kwargs.")
    normalize = hyper.get("normalize", False)
    if isinstance(normalize, dict):
        for key in normalize:
            if key not in NORMALIZE_TYPES:
                raise HyperparameterError(f"{where}: unknown key normalize.{key}; allowed: {', '.join(NORMALIZE_TYPES)}")
        check_types(normalize, NORMALIZE_TYPES, where, "normalize.")
    elif not isinstance(normalize, bool):
        raise HyperparameterError(f"{where}: normalize must be true, false or a mapping, got {normalize!r}")
    try:
        PolicyIO.from_config(hyper.get("policy_io"), where=f"{where}: policy_io")
    except ValueError as exc:
        raise HyperparameterError(str(exc)) from None
    scenario_weights(hyper.get("scenario_randomization"), where)
    if not isinstance(hyper.get("env_kwargs") or {}, dict):
        raise HyperparameterError(f"{where}: env_kwargs must be a mapping")


def scenario_weights(spec: Any, where: str = "scenario_randomization") -> dict[str, float] | None:
    """The ``scenario_randomization`` hyperparameter as {scenario: weight}, or None (off)."""
    if spec is None or spec is False:
        return None
    if spec == "suite" or spec is True:
        return dict(SUITE_WEIGHTS)
    if isinstance(spec, dict):
        for name, weight in spec.items():
            if name not in SUITE_WEIGHTS:
                raise HyperparameterError(f"{where}: scenario_randomization has unknown scenario {name!r}; "
                                          f"known: {', '.join(SUITE_WEIGHTS)}")
            if not isinstance(weight, (int, float)) or isinstance(weight, bool) or weight < 0:
                raise HyperparameterError(f"{where}: scenario_randomization weight of {name!r} must be a number >= 0")
        if sum(spec.values()) <= 0:
            raise HyperparameterError(f"{where}: scenario_randomization weights sum to 0")
        return {k: float(v) for k, v in spec.items()}
    raise HyperparameterError(f"{where}: scenario_randomization must be null, 'suite' or a mapping, got {spec!r}")


def _schedule(value: Any) -> Any:
    if isinstance(value, str) and value.startswith("lin_"):
        initial = float(value[4:])
        return lambda progress_remaining: progress_remaining * initial
    return value


def policy_constructor_kwargs(hyper: Mapping[str, Any], where: str = "hyperparams") -> dict[str, Any]:
    """The policy's constructor arguments of ``hyper['policy_kwargs']`` (activation functions as classes)."""
    pk = dict(hyper.get("policy_kwargs") or {})
    if not isinstance(hyper.get("policy_kwargs") or {}, dict):
        raise HyperparameterError(f"{where}: policy_kwargs must be a mapping")
    check_types(pk, POLICY_KWARGS_TYPES, where, "policy_kwargs.")
    if "activation_fn" in pk:
        pk["activation_fn"] = activations()[pk["activation_fn"]]
    return pk


def algo_kwargs(algo: str, hyper: Mapping[str, Any], action_dim: int) -> dict[str, Any]:
    """Constructor arguments for the algorithm class from validated hyperparameters."""
    kwargs = {k: _schedule(v) if k in ("learning_rate", "clip_range") else v
              for k, v in hyper.items() if k not in META_KEYS and k != "policy_kwargs"}
    pk = policy_constructor_kwargs(hyper)
    if pk:
        kwargs["policy_kwargs"] = pk
    if "train_freq" in kwargs and isinstance(kwargs["train_freq"], list):
        kwargs["train_freq"] = tuple(kwargs["train_freq"])
    noise_type = hyper.get("noise_type")
    if noise_type and algo in ("sac", "td3"):
        from stable_baselines3.common.noise import NormalActionNoise, OrnsteinUhlenbeckActionNoise

        cls = NormalActionNoise if noise_type == "normal" else OrnsteinUhlenbeckActionNoise
        std = float(hyper.get("noise_std", 0.1))
        kwargs["action_noise"] = cls(mean=np.zeros(action_dim), sigma=std * np.ones(action_dim))
    return kwargs
