"""The thesis's static feedback for heterogeneous followers (docs/model.md section 5, (24)):

    u_i = (tau_i/h_i) * ( a_{i-1} - a_i + (h_i/tau_i) a_i + k1 e_i + k2 (v_{i-1} - v_i - h_i a_i) )

with each follower's OWN observed tau_i and h_i. Unsaturated, it cancels the
driveline so that e_i'' + k2 e_i' + k1 e_i = 0 and a_i = a_{i-1}/(h_i s + 1)
whatever tau_i; its input u_i, though, amplifies the predecessor's when
tau_i^2 > tau_{i-1}^2 + h_i^2 (see :func:`baselines.design.static_input_amplifies`).
Stateless.

``margin`` M [m] (default 0) makes it track a gap M larger than the desired
r + h v, i.e. it uses e_i - M for e_i: a standing safety margin kept in
advance, which no reactive law can build once a brake has begun
(train/BEYOND_BASELINES.md's hand-made reference "static + 2 m margin").
A constant offset leaves the string gains unchanged.
"""

from __future__ import annotations

import numpy as np

from platoon_gym.baselines.design import (
    StaticGains,
    static_acceleration_string_gain,
    static_input_string_gain,
    static_is_stable,
)
from platoon_gym.baselines.policy import BaselinePolicy, string_gain_pairs
from platoon_gym.observation import ACCELERATION, PREDECESSOR_ACCELERATION, RELATIVE_SPEED, SPACING_ERROR, TAU, H


#: the largest standing margin [m]: beyond a kilometre the "gap" is no platoon, and the term e - M
#: would dwarf every other in the command
MARGIN_MAX = 1e3


class StaticFeedbackPolicy(BaselinePolicy):
    """Static feedback (24); default gains k1 = 1, k2 = 2 (error poles at -1).
    ``margin`` [m]: the extra gap it keeps (finite, >= 0; module docstring); its
    name says a non-zero one, e.g. "static_feedback+2m"."""

    name = "static_feedback"
    stateful = False

    def __init__(self, gains: StaticGains | None = None, *, margin: float = 0.0, layout: str = "centralised") -> None:
        super().__init__(layout=layout)  # it reads only its own row: both layouts are this controller
        gains = StaticGains(1.0, 2.0) if gains is None else StaticGains(*(float(g) for g in gains))
        if not all(np.isfinite(gains)):
            raise ValueError(f"gains must be finite, got {gains!r}")
        self.gains = gains
        if isinstance(margin, bool) or not isinstance(margin, (int, float, np.integer, np.floating)) or not (
            np.isfinite(margin) and 0.0 <= margin <= MARGIN_MAX
        ):
            raise ValueError(f"margin must be a number in [0, {MARGIN_MAX:g}] (the extra gap in m), got {margin!r}")
        self.margin = float(margin)
        if self.margin:
            self.name = f"static_feedback+{self.margin:g}m"

    def analytic_string_gain(
        self, omega: np.ndarray, tau: np.ndarray, h: np.ndarray
    ) -> dict[str, np.ndarray] | None:
        """The worst pair i >= 3 of |A_i/A_{i-1}| = 1/sqrt(1 + (omega h_i)^2) and of
        |U_i/U_{i-1}| = |(tau_i s + 1)/((tau_{i-1} s + 1)(h_i s + 1))|, s = j omega
        (:func:`baselines.design.static_acceleration_string_gain`,
        :func:`baselines.design.static_input_string_gain`): (24) cancels each
        follower's own driveline, so any tau and h hold. None for gains whose error
        loop is unstable, and for fewer than 3 trucks."""
        pairs = string_gain_pairs(tau, h)
        if not pairs or not static_is_stable(self.gains):
            return None
        return {"a": np.max([static_acceleration_string_gain(omega, h_i) for _, _, h_i in pairs], axis=0),
                "u": np.max([static_input_string_gain(omega, tau_i, tau_p, h_i) for tau_i, tau_p, h_i in pairs], axis=0)}

    def command(self, observation: np.ndarray, state: np.ndarray | None) -> tuple[np.ndarray, None]:
        """u_i of (24) for every follower; no state."""
        obs = observation
        tau, h, a = obs[..., TAU], obs[..., H], obs[..., ACCELERATION]
        k1, k2 = self.gains
        e_dot = obs[..., RELATIVE_SPEED] - h * a  # e_i' = v_{i-1} - v_i - h_i a_i
        e = obs[..., SPACING_ERROR] - self.margin  # the error from the gap it keeps
        inner = obs[..., PREDECESSOR_ACCELERATION] - a + (h / tau) * a + k1 * e + k2 * e_dot
        return (tau / h) * inner, None

    def _describe(self) -> str:
        return f"k1={self.gains.k1:g}, k2={self.gains.k2:g}" + (f", margin={self.margin:g}" if self.margin else "")
