"""The common interface of the analytic baselines: stable-baselines3's
``predict(observation, state, episode_start, deterministic)``, so a baseline and
a trained SB3 model are evaluated by the same code (e.g. SB3's
``evaluate_policy``).

A subclass computes the commanded acceleration u [m/s^2] of every controlled
follower from the observation (features of :mod:`platoon_gym.observation`, last
axis) and, for a dynamic controller, its state; :meth:`BaselinePolicy.predict`
maps u to the normalised action with :func:`platoon_gym.actions.command_to_action`
WITHOUT clipping: an action beyond [-1, 1] is a demand beyond the truck's limit,
which the env saturates (docs/model.md (27)-(28)).

Layouts (:data:`LAYOUTS`). ``"centralised"``: the rows of one observation are
consecutive followers of one platoon (the env's ``control="all"``), computed by
one controller, which may pass a follower's internal state on to the next row.
``"local"``: every row is computed alone from its own observation row, as a
follower with its own controller does (one ego follower, or the baseline
followers of the env's ego mode). A controller that reads only its own row is
the same controller in both layouts.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod

import numpy as np

from platoon_gym._jit import jit
from platoon_gym.actions import command_to_action
from platoon_gym.observation import (H, MESSAGE_AGE, N_FEATURES, PREDECESSOR_TAU, PREDECESSOR_U_MIN, TAU, U_MAX,
                                     U_MIN)

#: Where a baseline's controller runs: one controller for all rows, or one per row (module docstring).
LAYOUTS: tuple[str, ...] = ("centralised", "local")


def check_layout(layout: str) -> str:
    """``layout`` if it is one of :data:`LAYOUTS`, else ValueError naming the allowed values."""
    if not isinstance(layout, str) or layout not in LAYOUTS:
        raise ValueError(f"layout must be one of {', '.join(map(repr, LAYOUTS))}, got {layout!r}")
    return layout


class BaselinePolicy(ABC):
    """An analytic controller behind the SB3 ``predict`` interface.

    Shapes: observation ``(..., n_controlled, N_FEATURES)`` (any leading axes,
    typically none for a single env and ``(n_envs,)`` for a vector env);
    action and controller state ``observation.shape[:-1]``.
    Subclasses set :attr:`name` and :attr:`stateful`, implement :meth:`command`,
    pass ``layout`` on to this constructor, and may give :meth:`analytic_string_gain`.
    """

    #: Name of the controller in reports: its registry name (see :func:`baselines.make_baseline`).
    name: str = "baseline"
    #: True for a dynamic controller, whose state predict takes and returns.
    stateful: bool = False

    def __init__(self, *, layout: str = "centralised") -> None:
        #: one of :data:`LAYOUTS` (module docstring)
        self.layout = check_layout(layout)

    @abstractmethod
    def command(self, observation: np.ndarray, state: np.ndarray | None) -> tuple[np.ndarray, np.ndarray | None]:
        """Commanded acceleration u [m/s^2] (shape ``observation.shape[:-1]``) for a
        validated float64 observation, and the controller's next state (None if
        stateless). ``state`` is None for stateless controllers and an array of
        shape ``observation.shape[:-1]`` (already reset where episodes start) else."""

    def analytic_string_gain(
        self, omega: np.ndarray, tau: np.ndarray, h: np.ndarray
    ) -> dict[str, np.ndarray] | None:
        """The continuous-time string gains of this controller on a platoon with
        per-truck driveline constants ``tau`` [s] and headways ``h`` [s] (leader
        first), at the frequencies ``omega`` [rad/s]: the worst pair i >= 3
        (trucks numbered from 1, the leader) of |A_i/A_{i-1}| under "a" and of
        |U_i/U_{i-1}| under "u", each shaped like ``omega``. (Pair (1, 2) is left
        out: the leader's own speed loop shapes it, not this controller.)

        None when no closed form applies: this base class knows none (a learned
        policy has none either), and a subclass returns None where its formula
        does not hold (see each one)."""
        return None

    def initial_state(self, observation: np.ndarray) -> np.ndarray | None:
        """The state at the start of an episode: zeros for a dynamic controller, None else."""
        if not self.stateful:
            return None
        return np.zeros(np.shape(observation)[:-1], dtype=np.float64)

    def predict(
        self,
        observation: np.ndarray,
        state: np.ndarray | None = None,
        episode_start: np.ndarray | bool | None = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """Normalised action (float64, shape ``observation.shape[:-1]``, not clipped)
        and the next controller state (None for stateless controllers).

        ``state=None`` means the initial state. Where ``episode_start`` is True
        (a bool scalar, or one bool per leading batch index, e.g. ``(n_envs,)``),
        the state is reset to the initial state BEFORE the action is computed.
        ``deterministic`` is accepted for SB3 compatibility; baselines are deterministic.
        """
        obs = validate_observation(observation)
        current = self._current_state(obs, state, episode_start)
        u, next_state = self.command(obs, current)
        action = command_to_action(u, obs[..., U_MIN], obs[..., U_MAX])
        return np.asarray(action, dtype=np.float64), next_state

    def _current_state(
        self, obs: np.ndarray, state: np.ndarray | None, episode_start: np.ndarray | bool | None
    ) -> np.ndarray | None:
        reset = _reset_mask(obs, episode_start)
        if not self.stateful:
            return None
        initial = self.initial_state(obs)
        if state is None:
            return initial
        current = np.asarray(state, dtype=np.float64)  # np.where below makes a new array: the caller's is kept
        if current.shape != obs.shape[:-1]:
            raise ValueError(f"state must have shape observation.shape[:-1] = {obs.shape[:-1]}, got {current.shape}")
        if not np.all(np.isfinite(current)):
            raise ValueError("state must be finite")
        return np.where(reset, initial, current)

    def __repr__(self) -> str:
        described = self._describe()
        return f"{type(self).__name__}({described + ', ' if described else ''}layout={self.layout!r})"

    def _describe(self) -> str:
        return ""


def string_gain_pairs(tau: np.ndarray, h: np.ndarray) -> list[tuple[float, float, float]]:
    """(tau_i, tau_{i-1}, h_i) of every pair i >= 3 of the platoon with per-truck
    ``tau`` and ``h`` (leader first; trucks numbered from 1): empty for fewer than
    3 trucks. Raises ValueError naming ``tau`` or ``h`` unless both are 1-D,
    equally long, finite and > 0."""
    tau, h = platoon_arrays(tau, h)
    return [(float(tau[i]), float(tau[i - 1]), float(h[i])) for i in range(2, tau.size)]


def platoon_arrays(tau: np.ndarray, h: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``tau`` and ``h`` as float64 arrays after the checks of :func:`string_gain_pairs`."""
    arrays = []
    for label, values in (("tau", tau), ("h", h)):
        array = np.asarray(values, dtype=np.float64)
        if array.ndim != 1 or array.size == 0 or not np.all(np.isfinite(array)) or not np.all(array > 0.0):
            raise ValueError(f"{label} must be a non-empty 1-D array of finite values > 0 [s], one per truck "
                             f"(leader first), got {values!r}")
        arrays.append(array)
    if arrays[0].shape != arrays[1].shape:
        raise ValueError(f"tau and h must have one value per truck each, got {arrays[0].size} and {arrays[1].size}")
    return arrays[0], arrays[1]


#: The sign checks of :func:`validate_observation`: (column, name, allowed, kind); kind 0: > 0,
#: 1: < 0, 2: >= 0.
_SIGN_CHECKS = ((TAU, "tau", "> 0", 0), (H, "h", "> 0", 0), (U_MIN, "u_min", "< 0", 1), (U_MAX, "u_max", "> 0", 0),
                (PREDECESSOR_TAU, "predecessor_tau", "> 0", 0), (PREDECESSOR_U_MIN, "predecessor_u_min", "< 0", 1),
                (MESSAGE_AGE, "message_age", ">= 0", 2))
_CHECK_COLUMNS = np.array([c[0] for c in _SIGN_CHECKS], dtype=np.int64)
_CHECK_KINDS = np.array([c[3] for c in _SIGN_CHECKS], dtype=np.int64)


@jit
def _first_violation(obs, columns, kinds):
    """-1 if every entry of ``obs`` (rows, features) is finite and every sign check holds;
    len(columns) if an entry is not finite; else the index of the first check that fails.
    (One compiled pass: the numpy checks cost as much as a baseline's whole command.)"""
    bad_sign = columns.size + 1
    for r in range(obs.shape[0]):
        for c in range(obs.shape[1]):
            if not math.isfinite(obs[r, c]):
                return columns.size
        for k in range(columns.size):
            v, kind = obs[r, columns[k]], kinds[k]
            if not ((kind == 0 and v > 0.0) or (kind == 1 and v < 0.0) or (kind == 2 and v >= 0.0)):
                bad_sign = min(bad_sign, k)
    return -1 if bad_sign > columns.size else bad_sign


def validate_observation(observation: np.ndarray) -> np.ndarray:
    """The observation as float64, after checking its shape ``(..., N_FEATURES)``,
    that it is finite, that tau, h > 0 and that u_min < 0 < u_max."""
    obs = np.asarray(observation, dtype=np.float64)
    if obs.ndim < 1 or obs.shape[-1] != N_FEATURES:
        raise ValueError(
            f"observation must have shape (..., n_controlled, {N_FEATURES}) with the features of "
            f"platoon_gym.observation on the last axis, got shape {obs.shape}"
        )
    problem = _first_violation(np.ascontiguousarray(obs).reshape(-1, N_FEATURES), _CHECK_COLUMNS, _CHECK_KINDS)
    if problem == len(_SIGN_CHECKS):
        raise ValueError(f"observation must be finite, got {np.count_nonzero(~np.isfinite(obs))} NaN/inf entries")
    if problem >= 0:
        index, label, allowed, kind = _SIGN_CHECKS[problem]
        values = obs[..., index]
        ok = values > 0.0 if kind == 0 else (values < 0.0 if kind == 1 else values >= 0.0)
        raise ValueError(f"observation feature {label} must be {allowed}, got {values[~ok].ravel()[:3]}")
    return obs


def _reset_mask(obs: np.ndarray, episode_start: np.ndarray | bool | None) -> np.ndarray:
    """Boolean mask broadcastable to ``obs.shape[:-1]``: True where the state resets."""
    if episode_start is None:
        return np.zeros((), dtype=bool)
    start = np.asarray(episode_start)
    batch = obs.shape[:-2]
    if start.ndim == 0 or (start.size == 1 and len(batch) == 0):
        return start.reshape(()).astype(bool)
    if start.shape != batch:
        raise ValueError(
            f"episode_start must be a bool scalar or have shape observation.shape[:-2] = {batch} "
            f"(one flag per env), got shape {start.shape}"
        )
    return start.astype(bool)[..., np.newaxis]
