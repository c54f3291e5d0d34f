"""Ray for platoon_gym: the optional import with a message naming the extra, the
connection to a local or existing cluster (refused quickly when the address is
unreachable), and :func:`run_jobs`, a list of independent jobs run as Ray tasks.

Nothing here is a scheduler of its own: Ray places the tasks, Tune the trials
(:mod:`platoon_gym.train.tune`), RLlib the rollouts (:mod:`platoon_gym.train.rllib_support`).

Addresses (``--ray-address``, or the ``RAY_ADDRESS`` variable Ray itself reads):

* none: a new local Ray instance on this machine (``ray.init()``), shut down at exit;
* ``HOST:PORT``: the GCS of a running cluster (``ray start --head`` prints it, port 6379);
* ``ray://HOST:PORT``: the Ray Client server of a cluster (port 10001);
* ``auto``: the cluster already running on this machine.

``ray.init`` waits a long time on an address where nothing answers, so a
``HOST:PORT`` is first probed with a TCP connect of :data:`PROBE_TIMEOUT_S`,
and then given :data:`INIT_TIMEOUT_S` to join: an address that does not
answer, or answers but is not Ray, is a :class:`RayAddressError` naming it
within 30 s.
"""

from __future__ import annotations

import os
import socket
import threading
from typing import Any, Callable, Sequence

__all__ = ["MissingExtraError", "RayAddressError", "connect", "import_ray", "probe_address", "run_jobs",
           "run_jobs_locally"]

#: seconds a TCP connect to the cluster's address may take before it is called unreachable
PROBE_TIMEOUT_S = 5.0
#: seconds ray.init may take to join a cluster that answered the probe: on a port that accepts
#: connections but is not a Ray GCS, ray.init retries for minutes (measured: over 2 min, no end)
INIT_TIMEOUT_S = 20.0
#: the ports Ray listens on when none is given: the GCS, and the Ray Client server (ray://)
DEFAULT_GCS_PORT = 6379
DEFAULT_CLIENT_PORT = 10001


class MissingExtraError(ImportError):
    """A feature needs an optional dependency that is not installed; the message names the extra."""


class RayAddressError(ConnectionError):
    """The Ray cluster address given cannot be reached (or is not an address)."""


def import_ray(feature: str = "this command", extra: str = "ray", module: str = "ray") -> Any:
    """The module ``module`` of Ray (``ray``, ``ray.tune``, ``ray.rllib``), or
    :class:`MissingExtraError` saying which extra to install."""
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError as exc:
        raise MissingExtraError(
            f"{feature} needs Ray, which is not installed ({exc}); install the extra: "
            f"pip install 'platoon-gym[{extra}]'") from None


def _host_port(address: str) -> tuple[str, int]:
    """(host, port) of ``HOST:PORT`` or ``ray://HOST:PORT`` (default ports as Ray's)."""
    client = address.startswith("ray://")
    rest = address[len("ray://"):] if client else address
    if "://" in rest or "/" in rest or not rest:
        raise RayAddressError(f"--ray-address {address!r} is not HOST:PORT, ray://HOST:PORT or 'auto'")
    if rest.startswith("["):  # [IPv6]:PORT
        host, _, tail = rest[1:].partition("]")
        port = tail[1:] if tail.startswith(":") else tail
    elif rest.count(":") == 1:
        host, port = rest.split(":")
    else:  # a bare host name, or a bare IPv6 address
        host, port = rest, ""
    port = port or str(DEFAULT_CLIENT_PORT if client else DEFAULT_GCS_PORT)
    if not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise RayAddressError(f"--ray-address {address!r}: expected HOST:PORT with a port in 1..65535")
    return host, int(port)


def probe_address(address: str, timeout_s: float = PROBE_TIMEOUT_S) -> None:
    """Raise :class:`RayAddressError` unless a TCP connection to ``address`` opens within ``timeout_s``."""
    host, port = _host_port(address)
    try:
        with socket.create_connection((host, port), timeout=timeout_s):
            pass
    except OSError as exc:  # refused, timed out, unknown host, no route
        reason = "timed out" if isinstance(exc, socket.timeout) else (exc.strerror or type(exc).__name__)
        raise RayAddressError(
            f"cannot reach a Ray cluster at {address!r} ({host}:{port}: {reason} within {timeout_s:g} s); "
            "start one with `ray start --head` and pass the address it prints, or leave --ray-address out "
            "for a local Ray instance") from None


def connect(address: str | None = None, *, num_cpus: int | None = None, feature: str = "this command",
            extra: str = "ray") -> Any:
    """The ``ray`` module, initialised: joined to the cluster at ``address`` (probed
    first), or a new local instance with ``num_cpus`` (default: all cores) when
    ``address`` and ``RAY_ADDRESS`` are unset. An initialised Ray is left as it is."""
    ray = import_ray(feature, extra)
    if ray.is_initialized():
        return ray
    address = address or os.environ.get("RAY_ADDRESS") or None
    if address is None or address == "local":
        # no dashboard: on a small machine its processes cost memory and a core, and nothing here reads it
        ray.init(address="local", num_cpus=num_cpus, include_dashboard=False)
        return ray
    if num_cpus is not None:
        raise ValueError("num_cpus applies to a local Ray instance only; a cluster has the CPUs it was started with")
    if address != "auto":
        probe_address(address)
    _init_within(ray, address, INIT_TIMEOUT_S)
    return ray


def _init_within(ray: Any, address: str, timeout_s: float) -> None:
    """``ray.init(address)`` in a daemon thread, given up after ``timeout_s`` (the
    thread is left behind: ray.init cannot be cancelled, and a daemon thread
    does not keep the process from exiting)."""
    done, errors = threading.Event(), []

    def join_cluster() -> None:
        try:
            ray.init(address=address)
        except BaseException as exc:  # noqa: BLE001 - handed to the caller's thread
            errors.append(exc)
        finally:
            done.set()

    threading.Thread(target=join_cluster, name="ray-init", daemon=True).start()
    if not done.wait(timeout_s):
        raise RayAddressError(f"no Ray cluster answered at {address!r} within {timeout_s:g} s (the address accepts "
                              "connections but did not answer as a Ray GCS; is it the cluster's GCS port, 6379 "
                              "unless `ray start --port` set another?)")
    if errors:
        if isinstance(errors[0], ConnectionError):  # 'auto' with no cluster here
            raise RayAddressError(f"cannot connect to a Ray cluster at {address!r}: {errors[0]}") from None
        raise errors[0]


def _call(job: Callable[[], Any]) -> Any:
    return job()


def run_jobs(jobs: Sequence[Callable[[], Any]], *, address: str | None = None, num_cpus: int | None = None,
             cpus_per_job: float = 1.0) -> list[Any]:
    """``[job() for job in jobs]``, each job a Ray task; the results in the order of ``jobs``.

    Each job is a picklable callable without arguments (a module-level function,
    or ``functools.partial`` of one with picklable arguments: e.g. one group of
    evaluation cases and the policy specs to load). A job runs in a Ray worker
    process that imports platoon_gym itself, so on a cluster every node needs the
    project installed. Ray is joined or started by :func:`connect` (``address``,
    ``num_cpus``) unless it is initialised already. ``cpus_per_job`` is the CPUs
    Ray reserves for each task: how many run at once on a node. A job that
    raises makes this raise the same exception type (Ray's ``RayTaskError``
    subclasses it) after the other tasks are cancelled; tasks are not retried,
    so a job runs at most once. The jobs should not depend on the process they run
    in (globals, working directory): then the results equal :func:`run_jobs_locally`'s.
    """
    jobs = list(jobs)
    if not all(callable(job) for job in jobs):
        raise TypeError("run_jobs takes a sequence of callables without arguments")
    if not jobs:
        return []
    ray = connect(address, num_cpus=num_cpus, feature="run_jobs")
    task = ray.remote(num_cpus=cpus_per_job, max_retries=0)(_call)
    refs = [task.remote(job) for job in jobs]
    try:
        return ray.get(refs)
    except BaseException:  # an error or Ctrl-C: the tasks still queued or running are of no use
        cancel_unfinished(ray, refs)
        raise


def cancel_unfinished(ray: Any, refs: Sequence[Any]) -> None:
    """Cancel the tasks of ``refs`` that have not finished: queued ones never run, running ones get a
    KeyboardInterrupt. Not by force: Ray 2.60 aborts the driver process ("Check failed: ... Tried to
    complete task that was not pending", seen in CI) when a task is force-cancelled while its
    result is on its way back."""
    _, unfinished = ray.wait(list(refs), num_returns=len(refs), timeout=0)
    for ref in unfinished:
        ray.cancel(ref, force=False)


def run_jobs_locally(jobs: Sequence[Callable[[], Any]]) -> list[Any]:
    """What :func:`run_jobs` returns, computed in this process one job after another."""
    return [job() for job in jobs]
