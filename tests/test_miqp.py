"""MIQP baseline (issue 8 item 3): the SCIP translator against independent truth, the integrator
MIQP against brute-force enumeration and against CHDDP, re-simulation, time limits, solver choice
and bad input."""

from __future__ import annotations

import dataclasses
import itertools
import math

import numpy as np
import pytest
from pydrake.solvers import ClarabelSolver, MathematicalProgram
from scipy.optimize import minimize

import chddp_opt
from chddp_opt.baselines import miqp
from chddp_opt.baselines.scip import solve_with_scip, to_scip
from chddp_opt.evaluation import score
from chddp_opt.objective import ObjectiveWeights, evaluate
from chddp_opt.pipeline import SolveOptions, failure_result
from chddp_opt.pipeline import solve as chddp_solve
from chddp_opt.problem import parse_problem
from chddp_opt.regions import RegionSet, segment_regions
from chddp_opt.result import SolveStatus, StageStatus

BASE = dict(system="hybrid_integrator", dt=0.1)


def _box_regions(x0, y0, x1, y1) -> RegionSet:
    """One region: the box (the whole free workspace when there are no obstacles)."""
    A = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])
    return RegionSet((A,), (np.array([x1, -x0, y1, -y0]),), 1.0, 0.0, 0.0)


@pytest.fixture(scope="module")
def small():
    """8 modes, T = 12, one square obstacle between start and goal."""
    return parse_problem(dict(BASE, name="small", system_params=dict(modes=8), horizon=12,
                              workspace=[[0, 0], [1.4, 1.4]], start=[0.2, 0.7], goal=[1.2, 0.75],
                              obstacles=[[[0.55, 0.5], [0.85, 0.5], [0.85, 0.9], [0.55, 0.9]]]))


@pytest.fixture(scope="module")
def chddp_small(small, tmp_path_factory):
    return chddp_solve(small, SolveOptions(cache_dir=str(tmp_path_factory.mktemp("regions"))))


# ------------------------------------------------------------------------------ translator
def _tiny_program(fixed: tuple | None = None):
    """A tiny mixed-integer SOCP with every translated constraint and cost kind; with ``fixed``
    the three binaries become continuous variables fixed to those values (a convex program)."""
    p = MathematicalProgram()
    x = p.NewContinuousVariables(3, "x")
    if fixed is None:
        b = p.NewBinaryVariables(3, "b")
    else:
        b = p.NewContinuousVariables(3, "b")
        p.AddBoundingBoxConstraint(np.array(fixed, float), np.array(fixed, float), b)
    p.AddBoundingBoxConstraint(-3, 3, x)
    p.AddLinearConstraint(x[0] + x[1] + x[2] >= 1 + b[0] - b[1])
    p.AddLinearConstraint(x[0] - 2 * x[2] <= 4 * b[2] - 1)
    p.AddLinearEqualityConstraint(b[0] + b[1] + b[2] == 2)
    # 2 >= |(x0 + 0.3, x1)|
    p.AddLorentzConeConstraint(np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0.0]]), np.array([2, 0.3, 0.0]), x)
    # (x2 + 2) * 1 >= x0^2 (a constant side) and (x2 + 2)(x1 + 3) >= (x0 - 1)^2 (a general one)
    p.AddRotatedLorentzConeConstraint(np.array([[0, 0, 1], [0, 0, 0], [1, 0, 0.0]]), np.array([2, 1, 0.0]), x)
    p.AddRotatedLorentzConeConstraint(np.array([[0, 0, 1], [0, 1, 0], [1, 0, 0.0]]), np.array([2, 3, -1.0]), x)
    p.AddQuadraticCost((x[0] - 1) ** 2 + 0.5 * (x[1] + 2 * b[0]) ** 2 + x[2] ** 2 - x[1])
    p.AddLinearCost(2 * b[1] - 1.5 * b[2] + 0.5)
    return p, x, b


def test_translator_matches_enumeration_with_clarabel():
    """SCIP on the translated MIQP = the best of Drake/Clarabel over all 8 binary assignments."""
    best = math.inf
    for bits in itertools.product((0, 1), repeat=3):
        p, _, _ = _tiny_program(bits)
        r = ClarabelSolver().Solve(p)
        if r.is_success():
            best = min(best, r.get_optimal_cost())
    assert math.isfinite(best)
    p, x, b = _tiny_program()
    s = solve_with_scip(p)
    assert s.status == "optimal"
    assert s.objective == pytest.approx(best, abs=1e-5)
    assert s.bound <= s.objective + 1e-9
    assert set(np.round(s.value(p, b), 6)) <= {0.0, 1.0}
    # the incumbent satisfies every constraint of the original program
    xv = s.x
    for c in p.GetAllConstraints():
        assert c.evaluator().CheckSatisfied(xv[p.FindDecisionVariableIndices(c.variables())], 1e-5)


def test_translator_quadratic_constraint_and_objective_constant():
    p = MathematicalProgram()
    x = p.NewContinuousVariables(1, "x")
    p.AddQuadraticConstraint(np.array([[2.0]]), np.zeros(1), -np.inf, 4.0, x)  # x^2 <= 4
    p.AddLinearCost(x[0] + 10.0)
    s = solve_with_scip(p)
    assert s.objective == pytest.approx(8.0, abs=1e-6)  # x = -2, constant kept
    assert s.value(p, x)[0] == pytest.approx(-2.0, abs=1e-6)


def test_translator_refuses_what_it_cannot_translate():
    p = MathematicalProgram()
    x = p.NewContinuousVariables(2, "x")
    p.AddConstraint(lambda v: [v[0] * np.sin(v[1])], [0.0], [1.0], x)  # a generic constraint
    with pytest.raises(ValueError, match="generic_constraints") as e:
        to_scip(p)
    assert "\n" not in str(e.value)


# ------------------------------------------------------------------------------ integrator MIQP
def _integrator_cost(us, modes, x0, goal, tol, n_modes, w: ObjectiveWeights, dt=0.1, umax=1.0) -> float:
    """The objective written out for the integrator (independent of chddp_opt's code)."""
    ang = 2 * np.pi * np.asarray(modes) / n_modes
    xT = x0 + dt * np.sum(np.asarray(us)[:, None] * np.column_stack([np.cos(ang), np.sin(ang)]), axis=0)
    r = (xT - goal) / tol
    return float(w.control * np.sum((np.asarray(us) / umax) ** 2) + w.goal * np.sum(np.sqrt(1 + r**2) - 1))


@pytest.mark.parametrize("formulation", miqp.FORMULATIONS)
def test_integrator_optimum_matches_brute_force_enumeration(formulation):
    """T = 3, 4 modes, free space: the MIQP optimum equals the best over all 64 mode sequences of
    the convex problem in u, minimised independently (scipy), and the objective chddp_opt uses."""
    n_modes, T = 4, 3
    x0, goal, tol = np.array([0.5, 0.5]), np.array([0.76, 0.62]), np.array([0.05, 0.05])
    w = ObjectiveWeights(control=1.0, goal=3.0)
    best = math.inf
    for modes in itertools.product(range(n_modes), repeat=T):
        r = minimize(_integrator_cost, np.full(T, 0.5), args=(modes, x0, goal, tol, n_modes, w),
                     bounds=[(0, 1)] * T, method="L-BFGS-B", options=dict(ftol=1e-14, gtol=1e-10))
        best = min(best, r.fun)
    p = parse_problem(dict(BASE, name="free", system_params=dict(modes=n_modes), horizon=T,
                           workspace=[[0, 0], [1, 1]], start=x0.tolist(), goal=goal.tolist(),
                           goal_tolerance=tol.tolist()))
    res = miqp.solve(p, SolveOptions(weights=w), time_limit=30,
                     miqp_options=miqp.MIQPOptions(formulation=formulation, regions=_box_regions(0, 0, 1, 1),
                                                   mip_gap=1e-7))
    d = res.stages["miqp"].details
    assert d["solver_status"] in ("optimal", "gap_limit")
    assert res.cost == pytest.approx(best, rel=1e-6)
    assert d["bound"] <= best * (1 + 1e-6)
    # chddp_opt's objective and the hand-written one agree on the MIQP's answer
    assert res.cost == pytest.approx(_integrator_cost(res.us[:, 0], res.modes, x0, goal, tol, n_modes, w), rel=1e-9)


def test_objective_is_the_evaluate_objective_and_a_mismatch_is_caught(small, chddp_small, monkeypatch):
    """The MIQP's exact (polished) objective equals evaluation.score's cost of its controls, for
    non-default weights too; a transcription with a scaled control weight breaks the equality."""
    w = ObjectiveWeights(control=2.0, goal=40.0)
    opts = miqp.MIQPOptions(regions=chddp_small.regions, mip_gap=1e-3)
    res = miqp.solve(small, SolveOptions(weights=w), time_limit=60, miqp_options=opts)
    d = res.stages["miqp"].details
    assert d["polished"]
    assert d["incumbent"] == pytest.approx(res.cost, rel=1e-7)
    assert res.cost == pytest.approx(evaluate(small.make_system(), small.start, small.goal, small.goal_tolerance,
                                              res.us, res.modes, w)[0], rel=1e-12)
    # deliberately mis-scale the control term inside the MIQP: its objective no longer matches
    real = miqp.control_scale
    monkeypatch.setattr(miqp, "control_scale", lambda s: (real(s)[0], 1.05 * real(s)[1]))
    bad = miqp.solve(small, SolveOptions(weights=w), time_limit=60, miqp_options=opts)
    assert abs(bad.stages["miqp"].details["incumbent"] - bad.cost) > 1e-3 * bad.cost


def test_chddp_is_never_below_the_proven_optimum(small, chddp_small):
    """Same dynamics, objective and regions that CHDDP's trajectory lies in (its own, plus
    separating regions around any step outside them): CHDDP's cost >= the MIQP's proven bound,
    and within 10 % of the optimum."""
    r = chddp_small
    assert r.success
    system, env = small.make_system(), small.environment()
    regions, note = miqp.regions_holding(r, system, env)
    assert regions is not None, note
    verts = np.stack([system.footprint_world(x) for x in r.xs])
    assert np.all(segment_regions(regions.vertex_membership(verts)) >= 0), "CHDDP is not in the MIQP's regions"
    res = miqp.solve(small, SolveOptions(), time_limit=120,
                     miqp_options=miqp.MIQPOptions(regions=regions, mip_gap=1e-5))
    d = res.stages["miqp"].details
    assert res.stages["miqp"].status is StageStatus.SOLVED
    # SCIP stops at its own 1e-5 gap; the polished (exact) incumbent's gap is within its tolerances
    assert math.isfinite(d["bound"]) and d["gap"] <= 1e-4
    # tolerance: SCIP's bound is valid to its cone tolerances (~1e-6 relative)
    assert r.cost >= d["bound"] * (1 - 1e-5)
    assert res.cost <= r.cost * (1 + 1e-5)  # the optimum is not worse than CHDDP either
    assert r.cost <= 1.10 * d["bound"]


def test_regions_holding_adds_separating_regions_for_steps_outside():
    """A point trajectory crossing the gap between two disjoint regions (knot x = 0.3 in
    neither): the comparison regions get one separating region for each of the two steps that
    touch that knot, and the trajectory then lies in them."""
    p = parse_problem(dict(BASE, name="two_boxes", system_params=dict(modes=4), horizon=4,
                           workspace=[[0, 0], [1, 1]], start=[0.1, 0.5], goal=[0.5, 0.5]))
    regions = RegionSet(_box_regions(0, 0, 0.25, 1).A + _box_regions(0.35, 0, 1, 1).A,
                        _box_regions(0, 0, 0.25, 1).b + _box_regions(0.35, 0, 1, 1).b, 1.0, 0.0, 0.0)
    system = p.make_system()
    us, modes = np.full((4, 1), 1.0), np.zeros(4, int)
    sc = score(system, p.environment(), p.start, p.goal, p.goal_tolerance, us, modes)
    fake = dataclasses.replace(failure_result(p, system, "chddp", 0, {}, SolveStatus.SOLVED, ""),
                               xs=sc.xs, us=us, modes=modes, regions=regions)
    assert not miqp.chddp_in_regions(fake, system)
    got, note = miqp.regions_holding(fake, system, p.environment())
    assert got is not None and len(got) == 4 and "2 separating" in note
    assert miqp.chddp_in_regions(fake, system, got)


@pytest.mark.parametrize("formulation", miqp.FORMULATIONS)
def test_result_resimulates_and_is_collision_free(small, chddp_small, formulation):
    res = miqp.solve(small, SolveOptions(), time_limit=60,
                     miqp_options=miqp.MIQPOptions(formulation=formulation, regions=chddp_small.regions,
                                                   mip_gap=1e-3))
    d = res.stages["miqp"].details
    assert res.status is SolveStatus.SOLVED and res.collision_free and res.reached_goal
    assert d["formulation"] == formulation and d["dynamics"].startswith("exact")
    system, env = small.make_system(), small.environment()
    sc = score(system, env, small.start, small.goal, small.goal_tolerance, res.us, res.modes)
    assert sc.collision.collision_free and sc.cost == pytest.approx(res.cost, rel=1e-12)
    assert d["plan_resim_max_error"] < 1e-6
    assert np.all(res.us >= system.lower[res.modes] - 1e-12) and np.all(res.us <= system.upper[res.modes] + 1e-12)
    # every step in the region the MIQP chose for it
    seq = np.array(d["region_sequence"])
    for t, j in enumerate(seq):
        A, b = res.regions.A[j], res.regions.b[j]
        assert np.all(res.xs[t:t + 2] @ A.T <= b + 1e-9)
    assert res.to_json()["stages"]["miqp"]["solver"] == d["solver"]


def test_formulations_agree_on_the_optimum(small, chddp_small):
    costs = []
    for f in miqp.FORMULATIONS:
        res = miqp.solve(small, SolveOptions(), time_limit=60,
                         miqp_options=miqp.MIQPOptions(formulation=f, regions=chddp_small.regions, mip_gap=1e-5))
        costs.append(res.cost)
    assert max(costs) - min(costs) <= 2e-5 * min(costs)


def test_time_limit_returns_incumbent_with_gap():
    """A T = 20 problem that SCIP cannot prove optimal in 0.5 s: it still returns a
    scored incumbent, its bound and gap, and the stage says TIME_LIMIT. Which incumbent SCIP
    holds at 0.5 s depends on the machine's load: an unpolished one can touch the obstacle
    within SCIP's tolerances (seen under the full test run), and the score then says so."""
    p = parse_problem(dict(BASE, name="one_obstacle", system_params=dict(modes=8), horizon=20,
                           workspace=[[0, 0], [2, 2]], start=[0.2, 1.0], goal=[1.8, 1.0],
                           obstacles=[[[0.8, 0.7], [1.2, 0.7], [1.2, 1.3], [0.8, 1.3]]]))
    res = chddp_opt.solve(p, SolveOptions(), method="miqp", time_limit=0.5)
    rec = res.stages["miqp"]
    assert rec.status is StageStatus.TIME_LIMIT
    d = rec.details
    assert d["time_limit"] == 0.5
    assert math.isfinite(d["incumbent"]) and d["gap"] > 0
    assert d["bound"] <= d["incumbent"] + 1e-9
    # exact when polished; else SCIP's own value, within its cone tolerances
    assert res.cost == pytest.approx(d["incumbent"], rel=1e-7 if d["polished"] else 1e-5)
    # scored, not trusted: the verdict is the exact check's
    assert res.status in (SolveStatus.SOLVED, SolveStatus.GOAL_NOT_REACHED, SolveStatus.COLLISION)
    assert (res.status is SolveStatus.COLLISION) == (not res.collision_free)
    assert res.collision_free or not d["polished"]  # a polished incumbent is exactly inside its regions


def test_warm_start_is_an_incumbent(small, chddp_small):
    r = chddp_small
    res = miqp.solve(small, SolveOptions(), time_limit=1.0,
                     miqp_options=miqp.MIQPOptions(regions=r.regions, warm_start=(r.us, r.modes), mip_gap=0.0))
    d = res.stages["miqp"].details
    assert d["warm_start"] == "used"
    assert res.cost <= r.cost * (1 + 1e-6)


# ------------------------------------------------------------------------------ solvers
def test_solver_choice_is_explicit_and_falls_back_to_scip(small, chddp_small, monkeypatch):
    names, skipped = miqp.choose_solver("auto")
    assert names[-1] == "scip"
    avail = miqp.available_solvers()
    assert all(avail[n] == "" for n in names) and len(skipped) == 3 - len(names)
    # pretend a licensed Mosek is present but refuses the model (as a size-limited licence does)
    monkeypatch.setattr(miqp, "available_solvers", lambda: dict(gurobi="not built", mosek="", scip=""))

    def refuse(*a, **k):
        raise RuntimeError("mosek refused or failed (licence expired)")

    monkeypatch.setattr(miqp, "_drake_solve", refuse)
    res = miqp.solve(small, SolveOptions(), time_limit=30,
                     miqp_options=miqp.MIQPOptions(solver="mosek", regions=chddp_small.regions, mip_gap=1e-2))
    d = res.stages["miqp"].details
    assert d["solver"] == "scip"
    assert any(f.startswith("mosek: ") and "licence expired" in f for f in d["solver_fallbacks"])
    assert res.success


def test_without_licences_scip_is_used():
    avail = miqp.available_solvers()
    names, skipped = miqp.choose_solver("auto")
    if any(avail[n] == "" for n in ("gurobi", "mosek")):
        pytest.skip("a licensed solver is present on this machine")
    assert names == ["scip"] and len(skipped) == 2


# ------------------------------------------------------------------------------ bad input
@pytest.mark.parametrize("kw, field", [(dict(formulation="perspective"), "formulation"),
                                       (dict(solver="cplex"), "solver"), (dict(horizon=0), "horizon"),
                                       (dict(mip_gap=2.0), "mip_gap"), (dict(time_limit=-1), "time_limit"),
                                       (dict(nominal="rrt"), "nominal"), (dict(regions=[1, 2]), "regions"),
                                       (dict(tangent_cuts=-1), "tangent_cuts")])
def test_bad_options_give_one_line_errors(kw, field):
    with pytest.raises(ValueError) as e:
        miqp.MIQPOptions(**kw)
    msg = str(e.value)
    assert msg.startswith(field) and "\n" not in msg


def test_bad_solve_arguments(small):
    with pytest.raises(ValueError, match="^time_limit") as e:
        miqp.solve(small, SolveOptions(), time_limit=-1.0)
    assert "\n" not in str(e.value)
    with pytest.raises(ValueError, match="^miqp_options"):
        miqp.solve(small, SolveOptions(), miqp_options=dict(formulation="bigm"))


def test_start_outside_every_region_is_a_one_line_error(small):
    with pytest.raises(ValueError, match="start lies in none of the regions") as e:
        miqp.solve(small, SolveOptions(), miqp_options=miqp.MIQPOptions(regions=_box_regions(1.0, 1.0, 1.4, 1.4)))
    assert "\n" not in str(e.value)


# ------------------------------------------------------------------------------ slow
@pytest.mark.slow
def test_nonlinear_system_is_linearised_and_both_costs_reported(tmp_path):
    p = parse_problem(dict(name="dubins_small", system="dubins_gears", dt=0.1, horizon=30,
                           workspace=[[0, 0], [4, 3]], start=[0.5, 1.5, 0.0], goal=[3.0, 1.5, 0.0],
                           obstacles=[[[1.6, 0.0], [2.0, 0.0], [2.0, 1.2], [1.6, 1.2]]]))
    res = miqp.solve(p, SolveOptions(cache_dir=str(tmp_path)), time_limit=60,
                     miqp_options=miqp.MIQPOptions(mip_gap=1e-2))
    d = res.stages["miqp"].details
    assert d["dynamics"].startswith("linearised")
    assert d["nominal"]
    assert math.isfinite(d["plan_cost"]) and math.isfinite(d["scored_cost"])
    assert d["scored_cost"] == pytest.approx(res.cost)


@pytest.mark.slow
def test_chddp_within_ten_percent_on_the_benchmark_problems():
    for name, p in miqp.benchmark_problems().items():
        for row in miqp.compare_with_chddp(p, ("bigm",), gap=1e-3, time_limit=300):
            if "bound" not in row or row["chddp_status"] != "solved":
                continue
            assert row["chddp_cost"] >= row["bound"] * (1 - 1e-5), row
            assert row["chddp_cost"] <= 1.10 * row["incumbent"], row
