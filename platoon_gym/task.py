"""The platoon-following task over a batch of platoons: who is controlled,
what they observe, what they are rewarded for, when episodes end, and what
``info`` reports.

Every shell (the single env: a batch of one; the vector env and the SB3
adapter: a batch of N; batched rollouts) is a thin layer over
:class:`PlatoonTask`, which steps with the one compiled step
(:func:`platoon_gym.kernel.step`), so they cannot disagree. Its resets are
in :mod:`platoon_gym.task_reset`.
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np

from platoon_gym import kernel
from platoon_gym.batch import PlatoonBatch
from platoon_gym.block_table import block_table
from platoon_gym.buffers import BufferPool
from platoon_gym.config import TaskConfig
from platoon_gym.draws import HANDLE_COLUMNS, generator_handles
from platoon_gym.observation import N_FEATURES
from platoon_gym.rewards import REWARD_TERMS
from platoon_gym.schema import MEMORY_ROWS, STATE_FIELD_NAMES, TRUCK_PARAMETER_NAMES
from platoon_gym.task_reset import TaskResets

#: |u_1| beyond this [m/s^2] means the leader's controller has wound up
#: (docs/model.md section 3: gains (18) with tau_1 < 1/3 under tight limits); the episode ends.
LEADER_DIVERGENCE_BOUND = 1e4
_DELIVERED, _HELD_AGE = (MEMORY_ROWS.index(name) for name in ("delivered", "held_age"))


class PlatoonTask(TaskResets):
    """The task on ``n_platoons`` platoons; every array here is batch-first.

    ``row_configs`` (optional, one :class:`TaskConfig` per row) gives each row its
    own platoon, scenario, ego, duration, reward weights and initial spread; the
    settings in :data:`platoon_gym.config.ROW_SHARED` must agree with ``config``.
    ``agent_rewards`` also computes each follower's own unaveraged reward terms
    (:attr:`agent_terms`, (len(REWARD_TERMS), batch, n_trucks - 1)).

    What :meth:`step` and :meth:`reset_rows` return, and :attr:`last_obs`, are
    new arrays the task never writes into again.
    """

    def __getstate__(self) -> dict:
        # a copy holds arrays of its own, generators at other addresses (read in __setstate__), and
        # configs at other addresses (the scenario cache's keys are their ids)
        return {**self.__dict__, "_arguments": (-1, (), ()), "_obs_pool": BufferPool(), "_published_links": None,
                "_published_link_parameters": None, "_row_views": (-1, None, None), "_scenario_cache": {},
                "_config_choices": None, "_one_group": None}

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._index_choices()
        rows = np.flatnonzero(self._has_generator)
        if rows.size:
            self._handles[rows] = generator_handles(self._generators_of(rows))

    def __init__(self, config: TaskConfig, n_platoons: int, row_configs: Sequence[TaskConfig] | None = None,
                 agent_rewards: bool = False) -> None:  # fmt: skip
        configs = [config] * n_platoons if row_configs is None else list(row_configs)
        if len(configs) != n_platoons:
            raise ValueError(f"row_configs has {len(configs)} configs for {n_platoons} platoons")
        for c in configs:
            if c.shared() != config.shared():
                raise ValueError("every platoon of one batch needs the same n_trucks, leader_saturation, dt, control "
                                 f"and follower_baseline: got {config.shared()} and {c.shared()}")
        self.config, self.row_configs = config, configs
        m = config.platoon.n_trucks
        self.n_trucks = m
        self.n_controlled = m - 1 if config.control == "all" else 1
        distinct = list({id(c): c for c in configs}.values())
        #: no row's links can delay or lose a message (info's V2V arrays are then constants)
        self._ideal_links = all(c.ideal_v2v for c in distinct)
        self.batch = PlatoonBatch(n_platoons, m, config.dt, config.platoon.leader_saturation,
                                  message_depth=1 + max(c.max_delay_steps for c in distinct),
                                  links=not self._ideal_links,
                                  # (one platoon saves nothing by holding them once, and its info would copy each)
                                  link_parameters=_shared_link_parameters(distinct) if n_platoons > 1 else None)
        # the controlled followers' truck indices; int16 holds them all (n_trucks <= 1000)
        self.controlled = np.tile(np.arange(1, 1 + self.n_controlled, dtype=np.int16), (n_platoons, 1))
        ego = self._ego = config.control == "ego"
        # every follower's float64 observation, which the baseline followers of ego mode read
        self.follower_obs = np.zeros((n_platoons if ego else 1, m - 1 if ego else 1, N_FEATURES))
        self.last_obs = np.zeros((n_platoons, self.n_controlled, N_FEATURES), dtype=np.float32)
        self.follower_policy = None
        self.follower_state: np.ndarray | None = None
        if ego:
            from platoon_gym.baselines import make_baseline  # the baselines build on this package: import late

            # each baseline follower runs on its own, from its own observation row
            self.follower_policy = make_baseline(config.follower_baseline, dt=config.dt, layout="local")
        self.n_steps = np.array([c.n_steps for c in configs], dtype=np.int64)
        weights = {id(c): [c.reward_weights[k] for k in REWARD_TERMS] for c in distinct}
        shared = len({tuple(w) for w in weights.values()}) == 1
        #: (batch, terms), or (1, terms) where every row has the same (0.8 MB at 16384 platoons)
        self.weights = np.array([weights[id(c)] for c in (configs[:1] if shared else configs)])
        self.agent_rewards = bool(agent_rewards)
        self.scores = np.zeros((len(REWARD_TERMS) + 1, n_platoons))  # terms, then the reward
        self.flags = np.zeros((len(kernel.FLAGS), n_platoons), dtype=bool)
        self.agent_terms = np.zeros((len(REWARD_TERMS), n_platoons, m - 1) if agent_rewards else (1, 1, 1))
        self._no_base = np.zeros((1, 1))
        self._scratch = tuple(np.zeros(shape) for shape in kernel.scratch_shapes(m))
        self._warned_leader_zero = False
        self._scenario_cache: dict[tuple, Any] = {}  # a choice's cache key -> Disturbance
        self._single_config = row_configs is None or all(c is config for c in configs)
        self._index_choices()
        self._arguments: tuple = (-1, (), ())  # see _kernel_arguments
        #: the compiled step for this batch's size (threads pay off for large batches)
        self._step = kernel.step_parallel if n_platoons >= kernel.PARALLEL_ROWS else kernel.step
        self._obs_pool = BufferPool()
        self._generator_of_row: list[np.random.Generator | None] = [None] * n_platoons
        self._handles = np.zeros((n_platoons, len(HANDLE_COLUMNS)), dtype=np.int64)  # their platoon_gym.draws handles
        self._has_generator = np.zeros(n_platoons, dtype=bool)
        self._published_links: tuple[np.ndarray, np.ndarray] | None = None
        self._published_link_parameters: list[np.ndarray] | None = None
        self._row_views: tuple = (-1, None, None)  # see outcome()
        #: a truck row of ideal V2V's info arrays: delivered, at age 0 [s] (never handed out itself)
        self._ideal_truck_row = (np.ones(m, dtype=bool), np.zeros(m))


    # --- step -------------------------------------------------------------------------------

    def advance(self, actions: np.ndarray) -> None:
        """Apply normalised actions (batch, n_controlled): the reward is then
        ``scores[-1]``, the end flags ``flags`` (kernel.FLAGS). Raises ValueError,
        changing nothing, if an action is not finite."""
        b = self.batch
        actions = np.ascontiguousarray(actions, dtype=np.float64)
        base = self._no_base
        if self.follower_policy is not None:
            _check_finite(actions)
            base, self.follower_state = self.follower_policy.predict(
                self.follower_obs, state=self.follower_state, deterministic=True
            )
            base = np.ascontiguousarray(base, dtype=np.float64)
        obs = self._obs_pool.empty_like(self.last_obs)
        state = b.next_state_block()
        arguments = self._arguments
        if arguments[0] != b.layout_version:
            arguments = self._kernel_arguments()
        if not self._step(actions, base, b.state, state, state is b.state, obs, self.last_obs, *arguments[1]):
            _check_finite(actions)
        b.state = state
        self.last_obs = obs

    def _kernel_arguments(self) -> tuple:
        """(layout version, the arguments of kernel.step after ``obs``, the blocks their table
        points to, kept alive with it), rebuilt when the batch's layout has changed."""
        b = self.batch
        if self._arguments[0] != b.layout_version:
            blocks = (b.memory, b.messages, b.trucks, b.platoon, b.counters, b.leader, b.w_table, b.w_count,
                      b.switch_times, self.controlled, self.weights, self.n_steps, self.scores, self.flags,
                      self.agent_terms, self.follower_obs, *self._scratch)  # fmt: skip
            self._arguments = (b.layout_version, (self.follower_policy is not None, *block_table(blocks), b.dt, b.mode,
                                                  LEADER_DIVERGENCE_BOUND), blocks)  # fmt: skip
        return self._arguments

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Apply normalised actions (batch, n_controlled); returns new arrays (reward,
        terminated, truncated); see :meth:`advance`."""
        self.advance(actions)
        return (self.scores[len(REWARD_TERMS)].copy(), self.flags[kernel.TERMINATED].copy(),
                self.flags[kernel.TRUNCATED].copy())

    def agent_reward(self) -> np.ndarray:
        """Each follower's own reward of the last step, (batch, n_trucks - 1): its
        :attr:`agent_terms` weighted by its row's reward weights (needs ``agent_rewards``)."""
        if not self.agent_rewards:
            raise RuntimeError("agent_reward() needs a task built with agent_rewards=True")
        return sum(self.weights[:, k, None] * self.agent_terms[k] for k in range(len(REWARD_TERMS)))

    @property
    def last_terms(self) -> dict[str, np.ndarray]:
        """The unweighted reward terms of the last step, by name (copies)."""
        return {name: self.scores[k].copy() for k, name in enumerate(REWARD_TERMS)}

    # --- info -------------------------------------------------------------------------------

    def info_arrays(self, rows: np.ndarray | slice = slice(None), publish: bool = False) -> dict[str, Any]:
        """``info`` of ``rows``, each key an array over those rows (leader first per truck).

        With ``publish`` (all rows only) the per-truck arrays are read-only views of
        the batch's blocks, which it then never writes again (see platoon_gym.batch);
        otherwise every array is a copy."""
        b = self.batch
        if publish:
            state, trucks = (_read_only(b.publish(block)) for block in ("state", "trucks"))
        else:
            state, trucks = b.state[:, rows].copy(), b.trucks[:, rows].copy()
        links = self._links(rows, publish)
        return self._assemble(b.time[rows], state, self._with_link_parameters(trucks, publish),
                              b.platoon[kernel.DISTURBANCE, rows].copy(), self.flags[:, rows].copy(),
                              self.scores[:, rows].copy(),
                              self.controlled[rows, 0].astype(np.int64) + 1 if self._ego else None, links)  # fmt: skip

    def info(self, row: int) -> dict[str, Any]:
        """``info`` of one platoon: per-truck arrays (new every call, as Gymnasium asks:
        its checker refuses two calls' arrays that share memory) and Python scalars."""
        return self.outcome(row)[3]

    def outcome(self, row: int) -> tuple[float, bool, bool, dict[str, Any]]:
        """(reward, terminated, truncated, :meth:`info`) of one platoon's last step, as Python
        scalars: what the single env returns."""
        b = self.batch
        views = self._row_views
        if views[0] != row or views[1] is not b.state or views[2] is not b.trucks:
            # views of the blocks the single env reads every step (they are replaced only
            # where published, or reset while published): making them took 1 us of its step
            views = self._row_views = (row, b.state, b.trucks, b.state[:, row], b.trucks[:, row], self.flags[:, row],
                                       self.scores[:, row], b.joint_rows())  # fmt: skip
        flags, scores = views[5].tolist(), views[6].tolist()
        if views[7] is not None:  # one copy of the state, parameter and zero rows (see PlatoonBatch.joint_rows)
            joint = views[7].copy()
            links = (self._ideal_truck_row[0].copy(), joint[-1]) if self._ideal_links else self._links(row)
            state = trucks = iter(joint)  # _assemble takes the state rows, then the parameters' from it
        else:
            state, trucks = views[3].copy(), views[4].copy()
            if b.link_parameters is not None:
                trucks = self._with_link_parameters(trucks)
            links = self._links(row)
        # (.item: Python numbers without numpy scalars in between)
        info = self._assemble(b.counters.item(kernel.STEP_COUNT, row) * b.dt, state, trucks,
                              b.platoon.item(kernel.DISTURBANCE, row), flags, scores,
                              self.controlled.item(row, 0) + 1 if self._ego else None, links)  # fmt: skip
        return scores[-1], flags[kernel.TERMINATED], flags[kernel.TRUNCATED], info

    def _with_link_parameters(self, trucks: np.ndarray, publish: bool = False) -> Sequence[np.ndarray]:
        """Per parameter an array over the rows of ``trucks`` (rows of the parameter block,
        (P, ..., n_trucks)): the block's rows, then the links' where the batch holds them
        once: new arrays, or published, the same read-only broadcasts every step."""
        held = self.batch.link_parameters
        if held is None:
            return trucks
        shape = trucks.shape[1:]
        if len(shape) == 1:  # one platoon of a batch
            return [*trucks, *(row.copy() for row in held)]
        if not publish:
            return [*trucks, *(np.repeat(row[None], shape[0], axis=0) for row in held)]
        if self._published_link_parameters is None or self._published_link_parameters[0].shape != shape:
            self._published_link_parameters = [np.broadcast_to(row, shape) for row in held]
        return [*trucks, *self._published_link_parameters]

    def _links(self, rows: np.ndarray | slice | int, publish: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """(delivered, age [s]) per truck of ``rows``; the leader, which receives nothing,
        counts as delivered with age 0 (comm.start_row keeps it so). Where no link can delay
        or lose a message, they are all delivered at age 0: published, the same read-only
        arrays every step."""
        b = self.batch
        if not self._ideal_links:
            return b.memory[_DELIVERED, rows] > 0, b.memory[_HELD_AGE, rows] * b.dt
        delivered, age = self._ideal_truck_row
        if type(rows) is int:  # the single env, every step: copies of the one row (np.ones took 3 times longer)
            return delivered.copy(), age.copy()
        shape = b.counters[kernel.STEP_COUNT, rows].shape + (self.n_trucks,)
        if not publish:
            return np.ones(shape, dtype=bool), np.zeros(shape)
        if self._published_links is None or self._published_links[0].shape != shape:
            # the one row seen by every platoon: read-only, and no memory per platoon
            self._published_links = (np.broadcast_to(delivered, shape), np.broadcast_to(age, shape))
        return self._published_links

    def _assemble(self, time, state, trucks, disturbance, flags, scores, ego, links) -> dict[str, Any]:
        """The info dict: the one place that names its keys (one platoon or a batch of them).
        ``state`` and ``trucks`` yield their rows in order (they may be one iterator over both)."""
        info: dict[str, Any] = {"time": time}  # [s]
        info.update(zip(STATE_FIELD_NAMES, state))  # per truck, see schema.STATE_FIELDS
        info["disturbance"] = disturbance  # [m/s^2] w over the last step
        info["collision"] = flags[kernel.COLLIDED]
        info["leader_diverged"] = flags[kernel.DIVERGED]
        info["rewards"] = dict(zip(REWARD_TERMS, scores))  # the unweighted terms
        info.update(zip(TRUCK_PARAMETER_NAMES, trucks))  # the realised parameters
        # per truck: whether this instant's message from the truck ahead arrived (the leader's:
        # True, it receives none), and the age [s] of the one it holds (platoon_gym.comm)
        info["v2v_delivered"], info["v2v_message_age"] = links
        if self._ego:
            info["ego"] = ego  # 1-based truck number
        return info




def _shared_link_parameters(configs: Sequence[TaskConfig]) -> np.ndarray | None:
    """The links' parameters of every episode of every config, where they have the same
    (TaskConfig.constant_link_parameters); else None."""
    first = configs[0].constant_link_parameters
    if first is None or any(not np.array_equal(c.constant_link_parameters, first) for c in configs[1:]):
        return None  # (array_equal is False for a None)
    return first


def _read_only(view: np.ndarray) -> np.ndarray:
    view = view.view()
    view.flags.writeable = False
    return view


def _check_finite(actions: np.ndarray) -> None:
    if not np.all(np.isfinite(actions)):
        raise ValueError(f"action must be finite, got {actions}")
