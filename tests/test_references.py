"""The report's references: the clairvoyant optimum's rows, cost / optimum, the MPCs among
the default baselines and learned policies behind the safety filter (train/references.py)."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from platoon_gym.baselines import make_baseline
from platoon_gym.env import PlatoonEnv
from platoon_gym.optimum import episode_cost
from platoon_gym.rollout import rollout
from platoon_gym.train import case_runs, policy_specs
from platoon_gym.train import evaluate as ev
from platoon_gym.train import suites
from platoon_gym.train.batch_runner import EnvByEnv, batch_runner
from platoon_gym.train.references import OPTIMUM, add_costs, cost_ratio_rows, episode_cost_of, optimum_records
from platoon_gym.wrappers import SafePolicy

ROOT = Path(__file__).resolve().parents[1]
SATURATED = suites.Case("hard_brake", "descending", "tight", 4, 0)
DT = 0.1


def test_the_cost_of_a_record_is_the_episode_cost_of_its_trajectory():
    """J = -return for an episode without a collision (the collision term is zero at every step)."""
    env = PlatoonEnv(**suites.case_env_kwargs(SATURATED, DT))
    traj = rollout(env, make_baseline("static_feedback", dt=DT), seed=SATURATED.seed)
    record, _ = case_runs.run_case(SATURATED, make_baseline("static_feedback", dt=DT), "static_feedback", DT)
    assert not record["collided"]
    assert episode_cost_of(record) == pytest.approx(float(np.sum(episode_cost(traj))), rel=1e-12)


def test_no_collision_free_policy_beats_the_optimum_and_the_optimum_is_one():
    cases = [SATURATED, dataclasses.replace(SATURATED, seed=1), dataclasses.replace(SATURATED, scenario="thesis")]
    records = optimum_records(cases, DT)
    assert [r["status"] for r in records] == ["ok"] * 3 and all(not r["collided"] for r in records)
    for name in ("static_feedback", "cacc", "mpc"):
        for case in cases:
            records.append(case_runs.run_case(case, make_baseline(name, dt=DT), name, DT)[0])
    add_costs(records)
    for r in records:
        if r["policy"] == OPTIMUM:
            assert r["cost_over_optimum"] == 1.0
        elif not r["collided"]:
            assert r["cost_over_optimum"] >= 1.0 - 1e-6, (r["policy"], r["case"])  # the QP's tolerance
    static = [r["cost_over_optimum"] for r in records if r["policy"] == "static_feedback"]
    assert max(static) > 1.01  # the bound is not met trivially: the saturated brake leaves room


def test_a_collision_or_a_missing_optimum_leaves_the_ratio_undefined():
    records = [
        {"policy": "a", "case": "x", "status": "ok", "collided": True, "return": -5.0, "limits": "tight"},
        {"policy": "a", "case": "y", "status": "ok", "collided": False, "return": -5.0, "limits": "tight"},
        {"policy": OPTIMUM, "case": "x", "status": "ok", "collided": False, "return": -1.0, "limits": "tight"},
        {"policy": "b", "case": "x", "status": "error", "error": "E", "limits": "tight"},
    ]
    add_costs(records)
    assert math.isnan(records[0]["cost"]) and math.isnan(records[0]["cost_over_optimum"])
    assert records[1]["cost"] == 5.0 and math.isnan(records[1]["cost_over_optimum"])  # no optimum for case y
    assert math.isnan(records[3]["cost_over_optimum"])
    (row,) = cost_ratio_rows(records, ["a"])
    assert row["n"] == 2 and row["n_compared"] == 0 and math.isnan(row["median"])


def test_the_optimum_row_reports_a_missing_solver_as_its_error(monkeypatch):
    import platoon_gym.optimum as optimum

    def missing(*args, **kwargs):
        raise ImportError("the optimum needs osqp: pip install 'platoon-gym[mpc]'")

    monkeypatch.setattr(optimum, "clairvoyant_optimum", missing)
    (record,) = optimum_records([SATURATED], DT)
    assert record["status"] == "error" and "platoon-gym[mpc]" in record["error"]


def test_a_safe_spec_is_its_policy_behind_the_safety_filter():
    policies = policy_specs.load_policies(["safe:static_feedback", "safe:" + str(ROOT / "pretrained" / "ppo_local_heterogeneous")],
                                dt=DT)
    assert list(policies) == ["static_feedback+safety_filter", "ppo_local_heterogeneous+safety_filter"]
    assert all(isinstance(p, SafePolicy) for p in policies.values())
    runner = batch_runner(policies["ppo_local_heterogeneous+safety_filter"])
    assert isinstance(runner, SafePolicy) and isinstance(runner.policy, EnvByEnv)
    with pytest.raises(ValueError, match="'safe:no_such_policy'"):
        policy_specs.load_policies(["safe:no_such_policy"], dt=DT)


def test_the_default_policies_hold_the_mpcs_and_each_local_learned_policy_with_and_without_the_filter():
    specs = policy_specs.default_policies()
    assert "mpc" in specs and "mpc:layout=local" in specs
    learned = [s for s in specs if "pretrained" in s and not s.startswith(policy_specs.SAFE_PREFIX)]
    assert learned and all(policy_specs.SAFE_PREFIX + s in specs for s in learned)


def test_the_report_holds_the_optimum_rows_and_the_cost_figure(tmp_path):
    suite = dataclasses.replace(suites.SUITES["quick"], scenarios=("hard_brake",), orderings=("descending",),
                                limits=("unlimited", "tight"), n_trucks=(4,), seeds=(0,))
    result = ev.evaluate(["static_feedback", "safe:static_feedback"], suite, output=tmp_path, gifs=False)
    assert [r["policy"] for r in result.records] == ["static_feedback", "static_feedback+safety_filter", OPTIMUM] * 2
    text = (tmp_path / "report.md").read_text()
    assert "## Against the clairvoyant optimum" in text and "figures/cost_over_optimum.png" in text
    assert (tmp_path / "figures" / "cost_over_optimum.png").is_file()
    assert "| optimum |" in text or "### optimum" in text
    quick = ev.evaluate(["static_feedback"], suite, output=tmp_path / "no_optimum", gifs=False, optimum=False)
    assert {r["policy"] for r in quick.records} == {"static_feedback"}
    assert "clairvoyant" not in (tmp_path / "no_optimum" / "report.md").read_text()
