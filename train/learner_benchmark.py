"""The learner benchmark, train/BENCHMARK.md: PPO, SAC and TD3 as pure policies with the YAML
defaults and the DAgger recipe (:mod:`platoon_gym.train.imitation`), several seeds each, beside the
analytic baselines, the MPCs and the clairvoyant optimum, in one evaluation report.

    python -m platoon_gym.train.learner_benchmark                     # the full generation
    python -m platoon_gym.train.learner_benchmark --algos ppo --seeds 0 --n-timesteps ppo=20000 \\
        --suite quick --runs runs/lb_quick --output runs/lb_quick/BENCHMARK.md  # a quick look

Runs. ``<runs>/<algo>_seed<k>/`` is the log folder handed to train.train (ppo, sac, td3) or
train.imitation (dagger), so a run folder is e.g. ``<runs>/dagger_seed0/dagger/HeterogeneousEgo-v1_1``.
A run whose config.yaml says it finished (DAgger's "finished early: the time budget ..." too) is
reused, never trained again, when it had the budget asked for: Ctrl-C stops the generation and keeps
every finished run, and the same command then goes on from there. A run whose status is "running"
belongs to another process (or was killed): it is left alone and the table says it is missing. An
interrupted run is left as it is and a new one is trained beside it.

Pure. The network's output is the command: no analytic residual, no deadzone. SAC's and TD3's YAML
entries are that already; PPO's HeterogeneousEgo-v1 entry learns a residual on the static feedback
with a deadzone, so it gets the pure ``policy_io`` and ``policy_kwargs`` its YAML comment gives
(:data:`PURE_HYPERPARAMS`); every other key is the YAML's. DAgger's recipe is pure by construction.

Evaluation. Every run, and each behind the safety filter (``safe:RUN``, reported as
``<name>+safety_filter``: no training, a few seconds each), with the default baselines
(:data:`platoon_gym.train.policy_specs.DEFAULT_BASELINES`: the analytic ones and both MPCs) and the
clairvoyant optimum, in one :func:`platoon_gym.train.evaluate.evaluate` run into ``<runs>/report/``
(replaced each time: the benchmark's own folder), without animations. The table is read back from
that report's metrics.json (:mod:`platoon_gym.train.learner_benchmark_table`).
"""

from __future__ import annotations

import argparse
import datetime as _dt
import os
import platform
import shlex
import sys
import time
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

from platoon_gym.train import atomic
from platoon_gym.train import evaluate as ev
from platoon_gym.train import policy_specs
from platoon_gym.train import learner_benchmark_table as bt
from platoon_gym.train.safe_yaml import read_yaml_mapping

COMMAND = "python -m platoon_gym.train.learner_benchmark"
RL_ALGOS = ("ppo", "sac", "td3")
DAGGER = "dagger"
ALGOS = (*RL_ALGOS, DAGGER)
DEFAULT_ENV = "PlatoonGym/HeterogeneousEgo-v1"
DEFAULT_SEEDS = (0, 1, 2)
DEFAULT_RUNS = "runs/learner_benchmark"
DEFAULT_OUTPUT = "train/BENCHMARK.md"
REPORT_FOLDER = "report"
#: training steps per RL run: the nine runs take about 15 min together on the shared 2-core machine. Measured
#: there with 1 torch thread while another training held the other core: PPO 5,300 steps/s, SAC 190 and TD3 310
#: once learning starts (1,000 steps; 1,250 and 900 before), so about 100 s a run
DEFAULT_TIMESTEPS = {"ppo": 500_000, "sac": 20_000, "td3": 30_000}
#: the pure policy of PPO's YAML comment (train/hyperparams/ppo.yml); SAC and TD3 are pure as they are
PURE_HYPERPARAMS: dict[str, dict[str, Any]] = {
    "ppo": {"policy_io": {"obs_scaling": "physical", "action": "physical", "action_scale": 4.0, "residual": None,
                          "deadzone": 0.0},
            "policy_kwargs": {"net_arch": [64, 64], "activation_fn": "tanh", "log_std_init": -1.5}},
    "sac": {}, "td3": {},
}
SEED_RANGE = (0, 2**32 - 1)


# --- options ------------------------------------------------------------------------------------


def parse_budgets(items: Sequence[str] | None) -> dict[str, int]:
    """``["ppo=100000", ...]`` -> {algo: steps}; a ValueError naming --n-timesteps and what it allows."""
    from platoon_gym.train.hyperparameter_types import MAX_STEPS

    out: dict[str, int] = {}
    for item in items or ():
        algo, equals, text = str(item).partition("=")
        if not equals:
            raise ValueError(f"--n-timesteps: expected ALGO=N (e.g. ppo=100000), got {item!r}")
        if algo == DAGGER:
            raise ValueError("--n-timesteps: dagger has no step budget (its recipe's time budget, "
                             "train/hyperparams/imitation.yml dagger.time_budget_s, sets it); allowed: "
                             + ", ".join(RL_ALGOS))
        if algo not in RL_ALGOS:
            raise ValueError(f"--n-timesteps: unknown algorithm {algo!r}; allowed: {', '.join(RL_ALGOS)}")
        if algo in out:
            raise ValueError(f"--n-timesteps: {algo} given twice")
        try:
            steps = int(text)
        except ValueError:
            steps = 0
        if not 1 <= steps <= MAX_STEPS:
            raise ValueError(f"--n-timesteps: {algo}'s N must be an integer in [1, {MAX_STEPS}], got {text!r}")
        out[algo] = steps
    return out


def check_options(*, algos: Sequence[str], seeds: Sequence[int], env_id: str, suite: str, baselines: Sequence[str],
                  output: str | Path, runs: str | Path) -> None:
    """A ValueError naming the flag and the values it allows, for the first option that is wrong."""
    import gymnasium as gym

    import platoon_gym  # noqa: F401  (registers the ids)
    from platoon_gym.baselines import BASELINE_NAMES, parse_baseline_spec
    from platoon_gym.train.envs import infer_setup
    from platoon_gym.train.suites import SUITES

    if not algos:
        raise ValueError(f"--algos: give at least one of {', '.join(ALGOS)}")
    for algo in algos:
        if algo not in ALGOS:
            raise ValueError(f"--algos: unknown algorithm {algo!r}; allowed: {', '.join(ALGOS)}")
    if len(set(algos)) != len(algos):
        raise ValueError(f"--algos: each algorithm once, got {' '.join(algos)}")
    if not seeds:
        raise ValueError(f"--seeds: give at least one integer in [{SEED_RANGE[0]}, {SEED_RANGE[1]}]")
    for seed in seeds:
        if isinstance(seed, bool) or not isinstance(seed, int) or not SEED_RANGE[0] <= seed <= SEED_RANGE[1]:
            raise ValueError(f"--seeds: every seed must be an integer in [{SEED_RANGE[0]}, {SEED_RANGE[1]}], "
                             f"got {seed!r}")
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"--seeds: each seed once, got {' '.join(map(str, seeds))}")
    local = sorted(k for k in gym.registry if k.startswith("PlatoonGym/") and infer_setup(k, {}) == "local")
    if env_id not in local:  # the suite's 10-truck platoons need a policy of one row, trained on an ego id
        raise ValueError(f"--env: {env_id!r} is not a registered id with a local (ego) set-up; allowed: "
                         f"{', '.join(local)}")
    if suite not in SUITES:
        raise ValueError(f"--suite: unknown suite {suite!r}; allowed: {', '.join(SUITES)}")
    for spec in baselines:
        try:
            known = parse_baseline_spec(spec) is not None
        except ValueError:
            known = False
        if not known:
            raise ValueError(f"--baselines: {spec!r} is not a baseline; allowed: {', '.join(BASELINE_NAMES)} "
                             "(options as NAME:OPTION=VALUE, e.g. mpc:layout=local)")
    if Path(output).suffix != ".md" or Path(output).is_dir():
        raise ValueError(f"--output: a Markdown file path ending in .md, got {str(output)!r}")
    if Path(runs).is_file():
        raise ValueError(f"--runs: a folder for the runs and the report, got the file {str(runs)!r}")


def pure_hyperparams(algo: str, env_id: str) -> tuple[dict[str, Any], str]:
    """(the run's hyperparameters, the YAML entry they come from), checked to be pure before anything trains."""
    from platoon_gym.train.hyperparameters import resolve_hyperparams
    from platoon_gym.train.policy_io import PolicyIO

    hyper, source = resolve_hyperparams(algo, env_id, None, PURE_HYPERPARAMS[algo])
    io = PolicyIO.from_config(hyper.get("policy_io"))
    if io.residual is not None or io.deadzone != 0.0:
        raise ValueError(f"{algo}: {source} still trains a residual ({io.residual}) or a deadzone ({io.deadzone}); "
                         "PURE_HYPERPARAMS must override it")
    return hyper, f"train/hyperparams/{algo}.yml [{source.entry}]"


def portable(path: str | Path) -> str:
    """``path`` relative to the working folder (the file and the progress lines name no machine path)."""
    return Path(os.path.relpath(path)).as_posix() if os.path.isabs(path) else Path(path).as_posix()


def portable_command(argv: Sequence[str]) -> str:
    """The command line as given, with absolute paths made relative to the working folder."""
    def one(arg: str) -> str:
        flag, equals, value = arg.partition("=")
        if equals and flag.startswith("--") and os.path.isabs(value):
            return f"{flag}={portable(value)}"
        return portable(arg) if os.path.isabs(arg) else arg

    return shlex.join([*COMMAND.split(), *map(one, argv)])


# --- runs ---------------------------------------------------------------------------------------


def run_root(runs: str | Path, algo: str, seed: int) -> Path:
    """The log folder of one (algo, seed): ``<runs>/<algo>_seed<seed>``."""
    return Path(runs) / f"{algo}_seed{seed}"


def run_folders(root: Path, algo: str, env_id: str) -> list[tuple[Path, dict[str, Any]]]:
    """(run folder, config.yaml) of every run of ``algo`` in the log folder ``root``, oldest index first."""
    group = root / (DAGGER if algo == DAGGER else algo)
    prefix = env_id.split("/")[-1] + "_"
    found = []
    for folder in group.glob(prefix + "*") if group.is_dir() else ():
        index = folder.name[len(prefix):]
        if index.isdigit() and (folder / "config.yaml").is_file():
            found.append((int(index), folder, read_yaml_mapping(folder / "config.yaml")))
    return [(folder, config) for _, folder, config in sorted(found, key=lambda item: item[0])]


def finished(config: Mapping[str, Any]) -> bool:
    """train.train writes "finished"; train.imitation also "finished early: the time budget ..."."""
    status = str(config.get("status", ""))
    return status == "finished" or status.startswith("finished early")


def ensure_run(algo: str, seed: int, *, env_id: str, runs: str | Path, budget: int | None,
               log: Callable[[str], None]) -> dict[str, Any]:
    """The run of (algo, seed): a finished one with this budget reused, else a new one trained; with
    ``missing`` instead of a folder where another process holds the run. Raises KeyboardInterrupt after
    saving an interrupted run."""
    root = run_root(runs, algo, seed)
    label = f"{algo} seed {seed}"
    folders = run_folders(root, algo, env_id)
    for folder, config in reversed(folders):
        same_budget = algo == DAGGER or config.get("n_timesteps") == budget
        if finished(config) and same_budget and (folder / "model.zip").is_file():
            log(f"{label}: reused {portable(folder)} ({config['status']}; {config.get('wall_time_s', '?')} s of training)")
            return {"algo": algo, "seed": seed, "run_dir": folder, "folder": portable(folder), "config": config}
    busy = [folder for folder, config in folders if config.get("status") == "running"]
    if busy:
        log(f"{label}: {portable(busy[-1])} says status 'running' (in training elsewhere, or killed): left alone; "
            "missing from the table (remove the folder if it was killed)")
        return {"algo": algo, "seed": seed, "missing": f"{portable(busy[-1])} is still 'running'"}
    what = "the DAgger recipe" if algo == DAGGER else f"{budget:,} steps"
    others = sum(finished(config) for _, config in folders)
    beside = f"; {others} finished run(s) of another budget left as they are" if others else ""
    log(f"{label}: training ({what}) into {portable(root)}{beside}")
    started = time.perf_counter()
    if algo == DAGGER:
        from platoon_gym.train.imitation import IMITATION_COMMAND, imitate

        folder = imitate(env_id, seed, root, verbose=0, command=[*IMITATION_COMMAND.split(), "--env", env_id,
                                                                  "--seed", str(seed), "-f", portable(root)])
    else:
        from platoon_gym.train.train import train

        folder = train(algo, env_id, budget, seed, None, root, hyperparams=PURE_HYPERPARAMS[algo])
    config = read_yaml_mapping(folder / "config.yaml")
    if not finished(config):
        log(f"{label}: {config.get('status')} ({portable(folder)}); every finished run is kept: the same command "
            "goes on from here")
        raise KeyboardInterrupt
    log(f"{label}: finished in {time.perf_counter() - started:.0f} s ({portable(folder)})")
    return {"algo": algo, "seed": seed, "run_dir": folder, "folder": portable(folder), "config": config}


# --- the benchmark ------------------------------------------------------------------------------


def machine() -> str:
    from platoon_gym.train.run_folder import versions

    v = versions()
    return (f"{os.cpu_count()} CPUs ({platform.system()} {platform.machine()}), 1 torch thread per run; Python "
            f"{v['python']}, platoon_gym {v['platoon_gym']}, torch {v['torch']}, stable-baselines3 "
            f"{v['stable_baselines3']}, gymnasium {v['gymnasium']}, numpy {v['numpy']}")


def run_benchmark(*, algos: Sequence[str] = ALGOS, seeds: Sequence[int] = DEFAULT_SEEDS,
                  runs: str | Path = DEFAULT_RUNS, budgets: Mapping[str, int] | None = None,
                  output: str | Path = DEFAULT_OUTPUT, env_id: str = DEFAULT_ENV, suite: str = "default",
                  baselines: Sequence[str] | None = None, safety_filter: bool = True, command: str = COMMAND,
                  progress: bool = False, log: Callable[[str], None] | None = None) -> Path:
    """Train or reuse every run, evaluate them in one report, write ``output`` (module docstring).
    Ctrl-C (KeyboardInterrupt) keeps every finished run and writes no table."""
    baselines = list(policy_specs.DEFAULT_BASELINES if baselines is None else baselines)
    check_options(algos=algos, seeds=seeds, env_id=env_id, suite=suite, baselines=baselines, output=output, runs=runs)
    steps = {**DEFAULT_TIMESTEPS, **dict(budgets or {})}
    started = time.perf_counter()
    log = log or (lambda text: print(f"[{time.perf_counter() - started:6.0f} s] {text}", flush=True))
    budget_rows, budget_text = [], {}
    for algo in algos:  # every YAML entry resolved and checked before the first run trains
        if algo == DAGGER:
            from platoon_gym.train.imitation_recipe import resolve_recipe

            recipe, source = resolve_recipe(env_id)
            budget_text[algo] = f"{float(recipe['dagger']['time_budget_s']):g} s time budget"
            budget_rows.append([algo, budget_text[algo] + " (the recipe's; as many rounds as it allows)",
                                source.replace("platoon_gym.train/", "train/") + ", pure by construction"])
        else:
            _, source = pure_hyperparams(algo, env_id)
            budget_text[algo] = f"{steps[algo]:,} steps"
            overrides = "; ".join(f"{key}: {value}" for key, value in PURE_HYPERPARAMS[algo].items())
            pure = f", overridden with {overrides} (pure, as the YAML's comment gives)" if overrides else \
                " as it is (pure already)"
            budget_rows.append([algo, budget_text[algo], source + pure])
    log(f"{len(algos) * len(seeds)} runs under {portable(runs)}; finished runs are reused, so Ctrl-C keeps every "
        "finished run and the same command goes on from there")
    done = [ensure_run(algo, seed, env_id=env_id, runs=runs, budget=steps.get(algo), log=log)
            for algo in algos for seed in seeds]
    trained = [r for r in done if "run_dir" in r]
    specs = [*baselines, *(str(r["run_dir"]) for r in trained)]
    specs += [policy_specs.SAFE_PREFIX + str(r["run_dir"]) for r in trained] if safety_filter else []
    report_dir = Path(runs) / REPORT_FOLDER
    log(f"evaluating {len(specs)} policies and the optimum on the {suite} suite into {portable(report_dir)}")
    result = ev.evaluate(specs, suite, output=report_dir, gifs=False, progress=progress, overwrite=True,
                         command=f"{command}   (train.evaluate's Python API)")
    if result.partial:
        log(f"evaluation interrupted: a partial report in {portable(report_dir)}, no table written")
        raise KeyboardInterrupt
    log(f"evaluated in {result.wall_time:.0f} s")
    report = bt.read_report(report_dir)
    t = bt.tables(done, report, algos=algos, baselines=baselines, budgets=budget_text, safety_filter=safety_filter)
    verdicts, losers = bt.against_analytic(t["summaries"], t["per_seed"], t["references"])
    missed = bt.missed_lines(done, report, t["summaries"], losers)
    from platoon_gym.train.references import SATURATED_LIMITS
    from platoon_gym.train.suites import get_suite

    suite_obj = get_suite(suite)
    how = bt.HOW_TO_READ.format(report=portable(report_dir), saturated=", ".join(SATURATED_LIMITS),
                                episodes=max((h["episodes"] for h in t["references"].values()), default=0),
                                sweeps=", ".join(s.name for s in suite_obj.sweeps) or "none",
                                limit=1.0 + bt.STRING_STABILITY_TOLERANCE)
    text = bt.render(command=command, date=_dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
                     machine=machine(), budgets=budget_rows, main_rows=t["main"], run_rows=t["per_run"],
                     lengths=t["lengths"], how_to_read=how, verdicts=verdicts, missed=missed)
    Path(output).parent.mkdir(parents=True, exist_ok=True)
    atomic.write_text(output, text)
    log(f"wrote {portable(output)}")
    return Path(output)


# --- command line -------------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog=COMMAND, description=__doc__.split("\n\n")[0],
                                     epilog=__doc__.split("\n\n", 2)[2], formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--algos", nargs="+", default=list(ALGOS), help=f"of {', '.join(ALGOS)} (default: all)")
    parser.add_argument("--seeds", nargs="+", type=int, default=list(DEFAULT_SEEDS), help="(default: 0 1 2)")
    parser.add_argument("--runs", default=DEFAULT_RUNS, help="the runs' and the report's folder (default: %(default)s)")
    parser.add_argument("--n-timesteps", nargs="+", metavar="ALGO=N", default=None,
                        help="training steps per RL algorithm (default: " +
                             ", ".join(f"{k}={v}" for k, v in DEFAULT_TIMESTEPS.items()) + ")")
    parser.add_argument("--output", default=DEFAULT_OUTPUT, help="the Markdown table (default: %(default)s)")
    parser.add_argument("--env", default=DEFAULT_ENV, help="the training id, local (default: %(default)s)")
    parser.add_argument("--suite", default="default", help="the evaluation suite of train.evaluate (default: "
                        "%(default)s; quick: a smoke run)")
    parser.add_argument("--baselines", nargs="*", default=None, metavar="SPEC",
                        help="the reference rows (default: the evaluation's, platoon_gym.train.policy_specs.DEFAULT_BASELINES)")
    parser.add_argument("--no-safety-filter", action="store_true", help="no <algo>+safety_filter rows")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(argv)
    from platoon_gym.train.run_folder import interrupt_on_signals, restore_signals

    previous = interrupt_on_signals()  # SIGTERM (and SIGINT in a background job) stop it like Ctrl-C
    try:
        run_benchmark(algos=args.algos, seeds=args.seeds, runs=args.runs, budgets=parse_budgets(args.n_timesteps),
                      output=args.output, env_id=args.env, suite=args.suite, baselines=args.baselines,
                      safety_filter=not args.no_safety_filter, command=portable_command(argv),
                      progress=sys.stderr.isatty())
    except ValueError as exc:
        raise SystemExit(f"error: {exc}") from None
    except KeyboardInterrupt:
        print(f"interrupted: every finished run under {portable(args.runs)} is kept; the same command goes on from "
              "there", file=sys.stderr)
        return 130
    finally:
        restore_signals(previous)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
