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
