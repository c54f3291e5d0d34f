"""The policies an evaluation names: a spec is a baseline name (with options, NAME:OPTION=VALUE),
a run folder or model.zip file, or ``safe:SPEC`` for SPEC's policy behind the safety filter.
:func:`load_policies` resolves specs to policy objects, :func:`default_policies` is the list the
default report evaluates."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

import yaml

from platoon_gym.train.policies import load_policy
from platoon_gym.wrappers import SafePolicy

#: analytic baselines evaluated by default; pretrained runs found by :func:`default_policies` are added
DEFAULT_BASELINES = ("cacc", "static_feedback", "acc", "mpc", "mpc:layout=local")
#: a spec ``safe:SPEC`` is SPEC's policy behind the safety filter (platoon_gym.wrappers.SafePolicy)
SAFE_PREFIX = "safe:"
PRETRAINED_DIR = Path(__file__).resolve().parents[1] / "pretrained"


def default_policies(pretrained_dir: Path | str | None = PRETRAINED_DIR) -> list[str]:
    """:data:`DEFAULT_BASELINES` plus every *local* policy under ``pretrained_dir``
    (a folder with model.zip whose config.yaml says ``setup: local``): the default
    suite runs 10-truck platoons, which only a local policy can drive. Centralised
    policies (e.g. pretrained/ppo_centralised_weak_followers, see
    train/BEYOND_BASELINES.md) are evaluated when named with --policies."""
    specs = list(DEFAULT_BASELINES)
    root = Path(pretrained_dir) if pretrained_dir is not None else None
    if root is not None and root.is_dir():
        for folder in sorted(root.iterdir()):
            config = folder / "config.yaml"
            if (folder / "model.zip").is_file() and config.is_file():
                if (yaml.safe_load(config.read_text()) or {}).get("setup") == "local":
                    specs += [str(folder), SAFE_PREFIX + str(folder)]  # with and without the safety filter
    return specs


def load_policies(specs: Sequence[str], dt: float, trust: bool = False) -> dict[str, Any]:
    """Policy objects by display name, resolved with :func:`platoon_gym.train.policies.load_policy`
    (baseline names and run folders / model.zip files; ``trust``: also files that would run code,
    see its docstring); raises ValueError naming a bad spec."""
    if not specs:
        raise ValueError("no policies to evaluate: pass at least one baseline name or model path")
    policies: dict[str, Any] = {}
    for spec in specs:
        try:
            safe = str(spec).startswith(SAFE_PREFIX)
            policy = load_policy(str(spec)[len(SAFE_PREFIX):] if safe else spec, dt=dt, trust=trust)
            if safe:
                policy = SafePolicy(policy, dt=dt)
        except Exception as exc:  # any failure to load is the spec's fault here: say which one
            from platoon_gym.baselines import BASELINE_NAMES

            path_like = "/" in str(spec) or str(spec).endswith(".zip")
            hint = "" if path_like else f" (baselines: {', '.join(BASELINE_NAMES)})"
            raise ValueError(f"policy {spec!r}: {exc}{hint}") from None
        name = str(getattr(policy, "name", "") or Path(spec).name)
        base, k = name, 2
        while name in policies:
            name, k = f"{base}#{k}", k + 1
        policies[name] = policy
    return policies
