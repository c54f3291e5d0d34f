"""Ray tasks for an evaluation (``train.evaluate --ray``).

:class:`RayJobs` has the interface of :class:`train.jobs.Jobs` and takes every
job of a batched evaluation: each policy's batch of each case group
(:func:`train.case_runs.case_batches`), its sweep groups, its animation and the
report's figures, each a Ray task, placed by Ray on whichever worker CPU of the
local instance or the cluster is free. So N worker CPUs run N jobs at once and
this process only hands them out and writes what comes back.

A job is a module-level function of picklable arguments whose result depends on
its arguments alone, so a task returns what the same call returns here, number
for number (the test compares the two reports). The policies travel as objects
(one copy each in Ray's object store, however many tasks use it), not as specs
to load again: a node needs platoon_gym installed, not the model files. A job
whose first argument is a :class:`pathlib.Path` writes that file (a figure): it
runs on the worker into a temporary file whose bytes come back and are written
here, at the path, when the job is waited for, so a cluster's nodes need not
see the report folder.
"""

from __future__ import annotations

import tempfile
from pathlib import Path
from typing import Any, Callable, Iterator, Sequence

from platoon_gym.train import atomic
from platoon_gym.train.ray_cluster import cancel_unfinished, connect

__all__ = ["RayJob", "RayJobs"]

#: times Ray runs a task again whose worker process or node died under it
TASK_RETRIES = 2


def _call(fn: Callable[..., Any], first: Any, rest: tuple, kwargs: dict, file_name: str | None) -> tuple[bool, Any]:
    """In the Ray worker: (True, value) or (False, the job's exception) of ``fn(first, *rest, **kwargs)``, so that
    a job's failure comes back as the value it is (raised where its result is asked for, as
    :class:`train.jobs.Job` raises it). ``first`` is a top-level argument: Ray hands the task the object of a
    stored reference there (the policy, uploaded once), not the reference. ``file_name``: ``first`` was the
    path of the file the job writes; it writes a temporary file of that name instead, and the value is
    (fn's value, the file's bytes or None when it wrote none)."""
    try:
        if file_name is None:
            return True, fn(first, *rest, **kwargs)
        with tempfile.TemporaryDirectory(prefix="platoon-ray-job-") as folder:
            path = Path(folder) / file_name
            value = fn(path, *rest, **kwargs)
            return True, (value, path.read_bytes() if path.is_file() else None)
    except Exception as exc:
        return False, exc


class _RefState:
    """What :mod:`train.evaluate` reads of a job's ``future``: whether it is done (never cancelled from there)."""

    def __init__(self, ray: Any, ref: Any) -> None:
        self._ray, self._ref = ray, ref

    def done(self) -> bool:
        ready, _ = self._ray.wait([self._ref], timeout=0)
        return bool(ready)

    def cancel(self) -> bool:  # a task once submitted is Ray's; :meth:`RayJobs.close` cancels what is left
        return False


class RayJob:
    """One submitted job: its Ray object reference; ``result()`` waits for it and raises the job's exception."""

    __slots__ = ("ref", "future", "done", "value", "error", "path", "_ray")

    def __init__(self, ray: Any, ref: Any, path: Path | None = None) -> None:
        self._ray, self.ref, self.path = ray, ref, path
        self.future = _RefState(ray, ref)
        self.done, self.value, self.error = False, None, None

    def result(self) -> Any:
        if not self.done:
            ok, outcome = self._ray.get(self.ref)
            self.value, self.error = (outcome, None) if ok else (None, outcome)
            if ok and self.path is not None:  # the file the job wrote on the worker, written here
                self.value, data = outcome
                if data is not None:
                    self.path.parent.mkdir(parents=True, exist_ok=True)
                    atomic.write_file(self.path, lambda tmp: tmp.write_bytes(data))
            self.done = True
        if self.error is not None:
            raise self.error
        return self.value


class RayJobs:
    """Jobs as Ray tasks, with :class:`train.jobs.Jobs`' interface (``submit``, ``wait``, ``as_completed``,
    ``close``, ``parallel``). ``address``/``num_cpus``: as :func:`train.ray_cluster.connect` (None: a local instance of
    ``num_cpus`` CPUs, default all; an initialised Ray is used as it is). ``cpus_per_job``: CPUs Ray reserves
    per task, so how many run at once on a node. Use as a context manager: leaving it cancels the tasks not
    finished (an interrupt); Ray itself is left running for the next evaluation (it ends with the process)."""

    parallel = True

    def __init__(self, address: str | None = None, *, num_cpus: int | None = None, cpus_per_job: float = 1.0) -> None:
        if isinstance(cpus_per_job, bool) or not isinstance(cpus_per_job, (int, float)) or not cpus_per_job > 0:
            raise ValueError(f"cpus_per_job must be a number > 0, got {cpus_per_job!r}")
        self._ray = connect(address, num_cpus=num_cpus, feature="evaluate --ray")
        # torch in a task uses one thread per reserved CPU: Ray sets OMP_NUM_THREADS so for its workers.
        # Retries are for a worker or node lost mid-task only (a job's own exception is its value, see _call):
        # a job depends on its arguments alone and writes nothing but a temporary file, so running it again is safe
        self._task = self._ray.remote(num_cpus=cpus_per_job, max_retries=TASK_RETRIES)(_call)
        self._stored: dict[int, tuple[Any, Any]] = {}  # id(object) -> (object, its ref): one upload per policy
        self._jobs: list[RayJob] = []

    def _stored_ref(self, value: Any) -> Any:
        """``value`` put in the object store once (a policy shared by many tasks); plain values go as they are."""
        if value is None or isinstance(value, (str, int, float, bool, bytes)):
            return value
        kept = self._stored.get(id(value))
        if kept is None or kept[0] is not value:
            kept = self._stored[id(value)] = (value, self._ray.put(value))
        return kept[1]

    def submit(self, fn: Callable[..., Any], *args: Any, here: bool = False, **kwargs: Any) -> RayJob:
        """Run ``fn(*args, **kwargs)`` as a Ray task (a first argument that is a Path: see the module docstring).
        ``here`` (a learned policy, which the local worker process leaves to the process holding its model) is
        ignored: the task gets its own copy of the policy."""
        del here
        if not args:
            raise TypeError("RayJobs.submit needs the job's first argument (a policy, the envs, a case or a path)")
        path = args[0] if isinstance(args[0], Path) else None
        first = None if path is not None else self._stored_ref(args[0])
        ref = self._task.remote(fn, first, args[1:], kwargs, path.name if path is not None else None)
        job = RayJob(self._ray, ref, path)
        self._jobs.append(job)
        return job

    def wait(self, jobs: Sequence[RayJob] | None = None) -> None:
        """Wait for ``jobs`` (None: every job submitted), without raising their errors (ask ``result``); the files
        they wrote are in place after it."""
        pending = [job for job in (self._jobs if jobs is None else jobs) if not job.done]
        if pending:
            self._ray.wait([job.ref for job in pending], num_returns=len(pending))
        for job in pending:
            try:
                job.result()
            except Exception:
                pass

    def as_completed(self, jobs: Sequence[RayJob]) -> Iterator[RayJob]:
        """Yield each of ``jobs`` once its task is done, in the order they finish."""
        by_ref = {job.ref: job for job in jobs}
        pending = list(by_ref)
        while pending:
            ready, pending = self._ray.wait(pending, num_returns=1)
            for ref in ready:
                yield by_ref[ref]

    def stop_worker(self) -> None:
        """The local :class:`~platoon_gym.train.jobs.Jobs`' call after an interrupt; Ray's tasks run on
        their own CPUs and the report's new tasks do not queue behind them, so nothing to do here."""

    def close(self, terminate: bool = False) -> None:
        """Cancel the tasks not finished (after an interrupt: their results are of no use); ``terminate``:
        the local :class:`~platoon_gym.train.jobs.Jobs`' argument, the same here (ray_cluster.cancel_unfinished:
        not by force)."""
        refs = [job.ref for job in self._jobs if not job.done]
        if refs:
            cancel_unfinished(self._ray, refs)
        self._jobs, self._stored = [], {}

    def __enter__(self) -> "RayJobs":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

