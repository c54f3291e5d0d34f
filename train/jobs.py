"""A second process for the independent parts of an evaluation (:mod:`train.evaluate`):
the analytic baselines' episodes and frequency sweeps, the animations and the
figures run there while the learned policies' episodes run here, on the
machine's second core.

A job is a module-level function of picklable arguments whose result depends on
its arguments alone (it may write a file), so where it runs does not change what
it gives. :meth:`Jobs.submit` queues it for the worker process; whoever needs a
job's result first runs it: :meth:`Jobs.wait` and :meth:`Jobs.as_completed` take
back the jobs the worker has not started (from the last submitted on, while the
worker goes on from the first) and run them here, so neither side idles while
the other has work. Without a
worker (one CPU, ``processes=False``, a start that failed) every job runs here,
when it is waited for; a worker that dies has its jobs run here too.

The worker is forked while this process holds nothing that a fork can break (no
torch, no thread beside the main one: it then starts at once, with every module
already imported); otherwise it is spawned (a fresh interpreter, ~1.5 s of
imports on the other core). It ignores Ctrl-C, which is this process's to handle
(an interrupted run still writes its partial report, with the worker's help).
"""

from __future__ import annotations

import concurrent.futures
import multiprocessing
import os
import signal
import sys
import threading
from concurrent.futures.process import BrokenProcessPool
from typing import Any, Callable, Iterator


class Job:
    """One submitted job: its function and arguments, and the worker's future (None: runs here)."""

    __slots__ = ("fn", "args", "kwargs", "future", "done", "value", "error")

    def __init__(self, fn: Callable[..., Any], args: tuple, kwargs: dict) -> None:
        self.fn, self.args, self.kwargs = fn, args, kwargs
        self.future: concurrent.futures.Future | None = None
        self.done, self.value, self.error = False, None, None

    def _run_here(self) -> None:
        try:
            self.value = self.fn(*self.args, **self.kwargs)
        except KeyboardInterrupt:
            raise
        except Exception as exc:  # the job's own failure: raised where its result is asked for
            self.error = exc
        self.done = True

    def result(self) -> Any:
        """The job's return value (running it here if the worker has not started it); raises its exception."""
        if not self.done:
            if self.future is not None and not self.future.cancel():
                try:
                    ok, outcome = self.future.result()
                except Exception:  # the job's own errors come back as values (_call): this is the transport's
                    # (worker gone, arguments or result not picklable): run the job here
                    self.future = None
                    self._run_here()
                else:
                    self.value, self.error = (outcome, None) if ok else (None, outcome)
                    self.done = True
            else:
                self.future = None
                self._run_here()
        if self.error is not None:
            raise self.error
        return self.value


def _call(fn: Callable[..., Any], args: tuple, kwargs: dict) -> tuple[bool, Any]:
    """In the worker: (True, value) or (False, the job's exception), so that a job's failure is told apart from
    the transport's."""
    try:
        return True, fn(*args, **kwargs)
    except Exception as exc:
        return False, exc


def _worker_start() -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's: it stops the run and writes the report
    signal.signal(signal.SIGTERM, signal.SIG_DFL)  # not the handler the parent may have set before the fork
    _end_with_parent()


def _end_with_parent() -> None:
    """On Linux, have the kernel end the worker when its parent dies (a SIGKILL, or a SIGTERM the parent
    does not handle): a forked worker holds its queue's pipes open itself, so it would never notice."""
    if not sys.platform.startswith("linux"):
        return
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        PR_SET_PDEATHSIG = 1
        libc.prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
    except (OSError, AttributeError):  # no libc to ask: the worker then ends when its queue does
        pass
    if os.getppid() == 1:  # the parent died before the request: end now, as the kernel would have
        os._exit(0)


def _ready() -> bool:
    return True


def usable_cpus() -> int:
    """CPUs this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def _start_method() -> str:
    if ("fork" in multiprocessing.get_all_start_methods() and "torch" not in sys.modules
            and threading.active_count() == 1):
        return "fork"
    return "spawn"


class Jobs:
    """Jobs run by one worker process and by this one (see the module docstring). Use as a context manager:
    leaving it stops the worker (after the job it is running)."""

    def __init__(self, processes: bool = True) -> None:
        self._pool: concurrent.futures.ProcessPoolExecutor | None = None
        self._jobs: list[Job] = []
        if processes and usable_cpus() >= 2:
            try:
                self._pool = concurrent.futures.ProcessPoolExecutor(
                    max_workers=1, mp_context=multiprocessing.get_context(_start_method()), initializer=_worker_start)
                self._pool.submit(_ready)  # start the worker now: a spawned one imports while this process works
            except Exception:  # no worker (e.g. no semaphores in a sandbox): every job runs here
                self._pool = None

    @property
    def parallel(self) -> bool:
        """Whether a worker process takes jobs."""
        return self._pool is not None

    def submit(self, fn: Callable[..., Any], *args: Any, here: bool = False, **kwargs: Any) -> Job:
        """Queue ``fn(*args, **kwargs)``; ``here``: only this process runs it (it needs what this one holds)."""
        job = Job(fn, args, kwargs)
        if self._pool is not None and not here:
            try:
                job.future = self._pool.submit(_call, fn, args, kwargs)
            except (BrokenProcessPool, RuntimeError):  # the worker died: this and every later job run here
                self._pool.shutdown(wait=False)
                self._pool = None
        self._jobs.append(job)
        return job

    def wait(self, jobs: list[Job] | None = None) -> None:
        """Run or wait for ``jobs`` (None: every job submitted), without raising their errors (ask
        :meth:`Job.result`): the last ones not yet started by the worker run here first."""
        pending = [job for job in (self._jobs if jobs is None else jobs) if not job.done]
        for job in reversed(pending):
            if job.future is None or job.future.cancel():
                job.future = None
                job._run_here()
        for job in pending:
            try:
                job.result()
            except Exception:
                pass

    def as_completed(self, jobs: list[Job]) -> Iterator[Job]:
        """Yield each of ``jobs`` once it is done (in no set order), working meanwhile: a job only this process
        runs (in the given order), else the last one the worker has not begun; waits only while the worker
        runs the rest."""
        pending = list(jobs)
        while pending:
            ready = [job for job in pending if job.done or (job.future is not None and job.future.done())]
            if not ready:
                own = next((job for job in pending if job.future is None), None)
                if own is None:
                    own = next((job for job in reversed(pending) if job.future.cancel()), None)
                if own is None:  # the worker has begun every one left: wait for the first to finish
                    concurrent.futures.wait([job.future for job in pending],
                                            return_when=concurrent.futures.FIRST_COMPLETED)
                    continue
                own.future = None
                own._run_here()
                ready = [own]
            for job in ready:
                pending.remove(job)
                yield job

    def stop_worker(self) -> None:
        """End the worker now, keeping what it finished; every job it had not finished runs here when asked
        for. After an interrupt: the worker may be deep in a batch no one needs any more, and the partial
        report's figures, queued behind it, would wait for it."""
        if self._pool is None:
            return
        for job in self._jobs:
            future = job.future
            if not job.done and future is not None and future.done() and not future.cancelled():
                try:
                    ok, outcome = future.result()
                except Exception:  # the transport failed: the job runs here if asked for
                    continue
                job.value, job.error = (outcome, None) if ok else (None, outcome)
                job.done = True
        self.close(terminate=True)
        for job in self._jobs:
            if not job.done:
                job.future = None

    def close(self, terminate: bool = False) -> None:
        """Stop the worker after the job it is running, or (``terminate``: nobody needs that job any more,
        e.g. after an interrupt) at once."""
        if self._pool is not None:
            if terminate:
                for process in list((getattr(self._pool, "_processes", None) or {}).values()):
                    process.terminate()
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None

    def __enter__(self) -> "Jobs":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
