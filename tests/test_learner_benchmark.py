"""The learner benchmark (train/learner_benchmark.py, train/learner_benchmark_table.py): the aggregation
against a hand-written metrics table with hand-computed means and standard deviations, the named errors of
its options, and a tiny end-to-end run that writes the table and reuses its finished run on a second call."""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np
import pytest

from platoon_gym.train import learner_benchmark as lb
from platoon_gym.train import learner_benchmark_table as bt
from platoon_gym.train import suites


def _record(policy: str, scenario: str, limits: str, n: int, *, rms: float = 0.0, peak: float = 0.0,
            cost: float | None = None, collided: bool = False) -> dict:
    return {"policy": policy, "case": f"{scenario}/homogeneous/{limits}/n{n}/s0", "scenario": scenario,
            "ordering": "homogeneous", "limits": limits, "n_trucks": n, "seed": 0, "status": "ok", "error": "",
            "spacing_error_rms_max": rms, "spacing_error_peak_max": peak, "collided": collided,
            "cost_over_optimum": cost}  # None: metrics.json's null, an undefined ratio


def _response(worst_pair_3: float) -> dict:
    """A 4-truck sweep response at two frequencies whose worst gain over pairs i >= 3 is ``worst_pair_3``;
    pair (1, 2) gets 1.5, which the verdict must ignore (it starts at pair 3)."""
    ratios = [[1.5, 0.5, worst_pair_3], [1.5, 0.4, None]]
    zeros = [[0.0] * 4, [0.0] * 4]
    return {"omegas": [0.5, 2.0], "pairs": [[1, 2], [2, 3], [3, 4]], "a_ratio": ratios, "u_ratio": [[1.5, 0.2, 0.3]] * 2,
            "a_amplitude": zeros, "u_amplitude": zeros, "a_phase": zeros, "u_phase": zeros, "settling": [0.0, 0.0],
            "saturation": [0.0, 0.0], "collided": [False, False], "tau": [1.0] * 4, "h": [0.5] * 4,
            "settle_time": [40.0, 40.0], "amplitude": 0.5, "dt": 0.1, "n_periods": 4, "settle_tolerance": 1e-3,
            "label": ""}


def _hand_written_report(folder: Path) -> None:
    """Three seeds of one learner (runs/a, runs/b, runs/c), the static feedback and the optimum."""
    rows = []
    learners = {"a": dict(rms=(0.1, 0.2), peaks=(0.5, 2.0), costs=(2.0, 4.0, 10.0), collisions=0, gain=0.99),
                "b": dict(rms=(0.2, 0.4), peaks=(1.0, 3.0), costs=(3.0, 5.0), collisions=1, gain=1.0005),
                "c": dict(rms=(0.3, 0.9), peaks=(4.0, 1.0), costs=(6.0,), collisions=2, gain=1.05)}
    for run, v in learners.items():
        name = f"ppo_local_HeterogeneousEgo-v1_1{'' if run == 'a' else '#' + str(ord(run) - ord('a') + 1)}"
        rows += [_record(name, "thesis", "unlimited", 4, rms=v["rms"][0], peak=v["peaks"][0]),
                 _record(name, "thesis", "unlimited", 10, rms=v["rms"][1], peak=v["peaks"][1]),
                 # unsaturated: left out of the cost median whatever its ratio
                 _record(name, "sinusoid", "unlimited", 4, cost=100.0)]
        rows += [_record(name, "hard_brake", "tight", 4, cost=c) for c in v["costs"]]
        rows += [_record(name, "hard_brake", "service", 4, collided=True) for _ in range(v["collisions"])]
    rows += [_record("static_feedback", "thesis", "unlimited", 4, rms=0.01, peak=0.2),
             _record("static_feedback", "hard_brake", "tight", 4, cost=5.0, peak=0.7),
             _record("optimum", "hard_brake", "tight", 4, cost=1.0, peak=0.1)]
    gains = {"homogeneous": {"ppo_local_HeterogeneousEgo-v1_1": _response(0.99),
                             "ppo_local_HeterogeneousEgo-v1_1#2": _response(1.0005),
                             "ppo_local_HeterogeneousEgo-v1_1#3": _response(1.05)}}
    meta = {"specs": ["static_feedback", "runs/a", "runs/b", "runs/c"],
            "policies": {"static_feedback": "...", "ppo_local_HeterogeneousEgo-v1_1": "...",
                         "ppo_local_HeterogeneousEgo-v1_1#2": "...", "ppo_local_HeterogeneousEgo-v1_1#3": "..."},
            "partial": False}
    (folder / "metrics.json").write_text(json.dumps({"meta": meta, "episodes": rows, "string_gain": gains}))


def test_aggregation_against_hand_computed_numbers(tmp_path):
    _hand_written_report(tmp_path)
    report = bt.read_report(tmp_path)
    names = report["names"]
    assert names["runs/c"] == "ppo_local_HeterogeneousEgo-v1_1#3"
    heads = [bt.headline(report["records"], report["string_gain"], names[f"runs/{k}"]) for k in "abc"]
    assert [h["cost"] for h in heads] == [4.0, 4.0, 6.0]  # medians of (2, 4, 10), (3, 5), (6)
    assert [h["collisions"] for h in heads] == [0, 1, 2]
    assert [h["stability"]["stable"] for h in heads] == [True, True, False]  # 1.0005 is within the 1e-3 tolerance
    s = bt.learner_summary(heads, [100.0, 110.0, 120.0])
    expected = {  # mean, sample std (ddof = 1), worked by hand
        "rms4": (0.2, 0.1), "rms10": (0.5, math.sqrt(0.13)), "peak": (3.0, 1.0),
        "cost": (14 / 3, math.sqrt(4 / 3)), "collisions": (1.0, 1.0), "wall": (110.0, 10.0)}
    got = {"rms4": s["rms"][4], "rms10": s["rms"][10], "peak": s["peak"], "cost": s["cost"],
           "collisions": s["collisions"], "wall": s["wall_time"]}
    for key, (mean, std) in expected.items():
        assert got[key][0] == pytest.approx(mean) and got[key][1] == pytest.approx(std), key
        assert got[key][2] == 3, key
    assert s["stable"] == (2, 3) and s["stable_per_sweep"] == {"homogeneous": 2} and s["episodes"] == 6
    reference = bt.headline(report["records"], report["string_gain"], "static_feedback")
    assert reference["rms"][4] == 0.01 and math.isnan(reference["rms"][10])  # no 10-truck thesis episode
    assert reference["cost"] == 5.0 and reference["stability"] is None
    lines, losers = bt.against_analytic({"ppo": s}, {"ppo": [4.0, 4.0, 6.0]}, {"static_feedback": reference})
    assert losers == [] and "beats it" in lines[0] and "2 of 3 seeds below" in lines[0]
    one = bt.learner_summary(heads[:1], [100.0])
    assert one["peak"][0] == 2.0 and math.isnan(one["peak"][1])  # one seed: no standard deviation
    assert bt.spread(one["peak"]) == "2"


@pytest.mark.parametrize("argv, words", [
    (["--algos", "a2c"], ["--algos", "ppo, sac, td3, dagger"]),
    (["--algos", "ppo", "ppo"], ["--algos", "once"]),
    (["--seeds", "-1"], ["--seeds", "[0, 4294967295]"]),
    (["--n-timesteps", "ppo=0"], ["--n-timesteps", "[1, "]),
    (["--n-timesteps", "ppo=many"], ["--n-timesteps", "[1, "]),
    (["--n-timesteps", "a2c=5"], ["--n-timesteps", "ppo, sac, td3"]),
    (["--n-timesteps", "ppo"], ["--n-timesteps", "ALGO=N"]),
    (["--n-timesteps", "dagger=5"], ["--n-timesteps", "time_budget_s"]),
    (["--env", "PlatoonGym/Thesis-v1"], ["--env", "PlatoonGym/HeterogeneousEgo-v1"]),
    (["--suite", "nope"], ["--suite", "quick"]),
    (["--baselines", "nope"], ["--baselines", "static_feedback"]),
    (["--output", "table.txt"], ["--output", ".md"]),
])
def test_bad_options_name_the_flag_and_what_it_allows(argv, words, tmp_path):
    runs = tmp_path / "runs"
    with pytest.raises(SystemExit) as info:
        lb.main([*argv, "--runs", str(runs)] + ([] if "--output" in argv else ["--output", str(tmp_path / "b.md")]))
    for word in words:
        assert word in str(info.value)
    assert not runs.exists()  # refused before anything was trained or written


TINY = suites.Suite(scenarios=("thesis",), orderings=("homogeneous",), limits=("unlimited", "tight"), n_trucks=(4,),
                    seeds=(0,), sweeps=(suites.Sweep("homogeneous", {"n_trucks": 4, "tau": 1.0, "h": 0.5, "u_max": 5.0},
                                                     (1.0,), settle_time=10.0, n_periods=2, max_settle_time=10.0),))


def test_end_to_end_writes_the_table_and_reuses_a_finished_run(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(suites.SUITES, "tiny", TINY)
    runs, output = tmp_path / "runs", tmp_path / "BENCHMARK.md"
    argv = ["--algos", "ppo", "--seeds", "0", "--n-timesteps", "ppo=256", "--suite", "tiny",
            "--baselines", "static_feedback", "--runs", str(runs), "--output", str(output)]
    assert lb.main(argv) == 0
    model = runs / "ppo_seed0" / "ppo" / "HeterogeneousEgo-v1_1" / "model.zip"
    assert model.is_file() and (runs / "report" / "metrics.json").is_file()
    text = output.read_text()
    rows = {line.split("|")[1].strip() for line in text.splitlines() if line.startswith("| ")}
    assert {"ppo", "ppo+safety_filter", "static_feedback", "optimum"} <= rows
    assert "256 steps" in text and "RMS e, thesis n4 [m]" in text and "ddof = 1" in text
    # no machine path (as tests/test_repo_hygiene.py matches one): paths are relative to the working folder
    assert not re.search(r"(?<![\w.-])" + re.escape(tmp_path.as_posix()), text)
    assert "python -m platoon_gym.train.learner_benchmark --algos ppo" in text
    first = capsys.readouterr().out
    assert "ppo seed 0: training (256 steps)" in first and "ppo seed 0: finished" in first
    stamp = model.stat().st_mtime_ns

    def no_training(*args, **kwargs):
        raise AssertionError("a finished run was trained again")

    monkeypatch.setattr("platoon_gym.train.train.train", no_training)
    assert lb.main(argv) == 0
    assert "ppo seed 0: reused" in capsys.readouterr().out
    assert model.stat().st_mtime_ns == stamp
    assert not (runs / "ppo_seed0" / "ppo" / "HeterogeneousEgo-v1_2").exists()
    assert np.isfinite(bt.headline(bt.read_report(runs / "report")["records"], {}, "static_feedback")["cost"])


def test_running_runs_are_left_alone_and_finished_dagger_runs_are_picked_up(tmp_path, monkeypatch):
    """The DAgger runs another process trains (status 'running') are not touched; one that finished early on its
    time budget, as train.imitation writes it, is reused."""
    def fake_run(algo: str, seed: int, group: str, status: str) -> Path:
        folder = lb.run_root(tmp_path, algo, seed) / group / "HeterogeneousEgo-v1_1"
        folder.mkdir(parents=True)
        (folder / "config.yaml").write_text(f"status: {status!r}\nwall_time_s: 900.0\nrounds: 5\n")
        (folder / "model.zip").write_bytes(b"")
        return folder

    def no_training(*args, **kwargs):
        raise AssertionError("trained")

    monkeypatch.setattr("platoon_gym.train.imitation.imitate", no_training)
    running = fake_run("dagger", 0, "dagger", "running")
    done = fake_run("dagger", 1, "dagger", "finished early: the time budget (1080 s) left no room for round 5")
    lines = []
    kwargs = dict(env_id=lb.DEFAULT_ENV, runs=tmp_path, budget=None, log=lines.append)
    assert "missing" in lb.ensure_run("dagger", 0, **kwargs) and "'running'" in lines[-1]
    assert sorted(p.name for p in running.parent.iterdir()) == ["HeterogeneousEgo-v1_1"]
    assert lb.ensure_run("dagger", 1, **kwargs)["run_dir"] == done and "reused" in lines[-1]
