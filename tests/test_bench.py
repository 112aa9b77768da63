"""Benchmarks: the obstacle-field generator, the interleaved timer, regions at scale, and the
speed / scaling / pipeline functions' outputs (no timing asserts: benchmarks print numbers)."""

import itertools

import numpy as np
import pytest
import shapely
from shapely import Polygon

from chddp_opt import bench


@pytest.mark.parametrize("n", [1, 20, 50])
def test_obstacle_field_places_n_squares_with_the_promised_gaps(n):
    p = bench.obstacle_field(3, n)
    again = bench.obstacle_field(3, n)
    assert [np.asarray(o).tolist() for o in p.obstacles] == [np.asarray(o).tolist() for o in again.obstacles]
    polys = [Polygon(o) for o in p.obstacles]
    assert len(polys) == n
    for q in polys:  # squares of side 0.8 (any rotation)
        edges = np.linalg.norm(np.diff(np.vstack([q.exterior.coords]), axis=0), axis=1)
        assert np.allclose(edges, 0.8, atol=1e-3) and q.area == pytest.approx(0.64, rel=1e-2)
    gaps = [a.distance(b) for a, b in itertools.combinations(polys, 2)]
    assert not gaps or min(gaps) >= 1.2 - 1e-3
    walls = shapely.box(0, 0, 20, 20).exterior
    assert min(q.distance(walls) for q in polys) >= 1.2 - 1e-3
    for xy in (p.start[:2], p.goal[:2]):
        assert min(q.distance(shapely.Point(*xy)) for q in polys) >= 1.7 - 1e-3
    other = bench.obstacle_field(4, n)
    assert not all(np.array_equal(a, b) for a, b in zip(other.obstacles, p.obstacles))  # seeded


def test_obstacle_field_refuses_what_does_not_fit():
    with pytest.raises(ValueError, match="n_obstacles"):
        bench.obstacle_field(0, 200)


def test_interleaved_runs_every_callable_equally_and_reports_min_and_median():
    calls = []
    stats = bench.interleaved({"a": lambda: calls.append("a") or 1, "b": lambda: calls.append("b") or 2}, 4)
    assert calls.count("a") == calls.count("b") == 5  # warm-up + 4
    assert calls[2:4] == ["a", "b"] and calls[4:6] == ["b", "a"]  # the order rotates
    for k, v in stats.items():
        assert len(v["times"]) == 4 and v["min"] <= v["median"]
    assert stats["a"]["out"] == 1 and stats["b"]["out"] == 2


def test_growth_exponent_recovers_a_power_law():
    n = np.array([5, 10, 20, 50])
    assert bench.growth_exponent(n, 0.01 * n ** 1.5) == pytest.approx(1.5)
    assert bench.growth_exponent(n, 3.0 * n * np.log(n)) == pytest.approx(1.3, abs=0.1)
    assert bench.growth_exponent([5], [1.0]) is None


def test_regions_in_clutter_are_collision_free_and_match_iris_on_every_piece(monkeypatch):
    """With more pieces than LOCAL_PIECES, IRIS sees the nearest pieces first: every region is
    still exactly clear of every obstacle, and the regions equal those of IRIS given all pieces."""
    from chddp_opt import regions as R

    p = bench.obstacle_field(1, 30)
    env = p.environment()
    pts = np.array([[1.5, 1.5], [5.0, 5.0], [10.0, 10.0], [15.0, 12.0]])
    fast = R.compute_regions(env, 0.0, seed_points=pts, max_regions=12)
    assert len(env.obstacles) > R.LOCAL_PIECES
    obstacles = shapely.union_all([Polygon(o) for o in p.obstacles])
    for A, b in zip(fast.A, fast.b):
        poly = R.region_polygon(A, b)
        assert poly.area > 0 and poly.intersection(obstacles).area == 0.0
        assert shapely.box(0, 0, 20, 20).covers(poly)
    monkeypatch.setattr(R, "LOCAL_PIECES", 10**6)
    full = R.compute_regions(env, 0.0, seed_points=pts, max_regions=12)
    assert len(full) == len(fast)
    for i in range(len(fast)):
        a, b = R.region_polygon(fast.A[i], fast.b[i]), R.region_polygon(full.A[i], full.b[i])
        assert a.symmetric_difference(b).area <= 1e-3 * b.area
    assert fast.coverage == pytest.approx(full.coverage, abs=1e-3)


def test_clip_box_matches_the_lp_polygon():
    """The half-plane clipping compute_regions uses gives the polygon of the LP-based helper."""
    from chddp_opt.regions import _clip_box, region_polygon

    rng = np.random.default_rng(2)
    for _ in range(20):
        k = int(rng.integers(3, 9))
        ang = rng.uniform(0, 2 * np.pi, k)
        A = np.column_stack([np.cos(ang), np.sin(ang)])
        b = rng.uniform(0.5, 3.0, k) + A @ np.array([5.0, 5.0])
        A_all = np.vstack([A, [[1, 0], [0, 1], [-1, 0], [0, -1]]])
        b_all = np.concatenate([b, [10, 10, 0, 0]])
        got, want = _clip_box(A, b, (0.0, 0.0, 10.0, 10.0)), region_polygon(A_all, b_all)
        assert got.symmetric_difference(want).area <= 1e-9 * max(want.area, 1.0)


def test_speed_rows_compare_like_with_like():
    pytest.importorskip("crocoddyl")
    rows = bench.speed(horizons=(60,), repeats=2)
    assert [r["tol"] for r in rows] == [1e-9, 5e-5]
    for r in rows:
        assert r["crocoddyl_threads"] == 1 and r["same_cost"] and r["ours_status"] == "converged"
        for k in ("ratio_per_iter", "ratio_total", "ratio_per_iter_median", "ratio_total_median"):
            assert r[k] > 0
        assert r["ours_total_ms_min"] <= r["ours_total_ms_median"]
        assert r["crocoddyl_iterations"] >= 2 and r["ours_iterations"] >= 2
    assert rows[0]["ours_cost"] == pytest.approx(rows[0]["crocoddyl_cost"], rel=1e-9)


def test_scaling_reports_rows_and_exponents():
    out = bench.scaling(obstacles=(3, 6), horizons=(), whole=False)
    rows = out["obstacles"]
    assert [r["obstacles"] for r in rows] == [3, 6]
    for r in rows:
        assert r["classes"] == 3 and r["n_regions"] >= 1 and r["seed_min_s"] > 0
    assert set(out["exponents"]["obstacles"]) == {"seed", "regions", "total", "seed_cpu", "regions_cpu"}


@pytest.mark.slow
def test_pipeline_bench_reports_cold_and_warm():
    rows = bench.pipeline([bench.shipped_problems()[0]], runs=1, cold_runs=1)
    (r,) = rows
    assert r["success"] and r["cost_spread"] <= 1e-9 * max(1.0, abs(r["cost"]))
    assert r["warm_min_s"] <= r["warm_median_s"] and r["cold_min_s"] > 0 and r["first_s"] > 0
    assert r["same_result"] and r["one_thread_median_s"] > 0  # threads change the time, not the plan


def test_timeline_traces_a_solve_on_two_threads():
    path = [p for p in bench.shipped_problems() if p.endswith("dubins_parking.yaml")][0]
    out = bench.timeline(path, workers=2)
    jobs = out["jobs"]
    assert out["problem"] == "dubins_parking" and np.isfinite(out["cost"])
    assert {j["thread"] for j in jobs} >= {"chddp-worker-0", "chddp-worker-1"}
    assert all(0 <= j["start_s"] <= j["end_s"] <= out["wall_s"] + 1e-3 for j in jobs)
    assert any(j["job"].startswith("stage1_portfolio") for j in jobs)
    assert [j["start_s"] for j in jobs] == sorted(j["start_s"] for j in jobs)
    assert 0 < out["utilisation"] <= 1.05  # CPU of two threads at most (and some slack for the clock)
    assert sum(out["busy_s"].values()) <= out["cpu_s"] + 1e-2


@pytest.mark.parametrize("name", ["box_pushing", "dubins_gears", "hybrid_integrator"])
def test_kernel_sizes_are_the_sizes_of_the_stage_models(name):
    """warm_up compiles the DDP kernels for kernel_sizes: they must be the (n, m) of the models
    the two stages solve with (a stale list compiles sizes no solve uses)."""
    from chddp_opt.stage1 import Stage1Options, relaxed_model
    from chddp_opt.stage2 import stage2_model
    from chddp_opt.systems import make_system

    s = make_system(name)
    used = {(md.n, md.m) for md in (relaxed_model(s, Stage1Options()), stage2_model(s, faces=8))}
    assert set(bench.kernel_sizes([name])) == used


def test_stage2_line_search_reruns_the_pipelines_stage2_inputs():
    """Stage 2 alone on what the pipeline gave it, per line-search variant: every accepted
    iteration made at least one rollout, the results pass the exact check, and the variants end
    at nearly the same objective (the line search changes the path, not the problem)."""
    maze = [p for p in bench.shipped_problems() if p.endswith("integrator_maze.yaml")]
    calls = bench.stage2_calls(maze)
    assert calls and all(name == "integrator_maze" for name, _, _ in calls)
    assert all(kw["deadline"] is None and "feasibility" in kw for _, _, kw in calls)  # by name, no clock
    variants = {k: bench.LINE_SEARCHES[k] for k in ("tassa", "adaptive+boundary")}
    rows = bench.stage2_line_search(variants=variants, repeats=1, calls=calls)
    assert [r["variant"] for r in rows] == list(variants)
    for r in rows:
        assert r["solves"] == len(calls) and r["collision_free"]
        assert r["trials"] >= r["accepted"] >= 1 and r["iterations"] >= r["accepted"]
        assert r["wall_min_s"] <= r["wall_median_s"] and len(r["objective"]) == len(calls)
    a, b = rows
    assert b["objective_sum"] == pytest.approx(a["objective_sum"], rel=1e-3)


@pytest.mark.slow
def test_cold_start_compiles_once_and_the_second_command_nothing():
    """Without the installed models the first solve compiles them and the second nothing;
    after make install's models (the shipped systems at the defaults) neither compiles."""
    path = [p for p in bench.shipped_problems() if p.endswith("integrator_maze.yaml")][0]
    out = bench.cold_start(path, models=False)
    assert set(out["install"]["sizes"]) == {f"{n}x{m}" for n, m in bench.kernel_sizes()}
    fresh, warm = out["fresh"], out["warm_caches"]
    assert fresh["success"] and warm["success"] and warm["cost"] == pytest.approx(fresh["cost"], rel=1e-12)
    assert fresh["libraries"] >= 1 and fresh["compile_s"] > 0
    assert warm["libraries"] == 0 and warm["compile_s"] == 0
    installed = bench.cold_start(path)
    assert set(installed["install"]["models"]) == {"box_pushing", "dubins_gears", "hybrid_integrator"}
    assert installed["fresh"]["libraries"] == 0 and installed["fresh"]["cost"] == pytest.approx(fresh["cost"], rel=1e-12)


def test_pruning_study_finds_the_same_plan_and_the_ratio_that_makes_pruning_safe():
    """box_homotopy: its costliest stage-2 run is pruned with the plan unchanged, and every run
    that reached the goal after its first barrier run ended above half of that objective (what
    makes a ratio of 2 safe)."""
    from chddp_opt.problem import load_problem

    path = bench.shipped_problems()[[p.endswith("box_homotopy.yaml") for p in bench.shipped_problems()].index(True)]
    out = bench.pruning_study([("box_homotopy", load_problem(path))])
    (row,) = out["rows"]
    assert row["same_plan"] and row["pruned"] >= 1 and row["candidates"] >= 3
    assert len(out["ratios"]) >= 3 and min(out["ratios"]) > 0.5


def test_option_study_counts_the_work_a_variant_saves_and_sees_its_plan_move():
    """dubins_parking: the defaults again give the same plan and the same counts; two barrier
    runs at most (instead of 8) give fewer stage-2 iterations and trials, and a plan that moved
    (its cost change is what the rows' costs say)."""
    from dataclasses import replace

    from chddp_opt.pipeline import SolveOptions
    from chddp_opt.problem import load_problem

    path = next(p for p in bench.shipped_problems() if p.endswith("dubins_parking.yaml"))
    base = SolveOptions()
    rows = bench.option_study({"again": base, "two runs": replace(base, stage2=replace(base.stage2, max_outer=2))},
                              [("dubins_parking", load_problem(path))])
    default, again, short = rows
    assert [r["variant"] for r in rows] == ["default", "again", "two runs"]
    assert default["same_plan"] and again["same_plan"] and again["cost_change"] == 0.0
    keys = ("stage1_iterations", "stage1_trials", "stage2_iterations", "stage2_trials")
    assert all(again[k] == default[k] > 0 for k in keys)
    assert default["stage1_trials"] >= default["stage1_iterations"]
    assert short["stage2_iterations"] < default["stage2_iterations"] and short["stage2_trials"] < default["stage2_trials"]
    assert not short["same_plan"]
    assert short["cost_change"] == pytest.approx(short["cost"] / default["cost"] - 1)


def test_a_warm_up_in_processes_leaves_every_size_in_the_cache(tmp_path):
    """``warm_up(processes=2)`` compiles the sizes in two child processes at once, which leave
    them in numba's cache: the process's own pass then only loads them (cache hits, no misses)
    for every backward-pass size and the seeds' and stage 2's kernels, and reports each size."""
    import json
    import os
    import subprocess
    import sys

    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path / "numba"))
    systems = ("unicycle", "box_pushing")  # sizes 3x2 and 7x6
    code = ("import json; from chddp_opt import bench, ddp, seeds, stage2; "
            f"got = bench.warm_up({systems!r}, processes=2); "
            "k = [ddp._backward, seeds._maybe_tangent, stage2._segment_slack]; "
            "print(json.dumps([sorted(got), [[len(f.stats.cache_hits), len(f.stats.cache_misses)] for f in k]]))")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    sizes, stats = json.loads(out.stdout.strip().splitlines()[-1])
    assert sizes == ["3x2", "7x6"] and stats == [[2, 0], [1, 0], [1, 0]]


def test_plan_fingerprints_are_the_same_on_any_thread_count_and_tell_plans_apart():
    """integrator_maze on one and on two threads: the same digest (the pipeline's runs are pure,
    so the plan is the same to the bit); a problem with another goal: another digest."""
    from dataclasses import replace

    from chddp_opt.problem import load_problem

    maze = load_problem(next(p for p in bench.shipped_problems() if p.endswith("integrator_maze.yaml")))
    moved = replace(maze, goal=np.asarray(maze.goal, float) + 0.05)
    one = bench.plan_fingerprints([("maze", maze), ("moved", moved)], workers=1)
    two = bench.plan_fingerprints([("maze", maze)], workers=2)
    assert one["maze"]["success"] and one["maze"] == two["maze"]
    assert one["moved"]["digest"] != one["maze"]["digest"] and len(one["maze"]["digest"]) == 40
