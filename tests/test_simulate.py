"""Closed-loop evaluation (chddp_opt.simulate, ``chddp simulate``): the plant, the policy, the
statistics, collision-aware gains and the command's bad inputs.

One small box problem (one obstacle, T = 90) is solved once per module; everything else is
numpy rollouts of its plan, so the module runs in a few seconds after that solve.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

import chddp_opt
from chddp_opt import simulate as S
from chddp_opt.cli import main, write_json_atomic
from chddp_opt.environment import check_trajectory
from chddp_opt.problem import parse_problem, save_problem
from chddp_opt.systems import make_system

SMALL = dict(name="small_box", system="box_pushing", workspace=[[0, 0], [5, 4]], start=[1.0, 1.0, 0.0],
             goal=[4.0, 2.6, 0.8], horizon=90,
             obstacles=[[[2.0, 2.2], [2.8, 2.2], [2.8, 3.4], [2.0, 3.4]]])


@pytest.fixture(scope="module")
def small():
    problem = parse_problem(SMALL)
    result = chddp_opt.solve(problem)
    assert result.success and result.K is not None
    return problem, result


@pytest.fixture()
def written(small, tmp_path):
    """result.json and its problem file side by side in a fresh folder."""
    problem, result = small
    write_json_atomic(tmp_path / "result.json", result.to_json())
    save_problem(problem, tmp_path / "small_box.yaml")
    return tmp_path / "result.json"


def _cli(argv, capsys) -> tuple[int, str, str]:
    try:
        rc = main([str(a) for a in argv])
    except SystemExit as e:  # argparse
        rc = e.code if isinstance(e.code, int) else 1
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


# ------------------------------------------------------------------------------------------
# the plant equals the model without mismatch, and differs with it
# ------------------------------------------------------------------------------------------

def _random_inputs(system, N: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    X = np.column_stack([rng.uniform(0, 5, N), rng.uniform(0, 5, N), rng.uniform(-np.pi, np.pi, N)])
    U = rng.uniform(system.lower[0], system.upper[0], (N, system.m))
    modes = rng.integers(0, system.n_modes, N)
    return X, U, modes


@pytest.mark.parametrize("name, params", [("box_pushing", {"width": 0.4, "length": 0.7}),
                                          ("dubins_gears", {}), ("hybrid_integrator", {})])
def test_plant_without_mismatch_is_the_model(name, params):
    problem = parse_problem(dict(system=name, system_params=params, workspace=[[0, 0], [6, 6]],
                                 start=[1, 1, 0][: 2 if name == "hybrid_integrator" else 3],
                                 goal=[5, 5, 0][: 2 if name == "hybrid_integrator" else 3]))
    system = problem.make_system()
    plant = S.make_plant(problem, S.Disturbance.zero())
    X, U, modes = _random_inputs(system, 30)
    X = X[:, :system.n]
    ref = np.array([system.step(x, u, a) for x, u, a in zip(X, U, modes)])
    np.testing.assert_allclose(plant.step(X, U, modes, np.zeros((30, 6))), ref, atol=1e-12)


def test_box_mismatch_changes_the_plant_as_documented():
    problem = parse_problem(dict(system="box_pushing", workspace=[[0, 0], [6, 6]], start=[1, 1, 0], goal=[5, 5, 0]))
    system = problem.make_system()
    X, U, modes = _random_inputs(system, 30, seed=1)
    U[:, 1] = np.where(np.abs(U[:, 1]) < 0.2, 0.5, U[:, 1])  # push off-centre so c matters
    zero = np.zeros((30, 6))
    nominal = S.make_plant(problem, S.Disturbance.zero()).step(X, U, modes, zero)
    heavier = S.make_plant(problem, S.Disturbance(**{**S.Disturbance.zero().to_json(), "c_scale": 1.5}))
    moved = heavier.step(X, U, modes, zero)
    # a larger c: the same push turns the box less
    assert np.all(np.abs(moved[:, 2] - X[:, 2]) < np.abs(nominal[:, 2] - X[:, 2]))
    # a bigger true box: the exact check uses the bigger footprint
    bigger = S.make_plant(problem, S.Disturbance(**{**S.Disturbance.zero().to_json(), "size_scale": 1.2}))
    np.testing.assert_allclose(bigger.system.footprint, 1.2 * system.footprint)
    # a narrower true cone: a push outside it slips, like a push at the edge with the same normal speed
    narrow = S.make_plant(problem, S.Disturbance(**{**S.Disturbance.zero().to_json(), "motion_cone_deg": 40.0}))
    u_out = np.array([[0.4, math.radians(60)]])
    u_edge = np.array([[0.4 * math.cos(math.radians(60)) / math.cos(math.radians(40)), math.radians(40)]])
    x0 = np.array([[1.0, 1.0, 0.3]])
    np.testing.assert_allclose(narrow.step(x0, u_out, np.array([0]), zero[:1]),
                               narrow.step(x0, u_edge, np.array([0]), zero[:1]), atol=1e-12)
    model_step = S.make_plant(problem, S.Disturbance.zero()).step(x0, u_out, np.array([0]), zero[:1])
    assert not np.allclose(narrow.step(x0, u_out, np.array([0]), zero[:1]), model_step)


def test_speed_noise_scales_the_push():
    problem = parse_problem(dict(system="box_pushing", workspace=[[0, 0], [6, 6]], start=[1, 1, 0], goal=[5, 5, 0]))
    plant = S.make_plant(problem, S.Disturbance(**{**S.Disturbance.zero().to_json(), "speed": 0.5}))
    x0, u = np.array([[1.0, 1.0, 0.0]]), np.array([[0.4, 0.0]])
    eps = np.zeros((1, 6))
    eps[0, 3] = 1.0  # +1 sigma: 1.5 times the speed; straight push moves along body x
    step = plant.step(x0, u, np.array([0]), eps)
    assert step[0, 0] - 1.0 == pytest.approx(1.5 * 0.4 * problem.dt, rel=1e-12)


# ------------------------------------------------------------------------------------------
# the policy and the draws
# ------------------------------------------------------------------------------------------

def test_zero_disturbance_closed_loop_reproduces_the_plan(small):
    problem, result = small
    plan = S.Plan.from_result(result, "closed loop")
    rep = S.simulate(problem, [plan, plan.open_loop("open loop")], S.Disturbance.zero(), rollouts=3, seed=0)
    for stats in rep.policies:
        np.testing.assert_allclose(stats.xs, np.broadcast_to(result.xs, stats.xs.shape), atol=1e-9)
        assert stats.success.all() and not stats.collision.any()


def test_same_seed_same_rollouts_and_draws_independent_of_n_and_horizon(small):
    problem, result = small
    plan = S.Plan.from_result(result, "closed loop")
    a = S.simulate(problem, [plan], S.Disturbance(), rollouts=6, seed=7)
    b = S.simulate(problem, [plan], S.Disturbance(), rollouts=6, seed=7)
    c = S.simulate(problem, [plan], S.Disturbance(), rollouts=6, seed=8)
    np.testing.assert_array_equal(a.policies[0].xs, b.policies[0].xs)
    assert not np.allclose(a.policies[0].xs[:, 1:], c.policies[0].xs[:, 1:])
    i1, s1 = S.draw_noise(3, 5, 10)
    i2, s2 = S.draw_noise(3, 8, 20)
    np.testing.assert_array_equal(i1, i2[:5])
    np.testing.assert_array_equal(s1, s2[:5, :10])


def test_policies_share_the_draws(small):
    """Common random numbers: the open-loop replay equals a rollout driven by the same draws by
    hand (initial error and per-step noise of rollout i, whatever else is simulated)."""
    problem, result = small
    plan = S.Plan.from_result(result, "closed loop")
    d = S.Disturbance()
    rep = S.simulate(problem, [plan, plan.open_loop("open loop")], d, rollouts=4, seed=3)
    init, steps = S.draw_noise(3, 4, plan.horizon)
    X, _ = S.rollout(S.make_plant(problem, d), plan.open_loop(), problem.make_system(), problem.start,
                     init, steps)
    np.testing.assert_array_equal(rep["open loop"].xs, X)
    np.testing.assert_array_equal(rep["open loop"].xs[:, 0], rep["closed loop"].xs[:, 0])


def test_closed_loop_beats_open_loop_under_the_default_disturbance(small):
    problem, result = small
    plan = S.Plan.from_result(result, "closed loop")
    rep = S.simulate(problem, [plan, plan.open_loop("open loop")], S.Disturbance(), rollouts=60, seed=0)
    closed, open_ = rep["closed loop"].rate("success"), rep["open loop"].rate("success")
    # measured 1.00 vs 0.40 (seeds 0-3: 0.30-0.40): assert with a wide margin
    assert closed["rate"] >= 0.9
    assert closed["rate"] - open_["rate"] >= 0.3
    assert closed["wilson"][0] > open_["wilson"][1]  # the intervals do not overlap
    assert np.median(rep["closed loop"].position_error) < np.median(rep["open loop"].position_error)
    d = rep.paired("open loop", "closed loop")
    assert d["diff"] - 3 * d["se"] > 0


def test_wilson_interval():
    lo, hi = S.wilson_interval(0, 100)
    assert lo == 0.0 and 0.03 < hi < 0.04  # 0.037 (the rule of three is 0.03)
    lo, hi = S.wilson_interval(50, 100)
    assert lo == pytest.approx(0.4038, abs=1e-3) and hi == pytest.approx(0.5962, abs=1e-3)


# ------------------------------------------------------------------------------------------
# collisions are judged by the exact check: true footprint, and sweeps between knots
# ------------------------------------------------------------------------------------------

def test_a_bigger_true_box_collides():
    """A straight push (phi = 0) moves every box size the same way, 0.1 m below an obstacle: the
    model's box passes, a 1.5 times bigger true box collides -- the check uses the true footprint."""
    problem = parse_problem(dict(system="box_pushing", workspace=[[0, 0], [6, 3]], start=[1.0, 1.0, 0.0],
                                 goal=[4.0, 1.0, 0.0], obstacles=[[[2, 1.35], [3, 1.35], [3, 2.5], [2, 2.5]]]))
    system = problem.make_system()
    us, modes = np.tile([[0.5, 0.0]], (60, 1)), np.zeros(60, int)
    plan = S.Plan("straight", system.rollout(problem.start, us, modes), us, modes)
    same = S.simulate(problem, [plan], S.Disturbance.zero(), rollouts=2).policies[0]
    assert not same.collision.any() and same.success.all()
    grown = S.Disturbance(**{**S.Disturbance.zero().to_json(), "size_scale": 1.5})
    stats = S.simulate(problem, [plan], grown, rollouts=2).policies[0]
    np.testing.assert_allclose(stats.xs[0], plan.xs, atol=1e-9)  # same poses...
    assert stats.collision.all() and stats.reached.all() and not stats.success.any()  # ...bigger box
    big = make_system("box_pushing", {"width": 0.75, "length": 0.75})
    assert not check_trajectory(problem.environment(), big.footprint, big.config(plan.xs)).collision_free


def test_a_sweep_through_a_thin_wall_is_a_collision():
    problem = parse_problem(dict(system="hybrid_integrator", dt=1.0, workspace=[[0, 0], [4, 4]],
                                 start=[0.5, 2.0], goal=[2.0, 2.0], goal_tolerance=[0.1, 0.1],
                                 obstacles=[[[1.4, 1.0], [1.6, 1.0], [1.6, 3.0], [1.4, 3.0]]]))
    system = problem.make_system()
    us, modes = np.array([[0.5], [1.0]]), np.array([0, 0])  # 0.5 -> 1.0 -> 2.0: over the wall
    xs = system.rollout(problem.start, us, modes)
    assert not any(1.4 <= x[0] <= 1.6 for x in xs)  # no knot inside the wall
    rep = S.simulate(problem, [S.Plan("jump", xs, us, modes)], S.Disturbance.zero(), rollouts=2)
    stats = rep.policies[0]
    assert stats.reached.all() and stats.collision.all() and not stats.success.any()
    assert (stats.first_collision == 2).all()


# ------------------------------------------------------------------------------------------
# result.json carries the policy; collision-aware gains
# ------------------------------------------------------------------------------------------

def test_gains_in_result_json_reproduce_the_in_memory_policy(small):
    problem, result = small
    doc = json.loads(json.dumps(result.to_json(), allow_nan=False))
    loaded = S.plan_from_json(doc, problem.make_system(), label="closed loop")
    assert loaded.K is not None
    np.testing.assert_allclose(loaded.K, result.K, atol=1e-8)
    memory = S.Plan.from_result(result, "closed loop")
    a = S.simulate(problem, [memory], S.Disturbance(), rollouts=10, seed=1).policies[0]
    b = S.simulate(problem, [loaded], S.Disturbance(), rollouts=10, seed=1).policies[0]
    np.testing.assert_allclose(a.xs, b.xs, atol=1e-6)
    np.testing.assert_array_equal(a.success, b.success)
    # and without K the same document is open loop only
    doc.pop("policy")
    assert S.plan_from_json(doc, problem.make_system()).K is None


def test_barrier_gains_rebuild_stage_2s_model(small):
    """At stage 2's last barrier weight the rebuilt backward pass gives the returned gains; a
    larger weight gives other (stiffer) gains; zero on the same clamped controls."""
    problem, result = small
    K6 = S.barrier_gains(problem, result, 1e-6)
    np.testing.assert_allclose(K6, result.K, atol=1e-6 * max(1.0, np.abs(result.K).max()))
    K2 = S.barrier_gains(problem, result, 1e-2)
    assert K2.shape == result.K.shape and np.all(np.isfinite(K2))
    assert not np.allclose(K2, result.K)
    # from result.json (no stage-2 regions): regions rebuilt around the trajectory, same shape
    loaded = S.plan_from_json(result.to_json(), problem.make_system())
    Kj = S.barrier_gains(problem, loaded, 1e-6)
    np.testing.assert_allclose(Kj, result.K, atol=1e-3 * max(1.0, np.abs(result.K).max()))
    with pytest.raises(ValueError, match="mu"):
        S.barrier_gains(problem, result, 0.0)


def test_disturbance_parse():
    d = S.Disturbance.parse(["zero", "speed=0.2", "motion_cone_deg=60"])
    assert d.speed == 0.2 and d.motion_cone_deg == 60 and d.init_pos == 0
    assert S.Disturbance.parse(["motion_cone_deg=none"]).motion_cone_deg is None
    for bad, word in (["sped=0.1"], "sped"), (["speed=fast"], "speed"), (["speed=-1"], "speed"), \
                     (["c_scale=nan"], "c_scale"), (["motion_cone_deg=95"], "motion_cone_deg"), (["x"], "NAME=VALUE"):
        with pytest.raises(ValueError, match=word):
            S.Disturbance.parse(bad)


# ------------------------------------------------------------------------------------------
# the command
# ------------------------------------------------------------------------------------------

def test_cli_simulate_table_json_and_plot(written, capsys):
    out_png = written.parent / "spread.png"
    rc, out, err = _cli(["simulate", written, "--rollouts", "4", "--seed", "2", "--plot", out_png,
                         "--barrier-mu", "1e-2", "--disturbance", "speed=0.2"], capsys)
    assert rc == 0, err
    assert "closed loop" in out and "open loop" in out and "barrier 0.01" in out
    assert out_png.is_file() and out_png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    rc, out, err = _cli(["simulate", written, "--rollouts", "4", "--seed", "2", "--json",
                         "--baseline", written], capsys)
    assert rc == 0, err
    doc = json.loads(out)
    assert doc["rollouts"] == 4 and doc["seed"] == 2 and doc["disturbance"]["speed"] == 0.1
    assert "c_scale" in doc["applied"] and "curvature" not in doc["applied"]  # box pushing
    labels = [p["policy"] for p in doc["policies"]]
    assert labels == ["closed loop", "open loop", "chddp open loop"]
    # the baseline here is the same plan replayed open loop: same draws, same outcome
    assert doc["policies"][1] == {**doc["policies"][2], "policy": "open loop"}
    for p in doc["policies"]:
        assert 0 <= p["success"]["wilson"][0] <= p["success"]["rate"] <= p["success"]["wilson"][1] <= 1


def _bad(argv, capsys, word: str) -> None:
    rc, out, err = _cli(argv, capsys)
    assert rc == 2, (rc, err)
    lines = err.strip().splitlines()
    assert len(lines) == 1 and word in lines[0], err
    assert "Traceback" not in err


def test_cli_simulate_bad_inputs(written, small, capsys, tmp_path_factory, monkeypatch):
    folder = written.parent
    _bad(["simulate", folder / "missing.json"], capsys, "missing.json")
    (folder / "garbage.json").write_text("{not json")
    _bad(["simulate", folder / "garbage.json"], capsys, "not valid JSON")
    _bad(["simulate", folder], capsys, "not a regular file")
    _bad(["simulate", written, "--disturbance", "sped=1"], capsys, "sped")
    _bad(["simulate", written, "--disturbance", "speed=-0.1"], capsys, "speed")
    _bad(["simulate", written, "--rollouts", "0"], capsys, "--rollouts")
    _bad(["simulate", written, "--rollouts", "10001"], capsys, "--rollouts")
    _bad(["simulate", written, "--seed", "-1"], capsys, "--seed")
    _bad(["simulate", written, "--barrier-mu", "nan"], capsys, "--barrier-mu")
    _bad(["simulate", written, "--plot", folder], capsys, "--plot")
    doc = json.loads(written.read_text())
    # a trajectory of the wrong shape
    broken = dict(doc, trajectory=dict(doc["trajectory"], u=[[0.1]] * len(doc["trajectory"]["u"])))
    write_json_atomic(folder / "broken.json", broken)
    _bad(["simulate", folder / "broken.json"], capsys, "trajectory.u")
    wrong_k = dict(doc, policy=dict(K=[[0.0]]))
    write_json_atomic(folder / "wrong_k.json", wrong_k)
    _bad(["simulate", folder / "wrong_k.json"], capsys, "policy.K")
    # an unknown problem name: --problem is needed
    lonely = tmp_path_factory.mktemp("lonely")
    write_json_atomic(lonely / "result.json", dict(doc, problem="no_such_problem_here"))
    _bad(["simulate", lonely / "result.json"], capsys, "--problem")
    # the problem of another result
    other = dict(SMALL, start=[1.5, 1.0, 0.0])
    save_problem(parse_problem(other), folder / "other.yaml")
    _bad(["simulate", written, "--problem", folder / "other.yaml"], capsys, "start")
    # two different files named small_box.yaml: ambiguous
    (folder / "problems").mkdir()
    save_problem(parse_problem(dict(SMALL, horizon=91)), folder / "problems" / "small_box.yaml")
    monkeypatch.chdir(folder)
    _bad(["simulate", written], capsys, "ambiguous")
    # with --problem it runs
    rc, _, err = _cli(["simulate", written, "--problem", folder / "small_box.yaml", "--rollouts", "2"], capsys)
    assert rc == 0, err


def test_cli_finds_a_shipped_problem(tmp_path, capsys, monkeypatch):
    """A result of a shipped problem is simulated without --problem from any folder."""
    from chddp_opt.problem import load_problem

    problem = load_problem(Path(__file__).resolve().parents[1] / "problems" / "box_easy.yaml")
    system = problem.make_system()
    # an open-loop plan of box_easy (no solve needed): push straight for 10 steps
    us = np.tile([[0.3, 0.0]], (10, 1))
    modes = np.zeros(10, int)
    doc = dict(problem="box_easy", method="test", trajectory=dict(
        x=system.rollout(problem.start, us, modes).tolist(), u=us.tolist(), mode=modes.tolist()))
    write_json_atomic(tmp_path / "r.json", doc)
    monkeypatch.chdir(tmp_path)
    rc, out, err = _cli(["simulate", tmp_path / "r.json", "--rollouts", "3"], capsys)
    assert rc == 0, err
    assert "open loop" in out and "closed loop" not in out.split("\n", 2)[2]
    assert "no feedback gains" in err and len(err.strip().splitlines()) == 1


@pytest.mark.slow
def test_closed_loop_study_on_box_easy():
    """The study behind the README's closed-loop table on one shipped problem, N = 100 (about
    15 s): box_easy 1.00 success closed loop, 0.02 open loop; a plan kept off the walls by a
    barrier floor of 0.01 does as well closed loop."""
    root = Path(__file__).resolve().parents[1]
    rep = S.closed_loop_study([root / "problems" / "box_easy.yaml"], rollouts=100, kdrrt=False)[0]
    closed, open_ = rep["closed loop"], rep["open loop"]
    assert closed.rate("reached")["rate"] - open_.rate("reached")["rate"] >= 0.5
    assert closed.rate("success")["rate"] >= 0.95 and open_.rate("success")["rate"] <= 0.1
    assert rep["floor 0.01 closed loop"].rate("success")["rate"] >= 0.95
