"""A policy's episodes of a suite's cases: one env per case (:func:`run_case`), or the cases that can
share a batch as rows of :func:`platoon_gym.batch_rollout.batch_rollout` (:func:`case_batches`,
:func:`run_batch`); and its frequency sweeps, grouped by their settings (:func:`sweep_groups`).
Every record holds the case's fields and :func:`platoon_gym.metrics.episode_metrics`."""

from __future__ import annotations

import dataclasses
from typing import Any, Iterable, Sequence

import numpy as np

from platoon_gym.batch_rollout import batch_rollout
from platoon_gym.config import ROW_SHARED
from platoon_gym.env import PlatoonEnv
from platoon_gym.frequency_response import FrequencyResponse, empirical_string_gain, empirical_string_gains
from platoon_gym.metrics import episode_metrics
from platoon_gym.rollout import rollout
from platoon_gym.train.batch_metrics import batch_episode_metrics
from platoon_gym.train.suites import Case, Sweep, case_env_kwargs
from platoon_gym.vector_env import env_config

#: rows of one batch at most: a group of cases larger than this runs as several batches, so that the progress
#: bar moves and an interrupt loses little; the recorded trajectories of a batch take
#: rows x steps x trucks x 12 float64 (128 x 401 x 10 x 12 x 8 B = 49 MB)
MAX_BATCH_ROWS = 128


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


def run_batch(policy: Any, name: str, cases: Sequence[Case], shared: dict, dt: float,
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


def batch_job(policy: Any, name: str, cases: Sequence[Case], shared: dict, dt: float,
               keep: set[str]) -> list[tuple[dict[str, Any], Any]]:
    """:func:`run_batch` as a job (train.jobs), as a list: (record, trajectory) of every case, the trajectory
    only for a case in ``keep`` (the others need not travel back from the worker)."""
    return list(run_batch(policy, name, cases, shared, dt, keep))


def sweep_groups(sweeps: Sequence[Sweep]) -> list[list[Sweep]]:
    """The suite's sweeps grouped by their settings (frequencies, amplitude, settle times, periods), in suite
    order: a policy's sweeps of one group run in the same batches (:func:`empirical_string_gains`)."""
    groups: dict[tuple, list[Sweep]] = {}
    for sweep in sweeps:
        key = (tuple(sweep.omegas), sweep.amplitude, sweep.settle_time, sweep.n_periods, sweep.max_settle_time)
        groups.setdefault(key, []).append(sweep)
    return list(groups.values())


def sweep_group_responses(envs: list[dict[str, Any]], policy: Any, omegas: Sequence[float],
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
