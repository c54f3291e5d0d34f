"""Hyperparameter sweeps of :func:`platoon_gym.train.train.train` as Ray Tune trials.

    platoon-tune --algo ppo --env PlatoonGym/HeterogeneousEgo-v1 --search-space space.yml -n 200000 --seeds 0 1
    platoon-tune --search-space space.yml --num-samples 8 --asha --ray-address HEAD:6379 -f /shared/sweeps
    platoon-tune --resume sweeps/ppo_HeterogeneousEgo-v1_1      # after Ctrl-C, a crash or a lost node

The search space (:mod:`platoon_gym.train.search_space`) is a YAML mapping of
hyperparameter keys (those of train/hyperparams/<algo>.yml, validated like
them) to a value or a distribution::

    learning_rate: {loguniform: [1.0e-4, 1.0e-3]}
    n_steps: {choice: [256, 512]}
    policy_kwargs.net_arch: {choice: [[64, 64], [32, 32]]}   # one key of a mapping hyperparameter
    gamma: 0.995                                              # a constant
    seed: {grid: [0, 1, 2]}                                   # train's seed: every trial once per seed

Distributions: ``uniform``/``loguniform`` [low, high], ``randint`` [low, high)
(integers), ``choice`` [options...] (one drawn per sample), ``grid`` [values...]
(every value, times ``--num-samples``). Every value a trial can draw is checked
before Ray starts: an unknown key or distribution, or a value train would
refuse, is a :class:`SearchSpaceError` naming it.

Each trial trains in-process in a Ray worker with the defaults of the
hyperparameter file for the id, overridden by what it drew, and writes a run
folder exactly as ``platoon-train -f <trial folder>`` does:
``<experiment>/<trial>/<algo>/<EnvName>_1/``. Each row of its evaluations.csv
is reported to Tune as it is written (``timesteps``, ``mean_return``,
``collision_rate``, ...), with ``run_folder``, the run folder's path relative
to the experiment folder; ``summary.csv`` lists every trial at the end. ASHA
(``--asha``) stops the worst trials at ``--grace-steps`` and its rungs after,
on ``mean_return``; a stopped trial's training is interrupted as Ctrl-C
interrupts platoon-train (a last checkpoint, status "interrupted at step N",
``stopped_by_sweep`` in config.yaml), or, when Ray ends the worker first, left
as a killed run is: resumable from its newest checkpoint either way.

``--resume EXPERIMENT_DIR`` restores the experiment with Tune's
``Tuner.restore``: finished trials are kept as they are; a trial that was
running continues its run folder from its newest checkpoint (train's
``--resume``). The experiment folder holds Tune's pickled state: restore only
folders you trust.

On a cluster (``--ray-address``), ``-f`` must be a folder every node sees at the
same path (the trials write their run folders straight into it), and every node
needs platoon_gym installed.
"""

from __future__ import annotations

import argparse
import csv
import sys
import threading
from pathlib import Path
from typing import Any, Mapping, Sequence

import platoon_gym  # noqa: F401  (registers the ids)
from platoon_gym.train.cli import check_env_id, parse_env_kwargs
from platoon_gym.train.hyperparameters import check_algo, resolve_hyperparams
from platoon_gym.train.ray_cluster import MissingExtraError, RayAddressError, connect, import_ray
from platoon_gym.train.run_folder import EVAL_FIELDS, plain, read_eval_rows, truncate_eval_rows, write_config
from platoon_gym.train.safe_yaml import read_yaml_mapping
from platoon_gym.train.search_space import DISTRIBUTIONS, SearchSpaceError, distribution, overrides_of, read_search_space

__all__ = ["SearchSpaceError", "read_search_space", "resume", "run_trial", "sweep"]

#: the experiment's settings, written at its start and read back by --resume
SETTINGS_FILE = "platoon_tune.yaml"
SUMMARY_FILE = "summary.csv"
METRIC, MODE = "mean_return", "max"
#: seconds between two reads of a running trial's evaluations.csv
POLL_S = 1.0
TRIAL_PREFIX = "trial_"
#: seconds a stopped trial waits for its training thread to save its last checkpoint
STOP_WAIT_S = 120.0


def _tune() -> Any:
    return import_ray("platoon-tune", module="ray.tune")


def param_space(space: Mapping[str, Any]) -> dict[str, Any]:
    """Tune's param_space of a validated search space."""
    tune = _tune()
    out = {}
    for key, value in space.items():
        spec = distribution(key, value, "search space")
        out[key] = DISTRIBUTIONS[spec[0]][1](tune, spec[1]) if spec else value
    return out


# --- one trial ---------------------------------------------------------------------------------


def _run_folders(trial_dir: Path, algo: str) -> list[Path]:
    """The run folders train wrote into a trial's folder, oldest first."""
    base = trial_dir / algo
    found = [p for p in base.iterdir() if (p / "config.yaml").is_file()] if base.is_dir() else []
    return sorted(found, key=lambda p: int(p.name.rpartition("_")[2]) if p.name.rpartition("_")[2].isdigit() else 0)


def run_trial(config: dict[str, Any], settings: Mapping[str, Any]) -> None:
    """Tune's function trainable: train the drawn hyperparameters in this worker, report
    each evaluation as it is written; a run folder a previous attempt of this trial left
    unfinished is resumed from its newest checkpoint."""
    from ray import tune

    from platoon_gym.train.checkpoints import newest_checkpoint
    from platoon_gym.train.train import train

    # the trial's folder in the experiment folder itself, not tune's get_trial_dir(): that is a staging
    # folder of this Ray session, copied to the experiment now and then, and empty again after a restore
    trial_dir = Path(settings["experiment_dir"]) / f"{TRIAL_PREFIX}{tune.get_context().get_trial_id()}"
    trial_dir.mkdir(parents=True, exist_ok=True)
    algo, n_timesteps = settings["algo"], settings["n_timesteps"]
    defaults, _ = resolve_hyperparams(algo, settings["env_id"], settings["hyperparams_file"])
    overrides, seed = overrides_of(config, defaults)
    kwargs: dict[str, Any] = dict(eval_freq=settings["eval_freq"], eval_episodes=settings["eval_episodes"],
                                  threads=settings["threads"])
    previous = _run_folders(trial_dir, algo)
    last = previous[-1] if previous else None
    status = str(read_yaml_mapping(last / "config.yaml").get("status")) if last else ""
    checkpoint = newest_checkpoint(last) if last and status != "finished" else None
    done_steps = int(checkpoint.name.rpartition("_")[2]) if checkpoint else 0
    if last is not None and (status == "finished" or (checkpoint and done_steps >= n_timesteps)):
        job = None  # trained to the end before the interruption: only its results are left to report
    elif checkpoint is not None:
        truncate_eval_rows(last / "evaluations.csv", done_steps)  # as train's resume will: no row is reported twice
        job = dict(algo=algo, env_id=settings["env_id"], n_timesteps=n_timesteps - done_steps, resume=last, **kwargs)
    else:
        job = dict(algo=algo, env_id=settings["env_id"], n_timesteps=n_timesteps,
                   seed=settings["seed"] if seed is None else seed, env_kwargs=settings["env_kwargs"],
                   log_folder=trial_dir, hyperparams=overrides, hyperparams_file=settings["hyperparams_file"], **kwargs)
    errors: list[BaseException] = []

    def work() -> None:
        try:
            train(**job)
        except BaseException as exc:  # noqa: BLE001 - raised again in the trial's own thread
            errors.append(exc)

    worker = threading.Thread(target=work, name="platoon-train", daemon=True)
    if job is not None:
        worker.start()
    def watched() -> Path | None:
        if job is None or "resume" in job:
            return last
        new = [p for p in _run_folders(trial_dir, algo) if p not in previous]
        return new[-1] if new else None

    reported = -1
    while True:
        finished = not worker.is_alive()  # before reading: a row written after this is read in the next round
        run_dir = watched()
        for row in read_eval_rows(run_dir / "evaluations.csv") if run_dir is not None else []:
            if int(row["timesteps"]) > reported:
                reported = int(row["timesteps"])
                try:
                    tune.report({**{k: float(row[k]) for k in EVAL_FIELDS}, "timesteps": reported,
                                 "run_folder": run_dir.relative_to(trial_dir.parent).as_posix()})
                except BaseException:  # Tune stops the trial (ASHA: SystemExit out of report)
                    if reported < n_timesteps:
                        _stop_training(worker, run_dir)
                    else:  # the last evaluation: the run is writing its metrics.json; let it end
                        worker.join()
                    raise
        if finished:
            break
        worker.join(POLL_S)
    if errors:
        raise errors[0]
    if reported < 0 and run_dir is not None:  # evaluation off: one report, so the trial has a result and a run folder
        tune.report({"timesteps": int(read_yaml_mapping(run_dir / "config.yaml").get("trained_timesteps", 0)),
                     "run_folder": run_dir.relative_to(trial_dir.parent).as_posix()})


def _stop_training(worker: threading.Thread, run_dir: Path) -> None:
    """Stop the training thread as Ctrl-C stops platoon-train (a last checkpoint, status
    'interrupted at step N'), and note why in config.yaml. Without this, a trial Tune
    stopped would go on training in its worker, on CPUs Tune has handed to the next trial."""
    import ctypes

    if worker.ident is not None and worker.is_alive():
        ctypes.pythonapi.PyThreadState_SetAsyncExc(ctypes.c_ulong(worker.ident), ctypes.py_object(KeyboardInterrupt))
        worker.join(STOP_WAIT_S)
    config_path = run_dir / "config.yaml"
    if config_path.is_file() and not worker.is_alive():
        config = read_yaml_mapping(config_path)
        config["stopped_by_sweep"] = f"Tune stopped the trial (early stopping) at step {config.get('trained_timesteps')}"
        write_config(run_dir, config)


# --- the experiment ----------------------------------------------------------------------------


def trial_folder_name(trial: Any) -> str:
    """A trial's folder in the experiment: short and fixed (Tune's default name holds every drawn value)."""
    return f"{TRIAL_PREFIX}{trial.trial_id}"


def _trainable(settings: Mapping[str, Any]) -> Any:
    tune = _tune()
    # a trial takes as many CPUs as torch threads it trains with: the sweep never oversubscribes a node
    return tune.with_resources(tune.with_parameters(run_trial, settings=dict(settings)), {"cpu": settings["threads"]})


def _next_name(log_folder: Path, algo: str, env_id: str) -> str:
    stem = f"{algo}_{env_id.split('/')[-1]}_"
    taken = [int(p.name[len(stem):]) for p in log_folder.glob(f"{stem}*") if p.name[len(stem):].isdigit()]
    return f"{stem}{max(taken, default=0) + 1}"


def sweep(search_space: str | Path | Mapping[str, Any], *, algo: str = "ppo",
          env_id: str = "PlatoonGym/HeterogeneousEgo-v1", n_timesteps: int | None = None,
          seeds: Sequence[int] | None = None, num_samples: int = 1, env_kwargs: Mapping[str, Any] | None = None,
          hyperparams_file: str | Path | None = None, log_folder: str | Path = "runs/tune", name: str | None = None,
          ray_address: str | None = None, num_cpus: int | None = None, max_concurrent: int | None = None,
          asha: bool = False, grace_steps: int | None = None, eval_freq: int = 10_000, eval_episodes: int = 5,
          threads: int = 1, verbose: int = 1) -> tuple[Path, dict[str, str]]:
    """Run a sweep (see the module docstring); returns (experiment folder, {trial id: Tune's status})."""
    _tune()  # a missing extra is the first thing to say
    check_algo(algo)
    try:
        check_env_id(env_id)
    except SystemExit as exc:
        raise ValueError(str(exc)) from None
    conf = str(Path(hyperparams_file).resolve()) if hyperparams_file is not None else None
    space = dict(read_search_space(search_space, algo, env_id, conf))
    if seeds:
        if "seed" in space:
            raise SearchSpaceError("give the seeds either in the search space (seed: ...) or with --seeds, not both")
        space["seed"] = {"grid": [int(s) for s in seeds]}
        read_search_space({"seed": space["seed"]}, algo, env_id, conf)
    defaults, _ = resolve_hyperparams(algo, env_id, conf)
    n_timesteps = n_timesteps if n_timesteps is not None else defaults.get("n_timesteps")
    if isinstance(n_timesteps, bool) or not isinstance(n_timesteps, int) or n_timesteps < 1:
        raise ValueError(f"n_timesteps: give -n/--n-timesteps, an integer >= 1 (got {n_timesteps!r})")
    for label, value, low in (("num_samples", num_samples, 1), ("threads", threads, 1),
                              ("max_concurrent", max_concurrent, 1), ("grace_steps", grace_steps, 1)):
        if value is not None and (isinstance(value, bool) or not isinstance(value, int) or value < low):
            raise ValueError(f"{label} must be an integer >= {low}, got {value!r}")
    log_folder = Path(log_folder).resolve()
    name = name or _next_name(log_folder, algo, env_id)
    experiment_dir = log_folder / name
    if experiment_dir.exists():
        raise FileExistsError(f"{experiment_dir} exists; continue it with --resume {experiment_dir}, or pass another --name")
    settings = {"experiment_dir": str(experiment_dir), "algo": algo, "env_id": env_id, "n_timesteps": n_timesteps,
                "seed": 0, "env_kwargs": plain(dict(env_kwargs or {})), "hyperparams_file": conf, "search_space": plain(space),
                "num_samples": num_samples, "max_concurrent": max_concurrent,
                "asha": {"grace_steps": grace_steps or min(2 * max(eval_freq, 1), n_timesteps)} if asha else None,
                "eval_freq": eval_freq, "eval_episodes": eval_episodes, "threads": threads}
    if asha and (eval_freq <= 0 or eval_episodes <= 0):
        raise ValueError("--asha stops trials on their evaluations: it needs --eval-freq and --eval-episodes > 0")
    connect(ray_address, num_cpus=num_cpus, feature="platoon-tune")
    tune = _tune()
    experiment_dir.mkdir(parents=True)
    _write_settings(experiment_dir, settings)
    scheduler = None
    if asha:
        from ray.tune.schedulers import ASHAScheduler

        scheduler = ASHAScheduler(time_attr="timesteps", max_t=n_timesteps,
                                  grace_period=settings["asha"]["grace_steps"], reduction_factor=3)
    tuner = tune.Tuner(
        _trainable(settings), param_space=param_space(space),
        tune_config=tune.TuneConfig(metric=METRIC, mode=MODE, num_samples=num_samples, scheduler=scheduler,
                                    max_concurrent_trials=max_concurrent, trial_dirname_creator=trial_folder_name),
        run_config=tune.RunConfig(name=name, storage_path=str(log_folder), verbose=verbose))
    return experiment_dir, _finish(experiment_dir, tuner.fit())


def _write_settings(experiment_dir: Path, settings: Mapping[str, Any]) -> None:
    import yaml

    from platoon_gym.train import atomic

    atomic.write_text(experiment_dir / SETTINGS_FILE, yaml.safe_dump(plain(dict(settings)), sort_keys=False))


def resume(experiment_dir: str | Path, *, ray_address: str | None = None,
           num_cpus: int | None = None) -> tuple[Path, dict[str, str]]:
    """Continue an interrupted sweep (Tune's ``Tuner.restore``): finished trials stay as they are,
    unfinished ones continue (their run folders from the newest checkpoint), errored ones run again."""
    _tune()
    experiment_dir = Path(experiment_dir).resolve()
    if not (experiment_dir / SETTINGS_FILE).is_file():
        raise FileNotFoundError(f"--resume {experiment_dir}: not a platoon-tune experiment (no {SETTINGS_FILE})")
    settings = {**read_yaml_mapping(experiment_dir / SETTINGS_FILE), "experiment_dir": str(experiment_dir)}  # moved?
    connect(ray_address, num_cpus=num_cpus, feature="platoon-tune")
    tune = _tune()
    if not tune.Tuner.can_restore(str(experiment_dir)):
        raise FileNotFoundError(f"--resume {experiment_dir}: Tune saved no experiment state there yet "
                                "(interrupted before its first trial started?); start the sweep again")
    tuner = tune.Tuner.restore(str(experiment_dir), trainable=_trainable(settings), resume_unfinished=True,
                               restart_errored=True)
    return experiment_dir, _finish(experiment_dir, tuner.fit())


def trial_statuses(experiment_dir: Path) -> dict[str, str]:
    """Trial id -> status as Tune saved it (TERMINATED, ERROR, PENDING, ...). After an
    interruption this is the truth: the ResultGrid that ``fit`` returns then has the
    interrupted trials TERMINATED too (Tune stops them after saving its state)."""
    analysis = _tune().ExperimentAnalysis(str(experiment_dir))
    return {trial.trial_id: trial.status for trial in analysis.trials}


def _finish(experiment_dir: Path, grid: Any) -> dict[str, str]:
    """Write summary.csv: one row per trial (its folder, status, run folder, drawn values,
    last evaluation); returns the trials' statuses (:func:`trial_statuses`)."""
    statuses = trial_statuses(experiment_dir)
    rows = []
    for result in grid:
        metrics = result.metrics or {}
        run_folder = metrics.get("run_folder", "")
        run_status = ""
        if run_folder and (experiment_dir / run_folder / "config.yaml").is_file():
            run_status = read_yaml_mapping(experiment_dir / run_folder / "config.yaml").get("status", "")
        trial_id = Path(result.path).name.removeprefix(TRIAL_PREFIX)
        rows.append({"trial": Path(result.path).name, "status": statuses.get(trial_id, "UNKNOWN"),
                     "error": type(result.error).__name__ if result.error else "",
                     "run_folder": run_folder, "run_status": run_status,
                     **{f"config/{k}": v for k, v in (result.config or {}).items()},
                     **{k: metrics.get(k, "") for k in ("timesteps", *EVAL_FIELDS[1:])}})
    fields = list(dict.fromkeys(k for row in rows for k in row))
    with open(experiment_dir / SUMMARY_FILE, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=fields)
        writer.writeheader()
        writer.writerows(rows)
    return statuses


# --- command line ------------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="platoon-tune", description=__doc__.split("\n\n")[0],
                                     epilog=__doc__.split("\n\n", 1)[1], formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--algo", default="ppo", help="ppo, sac or td3 (default: %(default)s)")
    parser.add_argument("--env", default="PlatoonGym/HeterogeneousEgo-v1", help="registered platoon id (default: %(default)s)")
    parser.add_argument("--search-space", metavar="FILE.yml", help="hyperparameter key -> value or distribution")
    parser.add_argument("-n", "--n-timesteps", type=int, default=None, help="steps per trial (default: the hyperparameters' n_timesteps)")
    parser.add_argument("--num-samples", type=int, default=1, help="draws of the search space (times every grid value)")
    parser.add_argument("--seeds", type=int, nargs="*", default=None, help="every sample once per seed (default: seed 0)")
    parser.add_argument("--env-kwargs", nargs="*", metavar="KEY:VALUE", help="env overrides, as platoon-train's")
    parser.add_argument("-conf", "--conf-file", default=None, help="hyperparameter YAML (default: train/hyperparams/ALGO.yml)")
    parser.add_argument("-f", "--log-folder", default="runs/tune", help="experiments go to LOG_FOLDER/NAME (default: %(default)s)")
    parser.add_argument("--name", default=None, help="experiment name (default: ALGO_ENVNAME_N)")
    parser.add_argument("--ray-address", default=None,
                        help="HOST:PORT or ray://HOST:PORT of a running cluster, or auto (default: a local Ray instance)")
    parser.add_argument("--num-cpus", type=int, default=None, help="CPUs of the local Ray instance (default: all)")
    parser.add_argument("--max-concurrent", type=int, default=None, help="trials at once (default: as many as fit)")
    asha = parser.add_mutually_exclusive_group()
    asha.add_argument("--asha", dest="asha", action="store_true", default=False, help="ASHA early stopping on mean_return")
    asha.add_argument("--no-asha", dest="asha", action="store_false", help="every trial trains to the end (default)")
    parser.add_argument("--grace-steps", type=int, default=None, help="ASHA: steps before a trial may be stopped (default: 2 evaluations)")
    parser.add_argument("--eval-freq", type=int, default=10_000, help="steps between evaluations (default: %(default)s)")
    parser.add_argument("--eval-episodes", type=int, default=5, help="episodes per evaluation (default: %(default)s)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads and Ray CPUs per trial (default: %(default)s)")
    parser.add_argument("-v", "--verbose", type=int, default=1, help="Tune's verbosity, 0..3 (default: %(default)s)")
    parser.add_argument("--resume", metavar="EXPERIMENT_DIR", default=None, help="continue an interrupted sweep")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        if args.resume is not None:
            experiment_dir, statuses = resume(args.resume, ray_address=args.ray_address, num_cpus=args.num_cpus)
        else:
            if args.search_space is None:
                raise ValueError("give --search-space FILE.yml (or --resume EXPERIMENT_DIR)")
            experiment_dir, statuses = sweep(
                args.search_space, algo=args.algo, env_id=args.env, n_timesteps=args.n_timesteps, seeds=args.seeds,
                num_samples=args.num_samples, env_kwargs=parse_env_kwargs(args.env_kwargs),
                hyperparams_file=args.conf_file, log_folder=args.log_folder, name=args.name,
                ray_address=args.ray_address, num_cpus=args.num_cpus, max_concurrent=args.max_concurrent,
                asha=args.asha, grace_steps=args.grace_steps, eval_freq=args.eval_freq,
                eval_episodes=args.eval_episodes, threads=args.threads, verbose=args.verbose)
    except (ValueError, FileNotFoundError, FileExistsError, MissingExtraError, RayAddressError) as exc:
        raise SystemExit(f"error: {exc}") from None
    errors = sum(status == "ERROR" for status in statuses.values())
    left = sum(status not in ("TERMINATED", "ERROR") for status in statuses.values())
    print(f"{len(statuses) - left - errors} trials finished, {errors} errored, {left} unfinished: "
          f"{experiment_dir / SUMMARY_FILE}")
    if left:
        print(f"continue with: platoon-tune --resume {experiment_dir}", file=sys.stderr)
        return 130
    return 1 if errors else 0


if __name__ == "__main__":
    raise SystemExit(main())
