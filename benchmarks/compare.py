"""This checkout's throughput against an earlier revision's, measured in one run.

    python -m benchmarks.compare --baseline d7082d5        # the revision before the one-step refactor
    python -m benchmarks.compare --baseline HEAD~3 --repeats 7

The baseline revision is exported (``git archive``) into a temporary folder.
The same workloads, written against the public API both revisions share
(``gym.make``, ``gym.make_vec``, ``reset``, ``step``), then run in fresh
processes, alternating baseline and current so that a loaded machine slows
both alike; every figure is the median over ``--repeats`` runs, also as a
ratio to Gymnasium's CartPole-v1 measured in the same process. Each process
first runs every workload once untimed (numba compiles and caches).
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

#: What each worker process measures; its printed JSON maps workload -> rate.
_WORKER = r'''
import json, sys, time
import gymnasium as gym
import numpy as np
import platoon_gym  # noqa: F401
ID = "PlatoonGym/Heterogeneous-v1"

def single(make, steps, amplitude):
    steps = max(1, int(steps))
    env = make()
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    box = isinstance(env.action_space, gym.spaces.Box)
    actions = [amplitude * rng.uniform(-1, 1, env.action_space.shape) if box else int(rng.integers(2))
               for _ in range(64)]
    start = time.perf_counter()
    for k in range(steps):
        _, _, terminated, truncated, _ = env.step(actions[k % 64])
        if terminated or truncated:
            env.reset()
    return steps / (time.perf_counter() - start)

def vector(make, steps, per_step, amplitude):
    steps = max(1, int(steps))
    envs = make()
    envs.reset(seed=0)
    rng = np.random.default_rng(0)
    box = isinstance(envs.single_action_space, gym.spaces.Box)
    actions = [amplitude * rng.uniform(-1, 1, envs.action_space.shape) if box else rng.integers(0, 2, envs.num_envs)
               for _ in range(8)]
    for k in range(3):
        envs.step(actions[k])
    start = time.perf_counter()
    for k in range(steps):
        envs.step(actions[k % 8])
    return per_step * steps / (time.perf_counter() - start)

steps_only = dict(n_trucks=10, duration=1e6, scenario="thesis", scenario_params=None)
WORKLOADS = {
    "CartPole-v1 single env [steps/s]": lambda s: single(lambda: gym.make("CartPole-v1"), 20000 * s, 0),
    "single env, Heterogeneous-v1, 4 trucks, random actions, resets [steps/s]":
        lambda s: single(lambda: gym.make(ID), 20000 * s, 0.3),
    "single env, Thesis-v1, random actions, resets [steps/s]":
        lambda s: single(lambda: gym.make("PlatoonGym/Thesis-v1"), 20000 * s, 0.3),
    "single env, 10 trucks, random actions, resets [steps/s]":
        lambda s: single(lambda: gym.make(ID, n_trucks=10), 20000 * s, 0.3),
    "CartPole-v1 vector env, N = 4096, random actions [env-steps/s]":
        lambda s: vector(lambda: gym.make_vec("CartPole-v1", num_envs=4096, vectorization_mode="vector_entry_point"),
                         300 * s, 4096, 0),
    "vector env, N = 4096 x 10, steps only: zero actions, no episode ends [truck-steps/s]":
        lambda s: vector(lambda: gym.make_vec(ID, num_envs=4096, **steps_only), 200 * s, 40960, 0.0),
    "vector env, N = 4096 x 10, random actions, natural ends and autoresets [truck-steps/s]":
        lambda s: vector(lambda: gym.make_vec(ID, num_envs=4096, n_trucks=10), 300 * s, 40960, 0.3),
}
scale = float(sys.argv[1])
for run in WORKLOADS.values():  # untimed: compile and warm caches
    run(0.05)
print(json.dumps({name: run(scale) for name, run in WORKLOADS.items()}))
'''


def export(revision: str, folder: Path) -> None:
    archive = subprocess.run(["git", "-C", str(ROOT), "archive", revision], capture_output=True, check=True).stdout
    subprocess.run(["tar", "-x", "-C", str(folder)], input=archive, check=True)


def measure(tree: Path, scale: float) -> dict[str, float]:
    done = subprocess.run([sys.executable, "-c", _WORKER, str(scale)], cwd=tree, capture_output=True, text=True)
    if done.returncode != 0:
        raise SystemExit(f"the workloads failed in {tree.name}:\n{done.stderr[-2000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--baseline", required=True, help="git revision to compare with (e.g. d7082d5)")
    parser.add_argument("--repeats", type=int, default=5, help="processes per tree (default: %(default)s)")
    parser.add_argument("--scale", type=float, default=1.0, help="length of each workload (default: %(default)s)")
    args = parser.parse_args(argv)
    if args.repeats < 1 or not args.scale > 0:
        raise SystemExit("--repeats must be >= 1 and --scale > 0")
    runs: dict[str, list[dict[str, float]]] = {"baseline": [], "current": []}
    with tempfile.TemporaryDirectory() as tmp:
        baseline = Path(tmp)
        export(args.baseline, baseline)
        for k in range(args.repeats):
            for name, tree in (("baseline", baseline), ("current", ROOT)):
                runs[name].append(measure(tree, args.scale))
                print(f"run {k + 1}/{args.repeats} {name} done", file=sys.stderr, flush=True)
    median = {name: {w: statistics.median(r[w] for r in rs) for w in rs[0]} for name, rs in runs.items()}
    cart = {"single": "CartPole-v1 single env [steps/s]", "vector": "CartPole-v1 vector env, N = 4096, random actions [env-steps/s]"}
    print(f"\nmedian of {args.repeats} runs each, baseline {args.baseline} vs current, alternating processes\n")
    print("| workload | baseline | current | current / baseline | baseline / CartPole | current / CartPole |")
    print("|---|---|---|---|---|---|")
    for workload in median["current"]:
        old, new = median["baseline"][workload], median["current"][workload]
        yard = cart["vector"] if "vector" in workload else cart["single"]
        ratios = ("", "") if workload in cart.values() else (
            f"{old / median['baseline'][yard]:.2f}x", f"{new / median['current'][yard]:.2f}x")
        print(f"| {workload} | {old:,.0f} | {new:,.0f} | {new / old:.2f} | {ratios[0]} | {ratios[1]} |")


if __name__ == "__main__":
    main()
