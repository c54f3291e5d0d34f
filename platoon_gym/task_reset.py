"""PlatoonTask's resets, in a module of their own: what a reset of a batch's rows draws
from each row's generator and in which order, the rows grouped by config and scenario,
and the one compiled call (platoon_gym.reset_kernel) where only compiled code draws.

:class:`TaskResets` is a part of :class:`platoon_gym.task.PlatoonTask` (its base): its
methods read and write the task's attributes, which PlatoonTask.__init__ makes.
"""

from __future__ import annotations

import warnings
from typing import Any, Mapping, Sequence

import numpy as np

from platoon_gym import kernel, reset_kernel
from platoon_gym.batch import row_index
from platoon_gym.config import TaskConfig, check_reset_options
from platoon_gym.draws import generator_handles, int64_seeds
from platoon_gym.leader import LeaderGains, leader_speed_dc_gain, leader_speed_zero
from platoon_gym.params import realise_rows
from platoon_gym.scenarios import Disturbance, check_scenario, draws_from_generator, make_scenario

_SCENARIO_CACHE_SIZE = 256


class TaskResets:
    """The resets of :class:`platoon_gym.task.PlatoonTask` (see the module docstring)."""

    def reset_rows(self, rows: Sequence[int], rngs: Sequence[np.random.Generator] | None = None,
                   options: Sequence[Mapping[str, Any] | None] | None = None, obs_in_place: bool = False) -> None:  # fmt: skip
        """Draw parameters, scenario and start state of each row from its own generator
        (in this order: parameters, scenario, ego, initial spacing errors, and the seed of
        the row's stream of lost messages and sensor noise where its config has them).

        ``rngs``: one generator per row; None: each row's generator of its last reset
        (an autoreset). ``options``: one per row (each may be None); None: none at all.
        Every option is validated before anything changes. :attr:`last_obs` becomes a
        new array, unless ``obs_in_place`` (the caller has not handed the current one
        out, e.g. an autoreset right after a step).

        Where only compiled code draws (TaskConfig.draws_only_compiled and a scenario that
        draws nothing) and the rows share one config, the reset is one compiled call
        (reset_kernel.reset_rows, on numba's threads from reset_kernel.PARALLEL_RESETS rows):
        the single env's randomised reset, and a vector env's autoresets."""
        rows = np.asarray(rows, dtype=np.intp)
        index = row_index(rows)
        groups = self._groups(rows, options)  # validates every option first
        if rngs is None:
            if not self._has_generator[index].all():
                raise ValueError("reset_rows without generators needs rows that were reset with one before")
        else:
            self._keep_generators(rows, rngs)
        obs = self.last_obs if obs_in_place else self._obs_pool.copy(self.last_obs)  # the last one may be held
        disturbance = self._compiled_reset_disturbance(groups, rows)
        if disturbance is not None:
            self._reset_compiled(rows, index, groups[0][0], disturbance, obs)
        else:
            self._reset_groups(rows, index, groups, obs)
        if self.follower_state is not None:
            self.follower_state[index] = 0.0
        if self.agent_rewards:
            self.agent_terms[:, index] = 0.0
        self.last_obs = obs

    def _compiled_reset_disturbance(self, groups: list[tuple], rows: np.ndarray) -> Disturbance | None:
        """The one disturbance of every row where the reset can be one compiled call
        (reset_kernel.reset_rows): one group of rows, and nothing drawn outside compiled code
        (a scenario that draws nothing, see TaskConfig.draws_only_compiled); else None."""
        if len(groups) != 1 or not groups[0][0].draws_only_compiled:
            return None
        return self._compiled_scenario(groups[0][1], rows)

    def _reset_compiled(self, rows: np.ndarray, index: np.ndarray | slice, cfg: TaskConfig, disturbance: Disturbance,
                        obs: np.ndarray) -> None:  # fmt: skip
        if cfg.control != "ego":
            ego = reset_kernel.NO_EGO
        else:
            ego = reset_kernel.RANDOM_EGO if cfg.ego == "random" else int(cfg.ego)
        b = self.batch
        first_k3_above_one = reset_kernel.reset_rows(
            rows, self._handles[index], cfg.platoon._draw_plan, ego, cfg.platoon.v_ref, cfg.loss_model_index,
            cfg.sensor_noise_std, cfg.draws_while_stepping, self.controlled, obs, self.follower_obs,
            self.follower_policy is not None, self.flags, self.scores, reset_kernel.threaded(rows.size),
            *b.begin_reset(rows, disturbance))
        if first_k3_above_one >= 0 and not self._warned_leader_zero:  # see the warning
            row = rows[first_k3_above_one]
            gains = b.platoon[[kernel.K1, kernel.K2, kernel.K3], row]
            self._warn_if_leader_non_minimum_phase(gains, b.trucks[kernel.TAU, row, 0], b.trucks[kernel.H, row, 0])

    def _reset_groups(self, rows: np.ndarray, index: np.ndarray | slice, groups: list[tuple], obs: np.ndarray) -> None:
        """The reset of ``rows`` group by group, with numpy's draws in Python where a config
        has them (see reset_rows for their order)."""
        handles = self._handles[index]
        m = self.n_trucks
        for cfg, choice, members in groups:
            if members is None:  # one group: every row
                group_rows, group_handles = rows, handles
            else:
                group_rows, group_handles = rows[members], handles[members]
            realised = realise_rows(cfg.platoon, None, group_handles)
            above = np.flatnonzero(realised.gains[:, 2] > 1.0)  # k3 > 1: see the warning
            if above.size and not self._warned_leader_zero:
                k = above[0]
                self._warn_if_leader_non_minimum_phase(realised.gains[k], realised.values[kernel.TAU, k, 0],
                                                       realised.values[kernel.H, k, 0])  # fmt: skip
            disturbances = self._scenarios(choice, group_rows)
            errors = np.zeros((group_rows.size, m))
            if cfg.control == "ego" or cfg.initial_spacing_error_std > 0:
                for k, (row, rng) in enumerate(zip(group_rows.tolist(), self._generators_of(group_rows))):
                    if cfg.control == "ego":
                        self.controlled[row, 0] = int(rng.integers(1, m)) if cfg.ego == "random" else int(cfg.ego)
                    if cfg.initial_spacing_error_std > 0:
                        errors[k, 1:] = rng.normal(0.0, cfg.initial_spacing_error_std, size=m - 1)
            streams = None
            if cfg.draws_while_stepping:
                streams = np.empty(group_rows.size, dtype=np.int64)  # each row's last draw, compiled
                int64_seeds(group_handles, streams)
            self.batch.set_rows(group_rows, realised, np.full(group_rows.size, cfg.platoon.v_ref), disturbances,
                                errors, cfg.loss_model_index, cfg.sensor_noise_std, streams)  # fmt: skip
        b = self.batch
        threaded = reset_kernel.threaded(rows.size)
        first = reset_kernel.first_observation_parallel if threaded else reset_kernel.first_observation
        first(rows, b.state, b.memory, b.messages, b.trucks, b.platoon, b.counters, self.controlled, obs,
              self.follower_obs, self.follower_policy is not None, b.dt, self.flags, self.scores)

    def _keep_generators(self, rows: np.ndarray, rngs: Sequence[np.random.Generator]) -> None:
        """Each row's generator is now rngs[k]; its platoon_gym.draws handles are read again only
        for a new generator."""
        for row, rng in zip(rows.tolist(), rngs):
            if self._generator_of_row[row] is not rng:
                self._generator_of_row[row] = rng
                self._handles[row] = generator_handles([rng])[0]
                self._has_generator[row] = True

    def _groups(self, rows: np.ndarray, options: Sequence[Mapping[str, Any] | None] | None) -> list[tuple]:
        """(TaskConfig, scenario choice, positions in ``rows``) of each group of rows that
        share a config and a scenario; a choice is (name, parameters, cache key), the key
        naming a scenario that draws nothing so that it is compiled once. One group of
        every row has positions None. Every option is validated here, before anything
        changes."""
        if self._single_config and (options is None or all(option is None for option in options)):  # one group
            return [self._one_group]
        if options is None:
            options = [None] * rows.size
        groups: dict[tuple[int, int], tuple] = {}
        checked: dict[int, tuple] = {}
        for k, (row, option) in enumerate(zip(rows.tolist(), options)):
            cfg = self.row_configs[row]
            if option is None:
                choice = self._config_choices[id(cfg)]
            else:
                if id(option) not in checked:
                    scenario, scenario_params = check_reset_options(option)
                    name = cfg.scenario if scenario is None else scenario
                    picked = (cfg.scenario_params if scenario is None and scenario_params is None
                              else (scenario_params or {}))  # fmt: skip
                    check_scenario(name, dict(picked))
                    checked[id(option)] = (option, (name, dict(picked), (name, repr(sorted(picked.items())))))
                choice = checked[id(option)][1]
            key = (id(cfg), id(choice))
            if key not in groups:
                groups[key] = (cfg, choice, [])
            groups[key][2].append(k)
        if len(groups) == 1:
            return [(cfg, choice, None) for cfg, choice, _ in groups.values()]
        return [(cfg, choice, np.asarray(members)) for cfg, choice, members in groups.values()]

    def _generators_of(self, rows: np.ndarray) -> list[np.random.Generator]:
        """The generators of ``rows`` (listed only where Python draws from them)."""
        of_row = self._generator_of_row
        return [of_row[row] for row in rows.tolist()]

    def _scenarios(self, choice: tuple, rows: np.ndarray) -> Disturbance | list[Disturbance]:
        """The disturbance of each of ``rows``' episodes: drawn from each row's generator,
        or one for all, compiled once for a scenario that draws nothing."""
        compiled = self._compiled_scenario(choice, rows)
        if compiled is not None:
            return compiled
        name, parameters, _ = choice
        return [make_scenario(name, dict(parameters), rng) for rng in self._generators_of(rows)]

    def _compiled_scenario(self, choice: tuple, rows: np.ndarray) -> Disturbance | None:
        """The one disturbance of a scenario that draws nothing, compiled once (kept by the
        choice's cache key); None for a scenario that draws."""
        name, parameters, key = choice
        cached = self._scenario_cache.get(key)  # only scenarios that draw nothing are kept
        if cached is not None or draws_from_generator(name):
            return cached
        if len(self._scenario_cache) >= _SCENARIO_CACHE_SIZE:
            self._scenario_cache.clear()
        self._scenario_cache[key] = compiled = make_scenario(name, dict(parameters), self._generator_of_row[rows[0]])
        return compiled

    def _index_choices(self) -> None:
        """Each config's own scenario choice, one tuple per config, so that _groups puts the
        rows of a config without options in one group (it tells choices apart by identity),
        and _groups' one group of every row. Rebuilt after unpickling: the cache keys are the
        configs' ids."""
        configs = {id(c): c for c in (self.config, *self.row_configs)}
        self._config_choices = {key: (c.scenario, c.scenario_params, ("config", key)) for key, c in configs.items()}
        self._one_group = (self.config, self._config_choices[id(self.config)], None)

    def _warn_if_leader_non_minimum_phase(self, gains: np.ndarray, tau: float, h: float) -> None:
        gains, tau, h = LeaderGains(*gains.tolist()), float(tau), float(h)
        zero = leader_speed_zero(gains, tau, h)
        if zero > 0:
            self._warned_leader_zero = True
            warnings.warn(
                f"leader gains {tuple(round(g, 3) for g in gains)} for tau_1 = {tau:.3g} s "
                f"give V_1/W a right-half-plane zero at s = {zero:.3g}: a braking disturbance first makes the "
                f"leader speed up (steady gain {leader_speed_dc_gain(gains, tau, h):.3g} "
                "m/s per m/s^2), and under tight input limits its controller can wind up, which ends the episode "
                "(info['leader_diverged']). Choose other leader_poles or a larger leader tau (docs/model.md "
                "section 3).",
                stacklevel=6,
            )
