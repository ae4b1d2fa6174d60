"""Where independent pieces of work run: this machine's cores (:class:`LocalExecutor`) or a Ray cluster
(:class:`RayExecutor`), behind one method, ``map(function, tasks) -> list`` in task order.

A task is everything one piece of work needs (an env, a policy, a child :class:`~numpy.random.SeedSequence`, a
Parquet file name); ``function(task)`` returns its result. Nothing random is decided by the executor: every task
carries its own seed, spawned from the run's seed before any task starts, and results are combined in task order.
So the result of a job is the same on any executor and any number of workers (docs/scaling.md).

Local threads or processes? The compiled kernels release the GIL (``nogil=True``), so threads run them in
parallel at no cost: no process start-up, no copying of arrays. The generic Gymnasium path steps a Python env and
holds the GIL, so threads would take turns on one core; that work goes to a pool of processes (``spawn`` start
method: a fresh interpreter, safe with the thread pools and numba state of the parent). The caller says which kind
of work it is with ``holds_gil``; a Ray task is always a worker process.

Functions and tasks cross process boundaries by Python's own serialisation (``multiprocessing``'s, or Ray's
cloudpickle): functions must be importable top-level functions (or ``functools.partial`` of one) and tasks plain
data. Nothing read from a user's file is ever unpickled.
"""

from __future__ import annotations

import multiprocessing
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from typing import Any, Protocol

from mcrl._core.checks import check_optional_positive_int
from mcrl._core.errors import McrlInputError, WorkersLost
from mcrl._core.threads import thread_pool

EXECUTORS = ("local", "ray")


class Executor(Protocol):
    """What mcrl's parallel jobs need from an executor."""

    name: str
    workers: int

    def map(self, function: Callable[[Any], Any], tasks: Sequence[Any], *, holds_gil: bool = False) -> list:
        """``[function(t) for t in tasks]``, run in parallel, results in task order."""
        ...

    def close(self) -> None: ...


def check_workers(workers: int | None, name: str = "workers") -> int | None:
    return check_optional_positive_int(workers, name)


_PROCESS_POOLS: dict[int, ProcessPoolExecutor] = {}


def process_pool(workers: int) -> ProcessPoolExecutor:
    """The process-wide pool of ``workers`` spawned processes (kept: a spawned worker takes ~1 s to import mcrl)."""
    if workers not in _PROCESS_POOLS:
        _PROCESS_POOLS[workers] = ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"))
    return _PROCESS_POOLS[workers]


def run_in_processes(function: Callable[[Any], Any], tasks: list, workers: int, max_retries: int) -> list:
    """``[function(task) for task in tasks]`` on the pool of ``workers`` processes. When a worker process dies
    (killed, out of memory) the pool is replaced and the tasks without a result are run again, up to
    ``max_retries`` times: each task carries its seed, so a rerun returns what the lost attempt would have, and
    each task's result is kept once. A task that raises is not rerun: the first such error in task order is raised.
    """
    results: dict[int, Any] = {}
    for _ in range(max_retries + 1):
        pool = process_pool(workers)
        futures = {i: pool.submit(function, tasks[i]) for i in range(len(tasks)) if i not in results}
        wait(futures.values())
        died = False
        for i, future in futures.items():
            error = future.exception()
            if isinstance(error, BrokenProcessPool):
                died = True
                unreadable = error.__cause__  # the pool broke reading a result back, not for a death: no retry
                if unreadable is not None:
                    drop_pool(workers)
                    raise RuntimeError(f"task {i}: its result or error could not be read back from its worker "
                                       f"process ({last_line(unreadable)})"
                                       ) from unreadable
            elif error is not None:
                raise error
            else:
                results[i] = future.result()
        if not died:
            return [results[i] for i in range(len(tasks))]
        drop_pool(workers)  # a worker died: the pool is broken, the next attempt starts a fresh one
    raise WorkersLost(f"a worker process died in each of {max_retries + 1} attempts at {len(tasks) - len(results)} "
                      f"of {len(tasks)} tasks (killed, or out of memory)")


def last_line(error: BaseException) -> str:
    """The last non-blank line of a remote traceback: the exception that could not be read back."""
    lines = [line.strip() for line in str(error).splitlines() if line.strip().strip("'")]
    return lines[-1] if lines else type(error).__name__


def drop_pool(workers: int) -> None:
    """Forget the pool of ``workers`` processes and let it go without waiting for its tasks."""
    pool = _PROCESS_POOLS.pop(workers, None)
    if pool is not None:
        pool.shutdown(wait=False, cancel_futures=True)


def terminate_process_pools() -> None:
    """Stop every worker process of this process's pools at once (a command ended by a signal must not leave
    them running: they would hold its stdout and stderr open, with no parent)."""
    for workers, pool in list(_PROCESS_POOLS.items()):
        for process in list((getattr(pool, "_processes", None) or {}).values()):  # no public way before 3.14
            process.terminate()
        _PROCESS_POOLS.pop(workers, None)
        pool.shutdown(wait=True, cancel_futures=True)  # its queues closed: no semaphore left to the tracker


class LocalExecutor:
    """This machine's cores: threads for compiled work, spawned processes for work that holds the GIL.

    Args:
        workers: parallel tasks at most (default ``MCRL_THREADS`` or the machine's cores); 1 runs every task in the
            calling thread, in order.
        max_retries: how many times the tasks of a worker process that died are rerun in a fresh pool (processes
            only; a task that raises is not retried: bad input fails at once).
    """

    name = "local"

    def __init__(self, workers: int | None = None, *, max_retries: int = 3) -> None:
        from mcrl._core.threads import default_threads

        self.workers = check_workers(workers) or default_threads()
        self.max_retries = check_max_retries(max_retries)

    def map(self, function: Callable[[Any], Any], tasks: Sequence[Any], *, holds_gil: bool = False) -> list:
        tasks = list(tasks)
        workers = min(self.workers, len(tasks))
        if workers <= 1:
            return [function(task) for task in tasks]
        if not holds_gil:
            return list(thread_pool(workers, for_tasks=True).map(function, tasks))
        return run_in_processes(function, tasks, workers, self.max_retries)

    def close(self) -> None:
        """Nothing to release: the thread and process pools are shared by the process and kept for reuse."""

    def __enter__(self) -> LocalExecutor:
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"LocalExecutor(workers={self.workers}, max_retries={self.max_retries})"


def check_max_retries(max_retries) -> int:
    """``max_retries``; McrlInputError unless it is an integer >= 0."""
    if isinstance(max_retries, bool) or not isinstance(max_retries, int) or max_retries < 0:
        raise McrlInputError(f"max_retries must be an integer >= 0, got {max_retries!r}")
    return int(max_retries)


class RayExecutor:
    """Tasks on a Ray cluster, each a Ray task of one CPU, retried by Ray when its worker dies.

    Args:
        address: a running cluster's address (``"ray://host:10001"``, ``"host:6379"``, ``"auto"``); None starts a
            local Ray instance with ``workers`` CPUs (or uses the one this process already started).
        workers: tasks in flight at most (default: the cluster's CPUs).
        max_retries: how many times Ray reruns a task whose worker process died (a task that raises is not
            retried: bad input fails at once).

    Raises:
        McrlInputError: Ray is not installed (``pip install 'mcrl[ray]'``), or the cluster cannot be reached.
    """

    name = "ray"

    def __init__(self, address: str | None = None, workers: int | None = None, *, max_retries: int = 3) -> None:
        from mcrl._core.ray_tasks import cluster_cpus, connect

        check_workers(workers)
        self.address = address
        self.max_retries = check_max_retries(max_retries)
        self._started = connect(address, workers)
        self.workers = workers or cluster_cpus()

    def map(self, function: Callable[[Any], Any], tasks: Sequence[Any], *, holds_gil: bool = False) -> list:
        from mcrl._core.ray_tasks import run_tasks

        return run_tasks(function, list(tasks), self.workers, self.max_retries)

    def close(self) -> None:
        """Shut down the local Ray instance if this executor started it (a cluster it joined keeps running)."""
        from mcrl._core.ray_tasks import disconnect

        if self._started:
            disconnect()
            self._started = False

    def __enter__(self) -> RayExecutor:
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"RayExecutor(address={self.address!r}, workers={self.workers})"


def make_executor(name: str | None, address: str | None = None, workers: int | None = None) -> Executor:
    """The executor the CLI's ``--executor NAME --ray-address ADDRESS`` ask for (None: local)."""
    name = "local" if name is None else str(name)
    if name not in EXECUTORS:
        raise McrlInputError(f"executor must be local or ray, got {name!r}")
    if name == "local":
        if address is not None:
            raise McrlInputError("--ray-address needs --executor ray")
        return LocalExecutor(workers)
    return RayExecutor(address, workers)
