"""Problem files: shipped problems, validation errors, round trip, random problems."""

from __future__ import annotations

import copy
import os
from pathlib import Path

import numpy as np
import pytest
import yaml
from shapely.geometry import Point, Polygon, box
from shapely.ops import unary_union

from chddp_opt.problem import (Problem, ProblemError, load_problem, parse_problem, random_problem,
                               save_problem)

PROBLEMS = Path(__file__).resolve().parents[1] / "problems"
SHIPPED = sorted(PROBLEMS.glob("*.yaml"))
REQUIRED_FILES = {"box_easy", "box_medium", "box_hard", "box_homotopy", "box_nonconvex",
                  "dubins_parking", "dubins_slalom", "integrator_maze"}


def _connected(problem: Problem, half_width: float) -> bool:
    """Start and goal positions connected in free space eroded by ``half_width``."""
    (x0, y0), (x1, y1) = problem.workspace
    free = box(x0, y0, x1, y1).buffer(-half_width, join_style=2)
    polys = problem.obstacle_polygons()
    if polys:
        free = free.difference(unary_union([p.buffer(half_width) for p in polys]))
    s, g = Point(*problem.start[:2]), Point(*problem.goal[:2])
    return any(part.covers(s) and part.covers(g) for part in getattr(free, "geoms", [free]))


# --------------------------------------------------------------------------------------------
# shipped problems
# --------------------------------------------------------------------------------------------

def test_required_problems_are_shipped():
    assert REQUIRED_FILES <= {p.stem for p in SHIPPED}
    assert len(SHIPPED) >= 8


@pytest.mark.parametrize("path", SHIPPED, ids=[p.stem for p in SHIPPED])
def test_shipped_problem_loads_and_is_sound(path):
    p = load_problem(path)
    assert p.name == path.stem
    assert p.path == str(path)
    assert p.horizon is not None and 50 <= p.horizon <= 300
    sysobj = p.make_system()
    assert p.start.shape == p.goal.shape == p.goal_tolerance.shape == (sysobj.n,)
    # the footprint fits at start and goal: inside the workspace, off every obstacle
    (x0, y0), (x1, y1) = p.workspace
    ws = box(x0, y0, x1, y1)
    obstacles = unary_union(p.obstacle_polygons()) if p.obstacles else None
    for x in (p.start, p.goal):
        fp = sysobj.footprint_world(x)
        shape = Polygon(fp) if len(fp) >= 3 else Point(*fp[0])
        assert ws.contains(shape)
        assert obstacles is None or shape.distance(obstacles) > 0.1
    # a disc of the footprint's circumscribed radius can travel from start to goal
    assert _connected(p, max(sysobj.circumradius, 0.05) + 0.05)
    # box problems keep corridors of at least 1.2 m (SPEC: paper-like clutter)
    if p.system == "box_pushing":
        assert _connected(p, 0.6 - 1e-6)
        # the straight start-goal distance needs at most 80% of the horizon at full speed
        dist = np.linalg.norm(p.goal[:2] - p.start[:2])
        v_max = float(np.max(sysobj.upper[:, 0]))
        assert dist <= 0.8 * p.horizon * p.dt * v_max
    # the file is documented with comments
    assert path.read_text().lstrip().startswith("#")


def test_problem_environment():
    p = load_problem(PROBLEMS / "box_hard.yaml")
    env = p.environment()
    assert env.workspace == p.workspace and len(env.obstacles) == len(p.obstacles)
    assert env.point_is_free(p.start[:2]) and not env.point_is_free(p.obstacles[0].mean(axis=0))


def test_box_nonconvex_has_a_nonconvex_obstacle():
    p = load_problem(PROBLEMS / "box_nonconvex.yaml")
    assert any(poly.convex_hull.area - poly.area > 0.1 for poly in p.obstacle_polygons())


def test_dubins_parking_goal_is_behind_with_the_same_heading():
    p = load_problem(PROBLEMS / "dubins_parking.yaml")
    th = p.start[2]
    assert abs(np.angle(np.exp(1j * (p.goal[2] - th)))) < 1e-6
    d = p.goal[:2] - p.start[:2]
    assert d @ np.array([np.cos(th), np.sin(th)]) < -1.0  # behind
    assert min(g for g in p.system_params["gears"]) < 0  # a reverse gear exists


def test_integrator_maze_is_a_point_system():
    p = load_problem(PROBLEMS / "integrator_maze.yaml")
    assert p.n == 2 and p.make_system().footprint is None


# --------------------------------------------------------------------------------------------
# validation
# --------------------------------------------------------------------------------------------

VALID = {
    "name": "t",
    "system": "box_pushing",
    "system_params": {"width": 0.5, "length": 0.5},
    "dt": 0.1,
    "horizon": 100,
    "workspace": [[0, 0], [10, 10]],
    "start": [1.0, 1.0, 0.0],
    "goal": [9.0, 9.0, 1.5],
    "goal_tolerance": [0.1, 0.1, 0.2],
    "obstacles": [[[3, 0], [4, 0], [4, 6], [3, 6]], [[6, 6], [8, 6], [8, 7], [6, 7]]],
}


def _set(key, value):
    def f(d):
        d[key] = value
    return f


def _drop(key):
    def f(d):
        del d[key]
    return f


BAD = [
    ("unknown key", _set("colour", "red"), "colour"),
    ("missing system", _drop("system"), "system"),
    ("missing workspace", _drop("workspace"), "workspace"),
    ("missing start", _drop("start"), "start"),
    ("missing goal", _drop("goal"), "goal"),
    ("unknown system", _set("system", "hovercraft"), "system"),
    ("system not a string", _set("system", 3), "system"),
    ("bad system param name", _set("system_params", {"wheels": 4}), "system_params"),
    ("bad system param value", _set("system_params", {"width": -1.0}), "system_params"),
    ("system_params not a mapping", _set("system_params", [1, 2]), "system_params"),
    ("nan system param", _set("system_params", {"width": float("nan")}), "system_params.width"),
    ("start too short", _set("start", [1.0, 1.0]), "start"),
    ("goal too long", _set("goal", [9, 9, 0, 0]), "goal"),
    ("start not a list", _set("start", "here"), "start"),
    ("start nan", _set("start", [1.0, float("nan"), 0.0]), "start[1]"),
    ("goal inf", _set("goal", [9.0, 9.0, float("inf")]), "goal[2]"),
    ("start string entry", _set("start", [1.0, "a", 0.0]), "start[1]"),
    ("start bool entry", _set("start", [True, 1.0, 0.0]), "start[0]"),
    ("start outside workspace", _set("start", [11.0, 1.0, 0.0]), "start"),
    ("goal outside workspace", _set("goal", [5.0, -1.0, 0.0]), "goal"),
    ("start in obstacle", _set("start", [3.5, 3.0, 0.0]), "start"),
    ("goal in obstacle", _set("goal", [7.0, 6.5, 0.0]), "goal"),
    ("workspace xmin >= xmax", _set("workspace", [[5, 0], [5, 10]]), "workspace"),
    ("workspace ymin >= ymax", _set("workspace", [[0, 10], [10, 0]]), "workspace"),
    ("workspace wrong shape", _set("workspace", [0, 0, 10, 10]), "workspace"),
    ("workspace nan", _set("workspace", [[0, 0], [float("nan"), 10]]), "workspace[1][0]"),
    ("dt zero", _set("dt", 0), "dt"),
    ("dt negative", _set("dt", -0.1), "dt"),
    ("dt string", _set("dt", "fast"), "dt"),
    ("dt nan", _set("dt", float("nan")), "dt"),
    ("horizon zero", _set("horizon", 0), "horizon"),
    ("horizon negative", _set("horizon", -5), "horizon"),
    ("horizon non-integer", _set("horizon", 10.5), "horizon"),
    ("horizon string", _set("horizon", "long"), "horizon"),
    ("tolerance negative", _set("goal_tolerance", [0.1, -0.1, 0.2]), "goal_tolerance[1]"),
    ("tolerance wrong length", _set("goal_tolerance", [0.1, 0.1]), "goal_tolerance"),
    ("tolerance scalar negative", _set("goal_tolerance", -1), "goal_tolerance"),
    ("obstacles not a list", _set("obstacles", 5), "obstacles"),
    ("obstacle two vertices", _set("obstacles", [[[0, 0], [1, 1]]]), "obstacles[0]"),
    ("obstacle bad vertex", _set("obstacles", [VALID["obstacles"][0], [[5, 5], [6, 5, 1], [6, 6]]]),
     "obstacles[1][1]"),
    ("obstacle self-intersecting",
     _set("obstacles", [VALID["obstacles"][0], [[5, 5], [7, 7], [7, 5], [5, 7]]]), "obstacles[1]"),
    ("obstacle collinear", _set("obstacles", [[[5, 5], [6, 6], [7, 7]]]), "obstacles[0]"),
    ("obstacle nan", _set("obstacles", [[[5, 5], [6, float("nan")], [6, 6]]]), "obstacles[0][1][1]"),
    ("name empty", _set("name", ""), "name"),
]


@pytest.mark.parametrize("mutate,field", [(m, f) for _, m, f in BAD], ids=[b[0] for b in BAD])
def test_bad_input_raises_one_line_error_naming_the_field(mutate, field):
    d = copy.deepcopy(VALID)
    mutate(d)
    with pytest.raises(ProblemError) as ei:
        parse_problem(d)
    msg = str(ei.value)
    assert "\n" not in msg
    assert msg.startswith(f"{field}:"), msg
    assert ei.value.field == field
    assert isinstance(ei.value, ValueError)
    assert len(msg) > len(field) + 5  # says what is wrong


def test_specific_messages():
    d = copy.deepcopy(VALID)
    d["start"] = [1.0, 1.0]
    with pytest.raises(ProblemError, match=r"^start: expected 3 numbers \(state of box_pushing\), got 2$"):
        parse_problem(d)
    d = copy.deepcopy(VALID)
    d["goal"] = [3.5, 3.0, 0.0]
    with pytest.raises(ProblemError, match=r"^goal: inside obstacles\[0\]$"):
        parse_problem(d)
    d = copy.deepcopy(VALID)
    d["dt"] = -0.1
    with pytest.raises(ProblemError, match=r"^dt: must be positive, got -0.1$"):
        parse_problem(d)
    d = copy.deepcopy(VALID)
    del d["workspace"]
    with pytest.raises(ProblemError, match=r"^workspace: missing$"):
        parse_problem(d)
    d = copy.deepcopy(VALID)
    d["obstacles"][1] = [[5, 5], [7, 7], [7, 5], [5, 7]]
    with pytest.raises(ProblemError, match=r"^obstacles\[1\]: polygon is self-intersecting"):
        parse_problem(d)
    d = copy.deepcopy(VALID)
    d["foo"] = 1
    d["bar"] = 2
    with pytest.raises(ProblemError, match=r"^foo, bar: unknown keys"):
        parse_problem(d)


@pytest.mark.parametrize("top", [None, [1, 2], "text", 3])
def test_top_level_must_be_a_mapping(top):
    with pytest.raises(ProblemError, match="top level must be a mapping"):
        parse_problem(top)


def _write(tmp_path, text, name="p.yaml"):
    f = tmp_path / name
    f.write_text(text)
    return f


def test_yaml_syntax_error_is_one_line(tmp_path):
    f = _write(tmp_path, "system: box_pushing\nstart: [1, 2\n  goal: : :\n")
    with pytest.raises(ProblemError) as ei:
        load_problem(f)
    msg = str(ei.value)
    assert msg.startswith(f"{f}: not valid YAML: ") and "\n" not in msg
    assert "line" in msg


def test_empty_file_and_list_file(tmp_path):
    with pytest.raises(ProblemError, match="top level must be a mapping"):
        load_problem(_write(tmp_path, ""))
    with pytest.raises(ProblemError, match="top level must be a mapping"):
        load_problem(_write(tmp_path, "- 1\n- 2\n"))


def test_duplicate_key_rejected(tmp_path):
    text = yaml.safe_dump(VALID, sort_keys=False) + "dt: 0.2\n"
    with pytest.raises(ProblemError, match="duplicate key 'dt'"):
        load_problem(_write(tmp_path, text))


def test_problem_error_pickles():
    import pickle
    e = pickle.loads(pickle.dumps(ProblemError("dt", "must be positive, got -1")))
    assert isinstance(e, ProblemError) and str(e) == "dt: must be positive, got -1" and e.field == "dt"


def test_missing_file():
    with pytest.raises(ProblemError, match="cannot read"):
        load_problem("/nonexistent/problem.yaml")


def test_yaml_nan_and_inf_rejected(tmp_path):
    text = yaml.safe_dump(VALID, sort_keys=False).replace("dt: 0.1", "dt: .nan")
    with pytest.raises(ProblemError, match=r"^dt: must be finite"):
        load_problem(_write(tmp_path, text))
    text = yaml.safe_dump(VALID, sort_keys=False).replace("horizon: 100", "horizon: .inf")
    with pytest.raises(ProblemError, match=r"^horizon: must be finite"):
        load_problem(_write(tmp_path, text))


# --------------------------------------------------------------------------------------------
# defaults, conversions, round trip
# --------------------------------------------------------------------------------------------

def test_defaults():
    d = {k: VALID[k] for k in ("system", "workspace", "start", "goal")}
    p = parse_problem(d, name="mini")
    assert p.name == "mini" and p.dt == 0.1 and p.horizon is None
    assert p.obstacles == () and p.system_params == {}
    np.testing.assert_allclose(p.goal_tolerance, [0.1, 0.1, 0.2])
    q = parse_problem({"system": "hybrid_integrator", "workspace": [[0, 0], [1, 1]],
                       "start": [0.1, 0.1], "goal": [0.9, 0.9]})
    np.testing.assert_allclose(q.goal_tolerance, [0.1, 0.1])
    assert q.name == "problem"


def test_lenient_number_forms():
    d = copy.deepcopy(VALID)
    d["dt"] = "5e-2"          # PyYAML reads 5e-2 as a string
    d["horizon"] = 120.0      # integral float
    d["goal_tolerance"] = 0.3  # scalar: every entry
    p = parse_problem(d)
    assert p.dt == 0.05 and p.horizon == 120 and isinstance(p.horizon, int)
    np.testing.assert_allclose(p.goal_tolerance, [0.3, 0.3, 0.3])


def test_obstacles_normalised_ccw_and_closing_vertex_dropped():
    d = copy.deepcopy(VALID)
    d["obstacles"] = [[[3, 0], [3, 6], [4, 6], [4, 0], [3, 0]]]  # clockwise, closed
    p = parse_problem(d)
    (o,) = p.obstacles
    assert o.shape == (4, 2)
    assert Polygon(o).exterior.is_ccw


def test_problem_is_immutable():
    p = parse_problem(copy.deepcopy(VALID))
    with pytest.raises(Exception):
        p.dt = 0.2  # type: ignore[misc]
    with pytest.raises(ValueError):
        p.start[0] = 5.0
    with pytest.raises(ValueError):
        p.obstacles[0][0, 0] = 5.0


def test_round_trip_dict_and_file(tmp_path):
    p = parse_problem(copy.deepcopy(VALID))
    d = p.to_dict()
    yaml.safe_dump(d)  # plain Python types only
    q = parse_problem(d)
    assert q == p
    assert q.to_dict() == d
    save_problem(p, tmp_path / "t.yaml")
    r = load_problem(tmp_path / "t.yaml")
    assert r == p and r.path == str(tmp_path / "t.yaml")
    assert list(tmp_path.iterdir()) == [tmp_path / "t.yaml"]  # no temp files left


@pytest.mark.parametrize("path", SHIPPED, ids=[p.stem for p in SHIPPED])
def test_round_trip_shipped(path):
    p = load_problem(path)
    assert parse_problem(p.to_dict()) == p


# --------------------------------------------------------------------------------------------
# random problems
# --------------------------------------------------------------------------------------------

@pytest.mark.parametrize("seed", [0, 1, 2, 7, 42])
def test_random_problem_reproducible_and_sound(seed):
    p = random_problem(seed)
    assert random_problem(seed) == p
    assert p.system == "box_pushing" and len(p.obstacles) == 6
    (x0, y0), (x1, y1) = p.workspace
    assert (x0, y0, x1, y1) == (0.0, 0.0, 10.0, 10.0)
    polys = p.obstacle_polygons()
    for pt in (Point(*p.start[:2]), Point(*p.goal[:2])):
        assert min(poly.distance(pt) for poly in polys) >= 0.8
    assert _connected(p, 0.6 - 1e-6)
    # start and goal near opposite corners
    s, g = p.start[:2], p.goal[:2]
    assert np.all(np.abs(s - g) > 5.0)
    assert parse_problem(p.to_dict()) == p


def test_random_problem_seeds_differ_and_options():
    assert random_problem(0) != random_problem(1)
    q = random_problem(3, system="hybrid_integrator", n_obstacles=4, size=6.0)
    assert q.n == 2 and len(q.obstacles) == 4 and q.workspace == ((0.0, 0.0), (6.0, 6.0))
    r = random_problem(3, system="dubins_gears", n_obstacles=8)
    assert r.n == 3 and len(r.obstacles) == 8


# --------------------------------------------------------------------------------------------
# limits (issue 10: input that passed validation and then crashed or never ended)
# --------------------------------------------------------------------------------------------

from chddp_opt.problem import LIMITS  # noqa: E402


def _yaml_text(**changes) -> str:
    d = copy.deepcopy(VALID)
    d.update(changes)
    return yaml.safe_dump(d, sort_keys=False)


def _one_line_error(call) -> ProblemError:
    with pytest.raises(ProblemError) as ei:
        call()
    msg = str(ei.value)
    assert "\n" not in msg and len(msg) < 300, msg
    return ei.value


def _alias_bomb(levels: int = 9, fan: int = 10) -> str:
    """The classic "billion laughs": 10^9 strings from a few hundred bytes of YAML."""
    lines = ["l0: &l0 [" + ", ".join(['"lol"'] * fan) + "]"]
    for i in range(1, levels):
        lines.append(f"l{i}: &l{i} [" + ", ".join([f"*l{i - 1}"] * fan) + "]")
    return "\n".join(lines) + "\n"


def test_billion_laughs_is_rejected_before_it_is_expanded(tmp_path):
    bomb = _alias_bomb()
    assert len(bomb.encode()) < 1000  # the bomb was 757 bytes and grew past 2 GB
    f = _write(tmp_path, _yaml_text() + bomb)
    err = _one_line_error(lambda: load_problem(f))
    assert err.field == str(f) and "aliases are expanded" in str(err)


def test_small_alias_use_still_works(tmp_path):
    f = _write(tmp_path, "system: box_pushing\nworkspace: [[0, 0], [10, 10]]\nstart: [1.0, 1.0, 0.0]\n"
                         "goal: [9.0, 9.0, 1.5]\ngoal_tolerance: [&t 0.15, *t, 0.2]\n")
    assert load_problem(f).goal_tolerance.tolist() == [0.15, 0.15, 0.2]


@pytest.mark.parametrize("doc, words", [
    ("obstacles: " + "[" * 500 + "]" * 500, "nested deeper"),                 # RecursionError before
    ("obstacles: &o [*o]", "recursive alias"),
    ("a: &a [[[[[[[[[[1]]]]]]]]]]\nb: &b [*a, *a]\nc: &c [*b]\nd: &d [*c]\ne: &e [*d]\nf: &f [*e]\n"
     "g: &g [*f]\nh: &h [*g]\ni: &i [*h]\nj: &j [*i]\nk: &k [*j]\nl: &l [*k]\nm: &m [*l]\nn: &n [*m]\n"
     "o: &o [*n]\np: &p [*o]\nq: &q [*p]\nr: &r [*q]\ns: &s [*r]\nt: &t [*s]\nu: &u [*t]\nv: &v [*u]\n"
     "w: &w [*v]\nx: &x [*w]\ny: &y [*x]\nz: &z [*y]\n", "nested deeper"),  # deep only through aliases
])
def test_deep_or_recursive_yaml_rejected(tmp_path, doc, words):
    f = _write(tmp_path, _yaml_text() + doc + "\n")
    err = _one_line_error(lambda: load_problem(f))
    assert err.field == str(f) and words in str(err)


def test_huge_integer_literal_rejected(tmp_path):
    f = _write(tmp_path, _yaml_text().replace("horizon: 100", "horizon: " + "9" * 400))  # OverflowError before
    err = _one_line_error(lambda: load_problem(f))
    assert err.field == "horizon"
    f = _write(tmp_path, _yaml_text().replace("horizon: 100", "horizon: " + "9" * 5000))  # beyond int()'s limit
    err = _one_line_error(lambda: load_problem(f))
    assert err.field == str(f)


@pytest.mark.parametrize("kind", ["dev_zero", "folder", "fifo", "too_large", "not_utf8"])
def test_problem_path_must_be_a_small_regular_file(tmp_path, kind):
    if kind == "dev_zero":
        path = Path("/dev/zero")  # read without bound before
        if not path.exists():
            pytest.skip("no /dev/zero")
    elif kind == "folder":
        path = tmp_path
    elif kind == "fifo":
        path = tmp_path / "fifo.yaml"
        os.mkfifo(path)  # opening it waited for a writer
    elif kind == "too_large":
        path = _write(tmp_path, _yaml_text() + "#" * (LIMITS["file_bytes"] + 10) + "\n")
    else:
        path = tmp_path / "latin1.yaml"
        path.write_bytes(_yaml_text().encode() + b"# caf\xe9\n")
    err = _one_line_error(lambda: load_problem(path))
    assert err.field == str(path)
    words = {"dev_zero": "not a regular file", "folder": "not a regular file", "fifo": "not a regular file",
             "too_large": "larger than", "not_utf8": "UTF-8"}[kind]
    assert words in str(err), str(err)


LIMIT_CASES = [
    # (id, mutate, field): each passed validation before and then crashed, hung or overflowed
    ("dt 1e308", _set("dt", 1e308), "dt"),
    ("dt tiny", _set("dt", 1e-300), "dt"),
    ("horizon 100000", _set("horizon", 100000), "horizon"),
    ("horizon 1e300", _set("horizon", 1e300), "horizon"),
    ("width 1e308", _set("system_params", {"width": 1e308}), "system_params.width"),
    ("width 1e-300", _set("system_params", {"width": 1e-300}), "system_params.width"),
    ("width string nan", _set("system_params", {"width": "nan"}), "system_params.width"),
    ("width list", _set("system_params", {"width": [1, 2]}), "system_params.width"),
    ("width bool", _set("system_params", {"width": True}), "system_params.width"),
    ("workspace 1e308", _set("workspace", [[-1e308, -1e308], [1e308, 1e308]]), "workspace[0][0]"),
    ("workspace sliver", _set("workspace", [[0, 0], [10, 1e-9]]), "workspace"),
    ("start huge", _set("start", [1.0, 1.0, 1e300]), "start[2]"),
    ("tolerance huge", _set("goal_tolerance", [0.1, 0.1, 1e300]), "goal_tolerance[2]"),
    ("obstacle vertex 1e308", _set("obstacles", [[[5, 5], [1e308, 5], [6, 6]]]), "obstacles[0][1][0]"),
    ("1000 vertices", _set("obstacles", [[[5 + 0.5 * np.cos(t), 5 + 0.5 * np.sin(t)]
                                          for t in np.linspace(0, 6.28, 1000, endpoint=False)]]), "obstacles[0]"),
    ("too many obstacles", _set("obstacles", [[[0.1 * i, 9.5], [0.1 * i + 0.05, 9.5], [0.1 * i, 9.6]]
                                              for i in range(101)]), "obstacles"),
    ("too many vertices in all", _set("obstacles", [[[5 + 0.1 * np.cos(t) + (i % 3) * 0.5, 8 + 0.1 * np.sin(t) + (i // 3) * 0.3]
                                                      for t in np.linspace(0, 6.28, 90, endpoint=False)]
                                                     for i in range(5)]), "obstacles"),
    ("footprint outside workspace", _set("start", [0.1, 1.0, 0.0]), "start"),
    ("workspace smaller than footprint", _set("workspace", [[0, 0], [0.3, 10]]), "start"),
    ("mode_switch_cost negative", _set("mode_switch_cost", -1), "mode_switch_cost"),
    ("mode_switch_cost string", _set("mode_switch_cost", "free"), "mode_switch_cost"),
    ("mode_switch_cost huge", _set("mode_switch_cost", 1e300), "mode_switch_cost"),
    ("name with newline", _set("name", "a\nb"), "name"),
    ("name huge", _set("name", "x" * 10000), "name"),
]


@pytest.mark.parametrize("mutate, field", [c[1:] for c in LIMIT_CASES], ids=[c[0] for c in LIMIT_CASES])
def test_limits_one_line_error_naming_the_field(mutate, field):
    d = copy.deepcopy(VALID)
    mutate(d)
    if field.startswith("start") or field == "workspace":
        d["obstacles"] = []
    err = _one_line_error(lambda: parse_problem(d))
    assert err.field == field, str(err)


SYSTEM_LIMIT_CASES = [
    ("gears string nan", "dubins_gears", {"gears": [1.0, "nan", -0.5]}, "system_params.gears[1]"),
    ("gears string inf", "dubins_gears", {"gears": [1.0, "inf"]}, "system_params.gears[1]"),
    ("200 gears", "dubins_gears", {"gears": [1.0 + 0.01 * i for i in range(200)]}, "system_params.gears"),
    ("gears not a list", "dubins_gears", {"gears": 1.0}, "system_params.gears"),
    ("modes 100000", "hybrid_integrator", {"modes": 100000}, "system_params.modes"),
    ("modes 1e308", "hybrid_integrator", {"modes": 1e308}, "system_params.modes"),
    ("max_speed 1e308", "hybrid_integrator", {"max_speed": 1e308}, "system_params.max_speed"),
    # a key that is not a name is quoted, control characters escaped (fuzzing found "\n" split
    # the message over two lines)
    ("key a newline", "box_pushing", {"\n": None}, "system_params['\\n']"),
    ("key with a space", "box_pushing", {"a b": None}, "system_params['a b']"),
]


@pytest.mark.parametrize("system, params, field", [c[1:] for c in SYSTEM_LIMIT_CASES],
                         ids=[c[0] for c in SYSTEM_LIMIT_CASES])
def test_system_param_limits(system, params, field):
    n = 2 if system == "hybrid_integrator" else 3
    d = {"system": system, "system_params": params, "workspace": [[0, 0], [10, 10]],
         "start": [1.0] * n, "goal": [9.0] * n}
    err = _one_line_error(lambda: parse_problem(d))
    assert err.field == field, str(err)


def test_values_at_the_limits_are_accepted():
    d = copy.deepcopy(VALID)
    d.update(dt=LIMITS["dt"][1], horizon=LIMITS["horizon"], mode_switch_cost=LIMITS["mode_switch_cost"])
    d["system_params"] = {"width": "5e-1", "length": 0.5}  # exponent strings are numbers
    p = parse_problem(d)
    assert p.horizon == LIMITS["horizon"] and p.system_params["width"] == 0.5
    q = parse_problem({"system": "hybrid_integrator", "system_params": {"modes": LIMITS["modes"]},
                       "workspace": [[-1e4, -1e4], [1e4, 1e4]], "start": [0, 0], "goal": [1, 1]})
    assert q.make_system().n_modes == LIMITS["modes"]
    r = parse_problem({"system": "dubins_gears", "system_params": {"gears": [1.0] * 3 + [-1.0] * 13},
                       "workspace": [[0, 0], [10, 10]], "start": [1, 1, 0], "goal": [9, 9, 0]})
    assert r.make_system().n_modes == 16


def test_limits_table_is_documented():
    doc = parse_problem.__module__ and __import__("chddp_opt.problem", fromlist=["x"]).__doc__
    assert "LIMITS" in doc
    for key in ("file_bytes", "yaml_depth", "yaml_values", "obstacles", "obstacle_vertices", "total_vertices",
                "coordinate", "horizon", "dt", "modes", "param_list", "param_magnitude", "mode_switch_cost"):
        assert key in LIMITS


def test_mode_switch_cost_optional_and_round_trips(tmp_path):
    assert parse_problem(copy.deepcopy(VALID)).mode_switch_cost is None  # the system's default
    d = copy.deepcopy(VALID)
    d["mode_switch_cost"] = "1e-1"
    p = parse_problem(d)
    assert p.mode_switch_cost == 0.1 and isinstance(p.mode_switch_cost, float)
    assert p.to_dict()["mode_switch_cost"] == 0.1 and parse_problem(p.to_dict()) == p
    save_problem(p, tmp_path / "m.yaml")
    assert load_problem(tmp_path / "m.yaml").mode_switch_cost == 0.1
    q = parse_problem(copy.deepcopy(VALID))
    save_problem(q, tmp_path / "n.yaml")
    assert "mode_switch_cost" not in (tmp_path / "n.yaml").read_text()
    assert load_problem(tmp_path / "n.yaml") == q
    assert parse_problem({**copy.deepcopy(VALID), "mode_switch_cost": 0}).mode_switch_cost == 0.0
