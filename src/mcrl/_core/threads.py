"""Threads: the process-wide pools that run compiled blocks and executor tasks, and a read-ahead iterator.

The compiled kernels release the GIL, so blocks of episodes run on threads in parallel; results are always combined
in block order, so they depend on the seed and the number of blocks, never on the number of threads.
"""

from __future__ import annotations

import os
import queue
import sys
import threading
from collections.abc import Iterable, Iterator
from concurrent.futures import ThreadPoolExecutor

from mcrl._core.errors import McrlInputError


def default_threads() -> int:
    """Worker threads for compiled blocks: ``MCRL_THREADS`` or the machine's cores."""
    value = os.environ.get("MCRL_THREADS")
    if value is not None:
        if not (value.isascii() and value.isdigit()) or int(value) < 1:  # isdigit alone takes "²"
            raise McrlInputError(f"MCRL_THREADS must be a positive integer, got {value!r}")
        return int(value)
    return os.cpu_count() or 1


BLAS_THREADS_VARIABLES = ("OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "OMP_NUM_THREADS", "BLIS_NUM_THREADS")
"""The variables by which a user chooses the threads of NumPy's BLAS (then the program keeps the choice)."""


def single_threaded_blas() -> bool:
    """Give NumPy's BLAS (OpenBLAS in NumPy's wheels, or MKL) one thread for this process and its children, unless
    the user set any of :data:`BLAS_THREADS_VARIABLES` or NumPy is imported already (the library reads them once,
    when it loads). Whether it was set.

    mcrl runs its own threads (the compiled blocks, a log's reader beside its kernels); a BLAS that starts a
    thread per core for every product competes with them for the same cores and spins while it waits. The
    products mcrl and a target or Q function compute are narrow (``[n, d] @ [d, k]`` with small ``d`` and ``k``),
    where more BLAS threads do not help: on the 10M-step feature-vector log of docs/benchmarks.md, ``--stream``
    with a NumPy softmax target took 2.1-3.0 s with OpenBLAS's default threads and 1.6 s with one.
    """
    if "numpy" in sys.modules or any(name in os.environ for name in BLAS_THREADS_VARIABLES):
        return False
    os.environ["OPENBLAS_NUM_THREADS"] = os.environ["MKL_NUM_THREADS"] = "1"
    return True


def split_evenly(total: int, parts: int) -> list[int]:
    """``parts`` non-negative integers summing to ``total``, the first ones larger by at most 1."""
    base, extra = divmod(total, parts)
    return [base + (i < extra) for i in range(parts)]


_POOLS: dict[tuple[str, int], ThreadPoolExecutor] = {}


def run_blocks(function, blocks: list, threads: int | None = None) -> list:
    """``[function(b) for b in blocks]`` on a thread pool (the kernels release the GIL), results in block order."""
    threads = min(default_threads() if threads is None else threads, len(blocks))
    if threads <= 1:
        return [function(b) for b in blocks]
    return list(thread_pool(threads).map(function, blocks))


def thread_pool(threads: int, *, for_tasks: bool = False) -> ThreadPoolExecutor:
    """The process-wide pool of ``threads`` worker threads.

    Pools live as long as the process: a kernel's first call on a new thread costs milliseconds, which a pool per
    call would pay again in every round of a control run. Executor tasks (``for_tasks``) have pools of their own:
    a task runs its stream blocks and bootstrap resamples on the other pools, and a task waiting on work queued
    behind it in its own pool would wait forever.
    """
    key = ("mcrl-task" if for_tasks else "mcrl", threads)
    if key not in _POOLS:
        _POOLS[key] = ThreadPoolExecutor(threads, thread_name_prefix=key[0])
    return _POOLS[key]


_END = object()


def prefetched(chunks: Iterable, depth: int = 1) -> Iterator:
    """``chunks`` read ahead by a worker thread, at most ``depth`` chunks waiting: the reader fills the next chunk
    while the kernels (which release the GIL) work on this one. The reader's exceptions are raised here; leaving
    the loop early stops the worker after the chunk it is reading (see :func:`read_ahead` for an abandoned
    iteration closed on another thread)."""
    buffer: queue.Queue = queue.Queue(maxsize=depth)
    stop = threading.Event()

    def put(item) -> bool:
        while not stop.is_set():
            try:
                buffer.put(item, timeout=0.05)
                return True
            except queue.Full:
                continue
        return False

    def produce() -> None:
        iterator = iter(chunks)
        try:
            for chunk in iterator:
                if not put((chunk, None)):
                    return
                del chunk
            put((_END, None))
        except BaseException as error:  # handed to the consumer, which raises it
            put((None, error))
        finally:
            close = getattr(iterator, "close", None)
            if close is not None:
                close()  # an abandoned reader cleans up (its quarantine file) in this thread, now

    worker = threading.Thread(target=produce, name="mcrl-prefetch", daemon=True)
    worker.start()
    consumer = threading.current_thread()
    try:
        while True:
            item, error = buffer.get()
            if error is not None:
                raise error
            if item is _END:
                return
            yield item
            del item
    finally:
        stop.set()
        if threading.current_thread() is consumer:
            worker.join()


def read_ahead(items: Iterator, pool: ThreadPoolExecutor) -> Iterator:
    """``items``, the next one taken by a worker of ``pool`` while the caller has this one.

    Leaving the loop early waits for the item in flight, but only on the thread that iterated: an abandoned
    iteration in a reference cycle is closed by the garbage collector on whichever thread it runs, and on the
    pool's worker (which may be taking that very item) or on a :func:`prefetched` reader waiting for it, waiting
    would deadlock the pool.
    """
    consumer = threading.current_thread()
    ahead = pool.submit(next, items, None)
    try:
        while True:
            item = ahead.result()
            if item is None:
                ahead = None
                return
            ahead = pool.submit(next, items, None)
            yield item
    finally:
        if ahead is not None and not ahead.cancel() and threading.current_thread() is consumer:
            ahead.exception()
