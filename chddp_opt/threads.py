"""Independent runs on threads, with what must stay on the calling thread kept there.

:func:`run_all` runs zero-argument jobs on a few threads (the DDP kernels release the GIL) and
returns their results in order. Calls nest: a job may call :func:`run_all` again, and its jobs
join the same pool. A worker waiting for its jobs runs them itself, or other queued ones, so
nesting never deadlocks and no worker idles while work is queued. The thread that made the
outermost call runs no job: it waits, serving at once the requests workers hand it with
:func:`on_caller`: building and compiling a model (the compiler must be a child process that
the thread receiving Ctrl-C or SIGTERM can stop and clean up after; Python delivers signals to
the main thread only). :class:`Later` is a value one job sets and others wait for, running
queued jobs meanwhile. When that thread is interrupted, queued jobs are dropped, workers that
ask it for something get :class:`Cancelled`, the running jobs end (each within one stage run)
and the interruption is raised again: nothing is left half-built.

:func:`tracing` records when and where each job ran (``bench.timeline`` prints it): where the
wall time of a solve on threads goes.
"""

from __future__ import annotations

import os
import threading
import time
from collections import deque
from collections.abc import Callable
from contextlib import contextmanager

__all__ = ["Cancelled", "Later", "SYMBOLIC_LOCK", "lazy", "on_caller", "one_thread_per_solve", "run_all",
           "run_with_spares", "tracing"]


class lazy:  # noqa: N801 - used like functools.cached_property
    """``functools.cached_property`` without Python 3.11's lock, which is one per property for
    every instance: a worker computing one instance's value (and waiting for the calling thread
    to compile something) would block the calling thread reading another instance's, a
    deadlock. Here two threads may both compute a value (pure: the same value); ``lock``: hold
    this lock while computing (for values built with CasADi's symbolic layer, which is not
    thread-safe, or computed in shared work buffers)."""

    def __init__(self, fn: Callable | None = None, *, lock=None):
        self.fn, self.lock, self.name = fn, lock, getattr(fn, "__name__", None)
        self.__doc__ = getattr(fn, "__doc__", None)

    def __call__(self, fn: Callable) -> "lazy":  # @lazy(lock=...)
        return lazy(fn, lock=self.lock)

    def __set_name__(self, owner, name: str) -> None:
        self.name = name

    def __get__(self, obj, owner=None):
        if obj is None:
            return self
        if self.lock is None:
            value = self.fn(obj)
        else:
            with self.lock:
                if self.name in obj.__dict__:
                    return obj.__dict__[self.name]
                value = self.fn(obj)
        obj.__dict__[self.name] = value
        return value


def one_thread_per_solve() -> None:
    """Solves in this process run on one thread (``CHDDP_THREADS=1``): for the worker processes
    of batch runs, which share the cores already."""
    os.environ["CHDDP_THREADS"] = "1"


class Cancelled(Exception):
    """The pool's calling thread was interrupted; this job's work is not needed any more."""


_local = threading.local()  # .pool: the _Pool a thread works for; .depth: jobs it is inside (tracing)
_trace: list | None = None  # the list tracing() yields, while it is active


@contextmanager
def tracing():
    """Record every job :func:`run_all` runs while the block is active (on workers, and on
    the calling thread when a call runs its jobs there itself). Yields a list that gets one
    tuple per job as it ends: (thread name, depth, start, end, CPU seconds, job name). start
    and end are ``time.perf_counter()`` values; depth counts the jobs the thread was already
    inside (a worker waiting on a nested batch runs jobs inside its own); CPU seconds are the
    thread's own (``time.thread_time``), nested jobs included. Not reentrant."""
    global _trace
    if _trace is not None:
        raise RuntimeError("threads.tracing: already tracing")
    _trace = []
    try:
        yield _trace
    finally:
        _trace = None


def _call(job: Callable):
    """job(), recorded when tracing."""
    trace = _trace
    if trace is None:
        return job()
    depth = getattr(_local, "depth", 0)
    _local.depth = depth + 1
    t0, c0 = time.perf_counter(), time.thread_time()
    try:
        return job()
    finally:
        _local.depth = depth
        trace.append((threading.current_thread().name, depth, t0, time.perf_counter(), time.thread_time() - c0,
                      getattr(job, "__qualname__", type(job).__name__)))


#: held while building CasADi expressions or functions (its symbolic layer is not thread-safe):
#: models, a system's mapped functions
SYMBOLIC_LOCK = threading.RLock()


class _Batch:
    """The jobs of one run_all call: results by index, and how many are still to finish."""

    def __init__(self, jobs: list[Callable]):
        self.jobs, self.results, self.errors = jobs, [None] * len(jobs), [None] * len(jobs)
        self.left = len(jobs)


class _Pool:
    def __init__(self):
        self.cond = threading.Condition()
        self.queue: deque = deque()  # (batch, index) not yet started
        self.requests: deque = deque()  # (fn, done event, box) for the calling thread
        self.cancelled = False
        self.closed = False

    def take(self, batch: _Batch | None = None):
        """A queued job, preferring one of ``batch`` (in the batch's order, which callers choose:
        long runs first, say); None when none (cond held)."""
        if batch is not None:
            for item in self.queue:
                if item[0] is batch:
                    self.queue.remove(item)
                    return item
        # oldest first, for waiting threads too: a job queued before a batch is taken before any
        # of that batch's jobs. So when the job that will set a Later waits for its own batch
        # while another thread runs one of its jobs, the jobs queued before that batch are taken
        # already, and the pipeline queues the jobs that wait for its Later (each other seed's,
        # waiting for the pruning anchor) before the setter's batch: the setter never takes one
        # up under itself. Newest first hung a solve that way.
        return self.queue.popleft() if self.queue else None

    def run(self, item) -> None:
        batch, i = item
        try:  # only workers run jobs: whatever a job raises (SystemExit too) is the batch's run_all's to raise
            batch.results[i] = _call(batch.jobs[i])
        except BaseException as e:  # noqa: BLE001 - a worker that died would leave the batch unfinished
            batch.errors[i] = e
        finally:
            with self.cond:
                batch.left -= 1
                self.cond.notify_all()

    def worker(self) -> None:
        _local.pool = self
        while True:
            with self.cond:
                while not self.queue and not self.closed:
                    self.cond.wait()
                if self.closed and not self.queue:
                    return
                item = self.take()
            self.run(item)

    def wait(self, batch: _Batch, caller: bool) -> None:
        """Until batch is done. A worker runs the batch's queued jobs, then any others; the
        calling thread runs none (it stays free to serve requests at once)."""
        while True:
            with self.cond:
                while True:
                    if caller and self.requests:
                        request, item = self.requests.popleft(), None
                        break
                    request = None
                    if batch.left == 0:
                        return
                    item = None if caller else self.take(batch)
                    if item is not None:
                        break
                    self.cond.wait()
            if request is not None:
                _serve(request)
            else:
                self.run(item)


class Later:
    """A value one job sets once (:meth:`set`) and others wait for (:meth:`get`). A worker
    waiting runs queued jobs meanwhile, so that it neither idles while work is queued nor waits
    on a queued job that would set the value. The job that sets it must set it on every path
    (``try``/``finally``): a waiter has nothing else to wake it. Outside a pool (one thread) the
    value must be set before it is read."""

    def __init__(self):
        self._done = threading.Event()
        self._value = None

    def set(self, value) -> None:
        self._value = value
        self._done.set()
        pool = getattr(_local, "pool", None)
        if pool is not None:
            with pool.cond:
                pool.cond.notify_all()

    def get(self):
        pool = getattr(_local, "pool", None)
        if pool is None or getattr(_local, "caller", False):
            if not self._done.is_set():
                raise RuntimeError("Later.get: not set, and no worker to wait on")
            return self._value
        while True:
            with pool.cond:
                while True:
                    if self._done.is_set():
                        return self._value
                    if pool.cancelled:
                        raise Cancelled()
                    item = pool.take()
                    if item is not None:
                        break
                    pool.cond.wait()
            pool.run(item)


def _serve(request) -> None:
    fn, done, box = request
    try:
        box["value"] = fn()
    except Exception as e:  # noqa: BLE001 - handed to the worker that asked
        box["error"] = e
    except BaseException:
        box["error"] = Cancelled()
        done.set()
        raise
    done.set()


def on_caller(fn: Callable):
    """fn() on the thread that made the outermost :func:`run_all` call (here, outside a pool)."""
    pool = getattr(_local, "pool", None)
    if pool is None or getattr(_local, "caller", False):
        return fn()
    done, box = threading.Event(), {}
    with pool.cond:
        if pool.cancelled:
            raise Cancelled()
        pool.requests.append((fn, done, box))
        pool.cond.notify_all()
    done.wait()
    if "error" in box:
        raise box["error"]
    return box["value"]


def run_all(jobs: list[Callable], workers: int) -> list:
    """[job() for job in jobs], computed on ``workers`` threads (inside a pool, on that pool's
    threads; the calling thread waits, serving :func:`on_caller`). The first exception by job
    order is raised once every job has ended."""
    jobs = list(jobs)
    pool = getattr(_local, "pool", None)
    if pool is None and (int(workers) <= 1 or len(jobs) <= 1):
        return [_call(job) for job in jobs]
    batch = _Batch(jobs)
    if pool is not None:  # nested: the jobs join the running pool
        with pool.cond:
            if pool.cancelled:
                raise Cancelled()
            pool.queue.extend((batch, i) for i in range(len(jobs)))
            pool.cond.notify_all()
        pool.wait(batch, caller=getattr(_local, "caller", False))
        return _results(batch)
    pool = _Pool()
    pool.queue.extend((batch, i) for i in range(len(jobs)))
    threads = [threading.Thread(target=pool.worker, name=f"chddp-worker-{k}", daemon=True)
               for k in range(min(int(workers), len(jobs)))]
    _local.pool, _local.caller = pool, True
    try:
        for t in threads:
            t.start()
        pool.wait(batch, caller=True)
    except BaseException:
        with pool.cond:
            pool.cancelled = True
            for batch_i, i in pool.queue:  # dropped jobs end as Cancelled, so that a worker
                batch_i.errors[i] = Cancelled()  # waiting on a nested batch returns
                batch_i.left -= 1
            pool.queue.clear()
            requests = list(pool.requests)
            pool.requests.clear()
            pool.cond.notify_all()
        for fn, done, box in requests:  # later ones are refused by on_caller (cancelled)
            box["error"] = Cancelled()
            done.set()
        _close(pool, threads)
        raise
    finally:
        _local.pool, _local.caller = None, False
    _close(pool, threads)
    return _results(batch)


def run_with_spares(first: list[Callable], spares: list[Callable], failed: Callable[[object], bool],
                    workers: int) -> list:
    """The results of the jobs ``first`` and of the spares that the rule "the first jobs, then
    each spare in turn while fewer than len(first) of the results before it succeeded" runs,
    in that order. A result fails when ``failed(result)`` holds; None (a job that did not run:
    a time limit) neither succeeds nor fails and calls up no spare, so the results are the
    rule's up to the first None (the pipeline reads no further).

    So spares[j] runs exactly when the results before it hold j + 1 failures, and each failure
    calls up the next spare at once: on threads it starts as soon as a thread is free of the
    first jobs, rather than after the last of them (they may be long). Each of len(first)
    jobs on the pool takes the next first job, else a called-up spare, until none is left;
    on one thread that is the rule's order. Jobs must be pure for the results to be the
    rule's on any number of threads."""
    lock = threading.Lock()
    jobs = first + spares
    results: dict = {}
    todo = deque(range(len(first)))  # the first jobs not started, then the spares called up
    called = len(first)  # the index of the next spare to call up

    def runs() -> None:
        nonlocal called
        while True:
            with lock:
                if not todo:
                    return
                i = todo.popleft()
            r = results[i] = jobs[i]()
            if r is not None and failed(r):
                with lock:
                    if called < len(jobs):
                        todo.append(called)
                        called += 1

    run_all([runs] * len(first), workers)
    return [results[i] for i in range(called)]


def _close(pool: _Pool, threads: list) -> None:
    """Stop the workers once the queue is empty."""
    with pool.cond:
        pool.closed = True
        pool.cond.notify_all()
    for t in threads:
        t.join()


def _results(batch: _Batch) -> list:
    for e in batch.errors:
        if e is not None:
            raise e
    return batch.results
