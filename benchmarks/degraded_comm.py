"""Collisions of the CACC variants on the default evaluation suite with ideal
and degraded V2V (docs/communication.md section 6).

    python -m benchmarks.degraded_comm            # 244 cases x 4 controllers x 2 links, about 2 minutes
"""

from __future__ import annotations

import argparse
import sys
import warnings

from platoon_gym.baselines import make_baseline
from platoon_gym.batch_rollout import batch_rollout
from platoon_gym.metrics import collided
from platoon_gym.train import suites

#: 0.2 s delay and 30 % loss in bursts of 5 messages on every link: the default suite's degraded axis
DEGRADED = {"v2v_delay": 0.2, "v2v_loss": 0.3, "v2v_loss_model": "gilbert_elliott", "v2v_burst_length": 5.0}
CONTROLLERS = {"cacc": ("cacc", {}), "cacc_v2v": ("cacc_v2v", {}), "cacc_fallback": ("cacc_fallback", {}),
               "cacc_fallback h_fb=1.0": ("cacc_fallback", {"fallback_headway": 1.0})}


def collisions(name: str, options: dict, links: dict, cases: list) -> dict[str, bool]:
    """Case id -> whether the controller collides, one case at a time (each its own seed)."""
    out = {}
    for case in cases:
        env_kwargs = {**suites.case_env_kwargs(case, 0.1), **links}
        result = batch_rollout(make_baseline(name, dt=0.1, **options), n_platoons=1, seeds=case.seed, **env_kwargs)
        out[case.id] = bool(collided(result.episode(0)))
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--suite", default="default")
    args = parser.parse_args(argv)
    warnings.filterwarnings("ignore", category=UserWarning)  # leader-zero warnings of some cases
    cases = suites.suite_cases(suites.get_suite(args.suite))
    table = {}
    for label, (name, options) in CONTROLLERS.items():
        for link, settings in (("ideal", {}), ("degraded", DEGRADED)):
            table[label, link] = collisions(name, options, settings, cases)
            print(f"{label:24s} {link:8s} {sum(table[label, link].values()):3d} of {len(cases)}", file=sys.stderr)
    ideal = table["cacc", "ideal"]
    print("| controller | ideal V2V | degraded | degraded collisions where ideal cacc had none |")
    print("|---|---|---|---|")
    for label in CONTROLLERS:
        new = [c for c, hit in table[label, "degraded"].items() if hit and not ideal[c]]
        print(f"| {label} | {sum(table[label, 'ideal'].values())} | {sum(table[label, 'degraded'].values())} | "
              f"{', '.join(new) or 'none'} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
