"""Independent runs on threads, with what must stay on the calling thread kept there.

:func:`run_all` runs zero-argument jobs on a few threads (the DDP kernels release the GIL) and
returns their results in order. While they run, the calling thread serves the requests that
workers hand it with :func:`on_caller`: compiling a model (the compiler must be a child process
that the thread receiving Ctrl-C or SIGTERM can stop and clean up after; Python delivers
signals to the main thread only). When the calling thread is interrupted, jobs not yet started
are cancelled, workers waiting on it get :class:`Cancelled`, the running jobs end (each within
one stage run) and the interruption is raised again: nothing is left half-built.
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor

__all__ = ["Cancelled", "on_caller", "run_all"]


class Cancelled(Exception):
    """The thread that runs the pool was interrupted while this worker waited on it."""


_local = threading.local()  # .pool: the _Pool a worker thread belongs to


class _Pool:
    def __init__(self):
        self.requests: queue.Queue = queue.Queue()  # (fn, done event, box) or None (a job ended)
        self.cancelled = False


def on_caller(fn: Callable):
    """fn() on the thread that runs this worker's pool (here, outside a pool)."""
    pool = getattr(_local, "pool", None)
    if pool is None:
        return fn()
    if pool.cancelled:
        raise Cancelled()
    done, box = threading.Event(), {}
    pool.requests.put((fn, done, box))
    done.wait()
    if "error" in box:
        raise box["error"]
    return box["value"]


def run_all(jobs: list[Callable], workers: int) -> list:
    """[job() for job in jobs], computed on up to ``workers`` threads. Jobs started from inside a
    worker run in that worker (no nested pools). The first exception of a job is raised."""
    workers = min(int(workers), len(jobs))
    if workers <= 1 or getattr(_local, "pool", None) is not None:
        return [job() for job in jobs]
    state = _Pool()

    def enter():
        _local.pool = state

    def wrapped(job):
        try:
            return job()
        finally:
            state.requests.put(None)

    executor = ThreadPoolExecutor(workers, initializer=enter)
    futures = [executor.submit(wrapped, job) for job in jobs]
    ended = 0
    try:
        while ended < len(futures):
            item = state.requests.get()
            if item is None:
                ended += 1
                continue
            fn, done, box = item
            try:
                box["value"] = fn()
            except Exception as e:  # noqa: BLE001 - handed to the worker that asked
                box["error"] = e
            except BaseException:
                box["error"] = Cancelled()
                done.set()
                raise
            done.set()
    except BaseException:
        state.cancelled = True
        for f in futures:
            f.cancel()
        running = sum(not f.cancelled() for f in futures) - ended
        while running > 0:  # fail every later request; wait for the running jobs to end
            item = state.requests.get()
            if item is None:
                running -= 1
            else:
                item[2]["error"] = Cancelled()
                item[1].set()
        executor.shutdown(wait=True)
        raise
    executor.shutdown(wait=True)
    return [f.result() for f in futures]
