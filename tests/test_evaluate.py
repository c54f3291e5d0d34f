"""The evaluation command (train.evaluate / train.report) on the quick suite:
every promised file, the numbers against a fresh rollout, errors, interruption;
the batched run against one env per case, and its second process (train.jobs)."""

from __future__ import annotations

import csv
import dataclasses
import itertools
import json
import math
import os
import re
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

from platoon_gym.baselines import make_baseline
from platoon_gym.env import PlatoonEnv
from platoon_gym.metrics import episode_metrics
from platoon_gym.rollout import rollout
from platoon_gym.train import case_runs
from platoon_gym.train import evaluate as ev
from platoon_gym.train import policy_specs
from platoon_gym.train import suites
from platoon_gym.train.batch_metrics import batch_episode_metrics
from platoon_gym.train.batch_runner import EnvByEnv, batch_runner

POLICIES = ["cacc", "static_feedback"]
ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    out = tmp_path_factory.mktemp("quick")
    return ev.evaluate(POLICIES, "quick", output=out, optimum=False), out


def _fresh(case: suites.Case, name: str, dt: float) -> dict:
    env = PlatoonEnv(**suites.case_env_kwargs(case, dt))
    return episode_metrics(rollout(env, make_baseline(name, dt=dt), seed=case.seed, label=name))


def _same(a, b) -> bool:
    if isinstance(b, float):
        return float(a) == b or (math.isnan(float(a)) and math.isnan(b))
    if isinstance(b, list):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    return a == b


def test_writes_every_promised_file(quick):
    result, out = quick
    suite = suites.SUITES["quick"]
    assert not result.partial and len(result.records) == len(suites.suite_cases(suite)) * len(POLICIES)
    expected = ["report.md", "metrics.csv", "metrics.json", "results.jsonl"]
    expected += [f"figures/comparison_{k}.png" for k in ("peak_error", "collisions", "input_growth")]
    expected += [f"figures/string_gain_{q}_{s.name}.png" for q in ("a", "u") for s in suite.sweeps]
    expected += [f"figures/timeseries_{p}_{c.replace('/', '_')}.png" for p in POLICIES for c in suite.figure_cases]
    expected += [f"gifs/{p}.gif" for p in POLICIES]
    for name in expected:
        path = out / name
        assert path.is_file() and path.stat().st_size > 0, name
    assert {str(p.relative_to(out)) for p in result.files.values()} == set(expected)
    for name in expected:
        if name.endswith(".png"):
            assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
            assert f"]({name})" in (out / "report.md").read_text()
        if name.endswith(".gif"):
            assert (out / name).read_bytes()[:6] in (b"GIF89a", b"GIF87a")
            assert (out / name).stat().st_size < 400_000
    report = (out / "report.md").read_text()
    for heading in ("The thesis's question", "All combinations", "String stability in frequency", "Every episode"):
        assert heading in report
    assert "PARTIAL" not in report


def _cells(line: str) -> list[str]:
    """The cells of one markdown table line (a ``\\|`` inside a cell is text, not a border)."""
    return [cell.strip() for cell in re.split(r"(?<!\\)\|", line.strip())[1:-1]]


def table_rows(report: str, header_start: str) -> list[dict[str, str]]:
    """Header -> cell of every row of every table in ``report`` whose header line starts with
    ``header_start``; a header that repeats gets "#2", "#3", ... from its second time on."""
    lines, rows = report.splitlines(), []
    for i, line in enumerate(lines):
        if line.startswith(header_start):
            headers = []
            for header in _cells(line):
                seen = sum(h.split("#")[0] == header for h in headers)
                headers.append(f"{header}#{seen + 1}" if seen else header)
            for body in itertools.takewhile(lambda text: text.startswith("|"), lines[i + 2 :]):
                rows.append(dict(zip(headers, _cells(body))))
    return rows


def printed(cell: str, value: float | bool) -> bool:
    """Whether a table cell shows ``value``: yes/no for a flag, else the number to the 4 significant
    digits (or fewer decimals) it is printed with."""
    if isinstance(value, bool):
        return cell == ("yes" if value else "no")
    decimals = len(cell.split(".")[1]) if "." in cell and "e" not in cell else 0
    return float(cell) == pytest.approx(value, rel=5e-4, abs=0.5 * 10.0**-decimals)


def test_tables_hold_the_numbers_of_a_fresh_rollout(quick):
    """Every table is read back as text and compared with metrics computed here from new rollouts."""
    result, out = quick
    dt = suites.SUITES["quick"].dt
    case = suites.Case("hard_brake", "descending", "tight", 4, 0)
    fresh = _fresh(case, "static_feedback", dt)
    with open(out / "metrics.csv") as f:
        rows = [r for r in csv.DictReader(f) if r["policy"] == "static_feedback" and r["case"] == case.id]
    assert len(rows) == 1
    for key, value in fresh.items():
        cell = rows[0][key]
        got = json.loads(cell) if isinstance(value, list) else cell
        if isinstance(value, list):
            got = [np.nan if v is None else v for v in got]
        elif isinstance(value, bool):
            got = cell == "True"
        elif isinstance(value, int):
            got = int(cell)
        assert _same(got, value), (key, cell, value)
    episodes = json.loads((out / "metrics.json").read_text())["episodes"]
    stored = next(e for e in episodes if e["policy"] == "static_feedback" and e["case"] == case.id)
    assert stored["spacing_error_peak_max"] == fresh["spacing_error_peak_max"]
    report = (out / "report.md").read_text()
    # the per-episode table: static_feedback's block holds this case once, with the fresh numbers
    block = report[report.index("<summary>static_feedback:"):]
    (row,) = [r for r in table_rows(block[: block.index("</details>")], "| case |") if r["case"] == case.id]
    for header, key in (("RMS e [m]", "spacing_error_rms_max"), ("peak \\|e\\| [m]", "spacing_error_peak_max"),
                        ("min gap [m]", "minimum_gap"), ("collision", "collided"), ("string stable", "string_stable"),
                        ("worst ratio", "worst_ratio"), ("return", "return")):
        assert printed(row[header], fresh[key]), (header, row[header], fresh[key])
    # the safety row aggregates the two scenarios of (static_feedback, descending, tight) as documented
    group = [_fresh(suites.Case(s, "descending", "tight", 4, 0), "static_feedback", dt) for s in ("thesis", "hard_brake")]
    (safety,) = [r for r in table_rows(report, "| policy | ordering | limits |")
                 if (r["policy"], r["ordering"], r["limits"]) == ("static_feedback", "descending", "tight")]
    assert int(safety["episodes"]) == 2 and int(safety["collisions"]) == sum(g["collided"] for g in group)
    for header, expected in (
        ("min gap [m] (min)", min(g["minimum_gap"] for g in group)),
        ("peak \\|e\\| [m] (max)", max(g["spacing_error_peak_max"] for g in group)),
        ("peak \\|u\\| cmd [m/s^2] (max)", max(max(g["input_peak"][1:]) for g in group)),
        ("string stable (share)", sum(g["string_stable"] for g in group) / 2),
        ("u tail/2 (mean)", float(np.mean([g["head_to_tail_u_peak"] for g in group]))),
    ):
        assert printed(safety[header], expected), (header, safety[header], expected)


def test_sweep_table_holds_the_closed_form_and_a_close_measurement(quick):
    """Homogeneous followers, tau = 1, h = 0.5: for CACC and static feedback alike |A_i/A_{i-1}| =
    |U_i/U_{i-1}| = 1/sqrt(1 + (omega h)^2); the sampled controllers measure it to O(omega dt)."""
    result, out = quick
    (sweep,) = suites.SUITES["quick"].sweeps
    rows = table_rows((out / "report.md").read_text(), "| policy | omega [rad/s] |")
    assert {(r["policy"], float(r["omega [rad/s]"])) for r in rows} == {(p, w) for p in POLICIES for w in sweep.omegas}
    for r in rows:
        omega = float(r["omega [rad/s]"])
        closed_form = 1.0 / np.sqrt(1.0 + (omega * sweep.env["h"]) ** 2)
        for measured, analytic in (("\\|A_i/A_i-1\\|", "analytic"), ("\\|U_i/U_i-1\\|", "analytic#2")):
            assert printed(r[analytic], closed_form), (r["policy"], omega, r[analytic])
            assert abs(float(r[measured]) - closed_form) <= 0.5 * omega * suites.SUITES["quick"].dt, r
    measured = result.sweeps[sweep.name]["cacc"]
    np.testing.assert_allclose(measured.worst("a"), [float(r["\\|A_i/A_i-1\\|"]) for r in rows if r["policy"] == "cacc"],
                               rtol=5e-4)


def test_cli_writes_the_report(tmp_path):
    out = tmp_path / "cli"
    proc = subprocess.run([sys.executable, "-m", "platoon_gym.train.evaluate", "--suite", "quick", "--policies", "static_feedback",
                           "--no-gif", "--no-progress", "-o", str(out)], cwd=tmp_path, capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert "report:" in proc.stdout
    for name in ("report.md", "metrics.csv", "metrics.json", "results.jsonl"):
        assert (out / name).is_file()
    assert not (out / "gifs").exists()
    # the policy's episode and the optimum's, per case
    assert len((out / "results.jsonl").read_text().splitlines()) == 2 * len(suites.suite_cases(suites.SUITES["quick"]))


def test_bad_policy_and_suite_give_clear_errors(tmp_path):
    with pytest.raises(ValueError, match="no_such_policy"):
        ev.evaluate(["no_such_policy"], "quick", output=tmp_path / "x")
    with pytest.raises(ValueError, match="unknown suite 'nope'.*default"):
        ev.evaluate(["cacc"], "nope", output=tmp_path / "y")
    with pytest.raises(ValueError, match="no policies"):
        policy_specs.load_policies([], dt=0.1)
    with pytest.raises(SystemExit, match="error: .*no_such_policy"):
        ev.main(["--policies", "no_such_policy", "--no-progress", "-o", str(tmp_path / "z")])
    assert not (tmp_path / "x").exists()


def test_interrupted_run_writes_a_partial_report(tmp_path):
    seen = []

    def stop_after_three(record):
        seen.append(record["case"])
        if len(seen) == 3:
            raise KeyboardInterrupt

    result = ev.evaluate(POLICIES, "quick", output=tmp_path, on_episode=stop_after_three, optimum=False)
    assert result.partial and len(result.records) == 3
    report = (tmp_path / "report.md").read_text()
    assert "PARTIAL REPORT" in report and "after 3 of" in report
    assert len((tmp_path / "results.jsonl").read_text().splitlines()) == 3
    with open(tmp_path / "metrics.csv") as f:
        assert len(list(csv.DictReader(f))) == 3
    assert json.loads((tmp_path / "metrics.json").read_text())["meta"]["partial"] is True
    assert not (tmp_path / "gifs").exists()


def test_saved_sb3_model_runs_through_the_same_command(tmp_path):
    from stable_baselines3 import PPO

    env = PlatoonEnv(n_trucks=3, control="ego")
    PPO("MlpPolicy", env, n_steps=16, batch_size=16, seed=0, device="cpu").save(tmp_path / "model.zip")
    suite = suites.Suite(scenarios=("thesis",), orderings=("descending",), limits=("tight",), n_trucks=(4, 10), seeds=(0,))
    with pytest.raises(ValueError, match="model.zip.*trust"):  # SB3's own load unpickles: only when trusted
        ev.evaluate([str(tmp_path / "model.zip"), "acc"], suite, output=tmp_path / "refused", gifs=False)
    result = ev.evaluate([str(tmp_path / "model.zip"), "acc"], suite, output=tmp_path / "out", gifs=False, optimum=False,
                         trust_model_code=True)
    assert [r["status"] for r in result.records] == ["ok"] * 4
    assert {r["policy"] for r in result.records} == {"model", "acc"}
    assert {r["n_trucks"] for r in result.records if r["policy"] == "model"} == {4, 10}


def _parameters(case: suites.Case) -> dict:
    """The per-truck parameters the env draws for a case at its seed."""
    env = PlatoonEnv(**suites.case_env_kwargs(case, 0.1))
    return rollout(env, make_baseline("acc"), seed=case.seed, max_steps=1).parameters


def test_suite_tables_mean_what_their_comments_say():
    default = suites.get_suite("default")
    # "unlimited": never reached by the default suite's scenarios, so nothing saturates
    for scenario in default.scenarios:
        for ordering in ("homogeneous", "descending"):
            metrics = _fresh(suites.Case(scenario, ordering, "unlimited", 4, 0), "static_feedback", 0.1)
            assert metrics["saturation_fraction_max"] == 0.0, (scenario, ordering)
    # the orderings of one seed order the same drawn trucks; followers_ascending keeps the leader's tau
    drawn = {o: _parameters(suites.Case("thesis", o, "service", 6, 1))["tau"]
             for o in ("ascending", "descending", "random", "followers_ascending")}
    assert np.all(np.diff(drawn["ascending"]) > 0) and np.all(np.diff(drawn["descending"]) < 0)
    for tau in drawn.values():
        np.testing.assert_array_equal(np.sort(tau), drawn["ascending"])
    assert np.all(np.diff(drawn["followers_ascending"][1:]) > 0)
    assert not np.all(np.diff(drawn["followers_ascending"]) > 0)  # (this seed's leader is not the fastest truck)
    assert all(suites.TAU_RANGE[0] <= t <= suites.TAU_RANGE[1] for t in drawn["random"])
    # tau_span and leader_u_min: the beyond platoon as the write-up's direct gym.make states it
    beyond = _parameters(suites.Case(*suites.BEYOND_CASE, 4, 0))
    np.testing.assert_allclose(beyond["tau"], [1.2, 0.4 + 0.8 * 2 / 3, 0.4 + 0.8 / 3, 0.4], rtol=1e-12)
    np.testing.assert_array_equal(beyond["u_min"], [-7.0, -2.5, -2.5, -2.5])
    np.testing.assert_array_equal(beyond["h"], [0.3] * 4)
    # the beyond case's names enter the default suite only together, at every length and seed
    cases = suites.suite_cases(default)
    named = [c for c in cases if {c.scenario, c.ordering, c.limits} & set(suites.BEYOND_CASE)]
    assert {(c.scenario, c.ordering, c.limits) for c in named} == {suites.BEYOND_CASE}
    assert {(c.n_trucks, c.seed) for c in named} == {(n, seed) for n in default.n_trucks for seed in default.seeds}
    assert len(cases) == len(set(cases))


def test_defaults_find_local_pretrained_policies_and_overrides_apply(tmp_path):
    for name, setup in (("ppo_local", "local"), ("ppo_central", "centralised")):
        (tmp_path / name).mkdir()
        (tmp_path / name / "model.zip").write_bytes(b"")
        (tmp_path / name / "config.yaml").write_text(f"setup: {setup}\n")
    (tmp_path / "empty").mkdir()
    # only local policies drive the default suite's 10-truck platoons
    assert policy_specs.default_policies(tmp_path) == [*policy_specs.DEFAULT_BASELINES, str(tmp_path / "ppo_local"),
                                                       policy_specs.SAFE_PREFIX + str(tmp_path / "ppo_local")]
    assert {c.seed for c in suites.suite_cases(suites.get_suite("quick", seeds=[3, 4]))} == {3, 4}
    # an override reaches the groups too, even those with lengths and seeds of their own
    perturbed = suites.suite_cases(suites.get_suite("beyond_perturbed", seeds=[7], n_trucks=[5]))
    assert perturbed and {(c.n_trucks, c.seed) for c in perturbed} == {(5, 7)}
    with pytest.raises(ValueError, match="n_trucks"):
        suites.get_suite("quick", n_trucks=[1])
    with pytest.raises(ValueError, match="seeds must be a non-empty list of integers"):
        suites.get_suite("quick", seeds=[])
    stray = suites.CaseGroup("stray", ("emergency_brake",), ("homogeneous",), ("tight",))
    with pytest.raises(ValueError, match="group 'stray'.*missing from scenarios 'emergency_brake'"):
        suites.get_suite(dataclasses.replace(suites.SUITES["quick"], groups=(stray,)))


# --- the suites of train/BEYOND_BASELINES.md -----------------------------------------------------


def _metrics(env_kwargs: dict, policy, seed: int, options: dict | None = None) -> dict:
    return episode_metrics(rollout(PlatoonEnv(**env_kwargs), policy, seed=seed, options=options))


def _same_episode(a: dict, b: dict) -> bool:
    """Every metric of two episodes equal (NaN equal to NaN), the label aside."""
    return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a if k != "label")


def test_beyond_rows_are_the_write_ups_platoons():
    """The rows as train/BEYOND_BASELINES.md defines them, built here without train/suites.py."""
    static = make_baseline("static_feedback")
    rows = {g.label[0]: g for g in suites.get_suite("beyond_tables").groups}
    assert "".join(rows) == "ABCDEFGHIJKLM"

    def only(letter: str) -> suites.Case:
        (case,) = suites.group_cases(suites.get_suite("beyond_tables"), rows[letter])
        return case

    target = dict(n_trucks=4, tau=list(np.linspace(1.2, 0.4, 4)), h=0.3, u_max=1.3, u_min=[-7, -2.5, -2.5, -2.5],
                  scenario="brake", scenario_params=dict(depth=7.0, duration=3.0, start=1.0))
    direct = episode_metrics(rollout(gym.make("PlatoonGym/Thesis-v1", **target), static, seed=0))
    assert _same_episode(_fresh(only("A"), "static_feedback", 0.1), direct)
    assert direct["collided"]  # the write-up's point: static feedback collides on the target
    thesis_v0 = episode_metrics(rollout(gym.make("PlatoonGym/Thesis-v1"), static, seed=0))
    assert _same_episode(_fresh(only("L"), "static_feedback", 0.1), thesis_v0)
    # row M: brakes 10-20 s into 40 s episodes
    for case in suites.group_cases(suites.get_suite("beyond_tables"), rows["M"]):
        kwargs = suites.case_env_kwargs(case, 0.1)
        assert kwargs["duration"] == 40.0 and kwargs["scenario_params"]["start"] >= 10.0
    late = _fresh(suites.Case("brake6.5_at20s", "descending_even_h0.3", "weak_followers", 4, 0), "static_feedback", 0.1)
    assert not late["collided"] and late["n_steps"] == 400  # 40 s at dt = 0.1 s
    # row B: perturbed starts differ by seed; row A starts at rest
    starts = [rollout(PlatoonEnv(**suites.case_env_kwargs(c, 0.1)), static, seed=c.seed, max_steps=1).spacing_error[0]
              for c in suites.group_cases(suites.get_suite("beyond_tables"), rows["B"])[:2]]
    assert np.std(starts[0][1:]) > 0 and not np.array_equal(starts[0], starts[1])
    at_rest = rollout(PlatoonEnv(**suites.case_env_kwargs(only("A"), 0.1)), static, seed=0, max_steps=1)
    assert np.all(at_rest.spacing_error[0] == 0.0)


def test_training_brakes_are_one_generators_draws_as_reset_options():
    """Rows I and J: the k-th of 100 training draws for seed 1000 + k, and the env built with it runs the
    same episode as the write-up's first form (the target env, the draw given as reset options)."""
    from platoon_gym.train.envs import draw_scenario

    rng = np.random.default_rng(12345)
    draws = [draw_scenario("brake", rng) for _ in range(100)]
    static = make_baseline("static_feedback")
    for k in (0, 41, 99):
        case = suites.Case("training_brakes", "descending_even_h0.3_perturbed_slow_leader", "weak_followers", 4, 1000 + k)
        kwargs = suites.case_env_kwargs(case, 0.1)
        assert kwargs["scenario_params"] == draws[k]["scenario_params"] and kwargs["leader_poles"] == (-0.5,) * 3
        as_options = {**kwargs, "scenario_params": dict(depth=7.0, duration=3.0, start=1.0)}
        assert _same_episode(_metrics(kwargs, static, case.seed), _metrics(as_options, static, case.seed, options=draws[k]))
    with pytest.raises(ValueError, match="seed: the training-mix brakes belong to the seeds 1000..1099, got 7"):
        suites.training_brake(7)


def test_case_groups_are_reported_row_by_row(tmp_path):
    from stable_baselines3 import PPO

    PPO("MlpPolicy", PlatoonEnv(n_trucks=3), n_steps=16, batch_size=16, seed=0, device="cpu").save(tmp_path / "central")
    groups = (suites.CaseGroup("short", ("hard_brake", "emergency_brake"), ("descending_even_h0.3",), ("weak_followers",),
                               (3,), (0,)),
              suites.CaseGroup("long", ("emergency_brake",), ("descending_even_h0.3",), ("weak_followers",), (4,), (0,)))
    suite = suites.suite_of_groups(groups)
    specs = ["static_feedback", "static_feedback:margin=2", str(tmp_path / "central.zip")]
    result = ev.evaluate(specs, suite, output=tmp_path / "out", gifs=False, trust_model_code=True, optimum=False)  # our own zip
    assert list(result.policies) == ["static_feedback", "static_feedback+2m", "central"]
    report = (tmp_path / "out" / "report.md").read_text()
    section = report[report.index("## Case groups"):]
    safety = {r["group"]: r for r in table_rows(section[: section.index("### Cost")], "| group |")}
    cost = {r["group"]: r for r in table_rows(section[section.index("### Cost"):], "| group |")}
    for name, policy in (("static_feedback", make_baseline("static_feedback")),
                         ("static_feedback+2m", make_baseline("static_feedback", margin=2.0))):
        for group in groups:
            runs = [_metrics(suites.case_env_kwargs(c, 0.1), policy, c.seed) for c in suites.group_cases(suite, group)]
            collided, episodes, gap = re.fullmatch(r"\**(\d+)/(\d+)\**, (\S+)", safety[group.label][name]).groups()
            assert (int(collided), int(episodes)) == (sum(r["collided"] for r in runs), len(runs))
            assert printed(gap, min(r["minimum_gap"] for r in runs))
            rms, peak = cost[group.label][name].split(" / ")
            assert printed(rms, float(np.mean([r["spacing_error_rms_max"] for r in runs])))
            assert printed(peak, max(r["spacing_error_peak_max"] for r in runs))
    assert safety["long"]["central"] == cost["long"]["central"] == "n/a (1/1 failed)"  # trained on 2 followers
    assert re.fullmatch(r"\**\d/2\**, \S+", safety["short"]["central"])
    meta = json.loads((tmp_path / "out" / "metrics.json").read_text())["meta"]
    assert meta["groups"] == {g.label: [c.id for c in suites.group_cases(suite, g)] for g in groups}


def test_baseline_options_on_the_command_line():
    policies = policy_specs.load_policies(["static_feedback:margin=2", "cacc:layout=local", "static"], dt=0.1)
    assert list(policies) == ["static_feedback+2m", "cacc_v2v", "static_feedback"]
    assert policies["static_feedback+2m"].margin == 2.0 and policies["cacc_v2v"].layout == "local"
    with pytest.raises(ValueError, match="policy 'static_feedback:margin'.*OPTION=VALUE"):
        policy_specs.load_policies(["static_feedback:margin"], dt=0.1)
    with pytest.raises(ValueError, match="unknown option.*marg"):
        policy_specs.load_policies(["static_feedback:marg=2"], dt=0.1)


# --- batched evaluation = one env per case ----------------------------------------------------------


def _without_run_fields(path: Path) -> dict:
    """metrics.json without what differs between two runs of the same numbers: wall time and command."""
    data = json.loads(path.read_text())
    del data["meta"]["wall_time_s"], data["meta"]["command"]
    return data


def _identical(a, b) -> bool:
    """Equal bit for bit: arrays (NaN where NaN, same dtype and shape; a numpy scalar as a 0-d array), dicts
    of them, or plain values."""
    if isinstance(b, dict):
        return isinstance(a, dict) and a.keys() == b.keys() and all(_identical(a[k], b[k]) for k in b)
    if isinstance(b, (np.ndarray, np.generic)):
        a, b = np.asarray(a), np.asarray(b)
        return a.dtype == b.dtype and a.shape == b.shape and np.array_equal(a, b, equal_nan=b.dtype.kind == "f")
    return type(a) is type(b) and a == b


def test_batched_evaluation_equals_one_env_per_case(tmp_path, monkeypatch):
    """The batched run (cases as rows of batches, cut small here so that each length's group is several
    batches, and sweeps as batches) against the sequential one (one env per case and per frequency): every
    record field, the record order, the kept trajectories, the sweeps and every file of numbers are the same.
    The policies: baselines, the shipped local policy (its network runs env by env, EnvByEnv) and a
    centralised policy for 2 followers, which drives the 3-truck cases and fails on the 4-truck ones."""
    from stable_baselines3 import PPO

    PPO("MlpPolicy", PlatoonEnv(n_trucks=3), n_steps=16, batch_size=16, seed=0, device="cpu").save(tmp_path / "central")
    suite = suites.Suite(scenarios=("thesis", "emergency_brake"), orderings=("descending", "descending_even_h0.3"),
                         limits=("tight", "weak_followers"), n_trucks=(3, 4), seeds=(0, 1),
                         # two sweeps of one group (the same settings): their rows share batches where their
                         # lengths agree; the centralised policy drives the 3-truck one only
                         sweeps=(*suites.SUITES["quick"].sweeps,
                                 dataclasses.replace(suites.SUITES["quick"].sweeps[0], name="three",
                                                     env={"n_trucks": 3, "tau": [1.0, 0.6, 1.2], "h": 0.5})),
                         figure_cases=("emergency_brake/descending_even_h0.3/weak_followers/n3/s0",))
    specs = ["cacc", "acc", str(ROOT / "pretrained" / "ppo_local_heterogeneous"), str(tmp_path / "central.zip")]
    monkeypatch.setattr(case_runs, "MAX_BATCH_ROWS", 5)
    cases = suites.suite_cases(suite)
    assert [len(rows) for _, rows in case_runs.case_batches(cases, suite.dt)] == [5, 5, 5, 1] * 2  # 16 per length
    batched = ev.evaluate(specs, suite, output=tmp_path / "batched", gifs=False, trust_model_code=True)
    sequential = ev.evaluate(specs, suite, output=tmp_path / "sequential", gifs=False, batched=False,
                             trust_model_code=True)

    names = list(sequential.policies)
    assert [(r["case"], r["policy"]) for r in sequential.records] == [(c.id, n) for c in cases
                                                                      for n in [*names, "optimum"]]
    assert len(batched.records) == len(sequential.records)
    for got, want in zip(batched.records, sequential.records):
        assert got.keys() == want.keys() and all(_same(got[k], want[k]) for k in want), (want["policy"], want["case"])
    failed = [r for r in sequential.records if r["status"] != "ok"]
    assert {(r["policy"], r["n_trucks"]) for r in failed} == {("central", 4)} and len(failed) == 16
    assert "trained on 2 followers" in failed[0]["error"]
    ok = [r for r in sequential.records if r["status"] == "ok"]
    assert any(r["collided"] for r in ok) and len({r["n_steps"] for r in ok}) > 2  # early ends in the batches
    assert list(batched.trajectories) == list(sequential.trajectories) and len(sequential.trajectories) == 4
    for key, traj in sequential.trajectories.items():
        for field in dataclasses.fields(traj):
            a, b = getattr(batched.trajectories[key], field.name), getattr(traj, field.name)
            assert _identical(a, b), (key, field.name)
    assert batched.sweeps.keys() == sequential.sweeps.keys()
    assert list(sequential.sweeps["homogeneous"]) == names[:3]  # central cannot drive the 4-truck sweep
    assert list(sequential.sweeps["three"]) == names
    for sweep, by_policy in sequential.sweeps.items():
        assert list(batched.sweeps[sweep]) == list(by_policy)
        for name, response in by_policy.items():
            assert json.dumps(batched.sweeps[sweep][name].to_dict()) == json.dumps(response.to_dict()), (sweep, name)
    assert batched.errors == sequential.errors and len(sequential.errors) == 1
    for name in ("results.jsonl", "metrics.csv"):
        assert (tmp_path / "batched" / name).read_text() == (tmp_path / "sequential" / name).read_text(), name
    assert _without_run_fields(tmp_path / "batched" / "metrics.json") == _without_run_fields(
        tmp_path / "sequential" / "metrics.json")


def _observations(n_trucks: int, n_envs: int, steps: int) -> list[np.ndarray]:
    """Batched observations (n_envs, n_trucks - 1, 12) of heterogeneous platoons under random actions."""
    from platoon_gym.vector_env import PlatoonVectorEnv

    envs = PlatoonVectorEnv(n_envs, n_trucks=n_trucks, randomize={"tau": (0.4, 1.2)}, scenario="random")
    obs, _ = envs.reset(seed=0)
    rng, out = np.random.default_rng(0), [obs]
    for _ in range(steps):
        obs, *_ = envs.step(rng.uniform(-1, 1, envs.action_space.shape).astype(np.float32))
        out.append(obs)
    return out


@pytest.mark.parametrize("setup", ["local", "centralised"])
def test_env_by_env_predict_equals_each_env_alone(tmp_path, setup):
    """A learned policy on a batch of envs (EnvByEnv) gives every env exactly the actions that env gets on its own,
    although torch's matmul rounds differently with the number of rows in a call (shown here too)."""
    from stable_baselines3 import PPO

    from platoon_gym.train.policies import load_policy

    if setup == "local":
        policy = load_policy(str(ROOT / "pretrained" / "ppo_local_heterogeneous"), dt=0.1)
        lengths = (4, 6, 10)
    else:
        PPO("MlpPolicy", PlatoonEnv(n_trucks=4), n_steps=16, batch_size=16, seed=1, device="cpu").save(tmp_path / "c")
        policy = load_policy(str(tmp_path / "c.zip"), dt=0.1, trust=True)
        lengths = (4,)
    runner = batch_runner(policy)
    assert isinstance(runner, EnvByEnv) and runner._layers is not None  # the direct path, not the fallback
    whole_batch_differs = False
    for n_trucks in lengths:
        for obs in _observations(n_trucks, n_envs=37, steps=20):
            alone = np.stack([policy.predict(one)[0] for one in obs])
            np.testing.assert_array_equal(runner.predict(obs)[0], alone)
            whole_batch_differs |= not np.array_equal(policy.predict(obs)[0], alone)
    assert whole_batch_differs  # the reason for EnvByEnv: one call for the whole batch does not reproduce it
    np.testing.assert_array_equal(runner.predict(obs[0])[0], policy.predict(obs[0])[0])  # one env: the policy itself
    if setup == "centralised":
        with pytest.raises(ValueError, match="trained on 3 followers"):
            runner.predict(_observations(5, n_envs=2, steps=0)[0])


# --- the second process (train.jobs) ---------------------------------------------------------------


def _exit_unless_in(pid: int) -> str:
    """A job that kills the worker it runs in (never the test's own process)."""
    if os.getpid() != pid:
        os._exit(3)
    return "here"


def test_jobs_give_the_same_results_in_the_worker_and_here():
    from platoon_gym.train.jobs import Jobs

    with Jobs() as jobs:
        where = jobs.submit(os.getpid)
        if jobs.parallel:  # let the worker take it (a job not yet begun when its result is asked for runs here)
            where.future.result(timeout=120)
        assert (where.result() != os.getpid()) == jobs.parallel
        for wait_first in (False, True):  # taken by the worker or by this process: the same results
            value = jobs.submit(math.comb, 40, 20)
            failing = jobs.submit(int, "not a number")
            unpicklable = jobs.submit(len, (lambda: 0, 1))  # a lambda cannot go to the worker: it runs here
            local = jobs.submit(os.getpid, here=True)
            if wait_first:
                jobs.wait()
            assert value.result() == math.comb(40, 20) and unpicklable.result() == 2
            assert local.result() == os.getpid()
            with pytest.raises(ValueError, match="invalid literal for int.*'not a number'"):
                failing.result()
        # as_completed: every job once, this process's own and the worker's alike
        mixed = [jobs.submit(math.comb, 30, k, here=k % 2 == 0) for k in range(8)]
        assert sorted(job.result() for job in jobs.as_completed(mixed)) == sorted(math.comb(30, k) for k in range(8))
        # a worker that dies: its job, and every later one, runs here
        crashed = jobs.submit(_exit_unless_in, os.getpid())
        if jobs.parallel:
            from concurrent.futures import wait
            from concurrent.futures.process import BrokenProcessPool

            wait([crashed.future], timeout=120)
            assert isinstance(crashed.future.exception(), BrokenProcessPool)
        assert crashed.result() == "here" and jobs.submit(os.getpid).result() == os.getpid()
        assert not jobs.parallel
    with Jobs(processes=False) as jobs:
        assert not jobs.parallel and jobs.submit(os.getpid).result() == os.getpid()


def test_evaluation_without_the_worker_writes_the_same_files(tmp_path, monkeypatch):
    """The quick suite with a worker (figures, animations, the baselines' sweeps there) and without one:
    the same numbers, and the same figures and animations, byte for byte."""
    from platoon_gym.train import jobs as jobs_module

    with_worker = ev.evaluate(POLICIES, "quick", output=tmp_path / "worker", optimum=False)
    monkeypatch.setattr(jobs_module, "usable_cpus", lambda: 1)
    alone = ev.evaluate(POLICIES, "quick", output=tmp_path / "alone", optimum=False)
    assert _without_run_fields(tmp_path / "worker" / "metrics.json") == _without_run_fields(
        tmp_path / "alone" / "metrics.json")
    assert list(with_worker.files) == list(alone.files)
    for name, path in alone.files.items():
        if path.suffix in (".png", ".gif"):
            assert (tmp_path / "worker" / path.relative_to(tmp_path / "alone")).read_bytes() == path.read_bytes(), name


def test_batch_episode_metrics_equal_each_episodes_own():
    """The metrics of a batch, computed per episode length at once, against episode_metrics of every episode
    (early ends give several lengths); an episode with a non-finite signal is left to episode_metrics (None)."""
    from platoon_gym.batch_rollout import BatchRollout, batch_rollout

    cases = [suites.Case(s, o, "weak_followers", 4, seed) for s in ("emergency_brake", "thesis", "random")
             for o in ("descending_even_h0.3", "ascending") for seed in (0, 1)]
    result = batch_rollout(make_baseline("acc", dt=0.1), per_env_kwargs=[suites.case_env_kwargs(c, 0.1) for c in cases],
                           seeds=[c.seed for c in cases], n_trucks=4, dt=0.1, label="acc")
    assert len(set(result.lengths.tolist())) > 2
    for i, metrics in enumerate(batch_episode_metrics(result)):
        assert _same_episode(metrics, episode_metrics(result.episode(i))) and metrics["label"] == "acc", cases[i]
    broken = result.trajectory.acceleration.copy()
    broken[3, 5, 2] = np.nan
    spoilt = BatchRollout(dataclasses.replace(result.trajectory, acceleration=broken), result.lengths)
    metrics = batch_episode_metrics(spoilt)
    assert metrics[3] is None and all(m is not None for k, m in enumerate(metrics) if k != 3)
    with pytest.raises(ValueError, match="non-finite values of a"):
        episode_metrics(spoilt.episode(3))


def test_baselines_queued_before_the_learned_policies_load_match_the_final_plan(tmp_path):
    """The worker gets the baselines' batches, animations and sweeps before any learned policy loads. Here the
    learned policy comes first and is named "cacc" (so the baseline becomes "cacc#2": everything queued under
    its first name is queued again) and was trained on 5 trucks (the suite grows by a length: new batches);
    the run still equals the sequential one."""
    import shutil

    run = tmp_path / "run"
    shutil.copytree(ROOT / "pretrained" / "ppo_local_heterogeneous", run)
    config = (run / "config.yaml").read_text()
    assert "\nn_trucks: 4\n" in config and "\nname: ppo_local_heterogeneous\n" in config
    (run / "config.yaml").write_text(config.replace("\nn_trucks: 4\n", "\nn_trucks: 5\n")
                                     .replace("\nname: ppo_local_heterogeneous\n", "\nname: cacc\n"))
    suite = dataclasses.replace(suites.SUITES["quick"], n_trucks=(4,))
    specs = [str(run), "cacc", "static_feedback"]
    batched = ev.evaluate(specs, suite, output=tmp_path / "batched", optimum=False)
    ev.evaluate(specs, suite, output=tmp_path / "sequential", batched=False, optimum=False)
    assert list(batched.policies) == ["cacc", "cacc#2", "static_feedback"] and batched.suite.n_trucks == (4, 5)
    assert {r["n_trucks"] for r in batched.records} == {4, 5}
    assert _without_run_fields(tmp_path / "batched" / "metrics.json") == _without_run_fields(
        tmp_path / "sequential" / "metrics.json")
    for name in ("results.jsonl", "metrics.csv"):
        assert (tmp_path / "batched" / name).read_text() == (tmp_path / "sequential" / name).read_text(), name
    for gif in ("cacc", "cacc#2", "static_feedback"):  # each animation is its own policy's
        assert (tmp_path / "batched" / "gifs" / f"{gif}.gif").read_bytes() == (
            tmp_path / "sequential" / "gifs" / f"{gif}.gif").read_bytes()
    assert (tmp_path / "batched" / "gifs" / "cacc.gif").read_bytes() != (
        tmp_path / "batched" / "gifs" / "cacc#2.gif").read_bytes()


def test_report_pngs_have_the_pixels_savefig_gives(tmp_path):
    """report._save_png (the canvas drawn, Pillow writing) against matplotlib's savefig at the same dpi: the same
    pixels and dpi, for a constrained-layout figure and a fixed-layout time series."""
    from PIL import Image

    from platoon_gym.plotting import plot_string_gain, plot_time_series
    from platoon_gym.train import report

    omegas = np.geomspace(0.1, 5.0, 50)
    traj = rollout(PlatoonEnv(**suites.case_env_kwargs(suites.Case("hard_brake", "descending", "tight", 4, 0), 0.1)),
                   make_baseline("acc", dt=0.1), seed=0)
    for k, make in enumerate((lambda: plot_string_gain(omegas, {"1/(1+jw)": 1 / np.hypot(1, omegas)}, title="g"),
                              lambda: plot_time_series(traj, title="acc"))):
        ours, theirs = make(), make()
        report._save_png(ours, tmp_path / f"ours{k}.png")
        theirs.savefig(tmp_path / f"theirs{k}.png", dpi=report.DPI, format="png")
        a, b = Image.open(tmp_path / f"ours{k}.png"), Image.open(tmp_path / f"theirs{k}.png")
        assert a.info["dpi"] == b.info["dpi"] and np.array_equal(np.asarray(a), np.asarray(b)), k
