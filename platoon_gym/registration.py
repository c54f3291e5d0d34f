"""Every registered platoon id, in one place.

Episodes end by the env's own ``duration`` in seconds (see PlatoonEnv's
"Episode End"), so no id sets ``max_episode_steps``: a step count would change
the horizon whenever a user changes ``dt``.

No id adds Gymnasium's PassiveEnvChecker (``disable_env_checker=True``): it
marks its one reset check as done *before* the reset has returned, so a first
reset that raises (a bad ``options["scenario"]``, say) leaves it without the
data its first step check reads, and every later ``step`` fails with
"cannot unpack non-iterable NoneType" even after a good reset. The env itself
recovers from a failed reset (it refuses ``step`` until a reset succeeds). The
test suite runs the full ``gymnasium.utils.env_checker.check_env`` on every
id (tests/test_env.py), which covers what the passive checker would;
``gym.make(id, disable_env_checker=False)`` still adds it.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym

NAMESPACE = "PlatoonGym"
ENTRY_POINT = "platoon_gym.env:PlatoonEnv"
#: ``gym.make_vec(id, num_envs=N)`` builds the native batched env (platoon_gym.vector_env).
VECTOR_ENTRY_POINT = "platoon_gym.vector_env:PlatoonVectorEnv"

#: The thesis's homogeneous platoon exactly as published (docs/model.md section 6):
#: 4 trucks, tau = 1 s, h = 0.5 s, V0 = 20 m/s, w = -1 for 0 <= t < 2 s. Those
#: values are the defaults of platoon_gym.schema, so the id leaves them out and
#: ``randomize`` can draw any of them. The symmetric limit of 5 m/s^2 is never
#: reached in that run (peak |u| = 0.65).
THESIS: dict[str, Any] = dict(n_trucks=4, scenario="thesis")

#: A heterogeneous, saturated platoon with realistic truck values (docs/parameters.md):
#: tau drawn per truck in [0.4, 1.2] s (an assumption: no measured range was
#: found), random order, comfortable-acceleration limit +1.3 m/s^2 and service
#: braking -4 m/s^2 (SUMO truck defaults), L = 16.5 m, r = 2.5 m, h = 0.5 s
#: (Ploeg's CACC), 10 Hz control, and a 3 m/s^2 brake of 3 s that drives
#: sluggish trucks into their limits.
HETEROGENEOUS: dict[str, Any] = dict(
    n_trucks=4,
    randomize={"tau": (0.4, 1.2)},
    order="random",
    h=0.5,
    u_max=1.3,
    u_min=-4.0,
    scenario="brake",
    scenario_params={"depth": 3.0, "duration": 3.0, "start": 1.0},
)

ENV_IDS: dict[str, dict[str, Any]] = {
    f"{NAMESPACE}/Thesis-v1": THESIS,
    f"{NAMESPACE}/ThesisEgo-v1": {**THESIS, "control": "ego", "ego": "random", "follower_baseline": "cacc"},
    f"{NAMESPACE}/Heterogeneous-v1": HETEROGENEOUS,
    f"{NAMESPACE}/HeterogeneousEgo-v1": {**HETEROGENEOUS, "control": "ego", "ego": "random"},
}


def register_platoon_envs() -> None:
    """Register (idempotently) every id of :data:`ENV_IDS`."""
    for env_id, kwargs in ENV_IDS.items():
        if env_id in gym.registry:
            continue
        gym.register(id=env_id, entry_point=ENTRY_POINT, vector_entry_point=VECTOR_ENTRY_POINT, kwargs=kwargs,
                     max_episode_steps=None, disable_env_checker=True)  # fmt: skip
