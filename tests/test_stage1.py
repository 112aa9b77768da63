"""Stage 1 (HDDP) finds mode sequences on obstacle-free tasks that need them."""

import numpy as np
import pytest

from chddp_opt.ddp import solve_ddp
from chddp_opt.stage1 import reference_states, solve_stage1
from chddp_opt.objective import fixed_mode_ocp
from chddp_opt.systems import make_system


def _straight(system, x0, goal, T):
    return reference_states(system, np.array([x0[:2], goal[:2]]), x0, goal, T)


def _best_single_mode(system, x0, goal, tol, T):
    costs = []
    for a in range(system.n_modes):
        ocp = fixed_mode_ocp(system, x0, goal, tol, np.full(T, a))
        mid = (np.max(system.lower, 0) + np.min(system.upper, 0)) / 2
        costs.append(solve_ddp(ocp, np.tile(mid, (T, 1))).cost)
    return min(costs)


@pytest.mark.parametrize("goal, T", [((-2.0, 0.0, np.pi / 2), 150),  # behind the box, rotated 90 deg
                                     ((0.0, 1.5, 0.0), 120),  # pure sideways shift
                                     ((1.5, 1.5, -np.pi / 2), 150)])
def test_box_pushing_switches_faces(goal, T):
    s = make_system("box_pushing")
    x0, goal, tol = np.zeros(3), np.array(goal), np.array([0.1, 0.1, 0.2])
    h = solve_stage1(s, x0, goal, tol, _straight(s, x0, goal, T))
    assert h.one_hot and np.all(np.min(np.abs(h.p - np.round(h.p)), axis=1) <= 1e-2)
    fixed = solve_ddp(fixed_mode_ocp(s, x0, goal, tol, h.modes), h.us)
    err = np.abs(fixed.xs[-1] - goal)
    err[2] = abs((fixed.xs[-1, 2] - goal[2] + np.pi) % (2 * np.pi) - np.pi)
    assert np.all(err <= tol), f"goal error {err}"
    assert fixed.cost <= _best_single_mode(s, x0, goal, tol, T) * (1 + 1e-6)


def test_box_behind_needs_a_face_other_than_the_initial_push():
    s = make_system("box_pushing")
    x0, goal, tol = np.zeros(3), np.array([-2.0, 0.0, np.pi / 2]), np.array([0.1, 0.1, 0.2])
    h = solve_stage1(s, x0, goal, tol, _straight(s, x0, goal, 150))
    assert len(set(h.modes.tolist())) >= 2  # one face alone is costlier (checked above)


def test_dubins_parking_finds_reverse_gear():
    s = make_system("dubins_gears")
    x0, goal, tol = np.zeros(3), np.array([-2.0, 0.0, 0.0]), np.array([0.1, 0.1, 0.2])
    T = 60
    h = solve_stage1(s, x0, goal, tol, _straight(s, x0, goal, T))
    reverse = [a for a, g in enumerate(s.params["gears"]) if g < 0]
    assert h.one_hot
    assert np.mean(np.isin(h.modes, reverse)) > 0.8
    fixed = solve_ddp(fixed_mode_ocp(s, x0, goal, tol, h.modes), h.us)
    assert np.all(np.abs(fixed.xs[-1] - goal) <= tol)


def test_hybrid_integrator_picks_the_direction_of_the_goal():
    s = make_system("hybrid_integrator")  # 8 directions, 45 degrees apart
    x0, goal, tol = np.zeros(2), np.array([2.0, 2.0]), np.array([0.05, 0.05])
    h = solve_stage1(s, x0, goal, tol, _straight(s, x0, goal, 40))
    assert h.one_hot
    moving = h.us[:, 0] > 1e-6
    assert np.all(h.modes[moving] == 1)  # the 45-degree mode


def test_a_crawling_run_ends_its_schedule_after_stall_rounds():
    """Inner solves cut at one iteration all end at their limit: the schedule stops after
    stall_rounds of them (and says why), where without the rule it runs every round."""
    from dataclasses import replace

    from chddp_opt.ddp import DDPOptions
    from chddp_opt.stage1 import Stage1Options

    s = make_system("box_pushing")
    x0, goal, tol = np.zeros(3), np.array([-2.0, 0.0, np.pi / 2]), np.array([0.1, 0.1, 0.2])
    ref = _straight(s, x0, goal, 150)
    cut = Stage1Options(ddp=DDPOptions(max_iter=1), max_outer=6)
    h = solve_stage1(s, x0, goal, tol, ref, replace(cut, stall_rounds=3))
    assert h.outer_iterations == 3 and h.iterations == 3
    assert h.record.details["stalled"] and "the last 3 ended at the iteration limit" in h.record.reason
    assert h.record.details["inner"] == {"max_iterations": 3}
    full = solve_stage1(s, x0, goal, tol, ref, replace(cut, stall_rounds=0))
    assert full.outer_iterations == 6 and not full.record.details["stalled"]
    # the first three rounds are the same solves either way
    again = solve_stage1(s, x0, goal, tol, ref, replace(cut, stall_rounds=0, max_outer=3))
    np.testing.assert_array_equal(again.us, h.us)
    np.testing.assert_array_equal(again.p, h.p)


def test_a_round_that_ends_at_its_limit_still_regularised_ends_the_schedule():
    """crawl_mu: a round cut at its iteration limit with mu at or above crawl_mu over its last
    iterations ends the schedule there (and says why); well above it, or with the rule off, the
    schedule goes on; the round itself is the same solve either way."""
    from dataclasses import replace

    from chddp_opt.ddp import DDPOptions
    from chddp_opt.stage1 import Stage1Options

    s = make_system("box_pushing")
    x0, goal, tol = np.zeros(3), np.array([-2.0, 0.0, np.pi / 2]), np.array([0.1, 0.1, 0.2])
    ref = _straight(s, x0, goal, 150)
    # one iteration per round: mu starts at 1 and one accepted step lowers it to 1 / 1.6
    cut = Stage1Options(ddp=DDPOptions(max_iter=1), max_outer=6, stall_rounds=0)
    mu = cut.ddp.mu_init / cut.ddp.mu_factor
    h = solve_stage1(s, x0, goal, tol, ref, replace(cut, crawl_mu=mu * 0.99))
    assert h.outer_iterations == 1 and h.record.details["crawled"] and not h.record.details["stalled"]
    assert f"the last ended at the iteration limit with mu >= {mu * 0.99:g}" in h.record.reason
    for other in (replace(cut, crawl_mu=1e3), replace(cut, crawl_mu=0.0)):
        full = solve_stage1(s, x0, goal, tol, ref, other)
        assert full.outer_iterations == 6 and not full.record.details["crawled"]
    once = solve_stage1(s, x0, goal, tol, ref, replace(cut, max_outer=1))
    np.testing.assert_array_equal(once.us, h.us)
    np.testing.assert_array_equal(once.p, h.p)
    with pytest.raises(ValueError, match="crawl_mu"):
        Stage1Options(crawl_mu=-1.0)


def test_a_run_advanced_round_by_round_is_the_run_solved_at_once():
    from chddp_opt.stage1 import Stage1Options, Stage1Run

    s = make_system("box_pushing")
    x0, goal, tol = np.zeros(3), np.array([-2.0, 0.0, np.pi / 2]), np.array([0.1, 0.1, 0.2])
    ref = _straight(s, x0, goal, 150)
    opts = Stage1Options(switch_weight=9.0)  # six sparsity rounds
    whole = solve_stage1(s, x0, goal, tol, ref, opts)
    run = Stage1Run(s, x0, goal, tol, ref, opts)
    with pytest.raises(ValueError, match="no sparsity round"):
        run.result()
    steps = 0
    while not run.done:
        run.advance(1)
        steps += 1
    part = run.result()
    assert steps == whole.outer_iterations == part.outer_iterations and steps >= 2
    assert part.iterations == whole.iterations and part.c_st == whole.c_st
    np.testing.assert_array_equal(part.us, whole.us)
    np.testing.assert_array_equal(part.modes, whole.modes)


def test_run_distance_scales_controls_by_their_box():
    from chddp_opt.stage1 import Stage1Run

    s = make_system("box_pushing")
    x0, goal, tol = np.zeros(3), np.array([1.0, 0.0, 0.0]), np.array([0.1, 0.1, 0.2])
    ref = _straight(s, x0, goal, 20)
    a, b = Stage1Run(s, x0, goal, tol, ref), Stage1Run(s, x0, goal, tol, ref)
    assert a.distance(b) == 0.0
    lo, hi = np.max(s.lower, axis=0), np.min(s.upper, axis=0)
    b.ws = a.ws.copy()
    b.ws[7, 0] += 0.25 * (hi[0] - lo[0])  # a quarter of the first control's box
    assert a.distance(b) == pytest.approx(0.25) and b.distance(a) == pytest.approx(0.25)
    b.ws[3, s.m + 1] += 0.5  # half a mode
    assert a.distance(b) == pytest.approx(0.5)
    short = Stage1Run(s, x0, goal, tol, ref[:-1])
    assert a.distance(short) == np.inf
