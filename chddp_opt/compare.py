"""``chddp compare``: run several methods on several problems over many seeds (SPEC 6, issue 8).

    chddp compare P [P ...] --methods chddp,kdrrt,kdrrt+chddp,miqp --seeds 50
                  [--workers N] [--out DIR] [--time-limit S] [--all-seeds]

Every run goes through :func:`chddp_opt.solve`, so each method is scored by the same objective and
the same exact collision check (:mod:`chddp_opt.evaluation`). The table gives, per problem and
method: runs, success rate, cost mean and standard error (over successful runs), median cost,
mode switches (mean and median), wall time per run, and for the CHDDP rows the ratio of their mean
cost to the KDRRT mean cost (the CHDDP paper's comparison). With ``--out DIR`` it writes
``DIR/compare.json`` (rows and one summary per run), ``DIR/costs.png`` (cost bars with standard-
error bars, one group per problem) and ``DIR/<problem>_trajectories.png`` (each method's
median-cost trajectory side by side, colour = mode).

Design choices:

* Seeds: the sampling methods (``kdrrt``, ``kdrrt+chddp``) run every seed; the optimisation
  methods (``chddp``, ``miqp``) run seed 0 only, as in the paper (one CHDDP run against the mean of
  50 KDRRT runs), unless ``all_seeds`` is set.
* A method whose module is not available (the MIQP before it exists, or a missing solver) is
  skipped with a one-line note; a run that raises is recorded as status ``error`` with its
  message and counts as a failure.
* Runs are independent jobs on a :class:`concurrent.futures.ProcessPoolExecutor` with the
  ``spawn`` start method (forking a process that already holds OMPL, CasADi or numba threads is
  unsafe); compiled code and IRIS regions are cached on disk, so a worker pays their cost once.
  ``workers=1`` runs in this process. Results do not depend on the number of workers or the
  order of the jobs: every run is seeded on its own.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import math
import os
import subprocess
import sys
import time
import warnings
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from .files import jsonable, write_json_atomic
from .threads import one_thread_per_solve

__all__ = ["compare", "format_table", "add_parser", "run", "SEEDED_METHODS", "METHOD_MODULES"]

#: methods whose result depends on the seed by design (sampling): they run every seed
SEEDED_METHODS = ("kdrrt", "kdrrt+chddp")
#: the module each method needs (checked before running; missing -> skipped with a note)
METHOD_MODULES = {"chddp": "chddp_opt.pipeline", "kdrrt": "chddp_opt.baselines.kdrrt",
                  "kdrrt+chddp": "chddp_opt.baselines.kdrrt", "miqp": "chddp_opt.baselines.miqp"}


@dataclass(frozen=True)
class _Job:
    path: str
    method: str
    seed: int
    time_limit: float | None


def _run_job(job: _Job) -> dict:
    """One solve (in a worker process): a summary dict with the trajectory as arrays."""
    import chddp_opt

    from .compiled import cache_dir
    from .pipeline import SolveOptions
    from .problem import load_problem

    problem = load_problem(job.path)
    base = dict(problem=problem.name, path=job.path, method=job.method, seed=job.seed)
    t = time.perf_counter()
    try:
        options = SolveOptions(seed=job.seed, cache_dir=str(cache_dir() / "iris"))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            r = chddp_opt.solve(problem, options, method=job.method, time_limit=job.time_limit)
    except Exception as e:  # a crashing run is a failed run, not a crashed comparison
        return _error_run(job, problem.name, e, time.perf_counter() - t)
    return dict(base, status=r.status.value, success=bool(r.success), cost=float(r.cost),
                mode_switches=int(r.mode_switches), horizon=int(r.horizon),
                seconds=time.perf_counter() - t,
                timings={k: float(v) for k, v in r.timings.items()}, reason=r.reason,
                iterations={k: int(v) for k, v in r.iterations.items()},
                initial=r.extra.get("kdrrt"), origin=r.extra.get("origin"),
                xs=np.asarray(r.xs, float), modes=np.asarray(r.modes, int))


def _error_run(job: _Job, name: str, error: BaseException, seconds: float = math.nan) -> dict:
    """The summary of a run that raised (or whose worker died): a failure with the message."""
    return dict(problem=name, path=job.path, method=job.method, seed=job.seed, status="error",
                success=False, cost=math.nan, mode_switches=None, horizon=0, seconds=seconds,
                reason=f"{type(error).__name__}: {error}".splitlines()[0], xs=None, modes=None)


def _unavailable(method: str) -> str | None:
    """None if the method can run here, else a one-line note saying why it is skipped."""
    module = METHOD_MODULES[method]
    try:
        if importlib.util.find_spec(module) is None:
            return f"{method}: skipped ({module} is not available yet)"
        importlib.import_module(module)
    except Exception as e:  # e.g. a solver package that is not installed
        return f"{method}: skipped ({module} cannot be imported: {type(e).__name__}: {e})"
    return None


def _stats(values: Sequence[float]) -> tuple[float, float, float, float]:
    """mean, standard error (std ddof=1 / sqrt(n); 0 for one value), median, std; NaN if empty."""
    v = np.asarray([x for x in values if x is not None and np.isfinite(x)], float)
    if len(v) == 0:
        return math.nan, math.nan, math.nan, math.nan
    std = float(np.std(v, ddof=1)) if len(v) > 1 else 0.0
    return float(np.mean(v)), std / math.sqrt(len(v)), float(np.median(v)), std


def _median_run(runs: list[dict]) -> dict | None:
    """The successful run with the (lower) median cost, else the first run with a trajectory."""
    ok = sorted((r for r in runs if r["success"]), key=lambda r: (r["cost"], r["seed"]))
    if ok:
        return ok[(len(ok) - 1) // 2]
    return next((r for r in runs if r.get("xs") is not None and len(r["xs"])), None)


def _kdrrt_iterations(rs: list[dict]) -> dict:
    """Median and largest number of KDRRT iterations over the runs that have a KDRRT stage (the
    machine-independent measure of its budget), NaN otherwise."""
    its = [r["iterations"]["kdrrt"] for r in rs if "kdrrt" in (r.get("iterations") or {})]
    if not its:
        return dict(kdrrt_iterations_median=math.nan, kdrrt_iterations_max=math.nan)
    return dict(kdrrt_iterations_median=float(np.median(its)), kdrrt_iterations_max=float(np.max(its)))


def _own_start(ok: list[dict]) -> dict:
    """For runs refined from a KDRRT plan (kdrrt+chddp): cost over the cost of the plan each run
    started from (mean and worst), and the fraction of runs with fewer mode switches than it."""
    pairs = [(r["cost"] / r["initial"]["cost"], r["mode_switches"] < r["initial"]["mode_switches"])
             for r in ok if r.get("initial") and r["initial"].get("cost")]
    if not pairs:
        return dict(own_start_ratio_mean=math.nan, own_start_ratio_max=math.nan,
                    fewer_switches_than_start=math.nan)
    ratio = np.array([p[0] for p in pairs])
    return dict(own_start_ratio_mean=float(np.mean(ratio)), own_start_ratio_max=float(np.max(ratio)),
                fewer_switches_than_start=float(np.mean([p[1] for p in pairs])))


def _rows(runs: list[dict], problems: list[str], methods: list[str]) -> list[dict]:
    rows = []
    for p in problems:
        kd = [r for r in runs if r["problem"] == p and r["method"] == "kdrrt" and r["success"]]
        kd_mean = _stats([r["cost"] for r in kd])[0]
        kd_sw_median = float(np.median([r["mode_switches"] for r in kd])) if kd else math.nan
        for m in methods:
            rs = [r for r in runs if r["problem"] == p and r["method"] == m]
            if not rs:
                continue
            ok = [r for r in rs if r["success"]]
            mean, se, median, std = _stats([r["cost"] for r in ok])
            sw = [r["mode_switches"] for r in ok]
            secs = [r["seconds"] for r in rs]
            row = dict(problem=p, method=m, runs=len(rs), successes=len(ok),
                       success_rate=len(ok) / len(rs), cost_mean=mean, cost_se=se, cost_median=median,
                       cost_std=std, switches_mean=float(np.mean(sw)) if sw else math.nan,
                       switches_median=float(np.median(sw)) if sw else math.nan,
                       time_mean=float(np.mean(secs)), time_median=float(np.median(secs)),
                       time_max=float(np.max(secs)),
                       cost_over_kdrrt_mean=(mean / kd_mean if m != "kdrrt" and np.isfinite(kd_mean)
                                             and kd_mean > 0 else math.nan),
                       kdrrt_switches_median=kd_sw_median,
                       **_own_start(ok),
                       **_kdrrt_iterations(rs),
                       failures=sorted({f"{r['status']}: {r['reason']}".rstrip(": ")
                                        for r in rs if not r["success"]})[:5])
            rows.append(row)
    return rows


def _fmt(v: float, spec: str = ".4g") -> str:
    return "-" if v is None or not np.isfinite(v) else format(v, spec)


def format_table(rows: list[dict]) -> str:
    """The comparison table as text (one line per problem and method).

    Columns: runs, success rate, cost mean, its standard error and median (successful runs),
    ``/kdrrt`` = cost mean over the KDRRT mean cost of the same problem, ``/start`` = the worst
    (largest) cost over the cost of the KDRRT plan the run started from (kdrrt+chddp),
    mode switches (mean, median), wall seconds per run (mean, max).
    """
    head = (f"{'problem':<16} {'method':<12} {'runs':>4} {'success':>7} {'cost mean':>10} {'+-se':>8} "
            f"{'median':>9} {'/kdrrt':>7} {'/start':>7} {'switches':>8} {'med':>5} {'time s':>7} "
            f"{'max s':>7}")
    lines = [head, "-" * len(head)]
    for r in rows:
        lines.append(f"{r['problem']:<16} {r['method']:<12} {r['runs']:>4} {r['success_rate']:>7.0%} "
                     f"{_fmt(r['cost_mean'], '.1f'):>10} {_fmt(r['cost_se'], '.1f'):>8} "
                     f"{_fmt(r['cost_median'], '.1f'):>9} {_fmt(r['cost_over_kdrrt_mean'], '.3f'):>7} "
                     f"{_fmt(r['own_start_ratio_max'], '.3f'):>7} "
                     f"{_fmt(r['switches_mean'], '.1f'):>8} {_fmt(r['switches_median'], '.0f'):>5} "
                     f"{_fmt(r['time_mean'], '.2f'):>7} {_fmt(r['time_max'], '.2f'):>7}")
    return "\n".join(lines)


def _commit() -> str | None:
    """The git commit of this checkout (with "+dirty" when it has local changes), or None."""
    here = Path(__file__).resolve().parent
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=here, capture_output=True,
                              text=True, timeout=10, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no", "--", "."],
                               cwd=here, capture_output=True, text=True, timeout=10).stdout.strip()
        return head + ("+dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        return None


def _write_json(path: Path, data: dict) -> None:
    """Atomic JSON write (a reader sees the old file or the whole new one)."""
    write_json_atomic(path, jsonable(data))


def _figures(out: Path, problems: dict, runs: list[dict], rows: list[dict], methods: list[str]) -> list[str]:
    from .plotting import plot_comparison, plot_cost_bars

    written = []
    for name, problem in problems.items():
        panels = []
        for m in methods:
            rs = [r for r in runs if r["problem"] == name and r["method"] == m]
            if not rs:
                continue
            rep = _median_run(rs)
            ok = [r for r in rs if r["success"]]
            if rep is None:
                panels.append(dict(title=f"{m}: no trajectory", xs=None, modes=None))
                continue
            which = (f", median of {len(ok)}" if len(rs) > 1 and rep["success"] else
                     ", failed" if not rep["success"] else "")
            panels.append(dict(title=f"{m} (seed {rep['seed']}{which})\ncost {rep['cost']:.4g}, "
                                     f"{rep['mode_switches']} switches",
                               xs=rep["xs"], modes=rep["modes"]))
        written.append(plot_comparison(out / f"{name}_trajectories.png", problem.workspace,
                                       list(problem.obstacles), panels, problem.make_system(),
                                       start=problem.start, goal=problem.goal, title=name))
    names = list(problems)
    means = np.full((len(names), len(methods)), np.nan)
    errs = np.full_like(means, np.nan)
    for r in rows:
        i, j = names.index(r["problem"]), methods.index(r["method"])
        means[i, j], errs[i, j] = r["cost_mean"], r["cost_se"]
    written.append(plot_cost_bars(out / "costs.png", names, methods, means, errs,
                                  ylabel="cost (mean, +- standard error)",
                                  title="objective by method"))
    return written


def compare(paths: Sequence[str | os.PathLike], methods: Sequence[str], seeds: int | Sequence[int],
            workers: int | None = None, out: str | os.PathLike | None = None,
            time_limit: float | None = None, *, all_seeds: bool = False,
            progress: bool | None = None, notes: list[str] | None = None) -> list[dict]:
    """Run ``methods`` on the problems at ``paths`` and return one row (dict) per problem and method.

    seeds: a number n (seeds 0..n-1) or the seeds themselves; chddp and miqp run the first seed
    only unless ``all_seeds``. workers: processes (default: CPU count, at most the number of
    runs; 1 runs here). out: folder for compare.json and the figures (None: nothing written).
    time_limit: seconds per run, handed to :func:`chddp_opt.solve` for every method (None: each
    method's default). progress: tqdm bar (None:
    only on a terminal). notes: if given, one line per skipped method is appended to it.
    Row keys: problem, method, runs, successes, success_rate, cost_mean, cost_se, cost_median,
    cost_std, switches_mean, switches_median, time_mean, time_median, time_max,
    cost_over_kdrrt_mean (NaN for kdrrt itself or without KDRRT runs), kdrrt_switches_median,
    own_start_ratio_mean, own_start_ratio_max, fewer_switches_than_start (kdrrt+chddp: against
    the KDRRT plan each run started from; NaN otherwise), kdrrt_iterations_median,
    kdrrt_iterations_max (methods with a KDRRT stage), failures. Raises ValueError on bad input,
    ProblemError on a bad problem file.
    """
    import chddp_opt

    from .problem import load_problem

    methods = list(dict.fromkeys(methods))
    if not methods:
        raise ValueError("methods: give at least one")
    unknown = [m for m in methods if m not in chddp_opt.METHODS]
    if unknown:
        raise ValueError(f"methods: unknown {unknown[0]!r} (choose from {', '.join(chddp_opt.METHODS)})")
    seed_list = list(range(int(seeds))) if isinstance(seeds, (int, np.integer)) else [int(s) for s in seeds]
    if not seed_list or any(s < 0 for s in seed_list):
        raise ValueError("seeds: need at least one seed, all >= 0")
    if workers is not None and int(workers) < 1:
        raise ValueError(f"workers: must be >= 1, got {workers}")
    if time_limit is not None and not float(time_limit) > 0:
        raise ValueError(f"time_limit: must be positive, got {time_limit}")
    if not paths:
        raise ValueError("problems: give at least one problem file")
    out = None if out is None else Path(out)
    if out is not None and out.exists() and not out.is_dir():
        raise ValueError(f"out: {out} exists and is not a folder")
    problems, problems_by_path = {}, {}
    for p in paths:
        prob = load_problem(p)
        if prob.name in problems:
            raise ValueError(f"problems: two problems are named {prob.name!r}")
        problems[prob.name] = prob
        problems_by_path[str(Path(p))] = prob.name
    notes = notes if notes is not None else []
    runnable = []
    for m in methods:
        why = _unavailable(m)
        if why is None:
            runnable.append(m)
        else:
            notes.append(why)

    jobs = [_Job(str(Path(p)), m, s, time_limit) for p in paths for m in runnable
            for s in (seed_list if (all_seeds or m in SEEDED_METHODS) else seed_list[:1])]
    n_workers = min(int(workers) if workers else (os.cpu_count() or 1), max(len(jobs), 1))
    runs = _execute(jobs, n_workers, progress, {str(Path(p)): problems_by_path[str(Path(p))] for p in paths})
    order = {(j.path, j.method, j.seed): i for i, j in enumerate(jobs)}
    runs.sort(key=lambda r: order[(r["path"], r["method"], r["seed"])])
    rows = _rows(runs, list(problems), runnable)
    if out is not None:
        files = _figures(out, problems, runs, rows, runnable) if runs else []
        _write_json(out / "compare.json", dict(
            commit=_commit(), methods=runnable, skipped=notes, seeds=seed_list, all_seeds=all_seeds,
            time_limit=time_limit, workers=n_workers, rows=rows, figures=[Path(f).name for f in files],
            runs=[{k: v for k, v in r.items() if k not in ("xs", "modes")} for r in runs]))
    return rows


def _execute(jobs: list[_Job], workers: int, progress: bool | None, names: dict) -> list[dict]:
    """Run the jobs (in this process for one worker) with a progress bar. names: path -> problem
    name (for the summary of a job whose worker died)."""
    try:
        from tqdm import tqdm
    except ImportError:  # the bar is a convenience; the comparison runs without it
        tqdm = None
    disable = None if progress is None else not progress  # None: tqdm shows it on a terminal only
    bar = (tqdm(total=len(jobs), desc="compare", unit="run", disable=disable)
           if tqdm is not None else None)
    runs = []
    try:
        if workers <= 1:
            for j in jobs:
                runs.append(_run_job(j))
                if bar is not None:
                    bar.update()
        else:
            import multiprocessing

            ctx = multiprocessing.get_context("spawn")
            with ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=one_thread_per_solve) as ex:
                futures = {ex.submit(_run_job, j): j for j in jobs}
                for f in as_completed(futures):
                    try:
                        runs.append(f.result())
                    except Exception as e:  # the worker died (e.g. killed for memory)
                        j = futures[f]
                        runs.append(_error_run(j, names[j.path], e))
                    if bar is not None:
                        bar.update()
    finally:
        if bar is not None:
            bar.close()
    return runs


# --------------------------------------------------------------------------------------------
# command line (wired into ``chddp`` by cli.py: add_parser(subparsers), then run(args))
# --------------------------------------------------------------------------------------------

def add_parser(subparsers) -> argparse.ArgumentParser:
    """Add the ``compare`` sub-command to an argparse ``subparsers`` object; returns its parser."""
    c = subparsers.add_parser("compare", help="compare methods over seeds (table, figures)",
                              description="Run several methods on problems over many seeds; print a "
                                          "table and write figures (SPEC 6).")
    c.add_argument("problems", nargs="+", help="problem YAML files")
    c.add_argument("--methods", default="chddp,kdrrt,kdrrt+chddp,miqp",
                   help="comma-separated methods (default: all; unavailable ones are skipped)")
    c.add_argument("--seeds", type=int, default=50, help="seeds 0..N-1 for the sampling methods (default 50)")
    c.add_argument("--all-seeds", action="store_true",
                   help="run chddp and miqp on every seed too (default: seed 0 only)")
    c.add_argument("--workers", type=int, default=None, help="processes (default: CPU count)")
    c.add_argument("--out", default=None, help="folder for compare.json, costs.png, *_trajectories.png")
    c.add_argument("--time-limit", type=float, default=None,
                   help="seconds per run, for every method (default: each method's own)")
    c.add_argument("--no-progress", action="store_true", help="no progress bar")
    c.set_defaults(func=run)
    return c


_FLAGS = {"methods": "--methods", "seeds": "--seeds", "workers": "--workers",
          "time_limit": "--time-limit", "out": "--out", "problems": "problems"}


def run(args: argparse.Namespace) -> int:
    """Run ``chddp compare``: 0 when the comparison ran, 2 on bad input (one line on stderr)."""
    from .problem import ProblemError

    methods = [m.strip() for m in str(args.methods).split(",") if m.strip()]
    notes: list[str] = []
    try:
        rows = compare(args.problems, methods, args.seeds, workers=args.workers, out=args.out,
                       time_limit=args.time_limit, all_seeds=args.all_seeds,
                       progress=False if args.no_progress else None, notes=notes)
    except ProblemError as e:
        print(f"chddp: {e}", file=sys.stderr)
        return 2
    except OSError as e:
        print(f"chddp: {getattr(e, 'filename', '') or ''}: {e.strerror or e}".replace(": : ", ": "),
              file=sys.stderr)
        return 2
    except ValueError as e:
        fld, _, rest = str(e).partition(": ")
        flag = _FLAGS.get(fld)
        print(f"chddp: {flag}: {rest}" if flag else f"chddp: {e}", file=sys.stderr)
        return 2
    for n in notes:
        print(f"chddp: {n}", file=sys.stderr)
    print(format_table(rows))
    if args.out:
        print(f"wrote {Path(args.out) / 'compare.json'} and figures")
    return 0
