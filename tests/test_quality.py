"""Solution quality: the switching cost acts in the right direction, stage 2 ends at a local
optimum of its own constrained problem (IPOPT from the same point finds nothing better), the
horizon rule does not make fixed-speed cars burn time, the mode-sequence search."""

from __future__ import annotations

import numpy as np
import pytest

from chddp_opt.environment import check_trajectory
from chddp_opt.evaluation import mode_switches
from chddp_opt.pipeline import SolveOptions, merge_short_segments, solve
from chddp_opt.polish import polish
from chddp_opt.problem import parse_problem
from chddp_opt.quality import reversals


def test_merge_short_segments_by_hand():
    m = np.array([0, 0, 0, 1, 0, 0, 2, 2, 2, 2, 1, 1])
    # runs: 0x3, 1x1, 0x2, 2x4, 1x2; the single 1 joins the 0s around it, then the 1x2 run joins 2
    assert merge_short_segments(m, 3).tolist() == [0] * 6 + [2] * 6
    assert merge_short_segments(m, 1).tolist() == m.tolist()
    assert merge_short_segments(np.array([1, 1]), 5).tolist() == [1, 1]  # one run: nothing to merge


def _integrator_problem(switch_cost: float) -> dict:
    # the goal lies 22.5 degrees off the nearest direction mode: without a switching cost the
    # cheapest plan found switches between the two neighbouring directions more often (at 120
    # steps: 3 switches for 19.905 against 1 for 19.966). At 80 steps the plans with 1 and 3
    # switches cost the same since the portfolio's merge rule, so the cost had nothing to choose.
    return dict(system="hybrid_integrator", workspace=[[0, 0], [6, 6]], start=[0.5, 0.5],
                goal=[0.5 + 4.5 * np.cos(np.pi / 8), 0.5 + 4.5 * np.sin(np.pi / 8)], horizon=120,
                mode_switch_cost=switch_cost)


def test_a_larger_switch_cost_never_gives_more_switches():
    results = {c: solve(parse_problem(_integrator_problem(c)), SolveOptions()) for c in (0.0, 0.3, 3.0)}
    assert all(r.success for r in results.values())
    sw = [results[c].mode_switches for c in (0.0, 0.3, 3.0)]
    assert sw[0] >= sw[1] >= sw[2], sw
    assert sw[0] > sw[2]  # the cost does something here
    # the switching term is reported beside the cost, never inside it
    for c, r in results.items():
        assert r.cost_terms["switching"] == pytest.approx(c * r.mode_switches)
        assert r.cost == pytest.approx(r.cost_terms["control"] + r.cost_terms["goal"])


def _box_problem() -> dict:
    return dict(system="box_pushing", workspace=[[0, 0], [6, 4]], start=[0.8, 2.0, 0.0],
                goal=[5.2, 2.0, 0.0], horizon=120,
                obstacles=[[[2.6, 1.2], [3.4, 1.2], [3.4, 2.4], [2.6, 2.4]]])


@pytest.fixture(scope="module")
def box_result():
    problem = parse_problem(_box_problem())
    return problem, solve(problem, SolveOptions())


def test_stage2_is_a_local_optimum_of_its_constrained_problem(box_result):
    """IPOPT (interior point, exact second derivatives) from stage 2's answer, same modes and the
    same per-segment regions as constraints, improves the objective by less than 0.1 %: the DDP
    stopped at a first-order point of that problem, not a few per cent above one."""
    problem, result = box_result
    assert result.success
    best = next(c for c in result.candidates if np.array_equal(c.us, result.us))
    assert best.origin == "stage 2"
    system, env = problem.make_system(), problem.environment()
    pz = polish(system, env, problem.start, problem.goal, problem.goal_tolerance, result.us, result.modes,
                "regions", best.stage2.segment_regions, np.arange(result.horizon))
    assert pz.converged, pz.status
    assert pz.cost <= result.cost * (1 + 1e-9)  # a feasible start: IPOPT never ends higher
    assert (result.cost - pz.cost) / result.cost < 1e-3, (result.cost, pz.cost)
    # with the true obstacle geometry (and the same clearance) little is left as well: the
    # regions follow the trajectory
    clearance = SolveOptions().stage2.clearance_for(system)
    assert result.min_clearance >= clearance - 1e-6
    ex = polish(system, env, problem.start, problem.goal, problem.goal_tolerance, result.us, result.modes, "exact",
                margin=clearance)
    assert ex.collision_free
    assert (result.cost - ex.cost) / result.cost < 1e-2, (result.cost, ex.cost)


def test_polish_finds_the_optimum_a_cut_solve_missed(box_result):
    """The instrument itself: from a trajectory stage 2 was not allowed to finish, IPOPT finds a
    clearly lower objective and its answer passes the exact check."""
    from chddp_opt.ddp import DDPOptions
    from chddp_opt.stage2 import Stage2Options

    problem, full = box_result
    cut = solve(problem, SolveOptions(modes_min_lengths=(), stage2=Stage2Options(ddp=DDPOptions(max_iter=1),
                                                                                   max_outer=1)))
    assert cut.success
    system, env = problem.make_system(), problem.environment()
    ex = polish(system, env, problem.start, problem.goal, problem.goal_tolerance, cut.us, cut.modes, "exact")
    assert ex.collision_free and ex.converged
    assert ex.cost < cut.cost * 0.99
    rep = check_trajectory(env, system.footprint, system.config(ex.xs))
    assert rep.collision_free


def test_fixed_speed_car_without_horizon_does_not_alternate():
    """No horizon in the file: the chosen duration lets the car drive through without
    forward/reverse alternation (the old rule gave 1.7x the seed length over top speed and the
    car filled the spare time by shuttling)."""
    problem = parse_problem(dict(system="dubins_gears", workspace=[[0, 0], [12, 6]], start=[1, 3, 0],
                                 goal=[11, 3, 0], obstacles=[[[5.5, 0], [6.5, 0], [6.5, 3.6], [5.5, 3.6]]]))
    result = solve(problem, SolveOptions())
    assert result.success
    system = problem.make_system()
    assert reversals(system, result.modes) == 0
    assert mode_switches(result.modes) <= 2
    assert "horizon" in result.stages and result.stages["horizon"].details["chosen"] == result.horizon


def test_time_limit_returns_the_best_valid_plan_so_far_and_says_where_it_stopped():
    """A limit that cuts the search: the answer is the best valid candidate found by then (a true
    solution, checked), and the result names the step that was stopped."""
    import time

    from chddp_opt.result import SolveStatus

    problem = parse_problem(_box_problem())
    t = time.perf_counter()
    result = solve(problem, SolveOptions(time_limit=0.05))
    elapsed = time.perf_counter() - t
    assert "limit" in result.stages and result.stages["limit"].status.value == "time_limit"
    assert "time limit of 0.05 s reached in" in result.stages["limit"].reason
    assert elapsed < 120  # no hang: every stage run that starts is bounded (not a speed test)
    full = solve(problem, SolveOptions())
    assert len(result.candidates) < len(full.candidates)  # the search was really cut short
    if result.success:
        system = problem.make_system()
        rep = check_trajectory(problem.environment(), system.footprint, system.config(result.xs))
        assert rep.collision_free
        np.testing.assert_allclose(system.rollout(problem.start, result.us, result.modes), result.xs, atol=1e-9)
    else:
        assert result.status is SolveStatus.TIME_LIMIT and "before a valid trajectory" in result.reason
    with pytest.raises(ValueError, match="time_limit"):
        SolveOptions(time_limit=-1.0)


def test_stage2_returns_a_run_at_the_last_barrier_weight_that_keeps_the_clearance(box_result):
    """The returned stage-2 run is one at the final barrier weight and keeps the clearance: runs
    must not creep towards the walls until only an early, high-mu run keeps it (they lost up to
    1 mm of clearance per run, and the early run was returned, a few tenths of a per cent above
    the last weight's optimum)."""
    from chddp_opt.stage2 import Stage2Options

    problem, result = box_result
    best = next(c for c in result.candidates if np.array_equal(c.us, result.us))
    details = best.stage2.record.details
    assert details["clearance_kept"]
    assert details["best_barrier"] == pytest.approx(Stage2Options().barrier_min)
    assert result.min_clearance >= SolveOptions().stage2.clearance_for(problem.make_system()) - 1e-6


@pytest.mark.parametrize("bad", [dict(max_outer=0), dict(restoration_weights=(-1.0,)), dict(face_buckets=()),
                                 dict(restoration_max_iter=0), dict(tol_outer=-1.0)])
def test_stage2_options_reject_bad_values(bad):
    """Every Stage2Options field is checked on construction (a check placed after a method's
    return once let max_outer=0 through to an AttributeError inside stage 2)."""
    from chddp_opt.stage2 import Stage2Options

    with pytest.raises(ValueError):
        Stage2Options(**bad)
