"""A stable-baselines3 ``VecEnv`` over one batch of platoons (needs the
``train`` extra: stable-baselines3; ``import platoon_gym`` does not).

    from platoon_gym.sb3_vec_env import PlatoonSB3VecEnv
    venv = PlatoonSB3VecEnv(8, env_id="PlatoonGym/Heterogeneous-v1")
    PPO("MlpPolicy", venv).learn(100_000)

PPO, SAC and TD3 then train on N platoons stepped in one call, with no
DummyVecEnv and no subprocesses. It behaves as ``DummyVecEnv`` over N
``PlatoonEnv`` (tests/test_vector_env.py compares them step by step): SB3's
same-step autoreset inside ``step_wait``, ``info["terminal_observation"]``
and ``info["TimeLimit.truncated"]``, float32 rewards, ``seed()`` /
``set_options()`` used at the next ``reset()``.

Options:
    agents="platoon" (default): sub-env i is platoon i, with the env's
        observation (n_controlled, 12), action and reward.
    agents="follower" (``control="all"`` only): every follower of every
        platoon is one agent, num_envs = n_platoons * (n_trucks - 1), agent
        k = platoon k // (n_trucks - 1), truck k % (n_trucks - 1) + 2. An agent
        observes its own (1, 12) row, commands its own truck (action (1,)) and
        is rewarded with its own terms: exactly the reward PlatoonEnv(control=
        "ego", ego=that truck) would give in the same state (its own spacing
        error, relative speed, input and jerk; the platoon's collision). A
        platoon's agents end their episode together. Seeds and options of a
        platoon are those of its first agent.
    infos="full" (default): each sub-env's info is the single env's info dict
        (plus "truck" in follower mode); "minimal": only SB3's keys, much
        cheaper for thousands of agents.
    reset_options: a callable ``(platoon, seed) -> options or None`` asked at
        every reset of a platoon that got no options of its own: ``seed`` is the
        seed it is reset with, None at an autoreset. It is how training draws a
        scenario per episode (platoon_gym.train.envs.ScenarioDraws), as a
        gym.Wrapper around each env of a DummyVecEnv would.
"""

from __future__ import annotations

from typing import Any, Callable, Mapping, Sequence

import gymnasium as gym
import numpy as np
from gymnasium.utils import seeding
from stable_baselines3.common.vec_env.base_vec_env import VecEnv, VecEnvIndices, VecEnvObs, VecEnvStepReturn

from platoon_gym.observation import N_FEATURES
from platoon_gym.vector_env import NumericActions, make_batch_task

AGENT_MODES = ("platoon", "follower")
INFO_MODES = ("full", "minimal")


class _SubEnv:
    """What get_attr / set_attr / env_method see of one sub-env (an agent)."""

    def __init__(self, owner: "PlatoonSB3VecEnv", row: int, truck: int | None) -> None:
        self._owner, self.row, self.truck = owner, row, truck
        self.observation_space, self.action_space = owner.observation_space, owner.action_space
        self.render_mode, self.metadata, self.spec = owner.render_mode_, {"render_fps": 10}, None

    unwrapped = property(lambda self: self)
    dt = property(lambda self: self._owner.task.config.dt)
    config = property(lambda self: self._owner.task.row_configs[self.row])
    params = property(lambda self: self._owner.task.batch.params[self.row])
    np_random = property(lambda self: self._owner._generators[self.row])

    def get_wrapper_attr(self, name: str) -> Any:
        return getattr(self, name)

    def render(self) -> np.ndarray | None:
        return self._owner._frame(self.row)


class PlatoonSB3VecEnv(VecEnv):
    """SB3 VecEnv of ``n_platoons`` platoons (see the module docstring).

    ``env_id`` (optional) takes a registered id's arguments, which ``env_kwargs``
    override; ``per_env_kwargs`` gives each platoon its own (as the vector env).
    """

    def __init__(self, n_platoons: int, *, env_id: str | None = None, per_env_kwargs: Sequence[Mapping[str, Any]] | None = None,
                 agents: str = "platoon", infos: str = "full",
                 reset_options: Callable[[int, int | None], Mapping[str, Any] | None] | None = None,
                 **env_kwargs: Any) -> None:  # fmt: skip
        if agents not in AGENT_MODES or infos not in INFO_MODES:
            raise ValueError(f"agents must be one of {AGENT_MODES} and infos one of {INFO_MODES}, got {agents!r}, {infos!r}")
        if env_id is not None:
            import platoon_gym  # noqa: F401  (registers the ids)

            env_kwargs = {**gym.spec(env_id).kwargs, **env_kwargs}
        self.render_mode_ = env_kwargs.get("render_mode")
        self.task = make_batch_task(n_platoons, env_kwargs, per_env_kwargs, agent_rewards=agents == "follower")
        self.agents, self.info_mode = agents, infos
        if reset_options is not None and not callable(reset_options):
            raise ValueError(f"reset_options must be a callable (platoon, seed) -> options, got {reset_options!r}")
        self.reset_options = reset_options
        task, n = self.task, self.task.batch.n_platoons
        if agents == "follower" and task.config.control != "all":
            raise ValueError('agents="follower" needs control="all" (every follower is an agent)')
        self.per_platoon = task.n_trucks - 1 if agents == "follower" else 1
        n_obs_rows = 1 if agents == "follower" else task.n_controlled
        observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(n_obs_rows, N_FEATURES), dtype=np.float32)
        action_space = gym.spaces.Box(-1.0, 1.0, shape=(n_obs_rows,), dtype=np.float32)
        self._generators: list[np.random.Generator | None] = [None] * n
        self._actions: np.ndarray | None = None
        self._numeric_actions = NumericActions((n * self.per_platoon, *action_space.shape))
        self._was_reset = False
        self._renderer = None
        self.observation_space, self.action_space = observation_space, action_space
        self._subenvs = [_SubEnv(self, k // self.per_platoon, k % self.per_platoon + 1 if agents == "follower" else None)
                         for k in range(n * self.per_platoon)]  # fmt: skip
        super().__init__(n * self.per_platoon, observation_space, action_space)

    # --- SB3 API --------------------------------------------------------------------------

    def reset(self) -> VecEnvObs:
        n, k = self.task.batch.n_platoons, self.per_platoon
        for row in range(n):
            seed = self._seeds[row * k]
            if seed is not None:
                self._generators[row] = seeding.np_random(int(seed))[0]
            elif self._generators[row] is None:
                self._generators[row] = seeding.np_random()[0]
        options = [self._options[row * k] or self._drawn_options(row, self._seeds[row * k]) for row in range(n)]
        self.task.reset_rows(list(range(n)), self._generators, options)
        self.reset_infos = self._infos(None)
        self._was_reset = True
        self._reset_seeds()
        self._reset_options()
        return self._observation()

    def seed(self, seed: int | None = None) -> Sequence[int | None]:
        """SB3's: sub-env i gets ``seed + i`` at the next reset; ``seed`` an integer >= 0 or None."""
        if seed is not None and (isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0):
            raise ValueError(f"seed must be None or an integer >= 0, got {seed!r}")
        return super().seed(None if seed is None else int(seed))

    def set_options(self, options: list[dict] | dict | None = None) -> None:
        """SB3's: reset options for every sub-env (one mapping) or one mapping (or None) per sub-env."""
        if options is not None and not isinstance(options, Mapping):
            if (isinstance(options, (str, bytes)) or not isinstance(options, Sequence) or len(options) != self.num_envs
                    or not all(o is None or isinstance(o, Mapping) for o in options)):
                raise ValueError(f"options must be None, a mapping, or a list of {self.num_envs} mappings (one per "
                                 f"sub-env), got {options!r}")
        super().set_options(dict(options) if isinstance(options, Mapping) else options)

    def step_async(self, actions: np.ndarray) -> None:
        shape = self._numeric_actions.shape  # (sub-envs, rows)
        array = self._numeric_actions(actions)
        if array.size != int(np.prod(shape)) or array.ndim > len(shape):
            raise ValueError(f"actions must have shape {shape} (sub-envs, rows), got shape {array.shape}")
        self._actions = array.reshape(self.task.batch.n_platoons, -1)

    def step_wait(self) -> VecEnvStepReturn:
        if not self._was_reset:
            raise RuntimeError("PlatoonSB3VecEnv: call reset() before the first step")
        task, k = self.task, self.per_platoon
        reward, terminated, truncated = task.step(self._actions)
        if self.agents == "follower":  # each follower's own weighted terms
            reward = task.agent_reward()
        rewards = np.asarray(reward, dtype=np.float32).reshape(-1)
        terminated, truncated = np.repeat(terminated, k), np.repeat(truncated, k)
        dones = terminated | truncated
        obs = self._observation()
        infos = self._infos(None)
        for i, info in enumerate(infos):
            info["TimeLimit.truncated"] = bool(truncated[i] and not terminated[i])
        ended = np.flatnonzero(dones[::k])
        if ended.size:
            for i in np.flatnonzero(dones):
                infos[i]["terminal_observation"] = obs[i].copy()
            options = None if self.reset_options is None else [self._drawn_options(r, None) for r in ended.tolist()]
            task.reset_rows(ended, options=options, obs_in_place=True)  # each from the generator the task keeps
            fresh = self._infos(ended)
            for j, row in enumerate(ended):
                for i in range(row * k, row * k + k):
                    self.reset_infos[i] = fresh[(i - row * k) + j * k]
            obs = self._observation()
        return obs, rewards, dones, infos

    def _drawn_options(self, platoon: int, seed: int | None) -> Mapping[str, Any] | None:
        return None if self.reset_options is None else self.reset_options(platoon, seed)

    def _observation(self) -> np.ndarray:
        obs = self.task.last_obs  # a new array every step and reset
        return obs.reshape(-1, 1, obs.shape[-1]) if self.agents == "follower" else obs

    def _infos(self, rows: np.ndarray | None) -> list[dict[str, Any]]:
        """One info dict per agent of ``rows`` (all platoons if None)."""
        k = self.per_platoon
        rows = np.arange(self.task.batch.n_platoons) if rows is None else np.asarray(rows)
        if self.info_mode == "minimal":
            return [{} for _ in range(len(rows) * k)]
        per_platoon = _per_row(self.task.info_arrays(rows))
        if k == 1:
            return per_platoon
        return [{**info, "rewards": dict(info["rewards"]), "truck": j + 2} for info in per_platoon for j in range(k)]

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def get_images(self) -> Sequence[np.ndarray | None]:
        return [self._frame(sub.row) for sub in self._subenvs]

    def _frame(self, row: int) -> np.ndarray | None:
        if self.render_mode_ is None:
            return None
        from platoon_gym.rendering import PlatoonRenderer

        if self._renderer is None:
            self._renderer = PlatoonRenderer(self.render_mode_, 10)
        return self._renderer.render(self.task, row)

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        return [getattr(self._subenvs[i], attr_name) for i in self._get_indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        for i in self._get_indices(indices):
            setattr(self._subenvs[i], attr_name, value)

    def env_method(self, method_name: str, *method_args, indices: VecEnvIndices = None, **method_kwargs) -> list[Any]:
        return [getattr(self._subenvs[i], method_name)(*method_args, **method_kwargs) for i in self._get_indices(indices)]

    def env_is_wrapped(self, wrapper_class: type[gym.Wrapper], indices: VecEnvIndices = None) -> list[bool]:
        return [False for _ in self._get_indices(indices)]


def _per_row(arrays: Mapping[str, Any]) -> list[dict[str, Any]]:
    """The info arrays (each over the rows) as one dict per row: Python scalars where an array has
    one value per row, per-truck arrays (views) where it has a row of them, nested dicts likewise.
    Key by key, each array split in one call (element by element cost 3.5x the step at 64 envs)."""
    columns = [_per_row(value) if isinstance(value, dict) else (value.tolist() if value.ndim == 1 else list(value))
               for value in arrays.values()]
    return [dict(zip(arrays, values)) for values in zip(*columns)]
