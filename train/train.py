"""Train stable-baselines3 PPO, SAC or TD3 on a registered platoon id
(rl-baselines3-zoo-style flags; hyperparameters in train/hyperparams/<algo>.yml).

    python -m platoon_gym.train.train --algo ppo --env PlatoonGym/HeterogeneousEgo-v1 -n 200000 --seed 0
    python -m platoon_gym.train.train --algo sac --env PlatoonGym/Thesis-v1 --setup centralised -n 50000
    python -m platoon_gym.train.train --resume runs/ppo/HeterogeneousEgo-v1_1 -n 100000   # 100k more steps

Set-ups: "local" (control="ego", ego="random": one follower at a random
position learns a car-following policy from its own observation row; at
evaluation the same policy drives every follower of a platoon of any length)
or "centralised" (control="all": one policy commands every follower of a
platoon of the trained length). Default: inferred from the id and
--env-kwargs (the *Ego ids are local).

Each run writes <log_folder>/<algo>/<EnvName>_<n>/: config.yaml (everything
needed to rebuild and resume it), command.txt, model.zip, vecnormalize.json
(when normalize is on), evaluations.csv, checkpoints/step_<N>/, metrics.json.
A checkpoint (model, optimiser, normalisation statistics and, for SAC/TD3, the
replay buffer) is written every --save-freq steps or --save-minutes, whichever
comes first, atomically: a run killed at any instant, even by SIGKILL, loses
at most one interval. Ctrl-C or SIGTERM saves a last checkpoint and records
"interrupted at step N" in config.yaml; --resume RUN_DIR continues from the
newest complete checkpoint (evaluations.csv is cut back to its step).

Threads: torch is limited to --threads (default 1) intra-op threads; on a
shared 2-core machine the default of 2 threads was measured ~95x slower per
optimiser step when another process held the other core.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any, Mapping, Sequence

import platoon_gym  # noqa: F401  (registers the ids)
from platoon_gym.train import atomic
from platoon_gym.train.callbacks import final_metrics, learned_policy, make_eval_callback
from platoon_gym.train.checkpoints import (CHECKPOINTS, make_checkpoint_callback, newest_checkpoint,
                                           publish_to_run_folder, restore_checkpoint, write_checkpoint)
from platoon_gym.train.cli import check_env_id, parse_env_kwargs
from platoon_gym.train.envs import SETUPS, apply_setup, infer_setup, make_env, make_train_env
from platoon_gym.train.hyperparameter_types import (MAX_ENVS, MAX_STEPS, Custom, HyperparameterError, Integer,
                                                    Number, check_types)
from platoon_gym.train.hyperparameters import (algo_kwargs, check_algo, resolve_hyperparams, scenario_weights,
                                               validate_hyperparams)
from platoon_gym.train.policy_io import PolicyIO
from platoon_gym.train.run_folder import (TRAIN_COMMAND, interrupt_on_signals, new_config, new_run_dir, plain,
                                          read_last_timestep, read_resume_config, record_end, record_resume,
                                          restore_signals, resume_index, truncate_eval_rows, write_config,
                                          write_metrics, write_start_files)
from platoon_gym.train.safe_yaml import read_yaml_mapping
from platoon_gym.train.serialization import ALGOS, NORMALIZATION_FILE, NormalizationStats, algo_class


#: default checkpoint spacing: a tenth of the run, and at most this many seconds apart
SAVE_FRACTION = 10
SAVE_INTERVAL_S = 300.0

# --- training ----------------------------------------------------------------------------------


def train(
    algo: str,
    env_id: str,
    n_timesteps: int | None,
    seed: int = 0,
    env_kwargs: Mapping[str, Any] | None = None,
    log_folder: str | Path = "runs",
    *,
    setup: str | None = None,
    n_envs: int | None = None,
    hyperparams: Mapping[str, Any] | None = None,
    hyperparams_file: str | Path | None = None,
    eval_freq: int = 10_000,
    eval_episodes: int = 5,
    save_freq: int | None = None,
    save_interval_s: float = SAVE_INTERVAL_S,
    save_replay_buffer: bool | None = None,
    threads: int = 1,
    progress: bool = False,
    verbose: int = 0,
    resume: str | Path | None = None,
    command: Sequence[str] | None = None,
) -> Path:
    """Train and return the run folder (see the module docstring).

    With ``resume`` (a run folder) every other setting comes from its
    config.yaml, training continues from its newest complete checkpoint, and
    ``n_timesteps`` is the number of further steps (default: the original
    run's). ``hyperparams`` override the YAML entry key by key.

    Checkpoints (``checkpoints/step_<N>/``) are written every ``save_freq``
    steps (default: a tenth of ``n_timesteps``) and every ``save_interval_s``
    seconds, whichever comes first (<= 0 disables either), and at the end;
    ``save_replay_buffer`` (off-policy algorithms) True, False, or None for
    'when under 1 GiB'.
    """
    import torch
    from stable_baselines3.common.utils import set_random_seed

    if isinstance(threads, bool) or not isinstance(threads, int) or threads < 1:
        raise ValueError(f"threads must be an integer >= 1, got {threads!r}")
    torch.set_num_threads(threads)
    if command is None:
        command = in_process_command(
            algo, env_id, n_timesteps, seed, env_kwargs, log_folder, setup=setup, n_envs=n_envs,
            hyperparams=hyperparams, hyperparams_file=hyperparams_file, eval_freq=eval_freq,
            eval_episodes=eval_episodes, save_freq=save_freq, threads=threads, resume=resume,
            save_interval_s=save_interval_s, save_replay_buffer=save_replay_buffer)
    command = list(command)

    checkpoint = None
    if resume is not None:
        run_dir = Path(resume)
        config = read_resume_config(run_dir)
        checkpoint = newest_checkpoint(run_dir)
        if checkpoint is None:
            raise ValueError(f"--resume {run_dir}: no complete checkpoint in {run_dir / CHECKPOINTS} "
                             "(a run written by platoon_gym before checkpoint folders cannot be resumed)")
        algo, env_id, setup = config["algo"], config["env_id"], config["setup"]
        check_algo(algo)
        full_kwargs, hyper = dict(config["env_kwargs"]), dict(config["hyperparams"])
        validate_hyperparams(algo, hyper, str(run_dir / "config.yaml"))
        n_envs, seed = config["n_envs"], config["seed"]
        n_timesteps = n_timesteps if n_timesteps is not None else config["n_timesteps"]
    else:
        check_algo(algo)
        try:
            check_env_id(env_id)
        except SystemExit as exc:
            raise ValueError(str(exc)) from None
        hyper, source = resolve_hyperparams(algo, env_id, Path(hyperparams_file) if hyperparams_file else None,
                                            hyperparams)
        if n_timesteps is None:
            n_timesteps = hyper.get("n_timesteps")
            if n_timesteps is None:
                raise ValueError("n_timesteps: give -n/--n-timesteps (the hyperparameters set no n_timesteps)")
        user_kwargs = {**(hyper.get("env_kwargs") or {}), **dict(env_kwargs or {})}
        if setup is None:
            setup = infer_setup(env_id, user_kwargs)
        if setup not in SETUPS:
            raise ValueError(f"setup must be one of {SETUPS}, got {setup!r}")
        full_kwargs = apply_setup(setup, user_kwargs)
        n_envs = n_envs if n_envs is not None else hyper.get("n_envs", 1)
        config = None
    check_types({"n_envs": n_envs, "n_timesteps": n_timesteps, "seed": seed}, RUN_TYPES, "train")
    check_types({"save_freq": save_freq, "save_interval_s": save_interval_s}, RUN_TYPES, "train")

    probe = make_env(env_id, full_kwargs)  # validates env_kwargs before any folder exists
    n_controlled = int(probe.action_space.shape[0])
    dt, n_trucks = float(probe.unwrapped.dt), int(probe.unwrapped.config.platoon.n_trucks)
    probe.close()
    io = PolicyIO.from_config(hyper.get("policy_io"))
    weights = scenario_weights(hyper.get("scenario_randomization"))
    normalize = hyper.get("normalize", False)
    eval_kwargs = dict(full_kwargs)

    set_random_seed(seed)
    if checkpoint is None:
        venv = make_train_env(env_id, full_kwargs, n_envs, seed, io, weights, normalize)
        model = build_model(algo, hyper, venv, seed, verbose, n_controlled, "hyperparams")  # before any folder exists
        run_dir = new_run_dir(log_folder, algo, env_id)
        config = new_config(
            run_dir, algo=algo, env_id=env_id, setup=setup, env_kwargs=full_kwargs, seed=seed,
            n_timesteps=n_timesteps, n_envs=n_envs, hyperparams=hyper, hyperparams_source=source.recorded(run_dir),
            policy_io=io.as_dict(), normalize=normalize, dt=dt, n_controlled=n_controlled, n_trucks=n_trucks,
            threads=threads)
        write_start_files(run_dir, command, seed)
        start_steps = 0
    else:
        n_resume = resume_index(config)
        run_seed = seed + 1000 * n_resume  # new episodes and exploration noise, not a replay of the first segment
        venv = make_train_env(env_id, full_kwargs, n_envs, run_seed, io, weights, False)
        if normalize:
            stats_file = checkpoint / NORMALIZATION_FILE
            if not stats_file.is_file():
                raise ValueError(f"--resume {run_dir}: the run normalises ({normalize!r}) but {checkpoint} holds "
                                 f"no {NORMALIZATION_FILE}")
            venv = NormalizationStats.read(stats_file).wrap(venv, training=True)
        model = build_model(algo, hyper, venv, run_seed, verbose, n_controlled, str(run_dir / "config.yaml"))
        restore_checkpoint(model, checkpoint)
        start_steps = int(model.num_timesteps)
        truncate_eval_rows(run_dir / "evaluations.csv", start_steps)
        atomic.remove_partial(run_dir / CHECKPOINTS)
        record_resume(run_dir, config, command, n_resume, start_steps, n_timesteps)
    save_freq = max(n_timesteps // SAVE_FRACTION, 1) if save_freq is None else save_freq
    eval_cb = make_eval_callback(
        run_dir, lambda: learned_policy(model, io, setup, n_controlled, config["name"]), eval_freq, eval_episodes,
        n_envs, (env_id, eval_kwargs), verbose)
    callbacks = [cb for cb in (eval_cb, make_checkpoint_callback(run_dir, save_freq, save_interval_s,
                                                                 save_replay_buffer, verbose)) if cb is not None]
    write_config(run_dir, config)

    started = time.perf_counter()
    interrupted = False
    previous = interrupt_on_signals()
    try:
        try:
            model.learn(total_timesteps=n_timesteps, callback=callbacks, progress_bar=progress,
                        reset_num_timesteps=checkpoint is None)
        except KeyboardInterrupt:
            interrupted = True
        with atomic.signals_deferred():  # a second Ctrl-C waits for the save to finish
            publish_to_run_folder(run_dir, write_checkpoint(run_dir, model, save_replay_buffer))
            record_end(config, model.num_timesteps, time.perf_counter() - started, interrupted,
                       resumed=checkpoint is not None)
            write_config(run_dir, config)
        if interrupted:
            print(f"interrupted at step {model.num_timesteps}: model saved in {run_dir} "
                  f"(resume with {TRAIN_COMMAND} --resume {run_dir})", file=sys.stderr)
            return run_dir
        if eval_cb is not None and model.num_timesteps != start_steps:
            if read_last_timestep(run_dir / "evaluations.csv") != model.num_timesteps:
                eval_cb.evaluate()
        if eval_episodes > 0:
            policy = learned_policy(model, io, setup, n_controlled, config["name"])
            write_metrics(run_dir, final_metrics(policy, model.num_timesteps, env_id, eval_kwargs, eval_episodes))
    except KeyboardInterrupt:  # during the final evaluation: the model is saved, the metrics are not
        print(f"final evaluation interrupted: model saved in {run_dir}, no metrics.json", file=sys.stderr)
    finally:
        restore_signals(previous)
    return run_dir


#: the run-level arguments of :func:`train`, checked like the hyperparameters
RUN_TYPES = {
    "n_envs": Integer(1, MAX_ENVS),
    "n_timesteps": Integer(1, MAX_STEPS),
    "seed": Integer(0, 2**32 - 1),
    "save_freq": Custom(lambda v: v is None or Integer(-MAX_STEPS, MAX_STEPS).accepts(v), "an integer or None"),
    "save_interval_s": Number(),
}


def build_model(algo: str, hyper: Mapping[str, Any], venv: Any, seed: int, verbose: int, n_controlled: int,
                where: str) -> Any:
    """The SB3 model of validated hyperparameters; what SB3 itself still rejects
    (e.g. PPO's n_steps * n_envs <= 1) as a HyperparameterError naming ``where``."""
    try:
        return algo_class(algo)(hyper.get("policy", "MlpPolicy"), venv, seed=seed, device="cpu", verbose=verbose,
                                **algo_kwargs(algo, hyper, n_controlled))
    except (ValueError, TypeError, AssertionError) as exc:
        raise HyperparameterError(f"{where}: stable-baselines3 rejected the hyperparameters: {exc}") from None


# --- command line ------------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m platoon_gym.train.train", description=__doc__.split("\n\n")[0],
                                     epilog=__doc__.split("\n\n", 2)[2], formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--algo", default="ppo", help=f"one of {', '.join(ALGOS)} (default: %(default)s)")
    parser.add_argument("--env", default="PlatoonGym/HeterogeneousEgo-v1", help="registered platoon id (default: %(default)s)")
    parser.add_argument("-n", "--n-timesteps", type=int, default=None, help="timesteps to train (with --resume: further steps)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the envs, the networks and SB3 (default: %(default)s)")
    parser.add_argument("--env-kwargs", nargs="*", metavar="KEY:VALUE", help="env overrides, e.g. n_trucks:6 order:descending")
    parser.add_argument("--setup", choices=SETUPS, default=None,
                        help="local: control=ego, ego=random; centralised: control=all (default: inferred from the id)")
    parser.add_argument("--n-envs", type=int, default=None, help="parallel envs (default: the hyperparameters' n_envs)")
    parser.add_argument("--eval-freq", type=int, default=10_000, help="steps between evaluations; <= 0 disables (default: %(default)s)")
    parser.add_argument("--eval-episodes", type=int, default=5, help="episodes per evaluation (default: %(default)s)")
    parser.add_argument("--save-freq", type=int, default=None,
                        help="steps between checkpoints (default: a tenth of the run; <= 0 disables)")
    parser.add_argument("--save-minutes", type=float, default=SAVE_INTERVAL_S / 60,
                        help="minutes between checkpoints, whichever of the two comes first (default: %(default)g; <= 0 disables)")
    replay = parser.add_mutually_exclusive_group()
    replay.add_argument("--save-replay-buffer", dest="save_replay_buffer", action="store_true", default=None,
                        help="SAC/TD3: checkpoints hold the replay buffer (default: when it is under 1 GiB)")
    replay.add_argument("--no-save-replay-buffer", dest="save_replay_buffer", action="store_false",
                        help="SAC/TD3: checkpoints leave the replay buffer out (a resume starts with an empty one)")
    parser.add_argument("-f", "--log-folder", default="runs", help="runs go to LOG_FOLDER/ALGO/ENVNAME_N (default: %(default)s)")
    parser.add_argument("-conf", "--conf-file", default=None, help="hyperparameter YAML (default: train/hyperparams/ALGO.yml)")
    parser.add_argument("-params", "--hyperparams", nargs="*", metavar="KEY:VALUE",
                        help="hyperparameter overrides as Python literals, e.g. learning_rate:1e-3 \"policy_kwargs:{'net_arch':[32]}\"")
    parser.add_argument("--threads", type=int, default=1,
                        help="torch intra-op threads (default: %(default)s; more threads on a shared machine can be far slower)")
    parser.add_argument("--resume", metavar="RUN_DIR", default=None, help="continue a run from its folder")
    progress = parser.add_mutually_exclusive_group()
    progress.add_argument("--progress", dest="progress", action="store_true", default=None, help="show a progress bar")
    progress.add_argument("--no-progress", dest="progress", action="store_false", help="no progress bar (default in a non-terminal)")
    parser.add_argument("-v", "--verbose", type=int, default=0, help="SB3 verbosity; >= 1 also prints evaluations")
    return parser


def in_process_command(
    algo: str, env_id: str, n_timesteps: int | None, seed: int, env_kwargs: Mapping[str, Any] | None,
    log_folder: str | Path, *, setup: str | None, n_envs: int | None, hyperparams: Mapping[str, Any] | None,
    hyperparams_file: str | Path | None, eval_freq: int, eval_episodes: int, save_freq: int | None, threads: int,
    resume: str | Path | None, save_interval_s: float = SAVE_INTERVAL_S, save_replay_buffer: bool | None = None,
) -> list[str]:
    """The command line that makes the same :func:`train` call, for command.txt of a run
    started from Python: :data:`TRAIN_COMMAND` with the flags of :func:`build_parser`
    (values of --env-kwargs / -params as Python literals, as the command line reads them)."""
    def literals(values: Mapping[str, Any]) -> list[str]:
        return [f"{key}:{value!r}" for key, value in plain(dict(values)).items()]

    if resume is not None:
        args = ["--resume", str(resume)]
    else:
        args = ["--algo", algo, "--env", env_id, "--seed", str(seed), "-f", str(log_folder)]
        args += ["--setup", setup] if setup is not None else []
        args += ["--n-envs", str(n_envs)] if n_envs is not None else []
        args += ["-conf", str(hyperparams_file)] if hyperparams_file is not None else []
        args += ["--env-kwargs", *literals(env_kwargs)] if env_kwargs else []
        args += ["-params", *literals(hyperparams)] if hyperparams else []
    args += ["-n", str(n_timesteps)] if n_timesteps is not None else []
    args += ["--eval-freq", str(eval_freq), "--eval-episodes", str(eval_episodes), "--threads", str(threads)]
    args += ["--save-freq", str(save_freq)] if save_freq is not None else []
    args += ["--save-minutes", f"{save_interval_s / 60:g}"] if save_interval_s != SAVE_INTERVAL_S else []
    args += [] if save_replay_buffer is None else ["--save-replay-buffer" if save_replay_buffer else "--no-save-replay-buffer"]
    return [TRAIN_COMMAND, *args]


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(argv)
    progress = sys.stderr.isatty() if args.progress is None else args.progress
    if args.resume is None:
        try:
            check_algo(args.algo)
        except ValueError as exc:
            raise SystemExit(str(exc)) from None
        check_env_id(args.env)
    try:
        run_dir = train(
            args.algo, args.env, args.n_timesteps, args.seed, parse_env_kwargs(args.env_kwargs), args.log_folder,
            setup=args.setup, n_envs=args.n_envs, hyperparams=parse_env_kwargs(args.hyperparams),
            hyperparams_file=args.conf_file, eval_freq=args.eval_freq, eval_episodes=args.eval_episodes,
            save_freq=args.save_freq, save_interval_s=args.save_minutes * 60,
            save_replay_buffer=args.save_replay_buffer, threads=args.threads, progress=progress, verbose=args.verbose,
            resume=args.resume, command=[TRAIN_COMMAND, *argv],
        )
    except (ValueError, FileNotFoundError) as exc:
        raise SystemExit(f"error: {exc}") from None
    status = read_yaml_mapping(run_dir / "config.yaml").get("status")
    print(f"{status}: run folder {run_dir}")
    return 130 if str(status).startswith("interrupted") else 0


if __name__ == "__main__":
    raise SystemExit(main())
