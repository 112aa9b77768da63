"""Benchmarks: ``chddp bench speed`` (DDP core vs Crocoddyl), ``chddp bench pipeline`` and
``scaling`` (seed / regions / total time against the number of obstacles and the horizon).

The machine is shared, so every comparison is measured side by side: the competitors run
interleaved, run by run (alternating which goes first), after a warm-up, and the minimum and the
median over the repeats are reported; ratios are ours over theirs from those statistics.
Crocoddyl is pinned to one thread (``ShootingProblem.nthreads = 1``: its default of two OpenMP
threads over both cores measured the machine's load, ratios swinging from 0.07 to 4.0).
"""

from __future__ import annotations

import inspect
import os
import statistics
import time
import tracemalloc

import casadi as ca
import numpy as np

from .ddp import DDPOptions, solve_ddp
from .models import OCP, build_model
from .systems import make_system

UNICYCLE_X0 = (-1.0, -1.0, 1.0)


def unicycle_ocp(T: int, x0=UNICYCLE_X0, weights=(1.0, 1.0)) -> OCP:
    """Crocoddyl's unicycle problem: cost 0.5 |w_x x|^2 + 0.5 |w_u u|^2, terminal 0.5 |w_x x|^2."""
    s = make_system("unicycle")
    x, u = ca.SX.sym("x", 3), ca.SX.sym("u", 2)
    wx, wu = weights
    model = build_model("unicycle_lqr", x, u, ca.SX.sym("r", 0), s.discrete(x, u, 0),
                        {"state": 0.5 * wx**2 * ca.sumsqr(x), "control": 0.5 * wu**2 * ca.sumsqr(u)},
                        ca.SX.sym("rT", 0), {"terminal": 0.5 * wx**2 * ca.sumsqr(x)})
    inf = np.full((T, 2), np.inf)
    return OCP(model, np.asarray(x0, float), np.zeros((T, 0)), np.zeros(0), -inf, inf)


def _median_time(fn, repeats: int) -> tuple[float, object]:
    out = fn()  # warm-up
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times), out


def interleaved(fns: dict, repeats: int) -> dict[str, dict]:
    """Time each callable of ``fns`` (name -> fn) ``repeats`` times, interleaved run by run with
    the order rotating, after one warm-up each. Returns name -> {min, median, times, out} (seconds;
    out: the last return value)."""
    names = list(fns)
    outs = {k: fns[k]() for k in names}  # warm-up
    times: dict[str, list[float]] = {k: [] for k in names}
    for r in range(repeats):
        order = names[r % len(names):] + names[:r % len(names)]
        for k in order:
            t = time.perf_counter()
            outs[k] = fns[k]()
            times[k].append(time.perf_counter() - t)
    return {k: dict(min=min(v), median=statistics.median(v), times=v, out=outs[k]) for k, v in times.items()}


def crocoddyl_unicycle(T: int, x0=UNICYCLE_X0, weights=(1.0, 1.0)):
    """Crocoddyl's built-in unicycle over T knots, one thread."""
    try:
        import crocoddyl
    except ImportError as e:
        raise RuntimeError("crocoddyl is not installed: pip install 'chddp_opt[bench]'") from e
    model = crocoddyl.ActionModelUnicycle()
    model.costWeights = np.asarray(weights, float)
    problem = crocoddyl.ShootingProblem(np.asarray(x0, float), [model] * T, model)
    problem.nthreads = 1  # SPEC 8: two OpenMP threads on a shared 2-core machine measure the load
    return problem


def _crocoddyl_iterations(problem, th_stop: float) -> tuple[int, float]:
    """(iterations, cost) of one BoxFDDP solve, iterations counted by a callback (called once
    per iteration; ``solver.iter`` is the 0-based index of the last one)."""
    import crocoddyl

    class Count(crocoddyl.CallbackAbstract):
        def __init__(self):
            crocoddyl.CallbackAbstract.__init__(self)
            self.n = 0

        def __call__(self, solver):
            self.n += 1

    s = crocoddyl.SolverBoxFDDP(problem)
    s.th_stop = th_stop
    cb = Count()
    s.setCallbacks([cb])
    s.solve([], [], 200)
    return cb.n, float(s.cost)


def speed(horizons=(100, 200, 400, 1000, 2000), repeats: int = 15,
          tolerances=(1e-9, 5e-5)) -> list[dict]:
    """Our DDP core against Crocoddyl's BoxFDDP (one thread) on the same unicycle problem.

    For each horizon T and stopping threshold ``tol`` (both solvers stop when the expected
    improvement of the step, Crocoddyl's ``stop_ = |d0 + 0.5 d1|``, is below ``tol``: ours with
    ``DDPOptions(stop="expected", tol_expected=tol)``; 1e-9 is Crocoddyl's ``SolverDDP`` default and
    gives SPEC 8's converged costs, 5e-5 is BoxFDDP's default), the two solves run interleaved
    ``repeats`` times. One row per (T, tol):

    - ``ratio_per_iter``, ``ratio_total``: ours over Crocoddyl, time per iteration and per solve,
      from the minima over the repeats; ``*_median``: from the medians.
    - ``ours_*`` / ``crocoddyl_*``: ``total_ms_min``, ``total_ms_median``, ``us_per_knot_iter``
      (minimum), iterations (backward passes, Crocoddyl's counted by a callback), cost.
    - ``same_cost``: the costs agree to 1e-6 relative; ``load``: the 1-minute load average before
      and after the row (two cores: above 1 the machine was shared).
    """
    rows = []
    for T in horizons:
        ocp = unicycle_ocp(T)
        problem = crocoddyl_unicycle(T)
        for tol in tolerances:
            import crocoddyl

            opts = DDPOptions(stop="expected", tol_expected=tol, mu_init=1e-9)  # Crocoddyl's reg_min
            zeros = np.zeros((T, 2))

            def croc():
                s = crocoddyl.SolverBoxFDDP(problem)
                s.th_stop = tol
                s.solve([], [], 200)
                return s

            load0 = os.getloadavg()[0]
            stats = interleaved({"ours": lambda: solve_ddp(ocp, zeros, opts), "crocoddyl": croc}, repeats)
            load1 = os.getloadavg()[0]
            res = stats["ours"]["out"]
            croc_iters, croc_cost = _crocoddyl_iterations(problem, tol)
            it = {"ours": res.iterations, "crocoddyl": croc_iters}
            row = dict(T=T, tol=tol, crocoddyl_threads=problem.nthreads)
            for who in ("ours", "crocoddyl"):
                st = stats[who]
                row[f"{who}_total_ms_min"] = round(st["min"] * 1e3, 4)
                row[f"{who}_total_ms_median"] = round(st["median"] * 1e3, 4)
                row[f"{who}_us_per_knot_iter"] = round(st["min"] / it[who] / T * 1e6, 4)
                row[f"{who}_iterations"] = it[who]
            row["ours_cost"], row["crocoddyl_cost"] = float(res.cost), croc_cost
            per_iter = lambda who, key: stats[who][key] / it[who]
            row["ratio_per_iter"] = round(per_iter("ours", "min") / per_iter("crocoddyl", "min"), 4)
            row["ratio_per_iter_median"] = round(per_iter("ours", "median") / per_iter("crocoddyl", "median"), 4)
            row["ratio_total"] = round(stats["ours"]["min"] / stats["crocoddyl"]["min"], 4)
            row["ratio_total_median"] = round(stats["ours"]["median"] / stats["crocoddyl"]["median"], 4)
            row["ratio"] = row["ratio_per_iter"]  # the earlier name of ratio_per_iter
            row["same_cost"] = bool(abs(res.cost - croc_cost) <= 1e-6 * abs(croc_cost))
            row["ours_status"] = res.status.value
            row["load"] = [round(load0, 2), round(load1, 2)]
            rows.append(row)
    return rows


def kernel_sizes(systems=None) -> list[tuple[int, int]]:
    """(n, m) of the DDP solves the pipeline makes for each registered system (default: all):
    stage 1 with the relaxed modes as controls and the previous knot's modes in the state (its
    switching term: n + modes, m = controls + modes), stage 2 with the system's state and
    controls."""
    from .systems import available_systems

    sizes = set()
    for name in available_systems() if systems is None else systems:
        s = make_system(name)
        sizes.add((s.n, s.m))
        if s.n_modes > 1:
            sizes.add((s.n + s.n_modes, s.m + s.n_modes))
    return sorted(sizes)


_WARM_CHILD = """
import json, sys
from chddp_opt import ddp, seeds, stage2
sizes, first = json.loads(sys.argv[1]), sys.argv[2] == "1"
if first:
    seeds.warm_up()
    stage2.warm_up()
print(json.dumps([[n, m, t] for (n, m), t in ddp.warm_up([tuple(s) for s in sizes]).items()]))
"""


def warm_up(systems=None, processes: int = 1) -> dict:
    """Compile the numba kernels of every DDP size the pipeline uses for ``systems`` (default:
    all registered) into numba's on-disk cache, ahead of the first solve that needs numba (the
    fallback of the kernels' extension module, :mod:`chddp_opt.kernels`; ``make install`` runs
    both); seconds per size. Switches this process to numba, and runs its children with
    ``CHDDP_KERNELS=jit``.

    processes: compile the sizes in that many child processes at once (0: one per core, at most
    one per size); numba compiles one function at a time per process, so on 2 cores the six
    shipped sizes take about 20 s instead of 34 s. This process then loads every size, and
    compiles any a child did not leave in the cache (a child that failed, or two writing one
    cache index at once), so the result is the same as compiling here."""
    import json
    import subprocess
    import sys

    from . import kernels

    kernels.use_jit()
    env = dict(os.environ, CHDDP_KERNELS="jit")
    sizes = kernel_sizes(systems)
    processes = min(len(sizes), os.cpu_count() or 1) if processes == 0 else min(len(sizes), processes)
    child_s: dict = {}
    if processes > 1:
        by_cost = sorted(sizes, key=lambda s: -s[0] * s[1])  # the largest first, dealt round
        chunks = [by_cost[k::processes] for k in range(processes)]
        procs = [subprocess.Popen([sys.executable, "-c", _WARM_CHILD, json.dumps(c), "1" if k == 0 else "0"],
                                  stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, env=env)
                 for k, c in enumerate(chunks)]
        for proc in procs:
            out, _ = proc.communicate()
            if proc.returncode == 0 and out.strip():
                child_s.update({(n, m): t for n, m, t in json.loads(out.strip().splitlines()[-1])})
    here = load_kernels(systems)
    return {f"{n}x{m}": round(child_s.get((n, m), 0.0) + here[(n, m)], 3) for n, m in sizes}


def load_kernels(systems=None) -> dict[tuple[int, int], float]:
    """Have every kernel a solve of ``systems`` (default: all registered) calls ready in this
    process: the kernels' extension module's, else numba's, compiled or loaded from its cache;
    seconds per DDP size (:func:`chddp_opt.ddp.warm_up`)."""
    from .ddp import warm_up as warm
    from .seeds import warm_up as warm_seeds
    from .stage2 import warm_up as warm_stage2

    warm_seeds()
    warm_stage2()
    return warm(kernel_sizes(systems))


def install_kernels(systems=None) -> dict:
    """What ``make install`` does for the kernels (:mod:`chddp_opt.kernels`): numba's on-disk
    cache for every size of ``systems`` (:func:`warm_up`, the fallback), then this code's
    extension module of them unless it is there and intact. A build that fails (no C compiler)
    is one warning line: the kernels then run as numba compiles them. Modules of other versions
    of the kernels' source are swept, all but the newest 4 (:func:`chddp_opt.kernels.sweep`).
    Returns numba's seconds per size, ``swept`` (the modules removed, when any) and ``aot``: the
    module's path and build seconds (0 when it was there), or the error."""
    import sys

    from . import kernels
    from .compiled import _intact

    out = warm_up(systems, processes=0)
    path = kernels.library_path()
    swept = kernels.sweep()  # modules of older source versions, all but the newest few
    if swept:
        out["swept"] = swept
    if path.exists() and _intact(path):
        return dict(out, aot=dict(path=str(path), seconds=0.0))
    t = time.perf_counter()
    try:
        kernels.build(lambda: load_kernels(systems), path)
    except Exception as e:  # noqa: BLE001 - the product works without it
        why = (f"{type(e).__name__}: {e}".splitlines() or ["failed"])[0]
        print(f"chddp: warning: kernels not compiled ahead of time ({why}); numba compiles them instead",
              file=sys.stderr)
        return dict(out, aot=dict(error=why))
    return dict(out, aot=dict(path=str(path), seconds=round(time.perf_counter() - t, 1)))


def install_models(systems=None, faces=(8, 16)) -> dict:
    """What ``make install`` does for the compiled models: the libraries a solve of ``systems``
    (default: those of the shipped problems) loads, at the default options: stage 1's relaxed
    model, the objective's terms, stage 2's per-mode family for each face bucket in ``faces``
    (the shipped problems use 8 and 16). The models take the system's parameter values (box
    size, dt, gear speeds, control box, footprint) at run time, so after this a problem of these
    systems compiles nothing whatever those values (another structure, e.g. another number of
    gears, does). Returns the seconds per system (loading only, 0.1-0.2 s, when on disk)."""
    from .objective import fixed_mode_model
    from .problem import load_problem
    from .stage1 import Stage1Options, relaxed_model
    from .stage2 import stage2_model

    if systems is None:
        systems = sorted({load_problem(p).system for p in shipped_problems()})
    out = {}
    for name in systems:
        t = time.perf_counter()
        s = make_system(name)
        relaxed = relaxed_model(s, Stage1Options())
        relaxed.native()
        relaxed.native_terms()
        fixed_mode_model(s).native_terms()  # the objective (scores) needs only its terms
        for f in faces:
            family = [stage2_model(s, faces=f, mode=a) for a in range(s.n_modes)]
            family[0].native_terms()
            for md in family:
                md.native()
        out[name] = round(time.perf_counter() - t, 2)
    return out


def hddp_speed(T: int = 200, repeats: int = 5) -> dict:
    """Stage-1 time per DDP iteration on box pushing (goal behind the box, rotated 90 degrees)."""
    from .stage1 import reference_states, solve_stage1

    s = make_system("box_pushing")
    x0, goal, tol = np.zeros(3), np.array([-2.0, 0.0, np.pi / 2]), np.array([0.1, 0.1, 0.2])
    ref = reference_states(s, np.array([x0[:2], goal[:2]]), x0, goal, T)
    t, h = _median_time(lambda: solve_stage1(s, x0, goal, tol, ref), repeats)
    return dict(T=T, hddp_ms_per_iter=round(t / h.iterations * 1e3, 4),
                hddp_us_per_knot_iter=round(t / h.iterations / T * 1e6, 3), iterations=h.iterations,
                total_ms=round(t * 1e3, 2))


def peak_memory(horizons=(200, 2000)) -> list[dict]:
    """Peak memory (numpy + Python allocations, tracemalloc) of one DDP solve of the unicycle."""
    rows = []
    for T in horizons:
        ocp = unicycle_ocp(T)
        solve_ddp(ocp, np.zeros((T, 2)))
        tracemalloc.start()
        solve_ddp(ocp, np.zeros((T, 2)))
        _, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        rows.append(dict(T=T, peak_kib=round(peak / 1024, 1), bytes_per_knot=round(peak / T, 1)))
    return rows


def shipped_problems() -> list[str]:
    root = __import__("pathlib").Path(__file__).resolve().parent.parent / "problems"
    return sorted(str(p) for p in root.glob("*.yaml"))


def pipeline(paths=None, runs: int = 5, cold_runs: int = 2, options=None, one_thread: bool = True) -> list[dict]:
    """Wall time of the whole pipeline and of each stage on each problem (default: the shipped
    ones), cold and warm, interleaved over the problems round by round.

    - ``first_s``: the first solve of the problem in this process with an empty IRIS cache: it
      also pays loading (or compiling, when the on-disk caches are empty) the problem's compiled
      models and numba kernels; ``compile_s`` = first_s - cold_min_s estimates that part.
    - ``cold_*``: ``cold_runs`` rounds, each with an empty IRIS cache for every problem (regions
      computed; compiled code already loaded).
    - ``warm_*``: ``runs`` rounds with the IRIS regions cached (a user's second run).
    - ``one_thread_*`` (with ``one_thread``, when the base runs on more threads): the same warm
      runs with ``workers=1``, interleaved
      with them; ``thread_speedup`` = one_thread_median_s / warm_median_s (the result is the
      same: ``same_result``).
    Minimum and median of each; the stage times (regions_s, seed_s, stage1_s, stage2_s) are warm
    medians (``median_total_s`` = warm_median_s). ``cost_spread``: max - min cost over all
    runs (0 when the pipeline is deterministic). ``options``: base SolveOptions (its cache_dir is
    replaced).
    """
    import tempfile
    from dataclasses import replace

    from .pipeline import SolveOptions, solve
    from .problem import load_problem

    base = options or SolveOptions()
    one_thread = one_thread and base.threads > 1  # else the same runs twice
    problems = [load_problem(p) for p in (paths or shipped_problems())]
    first, cold, warm = {}, {p.name: [] for p in problems}, {p.name: [] for p in problems}
    single = {p.name: [] for p in problems}
    costs = {p.name: [] for p in problems}

    def timed(problem, cache: str, **changes):
        t = time.perf_counter()
        r = solve(problem, replace(base, cache_dir=cache, **changes))
        costs[problem.name].append(r.cost)
        return time.perf_counter() - t, r

    with tempfile.TemporaryDirectory() as root:
        for i, problem in enumerate(problems):  # also fills the IRIS cache of the warm runs
            first[problem.name] = timed(problem, os.path.join(root, f"first{i}"))[0]
        for k in range(cold_runs):
            for i, problem in enumerate(problems):
                cold[problem.name].append(timed(problem, os.path.join(root, f"cold{k}-{i}")))
        for _ in range(runs):
            for i, problem in enumerate(problems):
                warm[problem.name].append(timed(problem, os.path.join(root, f"first{i}")))
                if one_thread:
                    single[problem.name].append(timed(problem, os.path.join(root, f"first{i}"), workers=1))
    rows = []
    for problem in problems:
        name = problem.name
        w = [t for t, _ in warm[name]]
        c = [t for t, _ in cold[name]]
        res = [r for _, r in warm[name]]
        med = lambda key: round(statistics.median(r.timings[key] for r in res), 4)
        row = dict(problem=name, success=all(r.success for _, r in warm[name] + cold[name]),
                   cost=res[0].cost, cost_spread=float(np.ptp(costs[name])),
                   first_s=round(first[name], 4),
                   cold_min_s=round(min(c), 4) if c else None,
                   cold_median_s=round(statistics.median(c), 4) if c else None,
                   cold_regions_s=round(statistics.median(r.timings["regions"] for _, r in cold[name]), 4)
                   if c else None,
                   warm_min_s=round(min(w), 4), warm_median_s=round(statistics.median(w), 4),
                   median_total_s=round(statistics.median(w), 4), regions_s=med("regions"),
                   seed_s=med("seed"), stage1_s=med("stage1"), stage2_s=med("stage2"))
        row["compile_s"] = round(max(0.0, first[name] - min(c)), 4) if c else None
        if single[name]:
            one = [t for t, _ in single[name]]
            row.update(one_thread_min_s=round(min(one), 4), one_thread_median_s=round(statistics.median(one), 4),
                       thread_speedup=round(statistics.median(one) / statistics.median(w), 3),
                       same_result=all(r.cost == res[0].cost and np.array_equal(r.us, res[0].us)
                                       for _, r in single[name]))
        rows.append(row)
    return rows


def _job_name(qualname: str) -> str:
    """A traced job's name without the wrappers: ``stage1_portfolio.<locals>.<lambda>`` ->
    ``stage1_portfolio``."""
    parts = [p for p in qualname.split(".") if p not in ("<locals>", "<lambda>", "<listcomp>")]
    return ".".join(parts) or qualname


def timeline(path: str | None = None, workers: int = 2, cache_dir: str | None = None) -> dict:
    """Where a warm solve's wall time goes on threads: the problem (default: box_corridor) is
    solved once untimed, then once with :func:`chddp_opt.threads.tracing` on.

    Returns dict(problem, workers, wall_s, cpu_s (the process's CPU seconds during the solve),
    utilisation = cpu_s / (workers x wall_s), timings (the result's), cost, jobs, busy_s). jobs:
    one dict per job in start order (thread, depth, start_s and end_s from the solve's start,
    cpu_s of the thread, job: the function that made it); busy_s: per thread, the CPU seconds of
    its outermost jobs. A job on ``MainThread`` ran there because its ``run_all`` call had a
    single job or one thread: nothing else ran beside it unless it made a pool itself."""
    import tempfile
    from dataclasses import replace

    from . import threads
    from .pipeline import SolveOptions, solve
    from .problem import load_problem

    path = path or os.path.join(os.path.dirname(shipped_problems()[0]), "box_corridor.yaml")
    problem = load_problem(path)
    with tempfile.TemporaryDirectory() as tmp:
        options = replace(SolveOptions(seed=0, workers=workers), cache_dir=cache_dir or tmp)
        solve(problem, options)
        with threads.tracing() as trace:
            c0, t0 = time.process_time(), time.perf_counter()
            r = solve(problem, options)
            wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    jobs = [dict(thread=name, depth=depth, start_s=round(a - t0, 4), end_s=round(b - t0, 4), cpu_s=round(c, 4),
                 job=_job_name(q)) for name, depth, a, b, c, q in sorted(trace, key=lambda e: e[2])]
    busy: dict[str, float] = {}
    for j in jobs:
        if j["depth"] == 0:
            busy[j["thread"]] = round(busy.get(j["thread"], 0.0) + j["cpu_s"], 4)
    return dict(problem=problem.name, workers=workers, wall_s=round(wall, 4), cpu_s=round(cpu, 4),
                utilisation=round(cpu / (max(1, workers) * wall), 3), cost=r.cost,
                timings={k: round(v, 4) for k, v in r.timings.items()}, jobs=jobs, busy_s=busy)


_COLD_SCRIPT = """
import json, sys, time
t0 = time.perf_counter()
import chddp_opt.compiled as cc
builds = []
real = cc._build
def timed(fs, folder, lib, c):
    t = time.perf_counter()
    out = real(fs, folder, lib, c)
    builds.append(time.perf_counter() - t)
    return out
cc._build = timed
from chddp_opt.pipeline import SolveOptions, solve
from chddp_opt.problem import load_problem
t1 = time.perf_counter()
p = load_problem(sys.argv[1])
r = solve(p, SolveOptions(cache_dir=sys.argv[2]))
t2 = time.perf_counter()
print(json.dumps(dict(import_s=t1 - t0, solve_s=t2 - t1, success=r.success, cost=r.cost,
                      timings=r.timings, compile_s=sum(builds), libraries=len(builds))))
from chddp_opt.cli import exit_without_teardown
exit_without_teardown(0)  # as the chddp command ends
"""

_WARM_UP_SCRIPT = """
import json, sys, time
t = time.perf_counter()
from chddp_opt import bench
sizes = bench.install_kernels()  # as make install runs it
t_models = time.perf_counter()
models = bench.install_models() if sys.argv[1] == "1" else {}
print(json.dumps(dict(warm_up_s=time.perf_counter() - t, models_s=time.perf_counter() - t_models, sizes=sizes,
                      models=models)))
"""


def cold_start(path: str | None = None, python: str | None = None, install: bool = True,
               models: bool = True) -> dict:
    """A first solve in fresh processes, each with its own empty caches in a temporary folder:

    - ``install`` (with ``install=True``): ``make install``'s kernels (:func:`install_kernels`)
      in fresh caches, and with ``models`` its compiled models (:func:`install_models`);
      seconds (``models_s`` of them the models), the sizes and systems;
    - ``fresh``: a fresh clone's first solve (``make demo``): empty IRIS cache, the caches as
      the install left them (``models=False``: no compiled model, as for a user's own system;
      ``install=False``: nothing at all); ``compile_s``: seconds in the C compiler (and its
      checks), ``libraries`` built;
    - ``warm_caches``: the same command again, all caches as the first left them (a user's
      second command).

    Wall seconds of the imports, of the solve and of the whole process (the interpreter's start
    included; its teardown skipped, as the ``chddp`` command skips it)."""
    import json
    import subprocess
    import sys
    import tempfile

    path = path or shipped_problems()[0]
    out = {}
    with tempfile.TemporaryDirectory() as root:
        env = dict(os.environ, CHDDP_CACHE=os.path.join(root, "compiled"),
                   NUMBA_CACHE_DIR=os.path.join(root, "numba"))
        env.pop("CHDDP_NO_COMPILE", None)
        steps = [("install", [_WARM_UP_SCRIPT, "1" if models else "0"])] if install else []
        steps += [(label, [_COLD_SCRIPT, path, os.path.join(root, "iris")]) for label in ("fresh", "warm_caches")]
        for label, args in steps:
            t = time.perf_counter()
            proc = subprocess.run([python or sys.executable, "-c", *args], env=env, capture_output=True, text=True,
                                  check=True)
            wall = time.perf_counter() - t
            row = json.loads(proc.stdout.strip().splitlines()[-1])
            row["process_s"] = wall
            out[label] = row
    out["problem"] = path
    return out


def command_time(path: str | None = None, runs: int = 7, python: str | None = None) -> dict:
    """Wall seconds of the command ``chddp solve PATH --quiet`` (default: ``make demo``'s
    problem) in fresh processes, with the caches as they are, after one untimed run that fills
    them: what a user's second and later commands take, the interpreter's start and every
    import included. Runs the ``chddp`` script beside ``python`` (default: this interpreter),
    else ``python -m chddp_opt.cli``. Returns dict(problem, runs, min_s, median_s, seconds
    [every run]); RuntimeError (one line) when a run does not solve the problem."""
    import subprocess
    import sys
    import tempfile
    from pathlib import Path

    path = path or os.path.join(os.path.dirname(shipped_problems()[0]), "box_medium.yaml")
    python = python or sys.executable
    script = Path(python).with_name("chddp")
    cmd = [str(script)] if script.is_file() else [python, "-m", "chddp_opt.cli"]
    seconds = []
    with tempfile.TemporaryDirectory() as out:
        for k in range(runs + 1):
            t = time.perf_counter()
            proc = subprocess.run([*cmd, "solve", path, "--out", os.path.join(out, str(k)), "--quiet"],
                                  capture_output=True, text=True)
            wall = time.perf_counter() - t
            if proc.returncode != 0:
                why = (proc.stderr.strip().splitlines() or [f"exit {proc.returncode}"])[-1]
                raise RuntimeError(f"chddp solve {path} ended with exit {proc.returncode}: {why}")
            if k:
                seconds.append(wall)
    return dict(problem=path, runs=runs, min_s=min(seconds), median_s=statistics.median(seconds),
                seconds=seconds)


def obstacle_field(seed: int, n_obstacles: int, size: float = 20.0, side: float = 0.8, gap: float = 1.2,
                   system: str = "box_pushing", horizon: int | None = None):
    """A reproducible field of ``n_obstacles`` square obstacles (side ``side`` m, randomly rotated)
    in the workspace [[0, 0], [size, size]], for scaling studies.

    Start (1.5, 1.5) heading 0, goal (size - 1.5, size - 1.5) heading pi/2. Placement is a
    jittered grid (random sequential placement jams long before 50 squares fit in 20 m): the
    field is cut into k x k cells, the largest k whose cells hold a square of any rotation with
    ``gap`` / 2 to spare on every side; the squares go into randomly chosen cells, each randomly
    rotated and shifted inside its cell. So every two squares, and every square and wall, are at
    least ``gap`` apart (every corridor passes a disc of diameter ``gap``), squares keep
    ``gap + 0.5`` m from the start and goal, and the goal is always reachable. Uses
    ``numpy.random.default_rng(seed)`` only. Returns a :class:`~chddp_opt.problem.Problem`
    (``parse_problem``) named ``field-{n}-{seed}``; ``horizon`` fixes its horizon.

    Raises ValueError when the squares do not fit (for the defaults: more than about 60).
    """
    from shapely import Point, Polygon

    from .problem import parse_problem

    rng = np.random.default_rng(seed)
    start, goal = np.array([1.5, 1.5]), np.array([size - 1.5, size - 1.5])
    reach = side / np.sqrt(2.0)  # half the bounding box of a square at 45 degrees
    k = int((size - gap) // (gap + 2 * reach))
    cell = (size - gap) / k if k > 0 else 0.0
    polys: list = []
    for idx in rng.permutation(k * k) if k > 0 else []:
        if len(polys) == n_obstacles:
            break
        a = rng.uniform(0.0, np.pi / 2)
        e = side * (abs(np.cos(a)) + abs(np.sin(a))) / 2  # half-extent of this rotated square
        lo = gap / 2 + np.array([idx % k, idx // k]) * cell + gap / 2 + e
        c = lo + rng.uniform(0.0, 1.0, 2) * (cell - gap - 2 * e)
        R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
        half = side / 2
        verts = np.round(np.array([[-half, -half], [half, -half], [half, half], [-half, half]]) @ R.T + c, 4)
        poly = Polygon(verts)
        if poly.distance(Point(*start)) < gap + 0.5 or poly.distance(Point(*goal)) < gap + 0.5:
            continue
        polys.append(poly)
    if len(polys) < n_obstacles:
        raise ValueError(f"n_obstacles: only {len(polys)} squares of side {side} with gaps {gap} fit in a "
                         f"{size} m field")
    mapping = dict(name=f"field-{n_obstacles}-{seed}", system=system, workspace=[[0.0, 0.0], [size, size]],
                   start=[float(start[0]), float(start[1]), 0.0], goal=[float(goal[0]), float(goal[1]), 1.5708],
                   obstacles=[np.asarray(q.exterior.coords)[:-1].tolist() for q in polys])
    if horizon is not None:
        mapping["horizon"] = int(horizon)
    return parse_problem(mapping)


def horizon_problem(T: int, path: str | None = None):
    """A shipped box problem (default ``box_easy``) with its horizon fixed to T steps."""
    import pathlib

    import yaml

    from .problem import parse_problem

    path = path or str(pathlib.Path(__file__).resolve().parent.parent / "problems" / "box_easy.yaml")
    with open(path) as f:
        mapping = yaml.safe_load(f)
    mapping["horizon"] = int(T)
    mapping["name"] = f"{mapping.get('name', 'box')}-T{T}"
    return parse_problem(mapping)


def growth_exponent(sizes, times) -> float | None:
    """Least-squares slope of log(time) against log(size): time ~ size^slope (None if < 2 points)."""
    x, y = np.log(np.asarray(sizes, float)), np.log(np.maximum(np.asarray(times, float), 1e-9))
    if len(x) < 2 or np.ptp(x) == 0:
        return None
    return float(np.polyfit(x, y, 1)[0])


def scaling(obstacles=(5, 10, 20, 30, 50), horizons=(100, 200, 400, 800, 1600), seed: int = 0,
            runs: int = 1, whole: bool = True, options=None) -> dict:
    """Time against the number of obstacles N and against the horizon T.

    Obstacles: :func:`obstacle_field` (seed, N) in a 20 m field; each run a fresh IRIS cache, so
    regions are computed. ``whole``: the whole pipeline (``timings`` of the result: seed,
    regions, stage1, stage2, total); otherwise only the seed paths and the regions, run as the
    pipeline runs them, with their CPU times too (``*_cpu``: this process's, which a shared machine
    disturbs less than wall time). Horizon: :func:`horizon_problem` (T), whole pipeline. Sizes are
    interleaved round by round; per size the minimum and the median over ``runs``. Exponents:
    :func:`growth_exponent` of each quantity's minimum (the model time ~ size^p; p <= 1.1 is the
    issue's target). Returns dict(obstacles=[rows], horizon=[rows], exponents={...}).
    """
    import tempfile
    from dataclasses import replace

    from .paths import densify
    from .pipeline import SolveOptions, solve
    from .regions import compute_regions
    from .seeds import homotopy_paths

    base = options or SolveOptions()

    def seeds_and_regions(problem, cache):
        system, env = problem.make_system(), problem.environment()
        ix, iy, _ = system.pose
        s, g = np.asarray(problem.start)[[ix, iy]], np.asarray(problem.goal)[[ix, iy]]
        t, c = time.perf_counter(), time.process_time()
        paths = homotopy_paths(env, s, g, system.circumradius + base.seed_margin, k=base.homotopy_classes,
                               max_pops=base.seed_max_pops)
        t_seed, c_seed = time.perf_counter() - t, time.process_time() - c
        t, c = time.perf_counter(), time.process_time()
        pts = np.vstack([densify(sp.points, base.densify_step) for sp in paths])
        reg = compute_regions(env, 0.0, seed_points=pts, coverage_target=base.coverage_target,
                              max_regions=base.max_regions, seed=base.seed, cache_dir=cache)
        t_reg, c_reg = time.perf_counter() - t, time.process_time() - c
        return dict(seed=t_seed, regions=t_reg, total=t_seed + t_reg, seed_cpu=c_seed, regions_cpu=c_reg,
                    classes=len(paths), n_regions=len(reg), coverage=round(reg.coverage, 4))

    def measure(make, sizes, full):
        keys = (("seed", "regions", "stage1", "stage2", "total") if full
                else ("seed", "regions", "total", "seed_cpu", "regions_cpu"))
        samples = {n: [] for n in sizes}
        with tempfile.TemporaryDirectory() as root:
            for r in range(runs):
                for n in sizes:
                    problem = make(n)
                    cache = os.path.join(root, f"{n}-{r}")
                    if full:
                        res = solve(problem, replace(base, cache_dir=cache))
                        row = {k: res.timings.get(k, 0.0) for k in keys}
                        row.update(success=bool(res.success), cost=float(res.cost), horizon=res.horizon)
                    else:
                        row = seeds_and_regions(problem, cache)
                    samples[n].append(row)
        rows = []
        for n in sizes:
            got = samples[n]
            row = dict(size=n)
            for k in keys:
                vals = [g[k] for g in got]
                row[f"{k}_min_s"] = round(min(vals), 4)
                row[f"{k}_median_s"] = round(statistics.median(vals), 4)
            for k in got[0]:
                if k not in keys:
                    row[k] = got[-1][k]
            rows.append(row)
        exps = {k: growth_exponent(sizes, [r[f"{k}_min_s"] for r in rows]) for k in keys}
        return rows, {k: (round(v, 3) if v is not None else None) for k, v in exps.items()}

    out: dict = {}
    if obstacles:
        rows, exps = measure(lambda n: obstacle_field(seed, n), list(obstacles), whole)
        for r in rows:
            r["obstacles"] = r.pop("size")
        out["obstacles"], out.setdefault("exponents", {})["obstacles"] = rows, exps
    if horizons:
        rows, exps = measure(horizon_problem, list(horizons), True)
        for r in rows:
            r["T"] = r.pop("size")
        out["horizon"], out.setdefault("exponents", {})["horizon"] = rows, exps
    return out


#: seeded random problems per system that the README's success rates are measured on
RANDOM_SEEDS = {"box_pushing": range(16), "hybrid_integrator": range(10), "dubins_gears": range(10)}


def random_problems(systems=None, seeds: dict | None = None) -> list[dict]:
    """Solve seeded random problems (``random_problem(seed, system)``, horizon chosen by the
    pipeline): one row per problem with success, cost, mode switches, shortest segment, seconds."""
    from .pipeline import SolveOptions, solve
    from .problem import random_problem

    seeds = seeds or RANDOM_SEEDS
    rows = []
    for system in systems or list(seeds):
        for seed in seeds[system]:
            problem = random_problem(seed, system)
            t = time.perf_counter()
            r = solve(problem, SolveOptions(seed=0))
            rows.append(dict(system=system, seed=seed, success=r.success, cost=r.cost,
                             mode_switches=r.mode_switches, shortest_segment=r.shortest_segment,
                             horizon=r.horizon, seconds=round(time.perf_counter() - t, 3)))
    return rows


def study_problems(seeds: int = 24) -> list[tuple[str, object]]:
    """The problems the studies run on, as (name, Problem): the shipped ones and ``random_problem``
    seeds 0 to seeds-1 of box_pushing, dubins_gears and hybrid_integrator (81 with 24)."""
    from .problem import load_problem, random_problem

    out = [(os.path.basename(p)[:-5], load_problem(p)) for p in shipped_problems()]
    return out + [(f"{s}:{k}", random_problem(k, s)) for s in ("box_pushing", "dubins_gears", "hybrid_integrator")
                  for k in range(seeds)]


def plan_fingerprints(problems=None, workers: int = 1, cache_dir: str | None = None) -> dict[str, dict]:
    """What a release solves, to compare with another release's: per problem (default
    :func:`study_problems` ``(seeds=4)``; or (name, Problem) pairs) the SHA-1 of the returned
    states, controls and modes (bytes, so "the same plan" means the same bits), the cost and
    success, one solve with ``SolveOptions(seed=0, workers=workers)``. Run it from each tree
    (``python -c "import json; from chddp_opt import bench; print(json.dumps(bench.plan_fingerprints()))"``)
    and compare the digests. cache_dir: the IRIS cache (None: none)."""
    import hashlib

    from .pipeline import SolveOptions, solve

    out = {}
    for name, problem in problems or study_problems(seeds=4):
        r = solve(problem, SolveOptions(seed=0, workers=workers, cache_dir=cache_dir))
        digest = hashlib.sha1()
        for a in (r.xs, r.us, r.modes):
            digest.update(np.ascontiguousarray(a).tobytes())
        out[name] = dict(digest=digest.hexdigest(), cost=float(r.cost), success=bool(r.success))
    return out


def option_study(variants: dict, problems=None, cache_dir: str | None = None) -> list[dict]:
    """Plans and work of pipeline option variants against the defaults, problem by problem.

    variants: name -> SolveOptions (their ``workers`` and ``cache_dir`` are replaced). Each
    problem (default :func:`study_problems`; or (name, Problem) pairs) is solved on one thread
    with ``SolveOptions()`` (variant "default") and with each variant. One row per (problem,
    variant): cost, mode switches, success, ``same_plan`` (states and modes the default's, bit
    for bit), ``cost_change`` (relative to the default's cost), the DDP iterations and
    line-search trials of stage 1 and of stage 2 over the whole solve (every portfolio run,
    restoration and merge trial), and seconds (the default's include computing the IRIS regions,
    which the variants find cached). Work is counted, not timed, so what a variant
    saves can be read on a busy machine; time it side by side (:func:`pipeline`) before
    trusting seconds. cache_dir: the IRIS cache (None: a temporary one, filled by the defaults'
    solves)."""
    import tempfile
    from dataclasses import replace

    from .ddp import HistoryCallback
    from .pipeline import SolveOptions, solve

    problems = study_problems() if problems is None else problems
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        cache = cache_dir or tmp
        runs = {"default": SolveOptions(), **variants}
        for name, problem in problems:
            ref = None
            for label, opts in runs.items():
                w1, w2 = HistoryCallback(), HistoryCallback()
                s1, s2 = opts.stage1, opts.stage2
                opts = replace(opts, workers=1, cache_dir=cache,
                               stage1=replace(s1, ddp=replace(s1.ddp, callbacks=s1.ddp.callbacks + (w1,))),
                               stage2=replace(s2, ddp=replace(s2.ddp, callbacks=s2.ddp.callbacks + (w2,))))
                t = time.perf_counter()
                r = solve(problem, opts)
                seconds = time.perf_counter() - t
                if ref is None:
                    ref = r
                same = r.xs.shape == ref.xs.shape and bool(np.array_equal(r.xs, ref.xs)
                                                             and np.array_equal(r.modes, ref.modes))
                rows.append(dict(problem=name, variant=label, cost=r.cost, switches=r.mode_switches,
                                 success=r.success, same_plan=same,
                                 cost_change=float(r.cost / ref.cost - 1) if np.isfinite(ref.cost) else float("nan"),
                                 stage1_iterations=len(w1.history), stage1_trials=sum(h.trials for h in w1.history),
                                 stage2_iterations=len(w2.history), stage2_trials=sum(h.trials for h in w2.history),
                                 seconds=round(seconds, 3)))
    return rows


def pruning_study(problems=None) -> dict:
    """Stage-2 pruning (``SolveOptions.prune_ratio``) checked: each problem (default: the shipped
    ones, ``random_problem`` seeds 0-11 of box_pushing, dubins_gears and hybrid_integrator, and
    ``box_easy`` at T = 800 and 1600; or (name, Problem) pairs) is solved on one thread with
    pruning off, every stage-2 run's objective recorded after its first barrier run and at its
    end, then with pruning on. Returns dict(rows=[per problem: same_plan (cost, modes and
    success to the bit), pruned runs, candidates, seconds off and on], ratios=[final / first
    objective of every run that reached the goal after its first barrier run, and ran more],
    unreached=[the same for the runs that had not reached it])."""
    from dataclasses import replace

    from . import stage2
    from .evaluation import reaches_goal
    from .pipeline import SolveOptions, solve
    from .result import StageStatus

    if problems is None:
        problems = study_problems(seeds=12) + [(f"box_easy-T{T}", horizon_problem(T)) for T in (800, 1600)]
    real, record = stage2._stage2_steps, []

    def spy(system, x0, goal, tol, modes, *args, **kwargs):
        steps, message, first = real(system, x0, goal, tol, modes, *args, **kwargs), None, None
        while True:
            try:
                out = steps.send(message)
            except StopIteration as end:
                res = end.value
                if first is not None and res.ddp is not None and res.record.details["runs"] > 1:
                    final = res.ddp.cost_terms["control"] + res.ddp.cost_terms["goal"]
                    record.append((first[0], final / first[1]))
                return res
            if first is None:
                first = (reaches_goal(system, out[2][-1], goal, tol), out[1])
            message = yield out

    rows, ratios, unreached = [], [], []
    base = SolveOptions(workers=1)
    for name, problem in problems:
        record.clear()
        stage2._stage2_steps = spy
        try:
            t = time.perf_counter()
            off = solve(problem, replace(base, prune_ratio=None))
            t_off = time.perf_counter() - t
        finally:
            stage2._stage2_steps = real
        ratios += [r for reached, r in record if reached]
        unreached += [r for reached, r in record if not reached]
        t = time.perf_counter()
        on = solve(problem, base)
        t_on = time.perf_counter() - t
        same = (repr(off.cost), off.success) == (repr(on.cost), on.success) and np.array_equal(off.modes, on.modes)
        rows.append(dict(problem=name, same_plan=bool(same), cost=off.cost, candidates=len(on.candidates),
                         pruned=sum(c.stage2.record.status is StageStatus.PRUNED for c in on.candidates),
                         seconds_off=round(t_off, 3), seconds_on=round(t_on, 3)))
    return dict(rows=rows, ratios=ratios, unreached=unreached)


#: line-search variants compared by :func:`stage2_line_search` (DDPOptions fields)
LINE_SEARCHES = {
    "tassa": dict(alpha_start="one", fraction_to_boundary=0.0),
    "adaptive": dict(alpha_start="adaptive", fraction_to_boundary=0.0),
    "boundary": dict(alpha_start="one", fraction_to_boundary=0.995),
    "boundary x2": dict(alpha_start="one", fraction_to_boundary=2.0),  # stage 2's default
    "adaptive+boundary": dict(alpha_start="adaptive", fraction_to_boundary=0.995),
}


def stage2_calls(paths=None, options=None) -> list[tuple[str, tuple, dict]]:
    """The stage-2 solves the pipeline makes on each problem (default: the shipped box problems),
    captured as (problem name, (), arguments by name) of :func:`chddp_opt.stage2.solve_stage2`
    (its deadline dropped), so that stage 2 can be re-run alone on the same inputs. The pipeline
    runs on one thread here: the same plans, and no speculative merge trial that a success
    before it cut short (on threads which of those start depends on timing); and without
    pruning (``SolveOptions.prune_ratio``), so that every captured run went to its end, as a
    replay does."""
    from dataclasses import replace

    from . import pipeline, stage2
    from .problem import load_problem

    paths = paths or [p for p in shipped_problems() if os.path.basename(p).startswith("box_")]
    calls: list[tuple[str, tuple, dict]] = []
    real = stage2._stage2_steps  # every stage-2 solve (Stage2Run, solve_stage2) starts it
    signature = inspect.signature(stage2.solve_stage2)
    for path in paths:
        problem = load_problem(path)

        def spy(*args, **kwargs):
            bound = signature.bind(*args, **kwargs)
            bound.apply_defaults()
            # by name, and without the pipeline's deadline (a clock reading of that run)
            calls.append((problem.name, (), dict(bound.arguments, deadline=None)))
            return real(*args, **kwargs)

        stage2._stage2_steps = spy
        try:
            pipeline.solve(problem, replace(options or pipeline.SolveOptions(), workers=1, prune_ratio=None))
        finally:
            stage2._stage2_steps = real
    return calls


def stage2_line_search(paths=None, variants=None, repeats: int = 3, calls=None) -> list[dict]:
    """Stage 2 alone on the pipeline's own stage-2 inputs (:func:`stage2_calls`), under each
    line-search variant (name -> DDPOptions fields, default :data:`LINE_SEARCHES`), interleaved
    ``repeats`` times. One row per (problem, variant), summed over the problem's stage-2 solves:
    seconds (min and median over repeats, wall and CPU), DDP iterations, accepted iterations,
    line-search rollouts (trials), trials per accepted iteration, the objective (control + goal)
    of each solve's result (None where its restoration failed) and whether every result passed
    the exact collision check."""
    from dataclasses import replace

    from .ddp import HistoryCallback
    from .stage2 import solve_stage2

    variants = variants or LINE_SEARCHES
    calls = calls if calls is not None else stage2_calls(paths)
    problems = sorted({name for name, _, _ in calls}, key=[c[0] for c in calls].index)

    def run(name: str, fields: dict) -> dict:
        wall = cpu = 0.0
        iters = accepted = trials = 0
        objective, free = [], True
        for pname, args, kwargs in calls:
            if pname != name:
                continue
            base = kwargs["options"]
            hist = HistoryCallback()
            ddp = replace(base.ddp, callbacks=base.ddp.callbacks + (hist,), **fields)
            kwargs = dict(kwargs, options=replace(base, ddp=ddp))
            t, c = time.perf_counter(), time.process_time()
            res = solve_stage2(*args, **kwargs)
            wall += time.perf_counter() - t
            cpu += time.process_time() - c
            iters += len(hist.history)
            accepted += sum(h.accepted for h in hist.history)
            trials += sum(h.trials for h in hist.history)
            if res.ddp is None:  # restoration failed: no stage-2 trajectory
                objective.append(None)
            else:
                objective.append(round(res.ddp.cost_terms["control"] + res.ddp.cost_terms["goal"], 6))
                free &= bool(kwargs["feasibility"].exact(res.ddp.xs).collision_free)
        return dict(wall=wall, cpu=cpu, iterations=iters, accepted=accepted, trials=trials,
                    objective=objective, collision_free=free)

    out: dict[tuple[str, str], list[dict]] = {}
    for r in range(repeats):
        names = list(variants)
        names = names[r % len(names):] + names[:r % len(names)]
        for p in problems:
            for v in names:
                out.setdefault((p, v), []).append(run(p, variants[v]))
    rows = []
    for (p, v), runs in out.items():
        last = runs[-1]
        rows.append(dict(problem=p, variant=v, solves=sum(1 for c in calls if c[0] == p),
                         wall_min_s=round(min(x["wall"] for x in runs), 4),
                         wall_median_s=round(statistics.median(x["wall"] for x in runs), 4),
                         cpu_min_s=round(min(x["cpu"] for x in runs), 4),
                         iterations=last["iterations"], accepted=last["accepted"], trials=last["trials"],
                         trials_per_accepted=round(last["trials"] / max(1, last["accepted"]), 2),
                         objective=last["objective"],
                         objective_sum=round(sum(j for j in last["objective"] if j is not None), 6),
                         collision_free=last["collision_free"]))
    return sorted(rows, key=lambda r: (problems.index(r["problem"]), list(variants).index(r["variant"])))
