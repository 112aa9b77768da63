"""``chddp bench quality``: how good the returned trajectories are, per shipped problem.

For each problem the pipeline's answer is held against IPOPT started from it with the same modes
(:mod:`chddp_opt.polish`): with the same per-segment regions stage 2 ended on as constraints
(``gap_regions_pct``: how far stage 2 is from a local optimum of its own problem) and with the
exact convex-piece geometry and the same clearance stage 2 keeps (``gap_exact_pct``: how far from
a local optimum of the problem with the true obstacles). Both IPOPT solutions are re-simulated
and exactly checked.
"""

from __future__ import annotations

import time

import numpy as np

from .environment import place_footprint
from .polish import polish
from .regions import segment_separating_regions

__all__ = ["quality", "reversals"]


def reversals(system, modes: np.ndarray) -> int | None:
    """Changes of travel direction (forward <-> reverse gear) for systems with signed gears."""
    gears = system.params.get("gears")
    if gears is None:
        return None
    sign = np.sign(np.asarray(gears, float)[np.asarray(modes, int)])
    return int(np.count_nonzero(np.diff(sign)))


def quality(paths=None, options=None, exact_radius: float = 1.5) -> list[dict]:
    """One row per problem: cost, switches, shortest segment, gaps to IPOPT and their verdicts."""
    from .bench import shipped_problems
    from .pipeline import SolveOptions, solve
    from .problem import load_problem

    options = options or SolveOptions()
    rows = []
    for path in paths or shipped_problems():
        problem = load_problem(path)
        t = time.perf_counter()
        result = solve(problem, options)
        seconds = time.perf_counter() - t
        system, env = problem.make_system(), problem.environment()
        row = dict(problem=problem.name, success=result.success, cost=round(result.cost, 6),
                   switching=round(result.cost_terms.get("switching", 0.0), 6),
                   mode_switches=result.mode_switches, shortest_segment=result.shortest_segment,
                   reversals=reversals(system, result.modes), horizon=result.horizon,
                   min_clearance=round(result.min_clearance, 6), seconds=round(seconds, 3))
        if result.success:
            best = min((c for c in result.candidates if c.success and np.array_equal(c.us, result.us)),
                       key=lambda c: c.cost, default=None)
            regions = None if best is None else best.stage2.segment_regions
            if regions is None or best.origin != "stage 2":  # the regions around the trajectory
                verts = place_footprint(system.footprint, system.config(result.xs))
                regions = segment_separating_regions(env, verts)[0]
            args = (system, env, problem.start, problem.goal, problem.goal_tolerance, result.us, result.modes)
            reg = polish(*args, constraints="regions", regions=regions, segments=np.arange(result.horizon))
            clearance = max(1e-4, options.stage2.clearance_for(system))
            exact = polish(*args, constraints="exact", radius=exact_radius, margin=clearance)
            row.update(gap_regions_pct=round(100 * (result.cost - reg.cost) / abs(result.cost), 3),
                       regions_ipopt=reg.status, regions_ipopt_collision_free=reg.collision_free,
                       gap_exact_pct=round(100 * (result.cost - exact.cost) / abs(result.cost), 3),
                       exact_ipopt=exact.status, exact_ipopt_collision_free=exact.collision_free)
        rows.append(row)
    return rows
