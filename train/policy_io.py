"""The fixed layer between a platoon env's raw observation/action and a
network's: :class:`PolicyIO`, saved in a run's ``config.yaml`` as ``policy_io``
so that a policy sees at evaluation exactly what it saw in training.

* ``columns``: the observation columns the network reads, by name (a run
  records them, so a policy keeps reading its own columns when the env gains
  others); the defaults are :data:`platoon_gym.schema.OBSERVATION_COLUMNS`.
* ``obs_scaling: physical`` (default): every column is shifted and scaled by
  fixed physical constants (``obs_offset``, ``obs_scale``, recorded with the
  run; their defaults are the schema's: gaps by 10 m around 12.5 m, spacing
  errors by 0.5 m, speeds by 5 m/s around 20 m/s, accelerations and commands
  by 1-2 m/s^2, tau, h and limits around their usual values), then clipped to
  +-10. Fixed constants, unlike running
  statistics, mean the same thing on every platoon, which is what a local
  policy deployed on other lengths and limits needs (a feature that is constant
  in training, e.g. h = 0.5 s, would get a zero running variance). ``none``
  passes the raw features. SB3's VecNormalize can be stacked on top
  (``normalize`` in the hyperparameters; its statistics are saved as
  ``vecnormalize.json`` and applied on top of this layer).
* ``action: physical`` (default): the network's output a in [-1, 1] is a
  commanded acceleration u = action_scale * a [m/s^2], converted to the env's
  normalised action with the truck's own observed limits (so one policy serves
  trucks with different limits; demands beyond a truck's limits saturate).
  ``normalized`` passes the network's output to the env unchanged.
* ``residual: static_feedback`` (optional, off by default): u = u_static(obs) +
  action_scale * a, i.e. the network learns a correction to the thesis's static
  feedback (residual policy learning).
* ``deadzone: d`` (default 0): in ``physical`` mode the network's output goes
  through a soft threshold sign(a) max(abs(a) - d, 0) / (1 - d) first, so a
  near-zero output is exactly zero (with a residual: exactly the static
  feedback, which is exact when unsaturated) while the full range stays
  reachable.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Mapping

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from platoon_gym.actions import command_to_action
from platoon_gym.observation import U_MAX, U_MIN
from platoon_gym.schema import OBSERVATION_COLUMNS, OBSERVATION_NAMES, column_index

OBS_CLIP = 10.0
#: What a run that recorded no ``columns`` read: the twelve columns of the first
#: observation, with the scaling constants it was trained with.
LEGACY_COLUMNS: tuple[str, ...] = OBSERVATION_NAMES[:12]
_COLUMN = {c.name: c for c in OBSERVATION_COLUMNS}

OBS_SCALINGS = ("physical", "none")
ACTION_MODES = ("physical", "normalized")
RESIDUALS = (None, "static_feedback")
POLICY_IO_DEFAULTS: dict[str, Any] = {"obs_scaling": "physical", "action": "physical", "action_scale": 4.0,
                                      "residual": None, "deadzone": 0.0, "columns": None, "obs_offset": None,
                                      "obs_scale": None}


@dataclasses.dataclass(frozen=True)
class PolicyIO:
    """The fixed layer between the env's raw observation/action and the network's
    (see the module docstring). Works on any leading axes."""

    obs_scaling: str = "physical"
    action: str = "physical"
    action_scale: float = 4.0
    residual: str | None = None
    deadzone: float = 0.0
    columns: tuple[str, ...] = OBSERVATION_NAMES
    obs_offset: tuple[float, ...] = tuple(c.offset for c in OBSERVATION_COLUMNS)
    obs_scale: tuple[float, ...] = tuple(c.scale for c in OBSERVATION_COLUMNS)

    def __post_init__(self) -> None:
        index = np.array([column_index(c) for c in self.columns], dtype=np.intp)
        if not (len(self.obs_offset) == len(self.obs_scale) == index.size) or not all(x > 0 for x in self.obs_scale):
            raise ValueError(f"policy_io: columns, obs_offset and obs_scale need one entry per column (scales > 0), "
                             f"got {self.columns!r}, {self.obs_offset!r}, {self.obs_scale!r}")
        object.__setattr__(self, "_index", index)
        object.__setattr__(self, "_offset", np.asarray(self.obs_offset, dtype=np.float64))
        object.__setattr__(self, "_scale", np.asarray(self.obs_scale, dtype=np.float64))

    @classmethod
    def from_config(cls, config: Mapping[str, Any] | None, where: str = "policy_io") -> "PolicyIO":
        config = dict(config or {})
        unknown = sorted(set(config) - set(POLICY_IO_DEFAULTS))
        if unknown:
            raise ValueError(f"{where}: unknown key(s) {', '.join(unknown)}; allowed: {', '.join(POLICY_IO_DEFAULTS)}")
        merged = {**POLICY_IO_DEFAULTS, **config}
        if merged["obs_scaling"] not in OBS_SCALINGS:
            raise ValueError(f"{where}.obs_scaling must be one of {OBS_SCALINGS}, got {merged['obs_scaling']!r}")
        if merged["action"] not in ACTION_MODES:
            raise ValueError(f"{where}.action must be one of {ACTION_MODES}, got {merged['action']!r}")
        if merged["residual"] not in RESIDUALS:
            raise ValueError(f"{where}.residual must be one of {RESIDUALS}, got {merged['residual']!r}")
        try:
            scale = float(merged["action_scale"])
        except (TypeError, ValueError):
            scale = float("nan")
        if not (np.isfinite(scale) and scale > 0):
            raise ValueError(f"{where}.action_scale must be a number > 0, got {merged['action_scale']!r}")
        if merged["residual"] is not None and merged["action"] != "physical":
            raise ValueError(f"{where}: residual needs action: physical")
        try:
            deadzone = float(merged["deadzone"])
        except (TypeError, ValueError):
            deadzone = float("nan")
        if not (0.0 <= deadzone < 1.0):
            raise ValueError(f"{where}.deadzone must be a number in [0, 1), got {merged['deadzone']!r}")
        columns = merged["columns"]
        if columns is None:  # a run from before the columns were recorded
            columns = LEGACY_COLUMNS
        if isinstance(columns, str) or not all(isinstance(c, str) and c in _COLUMN for c in columns):
            raise ValueError(f"{where}.columns must be a list of observation column names ({', '.join(OBSERVATION_NAMES)}), "
                             f"got {columns!r}")
        offset = merged["obs_offset"] if merged["obs_offset"] is not None else [_COLUMN[c].offset for c in columns]
        scale_of = merged["obs_scale"] if merged["obs_scale"] is not None else [_COLUMN[c].scale for c in columns]
        try:
            offset, scale_of = tuple(float(x) for x in offset), tuple(float(x) for x in scale_of)
        except (TypeError, ValueError):
            raise ValueError(f"{where}.obs_offset and obs_scale must be lists of numbers") from None
        return cls(merged["obs_scaling"], merged["action"], scale, merged["residual"], deadzone, tuple(columns),
                   offset, scale_of)  # fmt: skip

    def as_dict(self) -> dict[str, Any]:
        out = dataclasses.asdict(self)
        out.update(columns=list(self.columns), obs_offset=list(self.obs_offset), obs_scale=list(self.obs_scale))
        return out

    def network_spaces(self, rows: int) -> tuple[spaces.Box, spaces.Box]:
        """(observation, action) spaces of a network that takes ``rows`` observation rows at once."""
        return (spaces.Box(-np.inf, np.inf, shape=(rows, len(self.columns)), dtype=np.float32),
                spaces.Box(-1.0, 1.0, shape=(rows,), dtype=np.float32))

    def scale_observation(self, observation: np.ndarray) -> np.ndarray:
        """The network's input: this policy's columns of the env's observation, scaled."""
        obs = np.asarray(observation, dtype=np.float64)[..., self._index]
        if self.obs_scaling == "physical":
            obs = np.clip((obs - self._offset) / self._scale, -OBS_CLIP, OBS_CLIP)
        # Errors that decay to ~1e-39 in a converged platoon are float32 subnormals, and the
        # CPU's arithmetic on them made a 576-row forward pass 13x slower (9.2 vs 0.7 ms): flush them.
        return np.where(np.abs(obs) < np.finfo(np.float32).tiny, 0.0, obs).astype(np.float32)

    def env_action(self, network_action: np.ndarray, observation: np.ndarray) -> np.ndarray:
        """The env's normalised action for the network's output and the raw observation."""
        a = np.clip(np.asarray(network_action, dtype=np.float64), -1.0, 1.0)
        if self.action == "normalized":
            return a
        obs = np.asarray(observation, dtype=np.float64)
        if self.deadzone > 0.0:  # soft threshold: exactly 0 for |a| <= deadzone, full range kept
            a = np.sign(a) * np.maximum(np.abs(a) - self.deadzone, 0.0) / (1.0 - self.deadzone)
        u = self.action_scale * a
        if self.residual == "static_feedback":
            from platoon_gym.baselines.static_feedback import StaticFeedbackPolicy

            u = u + StaticFeedbackPolicy().command(obs, None)[0]
        return command_to_action(u, obs[..., U_MIN], obs[..., U_MAX])


class PolicyIOWrapper(gym.Wrapper):
    """Training-time form of :class:`PolicyIO`: the agent sees scaled
    observations and acts in the network's action space."""

    def __init__(self, env: gym.Env, io: PolicyIO) -> None:
        super().__init__(env)
        self.io = io
        self.observation_space, self.action_space = io.network_spaces(env.action_space.shape[0])
        self._raw: np.ndarray | None = None

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        self._raw = np.asarray(obs)
        return self.io.scale_observation(obs), info

    def step(self, action):
        if self._raw is None:
            raise RuntimeError("call reset() before step()")
        obs, reward, terminated, truncated, info = self.env.step(self.io.env_action(action, self._raw))
        self._raw = np.asarray(obs)
        return self.io.scale_observation(obs), reward, terminated, truncated, info
