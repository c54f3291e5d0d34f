"""Throughput of platoon_gym against Gymnasium's CartPole-v1, measured in one run.

    python -m benchmarks.bench            # the full table (several minutes, the report included)
    python -m benchmarks.bench --quick    # fewer repeats and shorter runs
    python -m benchmarks.bench --skip-ppo --skip-report

The headline rows are the workloads users run: random actions (amplitude 0.3)
or the static feedback's actions, with every episode ending where it ends
(collision or duration) and the vector env resetting it (NEXT_STEP autoreset).
Rows that time steps alone, with no episode ending inside the window, say so.
Every figure is the median of ``--repeats`` runs; a ratio compares with
CartPole measured in the same run, so a loaded machine moves both.
benchmarks/README.md says what each row measures; benchmarks/RESULTS.md holds
recorded runs.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from typing import Any, Callable

import gymnasium as gym
import numpy as np

import platoon_gym  # noqa: F401  (registers the ids)
from platoon_gym.baselines import make_baseline

ENV_ID = "PlatoonGym/Heterogeneous-v1"  # tau drawn per truck at every reset, random order, saturating brake
EGO_ID = "PlatoonGym/HeterogeneousEgo-v1"
PPO_SETTINGS = dict(n_steps=128, batch_size=256, n_epochs=4, seed=0, device="cpu", policy_kwargs=dict(net_arch=[64, 64]))
AMPLITUDE = 0.3  # random actions: 30 % of each truck's limit


#: the degraded links of the communication row: docs/communication.md's default-suite setting, plus noise
DEGRADED_V2V = dict(v2v_delay=0.2, v2v_loss=0.3, v2v_loss_model="gilbert_elliott", v2v_burst_length=5.0,
                    sensor_noise={"gap": 0.05, "relative_speed": 0.05, "speed": 0.05, "acceleration": 0.05})


#: Steps run before a rate is timed: enough for an episode to end and reset, so that a first run
#: with a cold kernel cache does not time the compilation of the reset path (a vector env's
#: warm-up stops at its first autoreset, after at least 3 steps)
WARM_UP_STEPS = 300


def median(fn: Callable[[], float], repeats: int) -> float:
    return statistics.median(fn() for _ in range(repeats))


def random_actions(space: gym.Space, rng: np.random.Generator, k: int = 64) -> list[Any]:
    if isinstance(space, gym.spaces.Box):
        return [AMPLITUDE * rng.uniform(-1, 1, space.shape) for _ in range(k)]
    return [space.sample() for _ in range(k)]


def single_env_rate(make: Callable[[], gym.Env], steps: int, policy: Any = None) -> tuple[float, float]:
    """(env.step calls per second through gym.make's wrappers, resets included; resets per
    1000 steps), under random actions or ``policy``'s."""
    env = make()
    obs, _ = env.reset(seed=0)
    env.action_space.seed(0)
    actions = random_actions(env.action_space, np.random.default_rng(0))
    for k in range(WARM_UP_STEPS):  # out of the timing: the first step and reset compile (with a cold cache)
        obs, _, terminated, truncated, _ = env.step(actions[k % 64] if policy is None else policy.predict(obs)[0])
        if terminated or truncated:
            obs, _ = env.reset()
    resets = 0
    start = time.perf_counter()
    for k in range(steps):
        action = actions[k % 64] if policy is None else policy.predict(obs)[0]
        obs, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            obs, _ = env.reset()
            resets += 1
    return steps / (time.perf_counter() - start), 1000 * resets / steps


def vector_rate(make: Callable[[], Any], steps: int, per_step: int, policy: Any = None) -> tuple[float, float]:
    """(``per_step`` (envs or trucks) x steps per second of a Gymnasium vector env, its own
    autoresets included; episode ends per step), under random actions or ``policy``'s."""
    envs = make()
    obs, _ = envs.reset(seed=0)
    actions = random_actions(envs.action_space, np.random.default_rng(0), 8)
    ended = False
    for k in range(WARM_UP_STEPS):  # warm up until an autoreset has run, whose code compiles on first use
        obs, _, terminated, truncated, _ = envs.step(actions[k % 8] if policy is None else policy.predict(obs)[0])
        if k >= 2 and ended:
            break
        ended = ended or bool(np.any(terminated | truncated))
    ends = 0
    start = time.perf_counter()
    for k in range(steps):
        action = actions[k % 8] if policy is None else policy.predict(obs)[0]
        obs, _, terminated, truncated, _ = envs.step(action)
        ends += int(np.count_nonzero(terminated | truncated))
    return per_step * steps / (time.perf_counter() - start), ends / steps


def reset_cost_us(make: Callable[[], gym.Env], n: int) -> float:
    """Microseconds per ``reset()`` of a single env."""
    env = make()
    env.reset(seed=0)
    start = time.perf_counter()
    for _ in range(n):
        env.reset()
    return 1e6 * (time.perf_counter() - start) / n


def batched_reset_cost_us(rows: int, n: int) -> float:
    """Microseconds per sub-env of resetting ``rows`` sub-envs of a 4096 x 10 vector env at once."""
    envs = gym.make_vec(ENV_ID, num_envs=4096, n_trucks=10)
    envs.reset(seed=0)
    mask = np.zeros(4096, dtype=bool)
    mask[:: 4096 // rows] = True
    envs.reset(options={"reset_mask": mask})
    start = time.perf_counter()
    for _ in range(n):
        envs.reset(options={"reset_mask": mask})
    return 1e6 * (time.perf_counter() - start) / (n * int(mask.sum()))


def ppo_fps(make_venv: Callable[[], Any], timesteps: int) -> float:
    from stable_baselines3 import PPO

    model = PPO("MlpPolicy", make_venv(), **PPO_SETTINGS)
    start = time.perf_counter()
    model.learn(timesteps)
    return model.num_timesteps / (time.perf_counter() - start)


_MEMORY_SCRIPT = """
import gc, sys, numpy as np, platoon_gym
from platoon_gym.vector_env import PlatoonVectorEnv
n, steps = int(sys.argv[1]), int(sys.argv[2])
small = PlatoonVectorEnv(2, **{**platoon_gym.ENV_IDS[sys.argv[3]], "n_trucks": 10})
small.reset(seed=0)
small.step(np.zeros(small.action_space.shape))
del small; gc.collect()
def status(key):
    return next(int(line.split()[1]) for line in open("/proc/self/status") if line.startswith(key)) / 1024
base = status("VmRSS:")
try:
    open("/proc/self/clear_refs", "w").write("5")  # reset the peak (VmHWM)
except OSError:
    pass
envs = PlatoonVectorEnv(n, **{**platoon_gym.ENV_IDS[sys.argv[3]], "n_trucks": 10})
envs.reset(seed=0)
rng = np.random.default_rng(0)
for _ in range(steps):
    out = envs.step(0.3 * rng.uniform(-1, 1, envs.action_space.shape))
print(base, status("VmHWM:") - base)
"""


def peak_memory_mb(n: int, steps: int) -> tuple[float, float]:
    """(interpreter baseline RSS, peak RSS above it) [MB] of a fresh process that builds the
    vector env of n x 10 trucks and steps it with random actions through its autoresets."""
    done = subprocess.run([sys.executable, "-c", _MEMORY_SCRIPT, str(n), str(steps), ENV_ID],
                          capture_output=True, text=True, check=True)  # fmt: skip
    base, peak = (float(x) for x in done.stdout.split())
    return base, peak


def report_seconds(quick: bool) -> float | str:
    """Wall time of the main job, ``python -m platoon_gym.train.evaluate`` (default suite,
    figures and GIFs) in a fresh process; or why it failed."""
    args = [sys.executable, "-m", "platoon_gym.train.evaluate", "--no-progress"] + (["--suite", "quick"] if quick else [])
    with tempfile.TemporaryDirectory() as out:
        start = time.perf_counter()
        done = subprocess.run(args + ["-o", out], capture_output=True, text=True)
        elapsed = time.perf_counter() - start
    if done.returncode != 0:
        return f"failed (exit {done.returncode}: {done.stderr.strip().splitlines()[-1:]})"
    return elapsed


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="fewer repeats and shorter runs")
    parser.add_argument("--repeats", type=int, default=None, help="runs per figure (default 5, quick 3)")
    parser.add_argument("--torch-threads", type=int, default=1,
                        help="torch threads for the PPO rows (default 1: on a small shared machine two threads "
                             "made optimiser steps many times slower)")  # fmt: skip
    parser.add_argument("--skip-ppo", action="store_true")
    parser.add_argument("--skip-report", action="store_true")
    args = parser.parse_args(argv)
    repeats = args.repeats or (3 if args.quick else 5)
    if repeats < 1:
        raise SystemExit("--repeats must be >= 1")
    scale = 0.3 if args.quick else 1.0
    rows: list[tuple[str, str, str]] = []  # (measurement, median, ratio to CartPole)

    def add(name: str, value: float, unit: str, ratio: float | None = None, note: str = "") -> None:
        shown = f"{ratio:.2f}x" if ratio else ""
        rows.append((name, f"{value:,.0f} {unit}" + (f" ({note})" if note else ""), shown))
        print(f"  {name}: {value:,.0f} {unit} {shown}", file=sys.stderr, flush=True)

    def side_by_side(*runs: Callable[[], tuple[float, float]]) -> list[list[tuple[float, float]]]:
        """``repeats`` rounds of each run in turn: rounds[k][j] is run j's (rate, second number)
        in round k. A shared machine's speed drifts over minutes (twofold in one run of the
        link-parameter round's machine), so a ratio is only taken of runs of one round."""
        return [[run() for run in runs] for _ in range(repeats)]

    def ratio_of(rounds: list[list[tuple[float, float]]], j: int, i: int = 0) -> float:
        """The median over rounds of run j's rate over run i's."""
        return statistics.median(r[j][0] / r[i][0] for r in rounds)

    def median_of(rounds: list[list[tuple[float, float]]], j: int, part: int = 0) -> float:
        return statistics.median(r[j][part] for r in rounds)

    def paired(reference: Callable[[], tuple[float, float]],
               measured: Callable[[], tuple[float, float]]) -> tuple[float, float, float, float]:  # fmt: skip
        """(reference's rate, the rate, their ratio, the measured run's second number) of
        :func:`side_by_side` rounds of the two."""
        rounds = side_by_side(reference, measured)
        return median_of(rounds, 0), median_of(rounds, 1), ratio_of(rounds, 1), median_of(rounds, 1, 1)

    import numba

    print(f"platoon_gym benchmark: numba {numba.__version__} ({numba.config.NUMBA_NUM_THREADS} threads), "
          f"{os.cpu_count()} CPUs, {repeats} repeats", file=sys.stderr)  # fmt: skip
    steps = int(20000 * scale)
    static = make_baseline("static_feedback")

    # --- realistic workloads: episodes end where they end, and reset ---------------------------
    def cart_vector() -> tuple[float, float]:
        return vector_rate(lambda: gym.make_vec("CartPole-v1", num_envs=4096, vectorization_mode="vector_entry_point"),
                           int(300 * scale), 4096)  # fmt: skip

    def platoon_vector(policy: Any = None, **kwargs: Any) -> Callable[[], tuple[float, float]]:
        return lambda: vector_rate(lambda: gym.make_vec(ENV_ID, num_envs=4096, n_trucks=10, **kwargs),
                                   int(301 * scale), 40960, policy)  # fmt: skip

    cart_vec, rate, ratio, ends = paired(cart_vector, platoon_vector())
    add("CartPole-v1 vector env, N = 4096, random actions, its autoresets", cart_vec, "env-steps/s")
    add("platoon vector env, N = 4096 x 10, random actions, autoresets", rate, "truck-steps/s", ratio,
        f"{ends:.0f} episode ends a step")
    # CartPole, ideal V2V, degraded V2V: each round all three, so that both ratios are of one round's runs
    rounds = side_by_side(cart_vector, platoon_vector(static), platoon_vector(static, **DEGRADED_V2V))
    add("platoon vector env, N = 4096 x 10, static feedback's actions, autoresets", median_of(rounds, 1),
        "truck-steps/s", ratio_of(rounds, 1), f"{median_of(rounds, 1, 1):.1f} episode ends a step")
    add("platoon vector env, N = 4096 x 10, static feedback's actions, autoresets, 0.2 s V2V delay, 30 % burst "
        "loss, sensor noise", median_of(rounds, 2), "truck-steps/s", ratio_of(rounds, 2),
        f"{ratio_of(rounds, 2, 1):.2f}x of ideal V2V")

    def cart_single() -> tuple[float, float]:
        return single_env_rate(lambda: gym.make("CartPole-v1"), steps)

    for m in (4, 10):
        cart, rate, ratio, resets = paired(cart_single,
                                           lambda: single_env_rate(lambda: gym.make(ENV_ID, n_trucks=m), steps))
        if m == 4:
            add("CartPole-v1 single env, random actions, resets", cart, "steps/s")
        add(f"platoon single env, {m} trucks, tau drawn every reset, random actions, resets", rate, "steps/s", ratio,
            f"{resets:.0f} resets per 1000 steps")
    _, rate, ratio, resets = paired(cart_single, lambda: single_env_rate(lambda: gym.make(ENV_ID), steps, static))
    add("platoon single env, 4 trucks, static feedback's actions, resets", rate, "steps/s", ratio,
        f"{resets:.0f} resets per 1000 steps")
    add("randomised reset, single env (Heterogeneous-v1)", median(lambda: reset_cost_us(lambda: gym.make(ENV_ID),
                                                                                       int(2000 * scale)), repeats),
        "us")  # fmt: skip
    add("batched reset, 128 of 4096 x 10 sub-envs at once, per sub-env", median(lambda: batched_reset_cost_us(128, 20),
                                                                                repeats), "us")  # fmt: skip

    # --- narrower rows: steps alone ---------------------------------------------------------------
    stepping = dict(n_trucks=10, duration=1e6, scenario="thesis", scenario_params=None)
    for n in ((64, 4096) if args.quick else (64, 1024, 4096, 16384)):
        n_steps = max(20, int(scale * min(2000, 600_000 // n)))
        def stepped(n: int = n, n_steps: int = n_steps) -> tuple[float, float]:
            return vector_rate(lambda: gym.make_vec(ENV_ID, num_envs=n, **stepping), n_steps, 10 * n)

        if n == 4096:
            _, rate, ratio, _ = paired(cart_vector, stepped)
        else:
            rate, ratio = median(lambda: stepped()[0], repeats), None
        add(f"steps only (no episode ends in the window): vector env, N = {n} x 10", rate, "truck-steps/s", ratio)
    n_memory = 4096 if args.quick else 16384
    base, peak = peak_memory_mb(n_memory, 320)
    # one decimal: the target is < 100 MB, and the peak is within 1 MB of it
    rows.append((f"peak memory, vector env N = {n_memory} x 10, random actions through autoresets",
                 f"{peak:.1f} MB above a {base:.0f} MB interpreter", ""))  # fmt: skip
    n_small = n_memory // 4  # the peak's two parts: what grows with N, and what does not
    per_platoon = (peak - peak_memory_mb(n_small, 320)[1]) / (n_memory - n_small)
    rows.append((f"narrower: that peak split into what grows with N (the slope between N = {n_small} and {n_memory}) "
                 "and what does not (the threaded code and its threads)",
                 f"{per_platoon * n_memory:.1f} MB + {peak - per_platoon * n_memory:.1f} MB", ""))  # fmt: skip

    if not args.skip_ppo:
        import torch

        torch.set_num_threads(args.torch_threads)
        from stable_baselines3.common.env_util import make_vec_env

        from platoon_gym.sb3_vec_env import PlatoonSB3VecEnv

        for n_envs in (8, 64):
            timesteps = n_envs * PPO_SETTINGS["n_steps"] * (2 if args.quick or n_envs == 64 else 4)
            cart_ppo, fps, ratio, _ = paired(
                lambda: (ppo_fps(lambda: make_vec_env("CartPole-v1", n_envs=n_envs, seed=0), timesteps), 0.0),
                lambda: (ppo_fps(lambda: PlatoonSB3VecEnv(n_envs, env_id=EGO_ID), timesteps), 0.0))
            add(f"SB3 PPO, CartPole-v1, DummyVecEnv, n_envs = {n_envs}", cart_ppo, "fps")
            add(f"SB3 PPO, {EGO_ID}, PlatoonSB3VecEnv, n_envs = {n_envs}", fps, "fps", ratio)
    if not args.skip_report:
        seconds = report_seconds(args.quick)
        what = "python -m platoon_gym.train.evaluate" + (" --suite quick" if args.quick else " (default suite)")
        rows.append((f"the main job: {what}, one run",
                     f"{seconds:.1f} s" if isinstance(seconds, float) else seconds, ""))  # fmt: skip

    print(f"\nplatoon_gym {platoon_gym.__version__}, numba threads {numba.config.NUMBA_NUM_THREADS}, {os.cpu_count()} CPUs, "
          f"median of {repeats} runs{' (--quick)' if args.quick else ''}\n")  # fmt: skip
    width = max(len(r[0]) for r in rows)
    print(f"| {'measurement':<{width}} | median | ratio to CartPole |")
    print(f"|{'-' * (width + 2)}|--------|-------------------|")
    for name, value, ratio in rows:
        print(f"| {name:<{width}} | {value} | {ratio} |")


if __name__ == "__main__":
    main()
