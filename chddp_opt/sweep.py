"""``chddp sweep``: a grid of problems x methods x seeds x parameters, run in parallel, streamed into
one tidy table (issue 11, item 2).

    chddp sweep SWEEP.yaml [--scheduler ADDRESS] [--workers N] [--out FILE] [--csv] [--retry-errors]

The sweep file (YAML; validated, errors name the field)::

    name: motion_cone                      # optional; default: the file stem
    problems: [../problems/box_easy.yaml]  # problem files, relative to the sweep file
    methods: [chddp, kdrrt]                # optional; default [chddp]
    seeds: 3                               # n (seeds 0..n-1) or a list; default 1
    time_limit: 60                         # optional: seconds per job, handed to the method
    timeout: 600                           # optional: hard wall seconds per job (local processes)
    retries: 1                             # optional: re-runs of a job whose worker died (default 1)
    trajectories: false                    # optional: keep each job's trajectory (JSON column)
    parameters:                            # optional: every combination of these values
      system_params.motion_cone_deg: [30, 50, 70]
      mode_switch_cost: [0, 5]
      stage2.barrier_min: [1.0e-6, 1.0e-4]

Parameter names:

* ``system_params.NAME``: a parameter of the problem's system (``make_system`` checks it);
* ``mode_switch_cost``, ``dt``, ``horizon``, ``goal_tolerance``: the problem field itself;
* ``kdrrt.FIELD``: a :class:`~chddp_opt.baselines.kdrrt.KDRRTOptions` field (kdrrt and
  kdrrt+chddp jobs);
* anything else: a :class:`~chddp_opt.pipeline.SolveOptions` field by dotted name (optionally
  written ``options.NAME``), e.g. ``homotopy_classes``, ``stage2.barrier_min``,
  ``stage1.ddp.max_iter``; enum fields take their value (``stage2.region_test: [vertices]``),
  tuple fields a list. ``seed``, ``time_limit`` and ``cache_dir`` are not parameters (seeds and
  the time limit are their own keys; the IRIS cache is the shared one).

Every grid point is validated before anything runs (the problem with its overrides is parsed,
its system built, the options constructed), so a bad value stops the sweep at once with one line.

The table (one row per job; parquet through pyarrow, or CSV with ``--csv`` or a ``.csv`` name):
``key`` (job key), ``sweep``, ``problem``, ``path``, ``method``, ``seed``, one ``param.NAME``
column per parameter, then the outcome: ``status`` (the result's status, or ``error`` when the
job raised or its worker died ``retries + 1`` times, or ``timeout`` past the hard timeout),
``success``, ``cost`` (the objective, SPEC 4), ``switching`` (the switching term, not in cost),
``mode_switches``, ``shortest_segment``, ``horizon``, ``reached_goal``, ``collision_free``,
``min_clearance``, ``goal_error``, ``cost_terms``, ``timings``, ``iterations`` (JSON text),
``time_total`` (the method's own total seconds), ``reason``, ``error`` (exception type and
message, one line), ``origin``, ``start_cost``, ``start_switches`` (kdrrt+chddp: which plan was
returned, and the cost and switches of the KDRRT plan it started from), and bookkeeping:
``attempts``, ``wall_s``, ``worker`` (host:pid), ``worker_jobs`` (jobs that worker process had
run, this one included), ``models_loaded`` (compiled model libraries that job had to load: 0 once
the worker is warm), ``finished_at``, ``version``; ``trajectory`` (JSON ``{x, u, mode}``) when
the sweep keeps trajectories.

Design choices:

* **Job key**: a hash of the problem's content (``Problem.to_dict()``, not its path), the method,
  the seed, the parameter values and the time limit. Re-running a sweep skips every job whose key
  is in the table (``retry_errors`` re-runs the ``error`` / ``timeout`` rows), so an extended grid
  only runs its new points.
* **Streaming, atomically**: after each finished job the whole table is rewritten to a temporary
  file in the same folder, flushed to disk and renamed over the old one (``os.replace``): a killed
  sweep leaves the table as it was after its last finished job, never half a file. One sweep at a
  time writes a table (an exclusive ``flock`` on ``FILE.lock``).
* **Local processes** (default): ``workers`` processes (spawn start method: forking a process that
  holds OMPL, CasADi or numba threads is unsafe), each warmed once (below) and then fed jobs one at
  a time through a pipe. A worker that dies (killed, out of memory) is replaced and its job retried
  up to ``retries`` times, then recorded as ``error``; a job past ``timeout`` seconds has its worker
  killed and is recorded as ``timeout``; the sweep goes on. ``workers=1`` runs the jobs in this
  process (no hard timeout there; systems registered at run time only exist in this process).
* **Dask** (``scheduler``: an address, or a ``distributed.Client``): one task per job, keyed by the
  job key; the plugin that :func:`WarmWorker` makes warms every worker (also restarted ones) once. A worker that
  dies mid-job has the job rescheduled by the scheduler (``distributed.scheduler.allowed-failures``
  times), then it is recorded as ``error``. The plugin also stops the worker's sampling profiler
  (it breaks OMPL's bindings, see :func:`WarmWorker`) and sets ``CHDDP_THREADS=1``. Dask cannot stop a running task, so the hard
  ``timeout`` does not apply there; ``time_limit`` does (every method honours it). Start workers
  with one thread each (``dask worker ADDRESS --nthreads 1``): the jobs keep the cores busy.
* **Compiled code once per worker**: compiled models are cached in memory per process and on disk
  per machine (:mod:`chddp_opt.compiled`: process-safe). Before the local workers start, this
  process builds the models of every system variant of the sweep (compiling each at most once, to
  the disk cache); each worker then loads them once at start (:func:`warm_worker`: numba kernels,
  stage-1 model, stage-2 models of the smallest face bucket) and keeps them for all its jobs.
  Results do not depend on the number of workers or on the backend (every job is seeded on its own).
"""

from __future__ import annotations

import argparse
import dataclasses
import enum
import hashlib
import itertools
import json
import math
import multiprocessing
import os
import socket
import sys
import time
import traceback
import warnings
from dataclasses import dataclass, field
from multiprocessing.connection import wait as _wait
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

import numpy as np

from .files import atomic_path, jsonable
from .threads import one_thread_per_solve

__all__ = ["Sweep", "Job", "SweepError", "SweepReport", "load_sweep", "parse_sweep", "run_job", "run_sweep",
           "read_table", "run_jobs", "warm_worker", "WarmWorker", "summarise", "format_summary", "add_parser", "run",
           "PROBLEM_FIELDS", "TABLE_COLUMNS"]

#: problem fields a sweep may vary directly
PROBLEM_FIELDS = ("mode_switch_cost", "dt", "horizon", "goal_tolerance")
#: SolveOptions fields that are not sweep parameters (their own keys, or process-level settings)
_RESERVED_OPTIONS = ("seed", "time_limit", "cache_dir")
_ALLOWED_KEYS = ("name", "problems", "methods", "seeds", "time_limit", "timeout", "retries", "trajectories",
                 "parameters")
#: the fixed columns of the table, in order (``param.NAME`` columns go after ``seed``)
TABLE_COLUMNS = ("key", "sweep", "problem", "path", "method", "seed", "status", "success", "cost", "switching",
                 "mode_switches", "shortest_segment", "horizon", "reached_goal", "collision_free", "min_clearance",
                 "goal_error", "cost_terms", "timings", "iterations", "time_total", "reason", "error", "origin",
                 "start_cost", "start_switches", "attempts",
                 "wall_s", "worker", "worker_jobs", "models_loaded", "finished_at", "version")
#: columns that depend on the machine, the backend or the moment (not on the job's inputs)
RUN_COLUMNS = ("timings", "time_total", "attempts", "wall_s", "worker", "worker_jobs", "models_loaded",
               "finished_at", "version")
_FAILED = ("error", "timeout")
#: text columns (read back from CSV as text whatever they look like)
_STRING_COLUMNS = ("key", "sweep", "problem", "path", "method", "status", "goal_error", "cost_terms", "timings",
                   "iterations", "reason", "error", "origin", "worker", "finished_at", "version", "trajectory")


class SweepError(ValueError):
    """Bad sweep input; ``str(err)`` is one line ``"FIELD: what is wrong"``."""

    def __init__(self, field: str, detail: str):
        self.field = str(field)
        self.detail = " ".join(str(detail).split())
        super().__init__(f"{self.field}: {self.detail}")

    def __reduce__(self):
        return (type(self), (self.field, self.detail))


# --------------------------------------------------------------------------------------------
# the sweep file
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Job:
    """One run of the grid: everything a worker needs (no file access: the problem travels as its
    mapping, so a Dask worker on another machine can run it).

    problem: the problem mapping with the problem-level and ``system_params`` overrides applied;
    options: the :class:`~chddp_opt.pipeline.SolveOptions` (seed and overrides in);
    kdrrt: :class:`~chddp_opt.baselines.kdrrt.KDRRTOptions` overrides ((field, value) pairs).
    params: (name, value) pairs as written in the sweep file (the ``param.NAME`` columns).
    """

    key: str
    sweep: str
    problem_name: str
    path: str
    method: str
    seed: int
    params: tuple[tuple[str, Any], ...]
    problem: dict = field(repr=False)
    options: Any = field(repr=False)
    kdrrt: tuple[tuple[str, Any], ...] = ()
    time_limit: float | None = None
    trajectory: bool = False

    def identity(self) -> dict:
        """The row's input columns (key, sweep, problem, path, method, seed, param.*)."""
        row = dict(key=self.key, sweep=self.sweep, problem=self.problem_name, path=self.path,
                   method=self.method, seed=self.seed)
        row.update({f"param.{k}": _column_value(v) for k, v in self.params})
        return row


@dataclass(frozen=True)
class Sweep:
    """A validated sweep (:func:`load_sweep` / :func:`parse_sweep`).

    problems: (path as written, resolved path, Problem) triples; parameters: (name, values) pairs in
    file order; seeds: the seeds; the rest as in the file (module docstring).
    """

    name: str
    problems: tuple
    methods: tuple[str, ...]
    seeds: tuple[int, ...]
    parameters: tuple[tuple[str, tuple], ...] = ()
    time_limit: float | None = None
    timeout: float | None = None
    retries: int = 1
    trajectories: bool = False
    path: str | None = None

    def grid(self) -> list[dict]:
        """Every parameter combination, as {name: value} (one empty dict without parameters)."""
        names = [n for n, _ in self.parameters]
        return [dict(zip(names, combo)) for combo in itertools.product(*(v for _, v in self.parameters))]

    def jobs(self) -> list[Job]:
        """All jobs, problem-major: problem x parameters x method x seed."""
        from .compiled import iris_cache
        from .pipeline import SolveOptions

        out = []
        base_options = SolveOptions(cache_dir=iris_cache())
        for shown, _resolved, problem in self.problems:
            for point in self.grid():
                mapping, options, kd = _apply(problem, base_options, point)
                for method in self.methods:
                    for seed in self.seeds:
                        opts = dataclasses.replace(options, seed=int(seed))
                        key = job_key(problem, method, seed, point, self.time_limit)
                        out.append(Job(key=key, sweep=self.name, problem_name=problem.name, path=str(shown),
                                       method=method, seed=int(seed), params=tuple(point.items()),
                                       problem=mapping, options=opts, kdrrt=kd, time_limit=self.time_limit,
                                       trajectory=self.trajectories))
        return out


def _plain(v: Any) -> Any:
    if isinstance(v, enum.Enum):
        return v.value
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    if isinstance(v, dict):
        return {str(k): _plain(x) for k, x in v.items()}
    if isinstance(v, np.generic):
        return v.item()
    return v


def job_key(problem, method: str, seed: int, params: dict, time_limit: float | None) -> str:
    """The job key: a hash of the problem's content, method, seed, parameter values and time limit."""
    doc = dict(problem=_plain(problem.to_dict()), method=method, seed=int(seed),
               params=sorted((k, _plain(v)) for k, v in params.items()),
               time_limit=None if time_limit is None else float(time_limit))
    text = json.dumps(doc, sort_keys=True, allow_nan=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:20]


def _column_value(v: Any) -> Any:
    """A parameter value as a table cell: scalars as they are, anything else as JSON text."""
    v = _plain(v)
    if v is None or isinstance(v, (bool, int, float, str)):
        return v
    return json.dumps(v)


def _coerce(current: Any, value: Any, name: str) -> Any:
    """value converted to the type of the option's current value (enum by value, list -> tuple)."""
    if isinstance(current, enum.Enum):
        try:
            return type(current)(value)
        except ValueError:
            allowed = ", ".join(str(m.value) for m in type(current))
            raise SweepError(f"parameters.{name}", f"{value!r} is not one of {allowed}") from None
    if isinstance(current, bool):
        if not isinstance(value, bool):
            raise SweepError(f"parameters.{name}", f"expected true or false, got {value!r}")
        return value
    if isinstance(current, int) and not isinstance(current, bool):
        if isinstance(value, bool) or not isinstance(value, int):
            raise SweepError(f"parameters.{name}", f"expected an integer, got {value!r}")
        return value
    if isinstance(current, float):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise SweepError(f"parameters.{name}", f"expected a number, got {value!r}")
        return float(value)
    if isinstance(current, tuple):
        if not isinstance(value, (list, tuple)):
            raise SweepError(f"parameters.{name}", f"expected a list, got {value!r}")
        return tuple(value)
    if isinstance(current, str):
        if not isinstance(value, str):
            raise SweepError(f"parameters.{name}", f"expected a string, got {value!r}")
        return value
    if dataclasses.is_dataclass(current):
        raise SweepError(f"parameters.{name}", "is a group of options: name one of its fields "
                                               f"({', '.join(f.name for f in dataclasses.fields(current))})")
    return value


def _set_option(obj: Any, path: list[str], value: Any, name: str) -> Any:
    """A copy of the (nested, frozen) dataclass obj with the dotted field path set to value."""
    names = [f.name for f in dataclasses.fields(obj)]
    if path[0] not in names:
        raise SweepError(f"parameters.{name}", f"unknown option {path[0]!r} of {type(obj).__name__} "
                                               f"(fields: {', '.join(names)})")
    current = getattr(obj, path[0])
    if len(path) > 1:
        if not dataclasses.is_dataclass(current):
            raise SweepError(f"parameters.{name}", f"{path[0]!r} of {type(obj).__name__} has no fields")
        new = _set_option(current, path[1:], value, name)
    else:
        new = _coerce(current, value, name)
    try:
        return dataclasses.replace(obj, **{path[0]: new})
    except (ValueError, TypeError) as e:  # the dataclass's own validation
        raise SweepError(f"parameters.{name}", f"{value!r} rejected: {str(e).splitlines()[0]}") from None


def _kind(name: str) -> tuple[str, list[str]]:
    """(kind, path) of a parameter name: kind in system, problem, kdrrt, options."""
    if name.startswith("system_params."):
        return "system", [name.split(".", 1)[1]]
    if name in PROBLEM_FIELDS:
        return "problem", [name]
    if name.startswith("kdrrt."):
        return "kdrrt", name.split(".")[1:]
    path = name.split(".")
    if path[0] == "options":
        path = path[1:]
    return "options", path


def _apply(problem, options, point: dict) -> tuple[dict, Any, tuple]:
    """The problem mapping, SolveOptions and KDRRT overrides of one grid point (validated)."""
    from .baselines.kdrrt import KDRRTOptions
    from .problem import ProblemError, parse_problem

    mapping = _plain(problem.to_dict())
    mapping["system_params"] = dict(mapping.get("system_params") or {})
    kd_options, kd = KDRRTOptions(), []
    for name, value in point.items():
        kind, path = _kind(name)
        if kind == "system":
            mapping["system_params"][path[0]] = _plain(value)
        elif kind == "problem":
            mapping[path[0]] = _plain(value)
        elif kind == "kdrrt":
            kd_options = _set_option(kd_options, path, value, name)  # validated here, applied in the worker
            kd.append((".".join(path), _plain(value)))
        else:
            options = _set_option(options, path, value, name)
    try:
        checked = parse_problem(mapping, name=problem.name)
        checked.make_system()
    except (ProblemError, ValueError) as e:
        detail = str(e).splitlines()[0]
        where = ", ".join(f"{k}={_plain(v)!r}" for k, v in point.items())
        raise SweepError(f"parameters ({where}) on problem {problem.name}", detail) from None
    return _plain(checked.to_dict()), options, tuple(kd)


def _positive(v: Any, fld: str, integer: bool = False, allow_zero: bool = False) -> float | int:
    ok = isinstance(v, int) if integer else isinstance(v, (int, float))
    if isinstance(v, bool) or not ok or not math.isfinite(v) or v < 0 or (v == 0 and not allow_zero):
        what = "an integer" if integer else "a number"
        raise SweepError(fld, f"expected {what} {'>= 0' if allow_zero else '> 0'}, got {v!r}")
    return int(v) if integer else float(v)


def parse_sweep(mapping: Any, base_dir: str | os.PathLike = ".", name: str = "sweep",
                path: str | None = None) -> Sweep:
    """Validate a sweep mapping (as read from YAML); problem paths are relative to ``base_dir``.
    Raises :class:`SweepError` (one line naming the field) on bad input."""
    import chddp_opt

    from .problem import ProblemError, load_problem
    from .systems import make_system

    if not isinstance(mapping, dict):
        raise SweepError("sweep", f"top level must be a mapping, got {type(mapping).__name__}")
    unknown = [str(k) for k in mapping if k not in _ALLOWED_KEYS]
    if unknown:
        raise SweepError(unknown[0], f"unknown key (allowed: {', '.join(_ALLOWED_KEYS)})")
    sname = mapping.get("name", name)
    if not isinstance(sname, str) or not sname.strip() or any(not c.isprintable() for c in sname):
        raise SweepError("name", f"expected a non-empty one-line string, got {sname!r}")

    probs = mapping.get("problems")
    if isinstance(probs, str):
        probs = [probs]
    if not isinstance(probs, list) or not probs:
        raise SweepError("problems", "expected a non-empty list of problem files")
    problems, names = [], set()
    for i, p in enumerate(probs):
        if not isinstance(p, str) or not p:
            raise SweepError(f"problems[{i}]", f"expected a file path, got {p!r}")
        resolved = Path(p) if os.path.isabs(p) else Path(base_dir) / p
        try:
            problem = load_problem(resolved)
        except ProblemError as e:
            detail = e.detail if e.field == str(resolved) else str(e)
            raise SweepError(f"problems[{i}] ({p})", detail) from None
        if problem.name in names:
            raise SweepError(f"problems[{i}]", f"two problems are named {problem.name!r}")
        names.add(problem.name)
        problems.append((p, str(resolved), problem))

    methods = mapping.get("methods", ["chddp"])
    if isinstance(methods, str):
        methods = [methods]
    if not isinstance(methods, list) or not methods:
        raise SweepError("methods", "expected a non-empty list of methods")
    for i, m in enumerate(methods):
        if m not in chddp_opt.METHODS:
            raise SweepError(f"methods[{i}]", f"unknown method {m!r} (choose from {', '.join(chddp_opt.METHODS)})")
    if len(set(methods)) != len(methods):
        raise SweepError("methods", "a method is listed twice")

    seeds = mapping.get("seeds", 1)
    if isinstance(seeds, int) and not isinstance(seeds, bool):
        if seeds < 1:
            raise SweepError("seeds", f"expected a count >= 1 or a list of seeds, got {seeds}")
        seeds = list(range(seeds))
    if not isinstance(seeds, list) or not seeds or any(isinstance(s, bool) or not isinstance(s, int) or s < 0
                                                        for s in seeds):
        raise SweepError("seeds", f"expected a count >= 1 or a list of integers >= 0, got {seeds!r}")
    if len(set(seeds)) != len(seeds):
        raise SweepError("seeds", "a seed is listed twice")

    time_limit = mapping.get("time_limit")
    time_limit = None if time_limit is None else _positive(time_limit, "time_limit")
    timeout = mapping.get("timeout")
    timeout = None if timeout is None else _positive(timeout, "timeout")
    retries = _positive(mapping.get("retries", 1), "retries", integer=True, allow_zero=True)
    traj = mapping.get("trajectories", False)
    if not isinstance(traj, bool):
        raise SweepError("trajectories", f"expected true or false, got {traj!r}")

    params = mapping.get("parameters") or {}
    if not isinstance(params, dict):
        raise SweepError("parameters", "expected a mapping of parameter name -> list of values")
    parameters = []
    for pname, values in params.items():
        if not isinstance(pname, str) or not pname:
            raise SweepError("parameters", f"parameter names are strings, got {pname!r}")
        if not isinstance(values, list):
            values = [values]
        if not values:
            raise SweepError(f"parameters.{pname}", "give at least one value")
        kind, ppath = _kind(pname)
        if kind == "options" and (not ppath or ppath[0] in _RESERVED_OPTIONS):
            raise SweepError(f"parameters.{pname}", f"not a sweep parameter ({', '.join(_RESERVED_OPTIONS)} "
                                                    "are set by the sweep itself: use the seeds and time_limit keys)")
        if kind == "system":
            for _shown, _r, pr in problems:  # the name must be a parameter of every problem's system
                try:
                    make_system(pr.system, {ppath[0]: values[0]}, pr.dt)
                except ValueError as e:
                    if "unknown parameter" in str(e):
                        detail = f"{str(e).splitlines()[0]} (problem {pr.name})"
                        raise SweepError(f"parameters.{pname}", detail) from None
        parameters.append((pname, tuple(values)))

    sweep = Sweep(name=sname, problems=tuple(problems), methods=tuple(methods), seeds=tuple(int(s) for s in seeds),
                  parameters=tuple(parameters), time_limit=time_limit, timeout=timeout, retries=retries,
                  trajectories=traj, path=path)
    # validate every grid point on every problem now, not in a worker an hour later
    from .pipeline import SolveOptions

    for _shown, _r, problem in problems:
        for point in sweep.grid():
            _apply(problem, SolveOptions(), point)
    return sweep


def load_sweep(path: str | os.PathLike) -> Sweep:
    """Read and validate a sweep file. Raises :class:`SweepError` (one line) on bad input."""
    import yaml

    p = Path(path)
    try:
        text = p.read_text()
    except OSError as e:
        raise SweepError(str(path), f"cannot read: {e.strerror or e}") from None
    except UnicodeDecodeError:
        raise SweepError(str(path), "not a text file") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f" (line {mark.line + 1}, column {mark.column + 1})" if mark is not None else ""
        raise SweepError(str(path), f"not valid YAML: {getattr(e, 'problem', None) or e}{where}") from None
    return parse_sweep(data, base_dir=p.parent, name=p.stem, path=str(p))


# --------------------------------------------------------------------------------------------
# one job (runs in a worker)
# --------------------------------------------------------------------------------------------

_WORKER = dict(jobs=0, warm=None)  # per process: jobs run, warm-up record


def _loaded_libraries() -> int:
    from . import compiled

    return len(compiled._loaded)  # compiled-code libraries this process has loaded


def _json(v: Any) -> str:
    return json.dumps(jsonable(v), allow_nan=False, default=str)


def _empty_outcome() -> dict:
    return dict(status="error", success=False, cost=math.nan, switching=math.nan, mode_switches=None,
                shortest_segment=None, horizon=None, reached_goal=False, collision_free=False,
                min_clearance=math.nan, goal_error="[]", cost_terms="{}", timings="{}", iterations="{}",
                time_total=math.nan, reason="", error="", origin="", start_cost=math.nan, start_switches=None)


def failure_row(job: Job, status: str, error: str, attempts: int = 1, wall_s: float = math.nan) -> dict:
    """The row of a job that produced no result (it raised, its worker died, or it timed out)."""
    row = dict(job.identity(), **_empty_outcome())
    row.update(status=status, error=" ".join(str(error).split())[:500], attempts=attempts, wall_s=wall_s,
               worker="", worker_jobs=None, models_loaded=None)
    return row


def run_job(job: Job) -> dict:
    """Run one job in this process and return its row (never raises: an exception is the row's
    ``error``). Loads nothing from disk but the caches: the problem travels in the job."""
    import chddp_opt

    from .problem import parse_problem

    t0 = time.perf_counter()
    libs0 = _loaded_libraries()
    _WORKER["jobs"] += 1
    try:
        problem = parse_problem(job.problem, name=job.problem_name)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            if job.kdrrt and job.method in ("kdrrt", "kdrrt+chddp"):
                from .baselines import kdrrt

                kopts = kdrrt.KDRRTOptions()
                for dotted, value in job.kdrrt:
                    kopts = _set_option(kopts, dotted.split("."), value, dotted)
                fn = kdrrt.solve if job.method == "kdrrt" else kdrrt.solve_then_chddp
                r = fn(problem, job.options, time_limit=job.time_limit, kdrrt_options=kopts)
            else:
                r = chddp_opt.solve(problem, job.options, method=job.method, time_limit=job.time_limit)
        terms = {k: float(v) for k, v in r.cost_terms.items()}
        row = dict(job.identity(), status=r.status.value, success=bool(r.success), cost=float(r.cost),
                   switching=float(terms.get("switching", math.nan)), mode_switches=int(r.mode_switches),
                   shortest_segment=int(r.shortest_segment), horizon=int(r.horizon),
                   reached_goal=bool(r.reached_goal), collision_free=bool(r.collision_free),
                   min_clearance=float(r.min_clearance), goal_error=_json(np.asarray(r.goal_error, float)),
                   cost_terms=_json(terms), timings=_json(r.timings), iterations=_json(r.iterations),
                   time_total=float(r.timings.get("total", math.nan)), reason=str(r.reason), error="")
        start = r.extra.get("kdrrt") if isinstance(r.extra, dict) else None  # kdrrt+chddp: the plan it refined
        row.update(origin=str(r.extra.get("origin") or "") if isinstance(r.extra, dict) else "",
                   start_cost=float(start["cost"]) if start and start.get("cost") is not None else math.nan,
                   start_switches=int(start["mode_switches"]) if start and start.get("mode_switches") is not None
                   else None)
        if job.trajectory:
            row["trajectory"] = _json(dict(x=np.round(r.xs, 9), u=np.round(r.us, 9),
                                           mode=np.asarray(r.modes, int)))
    except Exception as e:  # a crashing job is a recorded failure, not a crashed sweep
        row = dict(job.identity(), **_empty_outcome())
        last = traceback.extract_tb(e.__traceback__)[-1:]
        where = f" (at {Path(last[0].filename).name}:{last[0].lineno})" if last else ""
        row["error"] = (" ".join(f"{type(e).__name__}: {e}".split()) + where)[:500]
        row["reason"] = "the job raised"
    row.update(attempts=1, wall_s=time.perf_counter() - t0, worker=f"{socket.gethostname()}:{os.getpid()}",
               worker_jobs=_WORKER["jobs"], models_loaded=_loaded_libraries() - libs0)
    return row


def system_variants(jobs: Iterable[Job]) -> list[tuple[str, dict, float]]:
    """The distinct (system, system_params, dt) of the jobs that use compiled models (what a worker
    warms; KDRRT alone uses none)."""
    seen: dict[str, tuple] = {}
    for j in jobs:
        if j.method == "kdrrt":
            continue
        p = j.problem
        v = (p["system"], dict(p.get("system_params") or {}), float(p.get("dt", 0.1)))
        seen.setdefault(json.dumps(v, sort_keys=True, default=str), v)
    return list(seen.values())


def warm_worker(variants: Sequence[tuple[str, dict, float]], options=None) -> dict:
    """Load (compiling once, to the disk cache, if no process has yet) what every job of these
    system variants needs first: the DDP kernels of their sizes, and per variant the stage-1
    model, the fixed-mode model and the stage-2 models of the smallest face bucket. Larger face
    buckets load on first use and then stay in this process too. Returns a record: seconds and
    libraries loaded. Idempotent per process (a second call does nothing)."""
    if _WORKER["warm"] is not None:
        return dict(_WORKER["warm"], again=True)
    if not variants:  # nothing compiled is needed (KDRRT jobs only)
        return dict(seconds=0.0, libraries=0, variants=0, errors=[])
    t0, libs0 = time.perf_counter(), _loaded_libraries()
    from .bench import load_kernels
    from .objective import fixed_mode_model
    from .pipeline import SolveOptions
    from .stage1 import relaxed_model
    from .stage2 import stage2_model
    from .systems import make_system

    options = options or SolveOptions()
    errors = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            load_kernels(sorted({name for name, _, _ in variants}))
        except Exception as e:  # a warm-up failure only costs time later; the job reports errors
            errors.append(f"kernels: {type(e).__name__}: {e}")
        for name, params, dt in variants:
            try:
                system = make_system(name, params, dt)
                faces = options.stage2.face_buckets[0]
                # stage 2's knots call the per-mode family (its all-modes model is built only
                # for CasADi's fallback: nothing to warm)
                models = [relaxed_model(system, options.stage1), fixed_mode_model(system, options.weights),
                          stage2_model(system, options.weights, faces, 0)]
                for model in models:  # models compile (or load) their libraries on first use: use them
                    model.native()
                    model.native_terms()
            except Exception as e:
                errors.append(f"{name}: {type(e).__name__}: {e}")
    _WORKER["warm"] = dict(seconds=time.perf_counter() - t0, libraries=_loaded_libraries() - libs0,
                           variants=len(variants), errors=errors)
    return dict(_WORKER["warm"])


def WarmWorker(variants: Sequence[tuple[str, dict, float]]):
    """Dask worker plugin: :func:`warm_worker` once per worker process when it starts (restarted
    workers included), so no job pays for loading compiled code. Built on call, so that importing
    this module does not import Dask (half a second on every ``chddp`` command)."""
    from distributed.diagnostics.plugin import WorkerPlugin

    class _WarmWorker(WorkerPlugin):
        name = "chddp-warm"

        def __init__(self, variants):
            self.variants = [tuple(v) for v in variants]

        def setup(self, worker=None):  # noqa: D401 - dask's hook
            # Dask's sampling profiler (a thread that holds every thread's frames for a moment, 100
            # times a second) breaks the KDRRT baseline: OMPL's nanobind wrappers kept alive by a
            # sampled frame are handed back for a reused address with the wrong type ("TypeError:
            # __setitem__(): incompatible function arguments ... CompoundState"), in about one job
            # in eight here. The profile is only a dashboard view, so the worker's sampler is stopped.
            for name in ("profile", "profile-cycle"):
                pc = getattr(worker, "periodic_callbacks", {}).get(name)
                if pc is not None:
                    pc.stop()
            one_thread_per_solve()  # the worker's threads share the cores already
            warm_worker(self.variants)

    return _WarmWorker(variants)


# --------------------------------------------------------------------------------------------
# the table
# --------------------------------------------------------------------------------------------

def _is_csv(path: Path, csv: bool | None) -> bool:
    return bool(csv) if csv is not None else path.suffix.lower() == ".csv"


def read_table(path: str | os.PathLike, csv: bool | None = None) -> list[dict]:
    """The rows of a sweep table (parquet, or CSV for a ``.csv`` name or ``csv=True``); [] when the
    file does not exist. Raises SweepError when it is not a readable table."""
    path = Path(path)
    try:  # one open file: a sweep replacing the table meanwhile cannot mix two versions
        f = open(path, "rb")
    except FileNotFoundError:
        return []
    except OSError as e:
        raise SweepError("out", f"{path}: cannot read ({e.strerror})") from None
    try:
        with f:
            if _is_csv(path, csv):
                import pyarrow as pa
                import pyarrow.csv as pcsv

                table = pcsv.read_csv(f, convert_options=pcsv.ConvertOptions(
                    column_types={c: pa.string() for c in _STRING_COLUMNS}, strings_can_be_null=False))
            else:
                import pyarrow.parquet as pq

                table = pq.read_table(f)
    except Exception as e:
        why = f"{type(e).__name__}: {str(e).splitlines()[0][:120] if str(e) else ''}"
        raise SweepError("out", f"{path} is not a sweep table ({why})") from None
    if "key" not in table.column_names:
        raise SweepError("out", f"{path} is not a sweep table (no key column)")
    rows = table.to_pylist()
    for r in rows:  # CSV gives empty cells for missing values
        for k, v in r.items():
            if v is None and k in ("cost", "switching", "min_clearance", "time_total", "wall_s", "start_cost"):
                r[k] = math.nan
    return rows


def _schema(rows: list[dict], param_types: dict):
    """A stable pyarrow schema: fixed columns, then param columns (types from the sweep file),
    then any other columns the rows have (for example ``trajectory``, or parameters of an older
    version of the sweep)."""
    import pyarrow as pa

    fixed = dict(key=pa.string(), sweep=pa.string(), problem=pa.string(), path=pa.string(), method=pa.string(),
                 seed=pa.int64(), status=pa.string(), success=pa.bool_(), cost=pa.float64(), switching=pa.float64(),
                 mode_switches=pa.int64(), shortest_segment=pa.int64(), horizon=pa.int64(),
                 reached_goal=pa.bool_(), collision_free=pa.bool_(), min_clearance=pa.float64(),
                 goal_error=pa.string(), cost_terms=pa.string(), timings=pa.string(), iterations=pa.string(),
                 time_total=pa.float64(), reason=pa.string(), error=pa.string(), origin=pa.string(),
                 start_cost=pa.float64(), start_switches=pa.int64(), attempts=pa.int64(),
                 wall_s=pa.float64(), worker=pa.string(), worker_jobs=pa.int64(), models_loaded=pa.int64(),
                 finished_at=pa.string(), version=pa.string())
    names = list(fixed)[:6]
    extra = []
    for r in rows:
        for k in r:
            if k not in fixed and k not in param_types and k not in extra:
                extra.append(k)
    fields = [pa.field(n, fixed[n]) for n in names]
    fields += [pa.field(n, t) for n, t in param_types.items()]
    fields += [pa.field(n, fixed[n]) for n in list(fixed)[6:]]
    for k in extra:
        vals = [r.get(k) for r in rows if r.get(k) is not None]
        t = pa.infer_type(vals) if vals else pa.string()
        fields.append(pa.field(k, pa.string() if pa.types.is_null(t) else t))
    return pa.schema(fields)


def _param_types(parameters: Sequence[tuple[str, Sequence]]) -> dict:
    """pyarrow types of the ``param.NAME`` columns from each parameter's values: bool, int64,
    float64 (numbers), else string (JSON text for lists and mappings)."""
    import pyarrow as pa

    out = {}
    for name, values in parameters:
        vals = [_column_value(v) for v in values]
        if all(isinstance(v, bool) for v in vals):
            t = pa.bool_()
        elif all(isinstance(v, int) and not isinstance(v, bool) for v in vals):
            t = pa.int64()
        elif all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in vals):
            t = pa.float64()
        else:
            t = pa.string()
        out[f"param.{name}"] = t
    return out


def _cell(v: Any, t) -> Any:
    import pyarrow as pa

    if v is None:
        return None
    if pa.types.is_string(t) and not isinstance(v, str):
        return json.dumps(_plain(v))
    if pa.types.is_floating(t) and isinstance(v, (int, float)) and not isinstance(v, bool):
        return float(v)
    if pa.types.is_integer(t) and isinstance(v, float):
        return int(v) if math.isfinite(v) else None
    return v


def write_table(path: Path, rows: list[dict], param_types: dict, csv: bool) -> None:
    """Write all rows atomically: a temporary file in the same folder, flushed, renamed over path."""
    import pyarrow as pa

    schema = _schema(rows, param_types)
    cols = {f.name: [_cell(r.get(f.name), f.type) for r in rows] for f in schema}
    table = pa.Table.from_pydict(cols, schema=schema)
    with atomic_path(path, mode=0o644) as tmp:
        if csv:
            import pyarrow.csv as pcsv

            pcsv.write_csv(table, str(tmp))
        else:
            import pyarrow.parquet as pq

            pq.write_table(table, str(tmp))
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
    try:  # the rename itself survives a power cut once the folder is synced
        dfd = os.open(path.parent, os.O_RDONLY)
        os.fsync(dfd)
        os.close(dfd)
    except OSError:
        pass


class _Lock:
    """An exclusive flock on FILE.lock: one sweep writes a table at a time."""

    def __init__(self, path: Path):
        self.path = path.with_name(path.name + ".lock")
        self.fd: int | None = None

    def __enter__(self):
        import fcntl

        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(self.fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(self.fd)
            self.fd = None
            table = self.path.with_suffix("")
            raise SweepError("out", f"another sweep is writing {table} (lock {self.path})") from None
        return self

    def __exit__(self, *exc):
        import fcntl

        if self.fd is not None:
            fcntl.flock(self.fd, fcntl.LOCK_UN)
            os.close(self.fd)
        return False


# --------------------------------------------------------------------------------------------
# backends
# --------------------------------------------------------------------------------------------

def _worker_main(conn, variants) -> None:
    """A local worker process: warm once, then run jobs from the pipe until it closes."""
    warnings.simplefilter("ignore")
    one_thread_per_solve()  # the processes share the cores
    try:
        warm_worker(variants)
    except Exception:  # warming is an optimisation; jobs report their own errors
        pass
    conn.send(("ready", os.getpid()))
    while True:
        try:
            job = conn.recv()
        except (EOFError, OSError):
            return
        if job is None:
            return
        conn.send(("done", job.key, run_job(job)))


@dataclass
class _Slot:
    process: Any
    conn: Any
    job: Job | None = None
    started: float = 0.0
    ready: bool = False


#: local workers that die before their warm-up ends, in a row, before the sweep gives up
MAX_START_FAILURES = 3


def _run_local(jobs: list[Job], workers: int, timeout: float | None, retries: int,
               emit: Callable[[dict], None], variants, on_worker: Callable[[int], None] | None = None) -> None:
    """Feed the jobs to ``workers`` spawned processes; emit(row) per finished job (module docstring)."""
    ctx = multiprocessing.get_context("spawn")
    queue = list(jobs)
    attempts: dict[str, int] = {}
    start_failures = [0]

    def spawn() -> _Slot:
        parent, child = ctx.Pipe()
        p = ctx.Process(target=_worker_main, args=(child, variants), daemon=True)
        p.start()
        child.close()
        if on_worker is not None:
            on_worker(p.pid)
        return _Slot(p, parent)

    def retire(s: _Slot) -> None:
        if s.process.is_alive():
            s.process.kill()
        s.process.join(timeout=10)
        s.conn.close()

    def lost(s: _Slot, why: str) -> None:
        """The worker of slot s died: retry its job (first in the queue) or record it."""
        if not s.ready:
            start_failures[0] += 1
            if start_failures[0] >= MAX_START_FAILURES:
                raise RuntimeError(f"local sweep workers die while starting ({why}); "
                                   "try --workers 1 to see the error")
        job = s.job
        if job is None:
            return
        n = attempts.get(job.key, 0) + 1
        attempts[job.key] = n
        if n <= retries:
            queue.insert(0, job)
        else:
            emit(failure_row(job, "error", f"{why}; {n} attempts", attempts=n,
                             wall_s=time.perf_counter() - s.started))

    slots: list[_Slot] = []
    try:
        slots = [spawn() for _ in range(min(workers, len(queue)))]
        while queue or any(s.job is not None for s in slots):
            for s in slots:  # hand out jobs to warm, idle workers
                if s.ready and s.job is None and queue:
                    s.job, s.started = queue.pop(0), time.perf_counter()
                    try:
                        s.conn.send(s.job)
                    except OSError:
                        pass  # a dead worker is found below
            deadlines = [s.started + timeout for s in slots if s.job is not None and timeout is not None]
            wait_s = 5.0 if not deadlines else max(0.0, min(5.0, min(deadlines) - time.perf_counter()))
            _wait([s.conn for s in slots] + [s.process.sentinel for s in slots], timeout=wait_s)
            for i, s in enumerate(slots):
                dead = False
                try:
                    while s.conn.poll():
                        msg = s.conn.recv()
                        if msg[0] == "ready":
                            s.ready = True
                            start_failures[0] = 0
                        elif msg[0] == "done" and s.job is not None and msg[1] == s.job.key:
                            row = msg[2]
                            row["attempts"] = attempts.get(s.job.key, 0) + 1
                            s.job = None
                            emit(row)
                except (EOFError, OSError):
                    dead = True
                if dead or not s.process.is_alive():
                    code = s.process.exitcode
                    retire(s)
                    lost(s, f"worker process died (exit code {code})")
                    slots[i] = spawn()
                elif s.job is not None and timeout is not None and time.perf_counter() - s.started > timeout:
                    job, started = s.job, s.started
                    retire(s)  # the only way to stop a stuck solver is to end its process
                    emit(failure_row(job, "timeout", f"no result within the timeout of {timeout:g} s",
                                     attempts=attempts.get(job.key, 0) + 1, wall_s=time.perf_counter() - started))
                    slots[i] = spawn()
    finally:
        for s in slots:
            try:
                s.conn.send(None)
            except (OSError, ValueError):
                pass
        for s in slots:
            s.process.join(timeout=5)
            if s.process.is_alive():
                s.process.kill()
                s.process.join(timeout=5)
            s.conn.close()


def _run_dask(jobs: list[Job], scheduler: Any, emit: Callable[[dict], None], variants) -> None:
    """One Dask task per job (keyed by the job key); emit(row) as each finishes."""
    from distributed import Client, as_completed

    own = not isinstance(scheduler, Client)
    try:
        client = Client(scheduler, timeout="30s") if own else scheduler
    except Exception as e:
        raise SweepError("scheduler", f"cannot connect to {scheduler!r}: {type(e).__name__}: "
                                      f"{str(e).splitlines()[0] if str(e) else ''}") from None
    try:
        client.register_plugin(WarmWorker(variants), name=f"chddp-warm-{len(variants)}-"
                               + hashlib.sha256(json.dumps(variants, default=str).encode()).hexdigest()[:8])
        futures = {client.submit(run_job, j, key=f"chddp-sweep-{j.key}", pure=False): j for j in jobs}
        for fut in as_completed(futures):
            job = futures[fut]
            try:
                emit(fut.result())
            except Exception as e:  # KilledWorker after the scheduler's retries, or a lost worker
                emit(failure_row(job, "error", f"{type(e).__name__}: {e}"))
            fut.release()
    finally:
        if own:
            client.close()


# --------------------------------------------------------------------------------------------
# the sweep
# --------------------------------------------------------------------------------------------

@dataclass
class SweepReport:
    """What a sweep did: the table path, the rows of this sweep's jobs (in job order; the table may
    hold more, from jobs no longer in the sweep), and counts."""

    out: str
    rows: list[dict]
    total: int
    ran: int
    skipped: int
    failed: int
    seconds: float
    backend: str


def _version() -> str:
    """chddp_opt's version and the git commit of this checkout ("+dirty" with local changes)."""
    import subprocess

    import chddp_opt

    here = Path(__file__).resolve().parent
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=here, capture_output=True, text=True,
                              timeout=10, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no", "--", "."], cwd=here,
                               capture_output=True, text=True, timeout=10).stdout.strip()
        commit = head + ("+dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        # not a git checkout (an exported snapshot, an installed wheel): CHDDP_COMMIT may name it
        commit = os.environ.get("CHDDP_COMMIT", "")
    return f"{chddp_opt.__version__} {commit}".strip()


def run_sweep(sweep: Sweep | str | os.PathLike, out: str | os.PathLike | None = None, *, workers: int | None = None,
              scheduler: Any = None, csv: bool | None = None, retry_errors: bool = False,
              progress: bool | None = None, on_row: Callable[[dict], None] | None = None,
              on_worker: Callable[[int], None] | None = None) -> SweepReport:
    """Run a sweep (a :class:`Sweep` or a sweep file) into the table ``out``.

    out: the table file (default ``out/sweeps/NAME.parquet``, or ``.csv``); rows already in it are
    kept and their jobs skipped (``retry_errors``: re-run ``error`` / ``timeout`` rows). workers:
    local processes (default: CPU count, at most the jobs to run; 1 runs here). scheduler: a Dask
    scheduler address or ``distributed.Client`` (then ``workers`` is ignored). csv: CSV instead of
    parquet (None: by the file name). progress: tqdm bar (None: on a terminal only). on_row: called
    in this process with each new row after it is in the table; on_worker: with each local worker's
    pid when it starts. Raises SweepError on bad input (one line).
    """
    if not isinstance(sweep, Sweep):
        sweep = load_sweep(sweep)
    out = Path(out) if out is not None else Path("out") / "sweeps" / (sweep.name + (".csv" if csv else ".parquet"))
    return run_jobs(sweep.jobs(), out, name=sweep.name, workers=workers, scheduler=scheduler, csv=csv,
                    retry_errors=retry_errors, progress=progress, on_row=on_row, on_worker=on_worker,
                    timeout=sweep.timeout, retries=sweep.retries, param_types=_param_types(sweep.parameters))


def run_jobs(jobs: Sequence[Job], out: str | os.PathLike, *, name: str = "jobs", workers: int | None = None,
             scheduler: Any = None, csv: bool | None = None, retry_errors: bool = False, progress: bool | None = None,
             on_row: Callable[[dict], None] | None = None, on_worker: Callable[[int], None] | None = None,
             timeout: float | None = None, retries: int = 1, param_types: dict | None = None) -> SweepReport:
    """Run any list of jobs (for example the union of several sweeps' :meth:`Sweep.jobs`) into one
    table, as :func:`run_sweep` does. param_types: pyarrow types of the ``param.*`` columns (default:
    from the jobs' values)."""
    t0 = time.perf_counter()
    jobs = list(jobs)
    if workers is not None and (isinstance(workers, bool) or int(workers) < 1):
        raise SweepError("workers", f"must be >= 1, got {workers}")
    out = Path(out)
    if out.exists() and out.is_dir():
        raise SweepError("out", f"{out} is a folder, not a table file")
    csv = _is_csv(out, csv)
    keys = [j.key for j in jobs]
    if len(set(keys)) != len(keys):
        raise SweepError("parameters", "two grid points give the same job (a value is listed twice?)")
    if param_types is None:
        values: dict[str, list] = {}
        for j in jobs:
            for k, v in j.params:
                values.setdefault(k, []).append(v)
        param_types = _param_types(tuple(values.items()))
    version = _version()
    with _Lock(out):
        old = read_table(out, csv)
        done = {r["key"]: r for r in old if not (retry_errors and r.get("status") in _FAILED)}
        todo = [j for j in jobs if j.key not in done]
        order = {k: i for i, k in enumerate(keys)}
        rows: dict[str, dict] = {r["key"]: r for r in old if r["key"] in done}
        bar = _bar(len(todo), progress, name)
        counts = dict(ran=0, failed=0)

        def emit(row: dict) -> None:
            row["finished_at"] = time.strftime("%Y-%m-%dT%H:%M:%S%z")
            row["version"] = version
            rows[row["key"]] = row
            write_table(out, _ordered(rows, order), param_types, csv)
            counts["ran"] += 1
            counts["failed"] += not row.get("success")
            if bar is not None:
                bar.update()
                bar.set_postfix(failed=counts["failed"], refresh=False)
            if on_row is not None:
                on_row(row)

        backend = "none"
        try:
            if todo:
                variants = system_variants(todo)
                if scheduler is not None:
                    backend = "dask"
                    _run_dask(todo, scheduler, emit, variants)
                else:
                    n = min(int(workers) if workers else (os.cpu_count() or 1), len(todo))
                    if n <= 1:
                        backend = "this process"
                        warm_worker(variants)
                        for j in todo:
                            emit(run_job(j))
                    else:
                        backend = f"{n} local processes"
                        warm_worker(variants)  # compile each variant once, here, before the workers load it
                        _run_local(todo, n, timeout, retries, emit, variants, on_worker)
            elif not out.exists():
                write_table(out, _ordered(rows, order), param_types, csv)
        finally:
            if bar is not None:
                bar.close()
    final = [rows[k] for k in keys if k in rows]
    return SweepReport(out=str(out), rows=final, total=len(jobs), ran=counts["ran"], skipped=len(jobs) - len(todo),
                       failed=counts["failed"], seconds=time.perf_counter() - t0, backend=backend)


def _ordered(rows: dict[str, dict], order: dict[str, int]) -> list[dict]:
    """Rows in job order; rows of jobs no longer in the sweep after them, in their old order."""
    known = sorted((r for k, r in rows.items() if k in order), key=lambda r: order[r["key"]])
    return known + [r for k, r in rows.items() if k not in order]


def _bar(total: int, progress: bool | None, name: str):
    try:
        from tqdm import tqdm
    except ImportError:  # the bar is a convenience
        return None
    disable = None if progress is None else not progress  # None: a terminal only
    return tqdm(total=total, desc=f"sweep {name}", unit="job", disable=disable)


# --------------------------------------------------------------------------------------------
# summaries
# --------------------------------------------------------------------------------------------

def summarise(rows: Sequence[dict], by: Sequence[str] | None = None) -> list[dict]:
    """Group rows (default by problem, method and every ``param.*`` column) -> per group: runs,
    successes, cost mean, standard error (std ddof=1 / sqrt(n), over successful runs), median,
    mode switches mean, wall seconds mean."""
    rows = list(rows)
    if by is None:
        params = []
        for r in rows:
            params += [k for k in r if k.startswith("param.") and k not in params]
        by = ["problem", "method"] + params
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        groups.setdefault(tuple(r.get(k) for k in by), []).append(r)
    out = []
    for gkey, rs in groups.items():
        ok = [r for r in rs if r.get("success")]
        c = np.array([r["cost"] for r in ok], float)
        sw = [r["mode_switches"] for r in ok if r.get("mode_switches") is not None]
        wall = [r["wall_s"] for r in rs if r.get("wall_s") is not None and np.isfinite(r["wall_s"])]
        se = float(np.std(c, ddof=1) / math.sqrt(len(c))) if len(c) > 1 else (0.0 if len(c) else math.nan)
        out.append(dict(zip(by, gkey), runs=len(rs), successes=len(ok),
                        cost_mean=float(c.mean()) if len(c) else math.nan, cost_se=se,
                        cost_median=float(np.median(c)) if len(c) else math.nan,
                        switches_mean=float(np.mean(sw)) if sw else math.nan,
                        wall_mean=float(np.mean(wall)) if wall else math.nan,
                        errors=sum(r.get("status") in _FAILED for r in rs)))
    return out


def format_summary(summary: Sequence[dict]) -> str:
    """The summary as a text table."""
    if not summary:
        return "(no rows)"
    keys = [k for k in summary[0] if k not in ("runs", "successes", "cost_mean", "cost_se", "cost_median",
                                                "switches_mean", "wall_mean", "errors")]
    head = [k.removeprefix("param.") for k in keys]
    head += ["runs", "ok", "cost mean", "+-se", "switches", "wall s", "errors"]
    body = []
    f = lambda v, s: "-" if v is None or (isinstance(v, float) and not math.isfinite(v)) else format(v, s)  # noqa: E731
    for r in summary:
        body.append([str(r[k]) for k in keys] + [str(r["runs"]), str(r["successes"]), f(r["cost_mean"], ".2f"),
                                                  f(r["cost_se"], ".2f"), f(r["switches_mean"], ".1f"),
                                                  f(r["wall_mean"], ".1f"), str(r["errors"])])
    widths = [max(len(h), *(len(b[i]) for b in body)) for i, h in enumerate(head)]
    lines = ["  ".join(h.ljust(w) for h, w in zip(head, widths)), "  ".join("-" * w for w in widths)]
    lines += ["  ".join(c.ljust(w) for c, w in zip(b, widths)) for b in body]
    return "\n".join(lines)


# --------------------------------------------------------------------------------------------
# command line (wired into ``chddp`` by cli.py: add_parser(subparsers), then run(args))
# --------------------------------------------------------------------------------------------

def add_parser(subparsers) -> argparse.ArgumentParser:
    """Add the ``sweep`` sub-command to an argparse ``subparsers`` object; returns its parser."""
    p = subparsers.add_parser("sweep", help="run a grid of problems x methods x seeds x parameters",
                              description="Run a sweep file's grid in parallel (local processes, or a Dask "
                                          "cluster with --scheduler) into one table; finished jobs are skipped "
                                          "on a re-run.")
    p.add_argument("sweep", help="sweep YAML file (see chddp_opt.sweep)")
    p.add_argument("--scheduler", default=None, help="Dask scheduler address (default: local processes)")
    p.add_argument("--workers", type=int, default=None, help="local processes (default: CPU count; 1: this process)")
    p.add_argument("--out", default=None, help="table file (default out/sweeps/NAME.parquet)")
    p.add_argument("--csv", action="store_true", help="write CSV instead of parquet")
    p.add_argument("--retry-errors", action="store_true", help="re-run jobs recorded as error or timeout")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)
    return p


_FLAGS = {"workers": "--workers", "out": "--out", "scheduler": "--scheduler"}


def run(args: argparse.Namespace) -> int:
    """Run ``chddp sweep``: 0 when every job has a row (failed jobs are rows too), 2 on bad input
    (one line on stderr)."""
    try:
        report = run_sweep(args.sweep, args.out, workers=args.workers, scheduler=args.scheduler,
                           csv=True if args.csv else None, retry_errors=args.retry_errors,
                           progress=False if args.no_progress else None)
    except SweepError as e:
        flag = _FLAGS.get(e.field)
        print(f"chddp: {flag}: {e.detail}" if flag else f"chddp: {e}", file=sys.stderr)
        return 2
    except OSError as e:
        print(f"chddp: {getattr(e, 'filename', '') or ''}: {e.strerror or e}".replace(": : ", ": "), file=sys.stderr)
        return 2
    print(format_summary(summarise(report.rows)))
    print(f"{report.out}: {report.total} jobs, {report.ran} run ({report.failed} failed), {report.skipped} "
          f"skipped (already in the table); {report.seconds:.1f} s on {report.backend}")
    return 0
