"""Benchmarks: ``chddp bench speed`` (DDP core vs Crocoddyl) and ``chddp bench pipeline``.

Timings are medians over repeated runs after a warm-up, measured side by side in one process.
"""

from __future__ import annotations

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


def speed(horizons=(100, 200, 400), repeats: int = 15) -> list[dict]:
    """Microseconds per knot per DDP iteration, ours and Crocoddyl's BoxFDDP, same unicycle problem."""
    try:
        import crocoddyl
    except ImportError as e:
        raise RuntimeError("crocoddyl is not installed: pip install 'chddp_opt[bench]'") from e
    rows = []
    opts = DDPOptions(mu_init=1e-9)
    for T in horizons:
        ocp = unicycle_ocp(T)
        t_ours, res = _median_time(lambda: solve_ddp(ocp, np.zeros((T, 2)), opts), repeats)
        model = crocoddyl.ActionModelUnicycle()
        model.costWeights = np.array([1.0, 1.0])
        problem = crocoddyl.ShootingProblem(np.array(UNICYCLE_X0), [model] * T, model)

        def croc():
            s = crocoddyl.SolverBoxFDDP(problem)
            s.solve([], [], 100)
            return s

        t_croc, s = _median_time(croc, repeats)
        ours = t_ours / res.iterations / T * 1e6
        theirs = t_croc / max(s.iter, 1) / T * 1e6
        rows.append(dict(T=T, ours_us_per_knot_iter=round(ours, 3), crocoddyl_us_per_knot_iter=round(theirs, 3),
                         ratio=round(ours / theirs, 3), ours_cost=res.cost, crocoddyl_cost=float(s.cost),
                         ours_iterations=res.iterations, crocoddyl_iterations=int(s.iter)))
    return rows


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


def pipeline(paths=None, runs: int = 5) -> list[dict]:
    """Median wall time of the whole pipeline and of each stage per problem, after a warm-up
    (compiled code and IRIS regions cached, as on a user's second run)."""
    import tempfile

    from .pipeline import SolveOptions, solve
    from .problem import load_problem

    rows = []
    with tempfile.TemporaryDirectory() as cache:
        opts = SolveOptions(cache_dir=cache)
        for path in paths or shipped_problems():
            problem = load_problem(path)
            solve(problem, opts)  # warm-up: compiles, fills the IRIS cache
            results = [solve(problem, opts) for _ in range(runs)]
            med = lambda key: round(statistics.median(r.timings[key] for r in results), 4)
            rows.append(dict(problem=problem.name, median_total_s=med("total"), regions_s=med("regions"),
                             seed_s=med("seed"), stage1_s=med("stage1"), stage2_s=med("stage2"),
                             success=all(r.success for r in results), cost=results[0].cost))
    return rows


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
