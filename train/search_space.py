"""The search space of a sweep (:mod:`platoon_gym.train.tune`): a YAML mapping of
hyperparameter keys to a value or a distribution, validated before Ray starts.

Keys are those of train/hyperparams/<algo>.yml, ``seed`` (train's seed), or
``PARENT.KEY`` for one entry of a mapping hyperparameter (``policy_kwargs.net_arch``:
the file's other policy_kwargs stay). A value is a constant, or a one-key mapping
naming a distribution (:data:`DISTRIBUTIONS`): ``uniform``/``loguniform`` [low,
high], ``randint`` [low, high) of integers, ``choice`` [values], ``grid``
[values]. Every value a trial can draw (the ends of a range, every option) is
checked as train would check it, over the file's entry for the env id; what
train would refuse is a :class:`SearchSpaceError` naming the key and the value.
"""

from __future__ import annotations

import difflib
import math
from pathlib import Path
from typing import Any, Mapping

from platoon_gym.train.hyperparameters import HyperparameterError, check_algo, resolve_hyperparams
from platoon_gym.train.safe_yaml import read_yaml

__all__ = ["DISTRIBUTIONS", "SearchSpaceError", "distribution", "overrides_of", "read_search_space"]

#: the hyperparameters whose value is a mapping: a one-key mapping that is not a distribution is their constant
MAPPING_KEYS = ("policy_kwargs", "normalize", "policy_io", "scenario_randomization", "env_kwargs")
#: the mapping hyperparameters a dotted key (``policy_kwargs.net_arch``) may set one entry of
DOTTED_PARENTS = ("policy_kwargs", "normalize", "policy_io", "env_kwargs")
#: how close (difflib's ratio) a one-key mapping's key must be to a distribution's name to be taken
#: for a misspelt distribution rather than a mapping constant ('logunifrom' is 0.9, 'norm_obs' under 0.4)
MISSPELT_CUTOFF = 0.75


class SearchSpaceError(HyperparameterError):
    """A malformed search space, or one with a key or value train would refuse."""


def _numbers(name: str, args: Any, where: str) -> tuple[float, float]:
    if not (isinstance(args, list) and len(args) == 2 and all(isinstance(a, (int, float)) and not isinstance(a, bool)
                                                               and math.isfinite(a) for a in args)):
        raise SearchSpaceError(f"{where}: {name} takes [low, high], two finite numbers, got {args!r}")
    if not args[0] < args[1]:
        raise SearchSpaceError(f"{where}: {name} needs low < high, got {args!r}")
    if name == "loguniform" and args[0] <= 0:
        raise SearchSpaceError(f"{where}: loguniform needs low > 0, got {args!r}")
    if name == "randint" and not all(isinstance(a, int) for a in args):
        raise SearchSpaceError(f"{where}: randint takes [low, high) as integers, got {args!r}")
    return args[0], args[1]


def _options(name: str, args: Any, where: str) -> list[Any]:
    if not isinstance(args, list) or not args:
        raise SearchSpaceError(f"{where}: {name} takes a non-empty list of values, got {args!r}")
    return args


#: name -> (the values to validate, the Tune object): a continuous range is checked at its ends
DISTRIBUTIONS = {
    "uniform": (lambda a, w: list(_numbers("uniform", a, w)), lambda tune, a: tune.uniform(*a)),
    "loguniform": (lambda a, w: list(_numbers("loguniform", a, w)), lambda tune, a: tune.loguniform(*a)),
    "randint": (lambda a, w: [a[0], a[1] - 1] if _numbers("randint", a, w) else [], lambda tune, a: tune.randint(*a)),
    "choice": (lambda a, w: _options("choice", a, w), lambda tune, a: tune.choice(a)),
    "grid": (lambda a, w: _options("grid", a, w), lambda tune, a: tune.grid_search(a)),
}


def distribution(key: str, value: Any, where: str) -> tuple[str, Any] | None:
    """(name, arguments) when ``value`` is a distribution, None when it is a constant."""
    if not (isinstance(value, dict) and len(value) == 1):
        return None
    (name, args), = value.items()
    if name in DISTRIBUTIONS:
        return name, args
    close = difflib.get_close_matches(str(name), DISTRIBUTIONS, n=1, cutoff=MISSPELT_CUTOFF)
    if key.split(".")[0] in MAPPING_KEYS and not close:
        # a mapping constant, e.g. normalize: {norm_obs: false}, env_kwargs.randomize: {tau: [0.4, 1.2]}:
        # validated as train validates it; only a near-miss of a distribution's name is taken for a typo
        return None
    hint = f" (did you mean {close[0]!r}?)" if close else ""
    raise SearchSpaceError(f"{where}: {key}: unknown distribution {name!r}{hint}; known: {', '.join(DISTRIBUTIONS)}")


def overrides_of(sample: Mapping[str, Any], defaults: Mapping[str, Any]) -> tuple[dict[str, Any], int | None]:
    """(hyperparameter overrides, seed or None) of one trial's drawn values; a dotted key
    sets one entry of its mapping, the rest of which comes from ``defaults``."""
    overrides: dict[str, Any] = {}
    for key, value in sample.items():
        if key == "seed":
            continue
        parent, dot, child = key.partition(".")
        if dot:
            base = overrides.get(parent, defaults.get(parent)) or {}
            overrides[parent] = {**base, child: value}
        else:
            overrides[key] = value
    return overrides, sample.get("seed")


def read_search_space(path: str | Path | Mapping[str, Any], algo: str, env_id: str,
                      hyperparams_file: str | Path | None = None) -> dict[str, Any]:
    """The search space of a YAML file (or an already read mapping), validated: every
    key a hyperparameter of ``algo`` (or ``seed``, or ``PARENT.KEY``), every
    distribution known, and every value a trial can draw accepted by
    :func:`~platoon_gym.train.hyperparameters.resolve_hyperparams` over the file's
    entry for ``env_id``. Returns the mapping as read."""
    where = str(path) if not isinstance(path, Mapping) else "search space"
    try:
        space = read_yaml(path) if not isinstance(path, Mapping) else dict(path)
    except ValueError as exc:
        raise SearchSpaceError(str(exc)) from None
    if not isinstance(space, dict) or not space:
        raise SearchSpaceError(f"{where}: expected a non-empty mapping of hyperparameter -> value or distribution, "
                               f"got {space!r}")
    conf = Path(hyperparams_file) if hyperparams_file is not None else None
    defaults, _ = resolve_hyperparams(check_algo(algo), env_id, conf)
    for key, value in space.items():
        if not isinstance(key, str):
            raise SearchSpaceError(f"{where}: keys must be hyperparameter names, got {key!r}")
        if key == "n_timesteps":
            raise SearchSpaceError(f"{where}: n_timesteps cannot be searched: trials are compared at equal steps; "
                                   "give the budget with -n")
        parent, dot, child = key.partition(".")
        if dot and (parent not in DOTTED_PARENTS or not child or "." in child):
            raise SearchSpaceError(f"{where}: {key}: a dotted key sets one entry of one of "
                                   f"{', '.join(DOTTED_PARENTS)} (e.g. policy_kwargs.net_arch)")
        spec = distribution(key, value, where)
        candidates = DISTRIBUTIONS[spec[0]][0](spec[1], f"{where}: {key}") if spec else [value]
        for candidate in candidates:
            overrides, seed = overrides_of({key: candidate}, defaults)
            if key == "seed":
                if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed < 2**32:
                    raise SearchSpaceError(f"{where}: seed must be an integer in 0..2**32-1, got {seed!r}")
                continue
            try:
                resolve_hyperparams(algo, env_id, conf, overrides)
            except HyperparameterError as exc:
                raise SearchSpaceError(f"{where}: {key} = {candidate!r}: {exc}") from None
    return space
