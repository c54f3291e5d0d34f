"""Model predictive control of the followers from the observation alone
(docs/model.md section 8): at every control instant, solve the QP of
:mod:`platoon_gym.qp` over ``horizon`` periods from the measured state and the
predicted motion of the truck ahead, apply the first input, repeat.

From a follower's observation row: its gap d_i, speed V_i and acceleration a_i;
its standstill distance r_i = gap - spacing_error - h_i V_i; its lag, headway
and limits; and, for the truck ahead, the speed V_i + relative_speed and, by
V2V, its acceleration, latest command, lag and braking limit.

Layouts (:data:`platoon_gym.baselines.policy.LAYOUTS`):

* ``"centralised"``: the rows of one observation are the consecutive followers
  of one platoon (the env's ``control="all"``); one QP covers them all, each
  follower's predecessor being the previous follower's decision variables, and
  only the leader is predicted (from the first row).
* ``"local"``: one QP per row, with that row's predecessor predicted from the
  row itself, so the same controller runs in a platoon of any length (and as
  the ego follower's neighbours).

Predictions of the exogenous truck (the leader, or a local row's
predecessor), through its own lag tau_p with the exact step
(:func:`platoon_gym.dynamics.truck_discrete_matrices`), from its current
speed and acceleration, its input clipped at its braking limit u_min,p (its
driveline cannot brake harder):

* ``"hold"``: the input that drove it over the last period, held over the
  horizon. A follower's V2V command is that input (before saturation), but
  the leader's is its controller output u_1, which leaves out the disturbance
  w that drives its driveline too (f_1(u_1 + w), docs/model.md section 3):
  during a brake u_1 fights w and points the other way. So the input is
  estimated from the last two V2V accelerations through the lag,

      u_p = (a_p(t_k) - aa_p a_p(t_{k-1})) / au_p      (the step a' = aa a + au u)

  exact for an input held over the period (a follower's), the period's
  average for the leader's. The previous acceleration is the policy's state
  (one per row, NaN at an episode's start, when the V2V command stands in).
* ``"hold_command"``: the V2V command itself held (no state is used). For a
  follower predecessor this is "hold" without the saturation; behind the
  leader it predicts the end of every brake that w imposes, and on the
  hard_brake/ascending/tight case of the default suite it lets the centralised
  MPC's summed e^2 grow from 71 to 3054 m^2 (docs/model.md section 8).
* ``"worst_case"``: braking at u_min,p from now on: the emergency the
  followers must be able to survive, at the price of keeping more distance.

Cost: the env's reward terms with the env's weights (or ``reward_weights``),
the gap kept above ``margin`` by a soft constraint (:mod:`platoon_gym.qp`).
The QP is solved by OSQP (the ``mpc`` extra); P and A are factorised once per
distinct platoon and kept in a bounded LRU cache, each step updates only q, l,
u and warm-starts from the previous solution of the same platoon. The
solvers' warm starts change how fast, not what, it answers, up to the
solver's tolerance; the policy's state is only the predecessor's previous
acceleration ("hold").
"""

from __future__ import annotations

import numbers
from typing import Any, Mapping

import numpy as np

from platoon_gym.baselines.policy import BaselinePolicy
from platoon_gym.dynamics import truck_discrete_matrices
from platoon_gym.observation import (ACCELERATION, GAP, LAST_COMMAND, PREDECESSOR_ACCELERATION, PREDECESSOR_COMMAND,
                                     PREDECESSOR_TAU, PREDECESSOR_U_MIN, RELATIVE_SPEED, SPACING_ERROR, SPEED, TAU, U_MAX,
                                     U_MIN, H)  # fmt: skip
from platoon_gym.qp import (BLOCK, DEFAULT_SLACK_PENALTY, MPC_SETTINGS, U, LRUCache, QPSolver, StringQP, require_osqp,
                            weights_tuple)  # fmt: skip
from platoon_gym.rewards import resolve_reward_weights
from platoon_gym.schema import Bounds, check_number

#: How the exogenous truck is predicted (module docstring).
PREDICTIONS: tuple[str, ...] = ("hold", "hold_command", "worst_case")
#: Factorised solvers kept per policy: every distinct platoon (centralised) or follower (local)
#: seen recently.
DEFAULT_CACHE_SIZE = 64


#: the longest horizon [control periods]: the QP grows with horizon x followers, and one of 1000
#: periods (100 s at dt = 0.1, far beyond any braking manoeuvre) already takes seconds per step
HORIZON_MAX = 1000


def check_horizon(horizon: Any) -> int:
    """``horizon`` as an int in 1..HORIZON_MAX, else a ValueError naming it."""
    if (isinstance(horizon, bool) or not isinstance(horizon, numbers.Integral) or horizon < 1
            or horizon > HORIZON_MAX):
        raise ValueError(f"horizon must be an integer in 1..{HORIZON_MAX} (control periods), got {horizon!r}")
    return int(horizon)


def prediction_matrix(tau: float, dt: float, steps: int) -> np.ndarray:
    """M (2 steps, 3) with [Ds(0..T-1); V(1..T)] = M @ (V(0), a(0), u) for a truck of lag
    ``tau`` whose input u is held over ``steps`` periods: Ds(k) = s(k+1) - s(k) [m] and
    V(k) [m/s] from the exact step (the env's own)."""
    a_d, b_d = truck_discrete_matrices(np.float64(tau), dt)
    # three unit cases: V(0) = 1, a(0) = 1, u = 1 (position relative to the start, so s(0) = 0)
    x = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])  # rows (s, V, a); columns the cases
    u = np.array([0.0, 0.0, 1.0])
    out = np.empty((2 * steps, 3))
    for k in range(steps):
        following = a_d @ x + np.outer(b_d, u)
        out[k] = following[0] - x[0]
        out[steps + k] = following[1]
        x = following
    return out


class MpcPolicy(BaselinePolicy):
    """MPC of the followers (module docstring).

    ``dt`` [s]: the env's control period (the model's step). ``horizon``: periods
    predicted (int >= 1). ``prediction``: one of :data:`PREDICTIONS`. ``margin``
    [m]: the gap the soft constraint keeps (>= 0). ``reward_weights``: the cost's
    weights by reward term (defaults: the env's, platoon_gym.rewards; the
    collision weight is unused). ``slack_penalty``: (rho_1, rho_2) of the soft
    constraint. ``solver_settings``: OSQP settings over
    :data:`platoon_gym.qp.MPC_SETTINGS`. ``cache_size``: factorised solvers kept.
    State: each row's predecessor acceleration at the last call (module docstring).
    """

    name = "mpc"
    stateful = True

    def __init__(
        self,
        *,
        dt: float,
        layout: str = "centralised",
        horizon: int = 40,
        prediction: str = "hold",
        margin: float = 0.5,
        reward_weights: Mapping[str, float] | None = None,
        slack_penalty: tuple[float, float] = DEFAULT_SLACK_PENALTY,
        solver_settings: Mapping[str, Any] | None = None,
        cache_size: int = DEFAULT_CACHE_SIZE,
    ) -> None:
        super().__init__(layout=layout)
        self.dt = check_number("dt", dt, Bounds(0.0, np.inf, low_inclusive=False, high_inclusive=False), "s")
        self.horizon = check_horizon(horizon)
        if not isinstance(prediction, str) or prediction not in PREDICTIONS:
            raise ValueError(f"prediction must be one of {', '.join(map(repr, PREDICTIONS))}, got {prediction!r}")
        self.prediction = prediction
        self.margin = check_number("margin", margin, Bounds(0.0, 1e3), "m")
        self.weights = weights_tuple(resolve_reward_weights(reward_weights))
        penalty = tuple(slack_penalty) if isinstance(slack_penalty, (tuple, list)) else ()
        if len(penalty) != 2:
            raise ValueError(f"slack_penalty must be (rho_1, rho_2), two numbers > 0, got {slack_penalty!r}")
        self.slack_penalty = tuple(check_number(f"slack_penalty[{k}]", p, Bounds(0.0, 1e12, low_inclusive=False))
                                   for k, p in enumerate(penalty))  # fmt: skip
        if isinstance(cache_size, bool) or not isinstance(cache_size, numbers.Integral) or cache_size < 1:
            raise ValueError(f"cache_size must be an integer >= 1, got {cache_size!r}")
        self.settings = {**MPC_SETTINGS, **dict(solver_settings or {})}
        require_osqp()  # here, not at the first step: a missing solver is a set-up error
        self._solvers = LRUCache(int(cache_size))
        self._predictions = LRUCache(int(cache_size))
        #: solves whose OSQP status was not "solved" (their iterate is used, or the last command if not finite)
        self.unsolved = 0
        suffix = {"hold": "", "hold_command": "_hold_command", "worst_case": "_worst_case"}[prediction]
        self.name = "mpc" + ("_local" if self.layout == "local" else "") + suffix

    # --- the pieces ------------------------------------------------------------------------

    def _solver(self, rows: np.ndarray) -> QPSolver:
        """The factorised solver of the followers in ``rows`` (n, features), front to back."""
        key = tuple(tuple(rows[:, column].tolist()) for column in (TAU, H, U_MIN, U_MAX))

        def make() -> QPSolver:
            qp = StringQP(*key, dt=self.dt, steps=self.horizon, weights=self.weights, margin=self.margin,
                          slack_penalty=self.slack_penalty)  # fmt: skip
            return QPSolver(qp, self.settings)

        return self._solvers.get(key, make)

    def _truck_model(self, tau: float) -> tuple[np.ndarray, float, float]:
        """(prediction matrix, aa, au) of a truck ahead with lag ``tau`` (a' = aa a + au u)."""

        def make() -> tuple[np.ndarray, float, float]:
            a_d, b_d = truck_discrete_matrices(np.float64(tau), self.dt)
            return prediction_matrix(tau, self.dt, self.horizon), float(a_d[2, 2]), float(b_d[2])

        return self._predictions.get(tau, make)

    def held_input(self, row: np.ndarray, previous_acceleration: float) -> float:
        """The input [m/s^2] the prediction holds for the truck ahead of observation
        ``row``, given that truck's acceleration at the last call (NaN: none yet)."""
        u_min = float(row[PREDECESSOR_U_MIN])
        if self.prediction == "worst_case":
            return u_min
        held = float(row[PREDECESSOR_COMMAND])
        if self.prediction == "hold" and np.isfinite(previous_acceleration):
            _, aa, au = self._truck_model(float(row[PREDECESSOR_TAU]))
            held = (float(row[PREDECESSOR_ACCELERATION]) - aa * previous_acceleration) / au
        return max(held, u_min)

    def predicted_head(self, row: np.ndarray, previous_acceleration: float = np.nan) -> np.ndarray:
        """[Ds_head(0..T-1); V_head(1..T)] of the truck ahead of observation ``row``
        (module docstring, "Predictions")."""
        matrix = self._truck_model(float(row[PREDECESSOR_TAU]))[0]
        return matrix @ np.array([row[SPEED] + row[RELATIVE_SPEED], row[PREDECESSOR_ACCELERATION],
                                  self.held_input(row, previous_acceleration)])  # fmt: skip

    def first_inputs(self, rows: np.ndarray, previous_acceleration: float = np.nan) -> np.ndarray:
        """u(0) of the QP whose followers are ``rows`` (n, features), the first behind
        the head, whose acceleration at the last call was ``previous_acceleration``."""
        solver = self._solver(rows)
        v = rows[:, SPEED]
        r = rows[:, GAP] - rows[:, SPACING_ERROR] - rows[:, H] * v  # d - e = r + h V
        theta = np.concatenate([rows[:, GAP], v, rows[:, ACCELERATION], r,
                                self.predicted_head(rows[0], previous_acceleration)])  # fmt: skip
        solution = solver.solve(theta)
        if not solution.solved:
            self.unsolved += 1
        u = solution.z[U : U + solver.qp.n * BLOCK : BLOCK]  # blocks (k = 0, j): u_j(0)
        if not np.all(np.isfinite(u)):  # never raise mid-episode: hold the last command instead
            return rows[:, LAST_COMMAND].copy()
        return np.clip(u, rows[:, U_MIN], rows[:, U_MAX])  # within the box up to OSQP's tolerance

    # --- BaselinePolicy ----------------------------------------------------------------------

    def initial_state(self, observation: np.ndarray) -> np.ndarray:
        """NaN per row: no earlier V2V acceleration at an episode's start."""
        return np.full(np.shape(observation)[:-1], np.nan)

    def command(self, observation: np.ndarray, state: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        """u(0) of each platoon's QP (centralised) or of each row's (local); the next state
        is every row's predecessor acceleration now."""
        if state is None:
            state = self.initial_state(observation)
        n, features = observation.shape[-2], observation.shape[-1]
        rows = observation.reshape(-1, n, features)
        previous = np.broadcast_to(state, observation.shape[:-1]).reshape(-1, n)
        out = np.empty(rows.shape[:2])
        for b in range(rows.shape[0]):
            if self.layout == "centralised":  # one QP; only the leader (ahead of row 0) is predicted
                out[b] = self.first_inputs(rows[b], previous[b, 0])
                continue
            for j in range(n):
                out[b, j] = self.first_inputs(rows[b, j : j + 1], previous[b, j])[0]
        next_state = observation[..., PREDECESSOR_ACCELERATION].copy()
        return out.reshape(observation.shape[:-1]), next_state

    def _describe(self) -> str:
        return f"horizon={self.horizon}, prediction={self.prediction!r}, margin={self.margin:g}, dt={self.dt:g}"
