"""The whole CHDDP pipeline, ``solve(problem) -> Result`` (SPEC 2), checked against independent truth.

Every claim the result makes (collision free, goal reached, controls feasible, trajectory = rollout
of the controls, cost = original objective) is recomputed here with ``system.rollout``, the exact
collision check ``check_trajectory``, the control bounds and ``objective.evaluate``.
"""

from __future__ import annotations

import threading
from pathlib import Path

import numpy as np
import pytest

from chddp_opt import stage2 as stage2_mod
from chddp_opt.environment import check_trajectory, place_footprint
from chddp_opt.objective import evaluate
from chddp_opt.pipeline import SolveOptions, solve
from chddp_opt.problem import Problem, load_problem, random_problem
from chddp_opt.stage2 import Stage2Options

PROBLEMS = Path(__file__).resolve().parents[1] / "problems"
SHIPPED = sorted(PROBLEMS.glob("*.yaml"))
BOX = [p for p in SHIPPED if load_problem(p).system == "box_pushing"]


# ------------------------------------------------------------------------------------------
# fixtures: one IRIS cache and one solve per shipped problem for the whole module
# ------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def iris_cache(tmp_path_factory) -> str:
    return str(tmp_path_factory.mktemp("iris_cache"))


@pytest.fixture(scope="module")
def solved(iris_cache):
    """``solved(path, region_test="vertices") -> (problem, result)``, each solved once."""
    cache: dict = {}

    def get(path: Path, region_test: str = "vertices"):
        key = (Path(path).stem, region_test)
        if key not in cache:
            problem = load_problem(path)
            opts = SolveOptions(cache_dir=iris_cache, stage2=Stage2Options(region_test=region_test))
            cache[key] = problem, solve(problem, opts)
        return cache[key]

    return get


# ------------------------------------------------------------------------------------------
# independent checks
# ------------------------------------------------------------------------------------------

def _goal_error(system, x: np.ndarray, goal: np.ndarray) -> np.ndarray:
    e = np.abs(np.asarray(x, float) - goal)
    for i in system.angle_indices:
        e[i] = abs((x[i] - goal[i] + np.pi) % (2 * np.pi) - np.pi)
    return e


def _check_solution(problem: Problem, result) -> None:
    """Assert that ``result`` is a true solution of ``problem``, recomputing everything."""
    system = problem.make_system()
    xs, us, modes = np.asarray(result.xs), np.asarray(result.us), np.asarray(result.modes)
    assert result.success, f"{problem.name}: {result.status} ({result.reason})"
    T = len(us)
    assert xs.shape == (T + 1, system.n) and modes.shape == (T,) and T == result.horizon
    if problem.horizon is not None:
        assert T == problem.horizon

    # the trajectory is the rollout of the controls under the modes
    np.testing.assert_allclose(xs[0], problem.start, atol=1e-12)
    np.testing.assert_allclose(system.rollout(problem.start, us, modes), xs, atol=1e-8)

    # exact collision check, recomputed
    rep = check_trajectory(problem.environment(), system.footprint, system.config(xs))
    assert rep.collision_free, f"{problem.name}: collides at pose {rep.first_collision}"
    assert result.collision_free
    assert result.min_clearance == pytest.approx(rep.min_clearance, abs=1e-9)

    # goal within tolerance, recomputed
    err = _goal_error(system, xs[-1], problem.goal)
    assert np.all(err <= problem.goal_tolerance + 1e-9), f"{problem.name}: goal error {err}"
    assert result.reached_goal
    np.testing.assert_allclose(result.goal_error, err, atol=1e-9)

    # modes valid, controls inside their mode's box
    assert np.issubdtype(modes.dtype, np.integer) or np.all(modes == np.round(modes))
    assert np.all((modes >= 0) & (modes < system.n_modes))
    assert np.all(us >= system.lower[modes.astype(int)] - 1e-9), f"{problem.name}: control below bound"
    assert np.all(us <= system.upper[modes.astype(int)] + 1e-9), f"{problem.name}: control above bound"
    assert result.mode_switches == int(np.count_nonzero(np.diff(modes)))

    # the reported cost is the original objective of these controls
    cost, terms = evaluate(system, problem.start, problem.goal, problem.goal_tolerance, us, modes)
    assert result.cost == pytest.approx(cost, rel=1e-9, abs=1e-9)
    assert set(result.cost_terms) == set(terms) | {"switching"}
    # the switching term: the problem's cost per switch, else the system's (per pair of modes)
    C = system.switch_costs if problem.mode_switch_cost is None else np.full((system.n_modes,) * 2,
                                                                              problem.mode_switch_cost)
    expected = sum(C[a, b] for a, b in zip(modes[:-1], modes[1:]) if a != b)
    assert result.cost_terms["switching"] == pytest.approx(expected)


# ------------------------------------------------------------------------------------------
# (a) every shipped problem is solved
# ------------------------------------------------------------------------------------------

@pytest.mark.parametrize("path", SHIPPED, ids=[p.stem for p in SHIPPED])
def test_shipped_problem_solved(solved, path):
    problem, result = solved(path)
    _check_solution(problem, result)
    # the chosen trajectory is the successful candidate with the lowest objective + switching
    ok = [c for c in result.candidates if c.success]
    total = lambda c: c.cost + c.cost_terms["switching"]
    assert ok and result.cost + result.cost_terms["switching"] == pytest.approx(min(map(total, ok)), rel=1e-12)
    # every candidate's own claims hold too (the exact check of its trajectory)
    system = problem.make_system()
    for c in result.candidates:
        rep = check_trajectory(problem.environment(), system.footprint, system.config(c.xs))
        assert c.collision.collision_free == rep.collision_free


# ------------------------------------------------------------------------------------------
# (b) stage 2: never worse than its start, every accepted iterate collision free
# ------------------------------------------------------------------------------------------

STAGE2_PROBLEMS = [PROBLEMS / "box_easy.yaml", PROBLEMS / "box_medium.yaml"]


@pytest.fixture(scope="module")
def stage2_records(iris_cache):
    """Solve with the stage-2 entry point and the DDP's accept hook spied on: every stage-2 run
    (inputs and Stage2Result) and every accepted line-search trial (xs, ws, modes) are recorded:
    {name: (problem, result, runs, accepted)}."""
    out = {}
    real_steps, real_ddp = stage2_mod._stage2_steps, stage2_mod.solve_ddp
    for path in STAGE2_PROBLEMS:
        runs, accepted, current = [], [], threading.local()  # stage-2 runs go on several threads

        def stage2_spy(system, x0, goal, tol, modes, *args, **kwargs):
            # every stage-2 solve is this generator, resumed a barrier run at a time (a paused
            # run can go on in another thread: the modes are set at every resumption)
            steps, message = real_steps(system, x0, goal, tol, modes, *args, **kwargs), None
            while True:
                current.modes = np.array(modes)
                try:
                    out = steps.send(message)
                except StopIteration as end:
                    runs.append(dict(modes=np.array(modes), result=end.value))
                    return end.value
                message = yield out

        def ddp_spy(ocp, ws_init, options=None, accept=None):
            if accept is None:  # restoration runs are not stage-2 iterates
                return real_ddp(ocp, ws_init, options)

            def accept_spy(xs, ws):
                ok = accept(xs, ws)
                if ok:
                    accepted.append((np.array(xs), np.array(ws), current.modes))
                return ok

            return real_ddp(ocp, ws_init, options, accept=accept_spy)

        mp = pytest.MonkeyPatch()
        mp.setattr(stage2_mod, "_stage2_steps", stage2_spy)
        mp.setattr(stage2_mod, "solve_ddp", ddp_spy)
        try:
            problem = load_problem(path)
            result = solve(problem, SolveOptions(cache_dir=iris_cache))
        finally:
            mp.undo()
        out[path.stem] = problem, result, runs, accepted
    return out


@pytest.mark.parametrize("name", [p.stem for p in STAGE2_PROBLEMS])
def test_stage2_never_increases_objective(stage2_records, name):
    problem, result, runs, _ = stage2_records[name]
    system = problem.make_system()
    ran = [r for r in runs if r["result"].ddp is not None]
    assert len(ran) >= len(result.candidates), f"{name}: stage 2 ran on too few candidates"
    args = (system, problem.start, problem.goal, problem.goal_tolerance)
    env = problem.environment()
    clearance = Stage2Options().clearance_for(system)
    clear = lambda xs: check_trajectory(env, system.footprint, system.config(xs)).min_clearance
    for r in ran:
        s2 = r["result"]
        j0, _ = evaluate(*args, s2.start_us, r["modes"])
        j1, _ = evaluate(*args, s2.ddp.ws, r["modes"])
        xs0 = system.rollout(problem.start, s2.start_us, r["modes"])
        if clear(xs0) >= clearance:  # a start that already keeps the clearance is never made worse
            assert j1 <= j0 + 1e-9 * max(1.0, abs(j0)), f"{name}: stage 2 raised the objective {j0} -> {j1}"
        else:  # else the objective may rise by what keeping the clearance costs
            assert clear(s2.ddp.xs) >= clearance - 1e-6, f"{name}: the clearance was not reached"
        # the returned trajectory is the start or one of the accepted, checked iterates
        assert any(np.allclose(s2.ddp.xs, x, atol=1e-12) for x in s2.iterates)
    for c in result.candidates:
        if c.origin == "stage 2":
            assert c.cost == pytest.approx(evaluate(*args, c.stage2.ddp.ws, c.modes)[0], rel=1e-12)
        else:  # the pipeline kept the stage-1 trajectory: only when it is cheaper and valid
            assert c.success


@pytest.mark.parametrize("name", [p.stem for p in STAGE2_PROBLEMS])
def test_stage2_iterates_collision_free(stage2_records, name):
    problem, result, runs, accepted = stage2_records[name]
    system = problem.make_system()
    env = problem.environment()
    n_checked = 0
    for r in runs:
        s2 = r["result"]
        if s2.ddp is None:
            assert s2.iterates == ()
            continue
        np.testing.assert_allclose(s2.iterates[0][0], problem.start, atol=1e-12)
        for k, xs in enumerate(s2.iterates):
            rep = check_trajectory(env, system.footprint, system.config(xs))
            assert rep.collision_free, f"{name}: stage-2 iterate {k} collides at pose {rep.first_collision}"
            n_checked += 1
    # every accepted trial is a true rollout of its controls (and collision free, checked above
    # through the iterates, which are exactly the accepted trials)
    assert len(accepted) >= 2 and n_checked >= len(accepted)
    for xs, ws, modes in accepted[::5]:
        np.testing.assert_allclose(system.rollout(problem.start, ws, modes), xs, atol=1e-8)


# ------------------------------------------------------------------------------------------
# (c) seeded random problems, (d) determinism
# ------------------------------------------------------------------------------------------

@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_random_problem_solved(iris_cache, seed):
    problem = random_problem(seed, "box_pushing", horizon=260)
    assert len(problem.obstacles) >= 3
    result = solve(problem, SolveOptions(cache_dir=iris_cache))
    _check_solution(problem, result)


@pytest.mark.parametrize("system, seed", [("dubins_gears", 0), ("dubins_gears", 2), ("hybrid_integrator", 1)])
def test_random_problem_other_systems_solved(iris_cache, system, seed):
    """Horizon chosen by the pipeline (these dubins seeds are solved by the multi-start)."""
    problem = random_problem(seed, system)
    result = solve(problem, SolveOptions(cache_dir=iris_cache))
    _check_solution(problem, result)


def test_same_seed_same_result():
    """Two independent runs (no IRIS cache, so regions are recomputed) agree exactly."""
    assert random_problem(5) == random_problem(5)
    problem = load_problem(PROBLEMS / "box_easy.yaml")
    a = solve(problem, SolveOptions(seed=0, cache_dir=None))
    b = solve(problem, SolveOptions(seed=0, cache_dir=None))
    assert a.success and b.success
    assert a.cost == b.cost
    np.testing.assert_array_equal(a.us, b.us)
    np.testing.assert_array_equal(a.modes, b.modes)
    assert len(a.regions) == len(b.regions)
    for (A1, b1), (A2, b2) in zip(zip(a.regions.A, a.regions.b), zip(b.regions.A, b.regions.b)):
        np.testing.assert_array_equal(A1, A2)
        np.testing.assert_array_equal(b1, b2)


# ------------------------------------------------------------------------------------------
# (e) vertex region test vs circle test
# ------------------------------------------------------------------------------------------

def test_vertex_test_accepts_all_that_circle_test_accepts(solved, record_property, capsys):
    rows = []
    less_conservative = 0
    for path in BOX:
        for test in ("vertices", "circle"):
            problem, result = solved(path, test)
            system = problem.make_system()
            trajs = [(c.regions, c.xs) for c in result.candidates]
            trajs += [(c.regions, x) for c in result.candidates for x in c.stage2_iterates]
            n_circle = n_vertex = n_knots = 0
            for regions, xs in trajs:
                poses = system.config(xs)
                circ = regions.disc_membership(poses[:, :2], system.circumradius).any(axis=1)
                vert = regions.vertex_membership(place_footprint(system.footprint, poses)).any(axis=1)
                bad = np.flatnonzero(circ & ~vert)
                assert bad.size == 0, f"{problem.name}: circle test accepts knots {bad[:5]} the vertex test rejects"
                # a trajectory the circle test accepts is accepted by the vertex test
                if circ.all():
                    assert vert.all()
                n_circle, n_vertex, n_knots = n_circle + circ.sum(), n_vertex + vert.sum(), n_knots + len(xs)
                less_conservative += int(np.sum(vert & ~circ))
            if test == "circle" and result.success:
                rep = check_trajectory(problem.environment(), system.footprint, system.config(result.xs))
                assert rep.collision_free, f"{problem.name} (circle test): solution collides"
            rows.append((problem.name, test, result.status.value, result.cost, int(n_vertex), int(n_circle), n_knots))
    # the vertex test is strictly less conservative somewhere on the shipped box problems
    assert less_conservative > 0
    with capsys.disabled():
        print("\nregion test comparison (problem, test used in stage 2, status, cost, knots in "
              "regions by vertex test / by circle test / total):")
        for r in rows:
            print(f"  {r[0]:<16} {r[1]:<9} {r[2]:<17} {r[3]:10.4f} {r[4]:6d} {r[5]:6d} {r[6]:6d}")
    record_property("region_test_comparison", rows)


# ------------------------------------------------------------------------------------------
# the pipeline keeps the best solution it had in hand
# ------------------------------------------------------------------------------------------

@pytest.mark.parametrize("path", BOX, ids=[p.stem for p in BOX])
def test_result_not_worse_than_a_feasible_stage1_trajectory(solved, path):
    problem, result = solved(path)
    system = problem.make_system()
    env = problem.environment()
    feasible = []
    for c in result.candidates:
        xs1 = system.rollout(problem.start, c.stage1.us, c.stage1.modes)
        ok = check_trajectory(env, system.footprint, system.config(xs1)).collision_free
        ok = ok and np.all(_goal_error(system, xs1[-1], problem.goal) <= problem.goal_tolerance + 1e-9)
        if ok:
            j, _ = evaluate(system, problem.start, problem.goal, problem.goal_tolerance, c.stage1.us,
                            c.stage1.modes)
            feasible.append(j)
    if not feasible:
        pytest.skip("no stage-1 trajectory is feasible on its own")
    assert result.cost <= min(feasible) + 1e-9, (
        f"{problem.name}: returned cost {result.cost:.4f} > feasible stage-1 cost {min(feasible):.4f}")


# ------------------------------------------------------------------------------------------
# (f) candidates are independent, stage status is reported
# ------------------------------------------------------------------------------------------

def test_candidates_solved_in_reverse_order_give_the_same_results(iris_cache):
    """Every candidate starts from the same immutable context: the order does not matter, even
    where a candidate adds separating regions to its own copy of the region set."""
    from chddp_opt.pipeline import Context, solve_candidate
    from chddp_opt.regions import compute_regions
    from chddp_opt.seeds import homotopy_paths

    problem = load_problem(PROBLEMS / "box_easy.yaml")
    options = SolveOptions(cache_dir=iris_cache, stage2=Stage2Options(regions="iris"))
    system, env = problem.make_system(), problem.environment()
    seeds = homotopy_paths(env, problem.start[:2], problem.goal[:2], system.circumradius + 0.15, k=3)
    assert len(seeds) == 3
    regions = compute_regions(env, 0.0, seed_points=np.vstack([s.points for s in seeds]), seed=0)
    ctx = Context(problem, system, env, regions, options)
    forward = [solve_candidate(ctx, sp, problem.horizon)[0] for sp in seeds]
    backward = [solve_candidate(ctx, sp, problem.horizon)[0] for sp in reversed(seeds)][::-1]
    assert any(len(c.regions) > len(regions) for c in forward)  # some candidate patched its regions
    assert len(ctx.regions) == len(regions)  # ... without touching the shared set
    for a, b in zip(forward, backward):
        assert a.origin == b.origin and a.note == b.note and a.cost == b.cost
        np.testing.assert_array_equal(a.us, b.us)
        np.testing.assert_array_equal(a.modes, b.modes)
        assert len(a.regions) == len(b.regions)


def test_iteration_limit_is_reported_not_hidden(iris_cache, tmp_path):
    """A stage-2 DDP cut at 2 iterations says so in the result and in result.json."""
    import json

    from chddp_opt.cli import write_json_atomic
    from chddp_opt.ddp import DDPOptions
    from chddp_opt.stage1 import Stage1Options

    problem = load_problem(PROBLEMS / "box_corridor.yaml")
    opts = SolveOptions(cache_dir=iris_cache, homotopy_classes=1, multi_start=False,
                        stage1=Stage1Options(ddp=DDPOptions(max_iter=3)),
                        stage2=Stage2Options(ddp=DDPOptions(max_iter=2)))
    result = solve(problem, opts)
    st2 = result.stages["stage2"]
    assert st2.status.value == "max_iterations"
    assert st2.details["runs"] >= 1 and all(s == "max_iterations" for s in st2.details["run_status"])
    assert st2.iterations <= 2 * st2.details["runs"]
    assert "iteration limit" in st2.reason
    inner = result.stages["stage1"].details["inner"]
    assert inner.get("max_iterations", 0) >= 1  # inner stage-1 solves hit their limit too
    write_json_atomic(tmp_path / "result.json", result.to_json())
    rec = json.loads((tmp_path / "result.json").read_text())
    assert rec["stages"]["stage2"]["status"] == "max_iterations"
    assert rec["stages"]["stage1"]["one_hot"] in (True, False)
    assert rec["stages"]["stage1"]["status"] in ("max_iterations", "not_one_hot")
    assert rec["iterations"]["stage2"] == st2.iterations


def test_the_portfolio_merges_only_runs_headed_for_the_same_sequence(monkeypatch):
    """integrator_maze: the single-mode starts of its 8 modes end their first sparsity round
    within 1e-3 of the uniform start's, so they go no further; the portfolio's distinct mode
    sequences, their objectives and the starts they are credited to are those of every run
    solved to its end."""
    from chddp_opt import pipeline
    from chddp_opt.seeds import homotopy_paths

    problem = load_problem(PROBLEMS / "integrator_maze.yaml")
    system, env = problem.make_system(), problem.environment()
    seed = homotopy_paths(env, problem.start[:2], problem.goal[:2], system.circumradius + 0.15, k=1)[0]
    continued = []
    real = pipeline.Stage1Run.advance

    def spy(self, rounds=None, deadline=None):
        if rounds is None:
            continued.append(self)
        return real(self, rounds, deadline)

    monkeypatch.setattr(pipeline.Stage1Run, "advance", spy)
    out = {}
    for tol in (0.0, 1e-2):
        continued.clear()
        ctx = pipeline.Context(problem, system, env, None, SolveOptions(merge_tol=tol, workers=1))
        _, entries = pipeline.stage1_portfolio(ctx, seed, problem.horizon)
        out[tol] = (len(continued), [(e.objective, e.switches, e.result.modes.tolist(), e.start) for e in entries])
    assert len(pipeline.portfolio_starts(ctx)) == 19
    assert out[0.0][0] == 19 and out[1e-2][0] <= 4, (out[0.0][0], out[1e-2][0])  # 3 here
    assert out[1e-2][1] == out[0.0][1]


def test_a_stage2_run_advanced_run_by_run_is_the_run_solved_at_once(iris_cache):
    """Stage2Run, one barrier run at a time, gives solve_stage2's bits; stopped after its first
    run it returns that run's trajectory as ``pruned``, having spent fewer iterations."""
    from chddp_opt.bench import stage2_calls
    from chddp_opt.result import StageStatus
    from chddp_opt.stage2 import Stage2Run, solve_stage2

    kwargs = stage2_calls([PROBLEMS / "box_easy.yaml"], SolveOptions(cache_dir=iris_cache))[0][2]
    whole = solve_stage2(**kwargs)
    run, counted = Stage2Run(**kwargs), []
    while not run.finished:
        counted.append(run.advance(1).runs)
    stepped = run.result()
    np.testing.assert_array_equal(stepped.ddp.ws, whole.ddp.ws)
    assert (stepped.record.status, stepped.record.iterations) == (whole.record.status, whole.record.iterations)
    assert counted[:-1] == list(range(1, whole.record.details["runs"]))  # the last advance ends it
    assert whole.record.details["runs"] >= 3

    first = Stage2Run(**kwargs).advance(1)
    objective, xs = first.objective, first.xs
    first.stop("a test stops it")
    cut = first.result()
    assert (cut.record.status, cut.record.reason, cut.record.details["runs"]) == (StageStatus.PRUNED, "a test stops it", 1)
    assert cut.ddp.cost_terms["control"] + cut.ddp.cost_terms["goal"] == objective
    np.testing.assert_array_equal(cut.ddp.xs, xs)
    assert cut.record.iterations < whole.record.iterations


def test_pruning_ends_only_stage2_runs_that_could_not_have_won(solved, iris_cache):
    """box_homotopy: its costliest stage-2 run is pruned after its first barrier run. Solved
    again with pruning off, every plan but that one is the same to the bit, the returned plan
    too; that run, taken to its end, still costs over the winner (objective and with switching)
    and took more iterations; pruned, its trajectory is still valid."""
    from chddp_opt.evaluation import switching
    from chddp_opt.pipeline import Context
    from chddp_opt.result import StageStatus

    path = PROBLEMS / "box_homotopy.yaml"
    problem, pruned = solved(path)
    full = solve(problem, SolveOptions(cache_dir=iris_cache, prune_ratio=None))
    assert repr(pruned.cost) == repr(full.cost)
    np.testing.assert_array_equal(pruned.us, full.us)
    np.testing.assert_array_equal(pruned.modes, full.modes)
    assert len(pruned.candidates) == len(full.candidates)
    ctx = Context(problem, problem.make_system(), problem.environment(), None, SolveOptions())
    total = lambda c: c.cost + switching(ctx.switch_cost, c.modes)
    winner = min(total(c) for c in full.candidates if c.success)
    cut = 0
    for a, b in zip(pruned.candidates, full.candidates):
        np.testing.assert_array_equal(a.modes, b.modes)
        if a.stage2.record.status is StageStatus.PRUNED:
            cut += 1
            assert a.success and a.collision.collision_free
            assert b.cost > winner and total(b) > winner, (b.cost, total(b), winner)
            assert a.stage2.record.iterations < b.stage2.record.iterations
        else:
            assert repr(a.cost) == repr(b.cost)
    assert cut >= 1


def test_stage2_segment_slack_kernel_gives_numpys_bits():
    """The numba kernel of stage 2's region slack against the numpy formula it replaced, on
    random regions and footprints (NaN and inf included): equal to the bit."""
    from chddp_opt.stage2 import _segment_slack

    def numpy_slack(A, b, verts):
        A0, A1 = A[:, None, :, 0], A[:, None, :, 1]

        def least(v):
            return np.min(b[:, None, :] - (A0 * v[:, :, None, 0] + A1 * v[:, :, None, 1]), axis=(1, 2))

        return np.minimum(least(verts[:-1]), least(verts[1:]))

    rng = np.random.default_rng(0)
    for trial in range(200):
        T, F, k = rng.integers(1, 40), rng.integers(1, 20), rng.integers(1, 6)
        A = rng.normal(size=(T, F, 2)) * 10 ** rng.uniform(-3, 3)
        b = rng.normal(size=(T, F))
        verts = rng.normal(size=(T + 1, k, 2)) * 10 ** rng.uniform(-2, 2)
        if trial % 10 == 0:
            verts[rng.integers(T + 1), rng.integers(k), 0] = np.nan
        if trial % 15 == 0:
            A[rng.integers(T), rng.integers(F), 1] = np.inf
        out = np.empty(T)
        _segment_slack(A, b, verts, out)
        np.testing.assert_array_equal(out, numpy_slack(A, b, verts))


def test_stage2_implied_free_kernel_answers_as_the_numpy_test():
    """The line search's implied-free test as one kernel against its numpy definition (the
    footprints placed, the least slack per segment, the rotation sagitta), on random regions,
    free masks and trajectories near the threshold, with and without orientation or footprint
    (NaN included): the same answer every time, and both answers occur."""
    from chddp_opt.environment import place_footprint
    from chddp_opt.stage2 import _implied_free, _segment_slack

    def numpy_test(A, b, free, xs, fp, ix, iy, ith, radius):
        th = np.zeros(len(xs)) if ith < 0 else xs[:, ith]
        verts = place_footprint(fp, np.column_stack([xs[:, ix], xs[:, iy], th]))
        slack = np.empty(len(b))
        _segment_slack(A, b, np.ascontiguousarray(verts), slack)
        sag = np.zeros(len(b)) if ith < 0 else \
            radius * (1 - np.cos(np.abs((np.diff(xs[:, ith]) + np.pi) % (2 * np.pi) - np.pi) / 2))
        return bool(np.all(free & (slack >= sag + 1e-12)))

    rng = np.random.default_rng(1)
    seen = set()
    for trial in range(600):
        T, F, n = int(rng.integers(1, 30)), int(rng.integers(1, 9)), int(rng.integers(3, 6))
        point = trial % 4 == 0
        fp = None if point else rng.normal(size=(int(rng.integers(1, 5)), 2)) * 0.3
        ix, iy, ith = 0, 1, (-1 if trial % 3 == 0 else 2)
        radius = 0.0 if fp is None else float(np.max(np.linalg.norm(fp, axis=1)))
        xs = np.cumsum(rng.normal(size=(T + 1, n)) * 0.05, axis=0)
        A = rng.normal(size=(T, F, 2))
        A /= np.linalg.norm(A, axis=2, keepdims=True)
        b = rng.uniform(0.0, 2.0, size=(T, F)) * 10 ** rng.uniform(-1, 0.5)
        free = rng.random(T) > (0.02 if trial % 2 else 0.0)
        if trial % 25 == 0:
            xs[rng.integers(T + 1), rng.integers(n)] = np.nan
        body = np.zeros((1, 2)) if fp is None else fp
        got = _implied_free(A, b, free, xs, body, ix, iy, ith, radius)
        assert got == numpy_test(A, b, free, xs, fp, ix, iy, ith, radius), trial
        seen.add(got)
    assert seen == {True, False}


@pytest.mark.parametrize("name", ["box_pushing", "dubins_gears", "hybrid_integrator"])
def test_stage2_max_step_is_the_first_order_boundary_of_the_region_slacks(name):
    """Stage 2's line-search bound (``RegionSlack.max_step``, one kernel with the slacks' exact
    rates) against central differences of the slacks themselves along dx: on random regions
    (padding rows included), states and directions, tau times the least s / -ds over the slacks
    that are positive and shrinking, at most 1 (a footprint, a point; with and without
    orientation)."""
    from chddp_opt.stage2 import RegionSlack
    from chddp_opt.systems import make_system

    system = make_system(name)
    rng = np.random.default_rng(2)
    bounded = 0
    for trial in range(40):
        T, F, n = int(rng.integers(1, 25)), int(rng.integers(1, 7)), system.n
        rows = []
        for _ in range(2):
            A = rng.normal(size=(T + 1, F, 2))
            A /= np.linalg.norm(A, axis=2, keepdims=True)
            b = rng.uniform(0.5, 3.0, size=(T + 1, F))
            pad = rng.random((T + 1, F)) < 0.3
            A[pad], b[pad] = 0.0, 1.0
            rows.append(np.hstack([A.reshape(T + 1, 2 * F), b]))
        slack = RegionSlack(system, rows[0], rows[1], F)
        xs = rng.normal(size=(T + 1, n)) * 0.3
        dx = rng.normal(size=(T + 1, n)) * 10 ** rng.uniform(-1, 1)
        tau = 0.995 if trial % 2 else 1.5
        h = 1e-6
        s0 = slack(xs)
        ds = (slack(xs + h * dx) - slack(xs - h * dx)) / (2 * h)
        shrinking = (s0 > 0) & (ds < 0)
        want = min(1.0, tau * np.min(s0[shrinking] / -ds[shrinking])) if shrinking.any() else 1.0
        got = slack.max_step(xs, dx, tau)
        assert got == pytest.approx(want, rel=1e-6), trial
        bounded += got < 1.0
    assert 5 < bounded < 40  # both cases occur
