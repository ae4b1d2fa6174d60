"""Ray, the optional engine behind :class:`~mcrl._core.executors.RayExecutor`: import, connect, run tasks.

Ray is imported only here and only when asked for, so mcrl works without it (``pip install 'mcrl[ray]'`` adds it).
Each task is one Ray task of one CPU, called as ``_call(function, task)``; a task whose worker process dies (killed,
out of memory, node lost) is rerun by Ray up to ``max_retries`` times from its inputs, which hold its seed, so the
rerun returns what the first attempt would have, and the driver keeps exactly one result per task.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Callable
from typing import Any

from mcrl._core.errors import McrlInputError, WorkersLost

INSTALL_HINT = "pip install 'mcrl[ray]'"


def import_ray():
    """The ``ray`` module, or McrlInputError with the install hint when it is not installed."""
    try:
        import ray
    except ImportError:
        raise McrlInputError(f"--executor ray needs Ray, which is not installed: {INSTALL_HINT}") from None
    return ray


def connect(address: str | None, workers: int | None) -> bool:
    """Join the cluster at ``address``, or start a local instance with ``workers`` CPUs when ``address`` is None.

    Returns True when this call started Ray (so the caller shuts it down), False when this process was already
    connected (a second executor, or a test fixture's instance).
    """
    ray = import_ray()
    if ray.is_initialized():
        return False
    address = address or os.environ.get("RAY_ADDRESS") or None  # Ray joins RAY_ADDRESS's cluster in any case
    if address is not None:
        check_reachable(address)
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    quiet = dict(logging_level=logging.ERROR, log_to_driver=False, configure_logging=True)
    try:
        if address is None:
            ray.init(num_cpus=workers or os.cpu_count() or 1, include_dashboard=False, **quiet)
        else:
            ray.init(address=address, **quiet)
    except (ConnectionError, RuntimeError, ValueError) as error:
        where = "a local Ray instance" if address is None else f"the Ray cluster at {address}"
        raise McrlInputError(f"cannot start or reach {where}: {' '.join(str(error).split())}") from None
    return True


REACH_SECONDS = 5.0
"""How long a cluster's address gets to accept a connection before the command gives up on it."""


def host_and_port(address: str) -> tuple[str, int] | None:
    """``(host, port)`` of a ``host:port`` or ``ray://host:port`` address; None for ``auto`` and other forms, which
    Ray resolves itself."""
    rest = address.removeprefix("ray://")
    host, sep, port = rest.rpartition(":")
    if not sep or not host or not port.isdigit():
        return None
    return host.strip("[]"), int(port)


def check_reachable(address: str) -> None:
    """McrlInputError when nothing accepts a connection at ``address`` within :data:`REACH_SECONDS` (``ray.init``
    would retry for minutes, printing Ray's own log lines)."""
    import socket

    target = host_and_port(address)
    if target is None:
        return
    try:
        with socket.create_connection(target, timeout=REACH_SECONDS):
            pass
    except OSError as error:
        reason = f"no answer in {REACH_SECONDS:g} s" if isinstance(error, TimeoutError) else \
            (error.strerror or str(error)).lower()
        raise McrlInputError(f"cannot reach the Ray cluster at {address}: nothing accepts a connection at "
                             f"{target[0]}:{target[1]} ({reason}); is the cluster running?") from None


def disconnect() -> None:
    import_ray().shutdown()


def cluster_cpus() -> int:
    """The CPUs of the connected cluster (at least 1)."""
    return max(1, int(import_ray().cluster_resources().get("CPU", 1)))


def _call(function: Callable[[Any], Any], task: Any) -> Any:
    return function(task)


_REMOTE: dict[str, Any] = {}


def remote_call():
    """``_call`` as a Ray remote function (made once per process)."""
    if "call" not in _REMOTE:
        _REMOTE["call"] = import_ray().remote(_call)
    return _REMOTE["call"]


def run_tasks(function: Callable[[Any], Any], tasks: list, workers: int, max_retries: int) -> list:
    """``[function(t) for t in tasks]`` as Ray tasks, at most ``workers`` in flight, results in task order.

    A task that raises is not retried and its error is raised here: McrlInputError as itself (one line for the
    CLI), anything else as Ray's error with the worker's traceback.
    """
    ray = import_ray()
    call = remote_call().options(num_cpus=1, max_retries=max_retries, retry_exceptions=False)
    results: list = [None] * len(tasks)
    position: dict[Any, int] = {}
    in_flight: list = []
    next_task = 0
    try:
        while next_task < len(tasks) or in_flight:
            while next_task < len(tasks) and len(in_flight) < workers:
                ref = call.remote(function, tasks[next_task])
                position[ref] = next_task
                in_flight.append(ref)
                next_task += 1
            done, in_flight = ray.wait(in_flight, num_returns=1)
            for ref in done:
                results[position.pop(ref)] = ray.get(ref)
    except ray.exceptions.RayTaskError as error:
        for ref in in_flight:
            ray.cancel(ref)
        if isinstance(error.cause, McrlInputError):
            raise McrlInputError(str(error.cause)) from None
        raise
    except ray.exceptions.WorkerCrashedError:
        for ref in in_flight:
            ray.cancel(ref)
        raise WorkersLost(f"a Ray worker died in each of {max_retries + 1} attempts at a task (killed, or out of "
                          "memory)") from None
    return results
