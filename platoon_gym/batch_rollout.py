"""Batched rollouts: many scenarios x orderings x limits x seeds in one batch.

:func:`batch_rollout` runs one episode of an SB3-style policy (the baselines
and SB3 models: ``predict`` takes the batched observation) on each row of one
:class:`~platoon_gym.task.PlatoonTask` and returns a :class:`BatchRollout`:
a :class:`~platoon_gym.trajectory.Trajectory` with a leading batch axis, and
each row's episode length. Row i equals ``rollout(PlatoonEnv(**kwargs_i),
policy, seed=seeds[i], options=options[i])`` exactly
(:meth:`BatchRollout.episode`; tests/test_vector_env.py checks it).

Early ends: a row whose episode ends (collision, diverged leader, duration) is
frozen: the step leaves its state as it is (``PlatoonBatch.active``), so it
stays finite for the policy, and its samples after its end are NaN (masked). ``lengths[i]`` is
its number of steps; ``episode(i)`` cuts the padding off, and the metrics of
:mod:`platoon_gym.metrics` run on ``episode(i)`` (or on the whole batch when
every row ran the same number of steps).

    per_env, seeds = grid(order=["ascending", "descending"], u_max=[1.0, 2.0], seed=range(10))
    result = batch_rollout(make_baseline("static_feedback"), env_id="PlatoonGym/Heterogeneous-v1",
                           per_env_kwargs=per_env, seeds=seeds)
"""

from __future__ import annotations

import dataclasses
import itertools
from typing import Any, Iterable, Mapping, Sequence

import gymnasium as gym
import numpy as np
from gymnasium.utils import seeding

from platoon_gym.metrics import select_episode
from platoon_gym.rollout import Policy
from platoon_gym.schema import INPUT_FIELDS, SAMPLED_FIELDS
from platoon_gym.trajectory import PER_STEP_FIELDS, PER_TRUCK_PARAMETERS, Trajectory
from platoon_gym.vector_env import make_batch_task, per_env_seeds


@dataclasses.dataclass(frozen=True)
class BatchRollout:
    """A batch of episodes: ``trajectory`` (batch axis first, NaN after each row's
    end) and ``lengths`` (steps per row)."""

    trajectory: Trajectory
    lengths: np.ndarray

    def __len__(self) -> int:
        return int(self.lengths.size)

    def episode(self, index: int) -> Trajectory:
        """Row ``index`` as one unpadded episode, as :func:`platoon_gym.rollout.rollout` returns it."""
        t, k = select_episode(self.trajectory, int(index)), int(self.lengths[index])
        cut = {name: getattr(t, name)[: k + 1] for name in SAMPLED_FIELDS}
        cut.update({name: getattr(t, name)[:k] for name in (*INPUT_FIELDS, *PER_STEP_FIELDS)})
        return dataclasses.replace(t, time=t.time[: k + 1], **cut)


def grid(seed: Iterable[int] | None = None, **axes: Sequence[Any]) -> tuple[list[dict[str, Any]], list[int | None]]:
    """The Cartesian product of PlatoonEnv arguments (and seeds) as (per_env_kwargs, seeds)."""
    names = list(axes)
    seeds = list(seed) if seed is not None else [None]
    per_env, seed_list = [], []
    for values in itertools.product(*(axes[n] for n in names)):
        for s in seeds:
            per_env.append(dict(zip(names, values)))
            seed_list.append(s)
    return per_env, seed_list


def batch_rollout(
    policy: Policy,
    *,
    n_platoons: int | None = None,
    env_id: str | None = None,
    per_env_kwargs: Sequence[Mapping[str, Any]] | None = None,
    seeds: int | Sequence[int | None] | None = None,
    options: Mapping[str, Any] | Sequence[Mapping[str, Any] | None] | None = None,
    max_steps: int | None = None,
    deterministic: bool = True,
    label: str = "",
    **env_kwargs: Any,
) -> BatchRollout:
    """One episode of ``policy`` on each of ``n_platoons`` platoons (or one per
    ``per_env_kwargs`` entry). ``env_id`` takes a registered id's arguments, which
    ``env_kwargs`` (shared) and ``per_env_kwargs`` (per row) override. ``seeds``:
    an int s seeds row i with s + i, a list one per row. ``options``: one reset
    options dict for all rows or one per row. Stops after ``max_steps`` steps."""
    if env_id is not None:
        import platoon_gym  # noqa: F401  (registers the ids)

        env_kwargs = {**gym.spec(env_id).kwargs, **env_kwargs}
    n = len(per_env_kwargs) if per_env_kwargs is not None else n_platoons
    if n is None:
        raise ValueError("give n_platoons or per_env_kwargs")
    if max_steps is not None and (isinstance(max_steps, bool) or int(max_steps) != max_steps or max_steps < 1):
        raise ValueError(f"max_steps must be an integer >= 1 or None, got {max_steps!r}")
    task = make_batch_task(n, env_kwargs, per_env_kwargs)
    seed_list = per_env_seeds(seeds, n)
    option_list = list(options) if options is not None and not isinstance(options, Mapping) else [options] * n
    if len(seed_list) != n or len(option_list) != n:
        raise ValueError(f"seeds and options must give one entry per platoon ({n})")
    task.reset_rows(list(range(n)), [seeding.np_random(s)[0] for s in seed_list], option_list)
    b = task.batch
    steps = int(max_steps) if max_steps is not None else int(task.n_steps.max())
    m = task.n_trucks
    record = {name: np.full((n, steps + 1, m), np.nan) for name in SAMPLED_FIELDS}
    record.update({name: np.full((n, steps, m), np.nan) for name in INPUT_FIELDS})
    record.update({name: np.full((n, steps), np.nan) for name in PER_STEP_FIELDS})
    for name in SAMPLED_FIELDS:
        record[name][:, 0] = b.field(name)
    lengths = np.zeros(n, dtype=np.int64)
    terminated = np.zeros(n, dtype=bool)
    state, episode_start = None, np.ones(n, dtype=bool)
    for k in range(steps):
        action, state = policy.predict(task.last_obs, state=state, episode_start=episode_start, deterministic=deterministic)
        episode_start = np.zeros(n, dtype=bool)
        rows = np.flatnonzero(b.active)
        reward, term, trunc = task.step(np.asarray(action).reshape(n, task.n_controlled))
        for name in SAMPLED_FIELDS:
            record[name][rows, k + 1] = b.field(name)[rows]
        for name in INPUT_FIELDS:
            record[name][rows, k] = b.field(name)[rows]
        record["disturbance"][rows, k] = b.disturbance[rows]
        record["reward"][rows, k] = reward[rows]
        lengths[rows] += 1
        ended = rows[(term | trunc)[rows]]
        terminated[ended] = term[ended]
        b.active[ended] = 0  # frozen from now on
        if not b.active.any():
            break
    last = int(lengths.max())
    trajectory = Trajectory(
        time=np.arange(last + 1) * b.dt,
        **{name: record[name][:, : last + 1] for name in SAMPLED_FIELDS},
        **{name: record[name][:, :last] for name in (*INPUT_FIELDS, *PER_STEP_FIELDS)},
        terminated=terminated,
        parameters={name: b.field(name).copy() for name in PER_TRUCK_PARAMETERS},
        dt=float(b.dt),
        label=label,
    )
    return BatchRollout(trajectory=trajectory, lengths=lengths)
