"""The ``chddp`` command (SPEC 7).

    chddp solve PROBLEM.yaml [--method chddp|kdrrt|kdrrt+chddp|miqp] [--seed N] [--out DIR]
                [--plot] [--animate] [--time-limit S] [--threads N] [--quiet] [--debug]
    chddp bench speed [--json]
    chddp bench pipeline [--json] [--runs N] [PROBLEM.yaml ...]
    chddp bench quality [--json] [PROBLEM.yaml ...]
    chddp bench scaling [--json] [--runs N] [--obstacles N,...] [--horizons T,...]
    chddp bench command [--json] [--runs N] [PROBLEM.yaml]
    chddp bench timeline [--json] [PROBLEM.yaml]
    chddp compare PROBLEM.yaml [...] [--methods M,...] [--seeds N] [--workers N] [--out DIR]
    chddp simulate RESULT.json [--problem P.yaml] [--disturbance NAME=VALUE ...] [--rollouts N]
                   [--seed S] [--baseline OTHER.json ...] [--barrier-mu MU ...] [--plot OUT.png] [--json]

Exit codes (``EXIT_*``): 0 solved; 1 no solution (one-line reason on stderr); 2 bad input (one
line naming what is wrong, nothing written); 3 internal error (one line with the path of a
traceback log, or the traceback itself with ``--debug``); 130 interrupted (SIGINT), 143
terminated (SIGTERM), both after removing this run's temporary files.

With ``--out DIR``: figures and ``result.json`` are rendered into a private temporary folder in
DIR, given the permissions a new file gets (0644 under the usual umask), and moved into place,
figures first and ``result.json`` last, so DIR never holds a half-written file and never a
``result.json`` whose claim the exit code contradicts. If a figure cannot be written the run
exits 2 and leaves no file of this run.

stderr carries at most two lines per message: every Python warning (the library's own and those
of numpy, numba, matplotlib...) is printed as one line ``chddp: warning: ...``; OMPL and Drake
logging is limited to errors. A closed stdout (``chddp solve ... | head -1``) is not an error.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import math
import os
import shutil
import signal
import sys
import tempfile
import traceback
import warnings
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

from . import METHODS
from .files import write_json_atomic

EXIT_SOLVED, EXIT_NO_SOLUTION, EXIT_BAD_INPUT, EXIT_INTERNAL = 0, 1, 2, 3
EXIT_SIGINT, EXIT_SIGTERM = 130, 143
SEED_RANGE = (0, 2**31 - 1)  # OMPL and IRIS take 32-bit seeds
FIGURES = {"plot": "solution.png", "animate": "solution.gif"}

# user-facing reasons of exit 1, by result status (the pipeline's own reasons name its stages)
_NO_SOLUTION = {
    "no_path": "no collision-free path connects start and goal (the goal may be enclosed, "
               "or the passages are narrower than the footprint)",
    "collision": "every trajectory found collides with an obstacle; the passages may be too narrow "
                 "for the footprint",
    "goal_not_reached": "the best collision-free trajectory ends outside the goal tolerance{err}; "
                        "a longer horizon or a larger goal_tolerance may help",
    "not_found": "no trajectory was found within the search budget",
    "time_limit": "the time limit ran out before a valid trajectory was found",
}


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line and exit 2, like every other bad input
        _err(f"chddp: error: {message}")
        sys.exit(EXIT_BAD_INPUT)


class _Terminated(BaseException):
    """SIGTERM, raised in the main thread like KeyboardInterrupt is for SIGINT (a BaseException,
    so library code that catches Exception still unwinds and cleans up)."""


class _BadOutput(Exception):
    """--out cannot be written (exit 2)."""


def _int_in(bounds: tuple[int, int]):
    """argparse type: an integer within ``bounds`` (inclusive)."""
    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        lo, hi = bounds
        if not lo <= v <= hi:
            raise argparse.ArgumentTypeError(f"must be in [{lo}, {hi}], got {v}")
        return v
    return parse


_seed = _int_in(SEED_RANGE)


def _sizes(text: str) -> tuple[int, ...]:
    """argparse type: comma-separated positive integers, in increasing order ('' for none)."""
    parts = [p.strip() for p in text.split(",") if p.strip()]
    try:
        sizes = tuple(int(p) for p in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from None
    if any(v < 1 for v in sizes) or list(sizes) != sorted(set(sizes)):
        raise argparse.ArgumentTypeError(f"expected increasing positive integers, got {text!r}")
    return sizes


def _time_limit(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected seconds, got {text!r}") from None
    if not (math.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"must be a positive finite number of seconds, got {text}")
    return v


#: the sub-commands whose parsers live here; the others' (compare, sweep, reproduce) are made by
#: their modules, which import what their commands need (15 ms that a solve does not need)
_OWN_COMMANDS = ("solve", "bench", "simulate")


def _parser(command: str | None = None) -> argparse.ArgumentParser:
    """The command line's parser: every sub-command, or only the core ones when ``command``
    (the first argument) is one of them."""
    p = _Parser(prog="chddp", description="CHDDP: hybrid trajectory optimisation in clutter")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)
    s = sub.add_parser("solve", help="solve a problem file")
    s.add_argument("problem")
    s.add_argument("--method", default="chddp", choices=METHODS)
    s.add_argument("--seed", type=_seed, default=0, help=f"random seed in [{SEED_RANGE[0]}, {SEED_RANGE[1]}]")
    s.add_argument("--out", default=None, help="folder for result.json and figures")
    s.add_argument("--plot", action="store_true", help="write DIR/solution.png")
    s.add_argument("--animate", action="store_true", help="write DIR/solution.gif")
    s.add_argument("--time-limit", type=_time_limit, default=None, metavar="S",
                   help="wall-clock budget in seconds (positive)")
    s.add_argument("--threads", type=_int_in((1, 256)), default=None, metavar="N",
                   help="threads per solve (default $CHDDP_THREADS, else min(2, CPU count)); "
                        "the plan does not depend on it")
    s.add_argument("--quiet", action="store_true")
    s.add_argument("--debug", action="store_true", help="print the traceback of an internal error")
    s.set_defaults(func=_solve)
    b = sub.add_parser("bench", help="benchmarks")
    b.add_argument("which", choices=("speed", "pipeline", "quality", "scaling", "command", "timeline"))
    b.add_argument("--json", action="store_true")
    b.add_argument("--runs", type=_int_in((1, 1000)), default=None, metavar="N",
                   help="repeats per problem or size (default: pipeline 5, scaling 1, command 7)")
    b.add_argument("--obstacles", type=_sizes, default=(5, 10, 20, 30, 50), metavar="N,N,...",
                   help="scaling: obstacle counts of the 20 m field ('' for none)")
    b.add_argument("--horizons", type=_sizes, default=(100, 200, 400, 800, 1600), metavar="T,T,...",
                   help="scaling: horizons of box_easy ('' for none)")
    b.add_argument("--debug", action="store_true", help="print the traceback of an internal error")
    b.add_argument("problems", nargs="*")
    b.set_defaults(func=_bench)
    _simulate_parser(sub)
    if command in _OWN_COMMANDS:
        return p
    from .compare import add_parser as _compare_parser

    _compare_parser(sub)
    from .studies import add_parser as _reproduce_parser
    from .sweep import add_parser as _sweep_parser

    _sweep_parser(sub)
    _reproduce_parser(sub)
    return p


# --------------------------------------------------------------------------------------------
# chddp simulate (closed-loop evaluation, chddp_opt.simulate)
# --------------------------------------------------------------------------------------------

ROLLOUT_RANGE = (1, 10_000)  # states and draws of every rollout are kept: ~1 GB at the top


_rollouts = _int_in(ROLLOUT_RANGE)


def _barrier_mu(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (math.isfinite(v) and 0 < v <= 1e3):
        raise argparse.ArgumentTypeError(f"must be in (0, 1000], got {text}")
    return v


def _simulate_parser(sub) -> None:
    m = sub.add_parser("simulate", help="closed-loop rollouts of a result's policy on a perturbed plant")
    m.add_argument("result", help="a result.json written by chddp solve --out")
    m.add_argument("--problem", default=None, help="its problem file (default: problems/NAME.yaml when unambiguous)")
    m.add_argument("--disturbance", action="extend", nargs="+", default=[], metavar="NAME=VALUE",
                   help="change the default disturbance (e.g. speed=0.2 c_scale=1.2), or a preset: zero, default")
    m.add_argument("--rollouts", type=_rollouts, default=100, metavar="N")
    m.add_argument("--seed", type=_seed, default=0, help=f"random seed in [{SEED_RANGE[0]}, {SEED_RANGE[1]}]")
    m.add_argument("--baseline", action="append", default=[], metavar="RESULT.json",
                   help="another result (e.g. --method kdrrt) replayed open loop on the same draws")
    m.add_argument("--barrier-mu", action="append", type=_barrier_mu, default=[], metavar="MU",
                   help="also the collision-aware gains with stage 2's barrier at this weight")
    m.add_argument("--plot", default=None, metavar="OUT.png", help="draw the rollout spread")
    m.add_argument("--json", action="store_true", help="print the report as JSON")
    m.add_argument("--debug", action="store_true", help="print the traceback of an internal error")
    m.set_defaults(func=_simulate)


def _simulate(args) -> int:
    from . import simulate as sim
    from .problem import ProblemError, load_problem

    def bad(msg: str) -> int:
        _err(_one_line(f"chddp: {msg}"))
        return EXIT_BAD_INPUT

    try:
        disturbance = sim.Disturbance.parse(args.disturbance)
        doc = sim.load_result_json(args.result)
        if args.problem is None:
            name = doc.get("problem")
            if not isinstance(name, str):
                return bad(f"{args.result}: names no problem; give --problem")
            problem_path = sim.find_problem_file(args.result, name)
        else:
            problem_path = args.problem
    except ValueError as e:
        return bad(str(e))
    try:
        problem = load_problem(problem_path)
    except ProblemError as e:
        return bad(f"{e}")
    if args.plot is not None:
        plot = Path(args.plot)
        if plot.is_dir() or (plot.exists() and not plot.is_file()):
            return bad(f"--plot: {plot} is not a file name")
        if not plot.parent.resolve().is_dir() or not os.access(plot.parent.resolve(), os.W_OK):
            return bad(f"--plot: cannot write into {plot.parent.resolve()}")
    system = problem.make_system()
    try:
        plan = sim.plan_from_json(doc, system, label="closed loop")
        sim.check_plan_matches(problem, plan)
    except ValueError as e:
        return bad(f"{args.result}: {e}")
    plans = [plan] if plan.K is not None else []
    plans.append(plan.open_loop("open loop"))
    for path in args.baseline:
        try:
            other = sim.load_result_json(path)
            b = sim.plan_from_json(other, system, label=f"{other.get('method', 'baseline')} open loop")
            sim.check_plan_matches(problem, b)
        except ValueError as e:
            return bad(f"--baseline {path}: {e}")
        plans.append(b.open_loop(b.label))
    for mu in args.barrier_mu:
        try:
            K = sim.barrier_gains(problem, plan, mu)
        except ValueError as e:
            return bad(f"--barrier-mu {mu:g}: {e}")
        plans.append(dataclasses.replace(plan, label=f"closed loop, barrier {mu:g}", K=K))
    if plan.K is None:
        _err("chddp: warning: the result has no feedback gains (policy.K); only open loop is simulated")
    report = sim.simulate(problem, plans, disturbance, args.rollouts, args.seed)
    if args.json:
        _out(json.dumps(report.to_json(), allow_nan=False))
    else:
        _out(report.table())
    if args.plot is not None:
        try:
            sim.plot_report(report, problem, args.plot)
        except OSError as e:
            return bad(f"--plot: cannot write {args.plot}: {e.strerror or e}")
    return EXIT_SOLVED


# --------------------------------------------------------------------------------------------
# output streams: quiet on a closed pipe, one line per warning
# --------------------------------------------------------------------------------------------

def _write(stream_name: str, text: str) -> None:
    stream = getattr(sys, stream_name)
    try:
        stream.write(text + "\n")
        stream.flush()
    except BrokenPipeError:
        # the reader went away (``| head -1``): drop the rest of this stream, keep working
        try:
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, stream.fileno())
            os.close(devnull)
        except (OSError, ValueError, AttributeError):
            setattr(sys, stream_name, open(os.devnull, "w"))  # noqa: SIM115 - lives to exit
    except (OSError, ValueError):
        pass


def _out(text: str) -> None:
    _write("stdout", text)


def _err(text: str) -> None:
    _write("stderr", text)


def _one_line(text: str, limit: int = 300) -> str:
    line = " ".join(str(text).split())
    return line if len(line) <= limit else line[: limit - 3] + "..."


@contextmanager
def _quiet_libraries() -> Iterator[None]:
    """Every Python warning as one line (restored after)."""
    seen: set[str] = set()
    old_show = warnings.showwarning

    def show(message, category, filename, lineno, file=None, line=None):
        text = str(message)
        own = text.startswith("chddp_opt: ")  # this library's warnings say so; others get their category
        text = text[len("chddp_opt: "):] if own else text
        origin = "" if own else f"{category.__name__}: "
        msg = _one_line(f"chddp: warning: {origin}{text}")
        if msg not in seen:  # the same warning from a loop: once
            seen.add(msg)
            _err(msg)

    warnings.showwarning = show
    os.environ.setdefault("NUMBA_DISABLE_PERFORMANCE_WARNINGS", "1")
    try:
        yield
    finally:
        warnings.showwarning = old_show


def _errors_only(record) -> bool:
    return record.levelno >= 40  # logging.ERROR


def _quiet_native_logs() -> None:
    """Only errors from Drake (OMPL's level is set by seeds.py itself). Drake's C++ log goes to
    the Python logger "drake" (its own level pydrake resets when imported, so a filter), set here
    without importing pydrake: a solve whose regions are cached never does (0.03 s)."""
    import logging

    drake = logging.getLogger("drake")
    if _errors_only not in drake.filters:
        drake.addFilter(_errors_only)


@contextmanager
def _signals() -> Iterator[None]:
    """SIGTERM raises _Terminated in the main thread (SIGINT already raises KeyboardInterrupt), so
    ``finally`` blocks and temporary folders clean up; a second signal during clean-up is ignored."""
    import threading

    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def on_term(signum, frame):
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        raise _Terminated()

    old = signal.signal(signal.SIGTERM, on_term)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)


# --------------------------------------------------------------------------------------------
# writing results
# --------------------------------------------------------------------------------------------

def _check_out(out: Path, args) -> str | None:
    """Why --out cannot take this run's files, or None (checked before solving)."""
    if out.exists() and not out.is_dir():
        return f"{out} exists and is not a folder"
    names = ["result.json"] + [FIGURES[k] for k in FIGURES if getattr(args, k)]
    for name in names:
        target = out / name
        if target.exists() and not target.is_file():
            return f"cannot write {target}: it exists and is not a regular file"
    parent = out
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir() or not os.access(parent, os.W_OK | os.X_OK):
        return f"cannot write to {out}: {parent} is not a writable folder"
    return None


def _write_outputs(out: Path, problem, result, args) -> None:
    """Figures, then result.json, each complete or absent; raises _BadOutput on an OSError."""
    try:
        out.mkdir(parents=True, exist_ok=True)
        _sweep_staging(out)
        staging = Path(tempfile.mkdtemp(dir=out, prefix=".chddp-tmp-"))
    except OSError as e:
        raise _BadOutput(f"cannot write to {out}: {e.strerror or e}") from None
    moved: list[Path] = []
    try:
        files = []
        wanted = [k for k in FIGURES if getattr(args, k)]
        if len(result.xs):
            if "plot" in wanted:
                _plot(problem, result, staging / FIGURES["plot"])
                files.append(FIGURES["plot"])
            if "animate" in wanted:
                _animate(problem, result, staging / FIGURES["animate"])
                files.append(FIGURES["animate"])
        write_json_atomic(staging / "result.json", result.to_json())  # each with a new file's mode
        for name in wanted:  # a figure of an earlier run must not sit beside this result
            stale = out / FIGURES[name]
            if FIGURES[name] not in files and stale.is_file():
                stale.unlink()
        for name in files + ["result.json"]:  # result.json last: it is the record of the run
            os.replace(staging / name, out / name)
            moved.append(out / name)
    except OSError as e:
        for p in moved:
            if p.name != "result.json":
                try:
                    p.unlink()
                except OSError:
                    pass
        where = f" {e.filename}" if getattr(e, "filename", None) else f" to {out}"
        raise _BadOutput(f"cannot write{where}: {e.strerror or e}") from None
    finally:
        shutil.rmtree(staging, ignore_errors=True)


STALE_STAGING_SECONDS = 3600.0


def _sweep_staging(out: Path) -> None:
    """Remove staging folders of runs killed outright (SIGKILL, power loss) over an hour ago."""
    import time

    for p in out.glob(".chddp-tmp-*"):
        try:
            if p.is_dir() and time.time() - p.stat().st_mtime > STALE_STAGING_SECONDS:
                shutil.rmtree(p, ignore_errors=True)
        except OSError:
            pass


def _plot(problem, result, path: Path) -> None:
    from .plotting import plot_solution

    system = problem.make_system()
    plot_solution(path, problem.workspace, list(problem.obstacles), regions=result.regions,
                  seed_paths=[s.points for s in result.seed_paths], xs=result.xs, modes=result.modes,
                  system=system, title=f"{problem.name}: cost {result.cost:.4g}",
                  start=problem.start, goal=problem.goal)


def _animate(problem, result, path: Path) -> None:
    from .plotting import animate_solution

    animate_solution(path, problem.workspace, list(problem.obstacles), result.xs,
                     result.modes, problem.make_system(), title=problem.name, goal=problem.goal)


def _no_solution_reason(result) -> str:
    status = getattr(result.status, "value", str(result.status))
    text = _NO_SOLUTION.get(status)
    if text is None:
        return f"no solution ({status.replace('_', ' ')})"
    err = ""
    try:
        import numpy as np
        ge = np.asarray(result.goal_error, float)
        if ge.size and np.all(np.isfinite(ge)):
            err = f" (goal error {np.round(ge, 3).tolist()})"
    except Exception:  # noqa: BLE001 - the reason is still useful without it
        pass
    return text.format(err=err)


# --------------------------------------------------------------------------------------------
# commands
# --------------------------------------------------------------------------------------------

def _solve(args) -> int:
    from .problem import ProblemError, load_problem

    try:
        problem = load_problem(args.problem)
    except ProblemError as e:
        _err(f"chddp: {e}")
        return EXIT_BAD_INPUT
    out = Path(args.out) if args.out else None
    if out is not None:
        why = _check_out(out, args)
        if why:
            _err(f"chddp: --out: {why}")
            return EXIT_BAD_INPUT

    import chddp_opt

    from .compiled import iris_cache
    from .pipeline import SolveOptions

    _quiet_native_logs()
    options = SolveOptions(seed=args.seed, cache_dir=iris_cache(), workers=args.threads)
    try:
        result = chddp_opt.solve(problem, options, method=args.method, seed=args.seed,
                                 time_limit=args.time_limit)
    except (ImportError, NotImplementedError) as e:
        if args.method == "chddp":
            raise
        _err(_one_line(f"chddp: --method: {args.method} is not available in this version "
                       f"({type(e).__name__}: {e}); use --method chddp"))
        return EXIT_BAD_INPUT
    except ProblemError as e:  # a method may reject what it cannot do with a problem
        _err(f"chddp: {e}")
        return EXIT_BAD_INPUT
    if not args.quiet:
        _out(str(result))
    if out is not None:
        try:
            _write_outputs(out, problem, result, args)
        except _BadOutput as e:
            _err(_one_line(f"chddp: --out: {e}"))
            return EXIT_BAD_INPUT
    if not result.success:
        _err(_one_line(f"chddp: no solution: {_no_solution_reason(result)}"))
        return EXIT_NO_SOLUTION
    return EXIT_SOLVED


def _bench(args) -> int:
    from . import bench

    if args.which == "speed":
        try:
            rows = bench.speed()
        except RuntimeError as e:
            _err(_one_line(f"chddp: {e}"))
            return EXIT_BAD_INPUT
        extra = dict(hddp=bench.hddp_speed(), memory=bench.peak_memory())
        if args.json:
            _out(json.dumps(rows))
            _err(json.dumps(extra))
        else:
            _out(f"{'T':>6} {'ours us/knot/iter':>18} {'crocoddyl':>10} {'ratio':>7} {'cost ours':>12} {'cost croc':>12}")
            for r in rows:
                _out(f"{r['T']:>6} {r['ours_us_per_knot_iter']:>18.3f} {r['crocoddyl_us_per_knot_iter']:>10.3f} "
                     f"{r['ratio']:>7.2f} {r['ours_cost']:>12.6f} {r['crocoddyl_cost']:>12.6f}")
            h = extra["hddp"]
            _out(f"HDDP box pushing T={h['T']}: {h['hddp_ms_per_iter']:.3f} ms per iteration "
                 f"({h['hddp_us_per_knot_iter']:.2f} us/knot/iter, {h['iterations']} iterations)")
            for m in extra["memory"]:
                _out(f"peak memory T={m['T']}: {m['peak_kib']:.0f} KiB ({m['bytes_per_knot']:.0f} B/knot)")
        return EXIT_SOLVED
    if args.which == "quality":
        from .quality import quality

        rows = quality(args.problems or None)
        if args.json:
            _out(json.dumps(rows))
        else:
            _out(f"{'problem':<16} {'cost':>9} {'switching':>9} {'switches':>8} {'shortest':>8} {'reversals':>9} "
                 f"{'gap_regions_pct':>15} {'gap_exact_pct':>13}  ipopt collision free (regions/exact)")
            for r in rows:
                _out(f"{r['problem']:<16} {r['cost']:>9.3f} {r['switching']:>9.2f} {r['mode_switches']:>8} "
                     f"{r['shortest_segment']:>8} {str(r['reversals']):>9} {r.get('gap_regions_pct', float('nan')):>15.3f} "
                     f"{r.get('gap_exact_pct', float('nan')):>13.3f}  "
                     f"{r.get('regions_ipopt_collision_free')}/{r.get('exact_ipopt_collision_free')}")
        return EXIT_SOLVED
    if args.which == "scaling":
        return _bench_scaling(args, bench)
    if args.which == "command":
        return _bench_command(args, bench)
    if args.which == "timeline":
        return _bench_timeline(args, bench)
    rows = bench.pipeline(args.problems or None, runs=args.runs or 5)
    if args.json:
        _out(json.dumps(rows))
    else:
        _out(f"{'problem':<20} {'total':>7} {'regions':>8} {'seed':>7} {'stage1':>7} {'stage2':>7} "
             f"{'1 thread':>8} {'speedup':>7}  same plan, success")
        for r in rows:
            _out(f"{r['problem']:<20} {r['median_total_s']:>7.2f} {r['regions_s']:>8.2f} {r['seed_s']:>7.3f} "
                 f"{r['stage1_s']:>7.2f} {r['stage2_s']:>7.2f} "
                 f"{r.get('one_thread_median_s', math.nan):>8.2f} {r.get('thread_speedup', math.nan):>7.2f}  "
                 f"{r['success'] and r.get('same_result', True)}")
    return EXIT_SOLVED


def _one_problem(args, which: str) -> tuple[bool, str | None]:
    """The one problem file a bench command takes (None: its default), or (False, None) after
    saying in one line what is wrong with the arguments."""
    if len(args.problems) > 1:
        _err(f"chddp: bench {which}: one problem at most")
        return False, None
    path = args.problems[0] if args.problems else None
    if path is not None and not os.path.isfile(path):
        _err(_one_line(f"chddp: bench {which}: {path}: no such problem file"))
        return False, None
    return True, path


def _bench_command(args, bench) -> int:
    """Wall time of `chddp solve PROBLEM` in fresh processes, caches warm (one problem)."""
    ok, path = _one_problem(args, "command")
    if not ok:
        return EXIT_BAD_INPUT
    try:
        out = bench.command_time(path, runs=args.runs or 7)
    except RuntimeError as e:
        _err(_one_line(f"chddp: {e}"))
        return EXIT_BAD_INPUT
    if args.json:
        _out(json.dumps(out))
    else:
        _out(f"chddp solve {out['problem']}: min {out['min_s']:.2f} s, median {out['median_s']:.2f} s "
             f"of process over {out['runs']} runs (caches warm, after one untimed run)")
    return EXIT_SOLVED


def _bench_timeline(args, bench) -> int:
    """When and on which thread each job of one warm solve ran (one problem)."""
    from .problem import ProblemError

    ok, path = _one_problem(args, "timeline")
    if not ok:
        return EXIT_BAD_INPUT
    try:
        out = bench.timeline(path)
    except ProblemError as e:
        _err(_one_line(f"chddp: bench timeline: {path}: {e}"))
        return EXIT_BAD_INPUT
    if args.json:
        _out(json.dumps(out))
        return EXIT_SOLVED
    for j in out["jobs"]:
        _out(f"{j['thread']:>16} {'  ' * j['depth']}{j['start_s']:7.3f} - {j['end_s']:7.3f} s  cpu {j['cpu_s']:6.3f}  "
             f"{j['job']}")
    busy = ", ".join(f"{k} {v:.3f}" for k, v in out["busy_s"].items())
    _out(f"{out['problem']}: wall {out['wall_s']:.3f} s on {out['workers']} threads, CPU {out['cpu_s']:.3f} s "
         f"(utilisation {out['utilisation']:.2f}); outermost jobs' CPU by thread: {busy}")
    return EXIT_SOLVED


def _bench_scaling(args, bench) -> int:
    """Whole-pipeline time against the obstacle count and the horizon, with the fitted exponents."""
    try:
        out = bench.scaling(obstacles=args.obstacles, horizons=args.horizons, runs=args.runs or 1)
    except ValueError as e:  # the field cannot hold that many squares
        _err(_one_line(f"chddp: {e}"))
        return EXIT_BAD_INPUT
    if args.json:
        _out(json.dumps(out))
        return EXIT_SOLVED
    parts = ("total", "seed", "regions", "stage1", "stage2")
    for key, label in (("obstacles", "N"), ("horizon", "T")):
        if key not in out:
            continue
        _out(f"{label:>5} " + " ".join(f"{p + ' s':>9}" for p in parts) + "  (minimum; median)  success")
        for r in out[key]:
            size = r["obstacles" if key == "obstacles" else "T"]
            _out(f"{size:>5} " + " ".join(f"{r[p + '_min_s']:>9.3f}" for p in parts)
                 + f"  ({r['total_median_s']:.3f})  {r['success']}")
        exps = out["exponents"][key]
        _out(f"time ~ {label}^p: " + ", ".join(f"{p} {exps[p]}" for p in parts))
    return EXIT_SOLVED


def _crash_log(exc: BaseException) -> Path | None:
    """Write the traceback to a log file (cache logs folder, else the temp folder); its path."""
    from .compiled import writable_folder

    text = "".join(traceback.format_exception(exc))
    stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
    for folder in (writable_folder("logs"), Path(tempfile.gettempdir())):
        if folder is None:
            continue
        try:
            fd, name = tempfile.mkstemp(dir=folder, prefix=f"chddp-error-{stamp}-", suffix=".log")
            with os.fdopen(fd, "w") as fh:
                fh.write(f"chddp {' '.join(sys.argv[1:])}\n{text}")
            return Path(name)
        except OSError:
            continue
    return None


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = _parser(argv[0] if argv else None)
    args, extra = parser.parse_known_args(argv)
    if extra:  # `bench pipeline --runs 1 A.yaml`: argparse leaves positionals after an option over
        if args.command == "bench" and not any(e.startswith("-") for e in extra):
            args.problems = list(args.problems) + extra
        else:
            parser.error(f"unrecognized arguments: {' '.join(extra)}")
    debug = getattr(args, "debug", False)
    with _signals(), _quiet_libraries():
        try:
            return args.func(args)  # each sub-command's parser names its function
        except KeyboardInterrupt:
            _err("chddp: interrupted")
            return EXIT_SIGINT
        except _Terminated:
            _err("chddp: terminated")
            return EXIT_SIGTERM
        except Exception as e:  # noqa: BLE001 - every crash becomes exit 3 with a log
            from .problem import ProblemError

            if isinstance(e, ProblemError):  # a problem a command could not read or use: bad input
                _err(_one_line(f"chddp: {e}"))
                return EXIT_BAD_INPUT
            if debug:
                _err("".join(traceback.format_exception(e)).rstrip())
                _err("chddp: internal error (traceback above)")
                return EXIT_INTERNAL
            log = _crash_log(e)
            where = f"traceback in {log}" if log else "no log could be written"
            _err(_one_line(f"chddp: internal error: {type(e).__name__}: {e} ({where}; --debug prints it)", 500))
            return EXIT_INTERNAL


def run() -> None:
    """The ``chddp`` command: :func:`main`, then the exit without the interpreter's teardown.

    Tearing down CasADi's, numba's and LLVM's objects took 0.13-0.15 s of a 1.8 s
    ``chddp solve`` (every file is written and closed by then). The exit handlers still run
    (logging, multiprocessing and temporary folders register theirs there); the exit status is
    what ``sys.exit(main())`` gives."""
    try:
        code = main()
    except SystemExit as e:  # argparse: --help, usage errors
        code = e.code
    if code is not None and not isinstance(code, int):
        _err(str(code))
        code = 1
    exit_without_teardown(code or 0)


def exit_without_teardown(code: int) -> None:
    """End the process as :func:`run` does: the streams flushed and the exit handlers run, then
    ``os._exit`` (no interpreter teardown). For a process whose work is done and written."""
    import atexit

    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # a closed pipe or stream: nothing more can reach it
            pass
    atexit._run_exitfuncs()
    os._exit(code)


if __name__ == "__main__":
    run()
