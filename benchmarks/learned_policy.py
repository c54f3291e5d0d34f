"""A policy against the targets of the pure learned local policy (docs/learned_policy.md):
the default suite's cases in batched rollouts, the string gains of a 10-truck sine sweep,
collisions with and without the safety filter, and inference time per control step.

    python -m benchmarks.learned_policy pretrained/dagger_mpc_local            # held-out seeds 10 11
    python -m benchmarks.learned_policy pretrained/dagger_mpc_local --seeds 0 1 --json out.json

Every policy runs the same cases: :func:`platoon_gym.train.suites.suite_cases` of the default
suite with ``--seeds`` (default 10 and 11: the suite draws each case's tau and random traffic
from its seed, and no training run here uses these seeds or the suite's cases), one batched
rollout per platoon length (:func:`platoon_gym.batch_rollout.batch_rollout`, row i equals
PlatoonEnv(**case_env_kwargs(case_i)) with the case's seed exactly). Per case: the sum of e^2
over the followers and the samples after each step (the reward's spacing term, unweighted),
the RMS and peak of the worst follower, collisions and the smallest gap. A colliding episode
stops at the collision, so its sum of e^2 covers fewer steps: collisions are counted beside it.

Cells: the report's safety matrix cells, ordering x input limits, each summing its scenarios,
lengths and seeds; the saturated cells are those of the limited levels (:data:`SATURATED`).
The analytic baselines, the MPCs and the optimum are computed once and cached in the output
folder (``--cache``), keyed by name and seeds.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from collections import defaultdict
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

import numpy as np

from platoon_gym.batch_rollout import batch_rollout
from platoon_gym.env import PlatoonEnv
from platoon_gym.frequency_response import empirical_string_gain
from platoon_gym.metrics import minimum_gap, spacing_error_peak, spacing_error_rms
from platoon_gym.train.suites import SWEEPS, Case, case_env_kwargs, get_suite, suite_cases

DT = 0.1
#: the default suite's limit levels that saturate (every level but 'unlimited')
SATURATED = ("service", "weak_followers", "tight")
ANALYTIC = ("static_feedback", "cacc", "acc")
MPCS = ("mpc_local", "mpc")
HELD_OUT_SEEDS = (10, 11)
#: the thesis case, the RMS target's case, at both lengths
THESIS_CASES = tuple(Case("thesis", "homogeneous", "unlimited", n, 0) for n in (4, 10))
TOLERANCE = 1e-3  # platoon_gym.metrics.string_stability's default


def ten_truck_sweeps() -> dict[str, dict[str, Any]]:
    """The default suite's sweep platoons at 10 trucks: homogeneous (tau 1 s), and tau rising
    evenly from 0.4 to 1.2 s (measured worst pair gains of a and u: static feedback 0.995 and
    0.999, the local MPC the same, the CACC 0.996 and 1.001)."""
    homogeneous = {**dict(SWEEPS[0].env), "n_trucks": 10}
    ascending = {**dict(SWEEPS[1].env), "n_trucks": 10, "tau": [float(t) for t in np.linspace(0.4, 1.2, 10)]}
    return {"homogeneous_n10": homogeneous, "ascending_n10": ascending}


def make_reference(name: str) -> Any:
    """A baseline of this benchmark by its label (the MPCs' labels name their layout)."""
    from platoon_gym.baselines import make_baseline

    if name == "mpc_local":
        return make_baseline("mpc", dt=DT, layout="local")
    return make_baseline(name, dt=DT)


# --- the cases --------------------------------------------------------------------------------


def cases(seeds: Sequence[int]) -> list[Case]:
    return suite_cases(get_suite("default", seeds=seeds))


def _record(case: Case, traj: Any) -> dict[str, Any]:
    e = np.asarray(traj.spacing_error)[1:, 1:]
    return {"case": case.id, "scenario": case.scenario, "ordering": case.ordering, "limits": case.limits,
            "n_trucks": case.n_trucks, "seed": case.seed, "sum_e2": float(np.sum(e**2)),
            "rms_max": float(np.max(spacing_error_rms(traj)[1:])), "peak_max": float(np.max(spacing_error_peak(traj)[1:])),
            "collided": bool(np.asarray(traj.terminated)), "min_gap": float(minimum_gap(traj)), "steps": int(traj.n_steps)}


def run_cases(policy: Any, case_list: Sequence[Case], dt: float = DT) -> list[dict[str, Any]]:
    """One record per case (module docstring), from one batched rollout per platoon length."""
    by_length: dict[int, list[Case]] = defaultdict(list)
    for case in case_list:
        by_length[case.n_trucks].append(case)
    records = {}
    for n, group in by_length.items():
        result = batch_rollout(policy, per_env_kwargs=[case_env_kwargs(c, dt) for c in group],
                               seeds=[c.seed for c in group], n_trucks=n, dt=dt)
        for i, case in enumerate(group):
            records[case.id] = _record(case, result.episode(i))
    return [records[c.id] for c in case_list]


def run_optimum(case_list: Sequence[Case], dt: float = DT) -> list[dict[str, Any]]:
    from platoon_gym.optimum import clairvoyant_optimum

    return [_record(c, clairvoyant_optimum(PlatoonEnv(**case_env_kwargs(c, dt)), seed=c.seed)) for c in case_list]


def cells(records: Iterable[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """ordering/limits -> summed e^2, collisions and episodes."""
    out: dict[str, dict[str, Any]] = {}
    for r in records:
        cell = out.setdefault(f"{r['ordering']}/{r['limits']}", {"sum_e2": 0.0, "collisions": 0, "episodes": 0,
                                                                  "limits": r["limits"]})
        cell["sum_e2"] += r["sum_e2"]
        cell["collisions"] += int(r["collided"])
        cell["episodes"] += 1
    return out


# --- string gains, collisions with the filter, inference time ---------------------------------


def sweep_verdict(policy: Any, dt: float = DT, names: Sequence[str] | None = None) -> dict[str, Any]:
    """Per 10-truck sweep: the worst follower pair (i >= 3) gain of a and of u, and the verdict."""
    out = {}
    for name, env in ten_truck_sweeps().items():
        if names is not None and name not in names:
            continue
        sweep = SWEEPS[0]
        response = empirical_string_gain(env, policy, sweep.omegas, amplitude=sweep.amplitude, dt=dt,
                                          settle_time=sweep.settle_time, n_periods=sweep.n_periods,
                                          max_settle_time=sweep.max_settle_time)
        worst_a, worst_u = np.nanmax(response.ratio("a")), np.nanmax(response.ratio("u"))
        out[name] = {"omegas": list(sweep.omegas), "worst_a": float(worst_a), "worst_u": float(worst_u),
                     "worst_a_per_omega": response.worst("a").tolist(), "worst_u_per_omega": response.worst("u").tolist(),
                     "stable": bool(max(worst_a, worst_u) <= 1 + TOLERANCE), "collided": bool(response.collided.any()),
                     "saturation": float(np.max(response.saturation))}
    return out


def filtered(policy: Any) -> Any:
    from platoon_gym.wrappers import SafePolicy

    return SafePolicy(policy, margin=0.0, dt=DT)


def step_time(make_policy: Callable[[], Any], n_trucks: int, n_platoons: int = 1, steps: int = 300) -> float:
    """Median seconds of one ``predict`` on the observation of ``n_platoons`` platoons of ``n_trucks``
    (hard_brake/random/tight, so that saturation and the MPC's soft constraint are in the sample)."""
    import gymnasium as gym

    env = gym.make_vec("PlatoonGym/Heterogeneous-v1", num_envs=n_platoons, n_trucks=n_trucks,
                       scenario_params={"depth": 6.0, "duration": 3.0, "start": 1.0})
    policy = make_policy()
    obs, _ = env.reset(seed=0)
    obs = obs.astype(np.float64)
    state, start, times = None, np.ones(n_platoons, bool), []
    for _ in range(steps):
        t0 = time.perf_counter()
        action, state = policy.predict(obs, state=state, episode_start=start, deterministic=True)
        times.append(time.perf_counter() - t0)
        start = np.zeros(n_platoons, bool)
        obs, _, term, trunc, _ = env.step(np.asarray(action, dtype=np.float32).reshape(n_platoons, -1))
        obs = obs.astype(np.float64)
        start = term | trunc
    env.close()
    return float(np.median(times[1:]))


# --- the target table ---------------------------------------------------------------------------


def cached(cache: dict[str, Any], key: str, compute: Callable[[], Any], path: Path | None) -> Any:
    if key not in cache:
        started = time.perf_counter()
        cache[key] = compute()
        print(f"  {key}: {time.perf_counter() - started:.0f} s", flush=True)
        if path is not None:
            path.write_text(json.dumps(cache))
    return cache[key]


def measure(spec: str, seeds: Sequence[int], cache_path: Path | None, sweeps: bool = True,
            timing: bool = True) -> dict[str, Any]:
    """Everything the targets need for the policy ``spec`` (a run folder) and the references."""
    from platoon_gym.train.policies import load_policy

    cache = json.loads(cache_path.read_text()) if cache_path is not None and cache_path.is_file() else {}
    tag = "seeds=" + ",".join(map(str, seeds))
    case_list = cases(seeds)
    policy = load_policy(spec, dt=DT)
    out: dict[str, Any] = {"policy": spec, "seeds": list(seeds), "episodes": len(case_list), "records": {}}
    for name in (*ANALYTIC, *MPCS):
        out["records"][name] = cached(cache, f"{name}/{tag}", lambda n=name: run_cases(make_reference(n), case_list),
                                      cache_path)
    out["records"]["optimum"] = cached(cache, f"optimum/{tag}", lambda: run_optimum(case_list), cache_path)
    out["records"]["policy"] = run_cases(policy, case_list)
    out["records"]["policy+filter"] = run_cases(filtered(policy), case_list)
    out["thesis"] = {c.id: run_cases(policy, [c])[0] for c in THESIS_CASES}
    out["thesis_references"] = cached(cache, "thesis", lambda: {name: {c.id: run_cases(make_reference(name), [c])[0]
                                                                       for c in THESIS_CASES}
                                                                for name in (*ANALYTIC, "mpc_local")}, cache_path)
    if sweeps:
        out["sweeps"] = sweep_verdict(policy)
        out["sweeps_references"] = cached(cache, "sweeps", lambda: {name: sweep_verdict(make_reference(name))
                                                                    for name in ("static_feedback", "cacc", "mpc_local")},
                                          cache_path)
    if timing:
        out["timing"] = {f"n{n}_x{k}": {"policy": step_time(lambda: load_policy(spec, dt=DT), n, k),
                                        "mpc_local": step_time(lambda: make_reference("mpc_local"), n, k, steps=100)}
                         for n, k in ((4, 1), (10, 1), (10, 64))}
    return out


def targets(m: dict[str, Any]) -> list[dict[str, Any]]:
    """One row per target: name, measured value, goal, met."""
    rows = []
    for case_id, r in m["thesis"].items():
        rows.append({"target": f"spacing RMS, {case_id}", "value": r["rms_max"], "goal": "<= 0.05 m",
                     "met": r["rms_max"] <= 0.05})
    if "sweeps" in m:
        s = m["sweeps"]["homogeneous_n10"]
        worst = max(s["worst_a"], s["worst_u"])
        rows.append({"target": "string stable, 10-truck homogeneous sine sweep (worst pair gain, a and u)",
                     "value": worst, "goal": f"<= {1 + TOLERANCE:g}", "met": bool(s["stable"])})
        s = m["sweeps"]["ascending_n10"]
        rows.append({"target": "string stable, 10-truck ascending-tau sine sweep (worst pair gain, a and u)",
                     "value": max(s["worst_a"], s["worst_u"]), "goal": f"<= {1 + TOLERANCE:g}", "met": bool(s["stable"])})
    mine = cells(m["records"]["policy"])
    analytic = {name: cells(m["records"][name]) for name in ANALYTIC}
    local = cells(m["records"]["mpc_local"])
    saturated = sorted(k for k, v in mine.items() if v["limits"] in SATURATED)
    worse_than_best = [(k, mine[k]["sum_e2"], min(analytic[n][k]["sum_e2"] for n in ANALYTIC)) for k in saturated]
    misses = [w for w in worse_than_best if w[1] >= w[2]]
    rows.append({"target": "saturated cells with sum e^2 below the best analytic baseline's",
                 "value": f"{len(saturated) - len(misses)}/{len(saturated)}", "goal": f"{len(saturated)}/{len(saturated)}",
                 "met": not misses, "misses": [f"{k}: {a:.3g} vs {b:.3g} m^2" for k, a, b in misses]})
    ratios = [(k, mine[k]["sum_e2"] / max(local[k]["sum_e2"], 1e-12)) for k in saturated]
    over = [r for r in ratios if r[1] > 3.0]
    rows.append({"target": "saturated cells within 3x of the local MPC's sum e^2",
                 "value": f"{len(saturated) - len(over)}/{len(saturated)} (worst {max(r[1] for r in ratios):.2f}x)",
                 "goal": f"{len(saturated)}/{len(saturated)}", "met": not over,
                 "misses": [f"{k}: {r:.2f}x" for k, r in over]})
    with_filter = sum(r["collided"] for r in m["records"]["policy+filter"])
    rows.append({"target": "collisions with the safety filter", "value": with_filter, "goal": 0, "met": with_filter == 0})
    without = sum(r["collided"] for r in m["records"]["policy"])
    rows.append({"target": "collisions without the filter (reported)", "value": f"{without}/{m['episodes']}",
                 "goal": "counted", "met": True})
    if "timing" in m:
        speedups = {k: v["mpc_local"] / v["policy"] for k, v in m["timing"].items()}
        rows.append({"target": "inference per control step vs the local MPC", "value": ", ".join(
            f"{k} {v:.0f}x" for k, v in speedups.items()), "goal": ">= 100x", "met": min(speedups.values()) >= 100})
    return rows


def summary(records: Sequence[dict[str, Any]], optimum: Sequence[dict[str, Any]]) -> dict[str, float]:
    """Means over the cases: RMS (worst follower), peak, sum e^2 over the optimum's, collisions."""
    total, best = sum(r["sum_e2"] for r in records), sum(r["sum_e2"] for r in optimum)
    return {"rms": float(np.mean([r["rms_max"] for r in records])), "peak": float(np.mean([r["peak_max"] for r in records])),
            "sum_e2": float(total), "e2_over_optimum": float(total / best) if best > 0 else math.nan,
            "collisions": int(sum(r["collided"] for r in records))}


def print_report(m: dict[str, Any]) -> None:
    rows = targets(m)
    print(f"\n{m['policy']} on the default suite, seeds {m['seeds']} ({m['episodes']} episodes)")
    for row in sorted(rows, key=lambda r: r["met"]):
        value = f"{row['value']:.4g}" if isinstance(row["value"], float) else row["value"]
        print(f"  [{'met ' if row['met'] else 'MISS'}] {row['target']}: {value} (goal {row['goal']})")
        for miss in row.get("misses", [])[:12]:
            print(f"         {miss}")
    print("\n  suite means: policy | RMS e worst [m] | peak [m] | sum e^2 / optimum | collisions")
    for name in ("policy", "policy+filter", *ANALYTIC, *MPCS, "optimum"):
        s = summary(m["records"][name], m["records"]["optimum"])
        print(f"  {name:16s} {s['rms']:.4f} {s['peak']:.3f} {s['e2_over_optimum']:.2f} {s['collisions']}")
    names = ("policy", *ANALYTIC, *MPCS, "optimum")
    all_cells = {name: cells(m["records"][name]) for name in names}
    print("\n  saturated cells, sum e^2 [m^2] (collisions): " + " | ".join(names))
    for key in sorted(all_cells["policy"]):
        if all_cells["policy"][key]["limits"] in SATURATED:
            print(f"  {key:40s} " + " ".join(f"{all_cells[n][key]['sum_e2']:9.3g}({all_cells[n][key]['collisions']})"
                                              for n in names))


def markdown(m: dict[str, Any]) -> str:
    """The target table (misses first), the suite means and the saturated cells, as Markdown."""
    lines = [f"Policy `{m['policy']}`, default suite, seeds {', '.join(map(str, m['seeds']))} ({m['episodes']} episodes).", "",
             "| target | measured | goal | met |", "|---|---|---|---|"]
    for row in sorted(targets(m), key=lambda r: r["met"]):
        value = f"{row['value']:.4g}" if isinstance(row["value"], float) else row["value"]
        misses = f" (misses: {'; '.join(row['misses'])})" if row.get("misses") else ""
        lines.append(f"| {row['target']} | {value}{misses} | {row['goal']} | {'yes' if row['met'] else '**no**'} |")
    lines += ["", "| controller | mean worst-follower RMS e [m] | mean peak e [m] | sum e^2 / optimum's | collisions |",
              "|---|---|---|---|---|"]
    for name in ("policy", "policy+filter", *ANALYTIC, *MPCS, "optimum"):
        s = summary(m["records"][name], m["records"]["optimum"])
        lines.append(f"| {name} | {s['rms']:.4f} | {s['peak']:.3f} | {s['e2_over_optimum']:.2f} | {s['collisions']} |")
    names = ("policy", *ANALYTIC, *MPCS, "optimum")
    all_cells = {name: cells(m["records"][name]) for name in names}
    lines += ["", "Saturated cells, sum of e^2 [m^2] (collisions):", "",
              "| cell | " + " | ".join(names) + " |", "|---" * (len(names) + 1) + "|"]
    for key in sorted(all_cells["policy"]):
        if all_cells["policy"][key]["limits"] in SATURATED:
            lines.append(f"| {key} | " + " | ".join(f"{all_cells[n][key]['sum_e2']:.3g} ({all_cells[n][key]['collisions']})"
                                                   for n in names) + " |")
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.learned_policy", description=__doc__.split("\n\n")[0])
    parser.add_argument("policy", help="a run folder or pretrained/<name>")
    parser.add_argument("--seeds", nargs="+", type=int, default=list(HELD_OUT_SEEDS))
    parser.add_argument("--cache", default="reports/learned_policy/references.json",
                        help="the references' results, computed once (default: %(default)s)")
    parser.add_argument("--json", default=None, help="write every measurement here")
    parser.add_argument("--markdown", default=None, help="write the tables as Markdown here")
    parser.add_argument("--no-sweeps", action="store_true")
    parser.add_argument("--no-timing", action="store_true")
    args = parser.parse_args(argv)
    import torch

    torch.set_num_threads(1)
    cache = Path(args.cache)
    cache.parent.mkdir(parents=True, exist_ok=True)
    m = measure(args.policy, args.seeds, cache, sweeps=not args.no_sweeps, timing=not args.no_timing)
    m["targets"] = targets(m)
    print_report(m)
    if args.json:
        Path(args.json).write_text(json.dumps(m, indent=1))
    if args.markdown:
        Path(args.markdown).write_text(markdown(m))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
