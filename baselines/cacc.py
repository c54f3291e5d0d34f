"""The thesis's dynamic CACC controller (docs/model.md section 4, (4)-(8)), sampled
at the env's control period.

Per follower i, with its OWN observed tau_i and h_i:

    e1 = e_i
    e2 = (V_{i-1} - V_i) - h_i a_i
    e3 = a_{i-1} - a_i + (h_i/tau_i) a_i - (h_i/tau_i) u_i
    q_i = kp e1 + kd e2 + kdd e3 + u_{i-1}         (u_{i-1} received by V2V)
    h_i u_i' + u_i = q_i

u_i is the controller state. At a control instant t_k the policy holds q_i
over the period and solves the first-order filter exactly (D = exp(-dt/h_i)):

    u_i(t_{k+1}) = D u_i(t_k) + (1 - D) q_i(t_k),

and commands the filter output's average over the period,

    u_cmd = q_i + (u_i(t_k) - q_i) (h_i/dt) (1 - D),

the zero-order-hold input closest to the continuous controller (commanding
u_i(t_k) instead lags it by half a period; at dt = 0.1 that doubles the
spacing errors of trucks 3-4).

Layout (:data:`baselines.policy.LAYOUTS`). ``layout="centralised"`` (default;
the thesis's ideal V2V) reads the rows of one observation as consecutive
followers of one platoon, as the env's ``control="all"`` gives them: the one
controller that runs them all hands follower i its predecessor's controller
state u_{i-1}(t_k); the first row uses the observed ``predecessor_command``
(the leader's u_1(t_k)). ``layout="local"`` (registry name ``cacc_v2v``)
computes every row alone and uses the observed ``predecessor_command``, i.e.
one control period of V2V latency: the only choice when the rows are not one
platoon's consecutive followers (a single ego follower, or the baseline
followers around an ego).

A sampled controller departs from the continuous-time results of docs/model.md
section 6 by O(dt): at dt = 0.01 the table holds to 1 %.

Degraded V2V (``fallback="acc"``). When a follower's message is older than
``max_message_age`` [s] (the observation's ``message_age``: lost messages, or
a delay beyond the threshold), its row switches to an ACC on its own sensors,
u_i = k1 (e_i - (h_fb - h_i) V_i) + k2 (V_{i-1} - V_i), i.e. the spacing error
of a longer headway h_fb (``fallback_headway``, default h_i): an ACC with a
delay D inside its own loop (sensing and actuation, at least half a period for
a sampled controller; not the V2V delay, which no longer enters) needs
h > 2 (D + tau) for string stability (Xiao, Darbha and Gao, 2008), and a longer
gap to stay safe. Its
filter state follows the ACC's command meanwhile, so when fresh messages
return the CACC resumes from the input the truck has, without a jump.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from platoon_gym.baselines.design import DEFAULT_ACC_GAINS, AccGains, CaccGains, cacc_is_stable, cacc_string_gain
from platoon_gym.leader import monic_polynomial_from_poles
from platoon_gym.baselines.policy import BaselinePolicy, platoon_arrays
from platoon_gym.observation import (
    ACCELERATION,
    MESSAGE_AGE,
    PREDECESSOR_ACCELERATION,
    PREDECESSOR_COMMAND,
    RELATIVE_SPEED,
    SPACING_ERROR,
    SPEED,
    TAU,
    H,
)

#: What a CACC may do when its predecessor's messages go stale.
FALLBACKS = (None, "acc")


class CaccPolicy(BaselinePolicy):
    """Dynamic CACC (6)-(8) for every controlled follower.

    ``gains``: fixed :class:`CaccGains` for all followers; if None, each
    follower's gains are placed from ``poles`` with its observed tau_i
    (kp = tau_i c0, kd = tau_i c1, kdd = tau_i c2 - 1; the default poles at -1
    give the thesis's (20): kp = tau_i, kd = 3 tau_i, kdd = 3 tau_i - 1).
    ``dt`` [s]: the env's control period (> 0), over which the state advances.
    ``layout``: "centralised" or "local" (module docstring); the name is the
    registry name of the layout, "cacc" or "cacc_v2v".
    ``fallback``: None (always the CACC) or "acc": rows whose message is older
    than ``max_message_age`` [s] run an ACC with ``fallback_gains`` and
    ``fallback_headway`` [s] (None: the truck's own h) (module docstring).
    """

    name = "cacc"
    stateful = True

    def __init__(
        self,
        gains: CaccGains | None = None,
        poles: Sequence[complex] = (-1.0, -1.0, -1.0),
        *,
        dt: float,
        layout: str = "centralised",
        fallback: str | None = None,
        max_message_age: float = 0.5,
        fallback_gains: AccGains | None = None,
        fallback_headway: float | None = None,
    ) -> None:
        super().__init__(layout=layout)
        self.name = "cacc" if self.layout == "centralised" else "cacc_v2v"
        if fallback not in FALLBACKS:
            raise ValueError(f"fallback must be one of {FALLBACKS}, got {fallback!r}")
        for label, value in (("max_message_age", max_message_age), ("fallback_headway", fallback_headway)):
            if value is not None and (isinstance(value, bool) or not isinstance(value, (int, float, np.number))
                                      or not (np.isfinite(value) and value >= 0.0)):
                raise ValueError(f"{label} must be a finite number >= 0 [s], got {value!r}")
        self.fallback, self.max_message_age = fallback, float(max_message_age)
        self.fallback_gains = DEFAULT_ACC_GAINS if fallback_gains is None else AccGains(*(float(g) for g in fallback_gains))
        self.fallback_headway = None if fallback_headway is None else float(fallback_headway)
        if fallback is not None:
            self.name = "cacc_fallback" if self.layout == "local" else "cacc+fallback"
        if isinstance(dt, bool) or not isinstance(dt, (int, float, np.integer, np.floating)) or not (
            np.isfinite(dt) and dt > 0.0
        ):
            raise ValueError(f"dt must be a finite number > 0 (the env's control period in s), got {dt!r}")
        self.dt = float(dt)
        if gains is not None:
            gains = CaccGains(*(float(g) for g in gains))
            if not all(np.isfinite(gains)):
                raise ValueError(f"gains must be finite, got {gains!r}")
        self.gains = gains
        self.poles = tuple(complex(p) if complex(p).imag else float(complex(p).real) for p in np.ravel(poles))
        self._coefficients = monic_polynomial_from_poles(self.poles, 3)  # validates the poles even when gains are given

    def gains_for(self, tau: np.ndarray) -> CaccGains:
        """Gains used for followers with driveline constants ``tau`` (arrays broadcast like tau)."""
        tau = np.asarray(tau, dtype=np.float64)
        if self.gains is not None:
            return CaccGains(*(np.broadcast_to(g, tau.shape) for g in self.gains))
        _, c2, c1, c0 = self._coefficients
        return CaccGains(kp=tau * c0, kd=tau * c1, kdd=tau * c2 - 1.0)

    def analytic_string_gain(
        self, omega: np.ndarray, tau: np.ndarray, h: np.ndarray
    ) -> dict[str, np.ndarray] | None:
        """|A_i/A_{i-1}| = |U_i/U_{i-1}| = 1/sqrt(1 + (omega h)^2) for every pair i >= 3
        (:func:`baselines.design.cacc_string_gain`, docs/model.md section 4), the same
        curve under "a" and "u".

        It holds for the centralised layout only (the local one adds a period of
        V2V latency to u_{i-1}), for followers of equal tau and h (the closed form
        is derived for a homogeneous string) and for gains that stabilise the
        follower loop; None otherwise, and for fewer than 3 trucks."""
        tau, h = platoon_arrays(tau, h)
        followers_equal = bool(np.allclose(tau[1:], tau[1:2]) and np.allclose(h[1:], h[1:2]))
        if tau.size < 3 or self.layout != "centralised" or not followers_equal:
            return None
        follower_tau = float(tau[1])
        if not cacc_is_stable(CaccGains(*(float(g) for g in self.gains_for(follower_tau))), follower_tau):
            return None
        gain = cacc_string_gain(omega, float(h[1]))
        return {"a": gain, "u": gain.copy()}

    def filter_input(self, observation: np.ndarray, state: np.ndarray) -> np.ndarray:
        """q_i = kp e1 + kd e2 + kdd e3 + u_{i-1} for controller states ``state`` = u_i."""
        obs = observation
        tau, h, a = obs[..., TAU], obs[..., H], obs[..., ACCELERATION]
        kp, kd, kdd = self.gains_for(tau)
        e1 = obs[..., SPACING_ERROR]
        e2 = obs[..., RELATIVE_SPEED] - h * a
        e3 = obs[..., PREDECESSOR_ACCELERATION] - a + (h / tau) * a - (h / tau) * state
        return kp * e1 + kd * e2 + kdd * e3 + obs[..., PREDECESSOR_COMMAND]

    def command(self, observation: np.ndarray, state: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        """Command the period-average filter output; next state by the exact filter step."""
        if state is None:
            state = self.initial_state(observation)
        if self.layout == "centralised" and observation.shape[-2] > 1:
            observation = observation.copy()
            observation[..., 1:, PREDECESSOR_COMMAND] = state[..., :-1]
        q = self.filter_input(observation, state)
        h = observation[..., H]
        one_minus_decay = -np.expm1(-self.dt / h)
        next_state = state + one_minus_decay * (q - state)
        command = q + (state - q) * (h / self.dt) * one_minus_decay
        if self.fallback is not None:
            stale = observation[..., MESSAGE_AGE] > self.max_message_age
            if np.any(stale):
                acc = self.fallback_command(observation)
                command = np.where(stale, acc, command)
                next_state = np.where(stale, acc, next_state)  # the CACC resumes from the truck's input
        return command, next_state

    def fallback_command(self, observation: np.ndarray) -> np.ndarray:
        """The ACC of the module docstring: k1 (e - (h_fb - h) V) + k2 (V_{i-1} - V_i)."""
        k1, k2 = self.fallback_gains
        extra = 0.0 if self.fallback_headway is None else self.fallback_headway - observation[..., H]
        return k1 * (observation[..., SPACING_ERROR] - extra * observation[..., SPEED]) + k2 * observation[..., RELATIVE_SPEED]

    def _describe(self) -> str:
        if self.gains is not None:
            kp, kd, kdd = self.gains
            gains = f"kp={kp:g}, kd={kd:g}, kdd={kdd:g}"
        else:
            _, c2, c1, c0 = self._coefficients
            gains = f"per truck from poles {self.poles}: kp={c0:g}*tau, kd={c1:g}*tau, kdd={c2:g}*tau-1"
        fallback = "" if self.fallback is None else (
            f", fallback={self.fallback!r} after {self.max_message_age:g} s (k1={self.fallback_gains.k1:g}, "
            f"k2={self.fallback_gains.k2:g}, h={'own' if self.fallback_headway is None else self.fallback_headway})")
        return f"{gains}, dt={self.dt:g}{fallback}"
