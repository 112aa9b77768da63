"""KDRRT (OMPL control-based RRT) and KDRRT + CHDDP (SPEC 6), checked against independent truth.

Every returned plan is re-simulated with ``system.rollout``, checked with the exact collision check
``check_trajectory``, against the per-mode control bounds and the goal tolerance (angles wrapped);
reproducibility is checked in this process and in a fresh one (OMPL's seed generator is global).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

import chddp_opt
from chddp_opt.baselines import kdrrt
from chddp_opt.baselines.kdrrt import KDRRTOptions
from chddp_opt.environment import check_trajectory
from chddp_opt.evaluation import mode_switches
from chddp_opt.pipeline import SolveOptions
from chddp_opt.problem import load_problem, parse_problem
from chddp_opt.result import SolveStatus, StageStatus
from chddp_opt.systems import HybridSystem

ROOT = Path(__file__).resolve().parents[1]
PROBLEMS = ROOT / "problems"


def _goal_error(system, x, goal) -> np.ndarray:
    e = np.abs(np.asarray(x, float) - goal)
    for i in system.angle_indices:
        e[i] = abs((x[i] - goal[i] + np.pi) % (2 * np.pi) - np.pi)
    return e


def _check_plan(problem, result) -> None:
    """Independent checks of a returned trajectory: dynamics, bounds, collisions, goal, cost terms."""
    system, env = problem.make_system(), problem.environment()
    us, modes = np.asarray(result.us), np.asarray(result.modes)
    T = len(modes)
    assert T > 0 and us.shape == (T, system.m) and result.xs.shape == (T + 1, system.n)
    assert modes.min() >= 0 and modes.max() < system.n_modes
    # the reported states are the rollout of the reported controls from the start
    xs = system.rollout(np.asarray(problem.start, float), us, modes)
    np.testing.assert_allclose(result.xs, xs, atol=1e-9)
    # per-mode control bounds
    assert np.all(us >= system.lower[modes] - 1e-12) and np.all(us <= system.upper[modes] + 1e-12)
    # exact collision check (footprint at every state, swept between states)
    rep = check_trajectory(env, system.footprint, system.config(xs))
    assert rep.collision_free and result.collision_free
    assert np.all(_goal_error(system, xs[-1], problem.goal) <= problem.goal_tolerance + 1e-9)
    assert result.mode_switches == int(np.count_nonzero(np.diff(modes)))
    # cost = the objective's terms; switching is reported beside it (switch cost x switches)
    terms = dict(result.cost_terms)
    switching = terms.pop("switching", 0.0)
    assert result.cost == pytest.approx(sum(terms.values()), rel=1e-9)
    C = system.switch_costs if problem.mode_switch_cost is None else None
    expected = sum((C[a, b] if C is not None else problem.mode_switch_cost)
                   for a, b in zip(modes[:-1], modes[1:]) if a != b)
    assert switching == pytest.approx(expected)


# ------------------------------------------------------------------------------------------
# small problems (fast): one per system
# ------------------------------------------------------------------------------------------

SMALL = {
    "box": dict(system="box_pushing", workspace=[[0, 0], [5, 4]], start=[1.0, 2.0, 0.0],
                goal=[4.0, 2.0, 0.5], obstacles=[[[2.3, 0.0], [2.7, 0.0], [2.7, 2.4], [2.3, 2.4]]]),
    "dubins": dict(system="dubins_gears", workspace=[[0, 0], [6, 4]], start=[1.0, 1.0, 0.0],
                   goal=[4.5, 3.0, 1.0], obstacles=[[[2.5, 0.0], [3.0, 0.0], [3.0, 1.8], [2.5, 1.8]]]),
    "integrator": dict(system="hybrid_integrator", workspace=[[0, 0], [4, 4]], start=[0.5, 0.5],
                       goal=[3.5, 3.5], obstacles=[[[1.5, 1.5], [2.5, 1.5], [2.5, 2.5], [1.5, 2.5]]]),
}


def small(name: str):
    return parse_problem(SMALL[name], name=f"small_{name}")


@pytest.mark.parametrize("name", sorted(SMALL))
def test_plan_is_valid_for_every_system(name):
    problem = small(name)
    r = kdrrt.solve(problem, SolveOptions(seed=3))
    assert r.status is SolveStatus.SOLVED and r.success and r.method == "kdrrt"
    _check_plan(problem, r)
    rec = r.stages["kdrrt"]
    assert rec.status is StageStatus.SOLVED and rec.iterations > 0
    assert rec.details["terminated_by"] == "solution"
    assert r.horizon == len(r.modes)


def test_same_seed_same_plan_different_seed_different_plan():
    problem = small("box")
    a = kdrrt.plan(problem, seed=5)
    other = kdrrt.plan(problem, seed=6)   # OMPL state between the two runs with seed 5
    b = kdrrt.plan(problem, seed=5)
    assert a.found and b.found and other.found
    np.testing.assert_array_equal(a.us, b.us)
    np.testing.assert_array_equal(a.modes, b.modes)
    assert a.iterations == b.iterations
    assert a.us.shape != other.us.shape or not np.array_equal(a.us, other.us)


def test_seed_zero_is_seeded():
    """OMPL ignores RNG.setSeed(0); seed 0 must still repeat after other runs."""
    problem = small("integrator")
    a = kdrrt.plan(problem, seed=0)
    kdrrt.plan(problem, seed=1)
    b = kdrrt.plan(problem, seed=0)
    np.testing.assert_array_equal(a.us, b.us)
    np.testing.assert_array_equal(a.modes, b.modes)


def test_fresh_process_gives_the_same_plan():
    """OMPL's seed generator is process-global: a fresh process must reproduce this one's plan."""
    problem = small("dubins")
    kdrrt.plan(problem, seed=2)  # something ran before in this process
    here = kdrrt.plan(problem, seed=4)
    code = ("import json, sys; from chddp_opt.baselines import kdrrt; "
            "from chddp_opt.problem import parse_problem; "
            f"p = kdrrt.plan(parse_problem(json.loads({json.dumps(json.dumps(SMALL['dubins']))}), "
            "name='small_dubins'), seed=4); "
            "print(json.dumps(dict(us=p.us.tolist(), modes=p.modes.tolist())))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300,
                         cwd=ROOT, check=True).stdout
    got = json.loads(next(line for line in out.splitlines() if line.startswith("{")))
    np.testing.assert_array_equal(np.array(got["us"]).reshape(here.us.shape), here.us)
    np.testing.assert_array_equal(got["modes"], here.modes)


def test_iteration_budget_gives_not_found():
    problem = small("box")
    r = kdrrt.solve(problem, SolveOptions(seed=0), kdrrt_options=KDRRTOptions(max_iterations=3))
    assert r.status is SolveStatus.NOT_FOUND and not r.success and len(r.modes) == 0
    assert r.stages["kdrrt"].status is StageStatus.MAX_ITERATIONS
    assert "3 iterations" in r.reason
    doc = json.loads(json.dumps(r.to_json(), allow_nan=False))
    assert doc["method"] == "kdrrt" and doc["status"] == "not_found"
    assert doc["stages"]["kdrrt"]["status"] == "max_iterations"


def test_time_limit_is_reported():
    problem = small("box")
    r = kdrrt.solve(problem, SolveOptions(seed=0), time_limit=1e-6,
                    kdrrt_options=KDRRTOptions(max_iterations=10**9))
    assert r.status is SolveStatus.NOT_FOUND
    assert r.stages["kdrrt"].status is StageStatus.TIME_LIMIT
    assert r.stages["kdrrt"].details["terminated_by"] == "time"


def test_result_json_and_dispatch():
    problem = small("integrator")
    r = chddp_opt.solve(problem, method="kdrrt", seed=1)
    doc = json.loads(json.dumps(r.to_json(), allow_nan=False))
    assert doc["method"] == "kdrrt" and doc["success"] and doc["seed"] == 1
    assert doc["stages"]["kdrrt"]["status"] == "solved"
    assert set(doc["timings"]) >= {"kdrrt", "total"}
    assert doc["mode_switches"] == mode_switches(doc["trajectory"]["mode"])
    assert len(doc["trajectory"]["u"]) == doc["horizon"] == len(doc["trajectory"]["x"]) - 1


# ------------------------------------------------------------------------------------------
# pieces: control decoding, the quick collision test, options
# ------------------------------------------------------------------------------------------

def _two_mode_system() -> HybridSystem:
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u", 1)
    return HybridSystem("two_bounds", x, u, [x + 0.1 * ca.vertcat(u, 0), x + 0.1 * ca.vertcat(0, u)],
                        lower=[[0.0], [-2.0]], upper=[[1.0], [-1.0]], continuous=False, pose=(0, 1, None))


def test_control_decoding_uses_each_modes_bounds():
    from ompl import base as ob
    from ompl import control as oc

    from chddp_opt.environment import Environment

    system = _two_mode_system()
    sp = kdrrt._Space(system, Environment(((0, 0), (1, 1))), KDRRTOptions(), ob, oc)
    rng = np.random.default_rng(0)
    for _ in range(200):
        c = (rng.uniform(0, 2), rng.uniform())
        a, u = sp.decode(c)
        assert a == int(np.floor(c[0]))
        assert system.lower[a, 0] <= u[0] <= system.upper[a, 0]
    assert sp.decode((2.0, 1.0))[0] == 1  # the closed upper end of the mode interval


def test_quick_test_never_accepts_a_colliding_motion():
    """The propagator's disc test is sound: every step it accepts passes the exact check."""
    from ompl import base as ob
    from ompl import control as oc

    problem = load_problem(PROBLEMS / "box_hard.yaml")
    system, env = problem.make_system(), problem.environment()
    sp = kdrrt._Space(system, env, KDRRTOptions(), ob, oc)
    prop = kdrrt._Propagator(sp, env, 10, 1000)
    rng = np.random.default_rng(1)
    accepted = 0
    for _ in range(300):
        x0 = np.array([rng.uniform(0.3, 9.7), rng.uniform(0.3, 9.7), rng.uniform(-np.pi, np.pi)])
        a = int(rng.integers(4))
        u = system.lower[a] + rng.uniform(size=2) * (system.upper[a] - system.lower[a])
        poses = system.config(system.rollout(x0, np.tile(u, (10, 1)), np.full(10, a)))
        j = prop._safe_steps(poses[:, :2])
        if j > 0:
            accepted += 1
            assert check_trajectory(env, system.footprint, poses[:j + 1]).collision_free
    assert accepted > 20  # the test exercised the accepting branch


@pytest.mark.parametrize("kw, field", [(dict(max_control_steps=0), "min_control_steps"),
                                       (dict(goal_bias=1.0), "goal_bias"),
                                       (dict(goal_spread=-1.0), "goal_spread"),
                                       (dict(max_iterations=0), "max_iterations"),
                                       (dict(time_limit=0.0), "time_limit")])
def test_bad_options_name_the_field(kw, field):
    with pytest.raises(ValueError, match=field):
        KDRRTOptions(**kw)


def test_colliding_start_and_bad_seed_are_bad_input():
    d = dict(SMALL["box"], start=[2.1, 2.0, 0.0])  # centre free, footprint in the wall
    with pytest.raises(ValueError, match="start"):
        kdrrt.plan(parse_problem(d), seed=0)
    with pytest.raises(ValueError, match="seed"):
        kdrrt.plan(small("box"), seed=-1)


# ------------------------------------------------------------------------------------------
# KDRRT + CHDDP
# ------------------------------------------------------------------------------------------

@pytest.mark.parametrize("name", ["box_corridor", "box_easy"])
def test_kdrrt_then_chddp_lowers_cost_and_switches(name, tmp_path):
    problem = load_problem(PROBLEMS / f"{name}.yaml")
    options = SolveOptions(seed=0, cache_dir=str(tmp_path))
    r = kdrrt.solve_then_chddp(problem, options)
    assert r.method == "kdrrt+chddp" and r.success
    assert r.extra["origin"] == "chddp"
    _check_plan(problem, r)
    assert list(r.stages)[:3] == ["kdrrt", "stage1", "stage2"]
    initial = r.extra["kdrrt"]
    # the KDRRT plan it started from, recomputed on its own
    alone = kdrrt.solve(problem, options)
    assert initial["cost"] == pytest.approx(alone.cost, rel=1e-12)
    assert (initial["horizon"], initial["mode_switches"]) == (alone.horizon, alone.mode_switches)
    assert r.cost <= 0.7 * initial["cost"]                    # at least 30 % lower
    assert r.mode_switches < initial["mode_switches"]
    doc = json.loads(json.dumps(r.to_json(), allow_nan=False))
    assert doc["stages"]["kdrrt"]["status"] == "solved" and "kdrrt" in doc["timings"]


def test_kdrrt_then_chddp_without_a_plan_fails_cleanly():
    r = kdrrt.solve_then_chddp(small("box"), SolveOptions(seed=0),
                               kdrrt_options=KDRRTOptions(max_iterations=2))
    assert r.status is SolveStatus.NOT_FOUND and r.method == "kdrrt+chddp"
    assert r.stages["stage1"].status is StageStatus.SKIPPED
    json.dumps(r.to_json(), allow_nan=False)
