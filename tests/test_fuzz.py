"""Property-based fuzzing (hypothesis) of the parser, the geometric stages and the whole pipeline.

Properties (issue 10, item 7):

* parser: any document -- random values in any field, malformed YAML text, alias bombs, deep
  nesting -- gives a :class:`Problem` whose numbers are finite and within ``LIMITS``, or a
  ``ProblemError`` of one line naming a field; nothing else.
* geometric stages: seed paths avoid the inflated obstacles and join start to goal; IRIS regions
  hold no obstacle; or a clear "nothing found".
* pipeline: ``solve`` returns a result that passes :func:`verify` (an independent re-simulation
  with ``system.rollout`` and the exact footprint check ``environment.check_trajectory`` with
  ``system.footprint`` / ``system.config``, goal tolerance, control bounds), or a failed status
  with a reason; never an exception, never a ``success`` the verifier rejects, never a hang past
  the per-example deadline, and its ``result.json`` document is strict JSON.

The default run is the fast mode (small workspaces, 0-3 obstacles, T = 10-30, one homotopy
class, few DDP iterations: ``FAST``): about 500 fuzzed problems, a share of them solved end to
end. ``-m slow`` runs the long fuzz (more examples, default solver options). Examples are
derandomised (the same every run) and nothing is stored between runs.
"""

from __future__ import annotations

import json
import math
import os
import signal
import tempfile
import traceback
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Iterator

import numpy as np
import pytest
import shapely
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.configuration import set_hypothesis_home_dir

import chddp_opt
from chddp_opt.ddp import DDPOptions
from chddp_opt.environment import check_trajectory
from chddp_opt.pipeline import SolveOptions
from chddp_opt.problem import LIMITS, Problem, ProblemError, load_problem, parse_problem
from chddp_opt.regions import compute_regions
from chddp_opt.result import SolveStatus
from chddp_opt.seeds import homotopy_paths, path_is_free
from chddp_opt.stage1 import Stage1Options
from chddp_opt.stage2 import Stage2Options

# hypothesis keeps a constants cache in ./.hypothesis; keep it under the (ignored) pytest cache
set_hypothesis_home_dir(str(Path(__file__).resolve().parents[1] / ".pytest_cache" / "hypothesis"))

#: the fast mode: one homotopy class, no multi-start, few outer solves and DDP iterations
FAST = SolveOptions(homotopy_classes=1, multi_start=False,
                    stage1=Stage1Options(max_outer=3, ddp=DDPOptions(max_iter=10)),
                    stage2=Stage2Options(ddp=DDPOptions(max_iter=10)))

#: seconds one example may take before it counts as a hang (generous: a shared 2-core machine)
PARSE_DEADLINE = 20
SOLVE_DEADLINE = 120

COMMON = dict(derandomize=True, database=None, deadline=None, print_blob=True,
              suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much,
                                     HealthCheck.data_too_large])


#: outcome counts of this run (written to $CHDDP_FUZZ_STATS as JSON when set)
STATS: dict[str, int] = {}


def _count(key: str) -> None:
    STATS[key] = STATS.get(key, 0) + 1


@pytest.fixture(scope="module", autouse=True)
def _write_stats():
    yield
    if os.environ.get("CHDDP_FUZZ_STATS"):
        Path(os.environ["CHDDP_FUZZ_STATS"]).write_text(json.dumps(STATS, indent=1, sort_keys=True))


class Hang(Exception):
    """An example ran past its deadline."""


@contextmanager
def deadline(seconds: float) -> Iterator[None]:
    """Raise Hang in the main thread after ``seconds`` (SIGALRM; runs between Python bytecodes)."""
    if not hasattr(signal, "setitimer"):
        yield
        return

    def on_alarm(signum, frame):
        raise Hang(f"example ran longer than {seconds} s")

    old = signal.signal(signal.SIGALRM, on_alarm)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


# --------------------------------------------------------------------------------------------
# the independent verifier
# --------------------------------------------------------------------------------------------

def verify(problem: Problem, result) -> list[str]:
    """What is wrong with ``result`` as a solution of ``problem`` ([] = a valid solution).

    Independent of the result's own claims: the controls are re-simulated from the start with
    ``system.rollout``, the re-simulated states are checked with the exact swept-footprint check,
    the goal error is recomputed with angles wrapped, controls against their mode's bounds."""
    system, env = problem.make_system(), problem.environment()
    us, modes, xs = np.asarray(result.us, float), np.asarray(result.modes, int), np.asarray(result.xs, float)
    T = len(modes)
    wrong = []
    if T == 0 or us.shape != (T, system.m) or xs.shape != (T + 1, system.n):
        return [f"shapes: xs {xs.shape}, us {us.shape}, modes {modes.shape}"]
    if problem.horizon is not None and T != problem.horizon:
        wrong.append(f"horizon {T} != {problem.horizon}")
    if np.any((modes < 0) | (modes >= system.n_modes)):
        return ["mode index out of range"]
    if np.any(us < system.lower[modes] - 1e-9) or np.any(us > system.upper[modes] + 1e-9):
        wrong.append("control outside its mode's bounds")
    sim = system.rollout(problem.start, us, modes)
    if not np.all(np.isfinite(sim)):
        return wrong + ["re-simulated states not finite"]
    if not np.allclose(sim, xs, atol=1e-6, rtol=0):
        wrong.append(f"states differ from the re-simulation by {np.max(np.abs(sim - xs)):.3g}")
    rep = check_trajectory(env, system.footprint, system.config(sim))
    if not rep.collision_free:
        wrong.append(f"collides at pose {rep.first_collision}")
    err = np.abs(sim[-1] - problem.goal)
    for i in system.angle_indices:
        err[i] = abs((sim[-1, i] - problem.goal[i] + np.pi) % (2 * np.pi) - np.pi)
    if np.any(err > problem.goal_tolerance + 1e-9):
        wrong.append(f"goal error {np.round(err, 4).tolist()} above tolerance")
    if not math.isfinite(float(result.cost)):
        wrong.append("cost not finite")
    return wrong


def _check_result(problem: Problem, result) -> None:
    assert isinstance(result.status, SolveStatus)
    _count(f"pipeline {problem.system}: {result.status.value}")
    doc = json.dumps(result.to_json(), allow_nan=False)  # strict JSON, always
    assert json.loads(doc)["success"] is result.success
    if result.success:
        wrong = verify(problem, result)
        assert not wrong, f"false success on {problem.to_dict()}: {wrong}"
        assert result.collision_free and result.reached_goal
    else:
        assert isinstance(result.reason, str) and result.reason.strip(), "a failure must say why"
        if len(result.xs):
            assert result.xs.shape[1] == problem.n


# --------------------------------------------------------------------------------------------
# parser fuzz: random values anywhere
# --------------------------------------------------------------------------------------------

NASTY_STRINGS = ["nan", "NaN", ".nan", "inf", "-inf", "1e308", "1e309", "-1e400", "1e-3", "5e-1", "0x10", "",
                 " ", "abc", "1,5", "1_000", "true", "null", "~", "9" * 400, "\n", "é", "\x00"]

scalars = (st.none() | st.booleans()
           | st.integers(min_value=-10**450, max_value=10**450)
           | st.integers(min_value=-3, max_value=300)
           | st.floats(allow_nan=True, allow_infinity=True)
           | st.floats(min_value=-20, max_value=20)
           | st.sampled_from(NASTY_STRINGS) | st.text(max_size=8))
values = st.recursive(scalars, lambda kids: st.lists(kids, max_size=5) | st.dictionaries(st.text(max_size=6), kids,
                                                                                        max_size=4),
                      max_leaves=25)

BASES = {
    "box_pushing": {"system": "box_pushing", "system_params": {"width": 0.5, "length": 0.5},
                    "dt": 0.1, "horizon": 30, "workspace": [[0, 0], [6, 6]],
                    "start": [1.0, 1.0, 0.0], "goal": [5.0, 5.0, 1.0], "goal_tolerance": [0.1, 0.1, 0.2],
                    "mode_switch_cost": 1.0, "obstacles": [[[2.5, 2.5], [3.5, 2.5], [3.5, 3.5], [2.5, 3.5]]]},
    "dubins_gears": {"system": "dubins_gears", "system_params": {"gears": [1.0, -0.5], "max_curvature": 1.0},
                     "workspace": [[0, 0], [6, 6]], "start": [1.0, 1.0, 0.0], "goal": [5.0, 5.0, 0.0]},
    "hybrid_integrator": {"system": "hybrid_integrator", "system_params": {"modes": 4},
                          "workspace": [[-3, -3], [3, 3]], "start": [-2.0, -2.0], "goal": [2.0, 2.0],
                          "obstacles": [[[-1, -1], [1, -1], [0, 1]]]},
}


def _numeric_leaves(node: Any) -> list[tuple[Any, Any]]:
    """(container, index) of every number inside a document."""
    out = []
    items = node.items() if isinstance(node, dict) else enumerate(node) if isinstance(node, list) else []
    for k, v in items:
        if isinstance(v, (int, float)) and not isinstance(v, bool):
            out.append((node, k))
        else:
            out.extend(_numeric_leaves(v))
    return out


@st.composite
def mutated_documents(draw) -> dict:
    """A valid base document with 1-3 random changes: a field replaced, dropped or added, or one
    entry deep inside a field replaced."""
    d = json.loads(json.dumps(BASES[draw(st.sampled_from(sorted(BASES)))]))
    gentle = draw(st.integers(0, 2)) == 0  # a third of the documents only get plausible numbers
    for _ in range(draw(st.integers(1, 3))):
        how = "nudge" if gentle else draw(st.sampled_from(["replace", "drop", "add", "deep", "deep", "nudge"]))
        keys = list(d)
        leaves = _numeric_leaves(d)
        if how == "nudge" and leaves:  # a plausible number: often still valid, so Problems get checked
            parent, idx = draw(st.sampled_from(leaves))
            parent[idx] = draw(st.floats(-12, 12) | st.integers(-3, 40))
        elif how == "replace":
            d[draw(st.sampled_from(keys))] = draw(values)
        elif how == "drop":
            d.pop(draw(st.sampled_from(keys)))
        elif how == "add":
            d[draw(st.sampled_from(["colour", "mode_switch_cost", "horizon", "dt", "name", "obstacles",
                                    "system_params", "goal_tolerance"]))] = draw(values)
        elif keys:
            k = draw(st.sampled_from(keys))
            node = d[k]
            path = []
            while isinstance(node, (list, dict)) and node and draw(st.booleans()):
                idx = draw(st.sampled_from(list(node) if isinstance(node, dict) else list(range(len(node)))))
                path.append(idx)
                node = node[idx]
            if path:
                parent = d[k]
                for idx in path[:-1]:
                    parent = parent[idx]
                parent[path[-1]] = draw(values)
            else:
                d[k] = draw(values)
    return d


def _check_parse(call) -> Problem | None:
    """call() must return a sound Problem or raise a one-line ProblemError."""
    try:
        with deadline(PARSE_DEADLINE):
            p = call()
    except ProblemError as e:
        _count("parser: ProblemError")
        msg = str(e)
        assert "\n" not in msg and e.field and msg.startswith(e.field + ": ") and len(msg) < 400, msg
        return None
    assert isinstance(p, Problem)
    for arr in (p.start, p.goal, p.goal_tolerance, *p.obstacles):
        assert np.all(np.isfinite(arr)) and np.all(np.abs(arr) <= max(LIMITS["coordinate"], LIMITS["state"]))
    assert p.start.shape == p.goal.shape == p.goal_tolerance.shape == (p.make_system().n,)
    assert LIMITS["dt"][0] <= p.dt <= LIMITS["dt"][1]
    assert p.horizon is None or 1 <= p.horizon <= LIMITS["horizon"]
    assert len(p.obstacles) <= LIMITS["obstacles"]
    assert p.make_system().n_modes <= LIMITS["modes"]
    json.dumps(p.to_dict(), allow_nan=False)
    assert parse_problem(p.to_dict()) == p  # round trip
    _count("parser: accepted")
    return p


@settings(max_examples=300, **COMMON)
@given(mutated_documents())
def test_fuzz_parser_random_values(doc):
    _check_parse(lambda: parse_problem(doc))


#: fragments that break YAML or its limits when spliced into a document
FRAGMENTS = ["[", "]", "{", "}", ":", ": :", "- ", "&a ", "*a", "*zz", "!!python/object:os.system ", "!!binary ",
             "\t", "'", '"', "#", "|", ">", "%YAML 1.1\n", "---\n", "...\n", "<<: *a\n", ",", "\n  ", "?",
             "[" * 40 + "]" * 40, "&b [*b]", "1e999", "0o17", "2001-12-14", "\\x00", "\ufeff", "\r\n"]


@settings(max_examples=150, **COMMON)
@given(st.sampled_from(sorted(BASES)), st.lists(st.tuples(st.floats(0, 1), st.sampled_from(FRAGMENTS)),
                                                min_size=1, max_size=4),
       st.booleans())
def test_fuzz_parser_malformed_yaml(base, splices, bomb):
    text = yaml.safe_dump(BASES[base], sort_keys=False, default_flow_style=bool(len(splices) % 2))
    for where, frag in splices:
        i = int(where * len(text))
        text = text[:i] + frag + text[i:]
    if bomb:  # a billion-laughs prefix: must be refused, not expanded
        text = "\n".join(["l0: &l0 [" + ", ".join(['"x"'] * 9) + "]"]
                         + [f"l{i}: &l{i} [" + ", ".join([f"*l{i - 1}"] * 9) + "]" for i in range(1, 9)]) + "\n" + text
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "fuzz.yaml"
        path.write_text(text, encoding="utf-8", errors="surrogatepass")
        p = _check_parse(lambda: load_problem(path))
    assert not (bomb and p is not None), "an alias bomb was accepted"


# --------------------------------------------------------------------------------------------
# random problems for the geometric stages and the pipeline (fast mode)
# --------------------------------------------------------------------------------------------

#: system parameters of the random problems: a few presets, not random floats, because every new
#: parameter value is a new system whose derivatives are compiled to C (seconds each)
PRESETS: dict[str, list[dict]] = {
    "box_pushing": [{}, {"width": 0.3, "length": 0.6, "motion_cone_deg": 45.0}],
    "dubins_gears": [{}, {"gears": [1.0]}, {"gears": [0.8, -0.8]}],
    "hybrid_integrator": [{}, {"modes": 3}, {"modes": 4}],
}


@st.composite
def small_problems(draw, max_obstacles: int = 3, horizons: tuple[int, int] = (10, 30)) -> Problem:
    """A valid small problem: workspace 2.5-8 m at a random offset, 0-3 random convex obstacles
    clear of start and goal, random poses, T in ``horizons``, random system parameters."""
    system = draw(st.sampled_from(sorted(PRESETS)))
    params = dict(draw(st.sampled_from(PRESETS[system])))
    sysobj = chddp_opt.make_system(system, params, 0.1)
    r = sysobj.circumradius + 0.05
    ox, oy = draw(st.floats(-5, 5)), draw(st.floats(-5, 5))
    w, h = draw(st.floats(2.5, 8)), draw(st.floats(2.5, 8))

    def pose() -> list[float]:
        x = [ox + draw(st.floats(r, w - r)), oy + draw(st.floats(r, h - r))]
        if sysobj.n == 3:
            x.append(draw(st.floats(-math.pi, math.pi)))
        return x

    start, goal = pose(), pose()
    T = draw(st.integers(*horizons))
    if draw(st.booleans()):  # half the goals within reach of T steps, so that solves succeed too
        speed = {"box_pushing": 0.5, "dubins_gears": 0.8, "hybrid_integrator": 1.0}[system]
        reach = 0.5 * T * sysobj.dt * speed
        ang = draw(st.floats(0, 2 * math.pi))
        dist = draw(st.floats(0.0, 1.0)) * reach
        goal[0] = float(np.clip(start[0] + dist * math.cos(ang), ox + r, ox + w - r))
        goal[1] = float(np.clip(start[1] + dist * math.sin(ang), oy + r, oy + h - r))
    obstacles = []
    for _ in range(draw(st.integers(0, max_obstacles))):
        cx, cy = ox + draw(st.floats(0, w)), oy + draw(st.floats(0, h))
        k = draw(st.integers(3, 7))
        rad = draw(st.floats(0.15, 1.2))
        th = np.sort(np.array(draw(st.lists(st.floats(0, 2 * math.pi), min_size=k, max_size=k))))
        pts = np.column_stack([cx + rad * np.cos(th), cy + rad * np.sin(th)])
        hull = np.asarray(shapely.MultiPoint(pts).convex_hull.exterior.coords
                          if len(np.unique(np.round(pts, 6), axis=0)) >= 3 else np.zeros((0, 2)))
        if len(hull) < 4:
            continue
        poly = shapely.Polygon(hull)
        if poly.area < 0.02 or any(poly.distance(shapely.Point(p[:2])) < r for p in (start, goal)):
            continue  # keep start and goal footprints clear
        obstacles.append(np.round(hull[:-1], 4).tolist())
    doc = {"system": system, "system_params": params, "dt": 0.1, "workspace": [[ox, oy], [ox + w, oy + h]],
           "start": start, "goal": goal, "obstacles": obstacles,
           "horizon": T}
    try:
        return parse_problem(doc, name="fuzz")
    except ProblemError as e:  # the generator keeps inside the limits: a rejection is a bug here
        raise AssertionError(f"generated problem rejected: {e}: {doc}") from None


@settings(max_examples=100, **COMMON)
@given(small_problems(max_obstacles=3))
def test_fuzz_geometric_stages(problem):
    """Seeds join start to goal around the inflated obstacles; regions hold no obstacle."""
    system, env = problem.make_system(), problem.environment()
    ix, iy, _ = system.pose
    s, g = problem.start[[ix, iy]], problem.goal[[ix, iy]]
    inflation = system.circumradius + FAST.seed_margin
    with deadline(SOLVE_DEADLINE):
        try:
            seeds = homotopy_paths(env, s, g, inflation, k=2, max_pops=FAST.seed_max_pops)
        except ValueError as e:  # start or goal inside the inflated obstacles: documented
            assert str(e).strip()
            seeds = []
        for sp in seeds:
            assert np.allclose(sp.points[0], s) and np.allclose(sp.points[-1], g)
            assert path_is_free(env, sp.points, inflation * 0.999)
        points = np.vstack([sp.points for sp in seeds]) if seeds else np.array([s, g])
        regions = compute_regions(env, 0.0, seed_points=points, max_regions=8, seed=0)
    _count(f"geometry: {len(seeds)} seeds")
    obstacles = env.obstacles
    for i in range(len(regions)):
        poly = regions.polygon(i)
        assert poly.is_valid and poly.area > 0
        for o in obstacles:
            assert poly.intersection(o).area <= 1e-9 * max(1.0, o.area), f"region {i} overlaps an obstacle"


#: crashes the fuzz found in modules other engineers own: (function, exception type). Each has a
#: strict xfail test below with its minimal example; the fuzz counts these instead of failing so
#: that the default run stays meaningful, and every *other* exception still fails it. Remove an
#: entry when its xfail test starts passing (strict: it then fails as XPASS).
KNOWN_CRASHES: tuple[tuple[str, type], ...] = ()


def _known_crash(exc: BaseException) -> str | None:
    frames = [f.name for f in traceback.extract_tb(exc.__traceback__) if "chddp_opt" in f.filename]
    for name, kind in KNOWN_CRASHES:
        if isinstance(exc, kind) and name in frames:
            return name
    return None


def _solve_and_check(problem: Problem, options: SolveOptions) -> None:
    try:
        with deadline(SOLVE_DEADLINE):
            result = chddp_opt.solve(problem, options)
    except Exception as e:  # noqa: BLE001 - only the listed known crashes are tolerated
        known = _known_crash(e)
        if known is None:
            raise
        _count(f"known crash: {known}")
        return
    _check_result(problem, result)


@settings(max_examples=50, **COMMON)
@given(small_problems())
def test_fuzz_pipeline_fast_mode(problem):
    _solve_and_check(problem, FAST)


@pytest.mark.slow
@settings(max_examples=400, **COMMON)
@given(small_problems(max_obstacles=5, horizons=(10, 80)))
def test_fuzz_pipeline_long_fast_mode(problem):
    _solve_and_check(problem, FAST)


@pytest.mark.slow
@settings(max_examples=100, **COMMON)
@given(small_problems(max_obstacles=4, horizons=(20, 80)))
def test_fuzz_pipeline_long_default_options(problem):
    _solve_and_check(problem, SolveOptions())


@pytest.mark.slow
@settings(max_examples=2000, **COMMON)
@given(mutated_documents())
def test_fuzz_parser_long(doc):
    _check_parse(lambda: parse_problem(doc))


def test_the_verifier_rejects_a_false_success():
    """verify() is not a rubber stamp: a solved result with one control changed, or moved into
    an obstacle, fails it."""
    import dataclasses
    problem = load_problem(Path(__file__).resolve().parents[1] / "problems" / "integrator_maze.yaml")
    result = chddp_opt.solve(problem)
    assert result.success and verify(problem, result) == []
    us = result.us.copy()
    us[len(us) // 2] = 0.0  # stops for a step: the goal is missed and the states differ
    assert verify(problem, dataclasses.replace(result, us=us))
    xs = result.xs.copy()
    assert verify(problem, dataclasses.replace(result, xs=xs + 0.01))
    system = problem.make_system()
    modes = np.zeros_like(result.modes)  # one direction at full speed: into a wall or an obstacle
    us2 = np.broadcast_to(system.upper[0], result.us.shape).copy()
    bad = dataclasses.replace(result, us=us2, modes=modes, xs=system.rollout(problem.start, us2, modes))
    assert any("collides" in w for w in verify(problem, bad))


def test_start_equals_goal_solves_cleanly():
    """Found by the fuzz: pareto_pick compared Stage1Entry records holding arrays (ValueError)."""
    problem = parse_problem({"system": "box_pushing", "workspace": [[0, 0], [3, 3]], "start": [1, 1, 0],
                             "goal": [1, 1, 0], "horizon": 10})
    result = chddp_opt.solve(problem, FAST)
    _check_result(problem, result)
