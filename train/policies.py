"""Load any policy the evaluation code can run: an analytic baseline by name, or
a model trained by :mod:`platoon_gym.train.train` (a run folder, a ``pretrained/<name>``
folder, a checkpoint folder, or a ``model.zip`` inside one).

    policy = load_policy("static_feedback", dt=env.unwrapped.dt)
    policy = load_policy("pretrained/ppo_local_heterogeneous", dt=env.unwrapped.dt)
    check_policy_matches_env(policy, env)
    action, state = policy.predict(obs, state, episode_start, deterministic=True)

The contract of the returned object: a ``name`` attribute and SB3's
``predict(observation, state=None, episode_start=None, deterministic=True)``,
taking the raw observations of the PlatoonGym envs, ``(n_followers, N_FEATURES)``
or batched ``(n_envs, n_followers, N_FEATURES)``, and returning normalised env
actions shaped ``observation.shape[:-1]`` (beyond [-1, 1] = a demand beyond the
limit, which the env saturates, as for the baselines). A learned policy sees the
observation through its :class:`~platoon_gym.train.policy_io.PolicyIO`.

A run folder loads without unpickling anything (:mod:`platoon_gym.train.serialization`):
the network is rebuilt from ``config.yaml`` and filled with the zip's weights, read
with ``torch.load(weights_only=True)``; the normalisation statistics are JSON. A
bare SB3 zip or a pickled ``vecnormalize.pkl`` loads only with ``trust=True``.

Set-ups: a *local* policy (trained in ``control="ego"``: one row in, one action
out) is applied to every follower row independently, so it drives a platoon of
any length. A *centralised* policy (``control="all"``) maps all rows at once
and only fits the number of followers it was trained on.
"""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Any, Mapping

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from platoon_gym.baselines.policy import validate_observation
from platoon_gym.observation import N_FEATURES
from platoon_gym.schema import OBSERVATION_NAMES
from platoon_gym.train import serialization
from platoon_gym.train.policy_io import PolicyIO
from platoon_gym.train.safe_yaml import read_yaml_mapping
from platoon_gym.train.serialization import ALGOS, NormalizationStats, algo_class

__all__ = ["ALGOS", "LearnedPolicy", "check_policy_matches_env", "load_policy", "read_run_config"]


class LearnedPolicy:
    """A trained SB3 model behind the baselines' ``predict`` (see the module docstring)."""

    stateful = False

    def __init__(self, model: Any, io: PolicyIO, setup: str, n_followers: int, name: str,
                 obs_normalizer: Any = None, dt: float | None = None, config: Mapping[str, Any] | None = None) -> None:
        self.model = model
        self.io = io
        self.setup = setup
        self.n_followers = int(n_followers)  # rows the network takes at once (1 for local)
        self.name = name
        self.obs_normalizer = obs_normalizer
        self.dt = dt
        self.config = dict(config or {})

    def __repr__(self) -> str:
        return f"LearnedPolicy({self.name!r}, setup={self.setup!r}, followers={self.n_followers if self.setup == 'centralised' else 'any'})"

    def _network_input(self, obs: np.ndarray) -> np.ndarray:
        x = self.io.scale_observation(obs)
        if self.obs_normalizer is not None:
            x = np.asarray(self.obs_normalizer.normalize_obs(x), dtype=np.float32)
        return x

    def predict(self, observation: np.ndarray, state: Any = None, episode_start: Any = None,
                deterministic: bool = True) -> tuple[np.ndarray, None]:
        obs = validate_observation(observation)  # the same checks as the analytic baselines'
        if obs.ndim < 2:
            raise ValueError(
                f"observation must have shape (n_followers, {N_FEATURES}) or (n_envs, n_followers, {N_FEATURES}), "
                f"got shape {obs.shape}"
            )
        if self.setup == "local":
            rows = obs.reshape(-1, 1, N_FEATURES)
            network, _ = self.model.predict(self._network_input(rows), deterministic=deterministic)
            network = np.asarray(network).reshape(obs.shape[:-1])
        else:
            if obs.shape[-2] != self.n_followers:
                raise ValueError(
                    f"centralised policy {self.name!r} was trained on {self.n_followers} followers "
                    f"(a {self.n_followers + 1}-truck platoon), but the observation holds {obs.shape[-2]} followers; "
                    "train a local (ego) policy to drive platoons of any length"
                )
            batch = obs.reshape(-1, self.n_followers, N_FEATURES)
            network, _ = self.model.predict(self._network_input(batch), deterministic=deterministic)
            network = np.asarray(network).reshape(obs.shape[:-1])
        return np.asarray(self.io.env_action(network, obs), dtype=np.float64), None


# --- loading -----------------------------------------------------------------------------------

#: config.yaml keys a run folder must have to be rebuilt without its pickled data
RUN_KEYS = ("algo", "setup", "hyperparams", "policy_io", "n_controlled")
#: checkpoint folders hold this manifest (platoon_gym.train.checkpoints)
CHECKPOINT_MANIFEST = "checkpoint.json"
#: a folder written by platoon_gym.train.rllib_support.train_rllib holds this file (its POLICY_FILE; a test
#: checks the two agree): named here so that loading an SB3 run never imports the RLlib module
RLLIB_POLICY_FILE = "rllib_policy.yaml"


def read_run_config(run_dir: Path) -> dict[str, Any]:
    return read_yaml_mapping(Path(run_dir) / "config.yaml")


def _resolve_model_path(spec: str) -> tuple[Path, Path | None]:
    """(model.zip, run folder or None) of a run folder, a checkpoint folder or a .zip path."""
    from platoon_gym.train.checkpoints import newest_checkpoint

    path = Path(spec)
    if path.is_file() or (path.suffix != ".zip" and Path(spec + ".zip").is_file()):
        model = path if path.is_file() else Path(spec + ".zip")
        return model, _run_folder_of(model.parent)
    if path.is_dir():
        run_dir = _run_folder_of(path)
        if (path / "model.zip").is_file() and not (path == run_dir and _unfinished(run_dir)):
            return path / "model.zip", run_dir
        checkpoint = newest_checkpoint(path) if run_dir == path else None
        if checkpoint is not None:
            warnings.warn(f"run {path} did not finish (config.yaml: status {read_run_config(path).get('status')!r}); "
                          f"loading its newest checkpoint, {checkpoint.name}", stacklevel=3)
            return checkpoint / "model.zip", run_dir
        raise FileNotFoundError(f"{path} holds no model.zip and no complete checkpoint (is it a run folder of "
                                "platoon-train?)")
    raise FileNotFoundError(f"no such policy: {spec!r} is neither a baseline name nor a run folder / model.zip")


def _run_folder_of(folder: Path) -> Path | None:
    """The run folder whose config.yaml describes the model files in ``folder``: ``folder``
    itself, or for a checkpoint folder (``<run>/checkpoints/<step>``) the run two levels up."""
    if (folder / "config.yaml").is_file():
        return folder
    if (folder / CHECKPOINT_MANIFEST).is_file() and (folder.parent.parent / "config.yaml").is_file():
        return folder.parent.parent
    return None


def _unfinished(run_dir: Path) -> bool:
    """A run killed before its end (status still 'running'): its model.zip, if any, may be an older one."""
    try:
        return read_run_config(run_dir).get("status") == "running"
    except ValueError:
        return False


def _check_model_spaces(model: Any, setup: str, n_followers: int | None, io: PolicyIO, where: str) -> int:
    obs_space, act_space = model.observation_space, model.action_space
    n_columns = len(io.columns)
    if not (isinstance(obs_space, spaces.Box) and len(obs_space.shape) == 2 and obs_space.shape[1] == n_columns
            and isinstance(act_space, spaces.Box) and act_space.shape == obs_space.shape[:1]):
        raise ValueError(
            f"{where}: model spaces do not match its PlatoonGym columns: observation {obs_space}, action {act_space} "
            f"(expected observation (n_controlled, {n_columns}) and action (n_controlled,))"
        )
    rows = obs_space.shape[0]
    if setup == "local" and rows != 1:
        raise ValueError(f"{where}: config says local (ego) set-up but the model takes {rows} rows, not 1")
    if n_followers is not None and setup == "centralised" and rows != n_followers:
        raise ValueError(f"{where}: config says {n_followers} controlled followers but the model takes {rows}")
    return rows


def load_normalization(folder: Path, config: Mapping[str, Any], trust: bool, where: str) -> NormalizationStats | None:
    """The observation statistics a run's network reads through (None when it
    normalised no observations): ``vecnormalize.json`` in ``folder``, or an old
    run's ``vecnormalize.pkl`` with ``trust``."""
    from platoon_gym.train.envs import normalize_kwargs

    normalize = config.get("normalize", config.get("hyperparams", {}).get("normalize", False))
    if not normalize:
        return None
    json_path, pickle_path = folder / serialization.NORMALIZATION_FILE, folder / serialization.LEGACY_NORMALIZATION_FILE
    if json_path.is_file():
        stats = NormalizationStats.read(json_path)
    elif pickle_path.is_file():
        stats = serialization.read_legacy_normalization(pickle_path, trust)
    elif normalize_kwargs(normalize)["norm_obs"]:
        raise FileNotFoundError(f"{where} says normalize: {normalize!r} (observations normalised in training), "
                                f"but {folder} holds no {serialization.NORMALIZATION_FILE}: without its statistics "
                                "the network would read other inputs than it was trained on")
    else:
        return None
    return stats if stats.norm_obs else None


def _load_run_model(model_path: Path, run_dir: Path, config: Mapping[str, Any], trust: bool) -> tuple[Any, PolicyIO, str, int, Any]:
    """(network, io, setup, rows, normaliser) of a run folder's model, rebuilt from config.yaml."""
    from platoon_gym.train.hyperparameters import HyperparameterError, policy_constructor_kwargs

    where = str(run_dir / "config.yaml")
    missing = [key for key in RUN_KEYS if key not in config]
    if missing:
        raise ValueError(f"{where}: missing {', '.join(missing)}; a model without them can only be loaded "
                         "as a bare SB3 zip (with trust=True)")
    algo, setup, hyper = config["algo"], config["setup"], config["hyperparams"]
    if algo not in ALGOS or setup not in ("local", "centralised") or not isinstance(hyper, dict):
        raise ValueError(f"{where}: algo must be one of {ALGOS}, setup local or centralised and hyperparams a mapping; "
                         f"got algo {algo!r}, setup {setup!r}")
    n_controlled = config["n_controlled"]
    if isinstance(n_controlled, bool) or not isinstance(n_controlled, int) or n_controlled < 1:
        raise ValueError(f"{where}: n_controlled must be an integer >= 1, got {n_controlled!r}")
    io = PolicyIO.from_config(config["policy_io"], where=f"{where}: policy_io")
    rows = 1 if setup == "local" else n_controlled
    observation_space, action_space = io.network_spaces(rows)
    try:
        kwargs = policy_constructor_kwargs(hyper, where)
    except HyperparameterError as exc:
        raise ValueError(str(exc)) from None
    network = serialization.build_policy(algo, kwargs, observation_space, action_space,
                                         use_sde=bool(hyper.get("use_sde", False)), policy=hyper.get("policy", "MlpPolicy"))
    serialization.load_policy_weights(network, model_path, f"{where} ({algo}, policy_kwargs {hyper.get('policy_kwargs')})")
    normalizer = load_normalization(model_path.parent, config, trust, where)
    return network, io, setup, rows, normalizer


def _load_bare_model(model_path: Path, trust: bool) -> tuple[Any, PolicyIO, str, int]:
    """A stable-baselines3 zip from outside platoon_gym (only with ``trust``): the
    first raw columns in, normalised actions out."""
    serialization.require_trust(model_path, "an SB3 model without a platoon_gym config.yaml beside it; loading it "
                                "means SB3's Algorithm.load, which unpickles the zip's data", trust)
    model = None
    for candidate in ALGOS:
        try:
            model = algo_class(candidate).load(model_path, device="cpu")
            break
        except Exception:  # noqa: BLE001 - wrong class; try the next one
            continue
    if model is None:
        raise ValueError(f"{model_path} is not a stable-baselines3 PPO/SAC/TD3 model")
    shape = tuple(getattr(model.observation_space, "shape", ()))
    setup = "local" if len(shape) == 2 and shape[0] == 1 else "centralised"
    k = shape[-1] if len(shape) == 2 and 0 < shape[-1] <= N_FEATURES else N_FEATURES
    io = PolicyIO(obs_scaling="none", action="normalized", columns=OBSERVATION_NAMES[:k],
                  obs_offset=(0.0,) * k, obs_scale=(1.0,) * k)  # fmt: skip
    rows = _check_model_spaces(model, setup, None, io, str(model_path))
    return model, io, setup, rows


def load_policy(spec: str, *, dt: float, trust: bool = False) -> Any:
    """A baseline by name, with options as ``name:option=value,...`` (see
    :func:`platoon_gym.baselines.parse_baseline_spec`), or a trained model: a run
    folder, ``pretrained/<name>``, a checkpoint folder or a ``model.zip`` path.

    A model with a platoon_gym ``config.yaml`` (its folder's, or for a checkpoint
    its run's) is rebuilt from it, and nothing is unpickled. ``trust=True`` is
    needed for what would run code from a file: a bare SB3 zip (SB3's ``load``),
    an old run's ``vecnormalize.pkl``, or a folder written by
    :func:`platoon_gym.train.rllib_support.train_rllib` (RLlib's checkpoint, which
    needs the ``rllib`` extra); without it they raise
    :class:`~platoon_gym.train.serialization.UntrustedFileError`.

    ``dt`` [s] is the env's control period: required by the dynamic baselines;
    a learned policy trained at another dt gets a warning (it is a sampled-data
    controller for its own period).
    """
    from platoon_gym.baselines import make_baseline, parse_baseline_spec

    baseline = parse_baseline_spec(spec) if not Path(str(spec)).exists() else None
    if baseline is not None:  # "name" or "name:option=value,..."
        name, options = baseline
        return make_baseline(name, dt=dt, **options)
    if (Path(str(spec)) / RLLIB_POLICY_FILE).is_file():
        from platoon_gym.train.rllib_support import load_rllib_policy

        return load_rllib_policy(spec, dt, trust=trust)
    model_path, run_dir = _resolve_model_path(str(spec))
    if run_dir is None:
        model, io, setup, rows = _load_bare_model(model_path, trust)
        config: dict[str, Any] = {}
        normalizer = None
    else:
        config = read_run_config(run_dir)
        model, io, setup, rows, normalizer = _load_run_model(model_path, run_dir, config, trust)
    trained_dt = config.get("dt")
    if trained_dt is not None and dt is not None and abs(float(trained_dt) - float(dt)) > 1e-12:
        warnings.warn(f"policy {spec!r} was trained at dt = {trained_dt} s, the env runs at dt = {dt} s", stacklevel=2)
    name = config.get("name") or (run_dir.name if run_dir is not None else model_path.stem)
    return LearnedPolicy(model, io, setup, rows, name=str(name), obs_normalizer=normalizer,
                         dt=trained_dt, config=config)


def check_policy_matches_env(policy: Any, env: gym.Env) -> None:
    """Raise ValueError when ``policy`` cannot drive ``env``: a centralised
    policy on another number of controlled followers, or an env whose spaces are
    not a PlatoonGym env's. Baselines fit any platoon env."""
    obs_space, act_space = env.observation_space, env.action_space
    if not (isinstance(obs_space, spaces.Box) and len(obs_space.shape) >= 2 and obs_space.shape[-1] == N_FEATURES):
        raise ValueError(f"env observation space {obs_space} is not a PlatoonGym one (..., n_controlled, {N_FEATURES})")
    if not isinstance(act_space, spaces.Box) or act_space.shape != obs_space.shape[:-1]:
        raise ValueError(f"env action space {act_space} does not match its observation space {obs_space}")
    if isinstance(policy, LearnedPolicy) and policy.setup == "centralised" and obs_space.shape[-2] != policy.n_followers:
        raise ValueError(
            f"centralised policy {policy.name!r} was trained on {policy.n_followers} followers, "
            f"the env has {obs_space.shape[-2]} controlled followers"
        )
