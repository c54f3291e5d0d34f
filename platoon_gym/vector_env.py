"""The native vector env: N platoons stepped in one call on one shared batch.

``gym.make_vec("PlatoonGym/Heterogeneous-v1", num_envs=N)`` (every platoon id
registers this class as its ``vector_entry_point``) returns a
:class:`PlatoonVectorEnv`: one :class:`~platoon_gym.task.PlatoonTask` of N
rows, so there is no copy of the physics, of the observation or of the reward:
sub-env i behaves exactly as ``PlatoonEnv(**kwargs)`` reset with seed + i
(tests/test_vector_env.py checks it step by step against N single envs).

Autoreset: Gymnasium 1.x ``NEXT_STEP`` (``metadata["autoreset_mode"]``), as
gymnasium's SyncVectorEnv: the step that ends an episode returns its last
observation, reward and info; the next call to ``step`` ignores that sub-env's
action, resets it (from its own generator, not reseeded) and returns the first
observation of its new episode with reward 0, terminated = truncated = False
and the reset info.

Seeding: ``reset(seed=s)`` seeds sub-env i with s + i (a list gives one seed
per sub-env, None entries keep that sub-env's generator), each generator made
as gymnasium makes an env's (``gymnasium.utils.seeding.np_random``).

Per-sub-env parameters: ``per_env_kwargs`` is a list of N dicts of PlatoonEnv
arguments that override the common ones for that sub-env, e.g. a sweep
``[{"order": o, "u_max": u} for o in orders for u in limits]``. Anything may
differ except ``n_trucks``, ``leader_saturation``, ``dt``, ``control``,
``follower_baseline`` and ``render_mode`` (one batch). ``reset(options=...)``
takes one dict for all sub-envs (as SyncVectorEnv; ``"reset_mask"`` resets only
the masked ones) or a list of N dicts.

Infos follow gymnasium's vector convention: the single env's keys, each an
array over sub-envs with a boolean ``"_key"`` mask (nested for ``rewards``).

Held arrays: nothing the env returns is ever written again. The per-truck info
arrays are read-only views of the batch's blocks, which the batch then leaves
alone (the next step writes a new state block, a reset copies the block it
changes: see :mod:`platoon_gym.batch`); everything else is a new array.
"""

from __future__ import annotations

from typing import Any, Mapping, Sequence

import gymnasium as gym
import numpy as np
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from platoon_gym.config import TaskConfig, make_task_config
from platoon_gym.observation import N_FEATURES
from platoon_gym.task import PlatoonTask


def per_env_seeds(seed: int | Sequence[int | None] | None, n: int) -> list[int | None]:
    """None -> no seeds; an int s -> s, s + 1, ..., s + n - 1 (as SyncVectorEnv); a list as given.
    Anything else (a float, a str, a list holding one) is a ValueError naming ``seed``."""
    if seed is None:
        return [None] * n
    if _is_seed(seed):
        return [int(seed) + i for i in range(n)]
    if isinstance(seed, (str, bytes, Mapping)) or not hasattr(seed, "__iter__") or not all(
        s is None or _is_seed(s) for s in seed
    ):
        raise ValueError(f"seed must be None, an int or a list of num_envs = {n} ints (or None), got {seed!r}")
    return list(seed)


def _is_seed(value: Any) -> bool:
    return isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_))


def env_config(kwargs: Mapping[str, Any], _cache: dict | None = None) -> TaskConfig:
    """The validated TaskConfig PlatoonEnv(**kwargs) would run with (same errors)."""
    if not isinstance(kwargs, Mapping):
        raise ValueError(f"env arguments must be a dict of PlatoonEnv arguments, got {kwargs!r}")
    key = repr(sorted(kwargs.items()))
    if _cache is not None and key in _cache:
        return _cache[key]
    config = make_task_config(**{k: v for k, v in kwargs.items() if k != "render_mode"})
    if _cache is not None:
        _cache[key] = config
    return config


def make_batch_task(num_envs: int, env_kwargs: Mapping[str, Any], per_env_kwargs: Sequence[Mapping[str, Any]] | None = None,
                    **task_kwargs: Any) -> PlatoonTask:  # fmt: skip
    """One PlatoonTask of ``num_envs`` rows from PlatoonEnv arguments (see the module docstring)."""
    if isinstance(num_envs, bool) or not isinstance(num_envs, (int, np.integer)) or num_envs < 1:
        raise ValueError(f"num_envs must be an integer >= 1, got {num_envs!r}")
    cache: dict = {}
    base = env_config(env_kwargs, cache)
    rows = None
    if per_env_kwargs is not None:
        if isinstance(per_env_kwargs, (str, bytes, Mapping)) or not hasattr(per_env_kwargs, "__iter__"):
            raise ValueError(f"per_env_kwargs must be a list of num_envs = {num_envs} dicts of PlatoonEnv arguments "
                             f"(or None), got {per_env_kwargs!r}")  # fmt: skip
        per_env_kwargs = list(per_env_kwargs)
        if len(per_env_kwargs) != num_envs:
            raise ValueError(f"per_env_kwargs has {len(per_env_kwargs)} entries for num_envs = {num_envs}")
        for i, kw in enumerate(per_env_kwargs):
            if kw is not None and not isinstance(kw, Mapping):
                raise ValueError(f"per_env_kwargs[{i}] must be a dict of PlatoonEnv arguments (or None), got {kw!r}")
            if "render_mode" in (kw or {}):
                raise ValueError(f"per_env_kwargs[{i}]: render_mode is shared by all sub-envs; pass it once")
        rows = [_row_config(i, {**env_kwargs, **(kw or {})}, cache) for i, kw in enumerate(per_env_kwargs)]
    return PlatoonTask(base, int(num_envs), row_configs=rows, **task_kwargs)


def _row_config(i: int, kwargs: Mapping[str, Any], cache: dict) -> TaskConfig:
    """env_config of sub-env i, its errors prefixed with the entry of per_env_kwargs they come from."""
    try:
        return env_config(kwargs, cache)
    except (TypeError, ValueError) as exc:
        raise type(exc)(f"per_env_kwargs[{i}]: {exc}") from None


class PlatoonVectorEnv(VectorEnv):
    """N platoons as one Gymnasium vector env (see the module docstring).

    Arguments: ``num_envs``; ``per_env_kwargs`` (list of N dicts, optional);
    ``max_episode_steps`` (optional extra step limit, as gym.make's TimeLimit);
    every other keyword is a PlatoonEnv argument shared by all sub-envs.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10, "autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(self, num_envs: int = 1, *, per_env_kwargs: Sequence[Mapping[str, Any]] | None = None,
                 max_episode_steps: int | None = None, **env_kwargs: Any) -> None:  # fmt: skip
        render_mode = env_kwargs.get("render_mode")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode of the vector env must be None or 'rgb_array', got {render_mode!r}")
        self.task = make_batch_task(num_envs, env_kwargs, per_env_kwargs)
        self.num_envs = self.task.batch.n_platoons
        if max_episode_steps is not None:
            if isinstance(max_episode_steps, bool) or int(max_episode_steps) != max_episode_steps or max_episode_steps < 1:
                raise ValueError(f"max_episode_steps must be an integer >= 1 or None, got {max_episode_steps!r}")
            np.minimum(self.task.n_steps, int(max_episode_steps), out=self.task.n_steps)
        self.render_mode = render_mode
        self.metadata = dict(self.metadata)
        n = self.task.n_controlled
        self.single_action_space = gym.spaces.Box(-1.0, 1.0, shape=(n,), dtype=np.float32)
        self.single_observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(n, N_FEATURES), dtype=np.float32)
        self.action_space = _lean_batch_space(self.single_action_space, self.num_envs)
        self.observation_space = _lean_batch_space(self.single_observation_space, self.num_envs)
        self._generators: list[np.random.Generator | None] = [None] * self.num_envs
        self._seeds: list[int | None] = [None] * self.num_envs
        self._autoreset = np.zeros(self.num_envs, dtype=bool)
        self._numeric_actions = NumericActions(self.action_space.shape)
        self._needs_reset = True
        self._renderer = None
        self._all_present: np.ndarray | None = None

    @property
    def dt(self) -> float:
        return self.task.config.dt

    @property
    def np_random(self) -> tuple[np.random.Generator | None, ...]:
        """The sub-envs' generators (as SyncVectorEnv)."""
        return tuple(self._generators)

    @property
    def np_random_seed(self) -> tuple[int | None, ...]:
        return tuple(self._seeds)

    def reset(self, *, seed: int | Sequence[int | None] | None = None, options: Any = None):
        n = self.num_envs
        seeds = per_env_seeds(seed, n)
        if len(seeds) != n:
            raise ValueError(f"seed must be None, an int or a list of num_envs = {n} seeds, got {len(seeds)}")
        rows, per_row = np.arange(n), [options] * n
        if isinstance(options, Mapping) and "reset_mask" in options:
            options = dict(options)
            mask = options.pop("reset_mask")
            if not isinstance(mask, np.ndarray) or mask.shape != (n,) or mask.dtype != np.bool_ or not mask.any():
                raise ValueError(f"options['reset_mask'] must be a bool array of shape ({n},) with a True")
            rows, per_row = np.flatnonzero(mask), [options or None] * n
        elif options is not None and not isinstance(options, Mapping):
            if isinstance(options, (str, bytes)) or not hasattr(options, "__iter__"):
                raise ValueError(f"options must be a dict or a list of num_envs = {n} dicts, got {options!r}")
            per_row = list(options)
            if len(per_row) != n:
                raise ValueError(f"options must be a dict or a list of num_envs = {n} dicts, got {len(per_row)}")
        for i in rows:
            if seeds[i] is not None:
                self._generators[i], self._seeds[i] = seeding.np_random(int(seeds[i]))
            elif self._generators[i] is None:
                self._generators[i], self._seeds[i] = seeding.np_random()
        self.task.reset_rows(rows.tolist(), [self._generators[i] for i in rows], [per_row[i] for i in rows])
        self._autoreset[rows] = False
        self._needs_reset = False
        return self.task.last_obs, self._infos(None if rows.size == n else rows)

    def step(self, actions):
        if self._needs_reset:
            raise RuntimeError("call reset() before step()")
        actions = self._numeric_actions(actions)
        if actions.shape != self.action_space.shape:
            raise ValueError(f"actions must have shape {self.action_space.shape}, got {actions.shape}")
        resets = self._autoreset.any()
        reward, terminated, truncated = self.task.step(actions)  # new arrays
        if resets:  # NEXT_STEP: sub-envs that ended last step start over now
            rows = np.flatnonzero(self._autoreset)
            self.task.reset_rows(rows, obs_in_place=True)  # each from its generator, which the task keeps
            reward[rows], terminated[rows], truncated[rows] = 0.0, False, False
        self._autoreset = terminated | truncated
        return self.task.last_obs, reward, terminated, truncated, self._infos()

    def _infos(self, rows: np.ndarray | None = None) -> dict[str, Any]:
        """The single env's info, batched in gymnasium's vector convention: of the sub-envs
        ``rows`` (a partial reset), or of all."""
        if rows is None:  # every sub-env has the keys: one read-only mask for them all, every step
            if self._all_present is None or self._all_present.flags.writeable:  # (a copy's is writable)
                self._all_present = np.ones(self.num_envs, dtype=bool)
                self._all_present.flags.writeable = False
            present = self._all_present
        else:
            present = np.zeros(self.num_envs, dtype=bool)
            present[rows] = True
            present.flags.writeable = False
        return _with_masks(self.task.info_arrays(publish=True), present, rows)

    def render(self) -> tuple[np.ndarray, ...] | None:
        if self.render_mode is None:
            gym.logger.warn("render() called without render_mode; pass render_mode='rgb_array'")
            return None
        from platoon_gym.rendering import PlatoonRenderer

        if self._renderer is None:
            self._renderer = PlatoonRenderer(self.render_mode, self.metadata["render_fps"])
        return tuple(self._renderer.render(self.task, row) for row in range(self.num_envs))

    def close_extras(self, **kwargs: Any) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


class NumericActions:
    """Actions as float64, or a ValueError naming them (a cast would drop an imaginary part).

    An array of ``shape`` and another real dtype (a Box's float32 samples, a policy's output)
    is converted into one buffer that every later step reuses: a new array that large each step
    comes from fresh pages (malloc hands freed ones back to the system). The buffer is made at
    the first such array, not before: made up front, it raised the peak memory of a float64
    caller, who never writes it, by 1.1 MB at 16384 x 10 (measured with and without it). What a
    call returns is valid until the next call."""

    def __init__(self, shape: tuple[int, ...]):
        self.shape = tuple(shape)
        self._buffer: np.ndarray | None = None

    def __call__(self, actions: Any) -> np.ndarray:
        if (type(actions) is np.ndarray and actions.shape == self.shape
                and actions.dtype.kind in "biuf" and actions.dtype != np.float64):  # fmt: skip
            if self._buffer is None:
                self._buffer = np.empty(self.shape)
            np.copyto(self._buffer, actions)
            return self._buffer
        try:
            if np.iscomplexobj(actions):
                raise TypeError
            return np.asarray(actions, dtype=np.float64)
        except (TypeError, ValueError, OverflowError):
            raise ValueError(f"actions must be real numbers with shape {self.shape}, got {actions!r}") from None


def _lean_batch_space(space: gym.spaces.Box, n: int) -> gym.spaces.Box:
    """``batch_space(space, n)`` with its bound arrays as read-only broadcasts of the
    single space's: gymnasium tiles them (18 MB at 16384 x 9 x 12 float32)."""
    batched = batch_space(space, n)
    for name in ("low", "high", "bounded_below", "bounded_above"):
        setattr(batched, name, np.broadcast_to(getattr(space, name), (n, *space.shape)))
    return batched


def _with_masks(values: dict[str, Any], present: np.ndarray, rows: np.ndarray | None) -> dict[str, Any]:
    """Add the "_key" masks, ``present`` (read-only, (n,) bool, True at ``rows``; None: all);
    where it is False the values are zeros, as gymnasium's SyncVectorEnv leaves the sub-envs
    that gave no info."""
    out: dict[str, Any] = {}
    for key, value in values.items():
        if isinstance(value, dict):
            value = _with_masks(value, present, rows)
        elif rows is not None:  # zeros (calloc'd pages), then the rows that have the key
            partial = np.zeros(value.shape, dtype=value.dtype)
            partial[rows] = value[rows]
            value = partial
        out[key] = value
        out["_" + key] = present
    return out
