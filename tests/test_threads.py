"""Independent runs on threads: same results as one after the other, caller-side work on the
caller, and an interruption that ends the pool instead of hanging it."""

import threading
import time
from pathlib import Path

import numpy as np
import pytest

from chddp_opt.threads import Cancelled, Later, lazy, on_caller, run_all, run_with_spares, tracing


def test_results_in_order_and_equal_to_sequential():
    jobs = [lambda i=i: (time.sleep(0.01 * (5 - i)), i * i)[1] for i in range(6)]
    assert run_all(jobs, 3) == [job() for job in jobs] == [0, 1, 4, 9, 16, 25]


def test_work_runs_on_several_threads_and_on_caller_on_the_calling_thread():
    seen, caller = [], []
    barrier = threading.Barrier(2, timeout=10)  # both jobs must be running at once

    def job():
        barrier.wait()
        seen.append(threading.get_ident())
        caller.append(on_caller(threading.get_ident))

    run_all([job, job], 2)
    assert len(set(seen)) == 2  # the calling thread is one of the two workers
    assert caller == [threading.get_ident()] * 2


def test_tracing_records_each_job_where_and_when_it_ran():
    """One record per job, nested ones inside their parent's interval one level deeper, the
    jobs of a one-job call on the calling thread; nothing recorded outside the block."""
    def outer():
        return run_all([lambda: time.sleep(0.02), lambda: time.sleep(0.02)], 2)

    def spin():
        t = time.thread_time()
        while time.thread_time() - t < 0.02:
            pass

    with tracing() as trace:
        run_all([outer, spin], 2)
        run_all([spin], 2)  # one job: on this thread
        with pytest.raises(RuntimeError, match="already tracing"):
            with tracing():
                pass
    run_all([spin, spin], 2)
    assert len(trace) == 5
    by_name = {}
    for rec in trace:
        by_name.setdefault(rec[5].split(".")[-1], []).append(rec)
    (o,) = by_name["outer"]
    inner = by_name["<lambda>"]
    assert len(inner) == 2 and o[1] == 0
    for name, depth, start, end, cpu, _ in inner:  # the worker running outer may run one itself
        assert o[2] <= start <= end <= o[3] and depth == (1 if name == o[0] else 0)
    spins = by_name["spin"]
    assert threading.current_thread().name in {r[0] for r in spins}  # the one-job call ran here
    assert all(r[4] >= 0.015 for r in spins)  # each spun 20 ms of its own thread's CPU
    assert all(r[4] < 0.01 for r in inner)  # sleeping costs no CPU


def test_nested_jobs_join_the_pool():
    """A job's own run_all uses the pool's other threads (two inner jobs meet at a barrier)."""
    barrier = threading.Barrier(2, timeout=10)

    def inner(i):
        barrier.wait()
        return i, threading.get_ident()

    def outer():
        return run_all([lambda: inner(0), lambda: inner(1)], 2)

    a, b = run_all([outer, lambda: None], 2)[0]  # two jobs: a pool, which outer's jobs join
    assert (a[0], b[0]) == (0, 1) and a[1] != b[1]


def test_a_worker_waiting_on_a_nested_batch_runs_it_in_order():
    """The pipeline orders its batches (long runs first); a worker waiting on its own nested
    batch must keep that order (here the pool's other worker is held, so it runs them all)."""
    started, release = [], threading.Event()

    def outer():
        out = run_all([lambda i=i: started.append(i) for i in range(5)], 2)
        release.set()
        return out

    run_all([outer, lambda: release.wait(10)], 2)
    assert started == [0, 1, 2, 3, 4]


def test_workers_waiting_for_a_later_value_run_the_queued_job_that_sets_it():
    """Both workers wait for a value that only the third, queued job sets: they must run it
    themselves (a plain wait would hang); the waiters get the value and the setter's result
    is its own."""
    later = Later()

    def setter():
        later.set(42)
        return "set"

    out = []
    t = threading.Thread(target=lambda: out.append(run_all([later.get, later.get, setter], 2)), daemon=True)
    t.start()
    t.join(20)
    assert out == [[42, 42, "set"]]


def test_the_job_that_sets_a_later_value_does_not_take_up_a_job_waiting_for_it():
    """The pipeline's shape: the first job sets a value after a nested batch (the pruning
    anchor after the shortest seed's first stage-2 runs), the others wait for it (the other
    seeds). A thread waiting for the value runs queued jobs, the setter waiting for its batch
    too; if the setter took up a waiting job under itself, nothing could set the value (a
    waiting thread taking the newest queued job did that)."""
    def setter():  # the last of its batch long: the setter runs out of its own jobs first
        run_all([lambda d=d: time.sleep(d) for d in (0.01, 0.01, 0.2)], 2)
        later.set(1)
        return "set"

    for _ in range(3):
        later = Later()
        assert _within(20, lambda: run_all([setter, later.get, later.get], 2)) == ["set", 1, 1]


def test_a_later_value_on_one_thread_must_be_set_before_it_is_read():
    later = Later()
    with pytest.raises(RuntimeError, match="not set"):
        run_all([later.get, lambda: later.set(1)], 1)
    assert run_all([lambda: later.set(2), later.get], 1) == [None, 2]


def test_a_worker_waiting_for_a_later_value_ends_when_the_caller_is_interrupted():
    """The job that would set the value is interrupted on the caller (Ctrl-C while it
    compiles) and, as it must, sets the value anyway; the worker waiting for it (here with
    nothing queued to run) wakes with the value or, woken by the cancellation first, with
    Cancelled, and everything ends within seconds."""
    later, outcome = Later(), []

    def interrupted():
        raise KeyboardInterrupt

    def setter():
        time.sleep(0.2)  # the waiter is waiting by then
        try:
            on_caller(interrupted)
        finally:
            later.set(None)

    def waiter():
        try:
            outcome.append(later.get())
        except Cancelled:
            outcome.append("cancelled")
            raise

    t = time.perf_counter()
    with pytest.raises(KeyboardInterrupt):
        run_all([setter, waiter], 2)
    assert outcome in ([None], ["cancelled"]) and time.perf_counter() - t < 5


def _spares_rule(outcomes: list, k: int) -> list[int]:
    """The indices the rule of run_with_spares runs, one job after another: the first k, then
    each spare while fewer than k of those before it succeeded."""
    ran = list(range(k))
    for j in range(k, len(outcomes)):
        if sum(outcomes[i] for i in ran) >= k:
            break
        ran.append(j)
    return ran


def test_spares_run_as_the_one_by_one_rule_runs_them():
    """Every success/failure pattern of 3 first jobs and 3 spares, with a job's length drawn at
    random, on 1 to 3 threads: the jobs run and their results are the rule's, each job once."""
    import itertools
    import random

    rng = random.Random(0)
    for outcomes in itertools.product((True, False), repeat=6):
        for workers in (1, 2, 3):
            ran, delays = [], [rng.choice((0.0, 0.0005, 0.002)) for _ in outcomes]

            def job(i):
                time.sleep(delays[i])
                ran.append(i)
                return (i, outcomes[i])

            jobs = [lambda i=i: job(i) for i in range(6)]
            out = run_with_spares(jobs[:3], jobs[3:], lambda r: not r[1], workers)
            want = _spares_rule(list(outcomes), 3)
            assert [r[0] for r in out] == want and sorted(ran) == want, (outcomes, workers)
    # a job that did not run (None: the time limit) neither succeeds nor calls up a spare
    out = run_with_spares([lambda: None, lambda: False], [lambda: True, lambda: True], lambda r: not r, 2)
    assert out == [None, False, True]


def test_a_spare_starts_beside_a_long_first_job():
    """On two threads a failure's spare starts while a first job still runs (it need not wait
    for the last of them): here the long first job ends only once the spare has started."""
    started = threading.Event()

    def long():
        return started.wait(10)  # True: the spare started while this one ran

    def spare():
        started.set()
        return True

    out = _within(20, lambda: run_with_spares([long, lambda: False], [spare], lambda r: not r, 2))
    assert out == [True, False, True]


def test_a_job_error_is_raised():
    def bad():
        raise ValueError("boom")

    with pytest.raises(ValueError, match="boom"):
        run_all([lambda: 1, bad], 2)


def test_an_interrupted_caller_cancels_waiting_workers_and_reraises():
    """As when Ctrl-C reaches the main thread while it compiles a model for a worker."""
    outcome = []

    def interrupted():
        raise KeyboardInterrupt

    def asks():
        try:
            on_caller(interrupted)
        except Cancelled:
            outcome.append("cancelled")
            raise

    def slow():
        time.sleep(0.2)
        outcome.append("finished")

    t = time.perf_counter()
    with pytest.raises(KeyboardInterrupt):
        run_all([asks, slow] + [slow] * 20, 2)
    assert "cancelled" in outcome
    assert outcome.count("finished") <= 2  # the queued jobs were not started
    assert time.perf_counter() - t < 5


def _within(seconds: float, fn):
    """fn() on a helper thread (it is the pool's calling thread there); its result, or fail when
    it is still running after ``seconds`` (a deadlock)."""
    out = []
    t = threading.Thread(target=lambda: out.append(fn()), daemon=True)
    t.start()
    t.join(seconds)
    assert not t.is_alive(), "deadlock"
    return out[0]


def test_a_worker_waiting_on_the_caller_inside_a_lazy_value_does_not_block_it():
    """Python 3.11's cached_property holds one lock per property for all instances: a worker
    computing one instance's value while it waits for the calling thread (to compile a model)
    blocked the calling thread reading another instance's (the pipeline hung on a cold cache)."""
    class Thing:
        @lazy
        def value(self):
            time.sleep(0.05)
            return on_caller(lambda: 1)

    a, b = Thing(), Thing()
    assert _within(10, lambda: run_all([lambda: a.value, lambda: b.value], 2)) == [1, 1]
    assert a.value == 1 and "value" in a.__dict__  # cached on the instance


def test_an_interruption_with_nested_jobs_queued_ends():
    """Jobs of a nested batch dropped by the interruption count as ended: the worker waiting on
    that batch returns (before, it waited for them for ever)."""
    def interrupted():
        raise KeyboardInterrupt

    def asks():
        time.sleep(0.05)  # the other worker has queued its nested jobs by then
        on_caller(interrupted)

    def outer():
        return run_all([lambda: time.sleep(0.05) for _ in range(8)], 2)

    def go():
        try:
            run_all([asks, outer, outer], 2)
        except KeyboardInterrupt:
            return "interrupted"

    assert _within(10, go) == "interrupted"


def test_models_are_built_on_the_calling_thread():
    from chddp_opt.models import model_cache

    built = []

    @model_cache
    def build(k):
        built.append(threading.get_ident())
        return [k]

    def job(k):
        time.sleep(0.05)
        return build(k)

    caller = []
    out = _within(10, lambda: (caller.append(threading.get_ident()), run_all([lambda: job(1), lambda: job(2)], 2))[1])
    assert out == [[1], [2]] and set(built) == set(caller)
    assert build(1) is build(1)  # memoised


def test_pipeline_threads_give_the_same_result(tmp_path):
    from chddp_opt.pipeline import SolveOptions, solve
    from chddp_opt.problem import load_problem

    problem = load_problem(Path(__file__).resolve().parents[1] / "problems" / "box_homotopy.yaml")
    one, two = (solve(problem, SolveOptions(workers=w, cache_dir=str(tmp_path))) for w in (1, 2))
    assert one.cost == two.cost
    np.testing.assert_array_equal(one.us, two.us)
    np.testing.assert_array_equal(one.modes, two.modes)
    assert [c.cost for c in one.candidates] == [c.cost for c in two.candidates]


def test_a_searched_horizon_on_threads_gives_the_sequential_plans(tmp_path):
    """With no horizon given, the horizon search runs its longest horizons first on threads,
    and the other seeds' plain stage-1 runs go beside the portfolio: the same horizons, scores
    and plans as one thread."""
    from chddp_opt.pipeline import SolveOptions, solve
    from chddp_opt.problem import random_problem

    problem = random_problem(1, "hybrid_integrator")
    one, two = (solve(problem, SolveOptions(workers=w, cache_dir=str(tmp_path))) for w in (1, 2))
    assert len(one.seed_paths) > 1 and one.stages["horizon"].details["scores"]
    assert two.stages["horizon"].details == one.stages["horizon"].details
    assert [c.cost for c in two.candidates] == [c.cost for c in one.candidates]
    np.testing.assert_array_equal(two.us, one.us)


def _merge_trials(trace) -> list[tuple[float, float]]:
    """(start, end) of the merge search's trials in a threads.tracing() record, by start."""
    return sorted((t0, t1) for _, _, t0, t1, _, job in trace if job.startswith("merge_search."))


def test_speculative_merge_search_gives_the_sequential_plans(tmp_path):
    """The mode-sequence search tries lengths 3, 10, 25 one after another; on threads the next
    lengths' trials run side by side from the current plan once a trial has failed (not
    before: beside a success they only slow it), and are run again after each success. The
    plans and the search's record (lengths tried, iterations) are those of one thread.

    integrator_maze: 3 and 10 valid, then 25 not (success first: one trial at a time on any
    number of threads); random hybrid_integrator seed 9: no stage-2 result for any of the
    three (after the first, the other two side by side)."""
    from chddp_opt import threads
    from chddp_opt.pipeline import SolveOptions, solve
    from chddp_opt.problem import load_problem, random_problem

    maze = load_problem(Path(__file__).resolve().parents[1] / "problems" / "integrator_maze.yaml")
    for problem, valid, overlapping in ((maze, 2, 0), (random_problem(9, "hybrid_integrator"), 0, 1)):
        runs, traces = [], []
        for w in (1, 2, 3):
            with threads.tracing() as trace:
                runs.append(solve(problem, SolveOptions(workers=w, cache_dir=str(tmp_path))))
            traces.append(_merge_trials(trace))
        records = [[(c.modes_record.iterations, c.modes_record.details) for c in r.candidates
                    if c.modes_record is not None] for r in runs]
        assert len(records[0]) == valid and records[1] == records[0] and records[2] == records[0]
        if valid:
            assert records[0][0][1]["tried"] == [3, 10, 25] and records[0][0][1]["valid"] == valid
        for r in runs[1:]:
            assert [c.cost for c in r.candidates] == [c.cost for c in runs[0].candidates]
            np.testing.assert_array_equal(r.us, runs[0].us)
        assert [len(t) for t in traces] == [3, 3, 3]  # a trial per length (none stale here)
        for trials in traces[1:]:  # on threads: the trials that start before the one before ends
            assert sum(b[0] < a[1] for a, b in zip(trials, trials[1:])) == overlapping


def test_a_first_solve_on_threads_with_an_empty_compile_cache_ends(tmp_path):
    """Every model is built and compiled during the solve, while the other thread waits on the
    calling thread: the path that hung before (a deadlock shows as the timeout)."""
    import os
    import subprocess
    import sys

    root = Path(__file__).resolve().parents[1]
    code = ("import chddp_opt.pipeline as pl; from chddp_opt.problem import load_problem; "
            f"r = pl.solve(load_problem({str(root / 'problems' / 'dubins_parking.yaml')!r}), "
            "pl.SolveOptions(workers=2)); print(r.status.value, repr(r.cost))")
    env = {**os.environ, "CHDDP_CACHE": str(tmp_path / "cache")}
    env.pop("CHDDP_NO_COMPILE", None)
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, env=env)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.split()[0] == "solved"
    assert list((tmp_path / "cache").rglob("*.so")), "nothing was compiled: the test did not test the cold path"
