"""Evaluate policies (analytic baselines and saved SB3 models alike, through
one ``predict``) over a suite of scenarios x tau orderings x input limits x
platoon lengths x seeds, measure their string gains, and write a report.

    python -m platoon_gym.train.evaluate                                  # default suite, default policies
    python -m platoon_gym.train.evaluate --policies cacc acc pretrained/ppo --suite quick -o reports/quick
    python -m platoon_gym.train.evaluate --seeds 0 1 2 --n-trucks 4 12 --no-gif

Output folder: report.md, metrics.csv, metrics.json, results.jsonl (one line
per finished episode, written as its batch finishes, so an interrupted run
keeps what is done, and put in suite order when the run ends), figures/*.png
and optional gifs/*.gif (see :mod:`train.report`).
Ctrl-C stops the run and writes the report of what is done, flagged partial.

Batches: the cases that can share a batch (the same :data:`platoon_gym.config.ROW_SHARED`
settings, in practice the same length) run per policy as rows of
:func:`platoon_gym.batch_rollout.batch_rollout`, at most :data:`train.case_runs.MAX_BATCH_ROWS`
at a time, and every frequency sweep as batches too; a row equals the single
env's episode, so the numbers are those of one env per case (``batched=False``
runs it so). A second process (:mod:`train.jobs`) takes what needs no learned
model: the analytic baselines' batches, sweeps and animations, queued before
the learned policies load, and the figures, each queued once its data is there;
this process runs the learned policies' batches and takes back whatever the
worker has not begun when it is free.

``--ray`` runs all of that as Ray tasks (:mod:`train.ray_jobs`): each policy's
batch of each case group, its sweeps, the animations and the figures, on a
local Ray instance or, with ``--ray-address``, on a cluster; the report is the
same, number for number.

The suites (scenarios, orderings, limits, lengths, seeds, sweeps) are data in
:mod:`train.suites`; ``--suite beyond`` runs the neighbourhood of the case
beyond the analytic controllers (train/BEYOND_BASELINES.md).
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import os
import sys
import time
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

from platoon_gym.env import PlatoonEnv
from platoon_gym.frequency_response import FrequencyResponse, empirical_string_gain
from platoon_gym.train import report
from platoon_gym.train.atomic import signals_deferred
from platoon_gym.train.batch_runner import batch_runner
from platoon_gym.train.case_runs import batch_job, case_batches, error_record, run_case, sweep_group_responses, sweep_groups
from platoon_gym.train.jobs import Job, Jobs
from platoon_gym.train.policies import LearnedPolicy, load_policy
from platoon_gym.train.policy_specs import DEFAULT_BASELINES, default_policies, load_policies
from platoon_gym.train.ray_cluster import MissingExtraError, RayAddressError
from platoon_gym.train.ray_jobs import RayJobs
from platoon_gym.train.references import OPTIMUM, add_costs, optimum_records
from platoon_gym.train.report import json_safe
from platoon_gym.train.report_folder import check_report_folder, prepare_report_folder
from platoon_gym.train.run_folder import interrupt_on_signals, restore_signals
from platoon_gym.train.suites import SUITES, Case, Suite, Sweep, case_env_kwargs, get_suite, suite_cases


@dataclasses.dataclass
class Evaluation:
    """What a run produced (also what :func:`train.report.write_report` reads)."""

    suite_name: str
    suite: Suite
    policies: dict[str, Any]
    specs: list[str]
    records: list[dict[str, Any]]
    sweeps: dict[str, dict[str, FrequencyResponse]]  # sweep name -> policy -> response
    trajectories: dict[tuple[str, str], Any]  # (policy, case id) -> Trajectory, for figures
    n_cases: int
    partial: bool = False
    wall_time: float = 0.0
    command: str = ""
    files: dict[str, Path] = dataclasses.field(default_factory=dict)  # what the report wrote
    errors: list[str] = dataclasses.field(default_factory=list)  # sweeps / animations a policy could not run
    # report jobs queued during the run (train.jobs): ("timeseries", policy, case id) -> figure job,
    # "animations" -> {policy: animation job}; write_report waits for them
    pending: dict[Any, Any] = dataclasses.field(default_factory=dict)


def evaluate(
    policies: Sequence[str] | None = None,
    suite: str | Suite = "default",
    *,
    seeds: Sequence[int] | None = None,
    n_trucks: Sequence[int] | None = None,
    output: Path | str = "reports/evaluation",
    gifs: bool = True,
    progress: bool = False,
    on_episode: Callable[[dict[str, Any]], None] | None = None,
    command: str = "",
    trust_model_code: bool = False,
    batched: bool = True,
    overwrite: bool = False,
    optimum: bool = True,
    ray: bool = False,
    ray_address: str | None = None,
    ray_num_cpus: int | None = None,
) -> Evaluation:
    """Run the suite for every policy, write results.jsonl as it goes and the report at the end
    (also after Ctrl-C, flagged partial). ``on_episode(record)`` is called after each episode.
    ``trust_model_code``: also load model files that would run code (legacy pickles).
    ``optimum``: also the clairvoyant optimum of every case, and each episode's cost relative to it
    (:mod:`train.references`). ``overwrite``: replace the report in a non-empty ``output``
    (:mod:`train.report_folder`; without it such a folder is refused before anything runs).
    ``batched``: the cases and sweeps as batches, with the figures, the animations and the analytic
    baselines' sweeps in a second process meanwhile (:mod:`train.jobs`; the default), or one env per
    case and per frequency, one thing after another, as before batching (the same numbers, slower).
    ``ray`` (implied by ``ray_address``): every job the worker process would take, and the learned policies'
    batches and sweeps too, as a Ray task (:mod:`train.ray_jobs`): each policy's batch of each case group, its
    sweeps, animations and figures (drawn on the worker, written here), on a local Ray instance of
    ``ray_num_cpus`` CPUs (default: all) or on the cluster at ``ray_address`` (``HOST:PORT``,
    ``ray://HOST:PORT``, ``auto``; an unreachable one is a
    :class:`~platoon_gym.train.ray_cluster.RayAddressError` within 30 s). The same numbers as without Ray; an
    initialised Ray is used as it is."""
    ray = ray or ray_address is not None
    if ray and not batched:
        raise ValueError("ray: the Ray tasks run the batches; batched=False (one env per case, here) cannot use Ray")
    if ray_num_cpus is not None and not ray:
        raise ValueError("ray_num_cpus is the CPUs of a local Ray instance: give it with ray=True")
    if ray_num_cpus is not None and (isinstance(ray_num_cpus, bool) or not isinstance(ray_num_cpus, int)
                                     or ray_num_cpus < 1):
        raise ValueError(f"ray_num_cpus must be an integer >= 1, got {ray_num_cpus!r}")
    suite_obj = get_suite(suite, seeds, n_trucks)
    check_report_folder(output, overwrite)  # before any work: a refused folder costs nothing
    # the worker starts before any policy loads: it can then be forked (no torch in this process yet)
    with (RayJobs(ray_address, num_cpus=ray_num_cpus) if ray else Jobs(processes=batched)) as jobs:
        result = _evaluate(policies, suite, suite_obj, n_trucks, Path(output), gifs, progress, on_episode, command,
                           batched, jobs, trust_model_code, overwrite, optimum)
        jobs.close(terminate=result.partial)  # an interrupted run does not wait for the jobs still running
    return result


def _evaluate(policies: Sequence[str] | None, suite: str | Suite, suite_obj: Suite, n_trucks: Sequence[int] | None,
              out: Path, gifs: bool, progress: bool, on_episode: Callable[[dict[str, Any]], None] | None,
              command: str, batched: bool, jobs: Jobs | RayJobs, trust_model_code: bool, overwrite: bool,
              optimum: bool) -> Evaluation:
    from tqdm import tqdm

    suite_name = suite if isinstance(suite, str) else "custom"
    specs = list(policies) if policies is not None else default_policies()
    # the baselines' batches, animations and sweeps go to the worker before a learned policy loads (seconds of
    # torch), so that it runs them meanwhile
    early, early_batches = _queue_baselines_early(jobs, specs, suite_obj, gifs) if batched else ({}, {})
    loaded = load_policies(specs, suite_obj.dt, trust=trust_model_code)
    if n_trucks is None:  # evaluate learned policies on their trained length too
        trained = {int(n) for p in loaded.values() if (n := (getattr(p, "config", None) or {}).get("n_trucks"))}
        if trained - set(suite_obj.n_trucks):
            suite_obj = dataclasses.replace(suite_obj, n_trucks=tuple(sorted(set(suite_obj.n_trucks) | trained)))
    cases = suite_cases(suite_obj)
    plan = case_batches(cases, suite_obj.dt) if batched else None  # a bad case raises before anything is written
    prepare_report_folder(out, overwrite)  # only now: a run refused above leaves an earlier report as it was
    keep = set(suite_obj.figure_cases) | ({suite_obj.gif_case} if suite_obj.gif_case else set())
    result = Evaluation(suite_name, suite_obj, loaded, specs, [], {}, {}, len(cases), command=command)
    # suite order of the records (case-major, then policy), whatever order the batches finish in
    rows_of = [*loaded, OPTIMUM] if optimum else list(loaded)  # the optimum's row follows the policies'
    position = {(name, case.id): i * len(rows_of) + k for i, case in enumerate(cases) for k, name in enumerate(rows_of)}
    runners = {name: batch_runner(policy) for name, policy in loaded.items()}
    sweeps: dict[tuple[str, str], tuple[Job, int]] = {}  # (sweep, policy) -> (job of its group, index in it)
    if batched:
        # what needs no episode is queued before the episodes, so that the worker makes it meanwhile: the
        # animations (written by the report unless the run is cut short) and the analytic baselines' sweeps
        # (a learned policy's run here, where its model is, once the episodes are done); a baseline's were
        # queued before the learned policies loaded, unless its name turned out another (then again here)
        animations = {}
        for i, (name, policy) in enumerate(loaded.items()):
            queued = early.get(i)
            if queued is None or queued["name"] != name:
                queued = _queue_policy(jobs, name, runners[name], suite_obj, gifs,
                                       here=isinstance(policy, LearnedPolicy))
            if "animation" in queued:
                animations[name] = queued["animation"]
            for group, job in zip(sweep_groups(suite_obj.sweeps), queued["sweeps"]):
                sweeps.update({(sweep.name, name): (job, k) for k, sweep in enumerate(group)})
        if animations:
            result.pending["animations"] = animations
    n_sweep_runs = sum(len(s.omegas) for s in suite_obj.sweeps) * len(loaded)
    start = time.perf_counter()
    bar = tqdm(total=len(cases) * len(rows_of) + n_sweep_runs, disable=not progress, unit="run", dynamic_ncols=True)

    def collect(sweep: Sweep, name: str, job: Job, index: int | None = None) -> None:
        """The sweep's response from its job (``index``: its place in the group's list) or its error."""
        try:
            response = job.result() if index is None else job.result()[index]
            if isinstance(response, Exception):
                raise response
            result.sweeps.setdefault(sweep.name, {})[name] = response
        except Exception as exc:
            result.errors.append(f"{name}, sweep {sweep.name}: {type(exc).__name__}: {exc}")
        bar.update(len(sweep.omegas))

    try:
        with open(out / "results.jsonl", "w") as log:
            def done(record: dict[str, Any], traj: Any, case: Case) -> None:
                if traj is not None and case.id in keep:
                    result.trajectories[(record["policy"], case.id)] = traj
                    if case.id in suite_obj.figure_cases:  # drawn by the worker while the episodes go on
                        result.pending[("timeseries", record["policy"], case.id)] = report.submit_time_series(
                            jobs, out, record["policy"], case.id, traj)
                result.records.append(record)
                log.write(json.dumps(json_safe(record)) + "\n")
                bar.update()
                if on_episode is not None:
                    on_episode(record)

            if plan is not None:
                # batch-major, then policy (an interrupted run has every policy on the same first cases): the
                # analytic baselines' batches go to the worker, a learned policy's run here, where its model is
                batches = {}
                for shared, rows in plan:
                    batch = [cases[i] for i in rows]
                    for k, (name, runner) in enumerate(runners.items()):
                        job = early_batches.get((k, name, tuple(case.id for case in batch))) or jobs.submit(
                            batch_job, runner, name, batch, shared, suite_obj.dt, keep,
                            here=isinstance(loaded[name], LearnedPolicy))
                        batches[job] = (name, batch, shared)
                    if optimum:  # one QP per case, in the worker beside the episodes
                        batches[jobs.submit(optimum_records, batch, suite_obj.dt)] = (OPTIMUM, batch, shared)
                for job in jobs.as_completed(list(batches)):
                    name, batch, shared = batches[job]
                    bar.set_description(f"{name} {len(batch)} cases of {shared['n_trucks']} trucks")
                    for case, outcome in zip(batch, job.result()):
                        record, traj = outcome if name != OPTIMUM else (outcome, None)
                        done(record, traj, case)
                    log.flush()
                bar.set_description("sweeps")
                # the learned policies' here, and any the worker has not begun
                jobs.wait(list(dict.fromkeys(job for job, _ in sweeps.values())))
                for sweep in suite_obj.sweeps:
                    for name in loaded:
                        collect(sweep, name, *sweeps[(sweep.name, name)])
            else:
                for case in cases:
                    env = PlatoonEnv(**case_env_kwargs(case, suite_obj.dt))
                    for name, policy in loaded.items():
                        bar.set_description(f"{name} {case.id}")
                        try:
                            record, traj = run_case(case, policy, name, suite_obj.dt, env)
                        except KeyboardInterrupt:
                            raise
                        except Exception as exc:  # a policy that cannot drive this case (e.g. a fixed length)
                            record, traj = error_record(case, name, exc), None
                        done(record, traj, case)
                        log.flush()
                    if optimum:
                        done(optimum_records([case], suite_obj.dt)[0], None, case)
                for sweep in suite_obj.sweeps:
                    for name, policy in loaded.items():
                        bar.set_description(f"{name} sweep {sweep.name}")
                        # a callable env: one env per frequency and settle time
                        collect(sweep, name, jobs.submit(
                            empirical_string_gain, functools.partial(PlatoonEnv, **sweep.env), policy, sweep.omegas,
                            amplitude=sweep.amplitude, dt=suite_obj.dt, settle_time=sweep.settle_time,
                            n_periods=sweep.n_periods, max_settle_time=sweep.max_settle_time, label=name, here=True))
    except KeyboardInterrupt:
        result.partial = True
        print("\ninterrupted: writing the report of what is done so far", file=sys.stderr)
        jobs.stop_worker()  # its current batch is not needed; the report's figures would queue behind it
        # what is done is kept: the sweeps the worker finished (in suite order), none that would still run
        finished = {key for key, (job, _) in sweeps.items() if job.done}
        result.sweeps, result.errors = {}, []
        for sweep in suite_obj.sweeps:
            for name in loaded:
                if (sweep.name, name) in finished:
                    collect(sweep, name, *sweeps[(sweep.name, name)])
    finally:
        bar.close()
        try:
            with signals_deferred():  # an interrupt now (also the first) waits for the records to be complete
                add_costs(result.records)  # every line is written again: the costs are known only now
                lines = {(r["policy"], r["case"]): json.dumps(json_safe(r)) + "\n" for r in result.records}
                _in_suite_order(result, position, lines, out / "results.jsonl")
        except KeyboardInterrupt:  # delivered after the block: what ran is complete, the report follows
            result.partial = True
    result.wall_time = time.perf_counter() - start
    if progress:
        print("writing the report (tables, figures, animations) ...", file=sys.stderr)
    result.files = report.write_report(result, out, gifs=gifs and not result.partial, jobs=jobs)
    result.files["results.jsonl"] = out / "results.jsonl"
    return result


def _queue_policy(jobs: Jobs, name: str, runner: Any, suite: Suite, gifs: bool, here: bool) -> dict[str, Any]:
    """Queue one policy's animation (if the suite has one and gifs are wanted) and its sweeps, one job per
    sweep group: {"name": name, "animation": job, "sweeps": [job per group]}."""
    queued: dict[str, Any] = {"name": name, "sweeps": []}
    if gifs and suite.gif_case:
        queued["animation"] = report.submit_animations(jobs, suite, {name: runner}, here=here)[name]
    for group in sweep_groups(suite.sweeps):
        first = group[0]
        queued["sweeps"].append(jobs.submit(
            sweep_group_responses, [dict(sweep.env) for sweep in group], runner, first.omegas, amplitude=first.amplitude,
            dt=suite.dt, settle_time=first.settle_time, n_periods=first.n_periods,
            max_settle_time=first.max_settle_time, label=name, here=here))
    return queued


def _queue_baselines_early(jobs: Jobs, specs: Sequence[str], suite: Suite,
                           gifs: bool) -> tuple[dict[int, dict[str, Any]], dict[tuple, Job]]:
    """Queue for the worker what the analytic baselines among ``specs`` will run (they load at once), before
    the learned policies load: their batches of the suite's cases, then their animations and sweeps. Returns
    (spec index -> what :func:`_queue_policy` queued, (spec index, name, case ids) -> batch job). A baseline is
    named as load_policies will name it unless a learned policy before it takes the name, and a learned policy
    may add lengths to the suite (its own batches): the caller takes only what matches. A spec that does not
    load here, or a case that does not, is left to the run, which raises its error in its place."""
    from platoon_gym.baselines import parse_baseline_spec

    baselines, names = {}, set()
    for i, spec in enumerate(specs):
        try:
            if Path(str(spec)).exists() or parse_baseline_spec(spec) is None:
                continue
            policy = load_policy(spec, dt=suite.dt)
        except Exception:
            continue
        name = base = str(policy.name)
        k = 2
        while name in names:
            name, k = f"{base}#{k}", k + 1
        names.add(name)
        baselines[i] = (name, policy)
    batches: dict[tuple, Job] = {}
    try:
        cases = suite_cases(suite)
        plan = case_batches(cases, suite.dt)
    except Exception:
        plan = []
    keep = set(suite.figure_cases) | ({suite.gif_case} if suite.gif_case else set())
    for shared, rows in plan:  # batches first: the figures of their kept episodes wait for them
        batch = [cases[i] for i in rows]
        for i, (name, policy) in baselines.items():
            batches[(i, name, tuple(case.id for case in batch))] = jobs.submit(
                batch_job, policy, name, batch, shared, suite.dt, keep)
    queued = {i: _queue_policy(jobs, name, policy, suite, gifs, here=False) for i, (name, policy) in baselines.items()}
    return queued, batches


def _in_suite_order(result: Evaluation, position: dict[tuple[str, str], int], lines: dict[tuple[str, str], str],
                    path: Path) -> None:
    """Records, kept trajectories and results.jsonl in suite order (case-major, then policy: the order of
    one env per case), whatever order the batches finished in; results.jsonl is replaced whole, so an
    interrupt while it is written leaves the file as it was."""
    result.records.sort(key=lambda r: position[(r["policy"], r["case"])])
    result.trajectories = dict(sorted(result.trajectories.items(), key=lambda item: position[item[0]]))
    partial = path.with_name(path.name + ".partial")
    with open(partial, "w") as f:
        f.writelines(lines[(record["policy"], record["case"])] for record in result.records)
    os.replace(partial, path)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m platoon_gym.train.evaluate", description=__doc__.split("\n\n")[0])
    parser.add_argument("--policies", nargs="+", metavar="SPEC",
                        help="baseline names (cacc, cacc_v2v, static_feedback, acc; options as NAME:OPTION=VALUE, e.g. "
                             "static_feedback:margin=2) and/or trained run folders or "
                             f"model.zip files (default: {', '.join(DEFAULT_BASELINES)} plus every local policy under "
                             "pretrained/)")
    parser.add_argument("--suite", default="default", help=f"one of {', '.join(SUITES)} (default: %(default)s)")
    parser.add_argument("--seeds", nargs="+", type=int, help="override the suite's seeds")
    parser.add_argument("--n-trucks", nargs="+", type=int, help="override the suite's platoon lengths")
    parser.add_argument("-o", "--output", default=None, help="report folder (default: reports/<suite>)")
    parser.add_argument("--no-optimum", action="store_true",
                        help="skip the clairvoyant optimum of each case (and the cost / optimum column)")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace the report in a non-empty output folder (removes only the report's own files)")
    parser.add_argument("--no-gif", action="store_true", help="skip the animations")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--trust-model-code", action="store_true",
                        help="also load model files that run code when loaded (a bare SB3 zip, a vecnormalize.pkl): "
                             "only for files whose origin you trust")
    parser.add_argument("--ray", action="store_true",
                        help="the batches of the case groups, the sweeps, animations and figures as Ray tasks (needs "
                             "the ray extra), on a new local Ray instance unless --ray-address is given; the same "
                             "numbers")
    parser.add_argument("--ray-address", default=None, metavar="HOST:PORT",
                        help="run the tasks on the Ray cluster there (HOST:PORT, ray://HOST:PORT or auto; implies --ray)")
    parser.add_argument("--ray-num-cpus", type=int, default=None, metavar="N",
                        help="CPUs of the local Ray instance, so tasks at once (default: all)")
    return parser


def main(argv: Iterable[str] | None = None) -> int:
    args = build_parser().parse_args(None if argv is None else list(argv))
    output = args.output or f"reports/{args.suite}"
    command = "python -m platoon_gym.train.evaluate " + " ".join(sys.argv[1:] if argv is None else argv)
    # SIGTERM, and SIGINT also where a background job inherited it ignored, stop the run like Ctrl-C
    previous = interrupt_on_signals()
    try:
        result = evaluate(args.policies, args.suite, seeds=args.seeds, n_trucks=args.n_trucks, output=output,
                          gifs=not args.no_gif, progress=not args.no_progress and sys.stderr.isatty(),
                          trust_model_code=args.trust_model_code, overwrite=args.overwrite,
                          optimum=not args.no_optimum, ray=args.ray, ray_address=args.ray_address,
                          ray_num_cpus=args.ray_num_cpus, command=command)
    except (ValueError, RayAddressError, MissingExtraError) as exc:
        raise SystemExit(f"error: {exc}") from None
    except KeyboardInterrupt:  # before the first episode: nothing to report
        print("interrupted before any episode finished; no report written", file=sys.stderr)
        return 130
    finally:
        restore_signals(previous)
    failed = sum(r["status"] != "ok" for r in result.records)
    print(f"{len(result.records)} episodes of {result.n_cases * len(report.report_names(result))} in {result.wall_time:.0f} s"
          f"{' (PARTIAL: interrupted)' if result.partial else ''}{f', {failed} failed' if failed else ''}; "
          f"report: {Path(output) / 'report.md'}")
    return 130 if result.partial else 0


if __name__ == "__main__":
    raise SystemExit(main())

