"""A PettingZoo ``ParallelEnv``: one agent per follower of one platoon (needs the
``pettingzoo`` extra; ``import platoon_gym`` does not import it).

## Description

The platoon of :class:`platoon_gym.env.PlatoonEnv` with ``control="all"``, each
follower its own agent: every step, every agent commands its own truck from its
own observation row and is rewarded for its own following. It runs on the same
:class:`~platoon_gym.task.PlatoonTask` (a batch of one platoon) as the single
env, so it has the same physics, observation, reward terms and episode end; with
the same seed and the same actions it follows the single env's trajectory bit for
bit (tests/test_multi_agent.py checks it step by step).

## Agents

``possible_agents = ["truck_2", ..., "truck_<n_trucks>"]``: the 1-based truck
numbers of the docs, front to back (the leader, truck 1, is not an agent; it
runs its own controller). All agents are live from ``reset`` until the episode
ends, then ``agents`` is empty.

## Action Space

``action_space(agent)``: ``Box(-1, 1, (1,), float32)``, the agent's normalised
commanded acceleration, as one entry of the single env's action: +1 is its
u_max, -1 its u_min, 0 is 0 m/s^2; finite demands beyond [-1, 1] saturate.
``step`` needs one action for every live agent and no other key (ValueError
naming the agent otherwise); a scalar or any size-1 array is accepted; a
non-finite action raises ValueError and changes nothing.

## Observation Space

``observation_space(agent)``: ``Box(-inf, inf, (N_FEATURES,), float32)``, the
agent's own row of the single env's observation: the columns of
``platoon_gym.schema.OBSERVATION_COLUMNS``, tabled in PlatoonEnv's docstring.
``state()`` is the whole platoon's, ``(n_trucks - 1, N_FEATURES)``: the single
env's observation (``state_space``), e.g. for a centralised critic.

## Rewards

Agent i gets ``sum_k reward_weights[k] * infos[agent]["rewards"][k]`` with its
own unaveraged terms: ``spacing_error`` -e_i^2, ``relative_speed``
-(V_{i-1} - V_i)^2, ``control_effort`` -u_applied,i^2, ``jerk``
-((a_i(t+dt) - a_i(t))/dt)^2, and the platoon's ``collision`` (-1 on the step
any gap closes, for every agent): the reward ``PlatoonEnv(control="ego",
ego=i)`` would give in the same state. The single env's reward (its terms
averaged over the followers) is the *mean* of the agents' rewards, up to float
rounding; each of its terms ``info["rewards"][k]`` is the agents' terms summed
front to back, divided by n_trucks - 1, exactly.

## Episode End

All agents together: ``terminations`` are True on a collision (any gap <= 0)
or when the leader's controller winds up (``leader_diverged``);
``truncations`` are True when the simulated time reaches ``duration``
(seconds). After that step ``agents`` is empty; call ``reset`` again.

## Infos

``infos[agent]``: the single env's info (per-truck arrays, leader first, shared
read-only by all agents of a step; ``time``, ``disturbance``, ``collision``,
``leader_diverged``), with ``rewards`` the agent's own unweighted terms, plus
``truck``, its truck number.

## Arguments

``parallel_env(env_id=None, **kwargs)``: the keyword arguments of PlatoonEnv
(see its "Arguments"; the same errors), merged over a registered id's when
``env_id`` is given. ``control`` must be "all" (or left out); ``render_mode``
None or "rgb_array". ``reset(seed=None, options=None)`` seeds as the single env
(``gymnasium.utils.seeding.np_random(seed)``; None keeps the generator) and
takes the same options (``scenario``, ``scenario_params``); other option keys
are ignored with a warning, as PettingZoo's API test passes its own.

## Example

>>> from platoon_gym.multi_agent import parallel_env
>>> env = parallel_env(env_id="PlatoonGym/Thesis-v1")
>>> obs, infos = env.reset(seed=0)
>>> env.agents
['truck_2', 'truck_3', 'truck_4']
>>> obs["truck_2"].shape
(15,)
>>> obs, rewards, terminations, truncations, infos = env.step({agent: 0.0 for agent in env.agents})
>>> infos["truck_3"]["truck"], [round(float(x), 3) for x in infos["truck_3"]["speed"]]
(3, [19.995, 20.0, 20.0, 20.0])
"""

from __future__ import annotations

import warnings
from typing import Any, Mapping

import gymnasium as gym
import numpy as np
from gymnasium.utils import seeding
from pettingzoo import ParallelEnv

from platoon_gym import kernel
from platoon_gym.config import RESET_OPTIONS
from platoon_gym.observation import N_FEATURES
from platoon_gym.rewards import REWARD_TERMS
from platoon_gym.vector_env import make_batch_task

__all__ = ["PlatoonParallelEnv", "parallel_env"]


class PlatoonParallelEnv(ParallelEnv):
    """One platoon, one agent per follower (see the module docstring)."""

    metadata = {"name": "platoon_v0", "render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, env_id: str | None = None, **env_kwargs: Any) -> None:
        if env_id is not None:
            import platoon_gym  # noqa: F401  (registers the ids)

            env_kwargs = {**gym.spec(env_id).kwargs, **env_kwargs}
        control = env_kwargs.get("control", "all")
        if control != "all":
            raise ValueError(f"control must be 'all' for the multi-agent env (every follower is an agent), got "
                             f"{control!r}{f' from {env_id}' if env_id else ''}; pass control='all'")  # fmt: skip
        render_mode = env_kwargs.get("render_mode")
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(f"render_mode must be None or one of {self.metadata['render_modes']}, got {render_mode!r}")
        self.render_mode = render_mode
        self.task = make_batch_task(1, env_kwargs, agent_rewards=True)
        self.possible_agents = [f"truck_{i}" for i in range(2, self.task.n_trucks + 1)]
        self.agents: list[str] = []
        # one object per agent, kept for the env's life: seeding an agent's space must stick
        self.observation_spaces = {a: gym.spaces.Box(-np.inf, np.inf, shape=(N_FEATURES,), dtype=np.float32)
                                   for a in self.possible_agents}  # fmt: skip
        self.action_spaces = {a: gym.spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32) for a in self.possible_agents}
        self.state_space = gym.spaces.Box(-np.inf, np.inf, shape=(len(self.possible_agents), N_FEATURES),
                                          dtype=np.float32)  # fmt: skip
        self._generator: np.random.Generator | None = None
        self._renderer = None

    def __getstate__(self) -> dict:
        return {**self.__dict__, "_renderer": None}  # a renderer holds a font and maybe a window

    def observation_space(self, agent: str) -> gym.spaces.Box:
        return self.observation_spaces[self._known(agent)]

    def action_space(self, agent: str) -> gym.spaces.Box:
        return self.action_spaces[self._known(agent)]

    def _known(self, agent: str) -> str:
        if agent not in self.action_spaces:
            raise KeyError(f"unknown agent {agent!r}; the agents are {', '.join(self.possible_agents)}")
        return agent

    @property
    def dt(self) -> float:
        return self.task.config.dt

    @property
    def config(self):
        return self.task.config

    @property
    def params(self):
        """The realised :class:`~platoon_gym.params.PlatoonParams` of the current episode."""
        return self.task.batch.params[0]

    @property
    def np_random(self) -> np.random.Generator:
        if self._generator is None:
            self._generator = seeding.np_random()[0]
        return self._generator

    # --- PettingZoo API ---------------------------------------------------------------------

    def reset(self, seed: int | None = None, options: Mapping[str, Any] | None = None):
        if seed is not None:  # as gymnasium.Env.reset seeds the single env
            self._generator = seeding.np_random(seed)[0]
        self.agents = []  # until this reset has succeeded
        self.task.reset_rows([0], [self.np_random], [_known_options(options)])
        self.agents = list(self.possible_agents)
        return self._observations(), self._infos()

    def step(self, actions: Mapping[str, Any]):
        if not self.agents:
            raise RuntimeError("call reset() before step(), and again after the episode has ended (agents is empty)")
        task = self.task
        task.advance(self._action_row(actions)[None])
        rewards = dict(zip(self.agents, task.agent_reward()[0].tolist()))
        flags = task.flags[:, 0]
        terminated, truncated = bool(flags[kernel.TERMINATED]), bool(flags[kernel.TRUNCATED])
        observations, infos = self._observations(), self._infos()
        terminations, truncations = dict.fromkeys(self.agents, terminated), dict.fromkeys(self.agents, truncated)
        if terminated or truncated:
            self.agents = []
        return observations, rewards, terminations, truncations, infos

    def _action_row(self, actions: Mapping[str, Any]) -> np.ndarray:
        """The agents' actions in agent order, float64, after every check (nothing has changed yet)."""
        if not isinstance(actions, Mapping):
            raise ValueError(f"actions must be a dict {{agent: action}} over {self.agents}, got {type(actions).__name__}")
        if actions.keys() != set(self.agents):
            missing = [a for a in self.agents if a not in actions]
            unknown = [a for a in actions if a not in self.agents]
            raise ValueError(f"actions must hold exactly the live agents {self.agents}: "
                             + "; ".join(([f"missing {missing}"] if missing else [])
                                         + ([f"unknown agent(s) {unknown}"] if unknown else [])))  # fmt: skip
        row = np.empty(len(self.agents))
        for k, agent in enumerate(self.agents):
            try:
                action = np.asarray(actions[agent], dtype=np.float64)
            except (TypeError, ValueError):
                raise ValueError(f"action of {agent} must be a number, got {actions[agent]!r}") from None
            if action.size != 1:
                raise ValueError(f"action of {agent} must have shape (1,) (or be a scalar), got shape {action.shape}")
            row[k] = action.reshape(())
        bad = np.flatnonzero(~np.isfinite(row))
        if bad.size:
            raise ValueError(f"action must be finite, got {row[bad[0]]} for {self.agents[bad[0]]}")
        return row

    def _observations(self) -> dict[str, np.ndarray]:
        rows = self.task.last_obs[0]  # a new array every step and reset, never written again
        return dict(zip(self.agents, rows))

    def _infos(self) -> dict[str, dict[str, Any]]:
        platoon = self.task.info(0)  # new arrays, shared by the agents: read-only so none can change another's
        for value in platoon.values():
            if isinstance(value, np.ndarray):
                value.flags.writeable = False
        del platoon["rewards"]
        terms = self.task.agent_terms[:, 0].T.tolist()  # (agents, terms), unweighted
        return {agent: {**platoon, "rewards": dict(zip(REWARD_TERMS, own)), "truck": k + 2}
                for k, (agent, own) in enumerate(zip(self.agents, terms))}  # fmt: skip

    def state(self) -> np.ndarray:
        return self.task.last_obs[0]

    def render(self) -> np.ndarray | None:
        if self.render_mode is None:
            gym.logger.warn("render() called without render_mode; pass render_mode='rgb_array'")
            return None
        from platoon_gym.rendering import PlatoonRenderer

        if self._renderer is None:
            self._renderer = PlatoonRenderer(self.render_mode, self.metadata["render_fps"])
        return self._renderer.render(self.task, 0)

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


def parallel_env(env_id: str | None = None, **env_kwargs: Any) -> PlatoonParallelEnv:
    """The multi-agent platoon (PettingZoo's ``parallel_env`` convention); see the module docstring."""
    return PlatoonParallelEnv(env_id, **env_kwargs)


def _known_options(options: Mapping[str, Any] | None) -> Mapping[str, Any] | None:
    """The reset options the task knows; the task validates them. Other keys are dropped
    with a warning rather than refused: PettingZoo's API test resets with its own."""
    if not isinstance(options, Mapping) or set(options) <= set(RESET_OPTIONS):
        return options
    ignored = sorted(map(str, set(options) - set(RESET_OPTIONS)))
    warnings.warn(f"reset options {', '.join(ignored)} ignored; the env knows {', '.join(RESET_OPTIONS)}", stacklevel=3)
    return {k: v for k, v in options.items() if k in RESET_OPTIONS} or None
