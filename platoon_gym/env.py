"""The Gymnasium environment: one heterogeneous truck platoon."""

from __future__ import annotations

from typing import Any, Mapping, Sequence

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from platoon_gym import observation as obs_layout
from platoon_gym.config import TASK_DEFAULTS, TaskConfig, make_task_config
from platoon_gym.params import PerTruck, PlatoonConfig
from platoon_gym.task import PlatoonTask


class PlatoonEnv(gym.Env):
    """
    ## Description

    A platoon of ``n_trucks`` trucks on a straight road. Truck 1, the leader,
    holds a reference speed V0 with its own pole-placement controller while the
    traffic in front disturbs it (the scenario's w(t)). The agent commands the
    followers' accelerations so that each keeps a constant time headway to its
    predecessor: desired gap d_r,i = r_i + h_i V_i. Every truck has its own
    driveline lag tau_i (a' = (-a + f_i(u))/tau_i), time headway h_i and input
    limits [u_min_i, u_max_i]; commands beyond the limits saturate. The
    physics and the analytic controllers this env is measured against are in
    docs/model.md (the thesis "Truck platooning for a convoy of heterogeneous
    trucks", Huijzer, 2017). Integration is exact over each control period
    (zero-order hold on the followers' commands; the leader's loop is solved in
    closed form).

    ## Action Space

    ``Box(-1, 1, (n_controlled,), float32)``: one normalised commanded
    acceleration per controlled follower, front to back. +1 is u_max_i, -1 is
    u_min_i, 0 is 0 m/s^2 (piecewise linear, so asymmetric limits keep 0 at
    0). Finite values beyond [-1, 1] are accepted as demands beyond the limit
    and saturate (a demand is recorded up to 1e6 times the limit). ``control="all"``: every follower (n_controlled = n_trucks -
    1); ``control="ego"``: one ego follower (n_controlled = 1), the others
    driven by ``follower_baseline``.

    ## Observation Space

    ``Box(-inf, inf, (n_controlled, n_columns), float32)``, one row per
    controlled follower i, what it measures plus what its predecessor sends by
    V2V (``platoon_gym.schema.OBSERVATION_COLUMNS`` declares the columns):

{observation_table}

    This is enough for the CACC, static-feedback and ACC baselines to run from
    the observation alone (``platoon_gym.observation`` names the columns).

    ## Rewards

    reward = sum_k reward_weights[k] * info["rewards"][k], with the unweighted
    non-positive terms averaged over the controlled followers:
    ``spacing_error`` -e_i^2, ``relative_speed`` -(V_{i-1} - V_i)^2,
    ``control_effort`` -u_applied,i^2, ``jerk`` -((a_i(t+dt) - a_i(t))/dt)^2,
    and ``collision`` -1 on the step a gap closes. Defaults in
    ``platoon_gym.rewards.DEFAULT_REWARD_WEIGHTS``.

    ## Starting State

    All trucks at V0 = ``v_ref`` with zero acceleration and controller state,
    at the desired gap (zero spacing error) unless
    ``initial_spacing_error_std`` > 0 draws Gaussian spacing errors. Per-truck
    parameters in ``randomize`` are drawn uniformly, then the trucks are put in
    ``order``; all from the env's seeded generator.

    ## Episode End

    Terminated when any gap d_i <= 0 (collision), or when the leader's own
    controller has wound up (|u_1| > 1e4 m/s^2, ``info["leader_diverged"]``:
    the default gains with tau_1 < 1/3 s under tight limits, docs/model.md
    section 3). Truncated when the simulated
    time reaches ``duration`` seconds (whatever dt is, so changing dt does not
    change the horizon; ``gym.make(..., max_episode_steps=N)`` still adds a
    TimeLimit if you want one).

    ## Arguments

    Platoon (per-truck values: a scalar for all or a list of ``n_trucks``,
    leader first; None takes the default): ``n_trucks`` (2..1000), ``tau``
    [s] (0.05..100, default 1), ``h`` [s] (0.05..10, default 0.5), ``r`` [m]
    (0..100, default 2.5), ``L`` [m] (0..50, default 16.5), ``u_max``
    [m/s^2] (0.001..1000, default 5), ``u_min`` [m/s^2] (-1000..-0.001, default -u_max)
    (``platoon_gym.schema.TRUCK_PARAMETERS`` gives each range and its
    reason), ``randomize`` ({name: (low, high)}, drawn per truck at every
    reset; a parameter both given and randomised is an error),
    ``order`` ("as_given", "ascending", "descending", "random"),
    ``order_scope`` ("platoon", or "followers" to keep the leader first),
    ``v_ref`` [m/s] (0..70), ``leader_poles`` (3 poles, Re p <= -0.001, |p| <= 50),
    ``leader_saturation`` ("total", "controller", "none"). Task: ``dt`` [s]
    control period (0.001..2), ``duration`` [s], ``scenario`` (a name in
    ``platoon_gym.scenarios.SCENARIOS``) with ``scenario_params``,
    ``control`` ("all" or "ego"), ``ego`` (truck number 2..n_trucks or
    "random"), ``follower_baseline`` (a name in
    ``platoon_gym.baselines.BASELINE_NAMES``; each such follower runs its
    controller on its own observation row), ``reward_weights`` (0..1e6 each),
    ``initial_spacing_error_std`` [m] (0..10), ``render_mode``. Unknown
    arguments raise TypeError; bad values raise ValueError naming the
    argument and its range.

    Communication and sensing (off by default: the thesis's ideal V2V and
    exact sensors; ``platoon_gym.comm`` states the model). Per receiving truck
    (the link from truck i - 1 to truck i is truck i's; the leader's value is
    unused; each can be randomised): ``v2v_delay`` [s] (0..10; a message sent
    at t_k is used from the first control instant at or after t_k + D, so
    its age is ceil(D/dt) dt), ``v2v_loss`` (the long-run fraction of lost
    messages, 0..1; a follower keeps the last message it received),
    ``v2v_burst_length`` [messages] (1..1e6, the mean run of lost messages for
    ``v2v_loss_model="gilbert_elliott"``; "bernoulli", the default, loses
    each message independently). ``sensor_noise`` ({quantity: std}: ``gap``
    [m], ``relative_speed`` [m/s], ``speed`` [m/s], ``acceleration``
    [m/s^2], each >= 0): zero-mean Gaussian errors on what the followers
    measure, drawn every control instant (the observed spacing error follows
    from the noisy gap and speed; rewards use the true values). Lost messages
    and noise are drawn from a stream seeded by the env's generator at reset.

    ``reset(options={"scenario": name, "scenario_params": {...}})`` runs one
    episode with another scenario.

    ## Info

    Per-truck arrays, leader first: ``position``, ``gap`` (leader: +inf),
    ``spacing_error``, ``speed``, ``acceleration``, ``u_commanded`` and
    ``u_applied`` (over the last step; the leader's command is its controller
    output u_1, its applied input f_1(u_1 + w)); the realised ``tau``, ``h``,
    ``r``, ``L``, ``u_min``, ``u_max``, ``v2v_delay``, ``v2v_loss``,
    ``v2v_burst_length``; ``v2v_delivered`` (whether this instant's message
    from the truck ahead arrived; the leader's: True) and ``v2v_message_age``
    [s] (of the message each truck holds); scalars ``time`` [s],
    ``disturbance`` [m/s^2], ``collision``, ``leader_diverged``; ``rewards``
    (unweighted terms); ``ego`` (truck number) in ego mode. Every array is new
    on every call.

    ## Example

    >>> import gymnasium as gym
    >>> import platoon_gym
    >>> env = gym.make("PlatoonGym/Thesis-v1")
    >>> obs, info = env.reset(seed=0)
    >>> obs.shape
    (3, 15)
    >>> obs, reward, terminated, truncated, info = env.step(env.action_space.sample() * 0)
    >>> [round(float(x), 3) for x in info["speed"]]
    [19.995, 20.0, 20.0, 20.0]

    ## Version History

    * v1: the observation gains the predecessor's tau and u_min and the age of its last V2V
      message (15 columns, 12 in v0); V2V delay, packet loss (Bernoulli, Gilbert-Elliott) and sensor
      noise (off by default: the ideal V2V of v0); an optional ``energy`` reward term;
      tighter validation (tau, poles, input limits, huge or non-real values). Later within v1, sensor
      noise is drawn by a ziggurat instead of Box-Muller: a seed's noise differs from before, every
      trajectory without noise is unchanged.
    * v0: initial release.
    """

    metadata = {"render_modes": ["rgb_array", "human"], "render_fps": 10}

    def __init__(
        self,
        n_trucks: int = PlatoonConfig.n_trucks,
        tau: PerTruck | None = None,
        h: PerTruck | None = None,
        r: PerTruck | None = None,
        L: PerTruck | None = None,
        u_max: PerTruck | None = None,
        u_min: PerTruck | None = None,
        v2v_delay: PerTruck | None = None,
        v2v_loss: PerTruck | None = None,
        v2v_burst_length: PerTruck | None = None,
        randomize: Mapping[str, Sequence[float]] | None = None,
        order: str = PlatoonConfig.order,
        order_scope: str = PlatoonConfig.order_scope,
        v_ref: float = PlatoonConfig.v_ref,
        leader_poles: Sequence[complex] = PlatoonConfig.leader_poles,
        leader_saturation: str = PlatoonConfig.leader_saturation,
        dt: float = TASK_DEFAULTS["dt"],
        duration: float = TASK_DEFAULTS["duration"],
        scenario: str = TASK_DEFAULTS["scenario"],
        scenario_params: Mapping[str, Any] | None = TASK_DEFAULTS["scenario_params"],
        control: str = TASK_DEFAULTS["control"],
        ego: int | str = TASK_DEFAULTS["ego"],
        follower_baseline: str = TASK_DEFAULTS["follower_baseline"],
        reward_weights: Mapping[str, float] | None = TASK_DEFAULTS["reward_weights"],
        initial_spacing_error_std: float = TASK_DEFAULTS["initial_spacing_error_std"],
        v2v_loss_model: str = TASK_DEFAULTS["v2v_loss_model"],
        sensor_noise: Mapping[str, float] | None = TASK_DEFAULTS["sensor_noise"],
        render_mode: str | None = None,
    ) -> None:
        self.config: TaskConfig = make_task_config(
            n_trucks=n_trucks, tau=tau, h=h, r=r, L=L, u_max=u_max, u_min=u_min, v2v_delay=v2v_delay,
            v2v_loss=v2v_loss, v2v_burst_length=v2v_burst_length, v2v_loss_model=v2v_loss_model,
            sensor_noise=sensor_noise, randomize=randomize,
            order=order, order_scope=order_scope, v_ref=v_ref, leader_poles=leader_poles,
            leader_saturation=leader_saturation, dt=dt, duration=duration, scenario=scenario,
            scenario_params=scenario_params, control=control, ego=ego, follower_baseline=follower_baseline,
            reward_weights=reward_weights, initial_spacing_error_std=initial_spacing_error_std,
        )  # fmt: skip
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or one of {self.metadata['render_modes']}, got {render_mode!r}")
        self.render_mode = render_mode
        self.task = PlatoonTask(self.config, n_platoons=1)
        n = self.task.n_controlled
        self.action_space = spaces.Box(-1.0, 1.0, shape=(n,), dtype=np.float32)
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(n, obs_layout.N_FEATURES), dtype=np.float32)
        self._needs_reset = True
        self._renderer = None

    @property
    def dt(self) -> float:
        return self.config.dt

    @property
    def params(self):
        """The realised :class:`~platoon_gym.params.PlatoonParams` of the current episode."""
        return self.task.batch.params[0]

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        self._needs_reset = True  # until this reset has succeeded
        self.task.reset_rows(_ONE_ROW, [self.np_random], None if options is None else [options])
        self._needs_reset = False
        return self.task.last_obs[0], self.task.info(0)

    def step(self, action):
        if self._needs_reset:
            raise RuntimeError("call reset() before step(), and again after an episode has ended")
        task = self.task
        task.advance(self._check_action(action)[None])  # raises if not finite
        reward, terminated, truncated, info = task.outcome(0)
        self._needs_reset = terminated or truncated
        if self.render_mode == "human":
            self.render()
        return task.last_obs[0], reward, terminated, truncated, info  # last_obs is new every step

    def _check_action(self, action) -> np.ndarray:
        shape = self.action_space.shape
        if type(action) is np.ndarray and action.shape == shape and action.dtype == np.float64:
            return action
        try:
            if np.iscomplexobj(action):  # the cast would drop the imaginary part with only a warning
                raise TypeError
            array = np.asarray(action, dtype=np.float64)
        except (TypeError, ValueError, OverflowError):
            raise ValueError(f"action must be real numbers with shape {shape}, got {action!r}") from None
        if array.shape != shape:
            if array.size == shape[0] and array.ndim <= 1:
                array = array.reshape(shape)
            else:
                raise ValueError(f"action must have shape {shape} (one per controlled follower), got shape {array.shape}")
        return array

    def render(self):
        if self.render_mode is None:
            gym.logger.warn("render() called without render_mode; pass render_mode='rgb_array' to gym.make")
            return None
        from platoon_gym.rendering import PlatoonRenderer

        if self._renderer is None:
            self._renderer = PlatoonRenderer(self.render_mode, self.metadata["render_fps"])
        return self._renderer.render(self.task, 0)

    def close(self):
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


#: the rows a single env resets: its task's one platoon (an array: reset_rows takes one as it is)
_ONE_ROW = np.zeros(1, dtype=np.intp)

PlatoonEnv.__doc__ = (PlatoonEnv.__doc__ or "").replace(
    "{observation_table}", "\n".join("    " + line for line in obs_layout.markdown_table().splitlines())
)
