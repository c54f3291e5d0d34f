"""The numbers and the Markdown of train/BENCHMARK.md (:mod:`platoon_gym.train.learner_benchmark`).

Everything is read back from the evaluation report's ``metrics.json`` (:mod:`train.report`): its
episodes (one record per policy and case, with ``cost_over_optimum`` from :mod:`train.references`)
and its frequency sweeps. Per policy (:func:`headline`):

* spacing RMS [m]: the worst follower's RMS spacing error on the unsaturated thesis case
  (thesis / homogeneous / unlimited), one value per platoon length of the suite, the mean over the
  suite's seeds of that case (the case draws nothing, so the seeds agree);
* peak \\|e\\| [m]: the largest spacing error of any follower in any episode of the suite;
* cost / optimum: the median over the collision-free saturated episodes, as the report's section
  "Against the clairvoyant optimum" computes it (:func:`train.references.cost_ratio_rows`);
* collisions: colliding episodes of the suite;
* string stability: every sweep of the suite with its worst per-pair gain (pairs i >= 3, of a
  and of u) <= 1 + the metrics' tolerance.

Learners (:func:`learner_summary`) get the mean and the sample standard deviation (ddof = 1)
over their seeds; with one seed the standard deviation is undefined and left out.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from platoon_gym.frequency_response import FrequencyResponse
from platoon_gym.train.batch_metrics import STRING_STABILITY_TOLERANCE
from platoon_gym.train.policy_specs import SAFE_PREFIX
from platoon_gym.train.references import OPTIMUM, cost_ratio_rows

#: the analytic baselines a learner is compared with (the MPCs are references, not baselines)
ANALYTIC = ("cacc", "static_feedback", "acc")
#: the unsaturated thesis case: scenario, ordering, limits
THESIS_CASE = ("thesis", "homogeneous", "unlimited")


def read_report(report_dir: Path | str) -> dict[str, Any]:
    """The report's metrics.json: ``records``, ``string_gain`` (sweep -> policy -> response dict),
    ``names`` (each evaluated spec -> its row name; load_policies names them in spec order) and ``partial``."""
    data = json.loads((Path(report_dir) / "metrics.json").read_text())
    meta = data["meta"]
    # metrics.json writes NaN as null and infinities as "inf" / "-inf" (train.report.json_safe): back to floats,
    # as train.references reads them
    special = {None: math.nan, "inf": math.inf, "-inf": -math.inf}
    records = [{k: special[v] if isinstance(v, (str, type(None))) and v in special else v for k, v in r.items()}
               for r in data["episodes"]]
    return {"records": records, "string_gain": data.get("string_gain") or {},
            "names": dict(zip(meta["specs"], meta["policies"])), "partial": bool(meta.get("partial"))}


def _finite(value: Any) -> float:
    """A record's number as a float, NaN for null (metrics.json's NaN) or anything not a number."""
    try:
        return float(value)
    except (TypeError, ValueError):
        return math.nan


def thesis_lengths(records: Sequence[Mapping[str, Any]]) -> list[int]:
    """The platoon lengths at which the suite ran the unsaturated thesis case."""
    return sorted({int(r["n_trucks"]) for r in records
                   if (r.get("scenario"), r.get("ordering"), r.get("limits")) == THESIS_CASE})


def sweep_verdict(string_gain: Mapping[str, Mapping[str, Any]], name: str) -> dict[str, Any] | None:
    """``{"stable", "worst", "per_sweep": {sweep: (stable, worst gain)}}`` of ``name`` over every sweep it ran
    (stable: on all of them), or None where it ran none. A sweep without any defined gain (e.g. every run
    collided) has no verdict either way: it counts as not stable, with a NaN gain."""
    per_sweep = {}
    for sweep, by in string_gain.items():
        if name in by:
            r = FrequencyResponse.from_dict(by[name])
            gains = np.concatenate([r.worst("a"), r.worst("u")])
            worst = float(np.nanmax(gains)) if np.any(np.isfinite(gains)) else math.nan
            per_sweep[sweep] = (bool(worst <= 1.0 + STRING_STABILITY_TOLERANCE), worst)
    if not per_sweep:
        return None
    worst = [w for _, w in per_sweep.values()]
    return {"stable": all(stable for stable, _ in per_sweep.values()),
            "worst": math.nan if any(math.isnan(w) for w in worst) else max(worst), "per_sweep": per_sweep}


def headline(records: Sequence[Mapping[str, Any]], string_gain: Mapping[str, Any], name: str) -> dict[str, Any]:
    """The benchmark's numbers of the policy (or optimum) ``name`` (module docstring)."""
    mine = [r for r in records if r["policy"] == name]
    ok = [r for r in mine if r.get("status") == "ok"]
    rms = {}
    for n in thesis_lengths(records):
        values = [_finite(r["spacing_error_rms_max"]) for r in ok
                  if (r["scenario"], r["ordering"], r["limits"]) == THESIS_CASE and int(r["n_trucks"]) == n]
        rms[n] = float(np.mean(values)) if values else math.nan
    peaks = [_finite(r["spacing_error_peak_max"]) for r in ok]
    cost = cost_ratio_rows(records, [name])[0]["median"] if name != OPTIMUM else 1.0
    return {"rms": rms, "peak": float(np.nanmax(peaks)) if peaks else math.nan, "cost": float(cost),
            "collisions": sum(bool(r.get("collided")) for r in ok), "episodes": len(mine),
            "failed": len(mine) - len(ok), "stability": sweep_verdict(string_gain, name)}


def mean_std(values: Sequence[float]) -> tuple[float, float, int]:
    """(mean, sample standard deviation with ddof = 1, count) of the finite ``values``; NaN where undefined."""
    finite = np.asarray([v for v in values if math.isfinite(v)], dtype=float)
    mean = float(finite.mean()) if finite.size else math.nan
    std = float(finite.std(ddof=1)) if finite.size >= 2 else math.nan
    return mean, std, int(finite.size)


def learner_summary(headlines: Sequence[Mapping[str, Any]], wall_times: Sequence[float]) -> dict[str, Any]:
    """Mean and std over seeds of each number of :func:`headline`, the string-stability count, the wall time."""
    lengths = sorted({n for h in headlines for n in h["rms"]})
    verdicts = [h["stability"] for h in headlines if h["stability"] is not None]
    sweeps = list(dict.fromkeys(sweep for v in verdicts for sweep in v["per_sweep"]))
    return {"rms": {n: mean_std([h["rms"].get(n, math.nan) for h in headlines]) for n in lengths},
            "peak": mean_std([h["peak"] for h in headlines]), "cost": mean_std([h["cost"] for h in headlines]),
            "collisions": mean_std([float(h["collisions"]) for h in headlines]),
            "episodes": max((h["episodes"] for h in headlines), default=0),
            "failed": sum(h["failed"] for h in headlines),
            "stable": (sum(v["stable"] for v in verdicts), len(verdicts)),
            "stable_per_sweep": {sweep: sum(v["per_sweep"].get(sweep, (False,))[0] for v in verdicts)
                                 for sweep in sweeps},
            "worst_gain": mean_std([v["worst"] for v in verdicts]), "wall_time": mean_std(list(wall_times)),
            "seeds": len(headlines)}


def run_budget(algo: str, config: Mapping[str, Any]) -> str:
    """What a run trained: DAgger's rounds and labelled rows, an RL run's steps (whole rollouts: >= asked)."""
    if algo == "dagger":
        return f"{config.get('rounds', '?')} rounds, {config.get('rows', 0):,} rows"
    return f"{int(config.get('trained_timesteps', config.get('n_timesteps', 0))):,} steps"


def tables(runs: Sequence[Mapping[str, Any]], report: Mapping[str, Any], *, algos: Sequence[str],
           baselines: Sequence[str], budgets: Mapping[str, str], safety_filter: bool) -> dict[str, Any]:
    """The rows of BENCHMARK.md from the runs (:func:`platoon_gym.train.learner_benchmark.ensure_run`'s dicts) and
    the report (:func:`read_report`): the main table's, every run's, each learner's summary and per-seed costs,
    the references' headlines, the thesis case's lengths."""
    records, gains, names = report["records"], report["string_gain"], report["names"]
    lengths = thesis_lengths(records)
    main, per_run, summaries, per_seed = [], [], {}, {}
    variants = [("", "")] + ([(SAFE_PREFIX, "+safety_filter")] if safety_filter else [])
    for prefix, suffix in variants:
        for algo in algos:
            done = [r for r in runs if r["algo"] == algo and "run_dir" in r]
            if not done:
                continue
            heads = [headline(records, gains, names[prefix + str(r["run_dir"])]) for r in done]
            walls = [float(r["config"].get("wall_time_s", "nan")) for r in done]
            summary = learner_summary(heads, walls)
            summaries[algo + suffix], per_seed[algo + suffix] = summary, [h["cost"] for h in heads]
            runs_of = f"{len(done)}/{sum(r['algo'] == algo for r in runs)}"
            main.append(learner_cells(algo + suffix, runs_of, budgets[algo], summary, lengths, trained=not prefix))
            for r, h, wall in zip(done, heads, walls):
                verdict = h["stability"]
                gain = "no sweep" if verdict is None else number(verdict["worst"]) if math.isfinite(verdict["worst"]) \
                    else "undefined (not stable)"
                per_run.append([algo + suffix, str(r["seed"]), r["folder"], str(r["config"].get("status")),
                                run_budget(algo, r["config"]), number(wall, 4),
                                *(number(h["rms"].get(n, float("nan"))) for n in lengths), number(h["peak"]),
                                number(h["cost"]), f"{h['collisions']} of {h['episodes']}", gain])
    references = {}
    for spec in [*baselines, OPTIMUM]:
        name = names.get(spec, spec)
        if any(r["policy"] == name for r in records):
            references[name] = headline(records, gains, name)
            main.append(reference_cells(name, references[name], lengths))
    return {"main": main, "per_run": per_run, "summaries": summaries, "per_seed": per_seed,
            "references": references, "lengths": lengths}


def missed_lines(runs: Sequence[Mapping[str, Any]], report: Mapping[str, Any],
                 summaries: Mapping[str, Mapping[str, Any]], losers: Sequence[str]) -> list[str]:
    """What the table misses or the learners miss, stated plainly: runs without a finished folder, failed
    episodes, seeds that are not string stable, learners that do not beat the best analytic baseline."""
    missed = [f"{r['algo']} seed {r['seed']}: no finished run ({r['missing']})" for r in runs if "missing" in r]
    failed = sum(r.get("status") != "ok" for r in report["records"])
    missed += [f"{failed} episodes of the report failed (see its report.md)"] if failed else []
    for label, s in summaries.items():
        stable, swept = s["stable"]
        if swept and stable < swept:
            missed.append(f"{label}: string stable in {stable} of {swept} seeds")
    return missed + [f"{label} does not beat the best analytic baseline on the median cost / optimum"
                     for label in losers]


# --- Markdown -----------------------------------------------------------------------------------


def number(value: float, digits: int = 4) -> str:
    return "n/a" if not math.isfinite(value) else f"{value:.{digits}g}"


def spread(stats: tuple[float, float, int], digits: int = 4, unit: str = "") -> str:
    """``mean ± std`` (the std with 2 significant digits), or the mean alone where the std is undefined."""
    mean, std, n = stats
    if n == 0:
        return "n/a"
    text = number(mean, digits) + (f" ± {std:.0f}" if abs(std) >= 100 else f" ± {std:.2g}" if math.isfinite(std) else "")
    return text + unit


def _cell(text: str) -> str:
    return str(text).replace("|", "\\|")


def table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> list[str]:
    return ["| " + " | ".join(map(_cell, header)) + " |", "|" + "---|" * len(header),
            *("| " + " | ".join(map(_cell, row)) + " |" for row in rows)]


def headers(lengths: Sequence[int]) -> list[str]:
    return ["policy", "runs", "budget", *(f"RMS e, thesis n{n} [m]" for n in lengths), "peak |e| [m]",
            "median cost / optimum (saturated)", "collisions", "string stability", "training wall time"]


def learner_cells(label: str, runs: str, budget: str, s: Mapping[str, Any], lengths: Sequence[int],
                  trained: bool) -> list[str]:
    stable, swept = s["stable"]
    each = ", ".join(f"{sweep} {k}/{swept}" for sweep, k in s["stable_per_sweep"].items())
    verdict = f"{stable}/{swept} string stable ({each}; worst gain {spread(s['worst_gain'])})" if swept else "no sweep"
    wall = spread(s["wall_time"], 3, " s") if trained else "(the same runs)"
    return [label, runs, budget, *(spread(s["rms"].get(n, (math.nan, math.nan, 0))) for n in lengths),
            spread(s["peak"]), spread(s["cost"]), f"{spread(s['collisions'], 3)} of {s['episodes']}", verdict, wall]


def reference_cells(label: str, h: Mapping[str, Any], lengths: Sequence[int]) -> list[str]:
    v = h["stability"]
    each = "" if v is None else ", ".join(f"{sweep} {'yes' if ok else 'no'} ({number(gain)})"
                                          for sweep, (ok, gain) in v["per_sweep"].items())
    verdict = "no sweep" if v is None else f"{'string stable' if v['stable'] else 'not string stable'} ({each})"
    return [label, "-", "-", *(number(h["rms"].get(n, math.nan)) for n in lengths), number(h["peak"]),
            number(h["cost"]), f"{h['collisions']} of {h['episodes']}", verdict, "-"]


HOW_TO_READ = (
    "How to read: every row ran the same suite in one `train.evaluate` run (the report in `{report}`). "
    "Learner rows are the mean ± the sample standard deviation (ddof = 1) over their seeds; the analytic "
    "baselines, the MPCs and the optimum are deterministic and have one value. RMS e: the worst follower's RMS "
    "spacing error on the thesis case without saturation (lower is better; the thesis's analytic controllers are "
    "built for it). Peak |e|: the largest spacing error of any follower in any episode, colliding ones included "
    "(measured up to the collision). Cost / optimum: the episode cost (the env's reward without its collision term, "
    "summed and negated; the spacing error's square is its largest term) over the clairvoyant optimum's on the same "
    "case, median over the collision-free episodes with saturating limits ({saturated}); 1 is the best any "
    "controller can do. Collisions: colliding episodes of the suite's {episodes}. String stability: the suite's "
    "frequency sweeps ({sweeps}), stable when the worst per-pair gain of a and u (pairs i >= 3) is <= {limit:g} "
    "on every sweep; for learners, how many seeds are, in all and per sweep. Training wall time: `wall_time_s` of the run's config.yaml (training only, "
    "on this machine, shared with other work while it ran). `+safety_filter`: the same trained networks behind "
    "`platoon_gym.wrappers.SafePolicy` (no retraining)."
)


def against_analytic(summaries: Mapping[str, Mapping[str, Any]], per_seed: Mapping[str, Sequence[float]],
                     references: Mapping[str, Mapping[str, Any]]) -> tuple[list[str], list[str]]:
    """(one line per learner: does its mean median cost / optimum beat the best analytic baseline's?,
    the labels of those that do not); no comparison where no analytic baseline has a cost."""
    analytic = {n: references[n]["cost"] for n in ANALYTIC if n in references and math.isfinite(references[n]["cost"])}
    if not analytic:
        return ["- No analytic baseline has a cost / optimum in this run: no comparison."], []
    best = min(analytic, key=analytic.get)
    lines, losers = [], []
    for label, s in summaries.items():
        mean = s["cost"][0]
        below = sum(v < analytic[best] for v in per_seed[label] if math.isfinite(v))
        beats = math.isfinite(mean) and mean < analytic[best]
        losers += [] if beats else [label]
        if not math.isfinite(mean):
            lines.append(f"- {label}: **no cost / optimum** (no seed has a collision-free saturated episode), so it "
                         f"does not beat {best}'s {number(analytic[best])}.")
            continue
        lines.append(f"- {label}: {spread(s['cost'])} against {best}'s {number(analytic[best])}: "
                     f"{'beats it' if beats else '**does not beat it**'} on the mean ({below} of {s['seeds']} "
                     "seeds below).")
    return lines, losers


def render(*, command: str, date: str, machine: str, budgets: Sequence[Sequence[str]], main_rows: list[list[str]],
           run_rows: list[list[str]], lengths: Sequence[int], how_to_read: str, verdicts: Sequence[str],
           missed: Sequence[str]) -> str:
    """The whole of BENCHMARK.md."""
    lines = ["# Learner benchmark", "",
             "Pure learned local policies (the network's output is the command: no analytic residual, no deadzone) "
             "against the analytic baselines, the MPCs and the clairvoyant optimum, rl-baselines3-zoo benchmark "
             "style. Generated, not edited by hand:", "", "```bash", command, "```", "",
             f"Date: {date}. Machine: {machine}.", "", "## Budgets", "",
             *table(["algo", "budget", "hyperparameters"], budgets), "", "## Results", "",
             *table(headers(lengths), main_rows), "", how_to_read, "",
             "## Against the best analytic baseline (median cost / optimum, lower is better)", "", *verdicts, ""]
    lines += ["## Missed or missing", ""] + ([f"- {m}" for m in missed] or ["- Nothing: every run trained and "
                                                                          "evaluated."]) + [""]
    lines += ["## Every run", "",
              *table(["algo", "seed", "run folder", "status", "budget", "wall time [s]",
                      *(f"RMS e n{n} [m]" for n in lengths), "peak |e| [m]", "cost / optimum", "collisions",
                      "worst string gain"], run_rows), ""]
    return "\n".join(lines)
