"""Ray tasks for the case groups of an evaluation (``train.evaluate --ray``).

:class:`RayJobs` takes the jobs :mod:`train.evaluate` would give its local
worker process (:class:`train.jobs.Jobs`) for the episodes and the frequency
sweeps: each job (one policy on one group of cases, :func:`train.evaluate.case_batches`,
or one policy's sweep group) is a Ray task, placed by Ray on whichever worker
of the local instance or the cluster is free. The figures and animations stay
with the local :class:`~train.jobs.Jobs`: they write into the report folder,
which a cluster's nodes may not see.

A job is a module-level function of picklable arguments whose result depends on
its arguments alone, so a task returns what the same call returns here, number
for number (the test compares the two reports). The policies travel as objects
(one copy each in Ray's object store, however many tasks use it), not as specs
to load again: a node needs platoon_gym installed, not the model files.
"""

from __future__ import annotations

from typing import Any, Callable, Iterator, Sequence

from platoon_gym.train.ray_cluster import connect

__all__ = ["RayJob", "RayJobs"]


def _call(fn: Callable[..., Any], first: Any, rest: tuple, kwargs: dict) -> tuple[bool, Any]:
    """In the Ray worker: (True, value) or (False, the job's exception) of ``fn(first, *rest, **kwargs)``, so that
    a job's failure comes back as the value it is (raised where its result is asked for, as
    :class:`train.jobs.Job` raises it). ``first`` is a top-level argument: Ray hands the task the object of a
    stored reference there (the policy, uploaded once), not the reference."""
    try:
        return True, fn(first, *rest, **kwargs)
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

    __slots__ = ("ref", "future", "done", "value", "error", "_ray")

    def __init__(self, ray: Any, ref: Any) -> None:
        self._ray, self.ref = ray, ref
        self.future = _RefState(ray, ref)
        self.done, self.value, self.error = False, None, None

    def result(self) -> Any:
        if not self.done:
            ok, outcome = self._ray.get(self.ref)
            self.value, self.error = (outcome, None) if ok else (None, outcome)
            self.done = True
        if self.error is not None:
            raise self.error
        return self.value


class RayJobs:
    """Jobs as Ray tasks, with :class:`train.jobs.Jobs`' interface (``submit``, ``wait``, ``as_completed``,
    ``close``). ``address``/``num_cpus``: as :func:`train.ray_cluster.connect` (None: a local instance of
    ``num_cpus`` CPUs, default all; an initialised Ray is used as it is). ``cpus_per_job``: CPUs Ray reserves
    per task, so how many run at once on a node. Use as a context manager: leaving it cancels the tasks not
    finished (an interrupt); Ray itself is left running for the next evaluation (it ends with the process)."""

    parallel = True

    def __init__(self, address: str | None = None, *, num_cpus: int | None = None, cpus_per_job: float = 1.0) -> None:
        if isinstance(cpus_per_job, bool) or not isinstance(cpus_per_job, (int, float)) or not cpus_per_job > 0:
            raise ValueError(f"cpus_per_job must be a number > 0, got {cpus_per_job!r}")
        self._ray = connect(address, num_cpus=num_cpus, feature="evaluate --ray")
        # torch in a task uses one thread per reserved CPU: Ray sets OMP_NUM_THREADS so for its workers
        self._task = self._ray.remote(num_cpus=cpus_per_job, max_retries=0)(_call)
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
        """Run ``fn(*args, **kwargs)`` as a Ray task. ``here`` (a learned policy, which the local worker process
        leaves to the process holding its model) is ignored: the task gets its own copy of the policy."""
        del here
        if not args:
            raise TypeError("RayJobs.submit needs the job's first argument (the policy, or a sweep group's envs)")
        job = RayJob(self._ray, self._task.remote(fn, self._stored_ref(args[0]), args[1:], kwargs))
        self._jobs.append(job)
        return job

    def wait(self, jobs: Sequence[RayJob] | None = None) -> None:
        """Wait for ``jobs`` (None: every job submitted), without raising their errors (ask ``result``)."""
        pending = [job for job in (self._jobs if jobs is None else jobs) if not job.done]
        if pending:
            self._ray.wait([job.ref for job in pending], num_returns=len(pending))

    def as_completed(self, jobs: Sequence[RayJob]) -> Iterator[RayJob]:
        """Yield each of ``jobs`` once its task is done, in the order they finish."""
        by_ref = {job.ref: job for job in jobs}
        pending = list(by_ref)
        while pending:
            ready, pending = self._ray.wait(pending, num_returns=1)
            for ref in ready:
                yield by_ref[ref]

    def close(self) -> None:
        """Cancel the tasks not finished (after an interrupt: their results are of no use)."""
        for job in self._jobs:
            if not job.done and not job.future.done():
                self._ray.cancel(job.ref, force=True)
        self._jobs, self._stored = [], {}

    def __enter__(self) -> "RayJobs":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

