"""A pure learned local policy by DAgger from an MPC expert: the network's output
times ``action_scale`` is the commanded acceleration (no analytic residual, no
deadzone), one observation row in, one command out, so one network drives every
follower of a platoon of any length.

    python -m platoon_gym.train.imitation --env PlatoonGym/HeterogeneousEgo-v1 --seed 0 -f runs

The recipe (expert, network, data, fit, training distribution) is
train/hyperparams/imitation.yml (:mod:`platoon_gym.train.imitation_recipe`);
``-params section.key:value`` overrides one key. Each DAgger round draws
``platoons`` random platoons (lags, headway, orderings, input limits, brakes,
sinusoids, random traffic; :func:`~platoon_gym.train.imitation_recipe.draw_platoon`)
and runs one batched episode of each (:func:`platoon_gym.batch_rollout.batch_rollout`,
``control="all"``): every follower is driven by the network, except a share
``beta`` of them that the expert drives (round 0: all of them, which is
behaviour cloning). The expert, stateful, runs alongside on the same observation
sequence and labels every visited row. The network is then fitted on all rows so
far (DAgger's aggregate) by a short torch loop: the mean squared error of the
commanded acceleration, except that where the expert's command sits at the
truck's limit any command beyond it is as good (the truck saturates there), so
only falling short of it is penalised.

The run folder is train.train's: <log_folder>/dagger/<EnvName>_<n>/ with
config.yaml (algo ppo, setup local, hyperparams holding the network's
policy_kwargs, policy_io, n_controlled 1, the recipe and the data), model.zip
(SB3's PPO.save: the clone is a PPO policy, so PPO can fine-tune it), command.txt,
seed.txt and metrics.json (the rounds, losses, wall time, the thesis case).
:func:`platoon_gym.train.policies.load_policy` loads it without unpickling.
Ctrl-C or SIGTERM stops the rounds, saves the network fitted so far and records
"interrupted in round k".
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

import platoon_gym  # noqa: F401  (registers the ids)
from platoon_gym import observation as columns
from platoon_gym.actions import action_to_command, command_to_action
from platoon_gym.batch_rollout import batch_rollout
from platoon_gym.train import atomic
from platoon_gym.train.imitation_recipe import draw_platoon, resolve_recipe
from platoon_gym.train.policy_io import PolicyIO
from platoon_gym.train.run_folder import (interrupt_on_signals, new_config, new_run_dir, plain, restore_signals,
                                          write_config, write_metrics, write_start_files)

IMITATION_COMMAND = "python -m platoon_gym.train.imitation"
RUN_GROUP = "dagger"  # <log_folder>/dagger/<EnvName>_<n>/
#: a label this close to a limit [m/s^2] counts as sitting on it
AT_LIMIT = 1e-6


# --- the network ---------------------------------------------------------------------------------


def policy_io_of(recipe: Mapping[str, Any]) -> PolicyIO:
    """The fixed layer of a pure policy: physical commands, no residual, no deadzone."""
    return PolicyIO.from_config({**recipe["policy_io"], "action": "physical", "residual": None, "deadzone": 0.0})


def hyperparams_of(recipe: Mapping[str, Any]) -> dict[str, Any]:
    """What config.yaml's ``hyperparams`` holds so that load_policy rebuilds the network."""
    return {"policy": "MlpPolicy", "policy_kwargs": dict(recipe["network"]), "normalize": False}


def build_model(env_id: str, recipe: Mapping[str, Any], seed: int) -> Any:
    """An SB3 PPO model on the local training env (one env: its spaces, and what a fine-tune runs on)."""
    from stable_baselines3 import PPO

    from platoon_gym.train.envs import apply_setup, make_train_env
    from platoon_gym.train.hyperparameters import policy_constructor_kwargs

    venv = make_train_env(env_id, apply_setup("local", {}), 1, seed, policy_io_of(recipe), None, False)
    return PPO("MlpPolicy", venv, seed=seed, device="cpu", verbose=0,
               policy_kwargs=policy_constructor_kwargs(hyperparams_of(recipe)))


def network_mean(policy: Any, x: Any) -> Any:
    """The deterministic network output (PPO's Gaussian mean) for scaled rows x (B, 1, columns): (B,)."""
    return policy.get_distribution(x).distribution.mean.reshape(-1)


def network_commands(policy: Any, io: PolicyIO, obs: np.ndarray) -> np.ndarray:
    """The command [m/s^2] the network gives each row of a raw observation (..., rows, features)."""
    import torch

    rows = np.asarray(obs).reshape(-1, 1, obs.shape[-1])
    with torch.no_grad():
        mean = network_mean(policy, torch.as_tensor(io.scale_observation(rows)))
    return io.action_scale * np.clip(mean.numpy().astype(np.float64), -1.0, 1.0).reshape(obs.shape[:-1])


# --- the rounds ----------------------------------------------------------------------------------


class DaggerDriver:
    """The policy of one DAgger round: the expert labels every row, the network drives
    the rows where ``expert_drives`` is False. Records (observation, label) per step."""

    def __init__(self, policy: Any, io: PolicyIO, expert: Any, expert_drives: np.ndarray) -> None:
        self.policy, self.io, self.expert, self.expert_drives = policy, io, expert, expert_drives
        self.observations: list[np.ndarray] = []
        self.labels: list[np.ndarray] = []

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        obs = np.asarray(observation, dtype=np.float64)
        action, state = self.expert.predict(obs, state=state, episode_start=episode_start)
        label = np.clip(action_to_command(action, obs[..., columns.U_MIN], obs[..., columns.U_MAX]),
                        obs[..., columns.U_MIN], obs[..., columns.U_MAX])
        self.observations.append(obs)
        self.labels.append(label)
        mine = command_to_action(network_commands(self.policy, self.io, obs), obs[..., columns.U_MIN],
                                 obs[..., columns.U_MAX])
        return np.where(self.expert_drives, action, mine), state


def make_expert(recipe: Mapping[str, Any]) -> Any:
    from platoon_gym.baselines import make_baseline

    options = dict(recipe["expert"])
    return make_baseline("mpc", dt=float(recipe["dagger"]["dt"]), **options)


def collect(policy: Any, io: PolicyIO, recipe: Mapping[str, Any], rng: np.random.Generator, iteration: int,
            env_base: Mapping[str, Any]) -> dict[str, Any]:
    """One round's rollouts: the visited rows (raw observations), the expert's labels, and counts."""
    d = recipe["dagger"]
    n = int(d["n_trucks"][iteration % len(d["n_trucks"])])
    beta = float(d["beta"][min(iteration, len(d["beta"]) - 1)])
    platoons = [draw_platoon(rng, recipe, n, iteration) for _ in range(int(d["platoons"]))]
    drives = rng.random((len(platoons), n - 1)) < beta
    driver = DaggerDriver(policy, io, make_expert(recipe), drives)
    result = batch_rollout(driver, per_env_kwargs=platoons, seeds=[int(s) for s in rng.integers(2**31, size=len(platoons))],
                           **{**env_base, "n_trucks": n, "dt": float(d["dt"])})
    obs, labels = np.stack(driver.observations, axis=1), np.stack(driver.labels, axis=1)  # (P, K, rows, ...)
    keep = np.arange(obs.shape[1])[None, :] < result.lengths[:, None]
    return {"observations": obs[keep].reshape(-1, obs.shape[-1]), "labels": labels[keep].reshape(-1),
            "n_trucks": n, "beta": beta, "collisions": int(np.asarray(result.trajectory.terminated).sum()),
            "episodes": len(platoons)}


class Dataset:
    """DAgger's aggregate: scaled network inputs, labels and the command limits [m/s^2] each label
    saturates at (the truck's limits, within the network's reach +-action_scale)."""

    def __init__(self, io: PolicyIO) -> None:
        self.io = io
        self.parts: list[tuple[np.ndarray, ...]] = []

    def add(self, observations: np.ndarray, labels: np.ndarray) -> None:
        s = self.io.action_scale
        low = np.maximum(observations[:, columns.U_MIN], -s)
        high = np.minimum(observations[:, columns.U_MAX], s)
        self.parts.append((self.io.scale_observation(observations[:, None, :]), np.clip(labels, low, high).astype(np.float32),
                           low.astype(np.float32), high.astype(np.float32)))

    def __len__(self) -> int:
        return sum(len(p[1]) for p in self.parts)

    def arrays(self) -> tuple[np.ndarray, ...]:
        return tuple(np.concatenate([p[k] for p in self.parts]) for k in range(4))


def saturation_aware_loss(command: Any, label: Any, low: Any, high: Any) -> Any:
    """Mean squared command error, one-sided where the label sits on a limit (module docstring)."""
    import torch

    error = command - label
    error = torch.where(label >= high - AT_LIMIT, torch.clamp(error, max=0.0), error)
    error = torch.where(label <= low + AT_LIMIT, torch.clamp(error, min=0.0), error)
    return torch.mean(error**2)


def fit(policy: Any, optimizer: Any, data: Dataset, epochs: int, learning_rates: tuple[float, float], batch_size: int,
        rng: np.random.Generator, max_steps: int | None = None, deadline: float | None = None) -> dict[str, Any]:
    """``epochs`` passes over ``data`` (at most ``max_steps`` steps, until ``deadline``, a
    perf_counter time), the learning rate decaying from the first to the second of
    ``learning_rates`` (cosine). Returns the mean loss of the first and the last pass, and the steps."""
    import torch

    x, label, low, high = (torch.as_tensor(a) for a in data.arrays())
    n = len(label)
    per_epoch = max(math.ceil(n / batch_size), 1)
    total = epochs * per_epoch if max_steps is None else min(epochs * per_epoch, int(max_steps))
    losses, step, started = [], 0, time.perf_counter()
    policy.set_training_mode(True)
    while step < total and (deadline is None or time.perf_counter() < deadline):
        order = torch.as_tensor(rng.permutation(n))
        epoch_losses = []
        for start in range(0, n, batch_size):
            if step >= total or (deadline is not None and time.perf_counter() >= deadline):
                break
            first, last = learning_rates
            rate = last + 0.5 * (first - last) * (1.0 + math.cos(math.pi * step / max(total, 1)))
            for group in optimizer.param_groups:
                group["lr"] = rate
            batch = order[start : start + batch_size]
            command = data.io.action_scale * network_mean(policy, x[batch])
            loss = saturation_aware_loss(command, label[batch], low[batch], high[batch])
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            epoch_losses.append(loss.item())
            step += 1
        losses.append(float(np.mean(epoch_losses)) if epoch_losses else float("nan"))
    policy.set_training_mode(False)
    return {"steps": step, "first_loss": losses[0] if losses else float("nan"),
            "last_loss": losses[-1] if losses else float("nan"), "seconds": time.perf_counter() - started}


# --- the run -------------------------------------------------------------------------------------


def env_base_kwargs(env_id: str) -> dict[str, Any]:
    """The registered id's platoon (lengths, standstill gap, speed ...) without what the rounds draw
    themselves (lags, limits, ordering, scenario) or set (control: all followers)."""
    import gymnasium as gym

    drawn = {"randomize", "order", "order_scope", "tau", "h", "u_min", "u_max", "scenario", "scenario_params",
             "control", "ego", "n_trucks", "follower_baseline"}
    return {k: v for k, v in dict(gym.spec(env_id).kwargs or {}).items() if k not in drawn}


def thesis_rms(policy: Any, dt: float) -> dict[str, float]:
    """The worst follower's RMS spacing error in the thesis case (4 and 10 trucks): metrics.json."""
    from platoon_gym.metrics import spacing_error_rms
    from platoon_gym.train.suites import Case, case_env_kwargs

    out = {}
    for n in (4, 10):
        case = Case("thesis", "homogeneous", "unlimited", n, 0)
        traj = batch_rollout(policy, n_platoons=1, seeds=[0], **case_env_kwargs(case, dt)).episode(0)
        out[case.id] = float(np.max(spacing_error_rms(traj)[1:]))
    return out


def round_estimate(rounds: Sequence[Mapping[str, Any]], dagger: Mapping[str, Any], k: int) -> float:
    """Seconds round ``k`` will take: the longest earlier round of its platoon length (a
    10-truck round takes several times a 4-truck one, so the last round is no guide), else
    the longest earlier round scaled by the length ratio."""
    lengths = dagger["n_trucks"]
    n = int(lengths[k % len(lengths)])
    same = [r["seconds"] for r in rounds if r["n_trucks"] == n]
    if same:
        return max(same)
    return max(r["seconds"] * (n - 1) / (r["n_trucks"] - 1) for r in rounds)


def imitate(env_id: str = "PlatoonGym/HeterogeneousEgo-v1", seed: int = 0, log_folder: str | Path = "runs", *,
            recipe_file: str | Path | None = None, overrides: Mapping[str, Mapping[str, Any]] | None = None,
            threads: int = 1, verbose: int = 1, command: Sequence[str] | None = None) -> Path:
    """Run DAgger (module docstring) and return the run folder."""
    import torch

    from platoon_gym.train.cli import check_env_id
    from platoon_gym.train.policies import LearnedPolicy

    try:
        check_env_id(env_id)
    except SystemExit as exc:
        raise ValueError(str(exc)) from None
    recipe, source = resolve_recipe(env_id, Path(recipe_file) if recipe_file else None, overrides)
    torch.set_num_threads(threads)
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    io = policy_io_of(recipe)
    model = build_model(env_id, recipe, seed)
    d, f = recipe["dagger"], recipe["fit"]
    run_dir = new_run_dir(log_folder, RUN_GROUP, env_id)
    config = new_config(run_dir, algo="ppo", env_id=env_id, setup="local", env_kwargs={}, seed=seed,
                        hyperparams=hyperparams_of(recipe), hyperparams_source=source, policy_io=io.as_dict(),
                        normalize=False, dt=float(d["dt"]), n_controlled=1, threads=threads,
                        method="DAgger from an MPC expert (train/imitation.py)", recipe=recipe)
    config["name"] = f"dagger_local_{run_dir.name}"
    write_start_files(run_dir, list(command) if command else [*IMITATION_COMMAND.split(), "--env", env_id, "--seed", str(seed),
                                                              "-f", str(log_folder)], seed)
    write_config(run_dir, config)
    optimizer = torch.optim.Adam(model.policy.parameters(), lr=float(f["learning_rate"]))
    data, rounds, env_base = Dataset(io), [], env_base_kwargs(env_id)
    started = time.perf_counter()
    deadline = started + float(d["time_budget_s"])
    status, previous = "finished", interrupt_on_signals()
    try:
        for k in range(int(d["iterations"])):
            round_started = time.perf_counter()
            if rounds and round_started + round_estimate(rounds, d, k) > deadline - rounds[-1]["final_fit_estimate_s"]:
                status = f"finished early: the time budget ({d['time_budget_s']:g} s) left no room for round {k}"
                break
            visited = collect(model.policy, io, recipe, rng, k, env_base)
            data.add(visited["observations"], visited["labels"])
            labelled = time.perf_counter() - round_started
            result = fit(model.policy, optimizer, data, int(f["epochs_per_iteration"]),
                         (float(f["learning_rate"]),) * 2, int(f["batch_size"]), rng, int(f["max_steps_per_iteration"]),
                         deadline)
            step_s = result["seconds"] / max(result["steps"], 1)
            final_steps = int(f["final_epochs"]) * math.ceil(len(data) / int(f["batch_size"]))
            rounds.append({"round": k, "n_trucks": visited["n_trucks"], "beta": visited["beta"],
                           "rows": len(visited["labels"]), "aggregate_rows": len(data),
                           "collisions": visited["collisions"], "episodes": visited["episodes"],
                           "rollout_s": round(labelled, 1), "fit_steps": result["steps"],
                           "loss_first": result["first_loss"], "loss_last": result["last_loss"],
                           "seconds": time.perf_counter() - round_started, "final_fit_estimate_s": final_steps * step_s})
            if verbose:
                r = rounds[-1]
                print(f"round {k}: n{r['n_trucks']} beta {r['beta']:.2f}: {r['rows']} rows ({len(data)} in all), "
                      f"{r['collisions']}/{r['episodes']} collisions, rollout {labelled:.0f} s; fit {result['steps']} steps, "
                      f"loss {result['first_loss']:.3g} -> {result['last_loss']:.3g} [(m/s^2)^2]; "
                      f"{time.perf_counter() - started:.0f} s elapsed", file=sys.stderr, flush=True)
        final = fit(model.policy, optimizer, data, int(f["final_epochs"]),
                    (float(f["learning_rate"]), float(f["final_learning_rate"])), int(f["batch_size"]), rng,
                    None, deadline + 60.0)  # the budget's last minute is the save and the thesis check
        if verbose:
            print(f"final fit: {final['steps']} steps, loss {final['first_loss']:.3g} -> {final['last_loss']:.3g}; "
                  f"{time.perf_counter() - started:.0f} s elapsed", file=sys.stderr, flush=True)
    except KeyboardInterrupt:
        status, final = f"interrupted in round {len(rounds)}", None
        print(f"{status}: saving the network fitted so far in {run_dir}", file=sys.stderr)
    finally:
        restore_signals(previous)
    with atomic.signals_deferred():  # a second Ctrl-C waits for the save
        model.save(run_dir / "model.zip")
        config.update(status=status, wall_time_s=round(time.perf_counter() - started, 1), rows=len(data),
                      rounds=len(rounds))
        write_config(run_dir, config)
    policy = LearnedPolicy(model.policy, io, "local", 1, name=config["name"], dt=float(d["dt"]))
    metrics = {"status": status, "wall_time_s": config["wall_time_s"], "rows": len(data), "rounds": plain(rounds),
               "final_fit": plain(final) if final else None}
    if final is not None:
        metrics["thesis_rms_max"] = thesis_rms(policy, float(d["dt"]))
    write_metrics(run_dir, metrics)
    return run_dir


# --- command line ------------------------------------------------------------------------------


def parse_overrides(items: Sequence[str] | None) -> dict[str, dict[str, Any]]:
    """``section.key:value`` (value a Python literal) -> {section: {key: value}}."""
    import ast

    out: dict[str, dict[str, Any]] = {}
    for item in items or ():
        name, colon, text = item.partition(":")
        section, dot, key = name.partition(".")
        if not colon or not dot:
            raise ValueError(f"-params {item!r}: expected section.key:value, e.g. dagger.iterations:4")
        try:
            value = ast.literal_eval(text)
        except (ValueError, SyntaxError):
            value = text
        out.setdefault(section, {})[key] = value
    return out


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = argparse.ArgumentParser(prog=IMITATION_COMMAND, description=__doc__.split("\n\n")[0])
    parser.add_argument("--env", default="PlatoonGym/HeterogeneousEgo-v1", help="recipe entry and base platoon (default: %(default)s)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("-f", "--log-folder", default="runs", help="runs go to LOG_FOLDER/dagger/ENVNAME_N (default: %(default)s)")
    parser.add_argument("-conf", "--conf-file", default=None, help="recipe YAML (default: train/hyperparams/imitation.yml)")
    parser.add_argument("-params", "--hyperparams", nargs="*", metavar="SECTION.KEY:VALUE",
                        help="recipe overrides, e.g. dagger.iterations:2 fit.final_epochs:1")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default: %(default)s)")
    parser.add_argument("-v", "--verbose", type=int, default=1)
    args = parser.parse_args(argv)
    try:
        run_dir = imitate(args.env, args.seed, args.log_folder, recipe_file=args.conf_file,
                          overrides=parse_overrides(args.hyperparams), threads=args.threads, verbose=args.verbose,
                          command=[*IMITATION_COMMAND.split(), *argv])
    except ValueError as exc:
        raise SystemExit(f"error: {exc}") from None
    from platoon_gym.train.safe_yaml import read_yaml_mapping

    status = read_yaml_mapping(run_dir / "config.yaml")["status"]
    print(f"{status}: run folder {run_dir}")
    return 130 if status.startswith("interrupted") else 0


if __name__ == "__main__":
    raise SystemExit(main())
