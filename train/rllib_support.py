"""RLlib on the platoon envs: the single-agent env and the PettingZoo parallel env
registered with RLlib, an example multi-agent PPO (one policy shared by every
follower: a local learned CACC), training into a folder, and that folder loaded
behind the project's ``predict`` so that it is evaluated like any other policy.

Needs the ``rllib`` extra, ``pip install 'platoon-gym[rllib,pettingzoo]'``:
ray[rllib] 2.60 pins gymnasium==1.2.2, so that extra replaces a newer gymnasium;
keep it in its own environment (``make test-rllib``: the RLlib tests and the envs' tests
pass there, on gymnasium 1.2.2).

    from platoon_gym.train.rllib_support import example_config, train_rllib, load_rllib_policy
    run = train_rllib(example_config("PlatoonGym/Thesis-v1"), iterations=50, out_dir="runs/rllib/shared_ppo")
    policy = load_rllib_policy(run, dt=0.1, trust=True)
    action, _ = policy.predict(obs)          # obs (n_followers, N_FEATURES) or (n_envs, n_followers, N_FEATURES)

Both envs see the observation through a :class:`~platoon_gym.train.policy_io.PolicyIO`
(physical scaling; the network's output in [-1, 1] is a commanded acceleration of
up to ``action_scale`` m/s^2), recorded in the output folder and applied again by
the loaded policy, as for the SB3 runs. Each follower's row is an agent's whole
observation, so the shared policy drives a platoon of any length.

The output folder of :func:`train_rllib`: ``rllib_policy.yaml`` (env, PolicyIO,
dt, the results of each iteration, versions; plain YAML) and ``checkpoint/``
(RLlib's ``Algorithm.save_to_path``). Loading an RLlib checkpoint unpickles the
module's class and arguments, so :func:`load_rllib_policy` needs ``trust=True``
as :func:`~platoon_gym.train.policies.load_policy` does for foreign SB3 zips.
"""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Any, Mapping

import gymnasium as gym
import numpy as np

from platoon_gym.baselines.policy import validate_observation
from platoon_gym.observation import N_FEATURES
from platoon_gym.train.policy_io import PolicyIO, PolicyIOWrapper
from platoon_gym.train.ray_cluster import import_ray
from platoon_gym.train.safe_yaml import read_yaml_mapping
from platoon_gym.train.serialization import require_trust

__all__ = ["MULTI_AGENT_ENV", "SHARED_POLICY", "SINGLE_ENV", "RLlibPolicy", "example_config", "load_rllib_policy",
           "make_multi_agent_env", "make_single_env", "register_envs", "shared_policy", "train_rllib"]

SINGLE_ENV = "platoon_gym_single"
MULTI_AGENT_ENV = "platoon_gym_multi_agent"
SHARED_POLICY = "shared"
POLICY_FILE = "rllib_policy.yaml"
POLICY_FORMAT = "platoon_gym/rllib-policy-1"
CHECKPOINT = "checkpoint"


def _rllib(module: str = "ray.rllib") -> Any:
    return import_ray("RLlib support", extra="rllib", module=module)


def _env_parts(config: Mapping[str, Any]) -> tuple[str, dict[str, Any], PolicyIO]:
    """(env id, env kwargs, PolicyIO) of an RLlib env_config."""
    return (config.get("env_id", "PlatoonGym/Thesis-v1"), dict(config.get("env_kwargs") or {}),
            # no policy_io: PolicyIO's defaults, every observation column (from_config({}) would read the old 12)
            PolicyIO.from_config(config.get("policy_io") or PolicyIO().as_dict()))


# --- the envs ----------------------------------------------------------------------------------


def make_single_env(config: Mapping[str, Any]) -> gym.Env:
    """The single-agent env of ``config["env_id"]`` (``env_kwargs``): observation the flat
    PolicyIO-scaled rows, action the network's (one entry per controlled follower)."""
    from platoon_gym.train.envs import make_env

    env_id, kwargs, io = _env_parts(config)
    return gym.wrappers.FlattenObservation(PolicyIOWrapper(make_env(env_id, kwargs), io))


class _PolicyIOParallelEnv:
    """A platoon_gym.multi_agent env whose agents see PolicyIO-scaled rows and act in the
    network's [-1, 1] (the local policy's own input and output)."""

    def __init__(self, env: Any, io: PolicyIO) -> None:
        self.env, self.io = env, io
        self.possible_agents, self.metadata = env.possible_agents, env.metadata
        self.render_mode = None
        box = gym.spaces.Box(-np.inf, np.inf, shape=(len(io.columns),), dtype=np.float32)
        self._observation_space = {agent: box for agent in self.possible_agents}
        self._action_space = {agent: gym.spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)
                              for agent in self.possible_agents}
        self._raw: dict[str, np.ndarray] = {}

    @property
    def agents(self) -> list[str]:
        return self.env.agents

    def observation_space(self, agent: str) -> gym.spaces.Box:
        return self._observation_space[agent]

    def action_space(self, agent: str) -> gym.spaces.Box:
        return self._action_space[agent]

    def _scaled(self, observations: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        self._raw = dict(observations)
        return {agent: self.io.scale_observation(row) for agent, row in observations.items()}

    def reset(self, seed: int | None = None, options: Mapping[str, Any] | None = None):
        observations, infos = self.env.reset(seed=seed, options=options)
        return self._scaled(observations), {agent: {} for agent in observations}

    def step(self, actions: Mapping[str, Any]):
        agents = list(self.env.agents)
        network = np.array([np.asarray(actions[agent], dtype=np.float64).reshape(()) for agent in agents])
        rows = np.stack([self._raw[agent] for agent in agents])
        env_actions = self.io.env_action(network, rows)  # as LearnedPolicy maps a local policy's outputs
        observations, rewards, terminations, truncations, _ = self.env.step(dict(zip(agents, env_actions)))
        # infos left out: per-truck arrays for every agent and step, which RLlib would carry along for nothing
        return self._scaled(observations), rewards, terminations, truncations, {agent: {} for agent in observations}

    def close(self) -> None:
        self.env.close()


def make_multi_agent_env(config: Mapping[str, Any]) -> Any:
    """RLlib's MultiAgentEnv of :func:`platoon_gym.multi_agent.parallel_env` (one agent per follower)."""
    from platoon_gym.multi_agent import parallel_env

    env_id, kwargs, io = _env_parts(config)
    wrapper = _rllib("ray.rllib.env.wrappers.pettingzoo_env").ParallelPettingZooEnv
    return wrapper(_PolicyIOParallelEnv(parallel_env(env_id=env_id, **kwargs), io))


def register_envs() -> None:
    """Register :data:`SINGLE_ENV` and :data:`MULTI_AGENT_ENV` with RLlib (Tune's env registry)."""
    register_env = _rllib("ray.tune.registry").register_env
    register_env(SINGLE_ENV, make_single_env)
    register_env(MULTI_AGENT_ENV, make_multi_agent_env)


# --- the example: one policy for every follower ------------------------------------------------


def shared_policy(agent_id: Any, episode: Any = None, **kwargs: Any) -> str:
    """RLlib's policy_mapping_fn: every follower acts with (and trains) the one shared policy."""
    return SHARED_POLICY


def example_config(env_id: str = "PlatoonGym/Thesis-v1", env_kwargs: Mapping[str, Any] | None = None,
                   policy_io: Mapping[str, Any] | None = None, *, train_batch_size: int = 4000,
                   minibatch_size: int = 500, num_epochs: int = 10, hidden: tuple[int, ...] = (64, 64),
                   lr: float = 3e-4, num_env_runners: int = 0, seed: int = 0) -> Any:
    """Multi-agent PPO on :data:`MULTI_AGENT_ENV`, one shared policy for all followers (a
    local learned CACC). ``num_env_runners=0`` samples in the driver (no extra processes:
    what a small machine wants); raise it on a cluster."""
    PPOConfig = _rllib("ray.rllib.algorithms.ppo").PPOConfig
    DefaultModelConfig = _rllib("ray.rllib.core.rl_module.default_model_config").DefaultModelConfig
    register_envs()
    io = PolicyIO.from_config(policy_io) if policy_io else PolicyIO()
    env_config = {"env_id": env_id, "env_kwargs": dict(env_kwargs or {}), "policy_io": io.as_dict()}
    return (PPOConfig()
            .environment(MULTI_AGENT_ENV, env_config=env_config)
            .multi_agent(policies={SHARED_POLICY}, policy_mapping_fn=shared_policy)
            .env_runners(num_env_runners=num_env_runners)
            .training(train_batch_size_per_learner=train_batch_size, minibatch_size=minibatch_size,
                      num_epochs=num_epochs, lr=lr)
            .rl_module(model_config=DefaultModelConfig(fcnet_hiddens=list(hidden), fcnet_activation="tanh"))
            .debugging(seed=seed))


def train_rllib(config: Any, iterations: int, out_dir: str | Path) -> Path:
    """Build ``config``'s algorithm, train ``iterations`` iterations, save it to ``out_dir``
    (see the module docstring) and return ``out_dir``. Ray is started locally unless
    it is initialised already (``ray.init(address=...)`` first for a cluster)."""
    import yaml

    from platoon_gym.train import atomic
    from platoon_gym.train.envs import make_env
    from platoon_gym.train.run_folder import plain, versions

    if isinstance(iterations, bool) or not isinstance(iterations, int) or iterations < 1:
        raise ValueError(f"iterations must be an integer >= 1, got {iterations!r}")
    out_dir = Path(out_dir)
    if out_dir.exists() and any(out_dir.iterdir()):
        raise FileExistsError(f"{out_dir} exists and is not empty")
    register_envs()
    env_id, kwargs, io = _env_parts(config.env_config)
    probe = make_env(env_id, kwargs)  # the env's own errors before Ray starts anything
    dt = float(probe.unwrapped.dt)
    probe.close()
    policies = sorted(config.policies) if config.is_multi_agent else ["default_policy"]
    algo = config.build_algo()
    results = []
    try:
        for _ in range(iterations):
            result = algo.train()
            runners = result.get("env_runners", {})
            results.append({"iteration": int(result["training_iteration"]),
                            "episode_return_mean": runners.get("episode_return_mean"),
                            "env_steps_sampled": runners.get("num_env_steps_sampled_lifetime")})
        out_dir.mkdir(parents=True, exist_ok=True)
        algo.save_to_path(str((out_dir / CHECKPOINT).resolve()))
    finally:
        algo.stop()
    info = {"format": POLICY_FORMAT, "name": out_dir.name, "env": config.env, "env_id": env_id,
            "env_kwargs": kwargs, "policy_io": io.as_dict(), "policies": policies, "dt": dt,
            "iterations": iterations, "results": results, "versions": {**versions(), "ray": _rllib("ray").__version__}}
    atomic.write_text(out_dir / POLICY_FILE, yaml.safe_dump(plain(info), sort_keys=False))
    return out_dir


# --- loading behind predict ----------------------------------------------------------------------


class RLlibPolicy:
    """An RLlib module behind the project's ``predict`` (the contract of
    :mod:`platoon_gym.train.policies`): each follower row goes through the module's
    deterministic forward on its own, so it drives a platoon of any length."""

    stateful = False
    setup = "local"

    def __init__(self, module: Any, io: PolicyIO, name: str, dt: float | None = None,
                 config: Mapping[str, Any] | None = None) -> None:
        self.module, self.io, self.name, self.dt = module, io, name, dt
        self.config = dict(config or {})

    def __repr__(self) -> str:
        return f"RLlibPolicy({self.name!r}, followers=any)"

    def network_action(self, rows: np.ndarray) -> np.ndarray:
        """The module's deterministic action for PolicyIO-scaled rows (n, columns) -> (n,)."""
        import torch

        with torch.no_grad():
            out = self.module.forward_inference({"obs": torch.from_numpy(np.ascontiguousarray(rows, np.float32))})
            dist = self.module.get_inference_action_dist_cls().from_logits(out["action_dist_inputs"])
            return dist.to_deterministic().sample().numpy().reshape(len(rows))

    def predict(self, observation: np.ndarray, state: Any = None, episode_start: Any = None,
                deterministic: bool = True) -> tuple[np.ndarray, None]:
        obs = validate_observation(observation)
        if obs.ndim < 2:
            raise ValueError(f"observation must have shape (n_followers, {N_FEATURES}) or "
                             f"(n_envs, n_followers, {N_FEATURES}), got shape {obs.shape}")
        network = self.network_action(self.io.scale_observation(obs.reshape(-1, N_FEATURES)))
        return np.asarray(self.io.env_action(network.reshape(obs.shape[:-1]), obs), dtype=np.float64), None


def load_rllib_policy(path: str | Path, dt: float | None = None, *, trust: bool = False,
                      policy_id: str | None = None) -> RLlibPolicy:
    """The policy ``policy_id`` (default: the only one, e.g. ``shared``) of a folder written by
    :func:`train_rllib`, behind ``predict``. ``trust=True`` is required: RLlib's checkpoint
    is unpickled (see the module docstring). ``dt`` [s]: a warning when the env's differs."""
    folder = Path(path)
    if not (folder / POLICY_FILE).is_file():
        raise FileNotFoundError(f"{folder} holds no {POLICY_FILE}: not a folder written by train_rllib")
    info = read_yaml_mapping(folder / POLICY_FILE)
    if info.get("format") != POLICY_FORMAT:
        raise ValueError(f"{folder / POLICY_FILE}: format {info.get('format')!r}, expected {POLICY_FORMAT!r}")
    policies = list(info.get("policies") or [])
    policy_id = policy_id or (policies[0] if len(policies) == 1 else None)
    if policy_id not in policies:
        raise ValueError(f"{folder}: policy_id must be one of {policies}, got {policy_id!r}")
    module_dir = folder / CHECKPOINT / "learner_group" / "learner" / "rl_module" / policy_id
    if not module_dir.is_dir():
        raise FileNotFoundError(f"{module_dir}: the checkpoint holds no module {policy_id!r}")
    require_trust(module_dir, "an RLlib module checkpoint; RLModule.from_checkpoint unpickles its class and "
                  "constructor arguments", trust)
    RLModule = _rllib("ray.rllib.core.rl_module.rl_module").RLModule
    module = RLModule.from_checkpoint(str(module_dir.resolve()))
    trained_dt = info.get("dt")
    if trained_dt is not None and dt is not None and abs(float(trained_dt) - float(dt)) > 1e-12:
        warnings.warn(f"RLlib policy {folder} was trained at dt = {trained_dt} s, the env runs at dt = {dt} s",
                      stacklevel=2)
    io = PolicyIO.from_config(info["policy_io"], where=f"{folder / POLICY_FILE}: policy_io")
    return RLlibPolicy(module, io, name=f"rllib_{info.get('name', folder.name)}", dt=trained_dt, config=info)


# --- command line --------------------------------------------------------------------------------


def build_parser() -> Any:
    import argparse

    parser = argparse.ArgumentParser(
        prog="python -m platoon_gym.train.rllib_support",
        description="Train the example multi-agent PPO (one policy shared by every follower) with RLlib and save it "
                    "for load_rllib_policy / train.evaluate --policies FOLDER --trust-model-code.")
    parser.add_argument("--env", default="PlatoonGym/Thesis-v1", help="registered platoon id (default: %(default)s)")
    parser.add_argument("--iterations", type=int, default=50, help="RLlib training iterations (default: %(default)s)")
    parser.add_argument("-o", "--output", default="runs/rllib/shared_ppo", help="output folder, new or empty "
                        "(default: %(default)s)")
    parser.add_argument("--train-batch-size", type=int, default=4000, help="env steps per iteration (default: %(default)s)")
    parser.add_argument("--minibatch-size", type=int, default=500, help="(default: %(default)s)")
    parser.add_argument("--num-epochs", type=int, default=10, help="SGD passes per iteration (default: %(default)s)")
    parser.add_argument("--hidden", type=int, nargs="+", default=[64, 64], help="hidden layer widths (default: 64 64)")
    parser.add_argument("--lr", type=float, default=3e-4, help="learning rate (default: %(default)s)")
    parser.add_argument("--num-env-runners", type=int, default=0,
                        help="sampling processes (default: 0, sampling in the driver; raise it on a cluster)")
    parser.add_argument("--seed", type=int, default=0, help="(default: %(default)s)")
    parser.add_argument("--ray-address", default=None,
                        help="HOST:PORT or ray://HOST:PORT of a running cluster, or auto (default: a local Ray instance)")
    parser.add_argument("--num-cpus", type=int, default=None, help="CPUs of the local Ray instance (default: all)")
    return parser


def main(argv: Any = None) -> int:
    from platoon_gym.train.ray_cluster import MissingExtraError, RayAddressError, connect

    args = build_parser().parse_args(argv)
    for label, value, low in (("--iterations", args.iterations, 1), ("--train-batch-size", args.train_batch_size, 1),
                              ("--minibatch-size", args.minibatch_size, 1), ("--num-epochs", args.num_epochs, 1),
                              ("--num-env-runners", args.num_env_runners, 0)):
        if value < low:
            raise SystemExit(f"error: {label} must be an integer >= {low}, got {value}")
    if any(width < 1 for width in args.hidden) or not args.lr > 0:
        raise SystemExit("error: --hidden widths must be >= 1 and --lr > 0")
    try:
        config = example_config(args.env, train_batch_size=args.train_batch_size, minibatch_size=args.minibatch_size,
                                num_epochs=args.num_epochs, hidden=tuple(args.hidden), lr=args.lr,
                                num_env_runners=args.num_env_runners, seed=args.seed)
        connect(args.ray_address, num_cpus=args.num_cpus, feature="RLlib training", extra="rllib")
        out = train_rllib(config, args.iterations, args.output)
    except (ValueError, FileExistsError, MissingExtraError, RayAddressError, gym.error.Error) as exc:
        raise SystemExit(f"error: {exc}") from None
    print(f"trained {args.iterations} iterations: {out} "
          f"(evaluate: python -m platoon_gym.train.evaluate --policies {out} --trust-model-code)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
