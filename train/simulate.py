"""Run the analytic baselines on a platoon scenario, print the metrics table
and write thesis-Figure-3-style plots.

    python -m platoon_gym.train.simulate                      # the thesis case, all baselines
    python -m platoon_gym.train.simulate --env PlatoonGym/Heterogeneous-v1 --seed 3 \
        --env-kwargs order:descending --baselines static_feedback acc
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import gymnasium as gym

import platoon_gym  # noqa: F401  (registers the ids)
from platoon_gym.baselines import BASELINE_NAMES, make_baseline
from platoon_gym.metrics import episode_metrics
from platoon_gym.plotting import plot_time_series
from platoon_gym.rollout import rollout
from platoon_gym.tables import markdown_table
from platoon_gym.train.cli import check_env_id, parse_env_kwargs


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m platoon_gym.train.simulate", description=__doc__.split("\n\n")[0])
    parser.add_argument("--env", default="PlatoonGym/Thesis-v1", help="registered platoon id (default: %(default)s)")
    parser.add_argument("--env-kwargs", nargs="*", metavar="KEY:VALUE", help="overrides, e.g. dt:0.01 order:descending")
    parser.add_argument("--baselines", nargs="+", default=list(BASELINE_NAMES), choices=BASELINE_NAMES)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("-o", "--output", default="simulate-output", help="folder for PNGs and metrics.json")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    check_env_id(args.env)
    env_kwargs = parse_env_kwargs(args.env_kwargs)
    try:
        env = gym.make(args.env, **env_kwargs)
    except (TypeError, ValueError) as exc:
        raise SystemExit(f"--env-kwargs: {exc}") from None
    out = Path(args.output)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for name in args.baselines:
        policy = make_baseline(name, dt=env.unwrapped.dt)
        traj = rollout(env, policy, seed=args.seed, label=name)
        rows.append(episode_metrics(traj))
        plot_time_series(traj, out / f"{name}.png", title=f"{name} on {args.env} (seed {args.seed})")
        print(f"  {name}: {traj.n_steps} steps, figure {out / f'{name}.png'}", file=sys.stderr)
    print(f"\n{args.env} {env_kwargs or ''} seed {args.seed}, dt = {env.unwrapped.dt} s\n")
    print(markdown_table(rows))
    with open(out / "metrics.json", "w") as f:
        json.dump({"env": args.env, "env_kwargs": env_kwargs, "seed": args.seed, "episodes": rows}, f, indent=1, default=str)
    print(f"\nmetrics and figures in {out}/")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
