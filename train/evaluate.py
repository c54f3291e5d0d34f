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
:func:`platoon_gym.batch_rollout.batch_rollout`, at most :data:`MAX_BATCH_ROWS`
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
import copy
import dataclasses
import functools
import inspect
import json
import os
import sys
import time
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

import numpy as np
import yaml

from platoon_gym.baselines.policy import validate_observation
from platoon_gym.batch_rollout import BatchRollout, batch_rollout
from platoon_gym.config import ROW_SHARED
from platoon_gym.env import PlatoonEnv
from platoon_gym.frequency_response import FrequencyResponse, empirical_string_gain, empirical_string_gains
from platoon_gym.metrics import (DEFAULT_NOISE_FLOORS, FIRST_PAIR, NORMS, QUANTITIES, collided, control_effort,
                                  energy_arrays, energy_record, episode_metrics, head_to_tail_ratio, jerk_rms,
                                  minimum_gap, pair_ratios, peak, saturation_fraction, spacing_error_peak,
                                  spacing_error_rms)
from platoon_gym.observation import N_FEATURES
from platoon_gym.rollout import rollout
from platoon_gym.schema import INPUT_FIELDS, SAMPLED_FIELDS
from platoon_gym.train import report
from platoon_gym.train.atomic import signals_deferred
from platoon_gym.train.jobs import Job, Jobs
from platoon_gym.train.policies import LearnedPolicy, load_policy
from platoon_gym.train.ray_cluster import MissingExtraError, RayAddressError
from platoon_gym.train.ray_jobs import RayJobs
from platoon_gym.train.report import json_safe
from platoon_gym.train.references import OPTIMUM, add_costs, optimum_records
from platoon_gym.train.report_folder import check_report_folder, prepare_report_folder
from platoon_gym.train.run_folder import interrupt_on_signals, restore_signals
from platoon_gym.train.suites import SUITES, Case, Suite, Sweep, case_env_kwargs, get_suite, suite_cases
from platoon_gym.trajectory import PER_STEP_FIELDS, Trajectory
from platoon_gym.wrappers import SafePolicy
from platoon_gym.vector_env import env_config

#: analytic baselines evaluated by default; pretrained runs found by :func:`default_policies` are added
DEFAULT_BASELINES = ("cacc", "static_feedback", "acc", "mpc", "mpc:layout=local")
#: a spec ``safe:SPEC`` is SPEC's policy behind the safety filter (platoon_gym.wrappers.SafePolicy)
SAFE_PREFIX = "safe:"
PRETRAINED_DIR = Path(__file__).resolve().parents[1] / "pretrained"


def default_policies(pretrained_dir: Path | str | None = PRETRAINED_DIR) -> list[str]:
    """:data:`DEFAULT_BASELINES` plus every *local* policy under ``pretrained_dir``
    (a folder with model.zip whose config.yaml says ``setup: local``): the default
    suite runs 10-truck platoons, which only a local policy can drive. Centralised
    policies (e.g. pretrained/ppo_centralised_weak_followers, see
    train/BEYOND_BASELINES.md) are evaluated when named with --policies."""
    specs = list(DEFAULT_BASELINES)
    root = Path(pretrained_dir) if pretrained_dir is not None else None
    if root is not None and root.is_dir():
        for folder in sorted(root.iterdir()):
            config = folder / "config.yaml"
            if (folder / "model.zip").is_file() and config.is_file():
                if (yaml.safe_load(config.read_text()) or {}).get("setup") == "local":
                    specs += [str(folder), SAFE_PREFIX + str(folder)]  # with and without the safety filter
    return specs


# --- policies -----------------------------------------------------------------------------


def load_policies(specs: Sequence[str], dt: float, trust: bool = False) -> dict[str, Any]:
    """Policy objects by display name, resolved with :func:`platoon_gym.train.policies.load_policy`
    (baseline names and run folders / model.zip files; ``trust``: also files that would run code,
    see its docstring); raises ValueError naming a bad spec."""
    if not specs:
        raise ValueError("no policies to evaluate: pass at least one baseline name or model path")
    policies: dict[str, Any] = {}
    for spec in specs:
        try:
            safe = str(spec).startswith(SAFE_PREFIX)
            policy = load_policy(str(spec)[len(SAFE_PREFIX):] if safe else spec, dt=dt, trust=trust)
            if safe:
                policy = SafePolicy(policy, dt=dt)
        except Exception as exc:  # any failure to load is the spec's fault here: say which one
            from platoon_gym.baselines import BASELINE_NAMES

            path_like = "/" in str(spec) or str(spec).endswith(".zip")
            hint = "" if path_like else f" (baselines: {', '.join(BASELINE_NAMES)})"
            raise ValueError(f"policy {spec!r}: {exc}{hint}") from None
        name = str(getattr(policy, "name", "") or Path(spec).name)
        base, k = name, 2
        while name in policies:
            name, k = f"{base}#{k}", k + 1
        policies[name] = policy
    return policies


class EnvByEnv:
    """A learned policy's ``predict`` on a batch of envs that gives every env the actions it gets alone.

    torch's float32 matmul (MKL on CPU) rounds a row's result differently with the number of rows in the
    call: the one-output layer of a local policy for any count, every layer for a one-row call (a
    centralised policy's single env). So the whole batch in one network call would not reproduce the
    numbers of one env at a time; here each env's rows go through the network in a call of their own,
    with the single env's shape. For SB3's Gaussian actor-critic (PPO, A2C) with a plain MLP the layers
    are called directly, as the torch functions their modules call (SB3's ``predict`` costs ~0.2 ms a
    call, a module call more than these small products; deterministic, SB3's action is the actor's mean,
    clipped to the action space, as here); any other model calls the policy's ``predict`` once per env.
    The analytic baselines compute row by row in numpy and need no wrapper.
    """

    stateful = False

    def __init__(self, policy: LearnedPolicy) -> None:
        self.policy = policy
        self.name = policy.name
        # a run folder loads as the SB3 policy itself; a trusted bare zip as the algorithm holding it
        self._actor = getattr(policy.model, "policy", policy.model)
        self._layers = self._plain_layers(self._actor)

    @staticmethod
    def _plain_layers(sb3: Any) -> list[tuple[Callable, tuple]] | None:
        """The actor's layers in call order (forward_actor's policy_net, then action_net) as (torch function,
        its parameters) when the deterministic action is exactly action_net(policy_net(flatten(obs))) of plain
        Linear / Tanh / ReLU modules without hooks; else None."""
        import torch as th
        from stable_baselines3.common.distributions import DiagGaussianDistribution
        from stable_baselines3.common.policies import ActorCriticPolicy
        from stable_baselines3.common.torch_layers import FlattenExtractor, MlpExtractor

        if not (isinstance(sb3, ActorCriticPolicy) and isinstance(sb3.action_dist, DiagGaussianDistribution)
                and not sb3.use_sde and not sb3.squash_output and type(sb3.pi_features_extractor) is FlattenExtractor
                and type(sb3.mlp_extractor) is MlpExtractor and type(sb3.mlp_extractor.policy_net) is th.nn.Sequential):
            return None
        layers = []
        for module in [*sb3.mlp_extractor.policy_net, sb3.action_net]:
            if module._forward_hooks or module._forward_pre_hooks:
                return None
            if type(module) is th.nn.Linear and module.bias is not None:
                # what F.linear calls for a 2-D input with a bias (ATen's linear), without its per-call transpose
                layers.append((lambda h, bias, weight_t, addmm=th.addmm: addmm(bias, h, weight_t),
                               (module.bias, module.weight.t())))
            elif type(module) is th.nn.Linear:
                layers.append((th.nn.functional.linear, (module.weight, None)))
            elif type(module) is th.nn.Tanh:
                layers.append((th.tanh, ()))
            elif type(module) is th.nn.ReLU and not module.inplace:
                layers.append((th.relu, ()))
            else:
                return None
        return layers

    def __repr__(self) -> str:
        return repr(self.policy)

    def predict(self, observation: np.ndarray, state: Any = None, episode_start: Any = None,
                deterministic: bool = True) -> tuple[np.ndarray, None]:
        obs = np.asarray(observation)
        policy = self.policy
        if obs.ndim != 3:  # one env (or a shape the policy itself rejects)
            return policy.predict(observation, state, episode_start, deterministic)
        wrong_length = policy.setup != "local" and obs.shape[-2] != policy.n_followers
        if self._layers is None or not deterministic or wrong_length:  # wrong_length: the policy's own error
            return np.stack([policy.predict(one, None, None, deterministic)[0] for one in obs]), None
        import torch as th

        obs = validate_observation(obs)
        # the rows of one env's network call: a local policy maps each follower row alone, but a single env
        # calls it with all of its followers at once; a centralised one takes an env as one row
        local = policy.setup == "local"
        x = policy._network_input(obs.reshape(-1, 1 if local else policy.n_followers, N_FEATURES))  # elementwise
        actor = self._actor
        if actor.training:  # as SB3's predict (set_training_mode walks every module: only when needed)
            actor.set_training_mode(False)
        with th.no_grad():
            # flattening is a reshape: done once for all rows; each env's slice then runs the network alone
            features = th.flatten(th.as_tensor(x, device=actor.device).float(), start_dim=1)
            means = []
            for h in features.split(obs.shape[1] if local else 1):
                for layer, parameters in self._layers:
                    h = layer(h, *parameters)
                means.append(h)
        space = actor.action_space
        network = np.clip(th.cat(means).cpu().numpy().reshape((-1, *space.shape)), space.low, space.high)
        return np.asarray(policy.io.env_action(network.reshape(obs.shape[:-1]), obs), dtype=np.float64), None


def batch_runner(policy: Any) -> Any:
    """The object whose batched ``predict`` equals ``policy``'s env by env (:class:`EnvByEnv` for a learned policy,
    also behind the safety filter)."""
    if isinstance(policy, SafePolicy) and isinstance(policy.policy, LearnedPolicy):
        runner = copy.copy(policy)
        runner.policy = EnvByEnv(policy.policy)
        return runner
    return EnvByEnv(policy) if isinstance(policy, LearnedPolicy) else policy


# --- the run ------------------------------------------------------------------------------

#: rows of one batch at most: a group of cases larger than this runs as several batches, so that the progress
#: bar moves and an interrupt loses little; the recorded trajectories of a batch take
#: rows x steps x trucks x 12 float64 (128 x 401 x 10 x 12 x 8 B = 49 MB)
MAX_BATCH_ROWS = 128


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


def case_record(case: Case, name: str, traj: Any) -> dict[str, Any]:
    """The record of one finished episode: case fields + :func:`episode_metrics` + the realised tau."""
    return {"policy": name, "case": case.id, **dataclasses.asdict(case), "status": "ok", "error": "",
            **episode_metrics(traj), "tau": np.asarray(traj.parameters["tau"]).tolist()}


def error_record(case: Case, name: str, exc: Exception) -> dict[str, Any]:
    """The record of an episode the policy could not drive."""
    return {"policy": name, "case": case.id, **dataclasses.asdict(case), "status": "error",
            "error": f"{type(exc).__name__}: {exc}"}


def run_case(case: Case, policy: Any, name: str, dt: float, env: PlatoonEnv | None = None) -> tuple[dict, Any]:
    """One episode in one env: (record = case fields + :func:`episode_metrics`, trajectory)."""
    env = env if env is not None else PlatoonEnv(**case_env_kwargs(case, dt))
    traj = rollout(env, policy, seed=case.seed, label=name)
    return case_record(case, name, traj), traj


def case_batches(cases: Sequence[Case], dt: float, max_rows: int | None = None) -> list[tuple[dict, list[int]]]:
    """(shared PlatoonEnv arguments, indices into ``cases``) of every batch: the cases grouped by the
    settings that the rows of one batch share (:data:`platoon_gym.config.ROW_SHARED`, as validated),
    each group in suite order and cut into batches of at most ``max_rows`` (None: :data:`MAX_BATCH_ROWS`);
    groups in order of first case. A case whose arguments are invalid raises here, as its env would."""
    max_rows = MAX_BATCH_ROWS if max_rows is None else max_rows
    if isinstance(max_rows, bool) or not isinstance(max_rows, (int, np.integer)) or max_rows < 1:
        raise ValueError(f"max_rows must be an integer >= 1, got {max_rows!r}")
    groups: dict[tuple, list[int]] = {}
    for i, case in enumerate(cases):
        groups.setdefault(env_config(case_env_kwargs(case, dt)).shared(), []).append(i)
    return [(dict(zip(ROW_SHARED, shared)), rows[k : k + max_rows])
            for shared, rows in groups.items() for k in range(0, len(rows), max_rows)]


def _run_batch(policy: Any, name: str, cases: Sequence[Case], shared: dict, dt: float,
               keep: set[str]) -> Iterable[tuple[dict[str, Any], Any]]:
    """(record, trajectory or None) of every case of one batch, in order, the trajectory only for a case in
    ``keep``: a policy that cannot drive the batch (e.g. a centralised one on another length) gives every case
    an error record with its message."""
    try:
        result = batch_rollout(policy, per_env_kwargs=[case_env_kwargs(case, dt) for case in cases],
                               seeds=[case.seed for case in cases], label=name, **shared)
    except KeyboardInterrupt:
        raise
    except Exception as exc:
        for case in cases:
            yield error_record(case, name, exc), None
        return
    metrics = batch_episode_metrics(result)
    tau = np.asarray(result.trajectory.parameters["tau"])
    for i, case in enumerate(cases):
        traj = result.episode(i) if case.id in keep or metrics[i] is None else None
        try:
            # an episode the batched metrics left out (non-finite signals): its own metrics raise its error
            episode = metrics[i] if metrics[i] is not None else episode_metrics(traj)
            record = {"policy": name, "case": case.id, **dataclasses.asdict(case), "status": "ok", "error": "",
                      **episode, "tau": tau[i].tolist()}
        except KeyboardInterrupt:
            raise
        except Exception as exc:  # metrics of this episode undefined: the one case fails, as in its own env
            record, traj = error_record(case, name, exc), None
        yield record, traj if case.id in keep else None


def _batch_job(policy: Any, name: str, cases: Sequence[Case], shared: dict, dt: float,
               keep: set[str]) -> list[tuple[dict[str, Any], Any]]:
    """:func:`_run_batch` as a job (train.jobs), as a list: (record, trajectory) of every case, the trajectory
    only for a case in ``keep`` (the others need not travel back from the worker)."""
    return list(_run_batch(policy, name, cases, shared, dt, keep))


def batch_episode_metrics(result: BatchRollout) -> list[dict[str, Any] | None]:
    """:func:`platoon_gym.metrics.episode_metrics` of every episode of a batch, the same numbers computed
    with the batched metric functions on the rows that ran the same number of steps at once (one call per
    length instead of ~40 small ones per episode). None for an episode whose e, a or u is not finite
    (its own episode_metrics raises the error)."""
    t = result.trajectory
    out: list[dict[str, Any] | None] = [None] * len(result)
    lengths = np.asarray(result.lengths)
    for k in np.unique(lengths):
        rows = np.flatnonzero(lengths == k)
        k = int(k)
        sub = Trajectory(  # the rows of length k, cut as BatchRollout.episode cuts each of them
            time=t.time[: k + 1], **{f: getattr(t, f)[rows, : k + 1] for f in SAMPLED_FIELDS},
            **{f: getattr(t, f)[rows, :k] for f in (*INPUT_FIELDS, *PER_STEP_FIELDS)},
            terminated=np.asarray(t.terminated)[rows], parameters={n: v[rows] for n, v in t.parameters.items()},
            dt=t.dt, label=t.label)
        for i, record in zip(rows, _same_length_metrics(sub, k)):
            out[i] = record
    return out


#: episode_metrics' default string-stability tolerance, read from its signature so the two cannot part
STRING_STABILITY_TOLERANCE = inspect.signature(episode_metrics).parameters["tolerance"].default


def _same_length_metrics(traj: Trajectory, k: int) -> list[dict[str, Any] | None]:
    """episode_metrics (default arguments) of each row of a batch whose rows all ran ``k`` steps."""
    m = traj.gap.shape[-1]
    signals = {"e": np.asarray(traj.spacing_error, float), "a": np.asarray(traj.acceleration, float),
               "u": np.asarray(traj.u_commanded, float)}
    finite = np.logical_and.reduce([np.all(np.isfinite(x), axis=(-2, -1)) for x in signals.values()])
    ratios, pair_lists = {}, {}
    for quantity in QUANTITIES:
        for norm in NORMS:
            key = f"{quantity}_{norm}"
            ratios[key] = pair_ratios(signals[quantity], norm, DEFAULT_NOISE_FLOORS[quantity], FIRST_PAIR[quantity])
            pair_lists[key] = [(i - 1, i) for i in range(FIRST_PAIR[quantity], m + 1)]
    # string_stability's verdict: the first largest defined ratio in its order (quantity, norm, pair)
    keys = [key for key in ratios for _ in pair_lists[key]]
    pairs = [pair for key in ratios for pair in pair_lists[key]]
    every = np.concatenate([ratios[key] for key in ratios], axis=-1)
    undefined = np.isnan(every)
    n_undefined = undefined.sum(axis=-1)
    worst_index = np.argmax(np.where(undefined, -np.inf, every), axis=-1) if every.shape[-1] else None
    e_peak, e_rms = spacing_error_peak(traj), spacing_error_rms(traj)
    saturation, effort, jerk = saturation_fraction(traj), control_effort(traj), jerk_rms(traj)
    a_peak, u_peak = peak(signals["a"]), peak(signals["u"])
    tails = {f"head_to_tail_{q}_{norm}": head_to_tail_ratio(signals[q], norm, DEFAULT_NOISE_FLOORS[q]) if m >= 2
             else np.full(len(finite), np.nan) for q in QUANTITIES for norm in NORMS}
    gap, collision = minimum_gap(traj), collided(traj)
    returns = np.sum(np.asarray(traj.reward, dtype=float), axis=-1)
    energy = energy_arrays(traj)
    out: list[dict[str, Any] | None] = []
    for r in range(len(finite)):
        if not finite[r]:
            out.append(None)
            continue
        vacuous = every.shape[-1] == int(n_undefined[r])
        worst = float("nan") if vacuous else float(every[r, worst_index[r]])
        record: dict[str, Any] = {
            "label": traj.label, "n_trucks": m, "n_steps": k, "dt": float(traj.dt),
            "spacing_error_peak_max": float(np.max(e_peak[r, 1:], initial=0.0)),
            "spacing_error_rms_max": float(np.max(e_rms[r, 1:], initial=0.0)),
            "spacing_error_peak": e_peak[r].tolist(), "spacing_error_rms": e_rms[r].tolist(),
            "acceleration_peak": a_peak[r].tolist(), "input_peak": u_peak[r].tolist(),
        }
        record.update({f"ratio_{key}": ratio[r].tolist() for key, ratio in ratios.items()})
        record.update({key: float(tail[r]) for key, tail in tails.items()})
        record.update({
            "string_stable": bool(vacuous or worst <= 1.0 + STRING_STABILITY_TOLERANCE), "string_stability_vacuous":
            vacuous, "worst_ratio": worst, "worst_ratio_quantity": "" if vacuous else keys[worst_index[r]],
            "worst_ratio_pair": [] if vacuous else list(pairs[worst_index[r]]),
            "n_undefined_ratios": int(n_undefined[r]), "minimum_gap": float(gap[r]), "collided": bool(collision[r]),
            "terminated": bool(np.asarray(traj.terminated)[r]),
            "saturation_fraction_max": float(np.max(saturation[r, 1:], initial=0.0)),
            "saturation_fraction": saturation[r].tolist(),
            "control_effort_max": float(np.max(effort[r, 1:], initial=0.0)), "control_effort": effort[r].tolist(),
            "jerk_rms_max": float(np.max(jerk[r, 1:], initial=0.0)), "jerk_rms": jerk[r].tolist(),
            "return": float(returns[r]),
        })
        record.update(energy_record(energy, r))
        out.append(record)
    return out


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
                            _batch_job, runner, name, batch, shared, suite_obj.dt, keep,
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
            _sweep_group, [dict(sweep.env) for sweep in group], runner, first.omegas, amplitude=first.amplitude,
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
                _batch_job, policy, name, batch, shared, suite.dt, keep)
    queued = {i: _queue_policy(jobs, name, policy, suite, gifs, here=False) for i, (name, policy) in baselines.items()}
    return queued, batches


def sweep_groups(sweeps: Sequence[Sweep]) -> list[list[Sweep]]:
    """The suite's sweeps grouped by their settings (frequencies, amplitude, settle times, periods), in suite
    order: a policy's sweeps of one group run in the same batches (:func:`empirical_string_gains`)."""
    groups: dict[tuple, list[Sweep]] = {}
    for sweep in sweeps:
        key = (tuple(sweep.omegas), sweep.amplitude, sweep.settle_time, sweep.n_periods, sweep.max_settle_time)
        groups.setdefault(key, []).append(sweep)
    return list(groups.values())


def _sweep_group(envs: list[dict[str, Any]], policy: Any, omegas: Sequence[float],
                 **options: Any) -> list[FrequencyResponse | Exception]:
    """The responses of one policy on the platoons of a sweep group, in the same batches; if that fails (a policy
    that cannot drive one of them), each platoon alone, so that only the failing ones give their error."""
    try:
        return empirical_string_gains(envs, policy, omegas, **options)
    except Exception:
        out: list[FrequencyResponse | Exception] = []
        for env in envs:
            try:
                out.append(empirical_string_gain(env, policy, omegas, **options))
            except Exception as exc:
                out.append(exc)
        return out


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
