"""Time per control step of the MPC baseline and wall time of the clairvoyant optimum.

    python -m benchmarks.mpc_bench            # 4 and 10 trucks, both layouts, the optimum
    python -m benchmarks.mpc_bench --episodes 1 --trucks 4

One control step is one ``policy.predict(obs, state)`` call on the observation of
one platoon (the env's step is not timed), over whole episodes of a saturating
brake (PlatoonGym/Heterogeneous-v1's platoon: tau drawn in [0.4, 1.2] s in random
order, limits +1.3/-4 m/s^2, a 3 m/s^2 brake of 3 s; 30 s at dt = 0.1 s), one
episode per seed, so the steps where the brake and the soft gap constraint make
OSQP iterate longer are in the sample. A policy is built per seed and its first
call, which sets up and factorises the solver, is reported apart from the rest
(the "setup" column); the median and the 90th percentile are over every other
step. The optimum row times :func:`platoon_gym.optimum.clairvoyant_optimum`
for one such episode: the leader's run, building and solving the QP, and the
replay through the env.

The case table (``--cases``; skip with ``--no-cases``) runs the report's cases
of the default suite (train/suites.py) through PlatoonEnv at dt = 0.1 s: for
each policy the RMS spacing error over the followers and the samples, the
peak |e|, whether the episode ended in a collision (then its steps are fewer
than 300), the sum of e^2 over steps and followers, and the episode cost
(:func:`platoon_gym.optimum.episode_cost`).
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import numpy as np

import platoon_gym  # noqa: F401  (registers the ids)
from platoon_gym.baselines import make_baseline
from platoon_gym.env import PlatoonEnv
from platoon_gym.optimum import clairvoyant_optimum, episode_cost
from platoon_gym.rollout import rollout
from platoon_gym.train.suites import Case, case_env_kwargs

ENV_ID = "PlatoonGym/Heterogeneous-v1"
#: the cases of the MPC's report: the quality target's case first
CASES = (Case("hard_brake", "ascending", "tight", 4, 1), Case("hard_brake", "random", "tight", 4, 0),
         Case("emergency_brake", "descending_even_h0.3", "weak_followers", 4, 0))
#: (label, make_baseline name, options) of the policies beside the optimum
POLICIES = (("static_feedback", "static_feedback", {}), ("cacc", "cacc", {}), ("mpc", "mpc", {}),
            ("mpc_local", "mpc", {"layout": "local"}), ("mpc_worst_case", "mpc", {"prediction": "worst_case"}),
            ("mpc_hold_command", "mpc", {"prediction": "hold_command"}))


def step_times(n_trucks: int, layout: str, seeds: range, horizon: int) -> tuple[list[float], list[float]]:
    """(seconds of each first call, seconds of every later call) over one episode per seed."""
    first, rest = [], []
    for seed in seeds:
        env = gym.make(ENV_ID, n_trucks=n_trucks)
        policy = make_baseline("mpc", dt=env.unwrapped.dt, layout=layout, horizon=horizon)
        obs, _ = env.reset(seed=seed)
        state, done, k = None, False, 0
        while not done:
            start = time.perf_counter()
            action, state = policy.predict(obs, state)
            (first if k == 0 else rest).append(time.perf_counter() - start)
            obs, _, terminated, truncated, _ = env.step(action)
            done, k = terminated or truncated, k + 1
    return first, rest


def case_table(dt: float = 0.1) -> None:
    print(f"\ncases of the default suite at dt = {dt} s through PlatoonEnv")
    print("| case | policy | steps | RMS e [m] | peak abs(e) [m] | collision | sum e^2 [m^2] | cost |")
    print("|---|---|---|---|---|---|---|---|")
    for case in CASES:
        env = PlatoonEnv(**case_env_kwargs(case, dt))
        runs = [(label, rollout(env, make_baseline(name, dt=dt, **options), seed=case.seed))
                for label, name, options in POLICIES]  # fmt: skip
        runs.append(("optimum", clairvoyant_optimum(env, seed=case.seed)))
        for label, traj in runs:
            e = traj.spacing_error[:, 1:]
            print(f"| {case.id} | {label} | {traj.n_steps} | {np.sqrt(np.mean(e**2)):.3f} | {np.abs(e).max():.2f} | "
                  f"{'yes' if bool(traj.terminated) else 'no'} | {np.sum(e[1:] ** 2):.1f} | {episode_cost(traj):.2f} |")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trucks", type=int, nargs="+", default=[4, 10])
    parser.add_argument("--episodes", type=int, default=3, help="episodes (seeds) per row")
    parser.add_argument("--horizon", type=int, default=40)
    parser.add_argument("--no-cases", action="store_true", help="skip the case table")
    args = parser.parse_args(argv)
    print(f"MPC, horizon {args.horizon}, {ENV_ID}, {args.episodes} episode(s) per row; ms per control step")
    print(f"{'trucks':>6} {'layout':>12} {'median':>8} {'p90':>8} {'max':>8} {'setup':>8}")
    for n in args.trucks:
        for layout in ("centralised", "local"):
            first, rest = step_times(n, layout, range(args.episodes), args.horizon)
            ms = 1e3 * np.asarray(rest)
            print(f"{n:>6} {layout:>12} {np.median(ms):8.3f} {np.percentile(ms, 90):8.3f} {ms.max():8.2f} "
                  f"{1e3 * np.median(first):8.2f}")
    print("\nclairvoyant optimum, one 30 s episode at dt = 0.1 s (300 steps); wall time in s")
    for n in args.trucks:
        env = gym.make(ENV_ID, n_trucks=n)
        start = time.perf_counter()
        traj = clairvoyant_optimum(env, seed=0)
        print(f"{n:>6} trucks {time.perf_counter() - start:8.2f} s  ({traj.n_steps} steps, "
              f"collision: {'yes' if bool(traj.terminated) else 'no'})")
    if not args.no_cases:
        case_table()


if __name__ == "__main__":
    main()
