"""Model files read without running code from them.

SB3's ``Algorithm.load`` rebuilds a model from the zip's ``data`` entry, whose
spaces, schedules and policy arguments are cloudpickle blobs, and
``VecNormalize.load`` unpickles a whole object: a crafted file of either kind
runs any code it likes while the policy still loads normally. A run folder of
platoon_gym does not need either:

* the architecture comes from ``config.yaml`` (algorithm, ``hyperparams``,
  ``policy_io``, number of controlled rows) through :func:`build_policy`;
* the weights come from the zip's ``policy.pth`` entries, read by
  ``torch.load(weights_only=True)`` (SB3's ``load_from_zip_file(load_data=False)``),
  which only rebuilds tensors and plain containers;
* the normalisation statistics are JSON (:class:`NormalizationStats`,
  ``vecnormalize.json``).

Anything else (a bare SB3 zip, a ``vecnormalize.pkl``) is code, not data, and
loads only with ``trust=True`` (``--trust-model-code``): :func:`require_trust`.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from platoon_gym.train import atomic

ALGOS = ("ppo", "sac", "td3")
#: the policies that read a flat Box observation (the only kind the platoon envs have)
POLICIES = ("MlpPolicy",)
NORMALIZATION_FILE = "vecnormalize.json"
LEGACY_NORMALIZATION_FILE = "vecnormalize.pkl"
NORMALIZATION_FORMAT = "platoon_gym/vecnormalize-1"


class UntrustedFileError(ValueError):
    """Loading the file would run code stored in it, and the caller did not say it trusts it."""


def require_trust(path: Path, what: str, trust: bool) -> None:
    if not trust:
        raise UntrustedFileError(
            f"{path}: {what}. Unpickling it runs whatever code it holds. Load it only if you trust where it "
            "came from, with trust=True (load_policy) or --trust-model-code (the command line)")


def algo_class(algo: str):
    from stable_baselines3 import PPO, SAC, TD3

    classes = {"ppo": PPO, "sac": SAC, "td3": TD3}
    if algo not in classes:
        raise ValueError(f"unknown algorithm {algo!r}; known: {', '.join(classes)}")
    return classes[algo]


# --- policies ----------------------------------------------------------------------------------


class _NoOptimizer:
    """The optimiser of a policy that only predicts. SB3 builds one with every policy,
    and a torch optimiser's first construction imports torch._dynamo: 1.4 s of the
    default report's 8 s."""

    def __init__(self, params: Any, **kwargs: Any) -> None:
        pass


def build_policy(algo: str, policy_kwargs: Mapping[str, Any], observation_space: Any, action_space: Any,
                 use_sde: bool = False, policy: str = "MlpPolicy") -> Any:
    """The SB3 policy network ``algo`` builds for these spaces and constructor
    ``policy_kwargs`` (activation functions as classes, see
    :func:`train.hyperparameters.algo_kwargs`), with untrained weights, for
    prediction only: it has no optimiser."""
    if policy not in POLICIES:
        raise ValueError(f"policy must be one of {', '.join(POLICIES)}, got {policy!r}")
    cls = algo_class(algo)
    kwargs = {**policy_kwargs, "optimizer_class": _NoOptimizer, "optimizer_kwargs": {}}
    if algo in ("ppo", "sac"):  # what PPO passes and SAC adds to the policy's arguments
        kwargs["use_sde"] = bool(use_sde)
    network = cls.policy_aliases[policy](observation_space, action_space, lambda _progress: 0.0, **kwargs)
    network.set_training_mode(False)
    return network


def read_weights(zip_path: Path) -> tuple[dict[str, Any], dict[str, Any]]:
    """(state dicts by module name, other torch variables) of an SB3 zip, read
    with ``torch.load(weights_only=True)``; nothing of the zip's pickled ``data`` is touched."""
    import zipfile

    from stable_baselines3.common.save_util import load_from_zip_file

    try:
        _, params, variables = load_from_zip_file(zip_path, device="cpu", load_data=False, print_system_info=False)
    except (zipfile.BadZipFile, ValueError, RuntimeError, OSError, EOFError, KeyError) as exc:
        raise ValueError(f"{zip_path}: not a readable stable-baselines3 model file ({type(exc).__name__}: {exc})") from None
    return params, variables or {}


def load_policy_weights(network: Any, zip_path: Path, where: str) -> None:
    """Put the trained policy weights of ``zip_path`` into ``network`` (exact match of every tensor)."""
    params, _ = read_weights(zip_path)
    if "policy" not in params:
        raise ValueError(f"{zip_path}: holds no policy weights (entries: {', '.join(params) or 'none'})")
    try:
        network.load_state_dict(params["policy"], strict=True)
    except RuntimeError as exc:
        raise ValueError(f"{zip_path}: its weights do not fit the policy that {where} describes: "
                         f"{str(exc).splitlines()[0]} (is the algorithm or policy_kwargs.net_arch different?)") from None


def restore_model(model: Any, zip_path: Path) -> None:
    """Every state dict (networks and optimisers) and torch variable (SAC's
    entropy coefficient) of ``zip_path`` into the freshly built ``model``."""
    from stable_baselines3.common.save_util import recursive_setattr

    params, variables = read_weights(zip_path)
    try:
        model.set_parameters(params, exact_match=True, device="cpu")
    except (ValueError, RuntimeError, KeyError) as exc:
        raise ValueError(f"{zip_path}: does not fit the model its run's config.yaml describes: {exc}") from None
    for name, value in variables.items():
        recursive_setattr(model, f"{name}.data", value.data)


# --- normalisation statistics ------------------------------------------------------------------


@dataclasses.dataclass(frozen=True, eq=False)  # arrays: compare fields, not objects
class NormalizationStats:
    """VecNormalize's statistics and settings, as data.

    ``normalize_obs`` is VecNormalize's: clip((x - mean) / sqrt(var + epsilon),
    -clip_obs, clip_obs) as float32."""

    norm_obs: bool
    norm_reward: bool
    clip_obs: float
    clip_reward: float
    gamma: float
    epsilon: float
    obs_mean: np.ndarray
    obs_var: np.ndarray
    obs_count: float
    return_mean: float
    return_var: float
    return_count: float

    @classmethod
    def of(cls, venv: Any) -> "NormalizationStats":
        """The statistics of a VecNormalize (read from its ``__dict__``: an unpickled one has no
        venv, and VecEnvWrapper's attribute lookup would recurse looking for it)."""
        state = vars(venv)
        obs_rms, ret_rms = state.get("obs_rms"), state["ret_rms"]  # no obs_rms where norm_obs is off
        empty = np.zeros(0)
        return cls(bool(state["norm_obs"]), bool(state["norm_reward"]), float(state["clip_obs"]),
                   float(state["clip_reward"]), float(state["gamma"]), float(state["epsilon"]),
                   np.array(obs_rms.mean, dtype=np.float64) if obs_rms is not None else empty,
                   np.array(obs_rms.var, dtype=np.float64) if obs_rms is not None else empty,
                   float(obs_rms.count) if obs_rms is not None else 0.0,
                   float(np.asarray(ret_rms.mean)), float(np.asarray(ret_rms.var)), float(ret_rms.count))

    def normalize_obs(self, obs: np.ndarray) -> np.ndarray:
        if not self.norm_obs:
            return np.asarray(obs, dtype=np.float32)
        x = (np.asarray(obs) - self.obs_mean) / np.sqrt(self.obs_var + self.epsilon)
        return np.clip(x, -self.clip_obs, self.clip_obs).astype(np.float32)

    def wrap(self, venv: Any, training: bool = True) -> Any:
        """A VecNormalize around ``venv`` that continues from these statistics."""
        from stable_baselines3.common.vec_env import VecNormalize

        wrapped = VecNormalize(venv, training=training, norm_obs=self.norm_obs, norm_reward=self.norm_reward,
                               clip_obs=self.clip_obs, clip_reward=self.clip_reward, gamma=self.gamma,
                               epsilon=self.epsilon)
        if self.norm_obs:
            if wrapped.obs_rms.mean.shape != self.obs_mean.shape:
                raise ValueError(f"normalisation statistics are for observations of shape {self.obs_mean.shape}, "
                                 f"the env's are {wrapped.obs_rms.mean.shape}")
            wrapped.obs_rms.mean, wrapped.obs_rms.var = self.obs_mean.copy(), self.obs_var.copy()
            wrapped.obs_rms.count = self.obs_count
        wrapped.ret_rms.mean, wrapped.ret_rms.var = np.float64(self.return_mean), np.float64(self.return_var)
        wrapped.ret_rms.count = self.return_count
        return wrapped

    def as_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {"format": NORMALIZATION_FORMAT}
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            out[field.name] = value.tolist() if isinstance(value, np.ndarray) else value
        return out

    def write(self, path: Path) -> None:
        # json writes a float64 as its shortest round-tripping repr: the file restores the statistics exactly
        atomic.write_text(path, json.dumps(self.as_json(), indent=1) + "\n")

    @classmethod
    def read(cls, path: Path) -> "NormalizationStats":
        try:
            data = json.loads(Path(path).read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise ValueError(f"{path}: not readable normalisation statistics ({type(exc).__name__}: {exc})") from None
        if not isinstance(data, dict) or data.get("format") != NORMALIZATION_FORMAT:
            raise ValueError(f"{path}: not a {NORMALIZATION_FORMAT} file")
        fields = {f.name: f for f in dataclasses.fields(cls)}
        missing = sorted(set(fields) - set(data))
        if missing:
            raise ValueError(f"{path}: missing field(s) {', '.join(missing)}")
        values: dict[str, Any] = {}
        for name in fields:
            value = data[name]
            if name in ("norm_obs", "norm_reward"):
                if not isinstance(value, bool):
                    raise ValueError(f"{path}: {name} must be true or false, got {value!r}")
            elif name in ("obs_mean", "obs_var"):
                try:
                    value = np.array(value, dtype=np.float64)
                except (TypeError, ValueError):
                    raise ValueError(f"{path}: {name} must be a list of numbers") from None
                if value.ndim < 1 or not np.isfinite(value).all() or (name == "obs_var" and (value < 0).any()):
                    raise ValueError(f"{path}: {name} must be a list of finite numbers{' >= 0' * (name == 'obs_var')}")
            else:
                ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
                positive = name in ("clip_obs", "clip_reward", "epsilon")
                if not ok or (positive and value <= 0) or (not positive and name != "return_mean" and value < 0):
                    raise ValueError(f"{path}: {name} must be a finite number{' > 0' if positive else ''}, got {value!r}")
                value = float(value)
            values[name] = value
        if values["obs_mean"].shape != values["obs_var"].shape:
            raise ValueError(f"{path}: obs_mean and obs_var differ in shape")
        return cls(**values)


def read_legacy_normalization(path: Path, trust: bool) -> NormalizationStats:
    """The statistics of an old run's pickled VecNormalize (only with ``trust``)."""
    import pickle

    require_trust(path, "a pickled VecNormalize (runs before vecnormalize.json)", trust)
    try:
        with open(path, "rb") as f:
            venv = pickle.load(f)
        return NormalizationStats.of(venv)
    except Exception as exc:  # noqa: BLE001 - any unpickling failure: name the file
        raise ValueError(f"{path}: not a readable VecNormalize pickle ({type(exc).__name__}: {exc})") from None
