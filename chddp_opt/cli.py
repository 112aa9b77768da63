"""The ``chddp`` command (SPEC 7).

    chddp solve PROBLEM.yaml [--method chddp] [--seed N] [--out DIR] [--plot] [--animate]
    chddp bench speed [--json]
    chddp bench pipeline [--json] [--runs N] [PROBLEM.yaml ...]

Exit codes of ``solve``: 0 solved, 1 no solution (one-line reason on stderr), 2 bad input.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path

from . import METHODS


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line and exit 2, like every other bad input
        print(f"chddp: error: {message}", file=sys.stderr)
        sys.exit(2)


def _parser() -> argparse.ArgumentParser:
    p = _Parser(prog="chddp", description="CHDDP: hybrid trajectory optimisation in clutter")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)
    s = sub.add_parser("solve", help="solve a problem file")
    s.add_argument("problem")
    s.add_argument("--method", default="chddp", choices=METHODS)
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--out", default=None, help="folder for result.json and figures")
    s.add_argument("--plot", action="store_true", help="write DIR/solution.png")
    s.add_argument("--animate", action="store_true", help="write DIR/solution.gif")
    s.add_argument("--quiet", action="store_true")
    b = sub.add_parser("bench", help="benchmarks")
    b.add_argument("which", choices=("speed", "pipeline"))
    b.add_argument("--json", action="store_true")
    b.add_argument("--runs", type=int, default=5)
    b.add_argument("problems", nargs="*")
    return p


def write_json_atomic(path: Path, data: dict) -> None:
    """Write JSON so that a reader sees the old file or the whole new one, never half of it."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".result.", suffix=".json")
    try:
        with os.fdopen(fd, "w") as f:
            json.dump(data, f, indent=1, allow_nan=False)
        os.chmod(tmp, 0o644)  # mkstemp creates 0600; results are meant to be shared
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def _solve(args) -> int:
    from .problem import ProblemError, load_problem

    try:
        problem = load_problem(args.problem)
    except ProblemError as e:
        print(f"chddp: {e}", file=sys.stderr)
        return 2
    except OSError as e:
        print(f"chddp: {args.problem}: {e.strerror or e}", file=sys.stderr)
        return 2
    if args.out and Path(args.out).exists() and not Path(args.out).is_dir():
        print(f"chddp: --out: {args.out} exists and is not a folder", file=sys.stderr)
        return 2
    if args.method != "chddp":
        print(f"chddp: method {args.method!r} is not available in this version (use chddp)", file=sys.stderr)
        return 2
    from .compiled import cache_dir
    from .pipeline import SolveOptions, solve

    options = SolveOptions(seed=args.seed, cache_dir=str(cache_dir() / "iris"))
    result = solve(problem, options)
    if not args.quiet:
        print(result)
    if args.out:
        out = Path(args.out)
        try:
            write_json_atomic(out / "result.json", result.to_json())
            if args.plot and len(result.xs):
                _plot(problem, result, out)
            if args.animate and len(result.xs):
                _animate(problem, result, out)
        except OSError as e:
            print(f"chddp: --out: cannot write to {out}: {e.strerror or e}", file=sys.stderr)
            return 2
    if not result.success:
        print(f"chddp: no solution: {result.reason or result.status.value}", file=sys.stderr)
        return 1
    return 0


def _plot(problem, result, out: Path) -> None:
    from .plotting import plot_solution

    system = problem.make_system()
    plot_solution(out / "solution.png", problem.workspace, list(problem.obstacles), regions=result.regions,
                  seed_paths=[s.points for s in result.seed_paths], xs=result.xs, modes=result.modes,
                  system=system, title=f"{problem.name}: cost {result.cost:.4g}",
                  start=problem.start, goal=problem.goal)


def _animate(problem, result, out: Path) -> None:
    from .plotting import animate_solution

    animate_solution(out / "solution.gif", problem.workspace, list(problem.obstacles), result.xs,
                     result.modes, problem.make_system(), title=problem.name, goal=problem.goal)


def _bench(args) -> int:
    from . import bench

    if args.which == "speed":
        try:
            rows = bench.speed()
        except RuntimeError as e:
            print(f"chddp: {e}", file=sys.stderr)
            return 2
        extra = dict(hddp=bench.hddp_speed(), memory=bench.peak_memory())
        if args.json:
            print(json.dumps(rows))
            print(json.dumps(extra), file=sys.stderr)
        else:
            print(f"{'T':>6} {'ours us/knot/iter':>18} {'crocoddyl':>10} {'ratio':>7} {'cost ours':>12} {'cost croc':>12}")
            for r in rows:
                print(f"{r['T']:>6} {r['ours_us_per_knot_iter']:>18.3f} {r['crocoddyl_us_per_knot_iter']:>10.3f} "
                      f"{r['ratio']:>7.2f} {r['ours_cost']:>12.6f} {r['crocoddyl_cost']:>12.6f}")
            h = extra["hddp"]
            print(f"HDDP box pushing T={h['T']}: {h['hddp_ms_per_iter']:.3f} ms per iteration "
                  f"({h['hddp_us_per_knot_iter']:.2f} us/knot/iter, {h['iterations']} iterations)")
            for m in extra["memory"]:
                print(f"peak memory T={m['T']}: {m['peak_kib']:.0f} KiB ({m['bytes_per_knot']:.0f} B/knot)")
        return 0
    rows = bench.pipeline(args.problems or None, runs=args.runs)
    if args.json:
        print(json.dumps(rows))
    else:
        print(f"{'problem':<20} {'total':>7} {'regions':>8} {'seed':>7} {'stage1':>7} {'stage2':>7}  success")
        for r in rows:
            print(f"{r['problem']:<20} {r['median_total_s']:>7.2f} {r['regions_s']:>8.2f} {r['seed_s']:>7.3f} "
                  f"{r['stage1_s']:>7.2f} {r['stage2_s']:>7.2f}  {r['success']}")
    return 0


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        return _solve(args) if args.command == "solve" else _bench(args)
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
