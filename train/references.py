"""The clairvoyant optimum as a row of every case, and each policy's cost relative to it.

The optimum (:func:`platoon_gym.optimum.clairvoyant_optimum`) is no policy: it knows the
leader's whole trajectory in advance. It gets a record per case like a policy's
(``policy`` = :data:`OPTIMUM`), from the same metrics, so every table of the report
shows it; it has no animation and no frequency sweep.

Cost. The episode cost J that the optimum minimises is the env's reward without its
collision term, summed and negated (:func:`platoon_gym.optimum.episode_cost`). For an
episode without a collision the collision term is zero at every step, so J is minus
the record's ``return`` (the tests check this against ``episode_cost`` of the
trajectory). A colliding episode ends early and sums fewer steps: its cost is not
comparable with the optimum's and is left undefined (NaN), as is the ratio where the
optimum failed. ``cost_over_optimum`` = J / J_optimum of the same case: 1 is the best
any causal controller can do, and no collision-free episode can go below 1 beyond the
solver's tolerance.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Sequence

import numpy as np

from platoon_gym.env import PlatoonEnv
from platoon_gym.metrics import episode_metrics
from platoon_gym.train.suites import Case, case_env_kwargs

__all__ = ["OPTIMUM", "SATURATED_LIMITS", "add_costs", "optimum_records"]

#: the name of the optimum's records
OPTIMUM = "optimum"
#: the default suite's input-limit levels under which the controllers saturate (all but "unlimited")
SATURATED_LIMITS = ("service", "weak_followers", "tight")


def optimum_records(cases: Sequence[Case], dt: float) -> list[dict[str, Any]]:
    """One record per case (the fields of a policy's record) of the clairvoyant optimum's
    episode, or an error record where the QP fails or the solver is not installed."""
    from platoon_gym.optimum import clairvoyant_optimum

    out = []
    for case in cases:
        try:
            env = PlatoonEnv(**case_env_kwargs(case, dt))
            traj = clairvoyant_optimum(env, seed=case.seed, label=OPTIMUM)
            out.append({"policy": OPTIMUM, "case": case.id, **dataclasses.asdict(case), "status": "ok", "error": "",
                        **episode_metrics(traj), "tau": np.asarray(traj.parameters["tau"]).tolist()})
        except Exception as exc:  # e.g. osqp missing: the optimum's rows say so, the policies' rows stand
            out.append({"policy": OPTIMUM, "case": case.id, **dataclasses.asdict(case), "status": "error",
                        "error": f"{type(exc).__name__}: {exc}"})
    return out


def episode_cost_of(record: dict[str, Any]) -> float:
    """J of an episode from its record (module docstring); NaN for a failed or colliding episode."""
    if record.get("status") != "ok" or record.get("collided") or not math.isfinite(record.get("return", math.nan)):
        return math.nan
    return -float(record["return"])


def add_costs(records: list[dict[str, Any]]) -> None:
    """Add ``cost`` and ``cost_over_optimum`` to every record, in place (the optimum's own ratio is 1)."""
    optimum = {r["case"]: episode_cost_of(r) for r in records if r["policy"] == OPTIMUM}
    for record in records:
        cost, best = episode_cost_of(record), optimum.get(record["case"], math.nan)
        record["cost"] = cost
        record["cost_over_optimum"] = cost / best if math.isfinite(cost) and math.isfinite(best) and best > 0 \
            else math.nan


#: the columns of :func:`cost_ratio_rows`
COST_COLUMNS: tuple[tuple[str, str], ...] = (
    ("label", "policy"), ("n", "saturated episodes"), ("n_compared", "without collision"),
    ("median", "median cost / optimum"), ("p90", "90th percentile"), ("max", "max"),
)


def saturated_cost_ratios(records: Sequence[dict[str, Any]], names: Sequence[str]) -> dict[str, list[float]]:
    """cost / optimum of every collision-free episode under saturating limits, per policy in ``names``."""
    out: dict[str, list[float]] = {}
    for name in names:
        values = [r["cost_over_optimum"] for r in records if r["policy"] == name and r.get("limits") in SATURATED_LIMITS
                  and math.isfinite(r.get("cost_over_optimum", math.nan))]
        if values:
            out[name] = values
    return out


def cost_ratio_rows(records: Sequence[dict[str, Any]], names: Sequence[str]) -> list[dict[str, Any]]:
    """Per policy: how many saturated episodes it ran, how many of them without a collision (only those have a
    cost comparable with the optimum's), and the median, 90th percentile and largest cost / optimum of those."""
    ratios, rows = saturated_cost_ratios(records, names), []
    for name in names:
        n = sum(r["policy"] == name and r.get("limits") in SATURATED_LIMITS for r in records)
        values = np.asarray(ratios.get(name, []), dtype=float)
        stats = ({"median": float(np.median(values)), "p90": float(np.percentile(values, 90)),
                  "max": float(values.max())} if values.size else {"median": math.nan, "p90": math.nan, "max": math.nan})
        rows.append({"label": name, "n": n, "n_compared": int(values.size), **stats})
    return rows
